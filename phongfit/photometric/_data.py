"""A photometric-stereo capture as checked numpy arrays (no JAX): a folder in the
DiLiGenT layout, with `Normal_gt.mat` optional, or arrays given directly.

Every check raises `CaptureError` (a `DatasetError`, so a `ValueError`) with one
line naming the file or the argument, before anything is fitted or written.
"""

import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..datasets._diligent import (
    LIGHT_TOLERANCE,
    SATURATED,
    DatasetError,
    read_names,
    read_photograph,
    read_rows,
    select_images,
)
from ..io._image import ImageError, load_mask, load_normal_map

__all__ = ["CaptureError", "CaptureData", "CaptureHeader", "read_capture", "read_header", "check_photograph", "capture_from_arrays"]


class CaptureError(DatasetError):
    """A photometric-stereo capture is unusable (one line naming the file or argument)."""


@dataclass(frozen=True, eq=False)
class CaptureData:
    """The observations of one capture.

    - `images`: `(K, H, W, 3)` float32, linear photo units (16-bit code / 65535).
    - `saturated`: `(K, H, W)` bool, any channel at the sensor's top.
    - `directions`: `(K, 3)` float64 unit vectors towards each light (camera coordinates).
    - `intensities`: `(K, 3)` float64 RGB intensity of each light.
    - `mask`: `(H, W)` bool, the object's pixels.
    - `names`: one name per image; `folder`: the folder or None.
    - `ground_truth`: `(H, W, 3)` normals or None (only ever compared with).
    """

    images: np.ndarray
    saturated: np.ndarray
    directions: np.ndarray
    intensities: np.ndarray
    mask: np.ndarray
    names: tuple
    folder: str | None = None
    ground_truth: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(x) for x in self.mask.shape)


def _fail(where: str, message: str):
    raise CaptureError(f"{where}: {message}")


