"""Image and mesh files: exact round trips, the sRGB curve's known values,
atomic writes, and meshes read as the file gives them."""

import os
import struct
import sys
import time
import zlib

import numpy as np
import pytest

from phongfit.io import (
    ImageError,
    MeshFileError,
    _image,
    load_image,
    load_mask,
    load_mesh_file,
    load_normal_map,
    save_image,
)


def _rng_image(h=6, w=5, c=4, scale=1.0, seed=0):
    return (np.random.default_rng(seed).random((h, w, c)) * scale).astype(np.float32)


# -- images --------------------------------------------------------------------


@pytest.mark.parametrize("channels", [3, 4])
def test_exr_round_trip_is_exact_in_float32(tmp_path, channels):
    image = _rng_image(c=channels, scale=5.0)  # HDR values survive: float32, not half
    image[0, 0, 0] = 1e-30
    image[1, 1, 1] = 12345.678
    path = tmp_path / "x.exr"
    save_image(path, image)
    back = load_image(path)
    assert back.dtype == np.float32
    assert back.shape == image.shape
    np.testing.assert_array_equal(back, image)


def test_exr_channels_are_R_G_B_A_float32(tmp_path):
    import OpenEXR

    image = _rng_image(h=3, w=2)
    save_image(tmp_path / "x.exr", image)
    with OpenEXR.File(str(tmp_path / "x.exr"), separate_channels=True) as f:
        channels = f.channels()
        assert sorted(channels) == ["A", "B", "G", "R"]
        for i, name in enumerate("RGBA"):
            px = np.asarray(channels[name].pixels)
            assert px.dtype == np.float32
            np.testing.assert_array_equal(px, image[:, :, i])  # row 0 = top row: not flipped


def test_png_srgb_known_values(tmp_path):
    from PIL import Image

    # linear 0.5 -> sRGB 0.7354 -> 187.5 -> 188; the 0.0031308 knee -> 0.04045 -> 10.3 -> 10
    linear = np.array([[[0.5, 0.0031308, 1.0], [0.0, 0.2140, 2.0]]], np.float32)
    save_image(tmp_path / "x.png", linear)
    with Image.open(tmp_path / "x.png") as im:
        assert im.mode == "RGB"
        q = np.asarray(im)
    np.testing.assert_array_equal(q, [[[188, 10, 255], [0, 127, 255]]])  # 0.214 -> 127.47; 2.0 clipped


def test_png_encoding_is_the_piecewise_srgb_curve(tmp_path):
    from PIL import Image

    x = np.linspace(0, 1, 1001)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)  # IEC 61966-2-1
    save_image(tmp_path / "ramp.png", np.repeat(x[None, :, None], 3, axis=2))
    with Image.open(tmp_path / "ramp.png") as im:
        q = np.asarray(im)[0, :, 0]
    np.testing.assert_array_equal(q, np.round(srgb * 255))


def test_png_round_trip_within_one_code_value(tmp_path):
    colour = _image._colour()
    image = _rng_image(h=8, w=9, c=4)
    save_image(tmp_path / "x.png", image)
    back = load_image(tmp_path / "x.png")
    assert back.shape == (8, 9, 4) and back.dtype == np.float32
    enc = lambda x: colour.cctf_encoding(x.astype(np.float64), function="sRGB")  # noqa: E731
    assert np.max(np.abs(enc(back[..., :3]) - enc(image[..., :3]))) <= 0.5 / 255 + 1e-9
    assert np.max(np.abs(back[..., 3] - image[..., 3])) <= 0.5 / 255 + 1e-7  # alpha is linear
    # decoding is colour-science's inverse curve: code 188 -> 0.50289
    save_image(tmp_path / "half.png", np.full((1, 1, 3), 0.5))
    assert load_image(tmp_path / "half.png")[0, 0, 0] == pytest.approx(0.502886, abs=1e-6)


def test_jpeg_and_grey_png_load_as_rgb(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((4, 3, 3), 188, np.uint8)).save(tmp_path / "x.jpg", quality=100)
    jpg = load_image(tmp_path / "x.jpg")
    assert jpg.shape == (4, 3, 3)
    assert np.allclose(jpg, 0.502886, atol=0.01)
    Image.fromarray(np.array([[0, 255]], np.uint8), "L").save(tmp_path / "g.png")
    np.testing.assert_array_equal(load_image(tmp_path / "g.png"), [[[0, 0, 0], [1, 1, 1]]])


def _png16(path, array, filters):
    """A 16-bit PNG with the given filter type on each row (0..4), written by hand."""
    h, w, c = array.shape
    bpp = 2 * c
    data = array.astype(">u2").reshape(h, w * c).view(np.uint8).reshape(h, w * bpp).astype(np.int64)
    out, prev = [], np.zeros(w * bpp, np.int64)
    for y in range(h):
        cur, ftype = data[y], filters[y % len(filters)]
        left = np.concatenate([np.zeros(bpp, np.int64), cur[:-bpp]])
        upleft = np.concatenate([np.zeros(bpp, np.int64), prev[:-bpp]])
        if ftype == 0:
            f = cur
        elif ftype == 1:
            f = cur - left
        elif ftype == 2:
            f = cur - prev
        elif ftype == 3:
            f = cur - (left + prev) // 2
        else:
            p = left + prev - upleft
            pa, pb, pc = abs(p - left), abs(p - prev), abs(p - upleft)
            f = cur - np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, upleft))
        out.append(bytes([ftype]) + (f & 0xFF).astype(np.uint8).tobytes())
        prev = cur

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(b"".join(out))) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_png_16_bit_linear_keeps_all_16_bits(tmp_path, channels):
    """Every filter type, every code: the library decodes the hand-filtered rows exactly."""
    codes = np.random.default_rng(1).integers(0, 65536, (6, 5, channels)).astype(np.uint16)
    codes[0, 0] = 65535
    codes[0, 1] = 0
    _png16(tmp_path / "x.png", codes, filters=[0, 1, 2, 3, 4])
    raw, bits = _image.read_image_codes(tmp_path / "x.png")
    assert bits == 16 and raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, codes)
    back = load_image(tmp_path / "x.png", encoding="linear")
    assert back.shape == (6, 5, 4 if channels in (2, 4) else 3) and back.dtype == np.float32
    colour_codes = codes[..., :3] if channels >= 3 else np.repeat(codes[..., :1], 3, axis=2)
    np.testing.assert_array_equal(np.round(back[..., :3].astype(np.float64) * 65535), colour_codes)
    np.testing.assert_array_equal(back[..., :3], (colour_codes / 65535).astype(np.float32))
    if channels in (2, 4):
        np.testing.assert_array_equal(np.round(back[..., 3].astype(np.float64) * 65535), codes[..., -1])


