"""The data model stays data: scenes, cameras, lights and materials carry no
backend method; the GLSL reference and the Mitsuba bridge translate them with
their own functions, dispatched on the type (a registry, not isinstance chains).

No OpenGL context and no Mitsuba are needed here: the translations are plain
data (tests/test_gl_parity.py and tests/test_mitsuba.py render with them)."""

import re

import numpy as np
import pytest

import phongfit as pf
from phongfit.gl._uniforms import camera_uniforms, light_uniforms
from phongfit.mitsuba._translate import correction, emitter, sensor

DATA = (
    pf.Scene, pf.Mesh, pf.NormalMap, pf.Material, pf.AbstractCamera, pf.PerspectiveCamera,
    pf.OrthographicCamera, pf.AbstractLight, pf.PointLight, pf.DirectionalLight,
)  # fmt: skip
BACKEND = re.compile(r"gl|glsl|mitsuba|shader|uniform|sensor|emitter|opengl", re.I)


@pytest.mark.parametrize("cls", DATA, ids=[c.__name__ for c in DATA])
def test_the_data_model_has_no_backend_method(cls):
    own = {name for klass in cls.__mro__ if klass.__module__.startswith("phongfit") for name in vars(klass)}
    assert sorted(name for name in own if BACKEND.search(name)) == []


def _scene(**changes):
    lights = [
        {"type": "point", "position": [1, 2, 3], "L_d": [1, 1, 1], "attenuation": [1, 0.5, 0]},
        {"type": "point", "position": [1, 2, 3], "attenuation": [0, 0, 1]},
        {"type": "directional", "direction": [0, -1, -1], "L_s": [1, 1, 1]},
    ]
    return pf.default_scene(lights=lights, **changes)


ORTHO = {"projection": "orthographic", "height_world": 3.0, "eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0],
         "width": 20, "height": 10}  # fmt: skip


def test_gl_uniforms_of_each_type():
    scene = _scene()
    point, point_q, directional = (light_uniforms(light) for light in scene.lights)
    assert point == {"light_type": 0, "light_position": [1.0, 2.0, 3.0], "light_direction": [0.0, 0.0, 0.0],
                     "attenuation": [1.0, 0.5, 0.0], "attenuated": 1}  # fmt: skip
    assert point_q["attenuated"] == 1 and point_q["attenuation"] == [0.0, 0.0, 1.0]
    assert directional == {"light_type": 1, "light_position": [0.0, 0.0, 0.0], "light_direction": [0.0, -1.0, -1.0],
                           "attenuation": [1.0, 0.0, 0.0], "attenuated": 0}  # fmt: skip
    assert camera_uniforms(scene.camera) == {"eye": (0.0, 0.0, 4.0), "orthographic": 0, "view_dir": (0.0, 0.0, -1.0)}
    assert camera_uniforms(_scene(camera=ORTHO).camera)["orthographic"] == 1


class _LookAt:
    def scale(self, v):
        return ("scaled", tuple(v))


def test_mitsuba_translation_of_each_type():
    scene = _scene()
    look_at = _LookAt()
    assert sensor(scene.camera, look_at) == {"type": "perspective", "fov_axis": "y", "fov": 40.0, "near_clip": 0.1,
                                             "far_clip": 100.0, "to_world": look_at}  # fmt: skip
    ortho = sensor(_scene(camera=ORTHO).camera, look_at)
    assert ortho["type"] == "orthographic" and ortho["to_world"] == ("scaled", (3.0, 3.0, 1.0))  # half of 3 * 20 / 10
    point, point_q, directional = scene.lights
    assert emitter(point, [1, 2, 3]) == {"type": "point", "position": [1.0, 2.0, 3.0],
                                         "intensity": {"type": "rgb", "value": [1.0, 2.0, 3.0]}}  # fmt: skip
    assert emitter(directional, [1, 1, 1])["irradiance"] == {"type": "rgb", "value": [1.0, 1.0, 1.0]}
    assert correction(point) == {"light_position": [1.0, 2.0, 3.0], "attenuation": [1.0, 0.5, 0.0]}
    assert correction(point_q) is None and correction(directional) is None  # Mitsuba's falloff is already right


def test_translations_dispatch_on_the_type():
    class _SpotLight(pf.DirectionalLight):
        """A new light type: it takes its parent's translation unless it registers its own."""

    light = _SpotLight(direction=np.array([0.0, 0, -1]), L_a=np.zeros(3), L_d=np.ones(3), L_s=np.ones(3))
    assert light_uniforms(light)["light_type"] == 1  # the parent's, through the registry
    light_uniforms.register(_SpotLight, lambda light: {"light_type": 7})  # a class of this test only
    assert light_uniforms(light) == {"light_type": 7}
    with pytest.raises(pf.SceneError, match="^lights: the GLSL renderer has no translation of a object$"):
        light_uniforms(object())
    with pytest.raises(pf.SceneError, match="^camera: the Mitsuba bridge has no translation"):
        sensor(object(), _LookAt())
    with pytest.raises(pf.SceneError, match="^lights: the Mitsuba bridge has no translation"):
        emitter(object(), [1, 1, 1])
