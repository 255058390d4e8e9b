"""Parameter error and image RMSE against wall-clock time, for every solver of `pf.fit`.

For each solver, resolution (64..512 px square) and dtype, fits the blob's Phong-shaded
target (rendered by phongfit with a known material) from far starts drawn in
[0.01x, 100x] of the truth (s in [1, 1e4]), and reports the median over the seeds of:
the time to reach 1% parameter error (max relative error over rho_a, rho_d, rho_s,
shininess), the final errors, the iterations, and the compile time (apart).

    python experiments/error_vs_runtime.py [--quick] [--seeds 5] [--out experiments/out/error_vs_runtime]

Writes results.json, table.md and figures (also copied to docs/figures/fit_*.png).
It times the phongfit that `import phongfit` finds: to time another checkout, run
this file with that checkout's interpreter and `PYTHONPATH`, e.g.

    PYTHONPATH=/work/wt/baseline /work/wt/baseline/.venv/bin/python \
        experiments/error_vs_runtime.py --no-docs --out experiments/out/error_vs_runtime_baseline
"""

import argparse
import json
import os
import shutil
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import phongfit as pf  # noqa: E402

try:
    from phongfit.fit import SOLVERS, fit  # noqa: E402  (the fit package, after the refactor)
except ImportError:  # dfefe1c and before, where pf.fit is a function in phongfit._fit
    from phongfit._fit import SOLVERS, fit  # noqa: E402

TRUTH = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 40.0}
HERE = os.path.dirname(os.path.abspath(__file__))
DOCS_FIG = os.path.join(HERE, "..", "docs", "figures")


def far_start(rng):
    m = {k: float(TRUTH[k] * 10 ** rng.uniform(-2, 2)) for k in ("rho_a", "rho_d", "rho_s")}
    m["shininess"] = float(10 ** rng.uniform(0, 4))
    return m


def time_to(history, level):
    for h in history:
        if h["param_error"] <= level:
            return h["t"]
    return float("nan")


def run(sizes, dtypes, solvers, seeds, max_steps):
    rows = []
    curves = {}
    for n in sizes:
        scene = pf.default_scene(camera={"width": n, "height": n})
        target = np.asarray(pf.render(scene.replace(material=TRUTH), dtype=jnp.float64))
        for dt in dtypes:
            for solver in solvers:
                runs = []
                warm = fit(scene.replace(material=far_start(np.random.default_rng(99))), target,
                           solver=solver, dtype=dt, truth=TRUTH, max_steps=max_steps)
                for seed in range(seeds):
                    rng = np.random.default_rng(seed)
                    start = scene.replace(material=far_start(rng))
                    res = fit(start, target, solver=solver, dtype=dt, truth=TRUTH, max_steps=max_steps)
                    runs.append(res)
                    if n == 256 and seed == 0:
                        curves[f"{solver}/{jnp.dtype(dt).name}"] = [(h["t"], h["param_error"], h["rmse"]) for h in res.history]
                comp = warm.compile_seconds
                row = {
                    "size": n,
                    "dtype": jnp.dtype(dt).name,
                    "solver": solver,
                    "pixels": runs[0].pixels[0]["used"],
                    # Median with "never" counted as +inf: finite when most seeds got there.
                    "t_1pct_ms": float(np.median([np.nan_to_num(time_to(r.history, 1e-2), nan=np.inf)
                                                  for r in runs]) * 1e3),
                    "t_1pct_ms_per_seed": [time_to(r.history, 1e-2) * 1e3 for r in runs],
                    "param_error_per_seed": [r.param_error for r in runs],
                    "reached_1pct": int(sum(np.isfinite(time_to(r.history, 1e-2)) for r in runs)),
                    "fit_ms": float(np.median([r.fit_seconds for r in runs]) * 1e3),
                    "iterations": float(np.median([r.iterations for r in runs])),
                    "ms_per_iteration": float(np.median([r.fit_seconds / max(r.iterations, 1) for r in runs]) * 1e3),
                    "param_error": float(np.median([r.param_error for r in runs])),
                    "rmse": float(np.median([r.rmse for r in runs])),
                    "converged": int(sum(r.converged for r in runs)),
                    "seeds": seeds,
                    "compile_s": comp,
                    "raster_s": float(np.median([r.raster_seconds for r in runs])),
                }
                rows.append(row)
                print(json.dumps(row, allow_nan=True), flush=True)
    return rows, curves


