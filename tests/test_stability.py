"""Stiff and extreme cases (issue 12; docs/stability.md): each reproducer of the sweep
as a test. Visibility decides the same pixels traced and untraced in float32; the
float32 specular term holds to 1e-3 of float64 up to s = 1e7 (render and the
fitter's precomputation); varpro keeps s in its range and says when it runs off;
lm reaches high shininess and rho = 0, and says when it stops at a local minimum;
warnings come from the fit itself (J^T J, standard errors, the profile over s)."""

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf
from phongfit.fit import fit
from phongfit.fit._model import prepare
from phongfit.fit._params import Params, parse_free
from phongfit.fit._varpro import Projected

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, os.pardir, "experiments"))
import stability_cases as cases  # noqa: E402

FREE = ("rho_a", "rho_d", "rho_s", "shininess")
WEIGHTS = np.random.default_rng(0).uniform(0.5, 1.5, (48, 48, 4))


def sphere(near=0.1, far=20.0, n=48):
    return pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 3},
        camera={"eye": [0.3, 0.4, 3.5], "fov_y": 45.0, "near": near, "far": far, "width": n, "height": n},
    )


# -- 1. visibility: traced and untraced decide the same pixels in float32 ----------------


@pytest.mark.parametrize("near, far", [(0.1, 20.0), (1e-4, 1e4), (1e-6, 1e6)])
def test_traced_camera_renders_the_untraced_image_in_float32(near, far):
    """repro_nearfar_traced_f32 (x64 on: the in-trace pass runs inline): a render with a
    traced eye is the untraced one, pixel for pixel, at far/near up to 1e12."""
    sj = pf.to_jax(sphere(near, far), jnp.float32)
    plain = np.asarray(pf.render(sj, dtype=jnp.float32))
    render = jax.jit(lambda e: pf.render(eqx.tree_at(lambda s: s.camera.eye, sj, e), dtype=jnp.float32))
    traced = np.asarray(render(sj.camera.eye))
    assert plain.dtype == traced.dtype == np.float32
    np.testing.assert_array_equal(traced[..., 3], plain[..., 3])
    assert np.max(np.abs(traced - plain)) <= 1e-6


def _eye_loss(scene, dtype):
    sj = pf.to_jax(scene, dtype)
    w = jnp.asarray(WEIGHTS, dtype)
    return lambda e: jnp.sum(pf.render(eqx.tree_at(lambda s: s.camera.eye, sj, e), dtype=dtype) * w), sj.camera.eye


def test_eye_gradient_float32_at_near_1e6_far_1e6_matches_finite_differences():
    """The eye gradient (reverse and forward mode) in float32 at near 1e-6 / far 1e6
    against central differences of the float64 render: within 1e-3 (it was 56-80% off
    when the in-trace depth test ran in float32)."""
    scene = sphere(1e-6, 1e6)
    f32, e32 = _eye_loss(scene, jnp.float32)
    f64, e64 = _eye_loss(scene, jnp.float64)
    g_rev = np.asarray(jax.grad(f32)(e32), np.float64)
    h = 1e-5
    fd = np.array([(f64(e64 + h * d) - f64(e64 - h * d)) / (2 * h) for d in np.eye(3)])
    assert np.max(np.abs(g_rev - fd)) <= 1e-3 * np.max(np.abs(fd)), (g_rev, fd)
    for d in np.eye(3):
        t = float(jax.jvp(f32, (e32,), (jnp.asarray(d, jnp.float32),))[1])
        assert abs(t - fd @ d) <= 1e-3 * np.max(np.abs(fd)), (d, t, fd)


