"""`pf.fit(..., free=[..., "normal_map"])`: a mesh's tangent-space normal map fitted
beside its rho_d texture (phongfit/fit/_texnormal.py; docs/textures.md, "Fitting a
normal map"): the map's Jacobian against finite differences, the texels recovered
from phongfit's own renders, the fit saved, and the refusals."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from test_texture_fit import _lit_views, _texels

import phongfit as pf
from phongfit._texture import Texture
from phongfit.fit import _texnormal


def _bumps(h, w):
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    n = np.stack([0.3 * np.sin(2 * np.pi * 2 * x), 0.3 * np.cos(2 * np.pi * 3 * y), np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _with_map(scene, normal):
    m = scene.mesh
    return scene.replace(mesh=pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=Texture(normal)))


def _views(n, size, albedo, normal, shading="phong"):
    """`test_texture_fit._lit_views` (n cameras around a uv sphere, 3 point lights one
    at a time each) with a normal map on one shared mesh, rho_a the value 0.2."""
    out = _lit_views(n, size, albedo, np.full((1, 1, 1), 0.2))
    mesh = _with_map(out[0], normal).mesh
    return [s.replace(mesh=mesh, material={"rho_d": Texture(albedo), "rho_a": 0.2}, shading=shading) for s in out]


def _starts(scenes, albedo_shape, normal_shape):
    flat = np.tile([0.0, 0.0, 1.0], normal_shape[:2] + (1,))
    mesh = _with_map(scenes[0], flat).mesh
    return [s.replace(mesh=mesh, material={"rho_d": Texture(np.full(albedo_shape, 0.3))}) for s in scenes]


def _angles(a, b):
    return np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0))


@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_the_map_jacobian_is_the_finite_difference_of_the_rss(shading):
    """`_Map.gram`'s gradient J^T r, in the map texels' (a, b) and the rho_d texels,
    against central differences of the RSS (float64), away from the start."""
    albedo, normal = _texels(4, 8, seed=2), _bumps(4, 8)
    scenes = _views(1, 24, albedo, normal, shading)
    targets = [np.asarray(pf.render(s, dtype=jnp.float64)) for s in scenes]
    starts = _starts(scenes, albedo.shape, normal.shape)
    views = [_texnormal._View(s, t, None, None, "target") for s, t in zip(starts, targets)]
    prob = _texnormal._Map(views, starts, starts[0].mesh.normal_map, jnp.float64)
    rng = np.random.default_rng(0)
    theta = prob.theta0 + rng.normal(0, 0.2, prob.theta0.shape)
    mats = prob.with_albedo([s.material for s in starts], np.full(albedo.size, 0.4) + rng.normal(0, 0.05, albedo.size))
    _, g, rss = prob.gram(theta, prob.scenes_at(theta, mats))
    assert rss > 1e-3
    seen = np.flatnonzero(np.abs(g) > 1e-3 * np.abs(g).max())
    x = np.asarray(mats[0]["rho_d"].texels).reshape(-1)
    checked = 0
    for k in seen[:: max(len(seen) // 12, 1)]:
        def rss_at(dk, k=k):
            th, xx = theta.reshape(-1).copy(), x.copy()
            if k < 2 * prob.T:
                th[k] += dk
            else:
                xx[k - 2 * prob.T] += dk
            th = th.reshape(theta.shape)
            return prob.rss(prob.scenes_at(th, prob.with_albedo(mats, xx)))

        h = 1e-6
        fd = (rss_at(h) - rss_at(-h)) / (2 * h)
        np.testing.assert_allclose(2 * g[k], fd, rtol=1e-5, atol=1e-8 * np.abs(g).max())
        checked += 1
    assert checked >= 10 and (seen < 2 * prob.T).any() and (seen >= 2 * prob.T).any()


@pytest.fixture(scope="module")
def fitted():
    albedo, normal = _texels(8, 16, seed=2), _bumps(8, 16)
    scenes = _views(3, 40, albedo, normal)
    targets = [np.asarray(pf.render(s, dtype=jnp.float64)) for s in scenes]
    starts = _starts(scenes, albedo.shape, normal.shape)
    r = pf.fit(starts, targets, free=["rho_d", "normal_map"], dtype=jnp.float64,
               truth={"rho_d": albedo, "normal_map": Texture(normal), "rho_s": 0.4})
    return albedo, normal, scenes, targets, starts, r


@pytest.mark.slow
def test_the_normal_map_and_the_rho_d_texture_are_recovered_from_renders(fitted):
    """From 3 cameras x 3 lights of a bumpy, textured sphere, a flat start map and a
    grey start albedo: the determined normal texels to 1e-2 degrees at the median
    and 0.5 degrees at the 90th percentile (a few beside the unseen ones settle
    elsewhere), the rho_d texels determined in both to 1e-2 relative RMS; the
    undetermined are reported with inf standard errors and lean at most
    atan(MAX_TILT); a fit of rho_d alone, with the flat map, is far off."""
    albedo, normal, scenes, targets, starts, r = fitted
    assert r.converged and "normal_map" in r.free
    info = r.textures["normal_map"]
    det = ~info["undetermined_map"]
    assert info["determined"] == det.sum() > 0.45 * det.size
    ang = np.degrees(_angles(r.normal_map, normal))
    assert np.median(ang[det]) < 1e-2 and np.percentile(ang[det], 90) < 0.5
    assert (r.normal_map[..., 2] >= np.cos(np.arctan(_texnormal.MAX_TILT)) - 1e-12).all()
    se = r.standard_errors["normal_map"][..., 0]
    assert np.isinf(se[~det]).all() and np.isfinite(se[det]).all()
    both = det & ~r.textures["rho_d"]["undetermined_map"]
    fit_d = np.asarray(r.material["rho_d"])
    assert np.sqrt(np.mean((fit_d[both] - albedo[both]) ** 2) / np.mean(albedo[both] ** 2)) < 1e-2
    flat_fit = pf.fit(starts, targets, free=["rho_d"], dtype=jnp.float64, truth=scenes[0])
    assert flat_fit.rmse > 10 * r.rmse
    # truth=: each texture's errors over its determined texels, and the largest of them
    chord = np.linalg.norm(r.normal_map - normal, axis=-1)[det]
    assert r.textures["normal_map"]["truth_max_rel"] == pytest.approx(chord.max(), rel=1e-12)
    own = ~r.textures["rho_d"]["undetermined_map"]
    assert r.textures["rho_d"]["truth_rel_rms"] == pytest.approx(
        np.linalg.norm(fit_d[own] - albedo[own]) / np.linalg.norm(albedo[own]), rel=1e-12)
    assert r.param_error == max(r.textures[k]["truth_max_rel"] for k in ("rho_d", "normal_map"))
    assert r.truth == {"rho_d": {"shape": [8, 16, 3]}, "normal_map": {"shape": [8, 16, 3]}}  # (rho_s: not free)
    assert flat_fit.param_error == flat_fit.textures["rho_d"]["truth_max_rel"] > 10 * r.textures["rho_d"]["truth_max_rel"]
    # the result's model images are the renders of its scenes
    np.testing.assert_allclose(np.linalg.norm(r.normal_map, axis=-1), 1.0, rtol=1e-12)
    assert isinstance(r.texture("normal_map"), Texture)


@pytest.mark.slow
def test_save_writes_the_fitted_normal_map_and_a_scene_that_renders_the_fit(fitted, tmp_path):
    *_, r = fitted
    paths = r.save(tmp_path / "out")
    with open(paths["result"]) as f:
        data = json.load(f)
    assert data["normal_map"]["texture"] == "normal_map.exr" and "normal_map" not in data["material"]
    scene = pf.load_scene(paths["scene"])
    back = np.asarray(scene.mesh.normal_map.texels)
    np.testing.assert_allclose(back, r.normal_map, atol=1e-6)  # (EXR float32)
    model = r.model_images()[0]
    image = np.asarray(pf.render(scene, dtype=jnp.float64))[..., :3]
    used = np.isfinite(model[..., 0])
    np.testing.assert_allclose(image[used], model[used], atol=2e-6)
    for name in ("normal_map_se.exr", "normal_map_undetermined.png"):
        assert (tmp_path / "out" / name).exists()


@pytest.mark.slow
def test_the_smoothness_prior_fills_the_normals_no_view_determines_from_their_neighbours():
    """A map of one tilt everywhere, a flat start, 2 cameras x 3 lights: without the
    prior the texels no view determines stay near the flat start; with
    `texture_smoothness` they are filled from their neighbours, towards the tilt, and
    reported as filled, while the determined ones keep their accuracy."""
    albedo = np.full((8, 16, 3), 0.5)
    tilt = np.array([0.25, -0.15, 1.0]) / np.linalg.norm([0.25, -0.15, 1.0])
    normal = np.tile(tilt, (8, 16, 1))
    scenes = _views(2, 32, albedo, normal)
    targets = [np.asarray(pf.render(s, dtype=jnp.float64)) for s in scenes]
    starts = _starts(scenes, albedo.shape, normal.shape)
    plain = pf.fit(starts, targets, free=["rho_d", "normal_map"], dtype=jnp.float64)
    prior = pf.fit(starts, targets, free=["rho_d", "normal_map"], dtype=jnp.float64, texture_smoothness=1e-3)
    info = prior.textures["normal_map"]
    und = plain.textures["normal_map"]["undetermined_map"] & info["undetermined_map"]
    # (the data decide which: each fit's verdict at its own state, the same but at the edge)
    assert np.mean(plain.textures["normal_map"]["undetermined_map"] == info["undetermined_map"]) > 0.9
    assert 0 < und.sum() < und.size
    assert info["smoothness"] == 1e-3 and info["filled"] == info["undetermined"] == int(info["undetermined_map"].sum())
    assert "smoothness" not in plain.textures["normal_map"]
    assert any("normal_map" in w and "filled from their neighbours" in w for w in prior.warnings)
    off_plain = np.degrees(_angles(plain.normal_map, normal))
    off_prior = np.degrees(_angles(prior.normal_map, normal))
    flat = np.degrees(np.arccos(tilt[2]))  # (the start's angle to the truth: 16.7 degrees)
    assert np.median(off_plain[und]) > 0.5 * flat
    assert np.median(off_prior[und]) < 0.1 and np.percentile(off_prior[und], 90) < 1.0  # (measured 4e-3, 7e-3)
    assert np.median(off_prior[~und]) < 0.05 and np.median(off_plain[~und]) < 0.05


def test_refusals_name_what_is_wrong():
    albedo = _texels(2, 4, seed=1)
    scene = _views(1, 8, albedo, _bumps(2, 4))[0]
    target = np.zeros((8, 8, 3))
    with pytest.raises(pf.FitError, match=r"^free: normal_map: the mesh's normal map is fitted beside a rho_d texture"):
        pf.fit(scene.replace(material={"rho_d": 0.5}), target, free="rho_d,normal_map")
    bare = scene.replace(mesh={"builtin": "uv_sphere", "rings": 4, "segments": 8})
    with pytest.raises(pf.FitError, match=r"^free: normal_map: the scenes' mesh has no normal map to fit"):
        pf.fit(bare.replace(material={"rho_d": Texture(albedo)}), target, free=["rho_d", "normal_map"])
    down = np.tile([0.0, 0.0, -1.0], (2, 4, 1))
    with pytest.raises(pf.FitError, match=r"^mesh.normal_map: a fitted normal map's start texels need z > 0 \(8 have not\)"):
        pf.fit(_with_map(scene, down), target, free=["rho_d", "normal_map"])
    with pytest.raises(pf.FitError, match=r"^truth: rho_d: a texture of shape \(4, 4, 3\) for a fitted texture of shape \(2, 4, 3\)"):
        pf.fit(scene, target, free=["rho_d", "normal_map"], truth={"rho_d": np.ones((4, 4, 3))})
    with pytest.raises(pf.FitError, match=r"^truth: unknown key 'albedo'"):
        pf.fit(scene, target, free=["rho_d"], truth={"albedo": 1.0})
    with pytest.raises(pf.FitError, match=r"^free: a textured fit fits the rho_d texture: free needs rho_d"):
        pf.fit(scene, target, free=["normal_map"])
    assert _texnormal.split_free("rho_d, normal_map") == (["rho_d"], True)
    from phongfit._cli import InputError, _free

    assert _free("rho_d,normal_map") == ("rho_d", "normal_map")  # (phongfit fit --free)
    with pytest.raises(InputError, match=r"^--free: unknown parameter 'bump'"):
        _free("rho_d,normal_map,bump")
    assert _texnormal.split_free(("rho_d",)) == (("rho_d",), False)
