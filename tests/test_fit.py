"""Material fitting: the fast model equals `render`, exact targets are recovered to
rounding, noisy ones within their standard errors, and bad inputs are refused."""

import contextlib
import json

import jax.numpy as jnp
import numpy as np
import pytest
from _typecheck import annotations_unchecked

import phongfit as pf
from phongfit.fit import FitError, fit
from phongfit.fit import _fit as fit_module  # (pf.fit shadows the module's name)
from phongfit.fit._fit import setup
from phongfit.fit._model import model_image, prepare
from phongfit.fit._params import Params

TRUTH = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 40.0}
FREE = ("rho_a", "rho_d", "rho_s", "shininess")
TWO_LIGHTS = [
    {"type": "point", "position": [2, 2, 3], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9],
     "L_s": [0.6, 0.6, 0.9], "attenuation": [1, 0.1, 0.05]},
    {"type": "directional", "direction": [1, -0.5, -1], "L_a": [0.1, 0, 0], "L_d": [0.3, 0.2, 0.1],
     "L_s": [0.5, 0.5, 0.5]},
]


def small(shading="phong", n=64, **changes):
    return pf.default_scene(camera={"width": n, "height": n}, shading=shading, **changes)


def target_of(scene, material):
    return np.array(pf.render(scene.replace(material=material)))


def rel_err(result, truth):
    out = {}
    for k in result.free:
        got, want = np.asarray(result.material[k]), np.asarray(truth[k])
        out[k] = float(np.max(np.abs(got - want) / np.abs(want)))
    return out


@pytest.mark.parametrize(
    "shading, supersample", [("phong", 1), ("phong", 2), ("gouraud", 1), ("gouraud", 2), ("flat", 1), ("flat_face", 2)]
)
def test_fast_model_equals_render(shading, supersample):
    """The precomputed model, rho_a A + rho_d D + rho_s S(s), is `render` to rounding."""
    scene = small(shading, 48, supersample=supersample, lights=TWO_LIGHTS, background=[0.1, 0.2, 0.3],
                  material={"rho_a": 0.3, "rho_d": [0.7, 0.5, 0.2], "rho_s": 0.5, "shininess": 40.0})
    img = np.asarray(pf.render(scene))
    sd, counts, used = prepare(scene, img[..., :3])  # no alpha: partly covered pixels too
    mi = model_image(sd, used, scene.background, Params.of_scene(scene))
    assert counts["used"] == int(np.sum(img[..., 3] > 0)) > 500
    np.testing.assert_allclose(mi[used], img[..., :3][used], rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "shading, supersample, free",
    [
        ("phong", 1, FREE),
        ("phong", 2, ("rho_d", "shininess")),
        ("gouraud", 1, FREE),
        ("flat", 2, ("rho_a", "rho_s")),
        ("phong", 1, ("rho_d", "rho_s", "shininess", "lights[1].L_d", "lights[0].L_s")),
    ],
)
def test_gram_jtj_equals_the_jacobians(shading, supersample, free):
    """The report's J^T J from the Gram matrix of [B0; S; dS/ds] is J^T J of the
    residual's Jacobian (two lights, RGB rho_d, free light colours)."""
    from phongfit.fit._report import _dense_jtj, _gram_jtj

    scene = small(shading, 32, supersample=supersample, lights=TWO_LIGHTS,
                  material={"rho_a": 0.3, "rho_d": [0.7, 0.5, 0.2], "rho_s": 0.5, "shininess": 40.0})
    p = setup(scene, target_of(scene, TRUTH), free=free)
    fs, (sd,), base = p.fs, p.data, p.base
    _, unravel = fs.ravel(base)
    v = p.v0 * 1.1
    own = not fs.lights_free
    dense, r_dense = _dense_jtj(sd, unravel, v, own)
    gram, r_gram = _gram_jtj(sd, unravel, v, own)
    np.testing.assert_array_equal(r_gram, r_dense)
    assert np.all(np.diagonal(dense) > 0)
    np.testing.assert_allclose(gram, dense, rtol=1e-11, atol=1e-11 * np.max(np.abs(dense)))


