"""Photometric-stereo folders in the DiLiGenT layout (B. Shi et al., CVPR 2016).

A folder holds `filenames.txt` (one photograph per line), `light_directions.txt`
and `light_intensities.txt` (one row of three numbers per photograph, in the
same order), `mask.png` (non-zero on the object), `Normal_gt.mat` (the
ground-truth unit normals, camera coordinates: x right, y up, z towards the
viewer; row 0 the top of the image) and the photographs themselves: 16-bit RGB,
linear, 65535 = saturated. `read_photometric_stereo` reads and checks all of it
and returns plain numpy arrays; it imports no JAX.
"""

import os
from dataclasses import dataclass

import numpy as np
from jaxtyping import Bool, Float64

from .._errors import PhongfitError
from .._files import InputFileError, read_input
from ..io._image import ImageError, load_mask, load_normal_map, read_image_codes

__all__ = ["DatasetError", "PhotometricStereoData", "read_photometric_stereo"]

#: |‖n‖ - 1| allowed for a ground-truth normal inside the mask.
NORMAL_TOLERANCE = 1e-4
#: |‖l‖ - 1| allowed for a light direction (the files give 4 decimals).
LIGHT_TOLERANCE = 1e-3
SATURATED = 65535


class DatasetError(PhongfitError, ValueError):
    """A dataset folder is incomplete or inconsistent (one line naming the file)."""


@dataclass(frozen=True, eq=False)
class PhotometricStereoData:
    """The contents of a photometric-stereo folder; the arrays are read-only.

    **Attributes:**

    - `folder`: the folder, as given.
    - `names`: the photographs' file names, in the order of `targets`.
    - `indices`: their 0-based indices into `filenames.txt`.
    - `normals`: `(H, W, 3)` float64 unit normals in camera coordinates (x
      right, y up, z towards the viewer), row 0 the top; zero off the mask.
    - `mask`: `(H, W)` bool, the pixels the object covers.
    - `light_directions`: `(K, 3)` float64, towards each light (a distant
      light), camera coordinates, as the file gives them.
    - `light_intensities`: `(K, 3)` float64, each light's RGB intensity.
    - `targets`: `(K, H, W, 4)` float64: RGB = the photograph's 16-bit codes /
      65535 (linear, no sRGB curve); alpha = 1 on mask pixels where no channel
      is saturated (= 65535), else 0.
    """

    folder: str
    names: tuple[str, ...]
    indices: tuple[int, ...]
    normals: Float64[np.ndarray, "H W 3"]
    mask: Bool[np.ndarray, "H W"]
    light_directions: Float64[np.ndarray, "K 3"]
    light_intensities: Float64[np.ndarray, "K 3"]
    targets: Float64[np.ndarray, "K H W 4"]


def _fail(path: str, message: str):
    raise DatasetError(f"{path}: {message}")


def read_photograph(path: str, h: int, w: int, error=DatasetError) -> np.ndarray:
    """The 16-bit RGB codes of one photograph of an `h` x `w` capture, `(h, w, 3)`;
    anything else is refused with one line naming the file (as `error`)."""
    try:
        codes, bits = read_image_codes(path)
    except ImageError as err:
        raise error(str(err)) from None
    if bits != 16 or codes.shape[2] != 3:
        kind = {1: "grey", 2: "grey + alpha", 3: "RGB", 4: "RGBA"}[codes.shape[2]]
        raise error(f"{path}: a {bits}-bit {kind} image (expected a 16-bit RGB photograph)")
    if codes.shape[:2] != (h, w):
        raise error(f"{path}: a {codes.shape[1]} x {codes.shape[0]} photograph for a {w} x {h} mask (mask.png)")
    return codes


def _read_text(path: str) -> str:
    try:
        data = read_input(path, "text")
    except InputFileError as err:
        raise DatasetError(str(err)) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        _fail(path, "not UTF-8 text")


def read_rows(path: str) -> np.ndarray:
    """A text file of rows of three finite numbers -> (K, 3) float64."""
    rows = [ln.split() for ln in _read_text(path).splitlines()]
    rows = [(i, r) for i, r in enumerate(rows, 1) if r]
    if not rows:
        _fail(path, "the file is empty")
    for i, r in rows:
        if len(r) != 3:
            _fail(path, f"line {i}: expected 3 numbers, got {len(r)}")
    try:
        a = np.array([r for _, r in rows], dtype=np.float64)
    except ValueError:
        bad = next(i for i, r in rows if not all(_is_number(x) for x in r))
        _fail(path, f"line {bad}: not a number")
    if not np.all(np.isfinite(a)):
        _fail(path, f"line {rows[int(np.argmax(~np.all(np.isfinite(a), axis=1)))][0]}: a number is not finite")
    return a


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_names(path: str) -> list[str]:
    names = [ln.strip() for ln in _read_text(path).splitlines()]
    names = [n for n in names if n]
    if not names:
        _fail(path, "the file lists no photographs")
    seen = set()
    for n in names:
        if os.path.basename(n) != n or n in (".", "..") or "\\" in n:
            _fail(path, f"{n!r} is not a file name in the folder")
        if n in seen:
            _fail(path, f"{n!r} is listed twice")
        seen.add(n)
    return names


