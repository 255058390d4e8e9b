"""`pf.fit` of textured `rho_s` and `shininess` with a textured `rho_d`
(phongfit/fit/_texshine.py; docs/textures.md, "Fitting textures"): exact recovery
from phongfit's own renders, the undetermined texels reported and kept, the fit's
Jacobian against the renderer's derivative, what is refused, the saved files."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_texture_fit import _lit_views

import phongfit as pf
from phongfit._texture import Texture
from phongfit.fit import _texreduced, _texshine
from phongfit.testing import check_gradients

DTYPES = (jnp.float32, jnp.float64)


def _albedo(h, w, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    smooth = 0.5 + 0.25 * np.stack([np.sin(2 * np.pi * 3 * x), np.cos(2 * np.pi * 2 * y), np.sin(2 * np.pi * (x + y))], -1)
    return np.clip(smooth + 0.05 * rng.standard_normal((h, w, 3)), 0.05, 1.0)


def _gloss(h, w, lo=10.0, hi=200.0):
    """A smooth shininess texture between lo and hi (log-uniform variation)."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    f = 0.5 + 0.5 * np.sin(2 * np.pi * x) * np.cos(np.pi * y)
    return np.exp(np.log(lo) + np.log(hi / lo) * f)[..., None]


def _spec(h, w, channels=1, seed=3):
    return (0.3 + 0.2 * _albedo(h, w, seed))[..., :channels]