#: Run with JAX's float32 default (x64 off), as users do: prints, as JSON, the pixels
#: where the traced-eye render differs from the untraced one, the covered pixels, and
#: the float32 eye gradient of `_eye_loss`, reverse and forward mode.
_NO_X64 = """
import json, jax, jax.numpy as jnp, equinox as eqx, numpy as np, phongfit as pf
assert not jax.config.jax_enable_x64
sc = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 3},
                      camera={"eye": [0.3, 0.4, 3.5], "fov_y": 45.0, "near": 1e-6, "far": 1e6,
                              "width": 48, "height": 48})
sj = pf.to_jax(sc)
w = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (48, 48, 4)), jnp.float32)
render = lambda e: pf.render(eqx.tree_at(lambda s: s.camera.eye, sj, e), dtype=jnp.float32)
plain = np.asarray(pf.render(sj, dtype=jnp.float32))
traced = np.asarray(jax.jit(render)(sj.camera.eye))
f = lambda e: jnp.sum(render(e) * w)
rev = np.asarray(jax.grad(f)(sj.camera.eye)).tolist()
fwd = [float(jax.jvp(f, (sj.camera.eye,), (jnp.asarray(d, jnp.float32),))[1]) for d in np.eye(3)]
print(json.dumps([int(np.sum(np.abs(plain - traced).max(-1) > 1e-6)), int(plain[..., 3].sum()), rev, fwd]))
"""


