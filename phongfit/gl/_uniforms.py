"""A scene's cameras and lights as the shaders' uniforms.

The data model carries no backend method: each type's translation is registered
here (`functools.singledispatch` on the type), so a new light or camera type
registers its own translation beside these, and a new backend writes its own
module like this one; neither edits `phongfit._scene`.
"""

import functools

import numpy as np

from .._errors import SceneError
from .._scene import AbstractCamera, DirectionalLight, OrthographicCamera, PerspectiveCamera, PointLight


def _floats(x) -> list:
    return np.asarray(x, np.float64).tolist()


@functools.singledispatch
def light_uniforms(light) -> dict:
    """One light's entries of the shaders' light arrays: `light_type` (0 point,
    1 directional), `light_position`, `light_direction`, `attenuation` and
    `attenuated` (0 or 1). The colours (`L_a`, `L_d`, `L_s`) are the light's own
    fields."""
    raise SceneError(f"lights: the GLSL renderer has no translation of a {type(light).__name__}")


@light_uniforms.register(PointLight)
def _point(light: PointLight) -> dict:
    return {
        "light_type": 0,
        "light_position": _floats(light.position),
        "light_direction": [0.0, 0.0, 0.0],
        "attenuation": _floats(light.attenuation),
        "attenuated": int(light.attenuated),
    }


@light_uniforms.register(DirectionalLight)
def _directional(light: DirectionalLight) -> dict:
    return {
        "light_type": 1,
        "light_position": [0.0, 0.0, 0.0],
        "light_direction": _floats(light.direction),
        "attenuation": [1.0, 0.0, 0.0],
        "attenuated": 0,
    }


@functools.singledispatch
def _orthographic(camera) -> int:
    raise SceneError(f"camera: the GLSL renderer has no translation of a {type(camera).__name__}")


_orthographic.register(PerspectiveCamera, lambda camera: 0)
_orthographic.register(OrthographicCamera, lambda camera: 1)


def camera_uniforms(camera: AbstractCamera) -> dict:
    """The shaders' camera uniforms: `eye` (c), `orthographic` (0 or 1) and
    `view_dir` (the unit view direction, e of an orthographic camera)."""
    eye, target = (np.asarray(x, np.float64) for x in (camera.eye, camera.target))
    f = target - eye
    return {
        "eye": tuple(float(x) for x in eye),
        "orthographic": _orthographic(camera),
        "view_dir": tuple(float(x) for x in f / np.linalg.norm(f)),
    }


def normal_map_uniforms(camera: OrthographicCamera) -> dict:
    """The uniforms of fragment_normal_map.glsl for an orthographic camera: its
    gluLookAt frame (`view_side` s, `view_up` u, `view_forward` f, unit), the plane's
    point `view_target`, `half_extent` (half the view volume's width and height) and
    `resolution`, as `phongfit._sources.NormalMapSource.raster` computes them (here
    in float64)."""
    eye, target, up = (np.asarray(x, np.float64) for x in (camera.eye, camera.target, camera.up))
    f = target - eye
    f = f / np.linalg.norm(f)
    side = np.cross(f, up)
    side = side / np.linalg.norm(side)
    half_h = float(camera.height_world) / 2
    tup = lambda v: tuple(float(x) for x in v)  # noqa: E731
    return {
        "view_side": tup(side),
        "view_up": tup(np.cross(side, f)),
        "view_forward": tup(f),
        "view_target": tup(target),
        "half_extent": (half_h * (camera.width / camera.height), half_h),
        "resolution": (float(camera.width), float(camera.height)),
    }
