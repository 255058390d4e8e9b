"""`pf.load_photometric_stereo` and fits of many photographs of one geometry: the
scenes and targets section 8 asks for, recovery from photographs rendered here
(16-bit, with saturated highlights), the geometry prepared once, one stacked batch
whose program does not grow with the number of photographs, and the shared
DiLiGenT photographs when they are there."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf

TRUTH = {"rho_d": [0.55, 0.45, 0.35], "rho_s": [0.6, 0.65, 0.7], "shininess": 40.0}

_fit_mod = importlib.import_module("phongfit.fit._fit")
_model = importlib.import_module("phongfit.fit._model")


def _png16(path, codes):
    import imagecodecs

    path.write_bytes(imagecodecs.png_encode(np.ascontiguousarray(codes)))


def sphere_normals(h, w):
    """A unit sphere filling most of an h x w orthographic view (top row first)."""
    j, i = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    r = 0.45 * min(h, w)
    x, y = (i - w / 2) / r, -(j - h / 2) / r
    mask = x * x + y * y < 1
    n = np.stack([x, y, np.sqrt(np.maximum(1 - x * x - y * y, 0))], -1) * mask[..., None]
    return n, mask


def make_folder(root, h=28, w=36, k=6, truth=TRUTH, seed=0):
    """A DiLiGenT-layout folder whose photographs phongfit renders with `truth`
    (16-bit linear codes, clipped at 65535: the highlights saturate)."""
    import imagecodecs
    import scipy.io

    rng = np.random.default_rng(seed)
    folder = root / "ball"
    folder.mkdir()
    n, mask = sphere_normals(h, w)
    d = rng.normal(size=(k, 3)) * [0.5, 0.5, 0.2]
    d[:, 2] = 1
    d = np.round(d / np.linalg.norm(d, axis=1, keepdims=True), 4)
    intensities = np.round(rng.uniform(0.8, 2.0, (k, 3)), 4)
    names = [f"{i:03d}.png" for i in range(1, 2 * k, 2)]
    (folder / "mask.png").write_bytes(imagecodecs.png_encode(np.where(mask, 255, 0).astype(np.uint8)))
    scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": n})
    np.savetxt(folder / "light_directions.txt", d, fmt="%.4f")
    np.savetxt(folder / "light_intensities.txt", intensities, fmt="%.4f")
    (folder / "filenames.txt").write_text("".join(f"{nm}\n" for nm in names))
    for nm in names:
        _png16(folder / nm, np.zeros((h, w, 3), np.uint16))
    scenes, _ = pf.load_photometric_stereo(folder)
    for nm, sc in zip(names, scenes):
        img = np.asarray(pf.render(sc.replace(material=truth)))[..., :3]
        _png16(folder / nm, np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16))
    return folder, {"normals": n, "mask": mask, "directions": d, "intensities": intensities, "names": names}


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("photometric"))


def test_scenes_and_targets_as_section_8_says(folder):
    path, made = folder
    scenes, targets = pf.load_photometric_stereo(path)
    h, w = made["mask"].shape
    assert len(scenes) == len(targets) == len(made["names"])
    geometry = scenes[0].geometry
    assert isinstance(geometry, pf.NormalMap) and all(s.geometry is geometry for s in scenes)
    np.testing.assert_array_equal(geometry.mask, made["mask"])
    np.testing.assert_allclose(geometry.normals, made["normals"], atol=1e-15)
    for k, (sc, tg) in enumerate(zip(scenes, targets)):
        cam = sc.camera
        assert isinstance(cam, pf.OrthographicCamera) and (cam.width, cam.height) == (w, h)
        np.testing.assert_array_equal(cam.eye, [0, 0, 1])
        np.testing.assert_array_equal(cam.target, [0, 0, 0])
        np.testing.assert_array_equal(cam.up, [0, 1, 0])
        (light,) = sc.lights
        assert isinstance(light, pf.DirectionalLight)
        np.testing.assert_array_equal(light.direction, -made["directions"][k])  # the way the light travels
        np.testing.assert_array_equal(light.L_d, made["intensities"][k])
        np.testing.assert_array_equal(light.L_s, made["intensities"][k])
        np.testing.assert_array_equal(light.L_a, 0)
        assert sc.components == ("diffuse", "specular") and sc.shading == "phong"
        assert np.shape(sc.material.rho_d) == (3,) and np.shape(sc.material.rho_s) == (3,)
        assert tg.shape == (h, w, 4) and tg.dtype == np.float64
        codes = np.round(tg[..., :3] * 65535)
        np.testing.assert_array_equal(tg[..., :3], codes / 65535)
        np.testing.assert_array_equal(tg[..., 3], made["mask"] & ~np.any(codes == 65535, axis=-1))
    assert sum(int(np.sum(made["mask"] & (t[..., 3] == 0))) for t in targets) > 0  # some highlights saturate
    some, _ = pf.load_photometric_stereo(path, images=[2, made["names"][0]])
    np.testing.assert_array_equal(some[0].lights[0].direction, -made["directions"][2])
    np.testing.assert_array_equal(some[1].lights[0].direction, -made["directions"][0])
    # the scene file form of the geometry: the folder's own files
    assert scenes[0].to_dict()["normal_map"] == {"path": str(path / "Normal_gt.mat"), "mask": str(path / "mask.png")}
    again = pf.Scene.from_dict(scenes[3].to_dict())
    np.testing.assert_array_equal(np.asarray(pf.render(again)), np.asarray(pf.render(scenes[3])))


def test_fit_without_free_recovers_the_material(folder):
    """Fitting rho_d, rho_s and s (the parameters of the scenes' components) to the
    16-bit photographs, saturated pixels left out: the quantisation (half a code,
    7.6e-6) is all that separates the fit from the truth."""
    path, made = folder
    scenes, targets = pf.load_photometric_stereo(path)
    res = pf.fit(scenes, targets)
    assert res.free == ["rho_d", "rho_s", "shininess"]
    assert res.converged, res.reason
    np.testing.assert_allclose(res.material["rho_d"], TRUTH["rho_d"], rtol=1e-4)
    np.testing.assert_allclose(res.material["rho_s"], TRUTH["rho_s"], rtol=1e-3)
    np.testing.assert_allclose(res.material["shininess"], TRUTH["shininess"], rtol=1e-3)
    assert res.rmse < 1e-5
    for counts, tg in zip(res.pixels, targets):
        assert counts["used"] == int(np.sum(tg[..., 3] == 1))


def test_geometry_prepared_once_and_one_stacked_batch(folder, monkeypatch):
    """The photographs share the normal map: one raster and one program call for the
    factors of all their lights; the solver gets one batch, and its program has the
    same number of operations for 3 photographs as for 6."""
    path, _ = folder
    scenes, targets = pf.load_photometric_stereo(path)
    calls = []
    real = _model._point_factors

    def counting(parts, *a, **kw):
        calls.append(sum(len(jax.tree.leaves(g)[0]) for g in parts.light_groups))
        return real(parts, *a, **kw)

    monkeypatch.setattr(_model, "_point_factors", counting)
    prepared = _model.prepare_many(scenes, targets, dtype=np.float64)
    assert calls == [len(scenes)]
    data, where = _model.stack_scenes([p[0] for p in prepared])
    assert len(data) == 1 and isinstance(data[0], _model.SceneBatch) and data[0].size == len(scenes)
    assert where == [(0, j) for j in range(len(scenes))]

    from phongfit.fit._params import Params, default_free, parse_free
    from phongfit.fit._varpro import varpro

    fs = parse_free(default_free(scenes), scenes)
    base = Params.of_scene(scenes[0])

    def size(d):
        jaxpr = jax.make_jaxpr(lambda dd, b: varpro(fs, dd, b, 20, 1e-8, 1e-10))(d, base)
        return len(str(jaxpr).splitlines())

    few, _ = _model.stack_scenes([p[0] for p in prepared[:3]])
    assert size(few) == size(data)


def test_batched_fit_equals_the_unstacked_fit(folder, monkeypatch):
    """Stacking is only a layout: the same fit, scene by scene in an unrolled tuple,
    gives the same answer (and the model images of each photograph agree)."""
    path, _ = folder
    scenes, targets = pf.load_photometric_stereo(path, images=[0, 1, 2, 3])
    stacked = pf.fit(scenes, targets)
    monkeypatch.setattr(_fit_mod, "stack_scenes", lambda data: _model.stack_scenes(data, min_batch=10**9))
    unrolled = pf.fit(scenes, targets)
    for key in ("rho_d", "rho_s", "shininess"):
        np.testing.assert_allclose(stacked.material[key], unrolled.material[key], rtol=1e-9)
    assert stacked.iterations == unrolled.iterations
    for a, b in zip(stacked.model_images(), unrolled.model_images()):
        np.testing.assert_allclose(a, b, rtol=1e-9, equal_nan=True)


def test_mixed_sizes_stack_with_padding(folder):
    """Photographs with different numbers of fitted pixels (masks) stack, zero-padded."""
    path, made = folder
    scenes, targets = pf.load_photometric_stereo(path, images=[0, 1, 2])
    masks = [None, made["mask"] & (np.arange(made["mask"].shape[1]) < 20)[None, :], None]
    res = pf.fit(scenes, targets, mask=masks)
    assert res.converged and res.pixels[1]["used"] < res.pixels[0]["used"]
    np.testing.assert_allclose(res.material["shininess"], TRUTH["shininess"], rtol=1e-3)


def test_scenes_of_different_sizes_stack_with_padding(monkeypatch):
    """Two normal maps of different sizes (1024 and 2304 fitted pixels after
    padding) under different lights stack into one batch; the fit equals the
    unstacked one."""
    scenes, targets = [], []
    for (h, w), d in (((28, 36), [0.3, 0.2, 1.0]), ((64, 60), [-0.4, 0.1, 1.0]), ((64, 60), [0.1, -0.5, 1.0])):
        n, mask = sphere_normals(h, w)
        cam = {"projection": "orthographic", "eye": [0, 0, 1], "target": [0, 0, 0], "up": [0, 1, 0],
               "height_world": float(h), "near": 0.5, "far": 1.5, "width": w, "height": h}
        sc = pf.Scene.from_dict({
            "normal_map": {"normals": n.tolist(), "mask": mask.astype(int).tolist()}, "camera": cam,
            "lights": [{"type": "directional", "direction": (-np.asarray(d)).tolist(), "L_d": [1.2, 1.0, 0.9], "L_s": [1.2, 1.0, 0.9]}],
            "material": {"rho_a": 0.0, "rho_d": [0.5] * 3, "rho_s": [0.5] * 3, "shininess": 10.0},
            "components": ["diffuse", "specular"],
        })
        scenes.append(sc)
        targets.append(np.asarray(pf.render(sc.replace(material=TRUTH))))
    prepared = _model.prepare_many(scenes, targets, dtype=np.float64)
    assert {p[0].y.shape[0] for p in prepared} == {1024, 2304}
    data, _ = _model.stack_scenes([p[0] for p in prepared])
    assert len(data) == 1 and data[0].y.shape == (3, 2304, 3)
    stacked = pf.fit(scenes, targets)
    np.testing.assert_allclose(stacked.material["shininess"], TRUTH["shininess"], rtol=1e-8)
    monkeypatch.setattr(_fit_mod, "stack_scenes", lambda data: _model.stack_scenes(data, min_batch=10**9))
    unrolled = pf.fit(scenes, targets)
    for key in ("rho_d", "rho_s", "shininess"):
        np.testing.assert_allclose(stacked.material[key], unrolled.material[key], rtol=1e-9)
    for a, b, t in zip(stacked.model_images(), unrolled.model_images(), targets):
        np.testing.assert_allclose(a, b, rtol=1e-9, equal_nan=True)
        np.testing.assert_allclose(a[np.isfinite(a[..., 0])], t[np.isfinite(a[..., 0]), :3], atol=1e-9)


def test_batch_functions_equal_the_scene_functions(folder):
    """Every model function on a SceneBatch equals the same function on each scene
    (in the scene's own pixel order once `item` undoes the batch's), including
    `shift_target`, which the solvers may use to fit the target minus a reference."""
    path, _ = folder
    scenes, targets = pf.load_photometric_stereo(path, images=[0, 1, 2])
    prepared = _model.prepare_many(scenes, targets, dtype=np.float64)
    sds = [p[0] for p in prepared]
    (batch,), _ = _model.stack_scenes(sds)
    from phongfit.fit._params import Params

    params = jax.tree.map(jnp.asarray, Params.of_scene(scenes[0].replace(material=TRUTH)))
    C = _model.coefficients(batch, params)
    shifted = _model.shift_target(batch, C * 0.5)
    for j, sd in enumerate(sds):
        one = batch.item(j)
        for key in ("y", "B0", "M", "G0", "sw", "logx"):
            np.testing.assert_array_equal(getattr(one, key), getattr(sd, key), err_msg=key)
        np.testing.assert_allclose(_model.residual(batch.item(j), params), _model.residual(sd, params), rtol=1e-12)
        ref = _model.shift_target(sd, _model.coefficients(sd, params) * 0.5)
        for key in ("y", "M", "G0"):
            np.testing.assert_allclose(getattr(shifted.item(j), key), getattr(ref, key), rtol=1e-12, atol=1e-15, err_msg=key)
    r_batch = np.sort(np.asarray(_model.residual(batch, params)))
    r_each = np.sort(np.concatenate([np.asarray(_model.residual(sd, params)) for sd in sds]))
    assert r_batch.shape == r_each.shape  # the same padding here: an order apart, the same numbers
    np.testing.assert_allclose(r_batch, r_each, rtol=1e-12, atol=1e-15)
    s = jnp.asarray(TRUTH["shininess"])
    GB, By = _model.gram(batch, _model.specular_basis(batch, s))
    for j, sd in enumerate(sds):
        gb, by = _model.gram(sd, _model.specular_basis(sd, s))
        np.testing.assert_allclose(GB[j], gb, rtol=1e-11)
        np.testing.assert_allclose(By[j], by, rtol=1e-11)
    assert float(_model.lobe_peak(batch, s)) == max(float(_model.lobe_peak(sd, s)) for sd in sds)


def test_float32_fit(folder):
    path, _ = folder
    scenes, targets = pf.load_photometric_stereo(path)
    res = pf.fit(scenes, targets, dtype=jnp.float32)
    assert res.converged, res.reason
    np.testing.assert_allclose(res.material["rho_d"], TRUTH["rho_d"], rtol=1e-3)
    np.testing.assert_allclose(res.material["shininess"], TRUTH["shininess"], rtol=1e-2)


# -- the shared photographs -----------------------------------------------------------------


@pytest.fixture(scope="module")
def ball(diligent_folder):
    return pf.load_photometric_stereo(diligent_folder)


def _relative_rmse(scenes, targets, material):
    """sqrt(sum d^2 / sum t^2) over the pixels a fit uses (mask, no saturated channel)."""
    import equinox as eqx

    num = den = 0.0
    mat = pf.Material(*(np.asarray(material[k], np.float64) for k in ("rho_a", "rho_d", "rho_s", "shininess")))
    for sc, tg in zip(scenes, targets):
        img = np.asarray(pf.render(eqx.tree_at(lambda s: s.material, sc, mat)))
        use = tg[..., 3] == 1
        num += float(np.sum((img[use, :3] - tg[use, :3]) ** 2))
        den += float(np.sum(tg[use, :3] ** 2))
    return np.sqrt(num / den)


def test_ball_phong_predicts_unseen_lights_better_than_lambert(ball):
    """Fit on the even-numbered half of the shared photographs, predict the odd half:
    the Phong fit's held-out relative RMSE is at least 30% below the Lambertian
    fit's (rho_s = 0) on the same split (docs/photos.md has both directions)."""
    scenes, targets = ball
    assert len(scenes) == 48 and scenes[0].camera.width == 612 and scenes[0].camera.height == 512
    assert int(np.sum(scenes[0].geometry.mask)) == 15791
    fit_i, test_i = list(range(0, 48, 2)), list(range(1, 48, 2))
    pick = lambda xs, ids: [xs[i] for i in ids]  # noqa: E731
    phong = pf.fit(pick(scenes, fit_i), pick(targets, fit_i))
    lamb_scenes = [s.replace(components=["diffuse"]) for s in pick(scenes, fit_i)]
    lambert = pf.fit(lamb_scenes, pick(targets, fit_i))
    assert phong.converged and lambert.converged
    assert lambert.free == ["rho_d"]
    e_phong = _relative_rmse(pick(scenes, test_i), pick(targets, test_i), phong.material)
    e_lamb = _relative_rmse(pick(scenes, test_i), pick(targets, test_i), {**lambert.material, "rho_s": 0.0})
    assert e_phong < 0.7 * e_lamb, (e_phong, e_lamb)
    assert 1 < phong.material["shininess"] < 1e4
