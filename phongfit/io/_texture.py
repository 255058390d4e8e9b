"""Texture files: the texels of a UV texture, linear, in image order (row 0 = the
top row of the file), with the channels the file holds.

- 8- and 16-bit PNG, TIFF and JPEG files are decoded exactly: `"srgb"` through
  colour-science's piecewise sRGB curve, `"linear"` as code / (2^bits - 1).
- EXR, NPY and floating-point TIFF files hold linear values (`"srgb"` is refused).
- An alpha channel is dropped when it is opaque everywhere (editors often write
  one), else refused: phongfit's materials have no coverage.
- Each side at most `MAX_TEXTURE_SIDE` (8192) texels.

Decoding is `phongfit.io._image`'s (the same readers, size checks and one-line
`ImageError`s that begin with the path).
"""

import os

import numpy as np
from jaxtyping import Float64

from .._texture import MAX_TEXTURE_SIDE
from ._image import (
    ENCODINGS,
    ImageError,
    _check_pixels,
    _coded_or_float,
    _exr_channels,
    _load_npy,
    _srgb_decode,
)

__all__ = ["TEXTURE_FORMATS", "load_texture_file"]

TEXTURE_FORMATS = (".png", ".exr", ".tif", ".tiff", ".jpg", ".jpeg", ".npy")
_LINEAR_ONLY = (".exr", ".npy")


def load_texture_file(path, colorspace: str = "srgb") -> Float64[np.ndarray, "H W C"]:
    """Read a texture file.

    **Arguments:**

    - `path`: `.png` / `.tif` / `.tiff` (8- or 16-bit, or float TIFF), `.jpg` /
      `.jpeg` (8-bit), `.exr` (R, G, B, or Y alone) or `.npy` (`(H, W)` or
      `(H, W, C)`).
    - `colorspace`: how the codes of an 8- or 16-bit file map to linear values,
      `"srgb"` or `"linear"`; EXR, NPY and float TIFF files are linear.

    **Returns:** `(H, W, C)` float64 linear texels, row 0 = the top row of the file;
    C = 1 for a grey (or Y) file, 3 for RGB, as stored (an opaque alpha dropped).

    Raises `ImageError` (one line that begins with the path) for an unknown
    extension, a missing, unreadable, oversized or corrupt file, a texture larger
    than 8192 x 8192, a translucent alpha channel, or non-finite values.
    """
    path = os.fspath(path)
    if colorspace not in ENCODINGS:
        raise ImageError(f"colorspace: expected 'srgb' or 'linear', got {colorspace!r}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in TEXTURE_FORMATS:
        shown = repr(ext) if ext else "(none)"
        raise ImageError(f"{path}: cannot read textures with extension {shown} (use one of: {', '.join(TEXTURE_FORMATS)})")
    if ext in _LINEAR_ONLY and colorspace == "srgb":
        raise ImageError(f'{path}: {ext[1:].upper()} files hold linear values; "colorspace": "srgb" applies to 8- and 16-bit files')
    if ext == ".exr":
        a, alpha = _exr_texels(path)
    elif ext == ".npy":
        a = _load_npy(path)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ImageError(f"{path}: expected a numeric array, got dtype {a.dtype}")
        if a.ndim == 2:
            a = a[:, :, None]
        if a.ndim != 3 or 0 in a.shape:
            raise ImageError(f"{path}: expected an (H, W) or (H, W, C) array, got shape {a.shape}")
        a, alpha = a.astype(np.float64), None
    else:
        codes, bits = _coded_or_float(path)
        if bits == 0 and colorspace == "srgb":
            raise ImageError(f'{path}: a floating-point TIFF holds linear values; "colorspace": "srgb" applies to 8- and 16-bit files')
        x = codes.astype(np.float64)
        if bits:
            x /= float((1 << bits) - 1)
        c = x.shape[2]
        a, alpha = (x[:, :, : c - 1], x[:, :, c - 1]) if c in (2, 4) else (x, None)
        if bits and colorspace == "srgb":
            a = _srgb_decode(a)
    _check_pixels(path, a.shape[0], a.shape[1])
    h, w = a.shape[:2]
    if h > MAX_TEXTURE_SIDE or w > MAX_TEXTURE_SIDE:
        raise ImageError(f"{path}: a {w} x {h} texture, larger than the limit of {MAX_TEXTURE_SIDE} x {MAX_TEXTURE_SIDE} texels")
    if alpha is not None and not np.all(alpha == 1):
        raise ImageError(f"{path}: the alpha channel is not opaque everywhere (a texture holds values, not coverage)")
    if not np.all(np.isfinite(a)):
        r, c, _ = np.argwhere(~np.isfinite(a))[0]
        raise ImageError(f"{path}: a texel is not finite (first at row {r}, column {c})")
    return np.ascontiguousarray(a, np.float64)


def _exr_texels(path: str):
    channels = _exr_channels(path)
    if all(c in channels for c in "RGB"):
        planes = [channels[c] for c in "RGB"]
    elif "Y" in channels:
        planes = [channels["Y"]]
    elif len(channels) == 1:  # one channel under any name (a gloss map from a baker)
        planes = list(channels.values())
    else:
        raise ImageError(f"{path}: the EXR file has no R, G, B (or Y) channels (it has: {', '.join(sorted(channels))})")
    alpha = channels.get("A")
    if len({p.shape for p in planes} | ({alpha.shape} if alpha is not None else set())) != 1:
        raise ImageError(f"{path}: the EXR channels differ in size (subsampled channels are not supported)")
    a = np.stack([p.astype(np.float64) for p in planes], axis=2)
    return a, None if alpha is None else alpha.astype(np.float64)
