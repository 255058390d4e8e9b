"""Image files: EXR (linear float32), PNG and TIFF (8- or 16-bit), JPEG (read
only), NPY; normal maps (also MATLAB `.mat`) and masks.

Images are `(H, W, 3)` or `(H, W, 4)` linear float, top row first (the public
API's convention: `phongfit.render` already returns top row first, so nothing is
flipped here). Integer-coded files (PNG, TIFF, JPEG) say how their codes map to
linear values with `encoding`: `"srgb"` (colour-science's exact piecewise curve;
the default for 8-bit files) or `"linear"` (code / max); a 16-bit file must say
which (photometric data is linear, a 16-bit picture from an editor is sRGB).
Alpha is always stored linearly.

Codecs (all maintained libraries, imported inside the functions, so that
`import phongfit` loads none of them): imagecodecs' libpng for PNG, read and
written (8 and 16 bits exactly; Pillow reduces 16-bit colour PNGs to 8 bits, so
imagecodecs is the one PNG library of the core install), OpenEXR for EXR;
tifffile for TIFF (`pip install 'phongfit[tiff]'`), Pillow for JPEG
(`phongfit[jpeg]`), scipy.io for `.mat` (`phongfit[photo]`). Every path is read
through `phongfit._files.read_input` (regular files only, size cap), and the
image size is checked from the file's header before anything is decoded.
"""

import contextlib
import io
import os
import struct
import warnings

import numpy as np
from jaxtyping import Bool, Float, Float64

from .._atomic import atomic_path
from .._errors import PhongfitError
from .._files import InputFileError, read_input

__all__ = ["ImageError", "save_image", "load_image", "load_normal_map", "load_mask", "read_image_codes"]

SAVE_FORMATS = (".exr", ".png", ".npy")
CODED_FORMATS = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
LOAD_FORMATS = (".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg", ".npy")
NORMAL_MAP_FORMATS = (".npy", ".exr", ".mat", ".png", ".tif", ".tiff")
MASK_FORMATS = (".png", ".tif", ".tiff", ".npy", ".exr")
ENCODINGS = ("srgb", "linear")

#: The largest image read: 8192 x 8192 pixels (checked from the header, before decoding).
MAX_PIXELS = 1 << 26


class ImageError(PhongfitError, ValueError):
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


def save_image(path, image) -> None:  # image: numpy or JAX; this module imports no JAX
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
    import imagecodecs

    x = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    x = np.clip(x, 0.0, 1.0)
    rgb = _srgb_encode(x[:, :, :3])
    out = np.concatenate([rgb, x[:, :, 3:]], axis=2) if a.shape[2] == 4 else rgb
    q = np.ascontiguousarray(np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8))
    data = imagecodecs.png_encode(q, level=6)
    with open(path, "wb") as f:
        f.write(data)


# -- reading -------------------------------------------------------------------


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


@contextlib.contextmanager
def _decoding(path: str, what: str = "image"):
    """Whatever a decoder raises inside the block becomes one `ImageError` line
    naming the file (a corrupt file, whatever the library says about it)."""
    from .._optional import MissingExtra

    try:
        yield
    except (ImageError, MissingExtra):
        raise
    except Exception as err:  # noqa: BLE001
        raise ImageError(f"{path}: cannot read the {what} ({_first_line(err)})") from None


def _read_bytes(path: str) -> bytes:
    if not os.path.lexists(path):
        raise ImageError(f"{path}: no such file")
    try:
        data = read_input(path, "image")
    except InputFileError as err:
        raise ImageError(str(err)) from None
    if not data:
        raise ImageError(f"{path}: the file is empty")
    return data


def _check_pixels(path: str, h: int, w: int) -> None:
    if h <= 0 or w <= 0:
        raise ImageError(f"{path}: the header gives an empty image ({w} x {h} pixels)")
    if h * w > MAX_PIXELS:
        raise ImageError(f"{path}: the header gives {w} x {h} pixels, more than the limit of {MAX_PIXELS} pixels")


def _check_encoding(encoding) -> None:
    if encoding is not None and encoding not in ENCODINGS:
        raise ImageError(f"encoding: expected 'srgb' or 'linear' (or None), got {encoding!r}")