@pytest.mark.slow
def test_traced_camera_in_float32_without_x64():
    """repro_nearfar_traced_f32 as users run it, with x64 off (the in-trace visibility
    then runs on the host through pure_callback, in float64): at near 1e-6 / far 1e6
    the traced render is the untraced one (half the covered pixels differed), and the
    float32 eye gradient, reverse and forward, is within 1e-3 of central differences
    of the float64 render (it was 56-80% off)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, "-c", _NO_X64], capture_output=True, text=True, env=env, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    differing, covered, rev, fwd = json.loads(out.stdout.strip().splitlines()[-1])
    assert covered > 800 and differing == 0
    f64, e64 = _eye_loss(sphere(1e-6, 1e6), jnp.float64)
    h = 1e-5
    fd = np.array([(f64(e64 + h * d) - f64(e64 - h * d)) / (2 * h) for d in np.eye(3)])
    for g in (rev, fwd):
        assert np.max(np.abs(np.asarray(g) - fd)) <= 1e-3 * np.max(np.abs(fd)), (g, fd)


# -- 4. float32 specular at high shininess -----------------------------------------------

MIRRORS = cases.mirror_cases()


@pytest.mark.parametrize("name", list(MIRRORS))
def test_float32_specular_peak_matches_float64_up_to_s_1e7(name):
    """repro_s1e7_float32: the sampled peak of the lobe (e^-0.5 at s = 1e5, 1e7) and
    the whole specular image in float32 are within 1e-3 (relative) of float64; x^s
    with x = -r.e rounded near 1 was 50% off at s = 1e7."""
    scene, _ = MIRRORS[name]
    im32 = np.asarray(pf.render(scene, components=("specular",), dtype=jnp.float32), np.float64)[..., :3]
    im64 = np.asarray(pf.render(scene, components=("specular",), dtype=jnp.float64))[..., :3]
    peak = im64.max()
    assert peak > 0.5 * 0.7 * 0.9 * np.exp(-0.5)  # the lobe is sampled near its peak
    assert abs(im32.max() / peak - 1) <= 1e-3
    assert np.max(np.abs(im32 - im64)) <= 1e-3 * peak


@pytest.mark.parametrize("name", list(MIRRORS))
def test_float32_specular_gradients_match_float64_up_to_s_1e7(name):
    """The gradients of the specular image in rho_s, s, the light's position and the
    eye, float32 against float64 (both reverse mode): within 1e-3 of the largest."""
    scene, _ = MIRRORS[name]
    getters = {
        "rho_s": lambda s: s.material.rho_s,
        "shininess": lambda s: s.material.shininess,
        "light": lambda s: s.lights[0].position,
        "eye": lambda s: s.camera.eye,
    }

    def grads(dtype):
        sj = pf.to_jax(scene, dtype)

        def f(*xs):
            sc = sj
            for get, x in zip(getters.values(), xs):
                sc = eqx.tree_at(get, sc, x)
            return jnp.sum(pf.render(sc, components=("specular",), dtype=dtype)[..., :3])

        x0 = tuple(get(sj) for get in getters.values())
        return [np.asarray(g, np.float64) for g in jax.grad(f, argnums=tuple(range(len(x0))))(*x0)]

    for key, g32, g64 in zip(getters, grads(jnp.float32), grads(jnp.float64)):
        assert np.max(np.abs(g32 - g64)) <= 1e-3 * np.max(np.abs(g64)), (key, g32, g64)


@pytest.mark.parametrize("name", list(MIRRORS))
def test_fitter_precomputation_float32_log_x(name):
    """The fitter stores log x per shading point (`_point_factors`): in float32 the lobe
    exp(s log x) it gives is within 1e-3 (relative) of float64's wherever the lobe is
    above 1e-3."""
    scene, _ = MIRRORS[name]
    s = float(scene.material.shininess)
    target = np.zeros((scene.camera.height, scene.camera.width, 3))
    sd32, _, _ = prepare(scene, target, dtype=np.float32)
    sd64, _, _ = prepare(scene, target, dtype=np.float64)
    lobe32 = np.exp(s * np.asarray(sd32.logx, np.float64))
    lobe64 = np.exp(s * np.asarray(sd64.logx))
    seen = (np.asarray(sd64.sw) > 0) & (lobe64 > 1e-3)
    assert seen.sum() >= 1 and lobe64[seen].max() > 0.6
    assert np.max(np.abs(lobe32[seen] / lobe64[seen] - 1)) <= 1e-3


# -- 2, 3, 5. the fitter ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def noisy_clean():
    return cases.noisy_highlight(0)[2]


def _flagged(res) -> bool:
    return (not res.converged) or bool(res.warnings)


def _off(res, truth) -> dict:
    """Per parameter: error / max(5 standard errors, 5% of the truth) (> 1: off)."""
    out = {}
    for k in FREE:
        se = res.standard_errors[k]
        allowed = max(5 * (se if se is not None else np.inf), 0.05 * abs(truth[k]))
        out[k] = abs(res.material[k] - truth[k]) / allowed
    return out


@pytest.mark.parametrize("seed", [104, 106])
def test_varpro_noisy_sharp_highlight_stays_in_range_and_is_flagged(seed, noisy_clean):
    """repro_varpro_noise_blowup: s = 2000 under noise 0.05 (one pixel sees the
    highlight): varpro returned converged=True with rho_s ~ 1e105 and s ~ 4e5. s stays
    in [1e-3, 1e5]; an s that runs off to its bound, or a plateau that reaches it, is not
    called converged."""
    scene, target, _ = cases.noisy_highlight(seed, noisy_clean)
    res = fit(scene, target, solver="varpro")
    s = res.material["shininess"]
    assert 1e-3 <= s <= 1e5 * (1 + 1e-12)
    assert np.isfinite(res.material["rho_s"])
    if max(_off(res, cases.NOISY_TRUTH).values()) > 1:
        assert not res.converged, res.reason
        assert "bound" in res.reason or "runs off" in res.reason


def test_lm_local_minimum_is_not_called_converged(noisy_clean):
    """repro_varpro_noise_blowup, seed 108: lm stopped at s = 54 (truth 2000) with
    standard errors 27-50x too small and said converged; varpro's profile finds a
    lower RSS at s ~ 1700, so lm's answer is reported as a local minimum."""
    scene, target, _ = cases.noisy_highlight(108, noisy_clean)
    res = fit(scene, target, solver="lm")
    if max(_off(res, cases.NOISY_TRUTH).values()) > 1:
        assert not res.converged
        assert "local minimum" in res.reason
        assert res.warnings


def _seed_fits(seeds, solvers, clean):
    for seed in seeds:
        scene, target, _ = cases.noisy_highlight(seed, clean)
        for solver in solvers:
            yield seed, solver, fit(scene, target, solver=solver)