def test_png_16_bit_srgb_is_the_srgb_curve_on_16_bit_codes(tmp_path):
    codes = np.random.default_rng(2).integers(0, 65536, (4, 3, 4)).astype(np.uint16)
    _png16(tmp_path / "x.png", codes, filters=[4])
    back = load_image(tmp_path / "x.png", encoding="srgb")
    x = codes.astype(np.float64) / 65535
    np.testing.assert_allclose(back[..., :3], _image._srgb_decode(x[..., :3]), rtol=0, atol=1e-7)
    np.testing.assert_allclose(back[..., 3], x[..., 3], rtol=0, atol=1e-7)  # alpha is linear
    # 16-bit steps (1.5e-5) are resolved, unlike an 8-bit reduction
    assert len(np.unique(back[..., 0])) == len(np.unique(codes[..., 0]))


def test_png_16_bit_written_by_the_library_round_trips(tmp_path):
    import imagecodecs

    # every 16-bit code, three times
    codes = np.random.default_rng(6).permutation(np.tile(np.arange(65536, dtype=np.uint16), 3)).reshape(256, 256, 3)
    (tmp_path / "ramp.png").write_bytes(imagecodecs.png_encode(codes))
    back = load_image(tmp_path / "ramp.png", encoding="linear")
    np.testing.assert_array_equal(np.round(back.astype(np.float64) * 65535).astype(np.uint16), codes)


@pytest.mark.parametrize("ext", [".png", ".tif"])
def test_16_bit_file_must_say_its_encoding(tmp_path, ext):
    import imagecodecs
    import tifffile

    path = tmp_path / ("photo" + ext)
    codes = np.full((2, 3, 3), 40000, np.uint16)
    if ext == ".png":
        path.write_bytes(imagecodecs.png_encode(codes))
    else:
        tifffile.imwrite(path, codes, photometric="rgb")
    with pytest.raises(ImageError) as info:
        load_image(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path)) and 'encoding="linear"' in msg and 'encoding="srgb"' in msg
    np.testing.assert_array_equal(load_image(path, encoding="linear"), np.float32(40000 / 65535))


def test_8_bit_files_default_to_srgb_and_can_be_linear(tmp_path):
    from PIL import Image

    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    Image.fromarray(np.stack([codes] * 3, axis=2), "RGB").save(tmp_path / "x.png")
    linear = load_image(tmp_path / "x.png", encoding="linear")
    np.testing.assert_array_equal(linear[..., 0], (codes / 255).astype(np.float32))
    default = load_image(tmp_path / "x.png")
    np.testing.assert_array_equal(default, load_image(tmp_path / "x.png", encoding="srgb"))
    np.testing.assert_allclose(default[..., 0], _image._srgb_decode(codes / 255), rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    "kwargs, channels",
    [
        ({"photometric": "rgb"}, 3),
        ({"photometric": "rgb", "compression": "zlib"}, 3),
        ({"photometric": "rgb", "compression": "lzw"}, 3),
        ({"photometric": "rgb", "planarconfig": "separate"}, 3),
        ({"photometric": "rgb", "extrasamples": ["unassalpha"]}, 4),
        ({"photometric": "minisblack"}, 1),
    ],
)
def test_tiff_16_bit_is_exact(tmp_path, kwargs, channels):
    import tifffile

    codes = np.random.default_rng(3).integers(0, 65536, (7, 6, channels)).astype(np.uint16)
    data = codes[..., 0] if channels == 1 else codes
    if kwargs.get("planarconfig") == "separate":
        data = np.moveaxis(codes, -1, 0)
    tifffile.imwrite(tmp_path / "x.tif", data, **kwargs)
    raw, bits = _image.read_image_codes(tmp_path / "x.tif")
    assert bits == 16
    np.testing.assert_array_equal(raw, codes)
    back = load_image(tmp_path / "x.tif", encoding="linear")
    assert back.shape == (7, 6, 4 if channels == 4 else 3)
    np.testing.assert_array_equal(np.round(back.astype(np.float64) * 65535)[..., : min(channels, 4)], codes if channels > 1 else codes[..., :1])


@pytest.mark.parametrize("photometric", ["miniswhite", "palette", "separated"])
def test_tiff_whose_samples_are_not_grey_or_rgb_is_refused(tmp_path, photometric):
    import tifffile

    shape = {"separated": (3, 4, 4)}.get(photometric, (3, 4))
    kwargs = {"colormap": np.zeros((3, 256), np.uint16)} if photometric == "palette" else {}
    tifffile.imwrite(tmp_path / "x.tif", np.zeros(shape, np.uint8), photometric=photometric, **kwargs)
    with pytest.raises(ImageError, match=rf"x\.tif: a {photometric.upper()} TIFF \(expected grey"):
        load_image(tmp_path / "x.tif")


def test_float_tiff_is_linear(tmp_path):
    import tifffile

    values = np.random.default_rng(4).random((3, 4, 3)).astype(np.float32) * 4
    tifffile.imwrite(tmp_path / "x.tiff", values, photometric="rgb")
    np.testing.assert_array_equal(load_image(tmp_path / "x.tiff"), values)
    with pytest.raises(ImageError, match="linear values"):
        load_image(tmp_path / "x.tiff", encoding="srgb")