@pytest.mark.parametrize(
    "shading, solver",
    [
        ("phong", "varpro"), ("gouraud", "varpro"), ("flat", "varpro"), ("phong", "lm"),
        pytest.param("gouraud", "lm", marks=pytest.mark.slow), pytest.param("flat", "lm", marks=pytest.mark.slow),
    ],
)
def test_exact_recovery_float64(shading, solver):
    """A float64 target rendered by phongfit is recovered to 1e-6 in every parameter."""
    scene = small(shading)
    start = scene.replace(material={"rho_a": 0.5, "rho_d": 0.5, "rho_s": 0.8, "shininess": 25.0})
    res = fit(start, target_of(scene, TRUTH), free=FREE, solver=solver, truth=TRUTH)
    assert res.converged, res.reason
    assert max(rel_err(res, TRUTH).values()) <= 1e-6, res.material
    assert res.rmse < 1e-9
    assert res.history[-1]["param_error"] <= 1e-6
    assert res.param_error == pytest.approx(max(rel_err(res, TRUTH).values()), abs=1e-12)


@pytest.mark.slow
def test_rgb_rhos_keep_their_shape():
    truth = {"rho_a": [0.3, 0.2, 0.1], "rho_d": [0.7, 0.5, 0.2], "rho_s": 0.5, "shininess": 60.0}
    scene = small(material={"rho_a": [1, 1, 1], "rho_d": [1, 1, 1], "rho_s": 1.0})
    res = fit(scene, target_of(scene, truth), truth=truth)
    assert res.converged
    assert isinstance(res.material["rho_d"], list) and isinstance(res.material["rho_s"], float)
    assert max(rel_err(res, truth).values()) <= 1e-6


@pytest.mark.parametrize("start", [
    {"rho_a": 0.003, "rho_d": 70.0, "rho_s": 0.005, "shininess": 1.0},
    {"rho_a": 30.0, "rho_d": 0.007, "rho_s": 50.0, "shininess": 1e4},
])
def test_far_start_converges(start):
    """varpro scans log s, so a start 100x off in every parameter reaches the truth."""
    scene = small()
    res = fit(scene.replace(material=start), target_of(scene, TRUTH), truth=TRUTH)
    assert res.converged
    assert max(rel_err(res, TRUTH).values()) <= 1e-6


def test_float32_recovery():
    scene = small()
    res = fit(scene, target_of(scene, TRUTH), dtype=jnp.float32, truth=TRUTH)
    assert res.dtype == "float32"
    assert max(rel_err(res, TRUTH).values()) <= 1e-3


def test_noisy_target_within_three_standard_errors():
    """With Gaussian noise, the Gauss-Newton standard errors cover the truth."""
    scene = small()
    img = target_of(scene, TRUTH)
    rng = np.random.default_rng(7)
    noisy = img.copy()
    noisy[..., :3] += rng.normal(0, 0.01, img[..., :3].shape)
    res = fit(scene, noisy, truth=TRUTH)
    assert res.converged
    assert 0.009 < res.rmse < 0.011
    for k in FREE:
        se = res.standard_errors[k]
        assert 0 < se < 0.1 * TRUTH[k]
        assert abs(res.material[k] - TRUTH[k]) <= 3 * se, (k, res.material[k], se)


@pytest.mark.slow
def test_joint_fit_two_cameras():
    scenes = [small(), pf.default_scene(camera={"eye": [3, 1, 2.5], "width": 64, "height": 64})]
    targets = [target_of(s, TRUTH) for s in scenes]
    res = fit(scenes, targets, truth=TRUTH)
    assert res.converged and len(res.pixels) == 2
    assert max(rel_err(res, TRUTH).values()) <= 1e-6


