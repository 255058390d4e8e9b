"""Image files: EXR (linear float32), PNG (8-bit sRGB), JPEG (read only), NPY.

Images are `(H, W, 3)` or `(H, W, 4)` linear float, top row first (the public
API's convention: `phongfit.render` already returns top row first, so nothing is
flipped here). sRGB is only an encoding for 8- and 16-bit files, done with
colour-science's exact piecewise curve; alpha is stored linearly.

OpenEXR and colour-science are imported inside the functions: `import phongfit`
needs neither.
"""

import os
import struct
import warnings
import zlib

import numpy as np

from .._atomic import atomic_path

__all__ = ["ImageError", "save_image", "load_image"]

SAVE_FORMATS = (".exr", ".png", ".npy")
LOAD_FORMATS = (".exr", ".png", ".jpg", ".jpeg", ".npy")


class ImageError(ValueError):
    """An image cannot be written or read (one line)."""


def _colour():
    """colour-science, imported with its import-time warnings (optional
    dependencies it does not find) silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def _srgb_encode(x: np.ndarray) -> np.ndarray:
    colour = _colour()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(colour.cctf_encoding(x, function="sRGB"), np.float64)


def _srgb_decode(x: np.ndarray) -> np.ndarray:
    colour = _colour()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(colour.cctf_decoding(x, function="sRGB"), np.float64)


def _ext(path: str, allowed, verb: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in allowed:
        shown = repr(ext) if ext else "(none)"
        raise ImageError(f"{path}: cannot {verb} images with extension {shown} (use one of: {', '.join(allowed)})")
    return ext


def _check_image(image, path) -> np.ndarray:
    try:
        a = np.asarray(image)
    except Exception as err:  # noqa: BLE001
        raise ImageError(f"{path}: not an array ({type(err).__name__})") from None
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ImageError(f"{path}: expected an (H, W, 3) or (H, W, 4) image, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ImageError(f"{path}: expected a numeric image, got dtype {a.dtype}")
    return a.astype(np.float32)


def save_image(path, image) -> None:
    """Write an image, whole or not at all.

    **Arguments:**

    - `path`: `.exr` (channels R, G, B and A, linear float32), `.png` (8-bit sRGB,
      alpha stored linearly) or `.npy` (float32, as given).
    - `image`: `(H, W, 3)` or `(H, W, 4)` linear float, top row first.

    The file is written to a temporary file in the same folder and renamed; on
    any failure the temporary file is removed and `ImageError` is raised.
    """
    path = os.fspath(path)
    ext = _ext(path, SAVE_FORMATS, "write")
    a = _check_image(image, path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        why = "no such folder" if not os.path.isdir(folder) else "permission denied"
        raise ImageError(f"{path}: cannot write in {folder} ({why})")
    try:
        with atomic_path(path, ext) as tmp:
            if ext == ".exr":
                _write_exr(tmp, a)
            elif ext == ".png":
                _write_png(tmp, a)
            else:
                with open(tmp, "wb") as f:
                    np.save(f, a, allow_pickle=False)
    except BaseException as err:
        if isinstance(err, ImageError):
            raise
        if not isinstance(err, Exception):
            raise  # KeyboardInterrupt and friends
        msg = getattr(err, "strerror", None) or (str(err).splitlines() or [type(err).__name__])[0]
        raise ImageError(f"{path}: cannot write the image ({msg})") from None


def _write_exr(path: str, a: np.ndarray) -> None:
    import OpenEXR

    channels = {name: np.ascontiguousarray(a[:, :, i]) for i, name in enumerate("RGBA"[: a.shape[2]])}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(path)


def _write_png(path: str, a: np.ndarray) -> None:
    from PIL import Image

    x = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    x = np.clip(x, 0.0, 1.0)
    rgb = _srgb_encode(x[:, :, :3])
    out = np.concatenate([rgb, x[:, :, 3:]], axis=2) if a.shape[2] == 4 else rgb
    q = np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)
    Image.fromarray(q, "RGBA" if a.shape[2] == 4 else "RGB").save(path, format="PNG")


def load_image(path) -> np.ndarray:
    """Read an image as linear float32, top row first.

    **Arguments:**

    - `path`: `.exr` (R, G, B and A if present), `.png` / `.jpg` / `.jpeg` (8- or
      16-bit sRGB, decoded to linear; alpha as value / max) or `.npy`.

    **Returns:**

    `(H, W, 4)` float32 when the file has alpha, else `(H, W, 3)`.

    Raises `ImageError` (one line) for an unknown extension or a missing or
    corrupt file.
    """
    path = os.fspath(path)
    ext = _ext(path, LOAD_FORMATS, "read")
    if not os.path.isfile(path):
        raise ImageError(f"{path}: no such file" if not os.path.exists(path) else f"{path}: not a file")
    try:
        if ext == ".exr":
            a = _read_exr(path)
        elif ext == ".npy":
            a = _read_npy(path)
        else:
            a = _read_pillow(path)
    except ImageError:
        raise
    except Exception as err:  # noqa: BLE001 -- a corrupt file, whatever the reader says
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ImageError(f"{path}: cannot read the image ({msg})") from None
    return np.ascontiguousarray(a, np.float32)


def _read_exr(path: str) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(path, separate_channels=True) as f:
        channels = {name: np.asarray(c.pixels) for name, c in f.channels().items()}
    names = [c for c in "RGB" if c in channels]
    if names == ["R", "G", "B"]:
        planes = [channels[c] for c in "RGB"]
    elif "Y" in channels:  # luminance only
        planes = [channels["Y"]] * 3
    else:
        raise ImageError(f"{path}: the EXR file has no R, G, B channels (it has: {', '.join(sorted(channels))})")
    if "A" in channels:
        planes.append(channels["A"])
    shapes = {p.shape for p in planes}
    if len(shapes) != 1:
        raise ImageError(f"{path}: the EXR channels differ in size (subsampled channels are not supported)")
    return np.stack([p.astype(np.float32) for p in planes], axis=2)


def _read_npy(path: str) -> np.ndarray:
    a = np.load(path, allow_pickle=False)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or 0 in a.shape:
        raise ImageError(f"{path}: expected an (H, W, 3) or (H, W, 4) array, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ImageError(f"{path}: expected a numeric array, got dtype {a.dtype}")
    return a.astype(np.float32)


def _read_pillow(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        mode = im.mode
        if mode in ("RGB", "RGBA", "LA") and im.format == "PNG" and _png_bit_depth(path) == 16:
            data = _read_png16(path)  # pillow reduces 16-bit colour PNGs to 8 bits
            maxval = 65535.0
        elif mode in ("I;16", "I;16B", "I;16L", "I"):
            data = np.asarray(im).astype(np.float64)[:, :, None]
            maxval = 65535.0
        else:
            if mode not in ("RGB", "RGBA", "L", "LA"):
                im = im.convert("RGBA" if ("A" in mode or "transparency" in im.info) else "RGB")
            data = np.asarray(im)
            if data.ndim == 2:
                data = data[:, :, None]
            maxval = 255.0
    x = data.astype(np.float64) / maxval
    c = x.shape[2]
    colour_planes = x[:, :, :3] if c >= 3 else np.repeat(x[:, :, :1], 3, axis=2)
    rgb = _srgb_decode(colour_planes)
    if c in (2, 4):
        return np.concatenate([rgb, x[:, :, -1:]], axis=2)
    return rgb


# -- 16-bit colour PNG (pillow has no 16-bit RGB mode) ------------------------


def _png_chunks(data: bytes):
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ImageError("not a PNG file")
    pos = 8
    while pos + 8 <= len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        yield kind, data[pos + 8 : pos + 8 + n]
        pos += 12 + n
        if kind == b"IEND":
            return


def _png_bit_depth(path: str) -> int:
    with open(path, "rb") as f:
        head = f.read(26)
    return head[24] if len(head) >= 26 and head[12:16] == b"IHDR" else 8


def _read_png16(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        data = f.read()
    idat = []
    for kind, body in _png_chunks(data):
        if kind == b"IHDR":
            w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
    channels = {2: 3, 6: 4, 4: 2, 0: 1}.get(ctype)
    if depth != 16 or channels is None:
        raise ImageError(f"unsupported PNG (bit depth {depth}, colour type {ctype})")
    if interlace:
        raise ImageError("interlaced 16-bit PNG files are not supported")
    bpp = 2 * channels
    stride = w * bpp
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    if raw.size < h * (stride + 1):
        raise ImageError("truncated PNG data")
    rows = raw[: h * (stride + 1)].reshape(h, stride + 1)
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int64)
    for y in range(h):
        ftype, line = rows[y, 0], rows[y, 1:].astype(np.int64)
        if ftype == 0:
            cur = line
        elif ftype == 1:  # Sub: a running sum along each byte lane
            cur = np.cumsum(line.reshape(w, bpp), axis=0).ravel() & 0xFF
        elif ftype == 2:  # Up
            cur = (line + prev) & 0xFF
        elif ftype in (3, 4):  # Average, Paeth: sequential along the row
            cur = line.copy()
            up = prev
            for i in range(0, stride, bpp):
                a = cur[i - bpp : i] if i else np.zeros(bpp, np.int64)
                b = up[i : i + bpp]
                if ftype == 3:
                    pred = (a + b) >> 1
                else:
                    c = up[i - bpp : i] if i else np.zeros(bpp, np.int64)
                    p = a + b - c
                    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
                    pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
                cur[i : i + bpp] = (cur[i : i + bpp] + pred) & 0xFF
        else:
            raise ImageError(f"bad PNG filter type {ftype}")
        out[y] = cur
        prev = cur
    return out.view(">u2").reshape(h, w, channels).astype(np.float64)
