"""Phong fits to Mitsuba renders: physically based targets, and Mitsuba's own
inverse rendering beside phongfit's fitter.

Part 1 (roughplastic). A convex icosphere (subdivisions 4) under one point light
(attenuation [0, 0, 1], Mitsuba's 1/d^2, no ambient light), rendered by Mitsuba
with `roughplastic` (Beckmann distribution, diffuse_reflectance 0.3, int_ior
1.49) for alpha in 0.05 ... 0.5. phongfit fits rho_d, rho_s and shininess of the
Phong model (the seed's reflection-vector lobe) to each render, leaving out
partly covered pixels (alpha < 1). Reported: the fitted shininess against
alpha, beside the Blinn-Phong/Beckmann correspondence s_B = 2/alpha^2 - 2
(Walter et al. 2007) and its reflection-vector version s_R = s_B / 4 (the angle
between r and e is twice the angle between n and h in the plane of incidence, so
cos^s(2 theta) ~ cos^(4s)(theta)), and the relative RMS residual.

Part 2 (inverse rendering). A gl_phong target (the contract's model in Mitsuba,
rho_a 0.4, rho_d 0.7, rho_s 0.5, shininess 15, Mitsuba at high spp) is fitted from
the same start twice: by phongfit (`phongfit._fit.fit`, all four parameters), and
by Mitsuba's differentiable rendering (`mi.ad.Adam` on rho_a, rho_d, rho_s and
log shininess, MSE over the target's fully covered pixels, a fresh seed every
step). Reported: the largest relative parameter error against wall-clock seconds
for both, and the time each needs to reach 1%.

    python experiments/mitsuba_fit.py            # writes experiments/out/mitsuba_fit/ and docs/figures/mitsuba_*.png
    python experiments/mitsuba_fit.py --quick    # small and short (also under pytest)
"""

import argparse
import json
import math
import os
import time

import numpy as np

import phongfit as pf
import phongfit.mitsuba as pfm

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TRUTH = {"rho_a": 0.4, "rho_d": 0.7, "rho_s": 0.5, "shininess": 15.0}
START = {"rho_a": 0.2, "rho_d": 0.4, "rho_s": 0.8, "shininess": 40.0}
ALPHAS = (0.05, 0.07, 0.1, 0.14, 0.2, 0.3, 0.4, 0.5)
LIGHT = {"type": "point", "position": [2.0, 2.0, 3.0], "L_a": [0.0, 0.0, 0.0],
         "L_d": [8.0, 8.0, 8.0], "L_s": [8.0, 8.0, 8.0], "attenuation": [0, 0, 1]}


def blinn_beckmann(alpha):
    """s_B = 2 / alpha^2 - 2: the Blinn-Phong exponent whose lobe matches Beckmann's."""
    return 2.0 / np.square(alpha) - 2.0


def base_scene(size, light_La=0.0):
    light = {**LIGHT, "L_a": [light_La] * 3}
    return pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 4},
        camera={"width": size, "height": size},
        lights=[light],
    )


def max_rel_error(material, truth):
    return max(abs(float(np.mean(material[k])) - v) / v for k, v in truth.items() if k in material)


def _fit(scene, target, free, truth=None):
    from phongfit.fit import fit

    t0 = time.perf_counter()
    result = fit(scene, target, free=free, truth=truth)
    wall = time.perf_counter() - t0
    return result, wall


# -- part 1 --------------------------------------------------------------------