def read_image_codes(path) -> tuple[np.ndarray, int]:
    """The integer codes of a PNG, TIFF or JPEG file, exactly as stored.

    **Arguments:**

    - `path`: a `.png`, `.tif` / `.tiff` or `.jpg` / `.jpeg` file.

    **Returns:**

    `(codes, bits)`: `(H, W, C)` uint8 or uint16 codes with C = 1 (grey),
    2 (grey and alpha), 3 (RGB) or 4 (RGBA), top row first, and the bit depth
    (8 or 16). The largest code is `2**bits - 1`.

    Raises `ImageError` (one line naming the file) for a missing, oversized,
    truncated or corrupt file, or one whose samples are not 8- or 16-bit
    unsigned integers.
    """
    path = os.fspath(path)
    ext = _ext(path, CODED_FORMATS, "read")
    data = _read_bytes(path)
    with _decoding(path):
        if ext == ".png":
            codes = _decode_png(path, data)
        elif ext in (".tif", ".tiff"):
            codes = _decode_tiff(path, data)
        else:
            codes = _decode_jpeg(path, data)
    return _check_codes(path, codes)


def _check_codes(path: str, codes: np.ndarray) -> tuple[np.ndarray, int]:
    if codes.ndim == 2:
        codes = codes[:, :, None]
    if codes.ndim != 3 or codes.shape[2] not in (1, 2, 3, 4):
        raise ImageError(f"{path}: expected a grey, grey + alpha, RGB or RGBA image, got samples of shape {codes.shape}")
    if codes.dtype == np.uint8:
        return codes, 8
    if codes.dtype == np.uint16:
        return codes, 16
    raise ImageError(f"{path}: samples of type {codes.dtype} (expected 8- or 16-bit unsigned integers)")


def _decode_png(path: str, data: bytes) -> np.ndarray:
    import imagecodecs

    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG file: no PNG signature")
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ValueError("truncated or corrupt PNG file: no IHDR header")
    w, h = struct.unpack(">II", data[16:24])
    _check_pixels(path, h, w)
    return imagecodecs.png_decode(data)


def _decode_tiff(path: str, data: bytes) -> np.ndarray:
    from .._optional import require

    tifffile = require("tifffile", f"{path}: reading TIFF images")
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        if not tif.pages:
            raise ValueError("the TIFF file has no image")
        page = tif.pages.first
        shape = dict(zip(page.axes, page.shape, strict=True))
        _check_pixels(path, shape.get("Y", 0), shape.get("X", 0))
        if set(page.axes) - set("YXS"):
            raise ImageError(f"{path}: a TIFF image with axes {page.axes!r} (expected one plane: Y, X and samples)")
        photometric = tifffile.PHOTOMETRIC(page.photometric)
        rgb_jpeg = photometric == tifffile.PHOTOMETRIC.YCBCR and page.compression == tifffile.COMPRESSION.JPEG
        if photometric not in (tifffile.PHOTOMETRIC.MINISBLACK, tifffile.PHOTOMETRIC.RGB) and not rgb_jpeg:
            raise ImageError(f"{path}: a {photometric.name} TIFF (expected grey (MINISBLACK) or RGB samples)")
        codes = page.asarray()
        if page.axes == "SYX":
            codes = np.moveaxis(codes, 0, -1)
        elif page.axes == "YX":
            codes = codes[:, :, None]
    return codes  # float samples are read as linear values by load_image


def _decode_jpeg(path: str, data: bytes) -> np.ndarray:
    from .._optional import require

    Image = require("PIL.Image", f"{path}: reading JPEG images")

    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG file: no JPEG signature")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow's decompression-bomb warning: checked below
        with Image.open(io.BytesIO(data), formats=["JPEG"]) as im:
            w, h = im.size
            _check_pixels(path, h, w)
            if im.mode not in ("L", "RGB"):
                im = im.convert("RGB")  # CMYK, YCCK
            im.load()
            return np.asarray(im)