def table(rows):
    head = ("| size | dtype | solver | fitted px | time to 1% [ms] | reached 1% | fit [ms] | iters | "
            "ms/iter | final param err | final RMSE | converged | compile [s] |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        lines.append(
            f"| {r['size']} | {r['dtype']} | {r['solver']} | {r['pixels']} | "
            f"{'never' if not np.isfinite(r['t_1pct_ms']) else format(r['t_1pct_ms'], '.1f')} | "
            f"{r['reached_1pct']}/{r['seeds']} | {r['fit_ms']:.1f} | {r['iterations']:.0f} | "
            f"{r['ms_per_iteration']:.2f} | {r['param_error']:.1e} | {r['rmse']:.1e} | "
            f"{r['converged']}/{r['seeds']} | {r['compile_s']:.1f} |"
        )
    return "\n".join(lines)


def plots(rows, curves, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for key, c in sorted(curves.items()):
        t = np.array([x[0] for x in c]) * 1e3
        ls = "-" if key.endswith("float32") else "--"
        axes[0].loglog(np.maximum(t, 1e-3), np.maximum([x[1] for x in c], 1e-16), ls, marker=".", label=key)
        axes[1].loglog(np.maximum(t, 1e-3), np.maximum([x[2] for x in c], 1e-17), ls, marker=".", label=key)
    axes[0].axhline(1e-2, color="k", lw=0.8, alpha=0.5)
    axes[0].set_ylabel("parameter error (max relative)")
    axes[1].set_ylabel("image RMSE")
    for ax in axes:
        ax.set_xlabel("time since the start of the solve [ms] (compile excluded)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("256x256 blob, 4 free parameters, far start (seed 0)")
    fig.tight_layout()
    p = os.path.join(out, "fit_error_vs_time.png")
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for solver in sorted({r["solver"] for r in rows}):
        for dt, ls in (("float32", "-"), ("float64", "--")):
            rs = [r for r in rows if r["solver"] == solver and r["dtype"] == dt]
            if rs:
                ax.loglog([r["size"] for r in rs], [r["t_1pct_ms"] for r in rs], ls, marker="o", label=f"{solver}/{dt}")
    ax.axhline(50, color="k", lw=0.8, alpha=0.5)
    ax.set_xlabel("image size [px, square]")
    ax.set_ylabel("median time to 1% parameter error [ms]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = os.path.join(out, "fit_time_to_1pct.png")
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)
    return paths


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64 and 128 px, 2 seeds")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--sizes", default="64,128,256,512")
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--out", default=os.path.join(HERE, "out", "error_vs_runtime"))
    ap.add_argument("--no-docs", action="store_true", help="do not copy the figures into docs/figures")
    a = ap.parse_args(argv)
    sizes = [int(s) for s in a.sizes.split(",")]
    seeds = a.seeds
    if a.quick or os.environ.get("PYTEST_CURRENT_TEST"):
        sizes, seeds = [s for s in sizes if s <= 128] or [64], min(seeds, 2)
    os.makedirs(a.out, exist_ok=True)
    print(f"sizes {sizes}, seeds {seeds}, solvers {a.solvers}, jax {jax.__version__}, "
          f"devices {jax.devices()}, phongfit {pf.__file__}", flush=True)
    t0 = time.perf_counter()
    rows, curves = run(sizes, [jnp.float32, jnp.float64], a.solvers.split(","), seeds, a.max_steps)
    with open(os.path.join(a.out, "results.json"), "w") as f:
        json.dump({"rows": rows, "curves": curves, "truth": TRUTH, "seeds": seeds, "phongfit": pf.__file__,
                   "jax": jax.__version__, "load_after": os.getloadavg(),
                   "total_s": time.perf_counter() - t0}, f, indent=1)
    md = table(rows)
    with open(os.path.join(a.out, "table.md"), "w") as f:
        f.write(md + "\n")
    print(md)
    if curves:
        for p in plots(rows, curves, a.out):
            if not a.no_docs:
                os.makedirs(DOCS_FIG, exist_ok=True)
                shutil.copy(p, os.path.join(DOCS_FIG, os.path.basename(p)))
    print(f"total {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