def roughplastic_sweep(args, log):
    scene = base_scene(args.size).replace(material={"rho_a": 0.0, "rho_d": 0.3, "rho_s": 0.5, "shininess": 20.0})
    rows = []
    for alpha in args.alphas:
        bsdf = {"type": "roughplastic", "alpha": alpha, "distribution": "beckmann",
                "diffuse_reflectance": 0.3, "int_ior": 1.49}
        t0 = time.perf_counter()
        target = pfm.render_mitsuba(scene, spp=args.spp, seed=args.seed, bsdf=bsdf)
        t_render = time.perf_counter() - t0
        s_guess = max(1.0, blinn_beckmann(alpha) / 4)
        start = scene.replace(material={"shininess": float(s_guess)})
        result, wall = _fit(start, target, free=("rho_d", "rho_s", "shininess"))
        d = result.to_dict()
        covered = target[..., 3] == 1
        rms_target = float(np.sqrt(np.mean(np.square(target[covered][:, :3]))))
        row = {
            "alpha": alpha,
            "s_fit": float(np.mean(d["material"]["shininess"])),
            "rho_d": float(np.mean(d["material"]["rho_d"])),
            "rho_s": float(np.mean(d["material"]["rho_s"])),
            "s_blinn": float(blinn_beckmann(alpha)),
            "s_reflect": float(blinn_beckmann(alpha) / 4),
            "rmse": float(d["rmse"]),
            "rel_residual": float(d["rmse"]) / rms_target,
            "converged": bool(d["converged"]),
            "iterations": int(d["iterations"]),
            "render_seconds": t_render,
            "fit_seconds": float(d["fit_seconds"]),
        }
        log(json.dumps(row))
        rows.append(row)
    return rows


# -- part 2 --------------------------------------------------------------------


def gl_phong_problem(args):
    scene = base_scene(args.size, light_La=0.25)
    scene = scene.replace(lights=[{**LIGHT, "L_a": [0.25] * 3, "L_d": [1.0] * 3, "L_s": [1.0] * 3}])
    truth_scene = scene.replace(material=TRUTH)
    target = pfm.render_mitsuba(truth_scene, spp=args.target_spp, seed=args.seed + 1000)
    return scene.replace(material=START), target


def phongfit_curve(scene, target):
    free = ("rho_a", "rho_d", "rho_s", "shininess")
    result, wall = _fit(scene, target, free=free)
    d = result.to_dict()
    curve = [(0.0, max_rel_error(START, TRUTH))]
    curve += [(float(h["t"]), max_rel_error(h["material"], TRUTH)) for h in d.get("history", [])]
    curve.append((float(d["fit_seconds"]), max_rel_error(d["material"], TRUTH)))
    return {"curve": curve, "compile_seconds": float(d["compile_seconds"]), "fit_seconds": float(d["fit_seconds"]),
            "wall_seconds": wall, "material": d["material"], "iterations": int(d["iterations"])}


