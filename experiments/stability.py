"""docs/stability.md: stiff and extreme cases, float32 and float64, values, gradients and fits.

For every case of `stability_cases.py` (the sweep of issue 12, and the mirror
planes that sample the specular lobe at its peak up to s = 1e7) and each dtype:

- value: max |I - I_float64| of the image (RGB) over its largest value, and the
  pixels where a render with a traced eye differs from the untraced one (its
  coverage, or a colour by more than 1e-6 of the image's largest value, or 1e-6);
- gradients: the loss sum(I * W) (fixed random weights W) differentiated in rho_s,
  the shininess, the light's position (or direction) and the eye, reverse mode
  (`jax.grad`) and forward mode (`jax.jacfwd`), against central differences of the
  float64 render in each coordinate; per parameter the error is
  max |g_AD - g_FD| / max(max |g_FD|, 1e-6 |L|), derivatives taken per relative
  change of the parameter (times its scale); a parameter whose differences with h
  and 2h disagree by more than 1e-4 has no derivative to compare with (a pole, a
  visibility edge) and says so;
- fits: the case's material recovered with varpro and lm from the start
  {0.5, 0.5, 0.5, s = 10}, on a float64 target: the largest relative error over
  (rho_a, rho_d, rho_s, s) and the verdict (converged, warnings).

Then the reproducers as users run them: float32 with x64 off (traced eye at
near/far up to 1e-6/1e6, in a subprocess), the sampled specular peak up to s = 1e7,
the noisy s = 2000 target in 10 seeds with both solvers and dtypes, the
conditioning of J^T J at the solution, and the light on a vertex.

    .venv/bin/python experiments/stability.py            # everything; writes docs/stability.md
    .venv/bin/python experiments/stability.py --quick    # a few cases, no doc
    .venv/bin/python experiments/stability.py --only-doc # re-render the doc from the saved JSON

Every number is deterministic (seeds: the weights 0, the noise 100-109). Results go
to experiments/out/stability/results.json.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import phongfit as pf  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import stability_cases as cases  # noqa: E402

from phongfit._bars import progress  # noqa: E402

DTYPES = ("float32", "float64")
SOLVERS = ("varpro", "lm")
FREE = ("rho_a", "rho_d", "rho_s", "shininess")
START = {"rho_a": 0.5, "rho_d": 0.5, "rho_s": 0.5, "shininess": 10.0}
NOISY_SEEDS = range(100, 110)
DOC = os.path.join(ROOT, "docs", "stability.md")
OUT = os.path.join(HERE, "out", "stability")


def _get(name, scene):
    if name == "rho_s":
        return lambda s: s.material.rho_s
    if name == "shininess":
        return lambda s: s.material.shininess
    if name == "eye":
        return lambda s: s.camera.eye
    if isinstance(scene.lights[0], pf.PointLight):
        return lambda s: s.lights[0].position
    return lambda s: s.lights[0].direction


PARAMS = ("rho_s", "shininess", "light", "eye")


def _loss(scene, names, dtype, weights):
    sj = pf.to_jax(scene, dtype)
    w = jnp.asarray(weights, dtype)
    getters = [_get(n, scene) for n in names]

    def f(*xs):
        sc = sj
        for get, x in zip(getters, xs):
            sc = eqx.tree_at(get, sc, x)
        return jnp.sum(pf.render(sc, dtype=dtype) * w)

    return f, tuple(get(sj) for get in getters)


def _scales(names, x0, length):
    """Each parameter's scale: derivatives are taken per relative change."""
    return [1.0 if n == "rho_s" else float(x) if n == "shininess" else length for n, x in zip(names, x0)]