def test_linear_files_refuse_srgb_and_bad_encodings_are_refused(tmp_path):
    save_image(tmp_path / "x.exr", _rng_image())
    np.save(tmp_path / "x.npy", _rng_image())
    for name in ("x.exr", "x.npy"):
        with pytest.raises(ImageError, match="linear values"):
            load_image(tmp_path / name, encoding="srgb")
        np.testing.assert_array_equal(load_image(tmp_path / name, encoding="linear"), load_image(tmp_path / name))
    with pytest.raises(ImageError, match="encoding: expected 'srgb' or 'linear'"):
        load_image(tmp_path / "x.exr", encoding="sRGB-ish")


def _photo_png(tmp_path):
    import imagecodecs

    codes = np.random.default_rng(5).integers(0, 65536, (64, 80, 3)).astype(np.uint16)
    data = imagecodecs.png_encode(codes)
    assert data[12:16] == b"IHDR"
    return data


@pytest.mark.parametrize("damage", ["half", "header only", "idat flipped", "no ihdr", "signature only"])
def test_truncated_or_corrupt_16_bit_png_names_the_path(tmp_path, damage):
    data = _photo_png(tmp_path)
    idat = data.index(b"IDAT")
    bad = {
        "half": data[: len(data) // 2],
        "header only": data[:33],
        "idat flipped": data[: idat + 40] + bytes(b ^ 0x5A for b in data[idat + 40 : idat + 400]) + data[idat + 400 :],
        "no ihdr": data[:12] + b"JUNK" + data[16:],
        "signature only": data[:8],
    }[damage]
    path = tmp_path / "broken.png"
    path.write_bytes(bad)
    with pytest.raises(ImageError) as info:
        load_image(path, encoding="linear")
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    assert "cannot read the image" in msg


def test_image_header_claiming_too_many_pixels_is_refused(tmp_path):
    data = bytearray(_photo_png(tmp_path))
    data[16:24] = struct.pack(">II", 100_000, 100_000)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])) & 0xFFFFFFFF)
    (tmp_path / "huge.png").write_bytes(bytes(data))
    with pytest.raises(ImageError, match=r"huge\.png: the header gives 100000 x 100000 pixels, more than the limit"):
        load_image(tmp_path / "huge.png", encoding="linear")


def test_fifo_and_folder_are_refused_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "fifo.png")
    with pytest.raises(ImageError, match=r"fifo\.png: not a regular file"):
        load_image(tmp_path / "fifo.png")
    (tmp_path / "dir.exr").mkdir()
    with pytest.raises(ImageError, match=r"dir\.exr: is a folder"):
        load_image(tmp_path / "dir.exr")


def test_npy_round_trip(tmp_path):
    image = _rng_image(c=3, scale=7.0).astype(np.float64)
    save_image(tmp_path / "x.npy", image)
    raw = np.load(tmp_path / "x.npy")
    assert raw.dtype == np.float32
    np.testing.assert_array_equal(raw, image.astype(np.float32))
    np.testing.assert_array_equal(load_image(tmp_path / "x.npy"), image.astype(np.float32))


@pytest.mark.parametrize("ext", [".exr", ".png", ".npy"])
def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch, ext):
    path = tmp_path / ("x" + ext)
    old = _rng_image(seed=3)
    save_image(path, old)
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_image.os, "replace", boom)
    with pytest.raises(ImageError, match="No space left on device"):
        save_image(path, _rng_image(seed=4))
    assert sorted(os.listdir(tmp_path)) == ["x" + ext]  # no temporary file left behind
    assert path.read_bytes() == before


def test_failed_encode_leaves_nothing(tmp_path, monkeypatch):
    def boom(path, a):
        with open(path, "wb") as f:
            f.write(b"half an image")
        raise RuntimeError("encoder died")

    monkeypatch.setattr(_image, "_write_png", boom)
    with pytest.raises(ImageError, match="encoder died"):
        save_image(tmp_path / "x.png", _rng_image())
    assert os.listdir(tmp_path) == []


def test_unwritable_folder_is_an_image_error(tmp_path):
    with pytest.raises(ImageError, match="cannot write in"):
        save_image(tmp_path / "missing" / "x.png", _rng_image())
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ImageError):
        save_image(blocker / "x.png", _rng_image())


@pytest.mark.parametrize(
    "name, image, match",
    [
        ("x.bmp", np.zeros((2, 2, 3)), "extension '.bmp'"),
        ("x", np.zeros((2, 2, 3)), r"extension \(none\)"),
        ("x.png", np.zeros((2, 2)), "shape"),
        ("x.exr", np.zeros((2, 2, 2)), "shape"),
        ("x.npy", np.zeros((0, 2, 3)), "shape"),
    ],
)
def test_save_refuses_bad_input(tmp_path, name, image, match):
    with pytest.raises(ImageError, match=match):
        save_image(tmp_path / name, image)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("name, content", [("x.png", b"not a png"), ("x.exr", b"\x76\x2f\x31\x01junk"), ("x.jpg", b""), ("x.npy", b"\x93NUMPY junk")])
def test_load_refuses_corrupt_files(tmp_path, name, content):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(ImageError) as info:
        load_image(tmp_path / name)
    assert "\n" not in str(info.value) and name in str(info.value)


def test_load_refuses_missing_and_unknown(tmp_path):
    with pytest.raises(ImageError, match="nope.exr: no such file"):
        load_image(tmp_path / "nope.exr")
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(ImageError, match="extension '.bmp'"):
        load_image(tmp_path / "x.bmp")
    (tmp_path / "x.tif").write_bytes(b"II*\x00")
    with pytest.raises(ImageError, match=r"x\.tif: cannot read the image"):
        load_image(tmp_path / "x.tif")
    np.save(tmp_path / "bad.npy", np.zeros((3, 3)))
    with pytest.raises(ImageError, match="shape"):
        load_image(tmp_path / "bad.npy")