def select_images(path: str, names: list[str], images) -> list[int]:
    """`images` (None, or 0-based indices and/or file names) -> indices."""
    if images is None:
        return list(range(len(names)))
    if isinstance(images, (str, bytes, int, np.integer)) or not hasattr(images, "__iter__"):
        _fail(path, f"images: expected a list of 0-based indices or file names, got {type(images).__name__}")
    chosen = []
    where = {n: i for i, n in enumerate(names)}
    for j, x in enumerate(images):
        if isinstance(x, (bool, np.bool_)):
            _fail(path, f"images[{j}]: expected an index or a file name, got {x!r}")
        if isinstance(x, (int, np.integer)):
            if not 0 <= int(x) < len(names):
                _fail(path, f"images[{j}] = {int(x)} is out of range (the file lists {len(names)} photographs: 0 to {len(names) - 1})")
            i = int(x)
        elif isinstance(x, str):
            if x not in where:
                _fail(path, f"images[{j}] = {x!r} is not listed")
            i = where[x]
        else:
            _fail(path, f"images[{j}]: expected an index or a file name, got {type(x).__name__}")
        if i in chosen:
            _fail(path, f"images[{j}]: {names[i]} is chosen twice")
        chosen.append(i)
    if not chosen:
        _fail(path, "images: no photograph chosen")
    return chosen


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def read_photometric_stereo(folder, images=None) -> PhotometricStereoData:
    """Read a photometric-stereo folder in the DiLiGenT layout.

    **Arguments:**

    - `folder`: the folder with `filenames.txt`, `light_directions.txt`,
      `light_intensities.txt`, `mask.png`, `Normal_gt.mat` and the photographs.
    - `images`: `None` for every photograph, or a list of 0-based indices into
      `filenames.txt` and/or file names it lists, in the order wanted.

    **Returns:**

    A `PhotometricStereoData` with the chosen photographs' targets, lights and
    names, the mask and the normals.

    Raises `DatasetError` (one line naming the file) for a missing or unreadable
    file, text files whose counts disagree, a light direction that is not a
    unit vector ($|\\lVert l \\rVert - 1| \\le 10^{-3}$), a negative intensity,
    a normal map or photograph whose size differs from the mask's, a normal
    inside the mask that is not a unit vector ($|\\lVert n \\rVert - 1| \\le
    10^{-4}$), a photograph that is not 16-bit RGB, and an index out of range
    or a name `filenames.txt` does not list. `MissingExtra` when scipy (the
    `photo` extra) is missing.
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        _fail(folder, "not a folder" if os.path.exists(folder) else "no such folder")
    join = lambda name: os.path.join(folder, name)  # noqa: E731
    names_path = join("filenames.txt")
    names = read_names(names_path)
    directions = read_rows(join("light_directions.txt"))
    intensities = read_rows(join("light_intensities.txt"))
    for path, a in ((join("light_directions.txt"), directions), (join("light_intensities.txt"), intensities)):
        if len(a) != len(names):
            _fail(path, f"{len(a)} rows, but filenames.txt lists {len(names)} photographs")
    norm = np.linalg.norm(directions, axis=1)
    if np.any(np.abs(norm - 1) > LIGHT_TOLERANCE):
        i = int(np.argmax(np.abs(norm - 1)))
        _fail(join("light_directions.txt"), f"row {i + 1} is not a unit vector (length {norm[i]:.6g}; tolerance {LIGHT_TOLERANCE:g})")
    if np.any(intensities < 0):
        _fail(join("light_intensities.txt"), f"row {int(np.argmax(np.any(intensities < 0, axis=1))) + 1}: a negative intensity")
    chosen = select_images(names_path, names, images)

    try:
        mask = load_mask(join("mask.png"))
        normals = load_normal_map(join("Normal_gt.mat"))
    except ImageError as err:
        raise DatasetError(str(err)) from None
    h, w = mask.shape
    if not mask.any():
        _fail(join("mask.png"), "no pixel is on the object (the mask is all zero)")
    if normals.shape[:2] != (h, w):
        _fail(join("Normal_gt.mat"), f"a {normals.shape[1]} x {normals.shape[0]} normal map for a {w} x {h} mask (mask.png)")
    length = np.linalg.norm(normals[mask], axis=1)
    off = np.abs(length - 1)
    if np.any(off > NORMAL_TOLERANCE):
        r, c = np.argwhere(mask)[int(np.argmax(off))]
        _fail(
            join("Normal_gt.mat"),
            f"{int(np.sum(off > NORMAL_TOLERANCE))} normals inside the mask are not unit vectors "
            f"(at row {r}, column {c}: length {length[int(np.argmax(off))]:.6g}; tolerance {NORMAL_TOLERANCE:g})",
        )

    targets = np.empty((len(chosen), h, w, 4), np.float64)
    for k, i in enumerate(chosen):
        codes = read_photograph(join(names[i]), h, w)
        np.divide(codes, float(SATURATED), out=targets[k, :, :, :3])  # exactly k / 65535
        saturated = (codes[:, :, 0] == SATURATED) | (codes[:, :, 1] == SATURATED) | (codes[:, :, 2] == SATURATED)
        targets[k, :, :, 3] = mask & ~saturated
    return PhotometricStereoData(
        folder=folder,
        names=tuple(names[i] for i in chosen),
        indices=tuple(chosen),
        normals=_frozen(normals),
        mask=_frozen(mask),
        light_directions=_frozen(directions[chosen].copy()),
        light_intensities=_frozen(intensities[chosen].copy()),
        targets=_frozen(targets),
    )