def test_free_light_with_fixed_reference_light():
    """rho_d and L_d of one of two lights: identifiable because the other light's L_d is fixed."""
    scene = small(lights=TWO_LIGHTS, material={"rho_a": TRUTH["rho_a"]})  # rho_a is not fitted
    truth_lights = json.loads(json.dumps(TWO_LIGHTS))
    truth_lights[1]["L_d"] = [0.5, 0.1, 0.4]
    target = np.asarray(pf.render(scene.replace(material=TRUTH, lights=truth_lights)))
    free = ("rho_d", "rho_s", "shininess", "lights[1].L_d")
    res = fit(scene, target, free=free, truth={**TRUTH, "lights": truth_lights})
    assert res.converged and res.param_error <= 1e-6
    np.testing.assert_allclose(res.lights[1]["L_d"], [0.5, 0.1, 0.4], rtol=1e-6)


def test_non_identifiable_products_are_refused():
    scene = small()
    with pytest.raises(FitError, match="only as a product"):
        fit(scene, target_of(scene, TRUTH), free=("rho_d", "L_d"))
    with pytest.raises(FitError, match="ambient"):
        fit(scene, target_of(scene, TRUTH), free=("rho_a", "lights[0].L_a"))
    with pytest.raises(FitError, match="unknown parameter"):
        fit(scene, target_of(scene, TRUTH), free=("rho_x",))


def test_masked_highlight_is_judged_from_the_fit():
    """With the highlight masked out (the lobe below 1e-6 of its peak at every fitted
    pixel), a clean target still determines rho_s and s through the lobe's tail, and
    varpro recovers them with nothing to warn of; under noise of 0.01 the tail no
    longer does, and the fit says so (from its standard errors)."""
    scene = small()
    img = target_of(scene, TRUTH)
    spec = np.asarray(pf.render(scene.replace(material=TRUTH), components=("specular",)))[..., 0]
    mask = spec < 1e-6 * spec.max()
    res = fit(scene, img, mask=mask, truth=TRUTH)
    assert res.pixels[0]["masked_out"] == int(np.sum(~mask))
    assert res.converged and res.param_error <= 1e-6 and res.warnings == []
    noisy = img.copy()
    noisy[..., :3] += np.random.default_rng(3).normal(0, 0.01, img[..., :3].shape)
    res = fit(scene, noisy, mask=mask)
    assert any("shininess" in w and "not determined" in w for w in res.warnings), res.warnings


def test_pixels_left_out_are_counted():
    scene = small()
    img = target_of(scene, TRUTH)
    covered = img[..., 3] == 1
    rows, cols = np.nonzero(covered)
    img[rows[:5], cols[:5], 1] = np.nan
    img[rows[5:12], cols[5:12], 0] = 9.0
    res = fit(scene, img, saturation=5.0, truth=TRUTH)
    px = res.pixels[0]
    assert px["nonfinite"] == 5 and px["saturated"] == 7
    assert px["used"] == int(np.sum(covered)) - 12
    assert res.param_error <= 1e-6
    rgb = fit(scene, img[..., :3], saturation=5.0)  # no alpha: coverage decides
    assert "alpha_below_1" not in rgb.pixels[0]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_one_view_fit_compiles_its_solve_ahead_for_the_data_it_then_has(dtype, monkeypatch):
    # the solve compiles from shapes known once the coverage is (`_fit._Ahead`), while
    # the factors compile: its key must be the one the prepared fit then has, with
    # pixels left out for every reason
    keys = []
    call = fit_module._Ahead.__call__

    def spy(self, i, n):
        call(self, i, n)
        keys.append(self.key)

    monkeypatch.setattr(fit_module._Ahead, "__call__", spy)
    scene = small()
    img = target_of(scene, TRUTH)
    rows, cols = np.nonzero(img[..., 3] == 1)
    img[rows[:5], cols[:5], 1] = np.nan
    img[rows[5:12], cols[5:12], 0] = 9.0
    img[rows[12:40], cols[12:40], 3] = 0.5
    mask = np.ones((64, 64), bool)
    mask[:20] = False
    p = setup(scene, img, mask=mask, saturation=5.0, dtype=dtype)
    assert keys == [p.key]
    assert fit_module.compile_program(p)[1] == 0.0  # found, not compiled again
    res = fit(scene, img, mask=mask, saturation=5.0, dtype=dtype, truth=TRUTH)
    assert res.param_error <= (1e-4 if dtype == np.float32 else 1e-6)
    assert res.compile_seconds >= 0 and res.raster_seconds >= 0
    # not where the shapes wait for the factors, nor for a live or a joint fit
    keys.clear()
    setup(small("gouraud"), target_of(small("gouraud"), TRUTH), dtype=dtype)
    setup(scene, img, dtype=dtype, progress=lambda _: None)
    setup([scene, scene], [img, img], dtype=dtype)
    assert keys == []