def mitsuba_adam_curve(scene, target, args, log):
    """mi.ad.Adam on rho_a, rho_d, rho_s (scalars) and log shininess; the learning
    rate decays from adam_lr to adam_lr / 10 over the run."""
    mi = pfm.require_mitsuba()
    import drjit as dr

    L_a = float(scene.lights[0].L_a[0])
    ms = mi.load_dict(pfm.to_mitsuba_dict(scene, spp=args.adam_spp))
    params = mi.traverse(ms)
    keys = {"rho_d": "mesh.bsdf.rho_d", "rho_s": "mesh.bsdf.rho_s", "shininess": "mesh.bsdf.shininess",
            "radiance": "mesh.emitter.radiance.value"}
    opt = mi.ad.Adam(lr=args.adam_lr)
    opt["rho_a"] = mi.Float(START["rho_a"])
    opt["rho_d"] = mi.Float(START["rho_d"])
    opt["rho_s"] = mi.Float(START["rho_s"])
    opt["log_s"] = mi.Float(math.log(START["shininess"]))

    def apply():
        params[keys["rho_d"]] = mi.Color3f(opt["rho_d"])
        params[keys["rho_s"]] = mi.Color3f(opt["rho_s"])
        params[keys["shininess"]] = dr.exp(opt["log_s"])
        params[keys["radiance"]] = mi.Color3f(opt["rho_a"] * L_a)
        params.update()

    def current():
        return {"rho_a": float(opt["rho_a"][0]), "rho_d": float(opt["rho_d"][0]), "rho_s": float(opt["rho_s"][0]),
                "shininess": float(math.exp(float(opt["log_s"][0])))}

    mask_np = (target[..., 3] == 1).astype(np.float32)
    mask = mi.TensorXf(np.repeat(mask_np[..., None], 3, -1))
    ref = mi.TensorXf(np.ascontiguousarray(target[..., :3]))
    n = float(mask_np.sum() * 3)
    apply()
    curve = [(0.0, max_rel_error(current(), TRUTH))]
    t0 = time.perf_counter()
    t_first = None
    for it in range(args.adam_iters):
        # Learning rate decays geometrically to a tenth: large steps first, then
        # small ones that average the Monte-Carlo noise of the gradients.
        opt.set_learning_rate(args.adam_lr * 0.1 ** (it / max(1, args.adam_iters - 1)))
        img = mi.render(ms, params, spp=args.adam_spp, seed=args.seed + it)
        diff = (img[..., :3] - ref) * mask
        loss = dr.sum(dr.square(diff), axis=None) / n
        dr.backward(loss)
        opt.step()
        opt["rho_a"] = dr.maximum(opt["rho_a"], 0.0)
        opt["rho_d"] = dr.maximum(opt["rho_d"], 0.0)
        opt["rho_s"] = dr.maximum(opt["rho_s"], 0.0)
        apply()
        m = current()  # reads back: the step is done
        t = time.perf_counter() - t0
        if t_first is None:
            t_first = t
        curve.append((t, max_rel_error(m, TRUTH)))
        if it % max(1, args.adam_iters // 10) == 0:
            log(f"adam {it}: t={t:.2f}s loss={float(loss.array[0]):.3e} err={curve[-1][1]:.4f} {m}")
    return {"curve": curve, "first_step_seconds": t_first, "material": current(),
            "spp": args.adam_spp, "lr": args.adam_lr, "iterations": args.adam_iters}


def time_to(curve, level):
    for t, e in curve:
        if e <= level:
            return t
    return None


# -- plots ---------------------------------------------------------------------


def plot_sweep(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = np.array([r["alpha"] for r in rows])
    fine = np.geomspace(a.min(), a.max(), 100)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    ax.loglog(a, [r["s_fit"] for r in rows], "o-", label="fitted Phong s (reflection lobe)")
    ax.loglog(fine, blinn_beckmann(fine), "--", label=r"Blinn-Phong $2/\alpha^2 - 2$")
    ax.loglog(fine, blinn_beckmann(fine) / 4, ":", label=r"reflection lobe $(2/\alpha^2 - 2)/4$")
    ax.set_xlabel(r"roughplastic $\alpha$ (Beckmann)")
    ax.set_ylabel("shininess s")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    bx.semilogx(a, [100 * r["rel_residual"] for r in rows], "o-")
    for axis in (ax, bx):
        axis.set_xticks(a, [f"{x:g}" for x in a], minor=False)
        axis.set_xticks([], minor=True)
    bx.set_xlabel(r"roughplastic $\alpha$")
    bx.set_ylabel("RMS residual / RMS target (%)")
    bx.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curves(pf_res, mi_res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    t, e = np.array(pf_res["curve"]).T
    ax.loglog(np.maximum(t, 1e-3), np.maximum(e, 1e-6), ".-", label="phongfit fit (solve only)")
    ax.loglog(t + pf_res["compile_seconds"], np.maximum(e, 1e-6), ".:", color="C0", alpha=0.6,
              label=f"phongfit incl. compile ({pf_res['compile_seconds']:.1f} s)")
    t, e = np.array(mi_res["curve"]).T
    ax.loglog(np.maximum(t, 1e-3), np.maximum(e, 1e-6), ".-", color="C1",
              label=f"Mitsuba mi.ad.Adam ({mi_res['spp']} spp/step, incl. its JIT)")
    ax.axhline(0.01, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("wall-clock seconds")
    ax.set_ylabel("max relative parameter error")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    quick_default = bool(os.environ.get("PYTEST_CURRENT_TEST"))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", default=quick_default)
    p.add_argument("--size", type=int, default=None)
    p.add_argument("--spp", type=int, default=None, help="spp of the roughplastic targets")
    p.add_argument("--target-spp", type=int, default=None, help="spp of the gl_phong target")
    p.add_argument("--adam-spp", type=int, default=None)
    p.add_argument("--adam-iters", type=int, default=None)
    p.add_argument("--adam-lr", type=float, default=0.05)
    p.add_argument("--alphas", type=float, nargs="+", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(HERE, "out", "mitsuba_fit"))
    p.add_argument("--figures", default=os.path.join(ROOT, "docs", "figures"))
    p.add_argument("--skip-sweep", action="store_true")
    p.add_argument("--skip-adam", action="store_true")
    p.add_argument("--replot", action="store_true", help="redraw the figures from OUT/results.json")
    args = p.parse_args(argv)
    if args.replot:
        with open(os.path.join(args.out, "results.json")) as f:
            out = json.load(f)
        plot_sweep(out["sweep"], os.path.join(args.figures, "mitsuba_roughplastic_shininess.png"))
        plot_curves(out["phongfit"], out["mitsuba_adam"], os.path.join(args.figures, "mitsuba_param_error_vs_time.png"))
        return out
    q = args.quick
    args.size = args.size or (48 if q else 128)
    args.spp = args.spp or (16 if q else 256)
    args.target_spp = args.target_spp or (32 if q else 512)
    args.adam_spp = args.adam_spp or (4 if q else 16)
    args.adam_iters = args.adam_iters or (10 if q else 600)
    args.alphas = args.alphas or ((0.1, 0.3) if q else ALPHAS)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "log.txt"), "w") as logf:
        return _run(args, logf)


def _run(args, logf):
    q = args.quick

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    pfm.require_mitsuba()
    log(f"mitsuba_fit: seed {args.seed}, size {args.size}x{args.size}, roughplastic spp {args.spp}, "
        f"gl_phong target spp {args.target_spp}, Adam spp {args.adam_spp} x {args.adam_iters} iterations, "
        f"lr {args.adam_lr}, variant {pfm.VARIANT}, DRJIT_LIBLLVM_PATH={os.environ.get('DRJIT_LIBLLVM_PATH')}")
    out = {"args": vars(args)}
    if not args.skip_sweep:
        out["sweep"] = roughplastic_sweep(args, log)
    if not args.skip_adam:
        scene, target = gl_phong_problem(args)
        pf_res = phongfit_curve(scene, target)
        log(f"phongfit: fit {pf_res['fit_seconds']:.3f}s (+ compile {pf_res['compile_seconds']:.2f}s), "
            f"err {pf_res['curve'][-1][1]:.2e}, {pf_res['material']}")
        mi_res = mitsuba_adam_curve(scene, target, args, log)
        for res in (pf_res, mi_res):
            res["t_1pct"] = time_to(res["curve"], 0.01)
        log(f"time to 1% parameter error: phongfit {pf_res['t_1pct']} s, Mitsuba Adam {mi_res['t_1pct']} s")
        out["phongfit"], out["mitsuba_adam"] = pf_res, mi_res
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(out, f, indent=1)
    if not q:
        os.makedirs(args.figures, exist_ok=True)
        if "sweep" in out:
            plot_sweep(out["sweep"], os.path.join(args.figures, "mitsuba_roughplastic_shininess.png"))
        if "phongfit" in out:
            plot_curves(out["phongfit"], out["mitsuba_adam"], os.path.join(args.figures, "mitsuba_param_error_vs_time.png"))
    return out


if __name__ == "__main__":
    main()
