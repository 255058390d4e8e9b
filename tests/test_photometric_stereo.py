"""`pf.photometric_stereo`: recovery of normals and a spatially varying diffuse map
from captures phongfit renders itself (16-bit, saturated highlights, noise), what
it reports instead of inventing, the capture's files and scenes, the Woodham
baseline and the DiLiGenT ball, gradients of the per-pixel model, and bad input
(one line, nothing written)."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _dask_logs import without_shutdown_noise

import phongfit as pf
from phongfit._cli import main
from phongfit.photometric import CaptureError, read_capture, woodham
from phongfit.photometric import _solve as solve_mod
from phongfit.testing import check_gradients, sphere_normals

TRUTH = {"rho_s": [0.5, 0.45, 0.4], "shininess": 60.0}


def _png16(path, codes):
    import imagecodecs

    path.write_bytes(imagecodecs.png_encode(np.ascontiguousarray(codes)))


sphere = sphere_normals


def albedo(h, w):
    """A spatially varying diffuse map: a colour gradient with a darker checker."""
    j, i = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    base = np.stack([0.3 + 0.4 * i / w, 0.5 - 0.2 * j / h, 0.25 + 0.1 * np.ones_like(i)], -1)
    checker = ((i // 6 + j // 6) % 2)[..., None]
    return base * (1 - 0.4 * checker)


def lights(k, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(k, 3)) * [0.45, 0.45, 0.0]
    d[:, 2] = 1.0
    d = np.round(d / np.linalg.norm(d, axis=1, keepdims=True), 4)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e = np.round(rng.uniform(0.8, 1.6, (k, 3)), 4)
    return d, e


def render_capture(normals, mask, rho_d, d, e, truth=TRUTH, noise=0.0, seed=0):
    """Photographs phongfit renders (a normal map with a rho_d map): 16-bit codes,
    clipped at 65535 (the highlights saturate), Gaussian noise before quantisation."""
    h, w = mask.shape
    rng = np.random.default_rng(seed)
    geometry = pf.NormalMap(normals, mask)
    camera = pf.OrthographicCamera(eye=np.array([0.0, 0, 1]), target=np.zeros(3), up=np.array([0.0, 1, 0]),
                                   near=np.array(0.5), far=np.array(1.5), width=w, height=h, height_world=np.array(float(h)))
    material = pf.Material(rho_a=np.array(0.0), rho_d=rho_d, rho_s=np.asarray(truth["rho_s"], float),
                           shininess=np.array(truth["shininess"]))
    out = []
    for dk, ek in zip(d, e):
        light = pf.DirectionalLight(direction=-dk, L_a=np.zeros(3), L_d=ek.copy(), L_s=ek.copy())
        scene = pf.Scene(mesh=geometry, model=np.eye(4), camera=camera, lights=(light,), material=material,
                         background=np.zeros(3), shading="phong", components=("diffuse", "specular"))
        img = np.asarray(pf.render(scene, dtype=np.float64))[..., :3]
        img = img + noise * rng.normal(size=img.shape)
        out.append(np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16))
    return np.stack(out)


def write_folder(root, codes, d, e, mask, normals=None, names=None):
    import imagecodecs
    import scipy.io

    root.mkdir(parents=True, exist_ok=True)
    names = names or [f"{i:03d}.png" for i in range(1, len(codes) + 1)]
    (root / "mask.png").write_bytes(imagecodecs.png_encode(np.where(mask, 255, 0).astype(np.uint8)))
    if normals is not None:
        scipy.io.savemat(root / "Normal_gt.mat", {"Normal_gt": normals})
    np.savetxt(root / "light_directions.txt", d, fmt="%.6f")
    np.savetxt(root / "light_intensities.txt", e, fmt="%.4f")
    (root / "filenames.txt").write_text("".join(f"{n}\n" for n in names))
    for n, c in zip(names, codes):
        _png16(root / n, c)
    return root


def angular(a, b, mask):
    c = np.clip(np.sum(a * b, -1), -1, 1)
    return np.degrees(np.arccos(c))[mask]


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    h, w, k = 36, 44, 20
    normals, mask = sphere(h, w, bumps=0.15)
    rho = albedo(h, w)
    d, e = lights(k)
    codes = render_capture(normals, mask, rho, d, e, noise=2e-4)
    folder = write_folder(tmp_path_factory.mktemp("ps") / "capture", codes, d, e, mask, normals)
    return {"folder": folder, "normals": normals, "mask": mask, "rho_d": rho, "d": d, "e": e, "codes": codes}


@pytest.fixture(scope="module")
def capture(synthetic):
    return pf.photometric_stereo(synthetic["folder"])


def test_recovers_normals_and_the_diffuse_map(synthetic, capture):
    """From 20 noisy 16-bit photographs with saturated highlights: normals to a
    fraction of a degree, rho_d to 1%, the lobe to a few percent. The data are
    Phong, so the fitted diffuse exponent comes out at 1."""
    mask = synthetic["mask"]
    assert int(np.sum(synthetic["codes"] == 65535)) > 0  # some highlights saturate
    np.testing.assert_array_equal(capture.mask, mask)
    err = angular(capture.normals, synthetic["normals"], mask)
    assert np.mean(err) < 0.3 and np.percentile(err, 99) < 1.5, (np.mean(err), np.percentile(err, 99))
    start = angular(capture.start_normals, synthetic["normals"], mask)
    assert np.mean(err) < np.mean(start)  # the refinement improves on the robust start
    rel = np.abs(capture.rho_d[mask] - synthetic["rho_d"][mask]) / synthetic["rho_d"][mask]
    assert np.median(rel) < 0.005 and np.percentile(rel, 99) < 0.03, (np.median(rel), np.percentile(rel, 99))
    np.testing.assert_allclose(capture.rho_s, TRUTH["rho_s"], rtol=0.08)
    np.testing.assert_allclose(capture.shininess, TRUTH["shininess"], rtol=0.08)
    assert abs(capture.diffuse_exponent - 1) < 0.02
    assert capture.fit_seconds > 0 and capture.compile_seconds >= 0
    assert capture.ground_truth is not None  # read, for the report only
    np.testing.assert_allclose(np.nanmean(capture.angular_error()), np.mean(err), rtol=1e-6)


def test_fit_does_not_read_the_ground_truth(synthetic, capture, tmp_path):
    """The same photographs without Normal_gt.mat give the same capture."""
    import shutil

    folder = tmp_path / "no_gt"
    shutil.copytree(synthetic["folder"], folder)
    os.remove(folder / "Normal_gt.mat")
    other = pf.photometric_stereo(folder)
    assert other.ground_truth is None and other.angular_error() is None
    np.testing.assert_array_equal(other.normals, capture.normals)
    np.testing.assert_array_equal(other.rho_d, capture.rho_d)


def test_scenes_render_what_predict_says(synthetic, capture):
    """`pf.render` of `capture.scenes()[k]` (a normal map whose rho_d is a map) is
    `capture.predict` under the same light, and a new light predicts the photograph
    phongfit renders under it."""
    scenes = capture.scenes()
    assert len(scenes) == len(synthetic["d"])
    for k in (0, 7):
        image = np.asarray(pf.render(scenes[k], dtype=np.float64))
        pred = capture.predict(synthetic["d"][k], synthetic["e"][k])
        assert pred.shape == image.shape[:2] + (3,)
        np.testing.assert_allclose(image[..., :3], pred, atol=2e-6)
        np.testing.assert_array_equal(image[..., 3] == 1, capture.mask)
    with pytest.raises(pf.FitError, match="per-pixel map"):  # one line, not a broadcasting error
        pf.fit(scenes[0], image)
    with pytest.raises(pf.SceneError, match="needs normal-map geometry"):
        pf.default_scene().replace(material={"rho_d": np.ones((4, 4, 3))})
    d_new = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    e_new = np.array([1.0, 1.1, 0.9])
    truth = render_capture(synthetic["normals"], synthetic["mask"], synthetic["rho_d"], d_new[None], e_new[None])[0] / 65535
    pred = capture.predict(d_new, e_new)
    used = synthetic["mask"] & np.all(truth < 1, -1)
    rel = np.sqrt(np.sum((pred - truth)[used] ** 2) / np.sum(truth[used] ** 2))
    assert rel < 0.02, rel


def test_pixels_it_cannot_determine_are_reported(synthetic, tmp_path):
    """A pixel saturated in every photograph and a black one get no normal and are
    reported by reason; the rest are fitted as before."""
    codes = synthetic["codes"].copy()
    codes[:, 18, 20] = 65535  # saturated everywhere
    codes[:, 12, 16] = 0  # black
    folder = write_folder(tmp_path / "bad_pixels", codes, synthetic["d"], synthetic["e"], synthetic["mask"])
    cap = pf.photometric_stereo(folder)
    assert cap.status[18, 20] == 1 and cap.status[12, 16] == 2
    assert not cap.mask[18, 20] and not cap.mask[12, 16]
    np.testing.assert_array_equal(cap.normals[18, 20], 0)
    assert np.isnan(cap.residual[18, 20])
    report = cap.report()
    assert report["pixels"]["excluded"] == {"saturated": 1, "dark": 1, "undetermined": 0}
    assert report["pixels"]["fitted"] == int(synthetic["mask"].sum()) - 2


def test_arrays_given_directly(synthetic, capture):
    data = read_capture(synthetic["folder"])
    cap = pf.photometric_stereo(synthetic["codes"], directions=synthetic["d"], intensities=synthetic["e"],
                                mask=synthetic["mask"])
    np.testing.assert_allclose(cap.normals, capture.normals, atol=1e-4)  # the folder holds 6 decimals
    assert data.images.shape == (20, 36, 44, 3)
    half = pf.photometric_stereo(synthetic["folder"], images=list(range(0, 20, 2)))
    assert len(half.names) == 10


def test_woodham_and_the_robust_start(synthetic):
    """Plain least squares on every observation is biased by the attached shadows
    and highlights; the trimmed start is not (much)."""
    mask = synthetic["mask"]
    Y = (synthetic["codes"] / 65535.0)[:, mask].transpose(1, 0, 2)
    plain = angular(woodham(Y, synthetic["d"], synthetic["e"]), synthetic["normals"][mask], np.ones(len(Y), bool))
    cap = pf.photometric_stereo(synthetic["folder"], iterations=0)
    start = angular(cap.normals, synthetic["normals"], mask)
    assert np.mean(start) < 0.5 * np.mean(plain), (np.mean(start), np.mean(plain))


def test_files_and_scene_json(synthetic, capture, tmp_path):
    """The folder section 10 describes; scene.json is a phongfit scene file that
    names the maps and renders the capture under its first light."""
    import imagecodecs

    out = tmp_path / "out"
    paths = capture.save(out)
    assert sorted(os.listdir(out)) == sorted(os.path.basename(p) for p in paths)
    mask = capture.mask
    n = pf.load_image(out / "normals.exr")
    assert n.shape == mask.shape + (3,)
    np.testing.assert_allclose(n[mask], capture.normals[mask], atol=1e-7)
    np.testing.assert_array_equal(n[~mask], 0)
    png = imagecodecs.png_decode((out / "normal.png").read_bytes())
    assert png.dtype == np.uint16 and png.shape == mask.shape + (3,)
    np.testing.assert_allclose(png[mask] / 65535 * 2 - 1, capture.normals[mask], atol=2e-5)
    rho = pf.load_image(out / "albedo.exr")
    np.testing.assert_allclose(rho[mask], capture.rho_d[mask], rtol=1e-6)
    view = imagecodecs.png_decode((out / "albedo.png").read_bytes())
    assert view.dtype == np.uint8
    material = json.loads((out / "material.json").read_text())
    np.testing.assert_allclose(material["rho_s"], capture.rho_s)
    report = json.loads((out / "report.json").read_text())
    assert len(report["image_rmse"]) == len(capture.names) and report["fit_seconds"] == capture.fit_seconds
    assert report["angular_error"]["mean"] < 0.3
    scene = pf.load_scene(out / "scene.json")
    image = np.asarray(pf.render(scene, dtype=np.float64))
    np.testing.assert_allclose(image[..., :3], capture.predict(capture.directions[0], capture.intensities[0]), atol=1e-5)


def test_save_is_all_or_nothing(capture, tmp_path, monkeypatch):
    from phongfit.photometric import _write

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(_write, "report", broken)
    with pytest.raises(RuntimeError):
        capture.save(tmp_path / "never")
    assert os.listdir(tmp_path) == []


def test_cli(synthetic, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["photometric-stereo", str(synthetic["folder"]), "--out", str(out), "--plot", str(tmp_path / "r.png")]) == 0
    assert {"normals.exr", "normal.png", "albedo.exr", "albedo.png", "material.json", "scene.json", "report.json"} == set(os.listdir(out))
    assert (tmp_path / "r.png").stat().st_size > 0
    assert "wrote" in capsys.readouterr().out


# -- the normal field's prior and the skirt ---------------------------------------------


def test_smoothing_is_refused_on_fine_relief(capture):
    """The default smoothing (8 pixels) would flatten the synthetic bumps: the
    median pixel's RSS rises by far more than the tolerance at every width down to
    1 pixel, so no smoothing is applied (the 0.3-degree accuracy above holds)."""
    from phongfit.photometric._capture import SMOOTH_TOLERANCE

    prior = capture.prior
    assert prior["smooth_used"] == 0.0
    assert [t["width"] for t in prior["smooth_tried"]] == [8.0, 4.0, 2.0, 1.0]
    assert all(t["median_rss_rise"] > 10 * SMOOTH_TOLERANCE for t in prior["smooth_tried"])


def test_smoothing_is_kept_on_a_smooth_noisy_surface():
    """A plain sphere under strong noise: a smoothing is kept (4 pixels is refused
    on this small sphere, 2 kept), and its normals are closer to the truth than
    the per-pixel ones."""
    h, w, k = 56, 64, 16
    normals, mask = sphere(h, w)
    d, e = lights(k, seed=4)
    codes = render_capture(normals, mask, np.full((h, w, 3), 0.5), d, e, truth={"rho_s": [0.3] * 3, "shininess": 80.0},
                           noise=6e-3, seed=2)
    kw = dict(directions=d, intensities=e, mask=mask, ground_truth=normals)
    raw = pf.photometric_stereo(codes, smooth=0.0, anchors=False, **kw)
    smoothed = pf.photometric_stereo(codes, smooth=4.0, anchors=False, **kw)
    assert smoothed.prior["smooth_used"] in (2.0, 4.0), smoothed.prior
    e_raw, e_smooth = np.nanmean(raw.angular_error()), np.nanmean(smoothed.angular_error())
    assert e_smooth < 0.95 * e_raw, (e_smooth, e_raw)  # measured: 0.313 against 0.349 degrees


def test_float64_agrees_with_float32(synthetic, capture):
    """The same capture solved in float64: the same decisions of the prior (the
    smoothing refused at every width, the anchors applied), normals within a few
    hundredths of a degree of float32's, finite everywhere."""
    with jax.enable_x64(True):
        c64 = pf.photometric_stereo(synthetic["folder"], dtype=np.float64)
    assert c64.normals.dtype == np.float64 and np.all(np.isfinite(c64.normals)) and np.all(np.isfinite(c64.rho_d))
    assert c64.prior["smooth_used"] == capture.prior["smooth_used"] == 0.0
    assert c64.prior["anchors"]["applied"] and capture.prior["anchors"]["applied"]
    mask = synthetic["mask"]
    assert np.max(angular(c64.normals, capture.normals.astype(np.float64), mask)) < 0.05
    assert np.mean(angular(c64.normals, synthetic["normals"], mask)) < 0.3


