"""A capture as phongfit scenes (docs/conventions.md sections 8 and 10): the fitted
normal map, an orthographic camera of the photographs' size, one directional light
per photograph and the material with its diffuse map."""

import numpy as np

from .._scene import DirectionalLight, Material, NormalMap, OrthographicCamera
from .._scene_io import Scene

__all__ = ["capture_scenes", "capture_camera"]


def capture_camera(h: int, w: int) -> OrthographicCamera:
    """The camera of `pf.load_photometric_stereo`: eye (0, 0, 1), target the origin,
    up +y (camera frame = world frame), one world unit per pixel."""
    return OrthographicCamera(
        eye=np.array([0.0, 0.0, 1.0]), target=np.zeros(3), up=np.array([0.0, 1.0, 0.0]),
        near=np.array(0.5), far=np.array(1.5), width=w, height=h, height_world=np.array(float(h)),
    )


def capture_material(capture) -> Material:
    """The capture's material: `rho_d` a map; the lobe shared (values) or, for
    clusters and per-pixel lobes, `rho_s` `(H, W, 3)` and `shininess` `(H, W)` maps."""
    if capture.specular in ("clusters", "pixel"):
        rho_s, shininess = capture.specular_maps()
    else:
        rho_s, shininess = np.asarray(capture.rho_s, np.float64), np.array(float(capture.shininess))
    return Material(rho_a=np.array(0.0), rho_d=np.asarray(capture.rho_d, np.float64), rho_s=rho_s, shininess=shininess)


def capture_scenes(capture, directions=None, intensities=None) -> list:
    h, w = capture.shape
    d = capture.directions if directions is None else np.atleast_2d(np.asarray(directions, np.float64))
    e = capture.intensities if intensities is None else np.atleast_2d(np.asarray(intensities, np.float64))
    geometry = NormalMap(np.asarray(capture.normals, np.float64), capture.mask)
    camera = capture_camera(h, w)
    material = capture_material(capture)
    components = ("diffuse",) if capture.specular == "none" else ("diffuse", "specular")
    scenes = []
    for direction, intensity in zip(d, e):
        light = DirectionalLight(
            direction=-np.asarray(direction, np.float64) / np.linalg.norm(direction),  # the way the light travels
            L_a=np.zeros(3), L_d=np.asarray(intensity, np.float64).copy(), L_s=np.asarray(intensity, np.float64).copy(),
        )
        scenes.append(Scene(mesh=geometry, model=np.eye(4), camera=camera, lights=(light,), material=material,
                            background=np.zeros(3), shading="phong", components=components))
    return scenes