def case_row(name, scene, length, weights):
    """The value and gradient cells of one case, both dtypes."""
    names = PARAMS
    img64 = np.asarray(pf.render(scene, dtype=jnp.float64))
    row = {"name": name, "pixels": int(img64[..., 3].sum())}
    f64, x64 = _loss(scene, names, jnp.float64, weights)
    scales = _scales(names, x64, length)
    L = float(f64(*x64))
    fd, fd_ok = [], []
    for i, sc in enumerate(scales):
        size = int(np.size(x64[i]))
        g, ok = np.zeros(size), True
        for c in range(size):
            e = np.zeros(size)
            e[c] = 1.0
            vals = []
            for h in (1e-6, 2e-6):
                step = jnp.asarray(h * sc * e.reshape(np.shape(x64[i])), x64[i].dtype)
                plus = [x if j != i else x + step for j, x in enumerate(x64)]
                minus = [x if j != i else x - step for j, x in enumerate(x64)]
                vals.append(float(f64(*plus) - f64(*minus)) / (2 * h))  # per relative change
            g[c] = vals[0]
            ok &= abs(vals[0] - vals[1]) <= 1e-4 * max(abs(vals[0]), 1e-6 * abs(L))
        fd.append(g)
        fd_ok.append(bool(ok))
    row["fd"] = {n: g.tolist() for n, g in zip(names, fd)}
    row["fd_smooth"] = dict(zip(names, fd_ok))
    for dt in DTYPES:
        dtype = jnp.dtype(dt)
        img = np.asarray(pf.render(scene, dtype=dtype), np.float64)
        sj = pf.to_jax(scene, dtype)
        traced = np.asarray(jax.jit(lambda e, sj=sj, dtype=dtype: pf.render(eqx.tree_at(lambda s: s.camera.eye, sj, e), dtype=dtype))(
            sj.camera.eye), np.float64)
        f, x0 = _loss(scene, names, dtype, weights)
        rev = jax.grad(f, argnums=tuple(range(len(names))))(*x0)
        fwd = jax.jacfwd(f, argnums=tuple(range(len(names))))(*x0)
        cell = {
            "value": float(np.max(np.abs(img[..., :3] - img64[..., :3])) / max(np.max(np.abs(img64[..., :3])), 1e-300)),
            # coverage that differs, or a colour by more than 1e-6 of the image's largest
            "traced_px": int(np.sum((traced[..., 3] != img[..., 3])
                                    | (np.max(np.abs(traced - img)[..., :3], -1) > 1e-6 * max(np.max(np.abs(img[..., :3])), 1)))),
            "finite": bool(np.all(np.isfinite(img)) and all(np.all(np.isfinite(np.asarray(g))) for g in rev)),
        }
        for mode, grads in (("rev", rev), ("fwd", fwd)):
            errs = {}
            for n, g, sc, ref in zip(names, grads, scales, fd):
                ad = np.asarray(g, np.float64).ravel() * sc
                errs[n] = float(np.max(np.abs(ad - ref)) / max(np.max(np.abs(ref)), 1e-6 * abs(L)))
            cell[mode] = errs
        row[dt] = cell
    return row


def fit_cells(name, scene):
    truth = {k: float(np.asarray(getattr(scene.material, k))) for k in FREE}
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    start = scene.replace(material=START)
    out = {"truth": truth}
    for dt in DTYPES:
        for solver in SOLVERS:
            try:
                r = pf.fit(start, target, solver=solver, dtype=jnp.dtype(dt), truth=truth)
            except pf.FitError as err:
                out[f"{dt}/{solver}"] = {"error": str(err)}
                continue
            out[f"{dt}/{solver}"] = {
                "err": _rel_err(r.material, truth),
                "converged": r.converged,
                "reason": r.reason,
                "warnings": r.warnings,
                "iterations": r.iterations,
                "material": r.material,
            }
    return out


def _rel_err(material, truth):
    return max(abs(material[k] - truth[k]) / max(abs(truth[k]), 1e-12) if truth[k] else abs(material[k])
               for k in FREE)


# -- the reproducers ---------------------------------------------------------------------------

_NEAR_FAR = """
import json, jax, jax.numpy as jnp, equinox as eqx, numpy as np, phongfit as pf
assert not jax.config.jax_enable_x64
out = []
w = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (48, 48, 4)), jnp.float32)
for near, far in [(0.1, 20.0), (1e-4, 1e4), (1e-6, 1e6)]:
    sc = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 3},
                          camera={"eye": [0.3, 0.4, 3.5], "fov_y": 45.0, "near": near, "far": far,
                                  "width": 48, "height": 48})
    sj = pf.to_jax(sc)
    render = lambda e: pf.render(eqx.tree_at(lambda s: s.camera.eye, sj, e), dtype=jnp.float32)
    plain = np.asarray(pf.render(sj, dtype=jnp.float32))
    traced = np.asarray(jax.jit(render)(sj.camera.eye))
    g = np.asarray(jax.grad(lambda e: jnp.sum(render(e) * w))(sj.camera.eye)).tolist()
    out.append([near, far, int(np.sum(np.abs(plain - traced).max(-1) > 1e-6)), int(plain[..., 3].sum()), g])
print(json.dumps(out))
"""