def test_highlight_anchors_correct_a_smooth_bias():
    """Normals off by a bias affine in the normal (what a BRDF's departure from the
    model gives): the saturated cores (placed by the true normals) against the
    model's brightest pixels (placed by the biased ones) measure it, and the
    correction removes most of it where the highlights are."""
    from phongfit.photometric._smooth import anchor_correction, highlight_anchors

    truth, mask = sphere(160, 160)
    truth = truth[mask]
    d, _ = lights(24, seed=5)
    xy = truth[:, :2] + np.array([0.004, -0.003]) + truth[:, :2] @ np.array([[0.03, 0.0], [0.01, -0.02]])
    biased = np.concatenate([xy, np.sqrt(np.clip(1 - np.sum(xy**2, 1), 0, 1))[:, None]], 1)
    h = d + [0, 0, 1]
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    saturated = (truth @ h.T > np.cos(np.radians(2.0))).T
    predicted = np.clip(biased @ h.T, 0, 1).T ** 300
    got = highlight_anchors(biased, saturated, predicted, d)
    fixed, info = anchor_correction(biased, got)
    assert info["applied"] and info["anchors"] >= 20
    zone = np.any(truth @ h.T > np.cos(np.radians(5.0)), 1)
    before = angular(biased, truth, zone)
    after = angular(fixed, truth, zone)
    assert np.mean(after) < 0.3 * np.mean(before), (np.mean(after), np.mean(before))
    few = anchor_correction(biased, (got[0][:3], got[1][:3]))
    assert few[1]["applied"] is False and few[0] is biased