@pytest.mark.parametrize("solver", ["varpro", pytest.param("lm", marks=pytest.mark.slow)])
def test_ten_noisy_seeds_are_right_or_flagged(solver, noisy_clean):
    """Issue 12's bar: in 10 noisy seeds (100-109) of the s = 2000 case, no fit is off
    by more than max(5 standard errors, 5%) in any parameter without being flagged
    (converged False, or a warning)."""
    bad = []
    for seed, _, res in _seed_fits(range(100, 110), (solver,), noisy_clean):
        off = _off(res, cases.NOISY_TRUTH)
        if max(off.values()) > 1 and not _flagged(res):
            bad.append((seed, res.material, res.standard_errors))
    assert not bad, bad


def _blob_target(material, n=64):
    scene = pf.default_scene(camera={"width": n, "height": n})
    return scene, np.array(pf.render(scene.replace(material=material), dtype=jnp.float64))


@pytest.mark.parametrize("s", [1e4, 2e4])
def test_lm_reaches_high_shininess_or_says_it_did_not(s):
    """lm stalled at s ~ 140 for targets with s >= 1e4 (damping lambda I against a
    Jacobian column that shrinks like s^-1/2). With Moré's scaling and the highlight
    measured at its brightest pixel it reaches s = 1e4 from the default start; at
    2e4 the highlight is a single pixel of 4e-6 and lm's answer, when it misses, is
    not called converged."""
    truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": s}
    scene, target = _blob_target(truth)
    res = fit(scene, target, solver="lm", truth=truth)
    if s == 1e4:
        assert res.converged, res.reason
        assert res.param_error <= 1e-6
    elif res.param_error > 1e-3:
        assert not res.converged


def test_lm_reaches_rho_zero():
    """A matte target (rho_s = 0, s fixed): lm in log space could not reach rho_s = 0
    and hit its step limit; lm works on |z| and gets there to its tolerance."""
    truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.0, "shininess": 40.0}
    scene, target = _blob_target(truth)
    res = fit(scene, target, solver="lm", free=("rho_a", "rho_d", "rho_s"))
    assert res.converged, res.reason
    assert res.material["rho_s"] <= 1e-8
    assert abs(res.material["rho_d"] - 0.7) <= 1e-8 and abs(res.material["rho_a"] - 0.3) <= 1e-8


def test_float32_faint_highlight_is_right_or_not_converged():
    """repro_f32_faint_highlight: s = 2e4, the highlight 4.4e-6 on one pixel. float32
    varpro returned rho_s = 0 with converged=True (its normal equations cancelled
    the highlight away). In float32 the highlight is now seen by the projected
    problem, and an answer more than 5% off is not called converged."""
    truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 2e4}
    scene = pf.default_scene(camera={"width": 64, "height": 64})
    target = np.array(pf.render(scene.replace(material=truth), dtype=jnp.float32))
    for solver in ("varpro", "lm"):
        res = fit(scene, target, solver=solver, dtype=jnp.float32, truth=truth)
        if res.converged:
            assert res.param_error <= 0.05, (solver, res.material)


def test_float32_projected_problem_sees_a_faint_highlight():
    """The RSS of the projected problem in float32 at the true s is the highlight's
    energy below the specular-free fit (not lost to cancellation)."""
    truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 2e4}
    scene = pf.default_scene(camera={"width": 64, "height": 64})
    target = np.array(pf.render(scene.replace(material=truth), dtype=jnp.float32))
    spec = np.array(pf.render(scene.replace(material=truth), components=("specular",), dtype=jnp.float64))
    energy = float(np.sum(spec[..., :3] ** 2))
    fs = parse_free(FREE, [scene])
    sd, _, _ = prepare(scene, target, dtype=np.float32)
    prob = Projected.build(fs, (sd,), jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), Params.of_scene(scene)))
    rss_true, v = prob.point(jnp.log(jnp.float32(2e4)))
    rss_none = float(jnp.sum(prob.residual(jnp.log(jnp.float32(0.1)))[0] ** 2) * prob.n)
    assert energy > 1e-11
    assert rss_none - float(rss_true) >= 0.9 * energy, (rss_none, float(rss_true), energy)
    assert abs(float(v[2]) / 0.5 - 1) <= 0.05


