"""A scene's cameras and lights as Mitsuba 3 plugin dicts.

The data model carries no backend method: each type's translation is registered
here (`functools.singledispatch` on the type), so a new light or camera type
registers its own beside these, without editing `phongfit._scene`.
"""

import functools

import numpy as np

from .._errors import SceneError
from .._scene import DirectionalLight, OrthographicCamera, PerspectiveCamera, PointLight


def _floats(x) -> list:
    return np.asarray(x, np.float64).tolist()


def _float(x) -> float:
    return float(np.asarray(x, np.float64))


# -- sensors ------------------------------------------------------------------------


@functools.singledispatch
def sensor(camera, look_at) -> dict:
    """The Mitsuba sensor's own keys (no film, no sampler), given `look_at`, the
    `mi.ScalarTransform4f` of gluLookAt(eye, target, up) in Mitsuba's form."""
    raise SceneError(f"camera: the Mitsuba bridge has no translation of a {type(camera).__name__}")


@sensor.register(PerspectiveCamera)
def _perspective(camera: PerspectiveCamera, look_at) -> dict:
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": _float(camera.fov_y),
        "near_clip": _float(camera.near),
        "far_clip": _float(camera.far),
        "to_world": look_at,
    }


@sensor.register(OrthographicCamera)
def _orthographic(camera: OrthographicCamera, look_at) -> dict:
    # Mitsuba's orthographic sensor sees [-1, 1] across the film's width (and
    # [-1, 1] / aspect across its height) in camera space: scaling x and y by
    # half the view volume's width gives glOrtho's volume.
    half_width = 0.5 * _float(camera.height_world) * camera.width / camera.height
    return {
        "type": "orthographic",
        "near_clip": _float(camera.near),
        "far_clip": _float(camera.far),
        "to_world": look_at.scale([half_width, half_width, 1.0]),
    }


# -- emitters -----------------------------------------------------------------------


@functools.singledispatch
def emitter(light, intensity) -> dict:
    """The Mitsuba emitter of `light`, with `intensity` (RGB) as its intensity
    (point) or irradiance (directional)."""
    raise SceneError(f"lights: the Mitsuba bridge has no translation of a {type(light).__name__}")


@emitter.register(PointLight)
def _point(light: PointLight, intensity) -> dict:
    value = {"type": "rgb", "value": [float(x) for x in intensity]}
    return {"type": "point", "position": _floats(light.position), "intensity": value}


@emitter.register(DirectionalLight)
def _directional(light: DirectionalLight, intensity) -> dict:
    value = {"type": "rgb", "value": [float(x) for x in intensity]}
    return {"type": "directional", "direction": _floats(light.direction), "irradiance": value}


@functools.singledispatch
def correction(light) -> dict | None:
    """What Mitsuba's `gl_phong` BSDF must add so that the emitter's own falloff
    (1/d^2 for a point light, none for a directional one) becomes this light's
    attenuation; None where they agree."""
    raise SceneError(f"lights: the Mitsuba bridge has no translation of a {type(light).__name__}")


@correction.register(PointLight)
def _point_correction(light: PointLight) -> dict | None:
    k = _floats(light.attenuation)
    if np.allclose(k, [0, 0, 1]):
        return None
    return {"light_position": _floats(light.position), "attenuation": k}


correction.register(DirectionalLight, lambda light: None)