def _views(n, size, rho_d, rho_s, shininess, *, lights=3, shading="phong", colour=(0.5, 0.5, 0.5), specular=(0.6, 0.6, 0.6),
           rho_a=None, ambient=0.03):
    """n views of a textured uv sphere, each lit by `lights` point lights spread around
    its camera (so that the highlights cover much of the texture); `rho_a`: a rho_a
    texture's texels (else the value 0.2)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = [3.2 * np.sin(a), 0.8 * np.cos(3 * a), 3.2 * np.cos(a)]
        ls = []
        for j in range(lights):
            b = a + (j - (lights - 1) / 2) * 0.6
            ls.append({"type": "point", "position": [4 * np.sin(b), 1.5 * (j - 1), 4 * np.cos(b)], "L_a": [ambient] * 3,
                       "L_d": list(colour), "L_s": list(specular)})
        d = {"mesh": {"builtin": "uv_sphere", "rings": 16, "segments": 32},
             "camera": {"eye": eye, "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size, "fov_y": 40},
             "lights": ls, "material": {"rho_a": 0.2, "rho_d": 0.5, "rho_s": 0.4, "shininess": 20.0}, "shading": shading}
        mat = {"rho_d": Texture(rho_d)}
        if rho_a is not None:
            mat["rho_a"] = Texture(rho_a)
        for name, v in (("rho_s", rho_s), ("shininess", shininess)):
            mat[name] = Texture(v) if np.ndim(v) == 3 else v
        out.append(pf.Scene.from_dict(d).replace(material=mat))
    return out


def _rel(fit, truth, where):
    return float(np.sqrt(np.sum((np.asarray(fit) - truth)[where] ** 2) / np.sum(truth[where] ** 2)))


def _starts(scenes, rho_d, rho_s, shininess):
    out = []
    for sc in scenes:
        m = {"rho_d": Texture(np.full(np.shape(rho_d), 0.3))}
        m["rho_s"] = Texture(np.full(np.shape(rho_s), 0.1)) if np.ndim(rho_s) == 3 else 0.1
        m["shininess"] = Texture(np.full(np.shape(shininess), 30.0)) if np.ndim(shininess) == 3 else 30.0
        out.append(sc.replace(material=m))
    return out


@pytest.fixture(scope="module")
def shiny():
    rd, rs, s = _albedo(16, 16), _spec(16, 16), _gloss(16, 16)
    scenes = _views(4, 48, rd, rs, s)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    return rd, rs, s, scenes, targets


def test_the_default_stop_ends_the_polishing_tail_of_exact_targets(shiny):
    """The default `atol` (1e-10 of the targets' sum of squares) stops once a step
    changes the images by less than 1e-5 of their RMS: fewer iterations than going
    on to the rounding floor (`atol=0`), every texel still within 1e-4 (a float32
    fit's tolerance here)."""
    rd, rs, s, scenes, targets = shiny
    free = ("rho_d", "rho_s", "shininess")
    r = pf.fit(_starts(scenes, rd, rs, s), targets, free=free, dtype=jnp.float64)
    full = pf.fit(_starts(scenes, rd, rs, s), targets, free=free, dtype=jnp.float64, atol=0.0)
    assert r.converged and full.converged
    assert r.iterations < full.iterations
    for name, truth in (("rho_d", rd), ("rho_s", rs), ("shininess", s)):
        assert _rel(r.material[name], truth, ~r.textures[name]["undetermined_map"]) <= 1e-4, name
    with pytest.raises(pf.FitError, match="atol: expected a finite number >= 0"):
        pf.fit(_starts(scenes, rd, rs, s), targets, free=free, atol=-1.0)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
def test_rho_d_rho_s_and_shininess_textures_are_recovered_exactly(shiny, dtype):
    """Exact targets: in float64 with atol=0 (the iterations go on to the rounding
    floor) to 1e-6; in float32 with the default stopping rule to 1e-4."""
    rd, rs, s, scenes, targets = shiny
    starts = _starts(scenes, rd, rs, s)
    atol = 0.0 if dtype == jnp.float64 else None
    r = pf.fit(starts, targets, free=("rho_d", "rho_s", "shininess"), dtype=dtype, atol=atol)
    assert r.converged, r.reason
    assert r.free == ["rho_d", "rho_s", "shininess"] and r.dtype == np.dtype(dtype).name
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    for name, truth, at_least in (("rho_d", rd, 0.4), ("rho_s", rs, 0.1), ("shininess", s, 0.1)):
        info = r.textures[name]
        und = info["undetermined_map"]
        fitted = np.asarray(r.material[name])
        assert fitted.shape == truth.shape and und.shape == truth.shape[:2]
        assert np.all(np.isfinite(fitted))
        assert at_least * und.size < info["determined"] == int((~und).sum()) < und.size
        assert _rel(fitted, truth, ~und) <= tol, name
        start = np.asarray(starts[0].material.__getattribute__(name).texels)
        np.testing.assert_array_equal(fitted[und], start[und])  # kept at the start
        assert any(w.startswith(f"{name}: {info['undetermined']} of 256 texels are not determined") for w in r.warnings)
        se = np.asarray(r.standard_errors[name])
        assert se.shape == truth.shape
        assert np.all(np.isinf(se[und])) and np.all(np.isfinite(se[~und]))
    # the fitted material renders the targets where every texel is determined
    model = r.model_images()[0]
    used = np.isfinite(model[..., 0])
    assert np.median(np.abs(model[used] - targets[0][..., :3][used])) < 10 * tol
    json.dumps(r.to_dict())


def test_the_texels_the_highlights_leave_out_are_the_undetermined_ones(shiny):
    """The shininess texels the fit calls determined are those the highlights cover: the
    specular image's sensitivity to them; a texel no highlight reaches (the back of
    the sphere) is undetermined."""
    rd, rs, s, scenes, targets = shiny
    r = pf.fit(_starts(scenes, rd, rs, s), targets, free=("rho_d", "rho_s", "shininess"), dtype=jnp.float64)
    und = r.textures["shininess"]["undetermined_map"]
    # rho_d's texels are determined wherever a view sees them; more than the specular ones
    assert r.textures["rho_d"]["determined"] > r.textures["shininess"]["determined"]
    assert r.textures["shininess"]["threshold"] == _texshine.SPECULAR_DETERMINED
    assert und[:, :].any() and not und.all()


@pytest.mark.parametrize("which", ["rgb_rho_s", "rho_s_value", "shininess_value"])
def test_other_combinations_are_recovered(which):
    """An RGB rho_s texture under coloured lights; a textured shininess with a free
    rho_s value; a textured rho_s with a free shininess value (and a free rho_a)."""
    rd = _albedo(12, 12, seed=5)
    rs = _spec(12, 12, 3) if which == "rgb_rho_s" else (0.4 if which == "rho_s_value" else _spec(12, 12))
    s = 20.0 if which == "shininess_value" else _gloss(12, 12)
    scenes = _views(4, 40, rd, rs, s, colour=(0.6, 0.45, 0.3) if which == "rgb_rho_s" else (0.5, 0.5, 0.5))
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    free = ("rho_a", "rho_d", "rho_s", "shininess") if which == "shininess_value" else ("rho_d", "rho_s", "shininess")
    starts = _starts(scenes, rd, rs, s)
    if which == "shininess_value":
        starts = [sc.replace(material={"rho_a": 0.05}) for sc in starts]
    r = pf.fit(starts, targets, free=free, dtype=jnp.float64, atol=0.0)  # exact targets: to the floor
    assert r.converged, r.reason
    und = r.textures["rho_d"]["undetermined_map"]
    assert _rel(r.material["rho_d"], rd, ~und) <= 1e-6
    if which == "rho_s_value":
        assert abs(r.material["rho_s"] / 0.4 - 1) < 1e-6 and np.isfinite(r.standard_errors["rho_s"])
        assert "rho_s" not in r.textures
    else:
        und_s = r.textures["rho_s"]["undetermined_map"]
        assert np.asarray(r.material["rho_s"]).shape == rs.shape
        assert _rel(r.material["rho_s"], rs, ~und_s) <= 1e-6
    if which == "shininess_value":
        assert abs(r.material["shininess"] / 20.0 - 1) < 1e-6 and np.isfinite(r.standard_errors["shininess"])
        assert abs(r.material["rho_a"] - 0.2) < 1e-6
    else:
        und_u = r.textures["shininess"]["undetermined_map"]
        assert _rel(r.material["shininess"], s, ~und_u) <= 1e-6


@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_other_schemes_evaluate_the_shininess_at_their_points(shading):
    """Gouraud samples the shininess texture at the vertices and flat at the provoking
    vertex (`_texturing`); the fit's model does the same, so a fit of their renders
    is exact too (atol=0: on to the rounding floor)."""
    rd, rs, s = _albedo(8, 8, seed=6), _spec(8, 8), _gloss(8, 8)
    scenes = _views(4, 40, rd, rs, s, shading=shading)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    r = pf.fit(_starts(scenes, rd, rs, s), targets, free=("rho_d", "rho_s", "shininess"), dtype=jnp.float64, atol=0.0)
    assert r.converged, r.reason
    for name, truth in (("rho_d", rd), ("rho_s", rs), ("shininess", s)):
        und = r.textures[name]["undetermined_map"]
        assert (~und).sum() > 4
        assert _rel(r.material[name], truth, ~und) <= 1e-5, name


@pytest.mark.parametrize(("dtype", "solver"), [(jnp.float64, "reduced"), (jnp.float32, "reduced"), (jnp.float64, "joint")],
                         ids=["float64-reduced", "float32-reduced", "float64-joint"])
@pytest.mark.parametrize("s_start", [1e-3, 1e5])
def test_no_nan_from_starts_at_the_ends_of_the_shininess_range(shiny, s_start, dtype, solver, monkeypatch):
    monkeypatch.setattr(_texshine, "SOLVER", solver)
    rd, rs, s, scenes, targets = shiny
    starts = [sc.replace(material={"shininess": Texture(np.full(s.shape, s_start))}) for sc in _starts(scenes, rd, rs, s)]
    r = pf.fit(starts, targets, free=("rho_d", "rho_s", "shininess"), dtype=dtype, max_steps=30)
    for name in ("rho_d", "rho_s", "shininess"):
        assert np.all(np.isfinite(np.asarray(r.material[name])))
        se = np.asarray(r.standard_errors[name])
        assert not np.any(np.isnan(se))
    fitted_s = np.asarray(r.material["shininess"])
    assert np.all((fitted_s >= 1e-3 * (1 - 1e-12)) & (fitted_s <= 1e5 * (1 + 1e-12)))
    assert np.isfinite(r.rmse)


def test_the_fits_jacobian_is_the_renderers_derivative():
    """The fit's derivatives of the fitted pixels in the rho_s texels and in the log
    shininess texels (`_texshine._Joint.jacobian`) are pf.render's JVPs (float64),
    for Phong and Gouraud."""
    rd, rs, s = _albedo(6, 8, seed=7), _spec(6, 8), _gloss(6, 8)
    for shading in ("phong", "gouraud"):
        scene = _views(1, 24, rd, rs, s, shading=shading)[0]
        target = np.asarray(pf.render(scene, dtype=jnp.float64))
        view = _texshine.View(scene, target, None, np.float64, None, "target")
        prob = _texshine._Joint([view], {"rho_a": 0.2, "rho_d": Texture(rd), "rho_s": Texture(rs), "shininess": Texture(s)},
                                {"rho_d", "rho_s", "shininess"})
        state = {"rho_d": rd.reshape(-1, 3), "rho_s": rs.reshape(-1, 1), "u": np.log(s.ravel())}
        assert prob.rss(state)[0] < 1e-20  # the model is the renderer
        rows, cols, vals = prob.jacobian(state)
        import scipy.sparse as sp

        J = sp.csr_matrix((vals, (rows, cols)), shape=(3 * prob.N, prob.n))
        rng = np.random.default_rng(8)
        ds, du = rng.standard_normal(rs.shape), rng.standard_normal(s.shape)

        def image(t_s, u, scene=scene):
            return pf.render(scene.replace(material={"rho_s": Texture(t_s), "shininess": Texture(jnp.exp(u))}),
                             dtype=jnp.float64)[..., :3]

        _, tangent = jax.jvp(image, (jnp.asarray(rs), jnp.asarray(np.log(s))), (jnp.asarray(ds), jnp.asarray(du)))
        tangent = np.asarray(tangent)[view.used]
        dx = np.zeros(prob.n)
        o = prob.offs["rho_s"]
        dx[o : o + rs.size] = ds.ravel()
        dx[prob.n_lin :] = du.ravel()
        mine = (J @ dx).reshape(-1, 3)
        assert view.n > 100 and np.abs(tangent).max() > 1e-2
        np.testing.assert_allclose(mine, tangent, rtol=0, atol=1e-10)


@pytest.mark.slow
def test_check_gradients_in_the_rho_s_and_shininess_texels():
    rd, rs, s = _albedo(4, 8, seed=9), _spec(4, 8), _gloss(4, 8)
    scene = _views(1, 16, rd, rs, s)[0]

    def render(t_s, t_u):
        return pf.render(scene.replace(material={"rho_s": Texture(t_s), "shininess": Texture(t_u)}))[..., :3]

    with jax.enable_x64(True):
        check_gradients(render, rs, s, max_entries=6)


@pytest.mark.parametrize("fixed, free", [
    (("shininess",), ("rho_d", "rho_s")),
    (("rho_s",), ("rho_d", "shininess")),
    (("rho_s", "shininess"), ("rho_d",)),
    (("shininess",), ("rho_d", "rho_s_value")),
    (("rho_s",), ("rho_d", "shininess_value")),
], ids=lambda x: "+".join(x))
def test_fixed_specular_textures_are_kept_and_the_rest_recovered(shiny, tmp_path, fixed, free):
    """A rho_s or shininess texture that is not free is the scene's, used as it is:
    the free texels (and values) are recovered from exact targets, the fixed
    texture comes back unchanged, is not reported among the fitted textures, and
    result.save's scene.json carries it."""
    rd, rs, s, scenes, targets = shiny
    truth = {"rho_s": rs, "shininess": s}
    values = {"rho_s": 0.4, "shininess": 20.0}
    if any(f.endswith("_value") for f in free):
        name = next(f for f in free if f.endswith("_value"))[: -len("_value")]
        scenes = [sc.replace(material={name: values[name]}) for sc in scenes]
        targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    names = tuple(f.replace("_value", "") for f in free)
    starts = []
    for sc in scenes:
        m = {"rho_d": Texture(np.full(np.shape(rd), 0.3))}
        for k in ("rho_s", "shininess"):
            if k in fixed:
                m[k] = Texture(truth[k])
            elif k in names:
                m[k] = 0.1 if k == "rho_s" else 30.0
                if f"{k}_value" not in free:
                    m[k] = Texture(np.full(np.shape(truth[k]), m[k]))
        starts.append(sc.replace(material=m))
    r = pf.fit(starts, targets, free=names, dtype=jnp.float64, atol=0.0)
    assert r.converged, r.reason
    assert sorted(r.textures) == sorted(n for n in names if isinstance(getattr(starts[0].material, n), Texture))
    assert _rel(r.material["rho_d"], rd, ~r.textures["rho_d"]["undetermined_map"]) <= 1e-6
    for k in fixed:
        np.testing.assert_array_equal(np.asarray(r.material[k]), truth[k])
        assert k not in r.standard_errors
    for k in names:
        if k in r.textures and k != "rho_d":
            assert _rel(r.material[k], truth[k], ~r.textures[k]["undetermined_map"]) <= 1e-5, k
        elif k != "rho_d":
            assert abs(r.material[k] / values[k] - 1) < 1e-6, k
    r.save(tmp_path / "fit")
    back = pf.load_scene(tmp_path / "fit" / "scene.json").material
    for k in fixed:
        np.testing.assert_allclose(np.asarray(getattr(back, k).texels), truth[k], rtol=1e-6)


def test_what_a_specular_texture_fit_refuses_in_one_line(shiny):
    rd, rs, s, scenes, targets = shiny
    sc, tg = scenes[0], targets[0]
    other = sc.replace(material={"shininess": Texture(np.full((8, 8, 1), 20.0))})
    with pytest.raises(pf.FitError, match=r"^material.shininess: scene 1's shininess is not scene 0's"):
        pf.fit([sc, other], [tg, tg])
    with pytest.raises(pf.FitError, match=r"^material.shininess: scene 1's shininess is not scene 0's"):
        pf.fit([sc, sc.replace(material={"shininess": 20.0})], [tg, tg])
    with pytest.raises(pf.SceneError, match=r"^material.shininess: a texture of the exponent s has 1 channel, this one has 3$"):
        sc.replace(material={"shininess": Texture(np.full((4, 4, 3), 10.0))})
    # a scene built around the validation: the fit says the same
    bad = eqx.tree_at(lambda x: x.material.shininess, sc, Texture(np.full((4, 4, 3), 10.0)))
    with pytest.raises(pf.FitError, match=r"^material.shininess: a texture of the exponent s has 1 channel, this one has 3$"):
        pf.fit(bad, tg)
    with pytest.raises(pf.FitError, match=r"^material.rho_s: a texture is fitted through the specular term"):
        pf.fit(sc.replace(components=["ambient", "diffuse"]), tg)
    with pytest.raises(pf.FitError, match=r"^free: rho_s: the scenes' components leave its term out$"):
        pf.fit(sc.replace(components=["ambient", "diffuse"]), tg, free=("rho_d", "rho_s", "shininess"))


def test_save_writes_the_specular_textures_and_a_scene_that_renders_the_fit(shiny, tmp_path):
    rd, rs, s, scenes, targets = shiny
    r = pf.fit(_starts(scenes, rd, rs, s), targets, free=("rho_d", "rho_s", "shininess"), dtype=jnp.float64)
    folder = tmp_path / "fitted"
    r.save(folder)
    names = sorted(p.name for p in folder.iterdir())
    for name in ("rho_d", "rho_s", "shininess"):
        for ext in (".exr", ".png", "_se.exr", "_undetermined.png"):
            assert name + ext in names
    mtl = (folder / "mesh.mtl").read_text()
    assert "map_Kd rho_d.png" in mtl and "map_Ks rho_s.png" in mtl and "map_Ns shininess.png" in mtl
    data = json.loads((folder / "result.json").read_text())
    assert data["material"]["shininess"] == {"texture": "shininess.exr", "wrap": "repeat"}
    assert data["textures"]["rho_s"]["undetermined_map"] == {"texture": "rho_s_undetermined.png"}
    loaded = pf.load_scene(folder / "scene.json")
    np.testing.assert_allclose(np.asarray(loaded.material.shininess.texels), np.asarray(r.material["shininess"]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(loaded.material.rho_s.texels), np.asarray(r.material["rho_s"]), rtol=1e-6)
    image = np.asarray(pf.render(loaded, dtype=jnp.float64))[..., :3]
    model = r.model_images()[0]
    used = np.isfinite(model[..., 0])
    assert used.sum() > 500
    np.testing.assert_allclose(image[used], model[used], rtol=0, atol=1e-5)
    und = pf.load_image(folder / "shininess_undetermined.png", encoding="linear")[..., 0] > 0.5
    np.testing.assert_array_equal(und, r.textures["shininess"]["undetermined_map"])
    se = pf.load_image(folder / "shininess_se.exr")
    assert np.all(np.isinf(se[und])) and np.all(np.isfinite(se[~und]))


def test_a_rho_s_texture_under_a_fixed_shininess_is_a_linear_solve():
    """With the shininess fixed the image is linear in every texel: no iterations of
    u, the fixed value returned as it is, the texels exact."""
    rd, rs = _albedo(8, 8, seed=10), _spec(8, 8)
    scenes = _views(3, 32, rd, rs, 20.0)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    starts = [sc.replace(material={"rho_d": Texture(np.full(rd.shape, 0.3)), "rho_s": Texture(np.full(rs.shape, 0.1))})
              for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d", "rho_s"), dtype=jnp.float64)
    assert r.converged and r.iterations == 1
    assert r.material["shininess"] == 20.0 and "shininess" not in r.textures
    for name, truth in (("rho_d", rd), ("rho_s", rs)):
        und = r.textures[name]["undetermined_map"]
        assert (~und).sum() > 4 and _rel(r.material[name], truth, ~und) <= 1e-6


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
@pytest.mark.parametrize("case", ["textures", "values"])
def test_the_reduced_solver_matches_the_joint_reference(dtype, case, monkeypatch):
    """`_texshine.SOLVER = "reduced"` (the default: rho_d eliminated with its constant
    factorisation, conjugate gradients on rho_s and u) and `"joint"` (one factorisation
    of the whole joint J^T J per iteration) fit the same texels, the same undetermined
    maps and the same standard errors from an exact target. "values": a shininess
    texture with free rho_s and rho_a values (their standard errors by block
    elimination in the reduced solver)."""
    rd = _albedo(16, 16, seed=11)
    rs, s = (_spec(16, 16), _gloss(16, 16)) if case == "textures" else (0.4, _gloss(16, 16))
    scenes = _views(4, 48, rd, rs, s)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    free = ("rho_d", "rho_s", "shininess") if case == "textures" else ("rho_a", "rho_d", "rho_s", "shininess")
    starts = _starts(scenes, rd, rs, s)
    if case == "values":
        starts = [sc.replace(material={"rho_a": 0.05}) for sc in starts]
    out = {}
    for solver in ("joint", "reduced"):
        monkeypatch.setattr(_texshine, "SOLVER", solver)
        out[solver] = pf.fit(starts, targets, free=free, dtype=dtype, atol=0.0)
        assert out[solver].converged, (solver, out[solver].reason)
    a, b = out["joint"], out["reduced"]
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    assert set(a.textures) == set(b.textures)
    for name in a.textures:
        und_a, und_b = a.textures[name]["undetermined_map"], b.textures[name]["undetermined_map"]
        # the rule is a threshold: a texel at it may flip (the joint J^T J drops its entries
        # below DROP, the reduced solver takes exact column norms; float32 fits differ by 1e-5)
        assert np.count_nonzero(und_a != und_b) <= und_a.size // (64 if dtype == jnp.float64 else 32), name
        both = ~und_a & ~und_b
        assert both.sum() > 20
        assert _rel(b.material[name], np.asarray(a.material[name]), both) <= tol, name
        se_a, se_b = np.asarray(a.standard_errors[name]), np.asarray(b.standard_errors[name])
        np.testing.assert_array_equal(np.isinf(se_a[both]), np.isinf(se_b[both]))
        assert not np.isinf(se_b[both]).any() and np.isinf(se_b[und_b]).all()
    for name in ("rho_a", "rho_s", "shininess"):
        if name in a.textures or name not in free:
            continue
        assert abs(np.asarray(b.material[name]) / np.asarray(a.material[name]) - 1).max() <= tol, name
        assert np.isfinite(b.standard_errors[name])
    assert b.rmse == pytest.approx(a.rmse, rel=1e-3, abs=1e-9)


@pytest.mark.slow
def test_the_reduced_solvers_final_rho_s_solve_does_not_blow_up():
    """32^2 rho_s and shininess textures from 4 views of 64^2 (the benchmark's smallest
    case): the final re-solve of the rho_s texels at the fitted u once sent weakly
    seen texels to 1e8 (and rho_d with them); each of its steps is now kept only
    when it lowers the RSS (atol=0: on to the rounding floor)."""
    rd, rs, s = _albedo(32, 32), _spec(32, 32), _gloss(32, 32)
    scenes = _views(4, 64, rd, rs, s)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    r = pf.fit(_starts(scenes, rd, rs, s), targets, free=("rho_d", "rho_s", "shininess"), dtype=jnp.float64, atol=0.0)
    assert r.converged, r.reason
    assert r.rmse < 0.1
    for name, truth in (("rho_d", rd), ("rho_s", rs), ("shininess", s)):
        und = r.textures[name]["undetermined_map"]
        assert (~und).sum() > 20
        assert _rel(r.material[name], truth, ~und) <= 1e-4, name


def test_auto_solver_takes_the_joint_one_for_a_small_rho_s_texture(monkeypatch):
    """`SOLVER = "auto"`: joint for a free rho_s texture up to JOINT_MAX_UNKNOWNS
    unknowns, reduced beyond and for a rho_s value."""

    class P:
        def __init__(self, n):
            self.n = n

    tex = {"rho_s": Texture(np.full((4, 4, 1), 0.2))}
    val = {"rho_s": 0.2}
    monkeypatch.setattr(_texshine, "SOLVER", "auto")
    small, big = _texshine.JOINT_MAX_UNKNOWNS, _texshine.JOINT_MAX_UNKNOWNS + 1
    assert _texshine._solver(P(small), tex) == "joint"
    assert _texshine._solver(P(big), tex) == "reduced"
    assert _texshine._solver(P(small), val) == "reduced"
    monkeypatch.setattr(_texshine, "SOLVER", "joint")
    assert _texshine._solver(P(big), val) == "joint"


@pytest.mark.parametrize("rho_s", ["value", "texture"])
def test_grey_lights_keep_one_row_per_pixel_and_the_same_fit(monkeypatch, rho_s):
    """Grey L_s, a grey rho_s and rho_d's colours sharing one factorisation: the reduced
    solver keeps one row of J_i per pixel for the three equal ones (`_texreduced`,
    "Grey"). The fit is the one the three rows give: the same iterations, the same
    texels and standard errors. Coloured L_s takes the three rows."""
    rd, s = _albedo(16, 16, seed=2), _gloss(16, 16)
    rs = 0.4 if rho_s == "value" else _spec(16, 16)
    monkeypatch.setattr(_texshine, "SOLVER", "reduced")
    grey = _texreduced.Reduced._is_grey
    seen = []
    monkeypatch.setattr(_texreduced.Reduced, "_is_grey", lambda self, j, d: seen.append(grey(self, j, d)) or seen[-1])
    free = ("rho_d", "rho_s", "shininess")

    def fits(scenes):
        targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
        starts = _starts(scenes, rd, rs, s)
        a = pf.fit(starts, targets, free=free, dtype=jnp.float64, atol=0.0)
        with monkeypatch.context() as m:
            m.setattr(_texreduced.Reduced, "_is_grey", lambda self, j, d: False)
            b = pf.fit(starts, targets, free=free, dtype=jnp.float64, atol=0.0)
        return a, b

    a, b = fits(_views(4, 48, rd, rs, s))
    assert seen and all(seen)
    assert a.converged and a.iterations == b.iterations
    for name in free:
        np.testing.assert_allclose(np.asarray(a.material[name]), np.asarray(b.material[name]), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(np.asarray(a.standard_errors[name]), np.asarray(b.standard_errors[name]), rtol=1e-5)
    assert _rel(a.material["shininess"], s, ~a.textures["shininess"]["undetermined_map"]) <= 1e-6
    seen.clear()
    fits(_views(2, 32, rd, rs, s, specular=(0.6, 0.5, 0.4)))
    assert seen and not any(seen)


def _ambient_case(rho_s, n=4):
    """A rho_a texture (8 x 12, another size than rho_d's 16^2) beside textured rho_d,
    shininess and rho_s (a value or a texture): n cameras, each under three lights one
    at a time (one scene each) and a strong ambient light, so that ambient and
    diffuse separate where a texel's diffuse factor varies over its scenes."""
    rd, ra, s = _albedo(16, 16, seed=4), 0.3 + 0.2 * _albedo(8, 12, seed=5), _gloss(16, 16)
    rs = _spec(16, 16) if rho_s == "texture" else 0.4
    mat = {"shininess": Texture(s), "rho_s": Texture(rs) if rho_s == "texture" else rs}
    scenes = [sc.replace(material=mat) for sc in _lit_views(n, 48, rd, ra, L_d=(0.7, 0.7, 0.7))]
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    starts = [sc.replace(material={"rho_a": Texture(np.full(ra.shape, 0.1))}) for sc in _starts(scenes, rd, rs, s)]
    return {"rho_d": rd, "rho_a": ra, "rho_s": rs, "shininess": s}, starts, targets


@pytest.mark.parametrize(("solver", "rho_s", "dtype"), [("reduced", "value", jnp.float64), ("joint", "value", jnp.float64),
                                                       ("auto", "texture", jnp.float64), ("reduced", "value", jnp.float32)],
                         ids=["reduced", "joint", "auto-rho_s-texture", "reduced-f32"])
def test_a_rho_a_texture_is_fitted_beside_the_specular_textures(solver, rho_s, dtype, monkeypatch):
    """rho_a's texels are linear unknowns beside rho_d's (`_textured._Linear`'s joint
    normal equations, eliminated by the reduced solver; a block of the joint one):
    every texture's determined texels recovered from exact targets, the undetermined
    ones kept at their start, with inf standard errors."""
    monkeypatch.setattr(_texshine, "SOLVER", solver)
    truth, starts, targets = _ambient_case(rho_s)
    r = pf.fit(starts, targets, dtype=dtype, atol=0.0)
    assert r.converged, r.reason
    tol = 1e-6 if dtype == jnp.float64 else 2e-3
    start = {"rho_d": 0.3, "rho_a": 0.1, "rho_s": 0.1, "shininess": 30.0}
    names = ("rho_d", "rho_a", "shininess") + (("rho_s",) if rho_s == "texture" else ())
    assert set(r.textures) == set(names)
    for name in names:
        und = r.textures[name]["undetermined_map"]
        fitted = np.asarray(r.material[name])
        assert fitted.shape == truth[name].shape and (~und).sum() > 0.15 * und.size, name
        assert _rel(fitted, truth[name], ~und) <= tol, name
        np.testing.assert_array_equal(fitted[und], start[name])
        se = np.asarray(r.standard_errors[name])
        assert np.all(np.isfinite(se[~und])) and np.all(np.isinf(se[und])), name
    assert r.textures["rho_a"]["undetermined"] > 0
    if rho_s == "value":
        assert abs(r.material["rho_s"] / 0.4 - 1) <= tol
    json.dumps(r.to_dict())


def test_the_smoothness_prior_beside_the_specular_textures_fills_rho_d_and_rho_a(monkeypatch):
    """`texture_smoothness` beside a shininess texture: the prior on the rho_d and
    rho_a textures (the reduced solver: its penalty in the objective), the texels the
    views determine close to the fit without it, the undetermined ones filled from
    their neighbours (not left at the start), the shininess texels as without it."""
    truth, starts, targets = _ambient_case("value")
    plain = pf.fit(starts, targets, dtype=jnp.float64)
    r = pf.fit(starts, targets, dtype=jnp.float64, texture_smoothness=1e-5)
    assert r.converged, r.reason
    for name, start in (("rho_d", 0.3), ("rho_a", 0.1)):
        info = r.textures[name]
        und = info["undetermined_map"]
        np.testing.assert_array_equal(und, plain.textures[name]["undetermined_map"])
        assert info["smoothness"] == 1e-5 and info["filled"] == int(und.sum()) > 0
        a = np.asarray(r.material[name])
        assert 0 < _rel(a, np.asarray(plain.material[name]), ~und) < 1e-3, name
        assert np.all(np.isfinite(a)) and a[und].min() >= 0 and a[und].max() <= 1.2
        assert np.abs(a[und] - start).max() > 0.05, name  # filled: not the start
        assert any(w.startswith(f"{name}: ") and "filled from their neighbours" in w for w in r.warnings)
    und_s = r.textures["shininess"]["undetermined_map"]
    assert _rel(r.material["shininess"], truth["shininess"], ~und_s) < 1e-2
    monkeypatch.setattr(_texshine, "SOLVER", "joint")
    with pytest.raises(pf.FitError, match=r"^texture_smoothness: beside rho_s / shininess textures the prior is taken by the reduced"):
        pf.fit(starts, targets, texture_smoothness=1e-5)


def test_the_prior_beside_a_one_texel_shininess_texture_is_the_prior_beside_its_value():
    """A 1 x 1 shininess texture is a shininess value. With the smoothness prior the
    specular-texture path (LM on u, the prior's penalty in its objective) and the
    value's path (`_textured`: variable projection over u, Brent) minimise one
    objective, and agree (the objective without the penalty moves rho_s and s by 2e-5
    here)."""
    truth, starts, _ = _ambient_case("value")
    scenes = [sc.replace(material={"rho_d": Texture(truth["rho_d"]), "rho_a": Texture(truth["rho_a"]), "shininess": 20.0,
                                   "rho_s": 0.4}) for sc in starts]
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    value = pf.fit([sc.replace(material={"shininess": 30.0}) for sc in starts], targets, dtype=jnp.float64,
                   texture_smoothness=1e-2)
    texture = pf.fit([sc.replace(material={"shininess": Texture(np.full((1, 1, 1), 30.0))}) for sc in starts], targets,
                     dtype=jnp.float64, texture_smoothness=1e-2, atol=0.0)
    assert value.converged and texture.converged
    s = float(np.asarray(texture.material["shininess"]).ravel()[0])
    assert abs(s / value.material["shininess"] - 1) < 1e-6 and abs(s / 20 - 1) > 1e-4  # (the prior's bias)
    assert abs(texture.material["rho_s"] / value.material["rho_s"] - 1) < 1e-6
    for name in ("rho_d", "rho_a"):
        a, b = np.asarray(texture.material[name]), np.asarray(value.material[name])
        assert _rel(a, b, np.ones(a.shape[:2], bool)) < 1e-6, name


def test_the_prior_beside_a_shininess_texture_with_a_free_rho_a_value(shiny):
    """The prior on rho_d alone (rho_a a free value, eliminated beside the texels by
    its Schur complement): rho_a and rho_s recovered close to the plain fit's, the
    undetermined rho_d texels filled."""
    rd, rs, s, scenes, targets = shiny
    starts = [sc.replace(material={"rho_a": 0.05}) for sc in _starts(scenes, rd, 0.4, s)]
    targets = [np.asarray(pf.render(sc.replace(material={"rho_s": 0.4}), dtype=jnp.float64)) for sc in scenes]
    free = ("rho_a", "rho_d", "rho_s", "shininess")
    plain = pf.fit(starts, targets, free=free, dtype=jnp.float64)
    r = pf.fit(starts, targets, free=free, dtype=jnp.float64, texture_smoothness=1e-5)
    assert r.converged, r.reason
    assert abs(plain.material["rho_a"] / 0.2 - 1) < 1e-4
    assert 0 < abs(r.material["rho_a"] / 0.2 - 1) < 1e-2 and abs(r.material["rho_s"] / 0.4 - 1) < 1e-2
    und = r.textures["rho_d"]["undetermined_map"]
    assert und.any() and r.textures["rho_d"]["filled"] == int(und.sum())
    assert np.abs(np.asarray(r.material["rho_d"])[und] - 0.3).max() > 0.05
    assert np.isfinite(r.standard_errors["rho_a"])


@pytest.mark.parametrize("solver", ["reduced", "joint"])
def test_a_fixed_rho_a_texture_beside_a_shininess_texture_is_subtracted(solver, monkeypatch):
    """A rho_a texture left out of `free` is its share of the image (`_Joint.ambient_fixed`):
    the rest recovered exactly, the rho_a texels returned as given; a wrong one shows."""
    monkeypatch.setattr(_texshine, "SOLVER", solver)
    truth, starts, targets = _ambient_case("value")
    free = ("rho_d", "rho_s", "shininess")
    r = pf.fit([sc.replace(material={"rho_a": Texture(truth["rho_a"])}) for sc in starts], targets, free=free,
               dtype=jnp.float64, atol=0.0)
    assert r.converged and sorted(r.textures) == ["rho_d", "shininess"]
    for name in ("rho_d", "shininess"):
        assert _rel(r.material[name], truth[name], ~r.textures[name]["undetermined_map"]) < 1e-6, name
    np.testing.assert_array_equal(np.asarray(r.material["rho_a"]), truth["rho_a"])
    wrong = pf.fit([sc.replace(material={"rho_a": Texture(truth["rho_a"] * 0.5)}) for sc in starts], targets, free=free,
                   dtype=jnp.float64)
    assert _rel(wrong.material["rho_d"], truth["rho_d"], ~wrong.textures["rho_d"]["undetermined_map"]) > 0.05


def test_grey_lights_keep_one_row_per_pixel_with_a_rho_a_texture(monkeypatch):
    """The one-row-per-pixel path (`_texreduced`, "Grey") with `_textured._Linear`'s
    texels (a rho_a texture beside rho_d's: every colour's unknowns share the first's
    factorisation under grey lights): the same fit as the three rows, with and
    without the prior."""
    monkeypatch.setattr(_texshine, "SOLVER", "reduced")
    grey = _texreduced.Reduced._is_grey
    seen = []
    monkeypatch.setattr(_texreduced.Reduced, "_is_grey", lambda self, j, d: seen.append(grey(self, j, d)) or seen[-1])
    truth, starts, targets = _ambient_case("value")
    for lam in (None, 1e-4):
        a = pf.fit(starts, targets, dtype=jnp.float64, atol=0.0, texture_smoothness=lam)
        with monkeypatch.context() as m:
            m.setattr(_texreduced.Reduced, "_is_grey", lambda self, j, d: False)
            b = pf.fit(starts, targets, dtype=jnp.float64, atol=0.0, texture_smoothness=lam)
        assert a.converged and a.iterations == b.iterations
        for name in ("rho_a", "rho_d", "rho_s", "shininess"):
            np.testing.assert_allclose(np.asarray(a.material[name]), np.asarray(b.material[name]), rtol=1e-7, atol=1e-10)
            np.testing.assert_allclose(np.asarray(a.standard_errors[name]), np.asarray(b.standard_errors[name]), rtol=1e-5)
    assert seen and all(seen)
