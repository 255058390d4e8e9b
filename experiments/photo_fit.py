"""Phong fits to real photographs: the DiLiGenT "ball" (48 photographs, 48 calibrated lights).

The shared folder (../shared/data/diligent_ball, read-only, never copied into the
repository) holds the odd-numbered photographs 001.png ... 095.png of the
benchmark's ball. `pf.load_photometric_stereo` makes one scene per photograph (the
ground-truth normal map seen by an orthographic camera, one directional light
with its measured intensity, components diffuse + specular) and one target
(linear 16-bit codes / 65535; saturated and off-mask pixels get alpha 0).

1. Timing. The load time of one 16-bit photograph and of the folder; the fit of
   all 48 photographs (15,791 pixels x 3 channels each) with the default solver
   (varpro), fit_seconds as the median of 5 fits after the first (which pays the
   compilation, reported apart), in float32 (JAX's default, the CLI's) and float64.
2. Held-out lights. The photographs are split into two interleaved halves (even and
   odd positions in filenames.txt: both halves span the light directions); each
   model is fitted on one half and predicts the other, and the reverse. Models:
   Phong (rho_d, rho_s RGB, shininess) and Lambertian (rho_d RGB, rho_s = 0).
   Score: relative RMSE sqrt(sum d^2 / sum t^2) over the pixels a fit uses (mask,
   no saturated channel), d = model - photograph, in linear units.
3. Error against run time per solver (varpro, lm, gauss_newton, dogleg, bfgs) on the
   first half, float64: the history of the in-sample RMSE against the solve's time,
   and each solver's held-out relative RMSE.
4. Where Phong does not follow the ball: the held-out residual split by region
   (terminator band, grazing view, highlight, the rest) and the saturated cores,
   and a figure of photograph / Phong fit / residual for four held-out lights.

    .venv/bin/python experiments/photo_fit.py                 # everything; experiments/out/photo_fit/results.json
    .venv/bin/python experiments/photo_fit.py --figures       # and docs/figures/photo_*.png
    .venv/bin/python experiments/photo_fit.py --quick         # timing only, 2 repeats, no solver sweep
    .venv/bin/python experiments/photo_fit.py --timing-only   # part 1 again, into the last results.json
    .venv/bin/python experiments/photo_fit.py --tables        # the markdown tables of docs/photos.md
"""

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DEFAULT_FOLDER = os.path.normpath(os.path.join(ROOT, "..", "shared", "data", "diligent_ball"))
OUT = os.path.join(HERE, "out", "photo_fit")
FIGURES = os.path.join(ROOT, "docs", "figures")
SOLVERS = ("varpro", "lm", "gauss_newton", "dogleg", "bfgs")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# -- the model on held-out photographs ---------------------------------------------------


def predict(scenes, material, dtype):
    """The scenes rendered with `material` (a fit's `material` dict), (H, W, 4) each."""
    import equinox as eqx

    import phongfit as pf

    mat = pf.Material(*(np.asarray(material.get(k, 0.0), np.float64) for k in ("rho_a", "rho_d", "rho_s", "shininess")))
    return [np.asarray(pf.render(eqx.tree_at(lambda s: s.material, sc, mat), dtype=dtype), np.float64) for sc in scenes]


def relative_rmse(images, targets, regions=None):
    """sqrt(sum d^2 / sum t^2) over the fitted pixels (alpha 1), optionally per region."""
    num = den = 0.0
    for img, tg in zip(images, targets):
        use = tg[..., 3] == 1
        if regions is not None:
            use = use & regions
        num += float(np.sum((img[use, :3] - tg[use, :3]) ** 2))
        den += float(np.sum(tg[use, :3] ** 2))
    return float(np.sqrt(num / den)) if den > 0 else float("nan")


def lambertian(scenes):
    return [s.replace(components=["diffuse"]) for s in scenes]


def fit(scenes, targets, dtype, solver="varpro", **kw):
    import phongfit as pf

    return pf.fit(scenes, targets, dtype=dtype, solver=solver, **kw)


# -- parts ---------------------------------------------------------------------------------