def load_image(path, encoding=None) -> Float[np.ndarray, "H W C"]:
    """Read an image as linear float32, top row first.

    **Arguments:**

    - `path`: `.exr` (R, G, B and A if present; or Y), `.png` / `.tif` / `.tiff`
      (8- or 16-bit), `.jpg` / `.jpeg` (8-bit) or `.npy` (`(H, W, 3)` or
      `(H, W, 4)`, values as stored).
    - `encoding`: how the codes of a PNG, TIFF or JPEG file map to linear values:
      `"srgb"` (the piecewise sRGB curve of IEC 61966-2-1, colour-science's) or
      `"linear"` ($x = k / (2^b - 1)$ for code $k$ at $b$ bits). `None` means
      `"srgb"` for 8-bit files; a 16-bit file must say which. EXR, NPY and float
      TIFF files hold linear values: `None` or `"linear"`. Alpha is linear.

    **Returns:**

    `(H, W, 4)` float32 when the file has alpha, else `(H, W, 3)`; grey files
    are repeated into R, G and B. All 16 bits are kept: for a 16-bit code $k$,
    `round(x * 65535) == k`.

    Raises `ImageError` (one line naming the file) for an unknown extension, a
    missing, oversized, truncated or corrupt file, or a 16-bit file without an
    `encoding`.
    """
    path = os.fspath(path)
    _check_encoding(encoding)
    ext = _ext(path, LOAD_FORMATS, "read")
    if ext == ".exr" or ext == ".npy":
        if encoding == "srgb":
            raise ImageError(f"{path}: {ext[1:].upper()} files hold linear values; encoding='srgb' applies to 8- and 16-bit files")
        a = _read_exr(path) if ext == ".exr" else _read_npy(path)
        return np.ascontiguousarray(a, np.float32)
    codes, bits = _coded_or_float(path)
    if bits == 0:  # a float TIFF
        if encoding == "srgb":
            raise ImageError(f"{path}: a floating-point TIFF holds linear values; encoding='srgb' applies to 8- and 16-bit files")
        x = codes.astype(np.float64)
        return np.ascontiguousarray(_to_rgb(x, linear=True), np.float32)
    if encoding is None:
        if bits == 16:
            raise ImageError(
                f'{path}: a 16-bit image: say how it is encoded, with encoding="linear" '
                '(photometric data, raw sensor values) or encoding="srgb"'
            )
        encoding = "srgb"
    x = codes.astype(np.float64) / float((1 << bits) - 1)
    return np.ascontiguousarray(_to_rgb(x, linear=encoding == "linear"), np.float32)


