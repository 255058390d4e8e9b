"""Photometric-stereo folders (DiLiGenT layout): the shared photographs when
they are there, and small folders built here for the exact values and the
refusals."""

import os

import numpy as np
import pytest

from phongfit.datasets import DatasetError, PhotometricStereoData, read_photometric_stereo


@pytest.fixture(scope="module")
def ball(diligent_folder):
    return diligent_folder, read_photometric_stereo(diligent_folder)


# -- the shared photographs ------------------------------------------------------


def test_ball_reads_every_photograph_in_file_order(ball):
    folder, data = ball
    with open(os.path.join(folder, "filenames.txt")) as f:
        names = [ln.strip() for ln in f if ln.strip()]
    assert isinstance(data, PhotometricStereoData)
    assert data.names == tuple(names) and data.indices == tuple(range(len(names)))
    k = len(names)
    h, w = data.mask.shape
    assert data.targets.shape == (k, h, w, 4) and data.targets.dtype == np.float64
    assert data.normals.shape == (h, w, 3) and data.mask.dtype == np.bool_
    np.testing.assert_array_equal(data.light_directions, np.loadtxt(os.path.join(folder, "light_directions.txt")))
    np.testing.assert_array_equal(data.light_intensities, np.loadtxt(os.path.join(folder, "light_intensities.txt")))
    for a in (data.targets, data.normals, data.mask, data.light_directions, data.light_intensities):
        assert not a.flags.writeable