@pytest.mark.parametrize("bad", [np.zeros((32, 64, 4)), np.zeros((64, 64, 2)), np.zeros((64, 64))])
def test_bad_target_is_refused(bad):
    # a 2-D target breaks fit's annotation: the fit's own check, as a user's code meets it
    with annotations_unchecked() if bad.ndim != 3 else contextlib.nullcontext():
        with pytest.raises(FitError, match="expected 64x64 pixels"):
            fit(small(), bad)


def test_result_dict_is_json_and_complete():
    scene = small()
    res = fit(scene, target_of(scene, TRUTH), truth=TRUTH)
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    for k in ("material", "converged", "iterations", "fit_seconds", "compile_seconds", "raster_seconds",
              "rmse", "history", "standard_errors", "warnings", "reason"):
        assert k in d
    assert d["iterations"] == len(d["history"])
    ts = [h["t"] for h in d["history"]]
    assert ts == sorted(ts) and 0 < ts[-1] <= d["fit_seconds"]
    again = fit(scene, target_of(scene, TRUTH))
    assert again.compile_seconds == 0.0


@pytest.mark.gl
def test_recovery_from_glsl_target(gl_available):
    from phongfit.gl import render_glsl

    scene = small()
    target = np.asarray(render_glsl(scene.replace(material=TRUTH)))
    res = fit(scene, target, truth=TRUTH)
    assert max(rel_err(res, TRUTH).values()) <= 1e-3


@pytest.mark.parametrize("solver", ["lm", "gauss_newton", "dogleg", "bfgs"])
def test_optimistix_solvers_in_float32_with_x64_on(solver):
    """The pixels in float32, the solver's own state in float64 (x64 is on here):
    every optimistix solver runs and recovers an exact target."""
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 2}, camera={"width": 32, "height": 32})
    target = np.asarray(pf.render(scene.replace(material={"rho_d": 0.6, "shininess": 30.0}), dtype=jnp.float32))
    r = fit(scene, target, solver=solver, dtype=jnp.float32, free=["rho_d", "shininess"])
    assert r.converged and r.dtype == "float32", r.reason
    assert abs(r.material["rho_d"] - 0.6) < 1e-3 and abs(r.material["shininess"] - 30.0) < 0.05


def test_stacked_summary_equals_each_fit():
    """`summary` of a stack's statistics (fit_many's) is the summary of each fit: standard
    errors, unseen directions (a zero column, a repeated one) and non-finite J^T J alike."""
    from phongfit.fit._report import summary

    rng = np.random.default_rng(0)
    X = rng.normal(size=(5, 40, 6))
    JTJ = np.einsum("bni,bnj->bij", X, X)
    JTJ[2, :, 3] = JTJ[2, 3, :] = 0
    JTJ[3] = np.nan
    JTJ[4, :, 0], JTJ[4, 0, :] = JTJ[4, :, 1], JTJ[4, 1, :]
    stats = (JTJ, rng.uniform(1, 2, 5), np.full(5, 100.0), np.ones(5))
    for dtype in (np.float32, np.float64):
        stacked = summary(stats, dtype)
        np.testing.assert_array_equal(stacked[4], [0, 0, 1, 6, 1])
        for b in range(5):
            for one, many in zip(summary(tuple(x[b] for x in stats), dtype), stacked):
                np.testing.assert_array_equal(np.asarray(one, float), np.asarray(many[b], float))