def test_gradients_of_the_skirt():
    """The per-pixel residual with the normal stage's second lobe, differentiated
    in its rho_s2 and log s2 (and the normal), in float64."""
    n, Y, w, d, E = _pixel_inputs()
    lights_ = solve_mod._lights(jnp.asarray(d))

    def residual(n, rho_s2, log_s2):
        return solve_mod.pixel_model(n, jnp.asarray(Y), jnp.asarray(w), lights_, jnp.asarray(E), jnp.asarray([0.5, 0.4, 0.3]),
                                     jnp.asarray(60.0), jnp.asarray(1.0), (rho_s2, jnp.exp(log_s2)))[0]

    with jax.enable_x64(True), solve_mod.numerics():
        check_gradients(residual, jnp.asarray(n), jnp.asarray([0.05, 0.04, 0.03]), jnp.log(8.0))


def test_skirt_recovers_a_second_lobe():
    """Photographs with a sharp lobe and a broad one (two renders summed): with
    `skirt`, the normal stage finds the broad lobe (rho_s2 and s2). Its normals
    are not better here (0.48 degrees against 0.16 with one lobe, measured), which
    is why the skirt is off by default (docs/photos.md); they stay accurate."""
    h, w, k = 40, 48, 20
    normals, mask = sphere(h, w)
    d, e = lights(k, seed=6)
    rho = np.full((h, w, 3), 0.4)
    sharp = render_capture(normals, mask, rho, d, e, truth={"rho_s": [0.3] * 3, "shininess": 200.0}).astype(np.float64)
    broad = render_capture(normals, mask, np.zeros((h, w, 3)), d, e, truth={"rho_s": [0.08] * 3, "shininess": 8.0})
    codes = np.clip(sharp + broad, 0, 65535).astype(np.uint16)
    kw = dict(directions=d, intensities=e, mask=mask, ground_truth=normals, smooth=0.0, anchors=False)
    one = pf.photometric_stereo(codes, **kw)
    two = pf.photometric_stereo(codes, skirt=10.0, **kw)
    assert one.skirt is None and two.skirt is not None
    np.testing.assert_allclose(two.skirt["rho_s"], 0.08, rtol=0.3)
    assert 4 < two.skirt["shininess"] < 16, two.skirt
    assert np.nanmean(two.angular_error()) < 0.7 and np.nanmean(one.angular_error()) < 0.3