def test_io_import_does_not_load_the_file_libraries():
    import subprocess
    import sys

    heavy = ["OpenEXR", "colour", "cv2", "imagecodecs", "tifffile", "scipy", "plyfile", "trimesh"]
    code = f"import sys, phongfit, phongfit.io, phongfit.datasets; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# -- normal maps and masks -----------------------------------------------------


def _unit_normals(h=5, w=4, seed=7):
    n = np.random.default_rng(seed).normal(size=(h, w, 3))
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def test_normal_map_npy_and_exr(tmp_path):
    n = _unit_normals()
    np.save(tmp_path / "n.npy", n)
    back = load_normal_map(tmp_path / "n.npy")
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, n)
    save_image(tmp_path / "n.exr", n)  # float32 channels R, G, B
    np.testing.assert_array_equal(load_normal_map(tmp_path / "n.exr"), n.astype(np.float32))


def test_normal_map_mat_first_three_channel_array_or_the_named_one(tmp_path):
    import scipy.io

    n, other = _unit_normals(seed=1), _unit_normals(seed=2)
    scipy.io.savemat(tmp_path / "n.mat", {"mask": np.ones((5, 4)), "Normal_gt": n, "other": other})
    np.testing.assert_array_equal(load_normal_map(tmp_path / "n.mat"), n)
    np.testing.assert_array_equal(load_normal_map(tmp_path / "n.mat", variable="other"), other)
    with pytest.raises(ImageError, match=r"n\.mat: no variable 'N' in the MATLAB file \(it has: mask, Normal_gt, other\)"):
        load_normal_map(tmp_path / "n.mat", variable="N")
    with pytest.raises(ImageError, match=r"expected an \(H, W, 3\) normal map, got shape \(5, 4\)"):
        load_normal_map(tmp_path / "n.mat", variable="mask")
    scipy.io.savemat(tmp_path / "flat.mat", {"mask": np.ones((5, 4))})
    with pytest.raises(ImageError, match=r"flat\.mat: no \(H, W, 3\) numeric array in the MATLAB file \(it has: mask \(5, 4\)\)"):
        load_normal_map(tmp_path / "flat.mat")
    (tmp_path / "h5.mat").write_bytes(b"MATLAB 7.3 MAT-file, Platform: x" + b"\0" * 200)
    with pytest.raises(ImageError, match=r"h5\.mat: a MATLAB v7\.3 \(HDF5\) file"):
        load_normal_map(tmp_path / "h5.mat")
    scipy.io.savemat(tmp_path / "cell.mat", {"c": np.array([["a", "b"]], dtype=object)})
    with pytest.raises(ImageError, match=r"cell\.mat: the variable 'c' is not a numeric array"):
        load_normal_map(tmp_path / "cell.mat", variable="c")
    (tmp_path / "junk.mat").write_bytes(b"\0" * 300)
    with pytest.raises(ImageError, match=r"junk\.mat: cannot read the MATLAB file"):
        load_normal_map(tmp_path / "junk.mat")


def test_normal_map_mat_without_scipy_names_the_extra(tmp_path, monkeypatch):
    import scipy.io

    from phongfit._optional import MissingExtra

    scipy.io.savemat(tmp_path / "n.mat", {"n": _unit_normals()})
    monkeypatch.setitem(sys.modules, "scipy.io", None)  # makes `import scipy.io` fail
    with pytest.raises(MissingExtra, match=r"n\.mat: .*pip install 'phongfit\[photo\]'"):
        load_normal_map(tmp_path / "n.mat")


@pytest.mark.parametrize("bits", [8, 16])
def test_normal_map_png_holds_n_plus_one_over_two(tmp_path, bits):
    import imagecodecs

    top = (1 << bits) - 1
    codes = np.random.default_rng(8).integers(0, top + 1, (3, 4, 3)).astype(np.uint8 if bits == 8 else np.uint16)
    (tmp_path / "n.png").write_bytes(imagecodecs.png_encode(codes))
    n = load_normal_map(tmp_path / "n.png")
    np.testing.assert_allclose(n, 2 * codes.astype(np.float64) / top - 1, rtol=0, atol=1e-15)  # no sRGB curve
    assert n.min() >= -1 and n.max() <= 1


def test_normal_map_refusals(tmp_path):
    import imagecodecs

    np.save(tmp_path / "four.npy", np.zeros((3, 4, 4)))
    with pytest.raises(ImageError, match=r"four\.npy: expected an \(H, W, 3\) normal map, got shape \(3, 4, 4\)"):
        load_normal_map(tmp_path / "four.npy")
    bad = _unit_normals()
    bad[1, 2, 0] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(ImageError, match=r"nan\.npy: a normal is not finite"):
        load_normal_map(tmp_path / "nan.npy")
    (tmp_path / "grey.png").write_bytes(imagecodecs.png_encode(np.zeros((3, 4), np.uint8)))
    with pytest.raises(ImageError, match=r"grey\.png: a grey image cannot hold normals"):
        load_normal_map(tmp_path / "grey.png")
    data = (tmp_path / "nan.npy").read_bytes()
    (tmp_path / "forged.npy").write_bytes(data.replace(b"(5, 4, 3)", b"(50000, 40000, 3)"))
    with pytest.raises(ImageError, match=r"forged\.npy: the NPY header claims shape \(50000, 40000, 3\) \(48000000000 bytes\), but the file has \d+ bytes of data"):
        load_normal_map(tmp_path / "forged.npy")
    np.save(tmp_path / "n.npy", _unit_normals())
    with pytest.raises(ImageError, match="applies only to MATLAB"):
        load_normal_map(tmp_path / "n.npy", variable="n")
    with pytest.raises(ImageError, match=r"n\.jpg: cannot read normal maps from images with extension '\.jpg'"):
        load_normal_map(tmp_path / "n.jpg")