def near_far_without_x64():
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    res = subprocess.run([sys.executable, "-c", _NEAR_FAR], capture_output=True, text=True, env=env, check=True)
    rows = json.loads(res.stdout.strip().splitlines()[-1])
    w = np.random.default_rng(0).uniform(0.5, 1.5, (48, 48, 4))
    out = []
    for near, far, differing, covered, g in rows:
        sc = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 3},
                              camera={"eye": [0.3, 0.4, 3.5], "fov_y": 45.0, "near": near, "far": far,
                                      "width": 48, "height": 48})
        sj = pf.to_jax(sc, jnp.float64)
        f = lambda e, sj=sj: jnp.sum(pf.render(eqx.tree_at(lambda s: s.camera.eye, sj, e), dtype=jnp.float64) * w)  # noqa: E731
        e0 = sj.camera.eye
        fd = np.array([(f(e0 + 1e-5 * d) - f(e0 - 1e-5 * d)) / 2e-5 for d in np.eye(3)])
        out.append({"near": near, "far": far, "differing": differing, "covered": covered,
                    "grad_err": float(np.max(np.abs(np.asarray(g) - fd)) / np.max(np.abs(fd)))})
    return out


def mirror_peaks():
    out = []
    for name, (scene, _) in cases.mirror_cases().items():
        pk = {}
        for dt in DTYPES:
            im = np.asarray(pf.render(scene, components=("specular",), dtype=jnp.dtype(dt)), np.float64)
            pk[dt] = float(im[..., :3].max())
        out.append({"name": name, "s": float(scene.material.shininess), **pk,
                    "rel": abs(pk["float32"] / pk["float64"] - 1)})
    return out


def noisy_seeds():
    out = []
    clean = None
    for seed in NOISY_SEEDS:
        scene, target, clean = cases.noisy_highlight(seed, clean)
        for dt in DTYPES:
            for solver in SOLVERS:
                r = pf.fit(scene, target, solver=solver, dtype=jnp.dtype(dt))
                off = {}
                for k in FREE:
                    se = r.standard_errors[k]
                    allowed = max(5 * (se if se is not None else math.inf), 0.05 * cases.NOISY_TRUTH[k])
                    off[k] = abs(r.material[k] - cases.NOISY_TRUTH[k]) / allowed
                out.append({"seed": seed, "dtype": dt, "solver": solver, "material": r.material,
                            "standard_errors": r.standard_errors, "converged": r.converged, "reason": r.reason,
                            "warnings": r.warnings, "off": max(off.values()),
                            "flagged": (not r.converged) or bool(r.warnings)})
    return out


def conditioning():
    from phongfit.fit._model import prepare
    from phongfit.fit._params import Params, parse_free
    from phongfit.fit._solve import natural_residual

    out = []
    for s in (10.0, 100.0, 1000.0, 1e4):
        truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": s}
        scene = pf.default_scene(camera={"width": 64, "height": 64})
        target = np.asarray(pf.render(scene.replace(material=truth), dtype=jnp.float64))
        fs = parse_free(FREE, [scene])
        sd, _, _ = prepare(scene, target)
        base = jax.tree.map(jnp.asarray, Params.of_scene(scene))
        v = jnp.asarray([truth[k] for k in FREE])
        J = np.asarray(jax.jacfwd(lambda vv, fs=fs, base=base, sd=sd: natural_residual(fs, vv, base, (sd,)))(v))
        Jl = J * np.array([1, 1, 1, s])
        Js = J / np.linalg.norm(J, axis=0)
        out.append({"s": s, "natural": float(np.linalg.cond(J.T @ J)), "log_s": float(np.linalg.cond(Jl.T @ Jl)),
                    "scaled": float(np.linalg.cond(Js.T @ Js))})
    return out


def light_on_vertex():
    scene, _ = cases.cases()["light_on_vertex"]
    sj = pf.to_jax(scene, jnp.float64)
    out = {}
    for shading in ("gouraud", "flat", "phong"):
        f = lambda x, shading=shading: jnp.mean(  # noqa: E731
            pf.render(eqx.tree_at(lambda s: s.lights[0].position, sj, x), shading=shading, dtype=jnp.float64)[..., :3])
        x0 = sj.lights[0].position
        n = x0 / jnp.linalg.norm(x0)
        g = float(jax.grad(f)(x0) @ n)
        fd = {h: float((f(x0 + h * n) - f(x0 - h * n)) / (2 * h)) for h in (1e-2, 1e-4, 1e-6)}
        out[shading] = {"ad": g, "fd": fd}
    return out