def test_clean_sharp_highlight_is_recovered_without_a_warning():
    """The lobe threshold ("no pixel sees the highlight") fired at s = 2000 on a clean
    target that is recovered exactly; judged from the fit, there is nothing to warn of."""
    truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 2000.0}
    scene, target = _blob_target(truth)
    res = fit(scene, target, truth=truth)
    assert res.converged and res.param_error <= 1e-8
    assert res.warnings == []


def test_highlight_free_target_is_flagged():
    """s = 1e5: the highlight is below rounding in every pixel, so nothing determines s
    (the lobe threshold did not fire there: it was judged at an arbitrary fitted s)."""
    truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 1e5}
    scene, target = _blob_target(truth)
    for solver in ("varpro", "lm"):
        res = fit(scene, target, solver=solver)
        assert _flagged(res)
        assert (not res.converged) or any("shininess" in w for w in res.warnings), (solver, res.warnings)


def test_conditioning_is_flat_only_with_column_scaling():
    """docs/fitting.md's statement: at the solution, cond(J^T J) grows with s in (rho, s)
    and in (rho, log s); only scaling each column (Jacobi) makes it flat."""
    conds = {}
    for s in (10.0, 100.0, 1000.0):
        truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": s}
        scene, target = _blob_target(truth)
        fs = parse_free(FREE, [scene])
        sd, _, _ = prepare(scene, target)
        base = jax.tree.map(jnp.asarray, Params.of_scene(scene))
        conds[s] = jacobian_conditions(fs, sd, base, truth)
    natural = [conds[s]["natural"] for s in conds]
    logs = [conds[s]["log_s"] for s in conds]
    scaled = [conds[s]["scaled"] for s in conds]
    assert natural[2] / natural[0] > 1e4 and logs[2] / logs[0] > 1e1
    assert max(scaled) / min(scaled) < 10


def jacobian_conditions(fs, sd, base, truth) -> dict:
    """cond(J^T J) at the truth in (rho, s), in (rho, log s), and Jacobi-scaled."""
    from phongfit.fit._solve import natural_residual

    v = jnp.asarray([truth[k] for k in FREE])
    J = np.asarray(jax.jacfwd(lambda vv: natural_residual(fs, vv, base, (sd,)))(v))
    out = {"natural": np.linalg.cond(J.T @ J)}
    Jl = J * np.array([1, 1, 1, truth["shininess"]])  # d/d log s = s d/ds
    out["log_s"] = np.linalg.cond(Jl.T @ Jl)
    Js = J / np.linalg.norm(J, axis=0)
    out["scaled"] = np.linalg.cond(Js.T @ Js)
    return out


# -- a point light exactly on a vertex: no derivative exists ------------------------------


def test_light_on_a_vertex_is_a_pole_with_a_zero_gradient():
    """repro_light_on_vertex_gouraud: a point light on a visible vertex with attenuation
    [0, 0, 1]. The image has a pole there (1/d^2 at the vertex; on a convex mesh every
    other point is lit from behind): moving the light out by h brightens it like 1/h^2,
    moving it in changes nothing. Gouraud's gradient is the inside one, exactly 0, and
    finite (documented in docs/stability.md: no derivative exists there)."""
    scene, _ = cases.cases()["light_on_vertex"]
    sj = pf.to_jax(scene, jnp.float64)
    get = lambda s: s.lights[0].position  # noqa: E731
    x0 = get(sj)
    n = x0 / jnp.linalg.norm(x0)  # the sphere's outward normal at the vertex

    def f(x):
        return jnp.mean(pf.render(eqx.tree_at(get, sj, x), shading="gouraud")[..., :3])

    v, g = jax.value_and_grad(f)(x0)
    assert np.isfinite(float(v)) and np.all(np.asarray(g) == 0)
    inside = [float(f(x0 - h * n) - v) for h in (1e-2, 1e-4)]
    outside = [float(f(x0 + h * n) - v) for h in (1e-2, 1e-3)]
    assert inside == [0.0, 0.0]
    assert outside[1] > 50 * outside[0] > 0  # ~1/h^2