def test_mask_is_non_zero_in_any_colour_channel(tmp_path):
    import imagecodecs

    grey = np.array([[0, 1, 255], [0, 0, 7]], np.uint8)
    (tmp_path / "g.png").write_bytes(imagecodecs.png_encode(grey))
    np.testing.assert_array_equal(load_mask(tmp_path / "g.png"), grey != 0)
    rgba = np.zeros((2, 3, 4), np.uint16)
    rgba[0, 0, 1] = 1  # green only
    rgba[1, 2, 3] = 65535  # alpha only: ignored
    (tmp_path / "c.png").write_bytes(imagecodecs.png_encode(rgba))
    m = load_mask(tmp_path / "c.png")
    assert m.dtype == np.bool_ and m.shape == (2, 3)
    np.testing.assert_array_equal(m, [[True, False, False], [False, False, False]])
    np.save(tmp_path / "m.npy", grey.astype(bool))
    np.testing.assert_array_equal(load_mask(tmp_path / "m.npy"), grey != 0)
    np.save(tmp_path / "bad.npy", np.zeros((2, 3, 2)))
    with pytest.raises(ImageError, match=r"bad\.npy: expected an \(H, W\) mask"):
        load_mask(tmp_path / "bad.npy")
    with pytest.raises(ImageError, match=r"nope\.png: no such file"):
        load_mask(tmp_path / "nope.png")


# -- meshes --------------------------------------------------------------------


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


CUBE_OBJ = """# a cube with one normal per side: every corner splits into 3 vertices
v -1 -1 -1
v 1 -1 -1
v 1 1 -1
v -1 1 -1
v -1 -1 1
v 1 -1 1
v 1 1 1
v -1 1 1
vn 0 0 -1
vn 0 0 1
vn 0 -1 0
vn 0 1 0
vn -1 0 0
vn 1 0 0
f 1//1 4//1 3//1 2//1
f 5//2 6//2 7//2 8//2
f 1//3 2//3 6//3 5//3
f 4//4 8//4 7//4 3//4
f 1/1/5 5/1/5 8/1/5 4/1/5
f -7//6 -6//6 -2//6 -3//6
"""


def test_obj_split_corners_one_vertex_per_v_vn_pair(tmp_path):
    positions, faces, normals = load_mesh_file(_write(tmp_path, "cube.obj", CUBE_OBJ))
    assert positions.shape == (24, 3) and normals.shape == (24, 3)  # 8 corners x 3 sides
    assert faces.shape == (12, 3) and faces.dtype == np.int32  # 6 quads, fanned
    # the first pair met for a position keeps the file's index
    np.testing.assert_array_equal(positions[:8], [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]])
    # quads are fanned as (0, 1, 2), (0, 2, 3): the first side's are file indices
    np.testing.assert_array_equal(faces[:2], [[0, 3, 2], [0, 2, 1]])
    # every vertex carries its side's normal: the normal is where its position is extreme
    for p, n in zip(positions, normals, strict=True):
        axis = int(np.argmax(np.abs(n)))
        assert abs(n[axis]) == 1 and np.sign(n[axis]) == np.sign(p[axis])
    # each triangle's three vertices share one normal, that of its face
    tri_n = normals[faces]
    assert np.all(tri_n == tri_n[:, :1])
    e1, e2 = positions[faces[:, 1]] - positions[faces[:, 0]], positions[faces[:, 2]] - positions[faces[:, 0]]
    geometric = np.cross(e1, e2)
    assert np.all(np.einsum("ij,ij->i", geometric, tri_n[:, 0]) < 0) or np.all(
        np.einsum("ij,ij->i", geometric, tri_n[:, 0]) > 0
    )
    # 24 distinct (position, normal) pairs
    assert len({(tuple(p), tuple(n)) for p, n in zip(positions, normals, strict=True)}) == 24


def test_obj_shared_normals_keep_the_file_vertices(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvn 0 0 2\nvn 0 0.6 0.8\nvn 0 0 1\nvn 0 0 1\n"
    text += "f 1//1 2//2 3//3\nf 2//2 4//4 3//3\n"
    positions, faces, normals = load_mesh_file(_write(tmp_path, "q.obj", text))
    assert positions.shape == (4, 3)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [1, 3, 2]])
    np.testing.assert_array_equal(normals, [[0, 0, 2], [0, 0.6, 0.8], [0, 0, 1], [0, 0, 1]])  # the scene normalises


def test_obj_without_normals_returns_none_and_keeps_unused_vertices(tmp_path):
    text = "o thing\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 5 5\nvt 0 0\ns 1\nf 1/1 2/1 3/1\n"
    positions, faces, normals = load_mesh_file(_write(tmp_path, "t.obj", text))
    assert normals is None and positions.shape == (4, 3)
    np.testing.assert_array_equal(faces, [[0, 1, 2]])


def test_obj_pentagon_is_fanned(tmp_path):
    text = "".join(f"v {np.cos(a)} {np.sin(a)} 0\n" for a in np.linspace(0, 2 * np.pi, 5, endpoint=False))
    _, faces, _ = load_mesh_file(_write(tmp_path, "p.obj", text + "f 1 2 3 4 5\n"))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])


def test_obj_scene_uses_file_normals(tmp_path):
    import phongfit as pf

    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 2\nvn 0 0.6 0.8\nvn 0 0 1\nf 1//1 2//2 3//3\n"
    _write(tmp_path, "t.obj", text)
    scene = pf.Scene.from_dict({**pf.default_scene().to_dict(), "mesh": {"path": "t.obj"}}, str(tmp_path))
    np.testing.assert_allclose(scene.mesh.normals, [[0, 0, 1], [0, 0.6, 0.8], [0, 0, 1]])