# -- the document ------------------------------------------------------------------------------


def _e(x) -> str:
    if x is None:
        return "n/a"
    if x == 0:
        return "0"
    return f"{x:.0e}" if x < 1e-2 else f"{x:.2g}"


def _grad_cell(row, dt, mode):
    errs = row[dt][mode]
    rough = [n for n in PARAMS if not row["fd_smooth"][n]]
    smooth = {n: e for n, e in errs.items() if row["fd_smooth"][n]}
    if not smooth:
        return "no derivative (FD h/2h disagree)"
    worst = max(smooth, key=smooth.get)
    s = _e(smooth[worst]) + (f" ({worst})" if smooth[worst] > 1e-3 else "")
    if rough:
        s += " ; no derivative: " + ", ".join(rough)
    return s


def _fit_cell(cell):
    if "error" in cell:
        return "refused: " + cell["error"].split(":")[0]
    flag = "conv" if cell["converged"] else "**not conv**"
    w = f", {len(cell['warnings'])} warn" if cell["warnings"] else ""
    return f"{_e(cell['err'])} {flag}{w}"


def _flag_short(cell):
    if cell["converged"]:
        return "converged"
    r = cell["reason"]
    for key in ("runs off", "bound", "local minimum", "step limit", "non-finite"):
        if key in r:
            return key
    return r