def timing(folder, repeats):
    import jax.numpy as jnp

    import phongfit as pf

    names = open(os.path.join(folder, "filenames.txt")).read().split()
    photo = os.path.join(folder, names[0])
    loads = []
    for _ in range(7):
        t = time.perf_counter()
        pf.load_image(photo, encoding="linear")
        loads.append(time.perf_counter() - t)
    t = time.perf_counter()
    scenes, targets = pf.load_photometric_stereo(folder)
    folder_seconds = time.perf_counter() - t
    out = {
        "photo": os.path.basename(photo),
        "load_image_ms_median_of_7": 1e3 * float(np.median(loads)),
        "load_photometric_stereo_s": folder_seconds,
        "photographs": len(scenes),
        "mask_pixels": int(np.sum(scenes[0].geometry.mask)),
        "fits": {},
    }
    log(f"load_image {out['load_image_ms_median_of_7']:.1f} ms; folder {folder_seconds:.2f} s")
    for dtype in (jnp.float32, jnp.float64):
        runs = [fit(scenes, targets, dtype) for _ in range(repeats + 1)]
        first, rest = runs[0], runs[1:]
        secs = [r.fit_seconds for r in rest]
        name = np.dtype(dtype).name
        out["fits"][name] = {
            "compile_seconds_first": first.compile_seconds,
            "raster_seconds_median": float(np.median([r.raster_seconds for r in rest])),
            "fit_seconds": secs,
            "fit_seconds_median": float(np.median(secs)),
            "iterations": rest[-1].iterations,
            "converged": rest[-1].converged,
            "rmse": rest[-1].rmse,
            "material": rest[-1].material,
            "used_pixels": int(sum(p["used"] for p in rest[-1].pixels)),
        }
        log(f"{name}: fit_seconds median {np.median(secs):.3f} s of {[f'{s:.3f}' for s in secs]}, "
            f"compile {first.compile_seconds:.1f} s, {rest[-1].iterations} iterations")
    return out, scenes, targets


def held_out(scenes, targets, dtype):
    """Both directions of the interleaved split, Phong and Lambertian."""
    halves = (list(range(0, len(scenes), 2)), list(range(1, len(scenes), 2)))
    pick = lambda xs, ids: [xs[i] for i in ids]  # noqa: E731
    rows, keep = [], {}
    for direction, (a, b) in enumerate((halves, halves[::-1])):
        for model in ("phong", "lambertian"):
            sc = pick(scenes, a) if model == "phong" else lambertian(pick(scenes, a))
            res = fit(sc, pick(targets, a), dtype)
            mat = dict(res.material)
            if model == "lambertian":
                mat["rho_s"] = 0.0
            pred = predict(pick(scenes, b), mat, dtype)
            row = {
                "fit_on": "even" if direction == 0 else "odd",
                "model": model,
                "material": res.material,
                "converged": res.converged,
                "fit_seconds": res.fit_seconds,
                "in_sample_relative_rmse": relative_rmse(predict(pick(scenes, a), mat, dtype), pick(targets, a)),
                "held_out_relative_rmse": relative_rmse(pred, pick(targets, b)),
            }
            rows.append(row)
            keep[(direction, model)] = (pred, b, mat)
            log(f"fit on {row['fit_on']} {model}: held-out {row['held_out_relative_rmse']:.4f}, "
                f"in-sample {row['in_sample_relative_rmse']:.4f}, s = {res.material['shininess']:.1f}")
    return rows, keep


def solver_sweep(scenes, targets, dtype):
    halves = (list(range(0, len(scenes), 2)), list(range(1, len(scenes), 2)))
    a, b = halves
    pick = lambda xs, ids: [xs[i] for i in ids]  # noqa: E731
    rows = []
    for solver in SOLVERS:
        fit(pick(scenes, a), pick(targets, a), dtype, solver=solver, max_steps=100)  # compile
        res = fit(pick(scenes, a), pick(targets, a), dtype, solver=solver, max_steps=100)
        rows.append({
            "solver": solver,
            "fit_seconds": res.fit_seconds,
            "iterations": res.iterations,
            "converged": res.converged,
            "reason": res.reason,
            "rmse": res.rmse,
            "material": res.material,
            "history": [(h["t"], h["rmse"]) for h in res.history],
            "held_out_relative_rmse": relative_rmse(predict(pick(scenes, b), res.material, dtype), pick(targets, b)),
        })
        log(f"{solver}: {res.fit_seconds:.2f} s, {res.iterations} it, rmse {res.rmse:.6g}, "
            f"held-out {rows[-1]['held_out_relative_rmse']:.4f}, {res.reason}")
    return rows