def _coded_or_float(path: str) -> tuple[np.ndarray, int]:
    """Codes and bit depth as `read_image_codes`, or `(values, 0)` for a float TIFF."""
    ext = os.path.splitext(path)[1].lower()
    if ext in (".tif", ".tiff"):
        data = _read_bytes(path)
        with _decoding(path):
            a = _decode_tiff(path, data)
        if np.issubdtype(a.dtype, np.floating):
            if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
                raise ImageError(f"{path}: expected a grey, grey + alpha, RGB or RGBA image, got samples of shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ImageError(f"{path}: a sample is not finite")
            return a, 0
        return _check_codes(path, a)
    return read_image_codes(path)


def _to_rgb(x: np.ndarray, linear: bool) -> np.ndarray:
    """(H, W, C) values in [0, 1] -> (H, W, 3) or (H, W, 4) linear (C: 1 to 4)."""
    c = x.shape[2]
    colour_planes = x[:, :, :3] if c >= 3 else np.repeat(x[:, :, :1], 3, axis=2)
    rgb = colour_planes if linear else _srgb_decode(colour_planes)
    if c in (2, 4):
        return np.concatenate([rgb, x[:, :, -1:]], axis=2)
    return rgb


def _exr_channels(path: str) -> dict:
    import OpenEXR

    data = _read_bytes(path)
    with _decoding(path):
        with OpenEXR.File(io.BytesIO(data), separate_channels=True, header_only=True) as f:
            (x0, y0), (x1, y1) = (np.asarray(v).tolist() for v in f.header()["dataWindow"])
        _check_pixels(path, y1 - y0 + 1, x1 - x0 + 1)
        with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
            return {name: np.asarray(c.pixels) for name, c in f.channels().items()}


def _read_exr(path: str) -> np.ndarray:
    channels = _exr_channels(path)
    names = [c for c in "RGB" if c in channels]
    if names == ["R", "G", "B"]:
        planes = [channels[c] for c in "RGB"]
    elif "Y" in channels:  # luminance only
        planes = [channels["Y"]] * 3
    else:
        raise ImageError(f"{path}: the EXR file has no R, G, B channels (it has: {', '.join(sorted(channels))})")
    if "A" in channels:
        planes.append(channels["A"])
    if len({p.shape for p in planes}) != 1:
        raise ImageError(f"{path}: the EXR channels differ in size (subsampled channels are not supported)")
    return np.stack([p.astype(np.float32) for p in planes], axis=2)


def _load_npy(path: str) -> np.ndarray:
    """An NPY array, after checking the shape its header claims against the
    file's size (numpy's header reader), so a forged shape allocates nothing."""
    from numpy.lib import format as npy

    data = _read_bytes(path)
    stream = io.BytesIO(data)
    with _decoding(path, "array"):
        version = npy.read_magic(stream)
        shape, _, dtype = npy.read_array_header_1_0(stream) if version == (1, 0) else npy.read_array_header_2_0(stream)
        need = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if need > len(data) - stream.tell():
            raise ImageError(f"{path}: the NPY header claims shape {shape} ({need} bytes), but the file has {len(data) - stream.tell()} bytes of data")
        return np.load(io.BytesIO(data), allow_pickle=False)


def _read_npy(path: str) -> np.ndarray:
    a = _load_npy(path)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or 0 in a.shape:
        raise ImageError(f"{path}: expected an (H, W, 3) or (H, W, 4) array, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ImageError(f"{path}: expected a numeric array, got dtype {a.dtype}")
    return a.astype(np.float32)


# -- normal maps and masks -------------------------------------------------------


def load_normal_map(path, variable=None) -> Float64[np.ndarray, "H W 3"]:
    """Read a per-pixel normal map, top row first.

    **Arguments:**

    - `path`: `.npy` (an `(H, W, 3)` array), `.exr` (channels R, G, B, or X, Y,
      Z), `.mat` (MATLAB v5 / v7: the variable named `variable`, else the first
      `(H, W, 3)` array in the file; needs scipy, `pip install 'phongfit[photo]'`)
      or an 8- or 16-bit `.png` / `.tif` whose RGB codes $k$ hold
      $(n + 1) / 2$: $n = 2 k / (2^b - 1) - 1$ (no sRGB curve).
    - `variable`: for `.mat` files only, the name of the variable to read.

    **Returns:**

    `(H, W, 3)` float64, as stored: not normalised (pixels outside the object's
    mask often hold zeros), but every value finite.

    Raises `ImageError` (one line naming the file) for a missing, oversized or
    corrupt file, a wrong shape or a non-finite value; `MissingExtra` for a
    `.mat` file without scipy.
    """
    path = os.fspath(path)
    ext = _ext(path, NORMAL_MAP_FORMATS, "read normal maps from")
    if variable is not None and ext != ".mat":
        raise ImageError(f"{path}: variable={variable!r} applies only to MATLAB .mat files")
    if ext == ".npy":
        a = _load_npy(path)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ImageError(f"{path}: expected a numeric array, got dtype {a.dtype}")
    elif ext == ".exr":
        channels = _exr_channels(path)
        for names in ("RGB", "XYZ"):
            if all(c in channels for c in names):
                a = np.stack([channels[c] for c in names], axis=2)
                break
        else:
            raise ImageError(f"{path}: the EXR file has no R, G, B (or X, Y, Z) channels (it has: {', '.join(sorted(channels))})")
    elif ext == ".mat":
        a = _read_mat(path, variable)
    else:
        codes, bits = read_image_codes(path)
        if codes.shape[2] < 3:
            raise ImageError(f"{path}: a grey image cannot hold normals (expected RGB codes holding (n + 1) / 2)")
        a = codes[:, :, :3].astype(np.float64) * (2.0 / ((1 << bits) - 1)) - 1.0
    if a.ndim != 3 or a.shape[2] != 3 or 0 in a.shape:
        raise ImageError(f"{path}: expected an (H, W, 3) normal map, got shape {a.shape}")
    _check_pixels(path, a.shape[0], a.shape[1])
    a = np.ascontiguousarray(a, np.float64)
    if not np.all(np.isfinite(a)):
        raise ImageError(f"{path}: a normal is not finite")
    return a


def _read_mat(path: str, variable) -> np.ndarray:
    try:
        import scipy.io
    except ImportError as err:
        from .._optional import MissingExtra

        raise MissingExtra(f"{path}: reading MATLAB .mat files needs scipy ({err}); install it with: pip install 'phongfit[photo]'") from None
    data = _read_bytes(path)
    if data[:19] == b"MATLAB 7.3 MAT-file" or data[:8] == b"\x89HDF\r\n\x1a\n":
        raise ImageError(f"{path}: a MATLAB v7.3 (HDF5) file; save it with save(..., '-v7') to read it here")
    numeric = ("double", "single", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64")
    try:
        # the variables' names, shapes and classes from their headers (compressed
        # variables are not inflated), so that only the one wanted is loaded
        listing = scipy.io.whosmat(io.BytesIO(data))
    except Exception as err:  # noqa: BLE001
        raise ImageError(f"{path}: cannot read the MATLAB file ({_first_line(err)})") from None
    shapes = {name: (tuple(shape), cls) for name, shape, cls in listing}
    if variable is not None:
        if variable not in shapes:
            raise ImageError(f"{path}: no variable {variable!r} in the MATLAB file (it has: {', '.join(shapes) or 'none'})")
        if shapes[variable][1] not in numeric:
            raise ImageError(f"{path}: the variable {variable!r} is not a numeric array (MATLAB class {shapes[variable][1]})")
        name = variable
    else:
        name = next((k for k, (shape, cls) in shapes.items() if len(shape) == 3 and shape[2] == 3 and cls in numeric), None)
        if name is None:
            shown = ", ".join(f"{k} {shape}" for k, (shape, _) in shapes.items()) or "none"
            raise ImageError(f"{path}: no (H, W, 3) numeric array in the MATLAB file (it has: {shown})")
    shape = shapes[name][0]
    if len(shape) == 3:
        _check_pixels(path, shape[0], shape[1])
    elif int(np.prod(shape, dtype=object)) > 3 * MAX_PIXELS:
        raise ImageError(f"{path}: the variable {name!r} has shape {shape}, more than a normal map of {MAX_PIXELS} pixels")
    try:
        a = scipy.io.loadmat(io.BytesIO(data), variable_names=[name], squeeze_me=False, mat_dtype=False)[name]
    except Exception as err:  # noqa: BLE001
        raise ImageError(f"{path}: cannot read the MATLAB file ({_first_line(err)})") from None
    return np.asarray(a)


def load_mask(path) -> Bool[np.ndarray, "H W"]:
    """Read a mask: the pixels where any colour channel is non-zero.

    **Arguments:**

    - `path`: `.png` / `.tif` (8- or 16-bit grey or colour; alpha is ignored),
      `.npy` (an `(H, W)` or `(H, W, C)` numeric or boolean array) or `.exr`
      (R, G, B or Y).

    **Returns:**

    `(H, W)` bool, top row first.

    Raises `ImageError` (one line naming the file) for a missing, oversized or
    corrupt file or a wrong shape.
    """
    path = os.fspath(path)
    ext = _ext(path, MASK_FORMATS, "read masks from")
    if ext == ".npy":
        a = _load_npy(path)
        if a.ndim == 3 and a.shape[2] in (1, 3):
            pass
        elif a.ndim == 2:
            a = a[:, :, None]
        else:
            raise ImageError(f"{path}: expected an (H, W) mask, got shape {a.shape}")
        if not (a.dtype == np.bool_ or np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ImageError(f"{path}: expected a numeric or boolean mask, got dtype {a.dtype}")
    elif ext == ".exr":
        a = _read_exr(path)[:, :, :3]
    else:
        codes, _ = read_image_codes(path)
        a = codes[:, :, : (3 if codes.shape[2] >= 3 else 1)]
    if 0 in a.shape:
        raise ImageError(f"{path}: an empty mask (shape {a.shape[:2]})")
    _check_pixels(path, a.shape[0], a.shape[1])
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise ImageError(f"{path}: a mask value is not finite")
    return np.ascontiguousarray(np.any(a != 0, axis=2))