def document(res) -> str:
    rows = res["matrix"]
    L = []
    add = L.append
    add("# Numerical stability: stiff and extreme cases")
    add("")
    add(f"Generated by `experiments/stability.py` (phongfit {pf.__version__}, jax {res['jax']}, CPU; "
        f"{res['seconds'] / 60:.0f} min on this 2-core machine shared with other jobs). Every number is "
        "deterministic: rerun the script and they come back the same (seeds: weights 0, noise 100-109). "
        "The cases are `experiments/stability_cases.py`; the tests that hold the fixes are "
        "`tests/test_stability.py`.")
    add("")
    add("## What phongfit guarantees, and what it does not")
    add("")
    for line in guarantees(res):
        add(line)
    add("")
    add("## The matrix")
    add("")
    add("Per case and dtype. **value**: max |I - I_float64| over the image (RGB), relative to the image's "
        "largest value; **traced**: pixels where a render "
        "with a traced eye (what eye gradients use) differs from the untraced one (coverage, or colour by more than "
        "1e-6 of the image's largest value). **reverse / forward**: the "
        "largest error over rho_s, s, the light and the eye of the gradient against central differences of the "
        "float64 render in each coordinate (per relative change; max |AD - FD| / max(max |FD|, 1e-6 |L|) per "
        "parameter); the worst parameter is named "
        "when above 1e-3; 'no derivative' where the differences at h and 2h disagree (a pole or a visibility "
        "edge at the point). **varpro / lm**: largest relative error over (rho_a, rho_d, rho_s, s) of a fit of "
        "the case's own material from {0.5, 0.5, 0.5, s = 10} to a float64 target, with its verdict: conv "
        "(converged) or **not conv**, and the number of warnings.")
    add("")
    add("| case | dtype | value | traced | reverse | forward | varpro | lm |")
    add("|---|---|---|---|---|---|---|---|")
    for row in rows:
        fits = res["fits"][row["name"]]
        for dt in DTYPES:
            c = row[dt]
            add(f"| {row['name'] if dt == 'float32' else ''} | {dt} | {_e(c['value'])} | {c['traced_px']} | "
                f"{_grad_cell(row, dt, 'rev')} | {_grad_cell(row, dt, 'fwd')} | "
                f"{_fit_cell(fits[dt + '/varpro'])} | {_fit_cell(fits[dt + '/lm'])} |")
    add("")
    add("Fits that are not converged or warn, and why:")
    add("")
    for row in rows:
        fits = res["fits"][row["name"]]
        notes = []
        for key in (f"{dt}/{s}" for dt in DTYPES for s in SOLVERS):
            c = fits[key]
            if "error" in c or c["converged"] and not c["warnings"]:
                continue
            what = c["reason"] if not c["converged"] else "converged"
            notes.append(f"{key}: {what}" + ("; " + "; ".join(c["warnings"]) if c["warnings"] else ""))
        if notes:
            add(f"- **{row['name']}** (s = {fits['truth']['shininess']:g}): " + " | ".join(notes))
    add("")
    add("## The reproducers")
    add("")
    add("### float32, far/near up to 1e12, traced camera (x64 off, as users run it)")
    add("")
    add("The visibility pass always runs in float64 with int64 keys: concrete inputs under `jax.enable_x64`, "
        "inline when x64 is on, and through `jax.pure_callback` inside a float32 trace. The eye gradient is "
        "float32 reverse mode against central differences of the float64 render (h = 1e-5).")
    add("")
    add("| near | far | traced pixels differing | covered | eye gradient error |")
    add("|---|---|---|---|---|")
    for r in res["near_far"]:
        add(f"| {r['near']:g} | {r['far']:g} | {r['differing']} | {r['covered']} | {_e(r['grad_err'])} |")
    add("")
    add("phongfit 0.1 (float32 in-trace visibility): 449 of 912 pixels differed at 1e-6/1e6 and the eye "
        "gradient was 56-80% off.")
    add("")
    add("### float32 specular at high shininess")
    add("")
    add("The sampled peak of the lobe on the mirror planes (1 - x = 0.5 / s at one pixel centre). "
        "`light_terms` computes log x as log1p(-|r + e|^2 / 2) near the peak (1 - x without cancellation); "
        "the fitter stores the same log x.")
    add("")
    add("| case | s | peak float32 | peak float64 | relative difference |")
    add("|---|---|---|---|---|")
    for r in res["mirror"]:
        add(f"| {r['name']} | {r['s']:g} | {r['float32']:.6g} | {r['float64']:.6g} | {_e(r['rel'])} |")
    add("")
    add("phongfit 0.1: 3e-6 at s = 1e3, 6.8e-4 at 1e5, 50% at 1e7. GLSL's `pow` has the old behaviour; the GLSL "
        "parity scenes stay at shininess where the two agree.")
    add("")
    add("### Noisy sharp highlight: s = 2000, noise 0.05, 10 seeds")
    add("")
    add("The 64x64 blob; the highlight covers one pixel above half its peak (0.09 against noise 0.05). "
        "**off** is max over the parameters of |error| / max(5 standard errors, 5% of the truth): above 1 the fit "
        "is wrong by that bar. **flagged**: not converged, or a warning. The bar of issue 12: no fit off and not "
        "flagged.")
    add("")
    add("| seed | dtype | solver | rho_s | s | off | verdict | warnings |")
    add("|---|---|---|---|---|---|---|---|")
    unflagged_off = 0
    for r in res["noisy"]:
        m = r["material"]
        bad = r["off"] > 1 and not r["flagged"]
        unflagged_off += bad
        warn = "; ".join(w.split(":")[0] for w in r["warnings"]) or "-"
        add(f"| {r['seed']} | {r['dtype']} | {r['solver']} | {m['rho_s']:.3g} | {m['shininess']:.4g} | "
            f"{r['off']:.2g}{' **UNFLAGGED**' if bad else ''} | {_flag_short(r)} | {warn} |")
    add("")
    n = len(res["noisy"])
    add(f"{unflagged_off} of {n} fits are off without a flag. phongfit 0.1: varpro returned rho_s between 1e20 "
        "and 1e105 and s up to 4.3e5 in 4 of 10 seeds (2 converged); lm converged to s = 12 and 54 with standard "
        "errors 27-50x too small.")
    add("")
    add("Why nearly every seed warns: one pixel sees the highlight, so a lobe at s = 1e5 with rho_s ~ 1e24 fits "
        "that pixel's noise exactly and its RSS stays within 9 sigma^2 of the fit's. The data do not determine s "
        "here, and the fit says so (the profile of the least RSS over s, `fit/_varpro.py`).")
    add("")
    add("### Conditioning of J^T J at the solution")
    add("")
    add("The blob, 64x64, clean target, J in the four parameters at the truth.")
    add("")
    add("| s | cond, (rho, s) | cond, (rho, log s) | cond, columns scaled to 1 |")
    add("|---|---|---|---|")
    for r in res["conditioning"]:
        add(f"| {r['s']:g} | {r['natural']:.1e} | {r['log_s']:.1e} | {r['scaled']:.1f} |")
    add("")
    c = {r["s"]: r for r in res["conditioning"]}
    flat = [c[s]["scaled"] for s in (10.0, 100.0, 1000.0)]
    add(f"Log space removes a factor s^2 from the growth, not the growth: only scaling each column to unit norm "
        f"(Jacobi, as the standard errors do, and as Moré's damping in lm does) makes it flat, {min(flat):.0f} to "
        f"{max(flat):.0f} for s = 10 to 1000. At s = 1e4, where one pixel carries the highlight, even the scaled "
        f"condition number is {c[1e4]['scaled']:.1e}: the data barely determine (rho_s, s) there.")
    add("")
    add("### A point light exactly on a vertex (attenuation [0, 0, 1])")
    add("")
    add("d(mean image)/d(light position) along the outward normal at the vertex, AD against central "
        "differences.")
    add("")
    add("| shading | AD | FD h = 1e-2 | FD h = 1e-4 | FD h = 1e-6 |")
    add("|---|---|---|---|---|")
    for sh, r in res["light_on_vertex"].items():
        fd = r["fd"]
        add(f"| {sh} | {r['ad']:.3g} | " + " | ".join(f"{fd[k]:.3g}" for k in sorted(fd, key=float, reverse=True)) + " |")
    add("")
    add("The image has a pole there (1/d^2 at the vertex; on the convex sphere every other vertex is lit from "
        "behind): moving the light out by h brightens it like 1/h^2, moving it in changes nothing. No derivative "
        "exists; Gouraud and flat return the inside one, 0. Phong shading samples no pixel at the vertex and its "
        "gradient is fine.")
    add("")
    return "\n".join(L)