def regions_of(scene, s):
    """Boolean maps (top row first) of the regions the discussion names; the
    highlight is where the fitted lobe x_s^s exceeds 1e-3."""
    n = np.asarray(scene.geometry.normals)
    d = -np.asarray(scene.lights[0].direction)  # towards the light
    cos_l = n @ d
    cos_v = n[..., 2]  # the view direction is (0, 0, -1)
    mask = np.asarray(scene.geometry.mask)
    r = 2 * cos_l[..., None] * n - d  # the mirror direction of the light
    x = r[..., 2]  # -r.e with e = (0, 0, -1) and r the reflection of l = -d
    hi = float(np.exp(np.log(1e-3) / s))
    return {
        "terminator (0 < n.l < 0.15)": mask & (cos_l > 0) & (cos_l < 0.15),
        "attached shadow (n.l <= 0)": mask & (cos_l <= 0),
        "grazing view (n.v < 0.3)": mask & (cos_v < 0.3) & (cos_l >= 0.15),
        "highlight (x_s^s > 1e-3)": mask & (x > hi) & (cos_l >= 0.15) & (cos_v >= 0.3),
        "the rest": mask & (cos_l >= 0.15) & (cos_v >= 0.3) & (x <= hi),
    }


def region_table(scenes, targets, keep):
    pred_p, ids, mat_p = keep[(0, "phong")]
    pred_l, _, _ = keep[(0, "lambertian")]
    tg = [targets[i] for i in ids]
    sc = [scenes[i] for i in ids]
    rows = []
    shin = float(mat_p["shininess"])
    names = list(regions_of(sc[0], shin))
    for name in names:
        num_p = num_l = den = 0.0
        count = 0
        bias = 0.0
        for s, t, pp, pl in zip(sc, tg, pred_p, pred_l):
            m = regions_of(s, shin)[name] & (t[..., 3] == 1)
            count += int(m.sum())
            num_p += float(np.sum((pp[m, :3] - t[m, :3]) ** 2))
            num_l += float(np.sum((pl[m, :3] - t[m, :3]) ** 2))
            den += float(np.sum(t[m, :3] ** 2))
            bias += float(np.sum(pp[m, :3] - t[m, :3]))
        rows.append({
            "region": name,
            "pixels": count,
            "share_of_phong_sq_error": num_p,
            "phong_relative_rmse": float(np.sqrt(num_p / den)) if den else None,
            "lambertian_relative_rmse": float(np.sqrt(num_l / den)) if den else None,
            "phong_mean_signed_residual": bias / (3 * count) if count else None,
        })
    total = sum(r["share_of_phong_sq_error"] for r in rows)
    for r in rows:
        r["share_of_phong_sq_error"] = r["share_of_phong_sq_error"] / total
    # the saturated cores: left out of every fit; what does the model predict there?
    sat_pred, sat_count = [], 0
    for s, t, pp in zip(sc, tg, pred_p):
        m = np.asarray(s.geometry.mask) & (t[..., 3] == 0)
        sat_count += int(m.sum())
        sat_pred.extend(pp[m, :3].max(-1).tolist())
    sat = {
        "pixels": sat_count,
        "photographs_with_saturation": int(sum(np.any(np.asarray(s.geometry.mask) & (t[..., 3] == 0)) for s, t in zip(sc, tg))),
        "phong_prediction_max_rgb_median": float(np.median(sat_pred)) if sat_pred else None,
        "phong_prediction_max_rgb_min": float(np.min(sat_pred)) if sat_pred else None,
        "fraction_predicted_below_saturation": float(np.mean(np.asarray(sat_pred) < 1.0)) if sat_pred else None,
    }
    return rows, sat