PLY_NORMALS = """ply
format ascii 1.0
comment a quad and a pentagon with their own normals
element vertex 5
property float x
property float y
property float z
property float nx
property float ny
property float nz
element face 2
property list uchar int vertex_indices
end_header
0 0 0 0 0 1
1 0 0 0 0 1
1 1 0 0 0 1
0 1 0 0 0 1
0.5 2 0 0 0.6 0.8
4 0 1 2 3
5 0 1 2 4 3
"""


def test_ply_with_normals(tmp_path):
    positions, faces, normals = load_mesh_file(_write(tmp_path, "n.ply", PLY_NORMALS))
    assert positions.shape == (5, 3)
    np.testing.assert_allclose(normals[4], [0, 0.6, 0.8], rtol=1e-7)
    np.testing.assert_array_equal(normals[:4], np.tile([0, 0, 1], (4, 1)))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 4], [0, 4, 3]])


def test_binary_ply_with_normals(tmp_path):
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
        + "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    verts = np.array([[0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 1, 0], [0, 1, 0, 1, 0, 0]], "<f4")
    body = verts.tobytes() + struct.pack("<B3i", 3, 0, 1, 2)
    (tmp_path / "b.ply").write_bytes(header.encode() + body)
    positions, faces, normals = load_mesh_file(str(tmp_path / "b.ply"))
    np.testing.assert_array_equal(positions, verts[:, :3])
    np.testing.assert_array_equal(normals, verts[:, 3:])
    np.testing.assert_array_equal(faces, [[0, 1, 2]])


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_quad_and_triangle(tmp_path, order):
    """Face lists of mixed lengths (trimesh's binary reader refuses them)."""
    endian = {"<": "little", ">": "big"}[order]
    header = (
        f"ply\nformat binary_{endian}_endian 1.0\nelement vertex 5\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
        + "element face 2\nproperty list uchar int vertex_indices\nproperty uchar flags\nend_header\n"
    )
    verts = np.array([[0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 1], [1, 1, 0, 0, 0, 1], [0, 1, 0, 0, 0, 1], [0.5, 2, 0, 0, 0.6, 0.8]], order + "f4")
    body = verts.tobytes() + struct.pack(order + "B4iB", 4, 0, 1, 2, 3, 7) + struct.pack(order + "B3iB", 3, 2, 4, 3, 7)
    (tmp_path / "m.ply").write_bytes(header.encode() + body)
    positions, faces, normals = load_mesh_file(str(tmp_path / "m.ply"))
    np.testing.assert_array_equal(positions, verts[:, :3])
    np.testing.assert_array_equal(normals, verts[:, 3:])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [2, 4, 3]])
    (tmp_path / "t.ply").write_bytes(header.encode() + body[:-3])  # truncated
    with pytest.raises(MeshFileError, match="cannot parse the PLY file"):
        load_mesh_file(str(tmp_path / "t.ply"))


def test_ply_without_normals(tmp_path):
    head, body = PLY_NORMALS.split("end_header\n")
    head = head.replace("property float nx\nproperty float ny\nproperty float nz\n", "")
    lines = body.splitlines()
    text = head + "end_header\n" + "\n".join([" ".join(ln.split()[:3]) for ln in lines[:5]] + lines[5:]) + "\n"
    positions, faces, normals = load_mesh_file(_write(tmp_path, "p.ply", text))
    assert normals is None and positions.shape == (5, 3) and faces.shape == (5, 3)