def guarantees(res) -> list:
    rows = {r["name"]: r for r in res["matrix"]}
    sing = lambda r: not all(r["fd_smooth"].values())  # noqa: E731
    low_s = [r for n, r in rows.items() if "1e+07" not in n and "s=1e+07" not in n]
    v32 = max(r["float32"]["value"] for r in low_s)
    v32_all = max(r["float32"]["value"] for r in rows.values())
    traced = max(r[dt]["traced_px"] for r in rows.values() for dt in DTYPES)
    g64 = max(max(r["float64"][m][p] for m in ("rev", "fwd") for p in PARAMS if r["fd_smooth"][p])
              for r in rows.values() if any(r["fd_smooth"].values()))
    def worst32(r):
        return max(r["float32"][m][p] for m in ("rev", "fwd") for p in PARAMS if r["fd_smooth"][p])

    smooth_rows = {n: r for n, r in rows.items() if any(r["fd_smooth"].values())}
    bad32 = sorted(n for n, r in smooth_rows.items() if worst32(r) > 1e-3)
    g32_ok = max(worst32(r) for n, r in smooth_rows.items() if n not in bad32)
    bad32_text = "; ".join(f"{n}: {_e(worst32(rows[n]))}" for n in bad32)
    finite = all(r[dt]["finite"] for r in rows.values() for dt in DTYPES)
    peak = max(r["rel"] for r in res["mirror"])
    unflagged = sum(1 for r in res["noisy"] if r["off"] > 1 and not r["flagged"])
    singular = sorted(n for n, r in rows.items() if sing(r))
    out = [
        "Guaranteed (measured here, and held by tests/test_stability.py):",
        "",
        f"- No NaN and no inf in any value or reverse-mode gradient, in either dtype, in every case "
        f"({'all finite' if finite else 'NOT all finite'}).",
        f"- Visibility decides the same pixels traced and untraced, in float32 and float64 (largest count of "
        f"differing pixels over all cases: {traced}), and with x64 off (the near/far table).",
        f"- float32 images within {_e(v32)} of float64 (relative to the image's largest value) in every case with "
        f"s <= 1e5 ({_e(v32_all)} with the s = 1e7 cases); the sampled specular peak within {_e(peak)} up to s = 1e7.",
        f"- Gradients against finite differences wherever a derivative exists: within {_e(g64)} in float64 and "
        f"{_e(g32_ok)} in float32 (largest over the cases, parameters and both modes"
        + (f"; float32 except {', '.join(bad32)}, below" if bad32 else "") + ").",
        "- varpro keeps s in [1e-3, 1e5]. A fit whose s runs off to an end of the range (or onto a plateau "
        "that reaches it) with rho_s significantly above 0, or that stops on its step limit, is not converged "
        "(where rho_s is 0 or not determined, s means nothing: the fit converges on rho_s = 0 and warns that "
        "shininess is not determined, as for s >= 1e5 on the blob, where no pixel sees the lobe); lm (or any optimistix solver) "
        "whose RSS lies above varpro's profile at parameters more than 5% away is reported as a local minimum, "
        "not converged.",
        f"- In the 10 noisy seeds of the s = 2000 case, {unflagged} of {len(res['noisy'])} fits (varpro and lm, "
        "float32 and float64) are off by more than max(5 standard errors, 5%) without a flag.",
        "- Warnings come from the fit itself: J^T J singular (Jacobi-scaled) at the solution, a standard error "
        "above its value, and the profile of the RSS over s staying within 9 sigma^2 of the fit's more than 6 "
        "standard errors (and 5%) away in log s (the standard errors then understate the uncertainty).",
        "",
        "Not guaranteed:",
        "",
        "- Shininess above 1e5 is not fitted (the range of varpro and of every solver ends there: a target with "
        "s = 1e7 gives s at the bound, not converged). Rendering and its gradients do hold to s = 1e7.",
        "- A highlight that only one pixel sees does not determine s: no solver can recover it, and the fit says "
        "so rather than returning a reliable number (the noisy seeds; s = 2e4 and up on the 64x64 blob, where the "
        "second-brightest pixel is below rounding).",
        "- Standard errors are a linearisation: trust them only when no warning says otherwise; against a "
        "target that the model does not produce exactly (Mitsuba, photographs) they leave out the model error.",
        "- No derivative at singular points, where the value is defined by convention: "
        + (f"in the matrix, {', '.join(singular)}; " if singular else "none in the matrix (Phong shading); ")
        + "a point light exactly on a vertex under Gouraud or flat shading (below: the gradient returned is the one "
        "from inside, 0); edges and coincident triangles (coverage is piecewise constant, see conventions.md). "
        "An optimiser started exactly there can stall.",
        *([f"- float32 gradients to 1e-3 in every case: {bad32_text}. Use float64 there."] if bad32 else []),
        "- GLSL's `pow(x, s)` is not accurate in float32 at high s (x rounded near 1); phongfit's float32 is, so "
        "the two agree only at the shininess of the parity scenes.",
        "- lm, gauss_newton, dogleg and bfgs are local: from a far start they can stop in a local minimum, which "
        "`fit` reports (varpro's scan over s is global on its grid).",
    ]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three cases and two seeds, no doc")
    ap.add_argument("--only-doc", action="store_true", help="render docs/stability.md from the saved results")
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--doc", default=DOC)
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "results.json")
    if a.only_doc:
        with open(path) as f:
            res = json.load(f)
    else:
        global NOISY_SEEDS
        t0 = time.perf_counter()
        all_cases = {**cases.cases(), **cases.mirror_cases()}
        if a.quick or os.environ.get("PYTEST_CURRENT_TEST"):
            all_cases = {k: all_cases[k] for k in ("base_s6", "near1e-6_far1e6", "mirror_s=1e+07")}
            NOISY_SEEDS = range(104, 106)
        weights = {}
        res = {"jax": jax.__version__, "matrix": [], "fits": {}}
        with progress("stability cases", total=len(all_cases) + 5) as advance:
            for name, (scene, length) in all_cases.items():
                t = time.perf_counter()
                shape = (scene.camera.height, scene.camera.width, 4)
                w = weights.setdefault(shape, np.random.default_rng(0).uniform(0.5, 1.5, shape))
                res["matrix"].append(case_row(name, scene, length, w))
                res["fits"][name] = fit_cells(name, scene)
                print(f"{name}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
                advance()
            for key, fn in (("near_far", near_far_without_x64), ("mirror", mirror_peaks), ("noisy", noisy_seeds),
                            ("conditioning", conditioning), ("light_on_vertex", light_on_vertex)):
                t = time.perf_counter()
                res[key] = fn()
                print(f"{key}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
                advance()
        res["seconds"] = time.perf_counter() - t0
        with open(path, "w") as f:
            json.dump(res, f, indent=1, default=float)
        if a.quick:
            print(document(res))
            return
    text = document(res)
    with open(a.doc, "w") as f:
        f.write(text)
    print(f"wrote {a.doc} ({res['seconds']:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
