"""Photometric-stereo folders as phongfit scenes and targets (docs/conventions.md section 8)."""

import os

import numpy as np
from jaxtyping import Float64

from .._scene import DirectionalLight, Material, NormalMap, OrthographicCamera
from .._scene_io import Scene
from ._diligent import read_photometric_stereo

__all__ = ["load_photometric_stereo", "photometric_scenes"]

#: The material a photometric-stereo fit starts from (varpro solves the linear
#: parameters exactly, whatever their start; the optimistix solvers start here).
START = {"rho_d": 0.5, "rho_s": 0.5, "shininess": 10.0}


def photometric_scenes(data) -> list:
    """One scene per photograph of a `PhotometricStereoData` (see `load_photometric_stereo`)."""
    h, w = data.mask.shape
    folder = os.path.abspath(data.folder)
    geometry = NormalMap(
        data.normals,
        data.mask,
        origin={"path": os.path.join(folder, "Normal_gt.mat"), "mask": os.path.join(folder, "mask.png")},
    )
    camera = OrthographicCamera(
        eye=np.array([0.0, 0.0, 1.0]), target=np.zeros(3), up=np.array([0.0, 1.0, 0.0]),
        near=np.array(0.5), far=np.array(1.5), width=w, height=h, height_world=np.array(float(h)),
    )
    material = Material(
        rho_a=np.array(0.0),
        rho_d=np.full(3, START["rho_d"]),
        rho_s=np.full(3, START["rho_s"]),
        shininess=np.array(START["shininess"]),
    )
    scenes = []
    for direction, intensity in zip(data.light_directions, data.light_intensities):
        light = DirectionalLight(
            direction=-np.asarray(direction, np.float64),  # the way the light travels
            L_a=np.zeros(3),
            L_d=np.asarray(intensity, np.float64).copy(),
            L_s=np.asarray(intensity, np.float64).copy(),
        )
        scenes.append(
            Scene(
                mesh=geometry,
                model=np.eye(4),
                camera=camera,
                lights=(light,),
                material=material,
                background=np.zeros(3),
                shading="phong",
                components=("diffuse", "specular"),
                base_dir=folder,
            )
        )
    return scenes


def load_photometric_stereo(folder, images=None) -> tuple[list[Scene], list[Float64[np.ndarray, "H W 4"]]]:
    r"""Read a photometric-stereo folder (DiLiGenT layout) as scenes and targets.

    **Arguments:**

    - `folder`: the folder with `filenames.txt`, `light_directions.txt`,
      `light_intensities.txt`, `mask.png`, `Normal_gt.mat` and the photographs.
    - `images`: `None` for every photograph, or a list of 0-based indices into
      `filenames.txt` and/or file names it lists, in the order wanted.

    **Returns:**

    `(scenes, targets)`, one of each per photograph. Target $k$ is `(H, W, 4)`
    float64: RGB = the photograph's 16-bit codes / 65535 (linear, no sRGB curve),
    alpha = 1 on mask pixels where no channel is saturated, else 0 (so `fit` leaves
    those out). Scene $k$: the normal map and mask (one `NormalMap` object, shared
    by every scene, so a joint fit prepares the geometry once); an orthographic
    camera of the photograph's size with eye (0, 0, 1), target (0, 0, 0), up
    (0, 1, 0) (camera frame = world frame; `height_world` = H, one world unit per
    pixel); one directional light travelling along $-d_k$ ($d_k$ = the $k$-th
    line of `light_directions.txt`, towards the light) with $L_d = L_s$ = the
    measured intensity and $L_a = 0$; components diffuse and specular; shading
    "phong"; an RGB material (rho_d = rho_s = 0.5, s = 10: where a fit starts).

    Raises `DatasetError` (one line naming the file) for a missing or unreadable
    file, counts that disagree, a normal map of the wrong size, a non-unit normal
    inside the mask (see `phongfit.datasets.read_photometric_stereo`).
    """
    data = read_photometric_stereo(folder, images)
    return photometric_scenes(data), [np.array(t) for t in data.targets]