def test_off(tmp_path):
    text = "OFF\n# a square\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n"
    positions, faces, normals = load_mesh_file(_write(tmp_path, "s.off", text))
    assert normals is None
    np.testing.assert_array_equal(positions, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])
    # counts on the header line, and a quad
    positions, faces, _ = load_mesh_file(_write(tmp_path, "q.off", "OFF 4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])


def test_stl_duplicate_positions_are_merged(tmp_path):
    import trimesh

    # a tetrahedron: 4 triangles x 3 corners = 12 STL vertices, 4 distinct
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    stl = trimesh.exchange.stl.export_stl(trimesh.Trimesh(p, f, process=False))
    (tmp_path / "t.stl").write_bytes(stl)
    positions, faces, normals = load_mesh_file(str(tmp_path / "t.stl"))
    assert normals is None
    np.testing.assert_array_equal(positions, p[[0, 2, 1, 3]])  # in order of first appearance
    np.testing.assert_array_equal(positions[faces], p[f])  # every corner where it was
    ascii_stl = trimesh.exchange.stl.export_stl_ascii(trimesh.Trimesh(p, f, process=False))
    positions, faces, _ = load_mesh_file(_write(tmp_path, "a.stl", ascii_stl))
    assert positions.shape == (4, 3) and faces.shape == (4, 3)


@pytest.mark.parametrize(
    "name, text, match",
    [
        ("e.obj", "", "empty"),
        ("e.obj", "# only a comment\n\n", "no vertices"),
        ("n.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
        ("r.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "out of range"),
        ("z.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
        ("vn.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//2 3//1\n", "normal index 2"),
        ("b.obj", "v 0 0 zero\n", "bad vertex"),
        ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "not finite"),
        ("r.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", "out of range"),
        ("t.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n", "claims 3 vertices and 1 faces, but the file has only 2 lines"),
        ("h.off", "3 1 0\n0 0 0\n", "not an OFF"),
        ("g.ply", "ply\nthis is not a header\n", "not a PLY file"),
        ("h.ply", "ply\nformat ascii 1.0\nelement vertex x\nend_header\n", r"bad PLY header \(line 3: "),
        ("p.ply", PLY_NORMALS.split("element face")[0] + "end_header\n" + "0 0 0 0 0 1\n" * 5, "no faces"),
        ("r.ply", PLY_NORMALS.replace("5 0 1 2 4 3", "5 0 1 2 9 3"), "out of range"),
        ("g.stl", "solid x\n garbage\n", "cannot parse|no triangles"),
        ("m.xyz", "1 2 3\n", "unknown mesh format"),
    ],
)
def test_bad_mesh_files(tmp_path, name, text, match):
    path = _write(tmp_path, name, text)
    with pytest.raises(MeshFileError, match=match) as info:
        load_mesh_file(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(f"{path}: ")
    assert info.value.path == path and str(info.value) == f"{path}: {info.value.reason}"


def test_missing_and_folder_mesh(tmp_path):
    with pytest.raises(MeshFileError, match=r"nope\.obj: no such file"):
        load_mesh_file(str(tmp_path / "nope.obj"))
    (tmp_path / "d.obj").mkdir()
    with pytest.raises(MeshFileError, match=r"d\.obj: is a folder"):
        load_mesh_file(str(tmp_path / "d.obj"))
    os.mkfifo(tmp_path / "f.ply")
    with pytest.raises(MeshFileError, match=r"f\.ply: not a regular file"):
        load_mesh_file(str(tmp_path / "f.ply"))


# -- header bombs: refused from the header, before anything is allocated ---------


def _ply_header(fmt, nv, nf, normals=False):
    props = ("x", "y", "z", "nx", "ny", "nz") if normals else ("x", "y", "z")
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {nv}\n"
        + "".join(f"property float {k}\n" for k in props)
        + f"element face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()


def test_ply_claiming_a_billion_vertices_is_refused_at_once(tmp_path):
    body = np.zeros(9, "<f4").tobytes() + struct.pack("<B3i", 3, 0, 1, 2)
    (tmp_path / "bomb.ply").write_bytes(_ply_header("binary_little_endian", 10**9, 1) + body)
    start = time.perf_counter()
    with pytest.raises(MeshFileError) as info:
        load_mesh_file(str(tmp_path / "bomb.ply"))
    assert time.perf_counter() - start < 5  # not a speed test: a guard against reading 12 GB
    assert str(info.value) == (
        f"{tmp_path / 'bomb.ply'}: the PLY header claims 1000000000 vertex records (12000000000 bytes at least), "
        f"but the file has {len(body)} bytes after its header"
    )
    text = _ply_header("ascii", 10**9, 1) + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    (tmp_path / "bomb_ascii.ply").write_bytes(text)
    with pytest.raises(MeshFileError, match=r"bomb_ascii\.ply: the PLY header claims 1000000000 vertex, 1 face records \(one per line\), but the file has 5 lines"):
        load_mesh_file(str(tmp_path / "bomb_ascii.ply"))
    # a face element that needs more bytes than the file has left after the vertices
    body = np.zeros(9, "<f4").tobytes() + struct.pack("<B3i", 3, 0, 1, 2)
    (tmp_path / "faces.ply").write_bytes(_ply_header("binary_little_endian", 3, 10**6) + body)
    with pytest.raises(MeshFileError, match=r"claims 1000000 face records \(1000000 bytes at least\), but the file has 13 bytes"):
        load_mesh_file(str(tmp_path / "faces.ply"))


def test_stl_claiming_four_billion_triangles_is_refused_at_once(tmp_path):
    (tmp_path / "bomb.stl").write_bytes(b"\0" * 80 + struct.pack("<I", 4_000_000_000) + b"\0" * 50)
    with pytest.raises(MeshFileError) as info:
        load_mesh_file(str(tmp_path / "bomb.stl"))
    assert str(info.value) == (
        f"{tmp_path / 'bomb.stl'}: the binary STL header claims 4000000000 triangles "
        "(84 + 50 x 4000000000 = 200000000084 bytes), but the file has 134 bytes"
    )
    (tmp_path / "short.stl").write_bytes(b"\x01\x02")
    with pytest.raises(MeshFileError, match=r"short\.stl: not an STL file"):
        load_mesh_file(str(tmp_path / "short.stl"))


def test_ascii_stl_in_latin_1_needs_no_encoding_guess(tmp_path):
    text = "solid caf\xe9\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n   vertex 0 1 0\n  endloop\n endfacet\nendsolid caf\xe9\n"
    (tmp_path / "l.stl").write_bytes(text.encode("latin-1"))
    positions, faces, normals = load_mesh_file(str(tmp_path / "l.stl"))
    np.testing.assert_array_equal(positions, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(faces, [[0, 1, 2]])


# -- PLY: the file's vertices and normals, as stored -----------------------------


def test_binary_ply_keeps_duplicate_and_unused_vertices_and_their_normals(tmp_path):
    """No merging: two vertices at one position with different normals stay two."""
    verts = np.array(
        [[0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 1], [0, 1, 0, 0, 0, 1], [0, 0, 0, 1, 0, 0], [9, 9, 9, 0, 1, 0]], "<f4"
    )
    faces = np.zeros(2, dtype=[("n", "u1"), ("i", "<i4", 3)])
    faces["n"], faces["i"] = 3, [[0, 1, 2], [3, 2, 1]]
    (tmp_path / "d.ply").write_bytes(_ply_header("binary_little_endian", 5, 2, normals=True) + verts.tobytes() + faces.tobytes())
    positions, f, normals = load_mesh_file(str(tmp_path / "d.ply"))
    np.testing.assert_array_equal(positions, verts[:, :3])
    np.testing.assert_array_equal(normals, verts[:, 3:])
    np.testing.assert_array_equal(f, [[0, 1, 2], [3, 2, 1]])


def test_binary_ply_mixed_polygons_read_with_plyfile_match_the_ascii_file(tmp_path):
    positions_a, faces_a, normals_a = load_mesh_file(_write(tmp_path, "a.ply", PLY_NORMALS))
    verts = np.array([[float(x) for x in ln.split()] for ln in PLY_NORMALS.split("end_header\n")[1].splitlines()[:5]], "<f4")
    body = verts.tobytes() + struct.pack("<B4i", 4, 0, 1, 2, 3) + struct.pack("<B5i", 5, 0, 1, 2, 4, 3)
    (tmp_path / "b.ply").write_bytes(_ply_header("binary_little_endian", 5, 2, normals=True) + body)
    positions_b, faces_b, normals_b = load_mesh_file(str(tmp_path / "b.ply"))
    np.testing.assert_array_equal(positions_a, positions_b)
    np.testing.assert_array_equal(normals_a, normals_b)
    np.testing.assert_array_equal(faces_a, faces_b)


# -- OBJ: the vectorised parser against a corner-by-corner reference -------------


def _reference_obj(text):
    """The contract, corner by corner: one vertex per distinct (v, vn) pair; the
    first pair met for a position keeps its index, the others are appended."""
    from phongfit._geometry import vertex_normals_np

    v, vn, tris = [], [], []
    for line in text.splitlines():
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vn":
            vn.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            poly = []
            for tok in parts[1:]:
                fields = tok.split("/")
                i = int(fields[0])
                vi = i - 1 if i > 0 else len(v) + i
                ni = -1
                if len(fields) >= 3 and fields[2]:
                    j = int(fields[2])
                    ni = j - 1 if j > 0 else len(vn) + j
                poly.append((vi, ni))
            tris += [(poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1)]
    positions = np.array(v)
    tri_v = np.array([[c[0] for c in t] for t in tris])
    if all(c[1] < 0 for t in tris for c in t):
        return positions, tri_v, None
    smooth = vertex_normals_np(positions, tri_v.astype(np.int32))
    slot, index, extra = {}, {}, []
    faces = []
    for t in tris:
        row = []
        for key in t:
            if key not in index:
                if key[0] not in slot:
                    slot[key[0]] = key
                    index[key] = key[0]
                else:
                    index[key] = len(v) + len(extra)
                    extra.append(key)
            row.append(index[key])
        faces.append(row)
    out_p = np.concatenate([positions, positions[[k[0] for k in extra]].reshape(-1, 3)])
    out_n = np.concatenate([smooth, np.zeros((len(extra), 3))])
    for vi, key in slot.items():
        if key[1] >= 0:
            out_n[vi] = vn[key[1]]
    for j, key in enumerate(extra, len(v)):
        out_n[j] = vn[key[1]] if key[1] >= 0 else smooth[key[0]]
    return out_p, np.array(faces), out_n


def _random_obj(seed, forms):
    rng = np.random.default_rng(seed)
    nv, nn = 30, 12
    lines = ["# random mesh", "o thing", "mtllib none.mtl"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in rng.normal(size=(nv, 3))]
    lines += [f"  vn {x:.6f} {y:.6f} {z:.6f}   # indented, with a comment" for x, y, z in rng.normal(size=(nn, 3))]
    lines += ["vt 0.5 0.5", "s 1", "usemtl none"]
    for _ in range(40):
        k = int(rng.integers(3, 7))
        corners = []
        for vi in rng.choice(nv, size=k, replace=False):
            ni = int(rng.integers(nn))
            form = forms[int(rng.integers(len(forms)))]
            a = vi + 1 if rng.random() < 0.7 else vi - nv  # some negative (relative) indices
            b = ni + 1 if rng.random() < 0.7 else ni - nn
            corners.append({"v": f"{a}", "v/vt": f"{a}/1", "v//vn": f"{a}//{b}", "v/vt/vn": f"{a}/1/{b}"}[form])
        lines.append("f " + " ".join(corners))
    return "\r\n".join(lines) + "\r\n"


@pytest.mark.parametrize(
    "seed, forms",
    [(0, ["v//vn"]), (1, ["v/vt/vn"]), (2, ["v"]), (3, ["v/vt"]), (4, ["v", "v//vn", "v/vt/vn", "v/vt"]), (5, ["v//vn", "v"])],
)
def test_obj_vectorised_parser_matches_the_corner_by_corner_contract(tmp_path, seed, forms):
    text = _random_obj(seed, forms)
    positions, faces, normals = load_mesh_file(_write(tmp_path, "r.obj", text))
    ref_p, ref_f, ref_n = _reference_obj(text)
    np.testing.assert_array_equal(positions, ref_p)
    np.testing.assert_array_equal(faces, ref_f)
    if ref_n is None:
        assert normals is None
    else:
        np.testing.assert_allclose(normals, ref_n, rtol=1e-12, atol=1e-15)
    if "v//vn" in forms or "v/vt/vn" in forms:
        assert len(positions) > 30  # some positions met with two normals were split


def test_obj_extra_vertex_numbers_and_empty_normal_fields(tmp_path):
    text = "v 0 0 0 1\nv 1 0 0 0.5 0.2 0.1\nv 0 1 0\nf 1/1/ 2/1/ 3/1/\n"  # w, a colour, empty vn fields
    positions, faces, normals = load_mesh_file(_write(tmp_path, "w.obj", text))
    np.testing.assert_array_equal(positions, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert normals is None
    np.testing.assert_array_equal(faces, [[0, 1, 2]])


@pytest.mark.parametrize(
    "text, match",
    [
        ("v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "line 1: a vertex needs 3 coordinates"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 x 1\nf 1 2 3\n", "line 4: bad normal coordinates"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4: a face needs at least 3 corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", r"line 4: vertex index -4 is out of range \(3 defined\)"),
        ("v 0 0 0\nf 1 2 3\nv 1 0 0\nv 0 1 0\n", r"line 2: vertex index 2 is out of range \(1 defined\)"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "line 4: bad vertex index"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//q\n", "line 5: bad normal index"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//0\n", "line 5: normal index 0"),
    ],
)
def test_obj_errors_name_the_line(tmp_path, text, match):
    path = _write(tmp_path, "e.obj", text)
    with pytest.raises(MeshFileError, match=match) as info:
        load_mesh_file(path)
    assert str(info.value).startswith(f"{path}: line ")


def test_noff_keeps_its_normals(tmp_path):
    text = "NOFF\n4 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n1 1 0 0 0.6 0.8\n0 1 0 0 0 1\n4 0 1 2 3\n"
    positions, faces, normals = load_mesh_file(_write(tmp_path, "n.off", text))
    np.testing.assert_array_equal(normals[2], [0, 0.6, 0.8])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])