def check_lights(directions, intensities, where_d: str = "light_directions", where_e: str = "light_intensities"):
    """(K, 3) unit directions towards lights above the horizon (z > 0) and (K, 3)
    positive finite intensities; at least three lights."""
    d = np.asarray(directions, np.float64)
    e = np.asarray(intensities, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        _fail(where_d, f"expected a (K, 3) array, got shape {d.shape}")
    if e.ndim != 2 or e.shape[1] != 3:
        _fail(where_e, f"expected a (K, 3) array, got shape {e.shape}")
    if len(d) != len(e):
        _fail(where_e, f"{len(e)} intensities for {len(d)} light directions")
    for where, a in ((where_d, d), (where_e, e)):
        bad = ~np.all(np.isfinite(a), axis=1)
        if bad.any():
            _fail(where, f"row {int(np.argmax(bad)) + 1} is not finite (NaN or infinity)")
    if len(d) < 3:
        _fail(where_d, f"{len(d)} lights: photometric stereo needs at least 3")
    norm = np.linalg.norm(d, axis=1)
    if np.any(np.abs(norm - 1) > LIGHT_TOLERANCE):
        i = int(np.argmax(np.abs(norm - 1)))
        _fail(where_d, f"row {i + 1} is not a unit vector (length {norm[i]:.6g}; tolerance {LIGHT_TOLERANCE:g})")
    below = d[:, 2] <= 0
    if below.any():
        i = int(np.argmax(below))
        _fail(where_d, f"row {i + 1} = {d[i].tolist()} is a light below the horizon (z <= 0: it cannot light what the camera sees)")
    if np.any(e <= 0):
        _fail(where_e, f"row {int(np.argmax(np.any(e <= 0, axis=1))) + 1}: an intensity is not positive")
    return d / norm[:, None], e


def _check_images(images, saturated, mask, names):
    for k, name in enumerate(names):
        on = images[k][mask]
        if not np.any(on > 0):
            _fail(name, "the image is black on every pixel of the mask")
        if np.all(saturated[k][mask]):
            _fail(name, "the image is saturated on every pixel of the mask")


def capture_from_arrays(images, directions, intensities, mask=None, *, names=None, saturation=1.0, ground_truth=None) -> CaptureData:
    """Check arrays given directly: `images` `(K, H, W, 3)` (or `(K, H, W)` grey)
    linear photo values (uint16 codes are divided by 65535; a value >= `saturation`
    is saturated), `directions` and `intensities` `(K, 3)`, `mask` `(H, W)`
    (default: every pixel)."""
    a = np.asarray(images)
    if a.ndim == 3:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 4 or a.shape[-1] != 3:
        _fail("images", f"expected a (K, H, W, 3) array, got shape {np.shape(images)}")
    if 0 in a.shape:
        _fail("images", f"an empty array (shape {a.shape})")
    if np.issubdtype(a.dtype, np.integer):
        if a.dtype != np.uint16:
            _fail("images", f"integer images must be 16-bit codes (uint16), got {a.dtype}")
        sat = np.any(a == SATURATED, axis=-1)
        a = a.astype(np.float32) / np.float32(SATURATED)
    else:
        a = a.astype(np.float32)
        if not np.all(np.isfinite(a)):
            _fail("images", "a value is not finite (NaN or infinity)")
        if np.any(a < 0):
            _fail("images", "a value is negative (expected linear photo values >= 0)")
        sat = np.any(a >= saturation, axis=-1)
    k, h, w, _ = a.shape
    names = tuple(names) if names is not None else tuple(f"images[{i}]" for i in range(k))
    if len(names) != k:
        _fail("names", f"{len(names)} names for {k} images")
    d, e = check_lights(directions, intensities, "directions", "intensities")
    if len(d) != k:
        _fail("directions", f"{len(d)} lights for {k} images")
    if mask is None:
        mask = np.ones((h, w), bool)
    mask = np.asarray(mask)
    if mask.shape != (h, w):
        _fail("mask", f"expected shape {(h, w)} (one per pixel of the images), got {mask.shape}")
    mask = mask.astype(bool)
    if not mask.any():
        _fail("mask", "covers no pixel")
    if ground_truth is not None:
        ground_truth = np.asarray(ground_truth, np.float64)
        if ground_truth.shape != (h, w, 3):
            _fail("ground_truth", f"expected shape {(h, w, 3)}, got {ground_truth.shape}")
    _check_images(a, sat, mask, names)
    return CaptureData(a, sat, d, e, mask, names, None, ground_truth)


class CaptureHeader(NamedTuple):
    """A folder's capture without its photographs: what the tiled fit reads first."""

    folder: str
    paths: tuple
    names: tuple
    directions: np.ndarray
    intensities: np.ndarray
    mask: np.ndarray
    ground_truth: np.ndarray | None


def read_header(folder, images=None) -> CaptureHeader:
    """Check a folder in the DiLiGenT layout and read everything but the
    photographs (the lights, the mask, `Normal_gt.mat` when present)."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        _fail(folder, "not a folder" if os.path.exists(folder) else "no such folder")
    join = lambda name: os.path.join(folder, name)  # noqa: E731
    try:
        names = read_names(join("filenames.txt"))
        directions = read_rows(join("light_directions.txt"))
        intensities = read_rows(join("light_intensities.txt"))
    except CaptureError:
        raise
    except DatasetError as err:
        raise CaptureError(str(err)) from None
    for name, a in (("light_directions.txt", directions), ("light_intensities.txt", intensities)):
        if len(a) != len(names):
            _fail(join(name), f"{len(a)} rows, but filenames.txt lists {len(names)} photographs")
    try:
        chosen = select_images(join("filenames.txt"), names, images)
    except DatasetError as err:
        raise CaptureError(str(err)) from None
    d, e = check_lights(directions[chosen], intensities[chosen], join("light_directions.txt"), join("light_intensities.txt"))
    try:
        mask = load_mask(join("mask.png"))
    except ImageError as err:
        raise CaptureError(str(err)) from None
    h, w = mask.shape
    if not mask.any():
        _fail(join("mask.png"), "no pixel is on the object (the mask is all zero)")
    gt = None
    if os.path.exists(join("Normal_gt.mat")):
        try:
            gt = load_normal_map(join("Normal_gt.mat"))
        except ImageError as err:
            raise CaptureError(str(err)) from None
        if gt.shape[:2] != (h, w):
            _fail(join("Normal_gt.mat"), f"a {gt.shape[1]} x {gt.shape[0]} normal map for a {w} x {h} mask (mask.png)")
    chosen_names = tuple(names[i] for i in chosen)
    return CaptureHeader(folder, tuple(join(n) for n in chosen_names), chosen_names, d, e, mask, gt)


def check_photograph(codes: np.ndarray, mask: np.ndarray, where: str) -> None:
    """One photograph's 16-bit codes: refused when black or saturated on the whole mask."""
    on = codes[mask]
    if not np.any(on > 0):
        _fail(where, "the image is black on every pixel of the mask")
    if np.all(np.any(on == SATURATED, axis=-1)):
        _fail(where, "the image is saturated on every pixel of the mask")


def read_capture(folder, images=None) -> CaptureData:
    """Read a folder in the DiLiGenT layout: `filenames.txt`, `light_directions.txt`
    (towards each light), `light_intensities.txt`, `mask.png`, 16-bit linear RGB
    photographs and, optionally, `Normal_gt.mat` (read only to report errors)."""
    head = read_header(folder, images)
    h, w = head.mask.shape
    out = np.empty((len(head.names), h, w, 3), np.float32)
    sat = np.empty((len(head.names), h, w), bool)
    for k, path in enumerate(head.paths):
        codes = read_photograph(path, h, w, CaptureError)
        np.divide(codes, np.float32(SATURATED), out=out[k], casting="unsafe")
        sat[k] = np.any(codes == SATURATED, axis=-1)
    _check_images(out, sat, head.mask, list(head.paths))
    return CaptureData(out, sat, head.directions, head.intensities, head.mask, head.names, head.folder, head.ground_truth)