# -- bad input: one line, exit status 2, nothing written ------------------------------


def _bad_folder(synthetic, tmp_path, **change):
    codes, d, e = synthetic["codes"].copy(), synthetic["d"].copy(), synthetic["e"].copy()
    mask = synthetic["mask"].copy()
    if "codes" in change:
        codes = change["codes"](codes)
    if "d" in change:
        d = change["d"](d)
    if "e" in change:
        e = change["e"](e)
    if "mask" in change:
        mask = change["mask"](mask)
    return write_folder(tmp_path / "bad", codes, d, e, mask)


def _set(a, index, value):
    a[index] = value
    return a


BAD = {
    "fewer than three lights": ({"codes": lambda c: c[:2], "d": lambda d: d[:2], "e": lambda e: e[:2]}, None, "at least 3"),
    "a light below the horizon": ({"d": lambda d: _set(d, 3, [0.6, 0.0, -0.8])}, None, "below the horizon"),
    "counts that disagree": ({"d": lambda d: d[:-1]}, None, "rows, but filenames.txt lists"),
    "an all-black image": ({"codes": lambda c: _set(c, 4, 0)}, None, "black on every pixel"),
    "an all-saturated image": ({"codes": lambda c: _set(c, 5, 65535)}, None, "saturated on every pixel"),
    "a mask that covers nothing": ({"mask": lambda m: np.zeros_like(m)}, None, "all zero"),
    "NaN in light_directions.txt": ({"d": lambda d: _set(d, 2, np.nan)}, None, "not finite"),
    "NaN in light_intensities.txt": ({"e": lambda e: _set(e, 1, np.nan)}, None, "not finite"),
    "a light below the horizon (grazing, z = 0)": ({"d": lambda d: _set(d, 0, [1.0, 0.0, 0.0])}, None, "below the horizon"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_folders(synthetic, tmp_path, capsys, case):
    change, _, words = BAD[case]
    folder = _bad_folder(synthetic, tmp_path, **change)
    with pytest.raises(CaptureError, match=words) as info:
        pf.photometric_stereo(folder)
    assert "\n" not in str(info.value) and isinstance(info.value, pf.DatasetError)
    out = tmp_path / "out"
    assert main(["photometric-stereo", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("phongfit: error:") and words in err[0]
    assert not out.exists()


def test_nan_in_light_files_and_images_of_different_sizes(synthetic, tmp_path):
    folder = write_folder(tmp_path / "nan", synthetic["codes"], synthetic["d"], synthetic["e"], synthetic["mask"])
    text = (folder / "light_directions.txt").read_text().splitlines()
    text[2] = "nan 0 1"
    (folder / "light_directions.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(CaptureError, match="not finite"):
        pf.photometric_stereo(folder)
    folder = write_folder(tmp_path / "sizes", synthetic["codes"], synthetic["d"], synthetic["e"], synthetic["mask"])
    _png16(folder / "002.png", synthetic["codes"][1][:-2])
    with pytest.raises(CaptureError, match="photograph for a"):
        pf.photometric_stereo(folder)
    out = tmp_path / "out"
    assert main(["photometric-stereo", str(folder), "--out", str(out)]) == 2
    assert not out.exists()
    d = synthetic["d"].copy()
    d[0] = np.nan
    with pytest.raises(CaptureError, match="not finite"):
        pf.photometric_stereo(synthetic["codes"], directions=d, intensities=synthetic["e"])
    with pytest.raises(CaptureError, match="lights for"):
        pf.photometric_stereo(synthetic["codes"][:5], directions=synthetic["d"], intensities=synthetic["e"])


@pytest.mark.parametrize("kw, words", [({"smooth": -1.0}, "smooth"), ({"smooth": float("nan")}, "smooth"),
                                       ({"skirt": -2.0}, "skirt"),
                                       ({"skirt": 5.0, "specular": "none"}, "skirt")])
def test_bad_prior_options(synthetic, kw, words):
    with pytest.raises(CaptureError, match=words) as info:
        pf.photometric_stereo(synthetic["codes"], directions=synthetic["d"], intensities=synthetic["e"], **kw)
    assert "\n" not in str(info.value)


# -- gradients of the per-pixel model --------------------------------------------------


def _pixel_inputs():
    rng = np.random.default_rng(1)
    P, K = 3, 6
    d, e = lights(K, seed=3)
    n = rng.normal(size=(3, P)) * [[0.3], [0.3], [0.0]]
    n[2] = 1.0
    Y = rng.uniform(0.05, 0.5, (3, K, P))
    w = np.ones((K, P))
    return n, Y, w, d, e.T[:, :, None]


def test_gradients_of_the_per_pixel_model():
    """The residual the solver minimises, differentiated in the normal (its 2 dof
    and its length), rho_s, log s and the diffuse exponent p, in float64."""
    n, Y, w, d, E = _pixel_inputs()
    lights_ = solve_mod._lights(jnp.asarray(d))

    def residual(n, rho_s, log_s, p):
        return solve_mod.pixel_model(n, jnp.asarray(Y), jnp.asarray(w), lights_, jnp.asarray(E), rho_s, jnp.exp(log_s), p)[0]

    with jax.enable_x64(True), solve_mod.numerics():
        check_gradients(residual, jnp.asarray(n), jnp.asarray([0.5, 0.4, 0.3]), jnp.log(40.0), jnp.asarray(1.1))


def test_no_nan_at_degenerate_pixels():
    """A zero normal, a grazing light (n.d = 0), a lobe exactly at its peak and a
    pixel with no observation: finite values and gradients."""
    d = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    E = np.ones((3, 3, 1))
    n = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, 1.0]])  # zero, +z (peak for d0, grazing for d1)
    Y = np.full((3, 3, 3), 0.2)
    w = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    lights_ = solve_mod._lights(jnp.asarray(d))

    def loss(n, rho_s, log_s, p):
        r = solve_mod.pixel_model(n, jnp.asarray(Y), jnp.asarray(w), lights_, jnp.asarray(E), rho_s, jnp.exp(log_s), p)[0]
        return jnp.sum(r * r)

    with jax.enable_x64(True), solve_mod.numerics():
        args = (jnp.asarray(n), jnp.asarray([0.5, 0.5, 0.5]), jnp.log(1e3), jnp.asarray(1.0))
        value, grads = jax.value_and_grad(loss, argnums=(0, 1, 2, 3))(*args)
        assert np.isfinite(value)
        assert all(np.all(np.isfinite(g)) for g in grads)


# -- the DiLiGenT ball --------------------------------------------------------------


def test_woodham_baseline_on_the_ball(diligent_folder):
    """The benchmark's least-squares baseline (every observation, grey values under
    unit light): about 4.15 degrees from the 48 shared photographs."""
    data = read_capture(diligent_folder)
    mask = data.mask
    Y = data.images[:, mask].transpose(1, 0, 2)
    err = angular(woodham(Y, data.directions, data.intensities), data.ground_truth[mask], np.ones(len(Y), bool))
    assert 4.10 < np.mean(err) < 4.20, np.mean(err)


@pytest.mark.slow
def test_the_ball(diligent_folder):
    """The default (the prior on: smoothing 8 pixels and the highlight anchors):
    mean angular error below 1.4 degrees from the 48 photographs (1.305 measured;
    the issue asks for 1.5). The benchmark in experiments/photometric_stereo.py
    measures it and the time."""
    cap = pf.photometric_stereo(diligent_folder)
    err = cap.angular_error()
    assert np.nanmean(err) < 1.4, np.nanmean(err)
    assert int(cap.mask.sum()) == 15791
    assert cap.prior["smooth_used"] == 8.0 and cap.prior["anchors"]["applied"]


@pytest.mark.slow
def test_the_ball_predicts_lights_it_has_not_seen(diligent_folder):
    """Fitted on the even 24 photographs, the capture predicts the odd 24 better
    than one uniform material fitted on the ground-truth normals (the issue's
    reference, computed here: 0.0693), with the same split and score (0.0637
    measured; 0.105 without the prior)."""
    data = read_capture(diligent_folder)
    fit_ids, test_ids = list(range(0, 48, 2)), list(range(1, 48, 2))
    cap = pf.photometric_stereo(data, images=fit_ids)
    num = den = 0.0
    for i in test_ids:
        used = cap.mask & ~data.saturated[i]
        num += float(np.sum((cap.predict(data.directions[i], data.intensities[i])[used] - data.images[i][used]) ** 2))
        den += float(np.sum(data.images[i][used].astype(np.float64) ** 2))
    held_out = np.sqrt(num / den)
    scenes, targets = pf.load_photometric_stereo(diligent_folder)
    ref = pf.fit([scenes[i] for i in fit_ids], [targets[i] for i in fit_ids])
    num = den = 0.0
    for i in test_ids:
        image = np.asarray(pf.render(scenes[i].replace(material=ref.material)))
        used = targets[i][..., 3] == 1
        num += float(np.sum((image[used, :3] - targets[i][used, :3]) ** 2))
        den += float(np.sum(targets[i][used, :3] ** 2))
    reference = np.sqrt(num / den)
    assert held_out < 0.95 * reference, (held_out, reference)


# -- the tiled fit (phongfit/photometric/_tiles.py) ------------------------------------

NO_PRIOR = {"smooth": 0.0, "anchors": False}


@pytest.fixture(scope="module")
def untiled(synthetic):
    return pf.photometric_stereo(synthetic["folder"], **NO_PRIOR)


def _check_tiled_matches(a, b, synthetic):
    """The tiled capture `b` against the untiled `a` (docs/photos.md's tolerance):
    the same pixels fitted, the same shared parameters (the sample is every pixel
    here), normals within 0.05 degrees at the median and 0.25 at the 99th
    percentile, and at most 0.5% of the pixels more than 1 degree apart (the
    untiled fit moves the shared parameters while the normals converge, the
    tiled one solves every tile with their final values: a pixel near a highlight
    can end in another minimum of its own)."""
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.status, b.status)
    np.testing.assert_allclose(b.rho_s, a.rho_s, rtol=1e-4)
    np.testing.assert_allclose(b.shininess, a.shininess, rtol=1e-4)
    np.testing.assert_allclose(b.diffuse_exponent, a.diffuse_exponent, rtol=1e-5)
    diff = angular(a.normals.astype(np.float64), b.normals.astype(np.float64), a.mask)
    assert np.median(diff) < 0.05 and np.percentile(diff, 99) < 0.25, np.percentile(diff, [50, 99, 100])
    assert np.mean(diff > 1) <= 0.005
    assert angular(b.normals, synthetic["normals"], b.mask).mean() < 0.2
    assert np.all(np.isfinite(b.normals)) and np.all(np.isfinite(b.rho_d))
    # One pixel in another minimum moves a photograph's RMSE: compare the medians.
    assert np.median(b.image_relative_rmse) <= 1.1 * np.median(a.image_relative_rmse)
    # The per-photograph sums the tiles return add up to the score of the whole.
    codes = synthetic["codes"].astype(np.float64)
    scored = b.mask[None] & ~np.any(synthetic["codes"] == 65535, axis=-1)
    err = np.where(scored[..., None], b.predict(synthetic["d"], synthetic["e"]) - codes / 65535, 0)
    np.testing.assert_allclose(b.image_rmse, np.sqrt(np.sum(err**2, (1, 2, 3)) / (3 * scored.sum((1, 2)))), rtol=1e-3)


def test_tiled_matches_untiled(synthetic, untiled, tmp_path):
    tiled = pf.photometric_stereo(synthetic["folder"], tile=300, staging=tmp_path, **NO_PRIOR)
    assert tiled.options["tiles"] == int(np.ceil(synthetic["mask"].sum() / 300)) > 2
    _check_tiled_matches(untiled, tiled, synthetic)
    assert os.listdir(tmp_path) == []  # the staging file is removed


@pytest.mark.slow
def test_tiled_matches_untiled_float64(synthetic):
    with jax.enable_x64(True):
        a = pf.photometric_stereo(synthetic["folder"], dtype=np.float64, **NO_PRIOR)
        b = pf.photometric_stereo(synthetic["folder"], dtype=np.float64, tile=500, **NO_PRIOR)
    assert b.normals.dtype == np.float64
    _check_tiled_matches(a, b, synthetic)


GUARDED_TILES = '''\
import sys

import numpy as np

import phongfit as pf


def main(folder, out, how):
    options = {"smooth": 0.0, "anchors": False, "tile": 400}
    inline = pf.photometric_stereo(folder, **options)
    if how == "client":  # a Client the caller made (threads), passed as the scheduler
        import distributed

        with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                      dashboard_address=None) as c, distributed.Client(c) as client:
            got = pf.photometric_stereo(folder, executor="dask", scheduler=client, **options)
            assert client.status == "running"
    else:  # phongfit's own local cluster
        got = pf.photometric_stereo(folder, executor="dask", workers=1, **options)
        assert got.options["executor"] == "dask"
    np.savez(out, inline_normals=inline.normals, dask_normals=got.normals, inline_rho_d=inline.rho_d,
             dask_rho_d=got.rho_d, inline_mask=inline.mask, dask_mask=got.mask)


if __name__ == "__main__":
    main(*sys.argv[1:])
'''


def _tiles_on_dask(folder, tmp_path, how):
    """The tiles on Dask from a guarded script in a process of its own (the test
    process keeps no Dask scheduler, threads or worker programs), against inline."""
    import subprocess
    import sys

    pytest.importorskip("distributed")
    script = tmp_path / "guarded.py"
    script.write_text(GUARDED_TILES)
    proc = subprocess.run([sys.executable, str(script), str(folder), str(tmp_path / "out.npz"), how], capture_output=True,
                          text=True, cwd=tmp_path, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    assert np.array_equal(out["inline_mask"], out["dask_mask"])
    np.testing.assert_allclose(out["dask_normals"], out["inline_normals"], atol=1e-5)
    np.testing.assert_allclose(out["dask_rho_d"], out["inline_rho_d"], atol=1e-5)


@pytest.mark.slow
def test_tiled_on_dask_matches_inline(synthetic, tmp_path):
    _tiles_on_dask(synthetic["folder"], tmp_path, "local")


def test_tiled_cli(synthetic, tmp_path, capsys):
    out = tmp_path / "tiled"
    assert main(["photometric-stereo", str(synthetic["folder"]), "--out", str(out), "--tile", "300",
                 "--smooth", "0", "--no-anchors"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["options"]["tile"] == 300 and report["options"]["tiles"] == 3
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--tile", "500"], "--smooth 0 --no-anchors"),
    (["--tile", "0", "--smooth", "0", "--no-anchors"], "--tile: must be"),
    (["--executor", "dask"], "need --tile"),
])
def test_tiled_cli_refuses(synthetic, tmp_path, capsys, argv, words):
    out = tmp_path / "never"
    assert main(["photometric-stereo", str(synthetic["folder"]), "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    assert not out.exists()


def test_tiled_refuses_bad_input(synthetic, tmp_path):
    with pytest.raises(CaptureError, match="reads a folder"):
        pf.photometric_stereo(synthetic["codes"], directions=synthetic["d"], intensities=synthetic["e"], tile=100, **NO_PRIOR)
    with pytest.raises(CaptureError, match="executor: unknown"):
        pf.photometric_stereo(synthetic["folder"], tile=100, executor="threads", **NO_PRIOR)
    folder = _bad_folder(synthetic, tmp_path, codes=lambda c: _set(c, 4, 0))
    staging = tmp_path / "staging"
    staging.mkdir()
    with pytest.raises(CaptureError, match="black on every pixel") as info:
        pf.photometric_stereo(folder, tile=100, staging=staging, **NO_PRIOR)
    assert "\n" not in str(info.value)
    assert os.listdir(staging) == []


UNGUARDED_TILES = '''\
# A research script without `if __name__ == "__main__":`.
import sys

import numpy as np

import phongfit as pf

folder, out = sys.argv[1], sys.argv[2]
options = {"smooth": 0.0, "anchors": False, "tile": 150}
inline = pf.photometric_stereo(folder, **options)
on_dask = pf.photometric_stereo(folder, executor="dask", workers=2, **options)
np.savez(out, inline_normals=inline.normals, dask_normals=on_dask.normals, inline_rho_d=inline.rho_d,
         dask_rho_d=on_dask.rho_d, inline_mask=inline.mask, dask_mask=on_dask.mask,
         workers=len(on_dask.options["passes"]["worker_maxrss"]))
'''


@pytest.mark.slow
def test_tiles_on_dask_at_the_top_level_of_a_plain_script(tmp_path):
    """`photometric_stereo(folder, tile=..., executor="dask")` at module level of an
    unguarded script: the local cluster's two workers are programs of their own
    (they never re-run the script) and give the inline capture."""
    import subprocess
    import sys

    pytest.importorskip("distributed")
    h, w = 20, 24
    normals, mask = sphere(h, w, bumps=0.1)
    d, e = lights(8, seed=1)
    folder = write_folder(tmp_path / "capture", render_capture(normals, mask, albedo(h, w), d, e), d, e, mask)
    script = tmp_path / "script.py"
    script.write_text(UNGUARDED_TILES)
    proc = subprocess.run([sys.executable, str(script), str(folder), str(tmp_path / "out.npz")], capture_output=True,
                          text=True, cwd=tmp_path, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    err = without_shutdown_noise(proc.stderr)  # (a worker's heartbeat cut off by the shutdown: dask's own noise)
    assert "Nanny" not in err and "Traceback" not in err, proc.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    assert int(out["workers"]) == 2
    assert out["inline_mask"].sum() > 150 and np.array_equal(out["inline_mask"], out["dask_mask"])
    np.testing.assert_allclose(out["dask_normals"], out["inline_normals"], atol=1e-5)
    np.testing.assert_allclose(out["dask_rho_d"], out["inline_rho_d"], atol=1e-5)


def test_tiles_on_a_client_the_caller_made(synthetic, tmp_path):
    """A `distributed.Client` passed as `scheduler` runs the tiles and stays open."""
    _tiles_on_dask(synthetic["folder"], tmp_path, "client")