def preview(x):
    x = np.clip(np.nan_to_num(x), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def figure_residuals(scenes, targets, keep, path, count=4):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred, ids, mat = keep[(0, "phong")]
    pick = np.linspace(0, len(ids) - 1, count).round().astype(int)
    fig, axes = plt.subplots(count, 3, figsize=(10.5, 2.9 * count))
    ys, xs = np.nonzero(np.asarray(scenes[0].geometry.mask))
    crop = (slice(ys.min() - 4, ys.max() + 5), slice(xs.min() - 4, xs.max() + 5))
    for row, j in enumerate(pick):
        i = ids[j]
        t, p = targets[i], pred[j]
        scale = 1.0 / max(float(np.quantile(t[..., :3][t[..., 3] == 1], 0.995)), 1e-6)
        used = t[..., 3] == 1
        res = np.where(used, np.mean(p[..., :3] - t[..., :3], -1), np.nan)
        lim = float(np.nanquantile(np.abs(res), 0.995))
        sat = np.asarray(scenes[i].geometry.mask) & ~used
        axes[row, 0].imshow(preview(t[..., :3] * scale)[crop], interpolation="nearest")
        axes[row, 1].imshow(preview(p[..., :3] * scale)[crop], interpolation="nearest")
        im = axes[row, 2].imshow(res[crop], cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
        over = np.zeros(sat.shape + (4,))
        over[sat] = [1, 0.8, 0, 1]
        axes[row, 2].imshow(over[crop], interpolation="nearest")
        fig.colorbar(im, ax=axes[row, 2], fraction=0.046, pad=0.04)
        d = -np.asarray(scenes[i].lights[0].direction)
        axes[row, 0].set_ylabel(f"{i * 2 + 1:03d}.png\nl = ({d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f})")
        rel = relative_rmse([p], [t])
        axes[row, 2].set_title(f"model - photo, mean RGB (rel. RMSE {rel:.3f})", fontsize=9)
    axes[0, 0].set_title("photograph (held out)")
    axes[0, 1].set_title(f"Phong fit (s = {mat['shininess']:.0f})")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("DiLiGenT ball: Phong fitted on the even half, shown on odd-half lights (yellow: saturated, left out)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_solvers(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    best = min(r["rmse"] for r in rows)
    for r in rows:
        h = np.asarray(r["history"], np.float64)
        if h.size:
            ax.semilogy(h[:, 0] * 1e3, h[:, 1] - best * (1 - 1e-9) + 1e-12, "o-", ms=3,
                        label=f"{r['solver']}: {r['fit_seconds']:.2f} s, held-out {r['held_out_relative_rmse']:.4f}")
    ax.set_xlabel("time since the start of the solve [ms]")
    ax.set_ylabel("in-sample RMSE - best RMSE")
    ax.set_title("24 DiLiGenT photographs (rho_d, rho_s RGB, shininess), float64")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def tables(results) -> str:
    """The markdown tables of docs/photos.md, from results.json."""
    out = []
    t = results["timing"]
    out.append(f"One 612x512 16-bit photograph: `pf.load_image(..., encoding=\"linear\")` "
               f"{t['load_image_ms_median_of_7']:.1f} ms (median of 7); the folder "
               f"(`pf.load_photometric_stereo`, {t['photographs']} photographs): {t['load_photometric_stereo_s']:.2f} s.\n")
    out.append("| dtype | fit_seconds, median of 5 | the 5 | iterations | compile (first fit) | prepare (raster_seconds) | RMSE |")
    out.append("|---|---|---|---|---|---|---|")
    for name, f in t["fits"].items():
        out.append(f"| {name} | **{f['fit_seconds_median']:.3f} s** | {', '.join(f'{x:.3f}' for x in f['fit_seconds'])} | "
                   f"{f['iterations']} | {f['compile_seconds_first']:.1f} s | {f['raster_seconds_median']:.2f} s | {f['rmse']:.5f} |")
    la = results.get("load_average_at_start"), results.get("load_average_at_end")
    if la[0] is not None:
        out.append(f"\n(load average {la[0][0]:.1f} at the start, {la[1][0]:.1f} at the end, on {results['cpus']} CPUs.)\n")
    if "held_out" in results:
        out.append("| fitted on | model | held-out relative RMSE | in-sample | rho_d | rho_s | s | fit_seconds |")
        out.append("|---|---|---|---|---|---|---|---|")
        for r in results["held_out"]:
            m = r["material"]
            rs = "0" if r["model"] == "lambertian" else ", ".join(f"{x:.3f}" for x in m["rho_s"])
            ss = "-" if r["model"] == "lambertian" else f"{m['shininess']:.0f}"
            out.append(f"| {r['fit_on']} half | {r['model']} | **{r['held_out_relative_rmse']:.4f}** | {r['in_sample_relative_rmse']:.4f} | "
                       f"{', '.join(f'{x:.3f}' for x in m['rho_d'])} | {rs} | {ss} | {r['fit_seconds']:.2f} |")
        rows = {(r["fit_on"], r["model"]): r["held_out_relative_rmse"] for r in results["held_out"]}
        for half in ("even", "odd"):
            p, l = rows[(half, "phong")], rows[(half, "lambertian")]
            out.append(f"\nFitted on the {half} half: Phong's held-out error is {100 * (1 - p / l):.0f}% below Lambert's.")
        out.append("")
    if "regions" in results:
        out.append("| region (held-out odd half, fit on even) | pixels | share of Phong's squared error | Phong rel. RMSE | Lambert rel. RMSE | Phong mean (model - photo) |")
        out.append("|---|---|---|---|---|---|")
        for r in results["regions"]:
            out.append(f"| {r['region']} | {r['pixels']} | {100 * r['share_of_phong_sq_error']:.1f}% | {r['phong_relative_rmse']:.3f} | "
                       f"{r['lambertian_relative_rmse']:.3f} | {r['phong_mean_signed_residual']:+.5f} |")
        sat = results["saturated"]
        out.append(f"\nSaturated (left out): {sat['pixels']} pixels in {sat['photographs_with_saturation']} of the 24 held-out photographs; "
                   f"there the fit predicts a brightest channel of {sat['phong_prediction_max_rgb_median']:.3f} (median; min "
                   f"{sat['phong_prediction_max_rgb_min']:.3f}), below the sensor's 1.0 for {100 * sat['fraction_predicted_below_saturation']:.0f}% of them.\n")
    if "solvers" in results:
        out.append("| solver (float64, 24 photographs) | fit_seconds | iterations | converged | in-sample RMSE | held-out relative RMSE | s |")
        out.append("|---|---|---|---|---|---|---|")
        for r in results["solvers"]:
            out.append(f"| {r['solver']} | {r['fit_seconds']:.2f} | {r['iterations']} | {r['converged']} ({r['reason']}) | {r['rmse']:.6f} | "
                       f"{r['held_out_relative_rmse']:.4f} | {r['material']['shininess']:.1f} |")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--folder", default=DEFAULT_FOLDER)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="timing only, 2 repeats")
    p.add_argument("--figures", action="store_true", help="write docs/figures/photo_*.png")
    p.add_argument("--tables", action="store_true", help="print the markdown tables of the last results.json and stop")
    p.add_argument("--timing-only", action="store_true", help="only part 1 (timing), merged into the last results.json")
    args = p.parse_args(argv)
    if args.tables:
        with open(os.path.join(OUT, "results.json")) as f:
            print(tables(json.load(f)))
        return 0

    import jax

    jax.config.update("jax_enable_x64", True)  # float64 available; each fit names its dtype
    import jax.numpy as jnp

    if not os.path.isfile(os.path.join(args.folder, "filenames.txt")):
        log(f"photo_fit: no DiLiGenT photographs at {args.folder}")
        return 2
    os.makedirs(OUT, exist_ok=True)
    log(f"folder {args.folder}; jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs")
    results = {"folder": args.folder, "cpus": os.cpu_count(), "jax": jax.__version__}
    if hasattr(os, "getloadavg"):
        results["load_average_at_start"] = os.getloadavg()
    repeats = 2 if args.quick else args.repeats
    results["timing"], scenes, targets = timing(args.folder, repeats)
    last = os.path.join(OUT, "results.json")
    if args.timing_only and os.path.isfile(last):
        with open(last) as f:
            results = {**json.load(f), **results}
    elif not args.quick:
        results["held_out"], keep = held_out(scenes, targets, jnp.float64)
        results["regions"], results["saturated"] = region_table(scenes, targets, keep)
        results["solvers"] = solver_sweep(scenes, targets, jnp.float64)
        if args.figures:
            figure_residuals(scenes, targets, keep, os.path.join(FIGURES, "photo_residuals.png"))
            figure_solvers(results["solvers"], os.path.join(FIGURES, "photo_solvers.png"))
    if hasattr(os, "getloadavg"):
        results["load_average_at_end"] = os.getloadavg()
    with open(os.path.join(OUT, "results.json"), "w") as f:
        json.dump(results, f, indent=1)
    log(f"wrote {os.path.join(OUT, 'results.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