def test_ball_targets_are_the_16_bit_codes_over_65535(ball):
    from PIL import Image

    folder, data = ball
    rgb = data.targets[..., :3]
    codes = np.round(rgb * 65535)
    np.testing.assert_array_equal(rgb, codes / 65535)  # whole codes, no sRGB curve
    assert rgb.min() >= 0 and rgb.max() <= 1
    for k in (0, len(data.names) // 2, len(data.names) - 1):
        # an independent decoder: Pillow reduces 16-bit PNGs to their high byte
        with Image.open(os.path.join(folder, data.names[k])) as im:
            high = np.asarray(im.convert("RGB"))
        np.testing.assert_array_equal(codes[k].astype(np.uint16) >> 8, high)
        assert len(np.unique(codes[k][data.mask])) > 256  # all 16 bits, not 8


def test_ball_alpha_leaves_out_saturated_and_background_pixels(ball):
    _, data = ball
    saturated = np.any(data.targets[..., :3] == 1.0, axis=3)
    np.testing.assert_array_equal(data.targets[..., 3], (data.mask & ~saturated).astype(np.float64))
    per_photo = np.sum(saturated & data.mask, axis=(1, 2))
    assert np.sum(per_photo > 0) >= len(data.names) // 2  # "the highlights saturate a few pixels in most images"
    assert np.all(per_photo < 0.01 * data.mask.sum())


def test_ball_normals_and_lights_agree_with_the_photographs(ball):
    """The conventions line up: brightness / intensity follows max(n . l, 0)
    (l towards the light, y up, row 0 the top); flipping y breaks it."""
    _, data = ball
    length = np.linalg.norm(data.normals[data.mask], axis=1)
    np.testing.assert_allclose(length, 1, atol=1e-6)
    assert np.all(data.normals[~data.mask] == 0)
    n = data.normals[data.mask]
    correct, flipped = [], []
    for k in range(len(data.names)):
        t = data.targets[k][data.mask]
        use = t[:, 3] > 0
        y = (t[:, :3] / data.light_intensities[k]).mean(axis=1)[use]
        correct.append(np.corrcoef(y, np.maximum(n @ data.light_directions[k], 0)[use])[0, 1])
        flipped.append(np.corrcoef(y, np.maximum((n * [1, -1, 1]) @ data.light_directions[k], 0)[use])[0, 1])
    assert min(correct) > 0.9
    assert min(flipped) < 0.5


def test_ball_images_by_index_and_name_in_the_order_given(ball):
    folder, data = ball
    some = read_photometric_stereo(folder, images=[5, data.names[0], np.int64(2)])
    assert some.indices == (5, 0, 2) and some.names == (data.names[5], data.names[0], data.names[2])
    np.testing.assert_array_equal(some.targets, data.targets[[5, 0, 2]])
    np.testing.assert_array_equal(some.light_directions, data.light_directions[[5, 0, 2]])
    np.testing.assert_array_equal(some.light_intensities, data.light_intensities[[5, 0, 2]])


def test_ball_bad_choices_name_filenames_txt(ball):
    folder, data = ball
    names_txt = os.path.join(folder, "filenames.txt")
    for images, words in [
        ([len(data.names)], f"images[0] = {len(data.names)} is out of range"),
        ([0, "nope.png"], "images[1] = 'nope.png' is not listed"),
        ([1, 1], f"images[1]: {data.names[1]} is chosen twice"),
        ([True], "images[0]: expected an index or a file name"),
        ("001.png", "images: expected a list"),
        ([], "no photograph chosen"),
    ]:
        with pytest.raises(DatasetError) as info:
            read_photometric_stereo(folder, images=images)
        assert str(info.value).startswith(f"{names_txt}: ") and words in str(info.value), str(info.value)


# -- small folders built here ------------------------------------------------------


def _png(path, codes):
    import imagecodecs

    path.write_bytes(imagecodecs.png_encode(np.ascontiguousarray(codes)))


def _folder(root, h=4, w=5, k=3, seed=0):
    """A valid DiLiGenT-layout folder; returns its path and what it holds."""
    import scipy.io

    rng = np.random.default_rng(seed)
    folder = root / "capture"
    folder.mkdir()
    mask = np.ones((h, w), bool)
    mask[0, 0] = mask[h - 1, w - 1] = False
    n = rng.normal(size=(h, w, 3))
    n[..., 2] = np.abs(n[..., 2])
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    n[~mask] = 0
    lights = rng.normal(size=(k, 3))
    lights[:, 2] = np.abs(lights[:, 2])
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    lights = np.round(lights, 4)
    intensities = np.round(rng.uniform(0.3, 3.0, (k, 3)), 4)
    names = [f"{i:03d}.png" for i in range(1, 2 * k, 2)]
    photos = rng.integers(0, 65535, (k, h, w, 3)).astype(np.uint16)
    photos[0, 1, 1, 2] = 65535  # one saturated channel on the mask
    photos[1, 0, 0, :] = 65535  # saturated, off the mask
    _png(folder / "mask.png", np.where(mask, 255, 0).astype(np.uint8))
    scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": n})
    np.savetxt(folder / "light_directions.txt", lights, fmt="%.4f")
    np.savetxt(folder / "light_intensities.txt", intensities, fmt="%.4f")
    (folder / "filenames.txt").write_text("".join(f"{nm}\n" for nm in names))
    for nm, p in zip(names, photos, strict=True):
        _png(folder / nm, p)
    return folder, {"mask": mask, "normals": n, "lights": lights, "intensities": intensities, "names": names, "photos": photos}


def test_small_folder_exact_values(tmp_path):
    folder, made = _folder(tmp_path)
    data = read_photometric_stereo(folder)
    np.testing.assert_array_equal(data.mask, made["mask"])
    np.testing.assert_array_equal(data.normals, made["normals"])
    np.testing.assert_array_equal(data.light_directions, made["lights"])
    np.testing.assert_array_equal(data.light_intensities, made["intensities"])
    assert data.names == tuple(made["names"])
    np.testing.assert_array_equal(data.targets[..., :3], made["photos"] / 65535)
    alpha = np.broadcast_to(made["mask"], (3, 4, 5)).astype(np.float64).copy()
    alpha[0, 1, 1] = 0  # one channel saturated
    np.testing.assert_array_equal(data.targets[..., 3], alpha)


def _edit(folder, made, case):
    """Break `folder` as `case` says; returns the file the refusal must name and words it must say."""
    h, w = made["mask"].shape
    if case.startswith("missing "):
        name = case.split()[1]
        os.remove(folder / name)
        return name, ""
    if case == "fewer directions":
        np.savetxt(folder / "light_directions.txt", made["lights"][:-1], fmt="%.4f")
        return "light_directions.txt", "2 rows, but filenames.txt lists 3 photographs"
    if case == "more intensities":
        np.savetxt(folder / "light_intensities.txt", np.vstack([made["intensities"], [[1, 1, 1]]]), fmt="%.4f")
        return "light_intensities.txt", "4 rows, but filenames.txt lists 3 photographs"
    if case == "two numbers":
        (folder / "light_intensities.txt").write_text("1 1 1\n1 1\n1 1 1\n")
        return "light_intensities.txt", "line 2: expected 3 numbers, got 2"
    if case == "not a number":
        (folder / "light_directions.txt").write_text("0 0 1\n0 0 one\n0 0 1\n")
        return "light_directions.txt", "line 2: not a number"
    if case == "not unit light":
        (folder / "light_directions.txt").write_text("0 0 1\n0 0 1.01\n0 0 1\n")
        return "light_directions.txt", "row 2 is not a unit vector"
    if case == "negative intensity":
        (folder / "light_intensities.txt").write_text("1 1 1\n1 -1 1\n1 1 1\n")
        return "light_intensities.txt", "row 2: a negative intensity"
    if case == "bad name":
        (folder / "filenames.txt").write_text("001.png\n../003.png\n005.png\n")
        return "filenames.txt", "'../003.png' is not a file name in the folder"
    if case == "empty filenames":
        (folder / "filenames.txt").write_text("\n\n")
        return "filenames.txt", "lists no photographs"
    if case == "normal map size":
        import scipy.io

        scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": made["normals"][:, :-1]})
        return "Normal_gt.mat", f"a {w - 1} x {h} normal map for a {w} x {h} mask"
    if case == "non-unit normal":
        import scipy.io

        n = made["normals"].copy()
        n[2, 3] *= 1.001
        scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": n})
        return "Normal_gt.mat", "1 normals inside the mask are not unit vectors (at row 2, column 3: length 1.001"
    if case == "empty mask":
        _png(folder / "mask.png", np.zeros((h, w), np.uint8))
        return "mask.png", "the mask is all zero"
    if case == "photo size":
        _png(folder / "003.png", made["photos"][1][:-1])
        return "003.png", f"a {w} x {h - 1} photograph for a {w} x {h} mask"
    if case == "8-bit photo":
        _png(folder / "005.png", (made["photos"][2] >> 8).astype(np.uint8))
        return "005.png", "a 8-bit RGB image (expected a 16-bit RGB photograph)"
    if case == "grey photo":
        _png(folder / "005.png", made["photos"][2][..., 0])
        return "005.png", "a 16-bit grey image"
    if case == "corrupt photo":
        data = (folder / "001.png").read_bytes()
        (folder / "001.png").write_bytes(data[: len(data) // 2])
        return "001.png", "cannot read the image"
    raise AssertionError(case)


CASES = [
    "missing filenames.txt", "missing light_directions.txt", "missing light_intensities.txt",
    "missing mask.png", "missing Normal_gt.mat", "missing 003.png",
    "fewer directions", "more intensities", "two numbers", "not a number", "not unit light",
    "negative intensity", "bad name", "empty filenames", "normal map size", "non-unit normal",
    "empty mask", "photo size", "8-bit photo", "grey photo", "corrupt photo",
]  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_bad_folder_is_refused_with_one_line_naming_the_file(tmp_path, case):
    folder, made = _folder(tmp_path)
    name, words = _edit(folder, made, case)
    with pytest.raises(DatasetError) as info:
        read_photometric_stereo(folder)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{folder / name}: ") and words in msg, msg


def test_non_unit_normals_off_the_mask_are_accepted(tmp_path):
    import scipy.io

    folder, made = _folder(tmp_path)
    n = made["normals"].copy()
    n[0, 0] = [5, 5, 5]  # off the mask: not looked at
    scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": n})
    np.testing.assert_array_equal(read_photometric_stereo(folder).normals, n)


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match=r"nowhere: no such folder"):
        read_photometric_stereo(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match=r"file: not a folder"):
        read_photometric_stereo(tmp_path / "file")


def test_reader_uses_no_jax():
    """The reader and the modules it imports import no JAX at module level
    (only the standard library and numpy; the decoders are imported inside
    functions)."""
    import ast

    import phongfit._atomic
    import phongfit._errors
    import phongfit._files
    import phongfit._signals
    import phongfit.datasets._diligent
    import phongfit.io._image

    for mod in (phongfit.datasets._diligent, phongfit.io._image, phongfit._files, phongfit._atomic, phongfit._signals,
                phongfit._errors):
        with open(mod.__file__) as f:
            tree = ast.parse(f.read())
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        names = {a.name.split(".")[0] for n in top if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module.split(".")[0] for n in top if isinstance(n, ast.ImportFrom) and n.level == 0}
        stdlib = {"os", "io", "stat", "struct", "warnings", "contextlib", "tempfile", "dataclasses", "select", "signal", "sys", "threading", "time"}
        # jaxtyping's dtype classes (Float64[np.ndarray, ...]) import no JAX; only its Array does.
        assert names <= stdlib | {"numpy", "jaxtyping"}, (mod.__name__, names)
        assert all(a.name != "Array" for n in top if isinstance(n, ast.ImportFrom) and n.module == "jaxtyping" for a in n.names)
        # `from .x import y` names x; `from . import y` names y.
        relative = {n.module or a.name for n in top if isinstance(n, ast.ImportFrom) and n.level > 0 for a in n.names}
        assert relative <= {"_errors", "_files", "_atomic", "_signals", "io._image"}, (mod.__name__, relative)
