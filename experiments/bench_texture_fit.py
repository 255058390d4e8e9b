"""Fitting a rho_d texture from phongfit's own renders: texel error against run time.

The issue's bar (issue 22): 8 views of 256^2 of a textured object, a 256^2
texture, the determined texels' rho_d to <= 1% relative RMS error, with the
shininess, in <= 10 s. The object: a uv sphere (rings 32, segments 64), Phong
shading, one point light per view near its camera (L_d, L_s white), rho_a 0.2
fixed, rho_s 0.4 and shininess 20 free (started at 0.1 and 5), the texels
started at 0.3. The views circle the sphere at elevations between -14 and +14
degrees, so the texels near the poles are seen at grazing angles or not at all:
those below the thresholds of `phongfit.fit._textured` are reported and kept.

Each configuration runs `pf.fit` twice in one process: the first call pays the
compilation of the factor program (`compile_seconds`), the second is the timed
one (`fit_seconds`: the solve; `raster_seconds`: preparation). Peak memory is
the process's `ru_maxrss`. The rows: texel relative RMS on the determined
texels, the fitted shininess's relative error, image RMSE, and seconds.

With `--mitsuba` the targets are Mitsuba renders instead (`render_mitsuba(...,
pixel_centres=True)`: one sample at each pixel centre, the bridge's gl_phong BSDF
with the texture as a `bitmap`; delta lights, so no noise), the issue's second bar:
8 views of 256^2, a 256^2 texture, the determined texels to <= 2% in <= 60 s.
Mitsuba's renders differ from phongfit's near the terminator (shadow rays:
conventions section 7); the fit takes them as they are.

With `--memory` one fit of the memory bar (12 views of 256^2, a 1024^2 texture,
phongfit's renders) runs in a fresh child process (this script with
`--memory-child`), which reports its `ru_maxrss` (renders of the targets
included) and the fit's numbers.

    python experiments/bench_texture_fit.py              # the sweep and the bar's row
    python experiments/bench_texture_fit.py --quick      # small sizes (as under pytest)
    python experiments/bench_texture_fit.py --mitsuba    # the sweep from Mitsuba renders
    python experiments/bench_texture_fit.py --memory     # peak memory of the 1024^2 / 12-view fit
    python experiments/bench_texture_fit.py --free-textures rho_d,rho_s,shininess   # textured rho_s and shininess too
    python experiments/bench_texture_fit.py --ambient-texture --sizes 8x256x256       # rho_a and rho_d textures
    python experiments/bench_texture_fit.py --ambient-texture --smoothness 1e-3 --sizes 8x256x256   # and the prior's cost

With `--ambient-texture` rho_a is a texture too (`ambient_texels`, the rho_d
texture's size, started at 0.1), fitted jointly with rho_d (and rho_s, s); each
view is lit by three point lights one at a time (three images per camera:
`one_light_each`), since one light per view leaves ambient and diffuse
inseparable at most texels. With `--smoothness LAM`, after the compiling call,
`--rounds` interleaved pairs of fits without and with `texture_smoothness=LAM`:
the median ratio of their fit seconds, the filled texels' error against the
truth and how far the prior moves the determined texels.

With `--free-textures rho_d,rho_s,shininess` (or `rho_d,shininess`, `rho_d,rho_s`)
those parameters are textures too, all fitted (`phongfit.fit._texshine`): a grey
rho_s texture from 0.3 to 0.5 and a smooth shininess texture from 10 to 200
(started at 0.1 and 30), three point lights per view spread around its camera so
that the highlights cover more of the texture; the parameters left out are values,
free (rho_s 0.4, shininess 20). It prints each texture's relative RMS error on its
determined texels and their counts, the iterations and the seconds. `--solver`
picks `phongfit.fit._texshine.SOLVER`: auto (the default), reduced, joint (the
reference), or a comma list (e.g. reduced,joint: each in turn per config, in one
process, for a paired comparison).

    python experiments/bench_texture_fit.py --free-textures rho_d,shininess --configs 8x256x256
    python experiments/bench_texture_fit.py --free-textures rho_d,rho_s,shininess --configs 8x128x64 --solver reduced,joint

`--ambient-texture` and `--smoothness LAM` go with `--free-textures` too: a free
rho_a texture beside the specular ones (each camera's three lights one at a time,
24 images for 8 cameras), and the prior on rho_d and rho_a (one fit with it; the
filled texels' error against the truth is printed):

    python experiments/bench_texture_fit.py --free-textures rho_d,shininess --ambient-texture --configs 8x128x64,8x256x256
    python experiments/bench_texture_fit.py --free-textures rho_d,shininess --ambient-texture --smoothness 1e-4 --configs 8x256x256
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "out" / "bench_texture_fit"
SEED = 0


def texels(h, w, seed=SEED):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    smooth = 0.5 + 0.25 * np.stack([np.sin(2 * np.pi * 3 * x), np.cos(2 * np.pi * 2 * y), np.sin(2 * np.pi * (x + y))], -1)
    return np.clip(smooth + 0.05 * rng.standard_normal((h, w, 3)), 0.05, 1.0)


def gloss(h, w, lo=10.0, hi=200.0):
    """The shininess texture of `--free-textures ...,shininess`: smooth, from lo to hi."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    f = 0.5 + 0.5 * np.sin(2 * np.pi * x) * np.cos(np.pi * y)
    return np.exp(np.log(lo) + np.log(hi / lo) * f)[..., None]


def spec(h, w):
    """The grey rho_s texture of `--free-textures ...,rho_s`: 0.3 to 0.5."""
    return (0.3 + 0.2 * texels(h, w, seed=3))[..., :1]


def views(pf, n, size, tex, lights=1, extra=None):
    """n views circling the sphere; `lights` 1: one point light near each camera;
    3: three spread around it, a little above and below (wider highlight coverage,
    for the specular textures)."""
    from phongfit._texture import Texture

    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = [3.2 * np.sin(a), 0.8 * np.cos(3 * a), 3.2 * np.cos(a)]
        if lights == 1:
            ls = [{"type": "point", "position": [eye[0] + 1.5, eye[1] + 2, eye[2]], "L_a": [0.1, 0.1, 0.1],
                   "L_d": [0.8, 0.8, 0.8], "L_s": [0.6, 0.6, 0.6]}]
        else:
            ls = [{"type": "point", "position": [4 * np.sin(b), 1.5 * (j - 1), 4 * np.cos(b)], "L_a": [0.03] * 3,
                   "L_d": [0.5] * 3, "L_s": [0.6] * 3}
                  for j, b in enumerate(a + (np.arange(lights) - (lights - 1) / 2) * 0.6)]
        d = {
            "mesh": {"builtin": "uv_sphere", "rings": 32, "segments": 64},
            "camera": {"eye": eye, "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size, "fov_y": 40},
            "lights": ls,
            "material": {"rho_a": 0.2, "rho_d": 0.5, "rho_s": 0.4, "shininess": 20.0},
        }
        mat = {"rho_d": Texture(tex)}
        mat.update({k: Texture(v) for k, v in (extra or {}).items()})
        out.append(pf.Scene.from_dict(d).replace(material=mat))
    return out


def run_specular(pf, n_views, size, tex_side, dtype, names, repeat=True, solver="auto", atol=None, ambient=False,
                 smoothness=None):
    """`--free-textures`: rho_d and the textured ones of rho_s / shininess, from three
    lights per view; every texel error on the determined texels of its parameter.
    `solver`: `_texshine.SOLVER` for this run ("auto", "reduced" or "joint").
    `ambient`: rho_a a free texture too (`ambient_texels`), each view under its three
    lights one at a time (`one_light_each`). `smoothness`: `texture_smoothness`."""
    from phongfit._texture import Texture
    from phongfit.fit import _texshine

    _texshine.SOLVER = solver

    truth = {"rho_d": texels(tex_side, tex_side)}
    if "rho_s" in names:
        truth["rho_s"] = spec(tex_side, tex_side)
    if "shininess" in names:
        truth["shininess"] = gloss(tex_side, tex_side)
    scenes = views(pf, n_views, size, truth["rho_d"], lights=3, extra={k: v for k, v in truth.items() if k != "rho_d"})
    if ambient:
        truth["rho_a"] = ambient_texels(tex_side, tex_side)
        scenes = [sc.replace(material={"rho_a": Texture(truth["rho_a"])}) for sc in one_light_each(pf, scenes)]
    t0 = time.perf_counter()
    targets = [np.asarray(pf.render(sc, dtype=np.float64)) for sc in scenes]
    render_seconds = time.perf_counter() - t0
    start = {"rho_d": 0.3, "rho_s": 0.1, "shininess": 30.0} | ({"rho_a": 0.1} if ambient else {})
    mat = {k: (Texture(np.full(truth[k].shape, v)) if k in truth else v) for k, v in start.items()}
    starts = [sc.replace(material=mat) for sc in scenes]
    free = ("rho_d", "rho_s", "shininess") + (("rho_a",) if ambient else ())
    kw = dict(free=free, dtype=dtype, atol=atol, texture_smoothness=smoothness)
    first = r = pf.fit(starts, targets, **kw)
    if repeat:
        r = pf.fit(starts, targets, **kw)
    row = {"targets": "phongfit", "solver": solver, "atol": _texshine.ATOL if atol is None else atol, "free_textures": list(truth),
           "images": len(scenes), "smoothness": smoothness, "views": n_views, "size": size, "texture": tex_side,
           "dtype": np.dtype(dtype).name, "render_seconds": render_seconds, "image_rmse": r.rmse, "converged": r.converged,
           "iterations": r.iterations, "rtol": _texshine.RTOL, "fit_seconds": r.fit_seconds, "raster_seconds": r.raster_seconds,
           "compile_seconds_first_call": first.compile_seconds,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "load_after": os.getloadavg()[0]}
    for k, t in truth.items():
        det = ~r.textures[k]["undetermined_map"]
        fitted = np.asarray(r.material[k])
        row[k] = {"texel_rel_rms": float(np.sqrt(np.sum((fitted - t)[det] ** 2) / np.sum(t[det] ** 2))),
                  "determined": int(det.sum()), "texels": int(det.size)}
        if smoothness is not None and k in ("rho_d", "rho_a") and (~det).any():  # the filled texels against the truth
            row[k]["filled_rel_rms"] = float(np.sqrt(np.sum((fitted - t)[~det] ** 2) / np.sum(t[~det] ** 2)))
    for k in ("rho_s", "shininess"):
        if k not in truth:
            row[k] = {"value": r.material[k]}
    return row


def ambient_texels(h, w):
    """The rho_a texture of `--ambient-texture`: 0.3 to 0.5, another pattern than rho_d's."""
    return np.clip(0.3 + 0.2 * texels(h, w, seed=9)[..., ::-1], 0.0, 1.0)


def one_light_each(pf, scenes):
    """`--ambient-texture`: each view under three point lights one at a time (three
    scenes per camera: the one near it, one to its left, one above), so that the
    diffuse factor at a texel varies across its scenes and ambient and diffuse separate."""
    out = []
    for sc in scenes:
        eye = np.asarray(sc.camera.eye, np.float64)
        side = np.cross(eye, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        near = sc.to_dict()["lights"][0]
        for pos in (np.asarray(near["position"]), eye * 0.8 + side * 3, eye * 0.8 + np.array([0.0, 3.0, 0.0])):
            out.append(sc.replace(lights=[{**near, "position": pos.tolist()}]))
    return out


def _texel_rms(r, name, truth):
    det = ~r.textures[name]["undetermined_map"]
    fitted = np.asarray(r.material[name])
    return float(np.sqrt(np.sum((fitted - truth)[det] ** 2) / np.sum(truth[det] ** 2))), int(det.sum())


def run(pf, n_views, size, tex_side, dtype, mitsuba=False, repeat=True, ambient=False, smoothness=None, rounds=3):
    """One configuration. `ambient`: rho_a a texture too (its truth `ambient_texels`,
    the texture's size; fitted from 0.1), the views under one light at a time
    (`one_light_each`). `smoothness`: after the compiling call, `rounds` interleaved
    pairs of fits without and with `texture_smoothness=smoothness` (medians, ratio)."""
    from phongfit._texture import Texture

    truth = texels(tex_side, tex_side)
    truth_a = ambient_texels(tex_side, tex_side) if ambient else None
    scenes = views(pf, n_views, size, truth)
    if ambient:
        scenes = [sc.replace(material={"rho_a": Texture(truth_a)}) for sc in one_light_each(pf, scenes)]
    t0 = time.perf_counter()
    if mitsuba:
        import phongfit.mitsuba as pfm

        targets = [pfm.render_mitsuba(sc, pixel_centres=True, quiet=True) for sc in scenes]
    else:
        targets = [np.asarray(pf.render(sc, dtype=np.float64)) for sc in scenes]
    render_seconds = time.perf_counter() - t0
    mat = {"rho_d": Texture(np.full(truth.shape, 0.3)), "rho_s": 0.1, "shininess": 5.0}
    free = ("rho_d", "rho_s", "shininess")
    if ambient:
        mat["rho_a"] = Texture(np.full(truth_a.shape, 0.1))
        free = ("rho_a",) + free
    starts = [sc.replace(material=mat) for sc in scenes]
    t0 = time.perf_counter()
    first = r = pf.fit(starts, targets, free=free, dtype=dtype)
    prior = {}
    if smoothness is not None:
        plain_s, prior_s = [], []
        for _ in range(rounds):  # interleaved A/B: the load drifts alike for both
            r = pf.fit(starts, targets, free=free, dtype=dtype)
            plain_s.append(r.fit_seconds)
            rp = pf.fit(starts, targets, free=free, dtype=dtype, texture_smoothness=smoothness)
            prior_s.append(rp.fit_seconds)
        prior = {"smoothness": smoothness, "rounds": rounds, "fit_seconds_plain": plain_s, "fit_seconds_prior": prior_s,
                 "prior_over_plain": float(np.median(np.asarray(prior_s) / np.asarray(plain_s)))}
        for name, t in (("rho_d", truth), ("rho_a", truth_a)):
            if t is None:
                continue
            fitted = np.asarray(rp.material[name])
            und = rp.textures[name]["undetermined_map"]
            det_plain = np.asarray(r.material[name])
            prior[name] = {"filled": rp.textures[name]["filled"],
                           "filled_rel_rms": float(np.sqrt(np.sum((fitted - t)[und] ** 2) / np.sum(t[und] ** 2))) if und.any() else 0.0,
                           "determined_change_rel_rms": float(np.sqrt(np.sum((fitted - det_plain)[~und] ** 2)
                                                                      / np.sum(det_plain[~und] ** 2))),
                           "determined_rel_rms": _texel_rms(rp, name, t)[0]}
    elif repeat:
        t0 = time.perf_counter()
        r = pf.fit(starts, targets, free=free, dtype=dtype)
    wall = time.perf_counter() - t0
    err, n_det = _texel_rms(r, "rho_d", truth)
    row = {
        "targets": "mitsuba" if mitsuba else "phongfit", "render_seconds": render_seconds,
        "views": n_views, "images": len(scenes), "size": size, "texture": tex_side, "dtype": np.dtype(dtype).name,
        "texel_rel_rms": err, "determined": n_det, "texels": int(truth.shape[0] * truth.shape[1]),
        "shininess": r.material["shininess"], "shininess_rel_error": abs(r.material["shininess"] / 20.0 - 1),
        "rho_s": r.material["rho_s"], "image_rmse": r.rmse, "converged": r.converged,
        "fit_seconds": r.fit_seconds, "raster_seconds": r.raster_seconds, "wall_seconds": wall,
        "compile_seconds_first_call": first.compile_seconds, "profile_evaluations": r.iterations,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if ambient:
        row["rho_a"] = dict(zip(("texel_rel_rms", "determined"), _texel_rms(r, "rho_a", truth_a)))
    if prior:
        row["prior"] = prior
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--mitsuba", action="store_true", help="Mitsuba renders as the targets")
    ap.add_argument("--memory", action="store_true", help="peak memory of the 1024^2 texture / 12-view fit (child process)")
    ap.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--free-textures", default="rho_d",
                    help="which parameters are textures (all fitted): rho_d (default), or rho_d with rho_s and/or shininess, "
                         "e.g. rho_d,rho_s,shininess (three lights per view)")
    ap.add_argument("--configs", default=None,
                    help="with --free-textures: VIEWSxIMAGExTEXTURE,... (e.g. 4x64x32,8x128x64) instead of the sweep")
    ap.add_argument("--rtol", type=float, default=None,
                    help="with --free-textures: phongfit.fit._texshine.RTOL (the relative RSS decrease that stops the iterations)")
    ap.add_argument("--atol", default="default",
                    help="with --free-textures: pf.fit's atol (the RSS decrease, relative to the targets' sum of "
                         "squares, that stops the iterations), a comma list run in turn per config, e.g. default,0")
    ap.add_argument("--ambient-texture", action="store_true",
                    help="rho_a a texture too, fitted with rho_d (each view under three lights one at a time)")
    ap.add_argument("--smoothness", type=float, default=None, metavar="LAM",
                    help="also fit with texture_smoothness=LAM, in interleaved A/B rounds with the plain fit (its cost)")
    ap.add_argument("--rounds", type=int, default=3, help="with --smoothness: A/B rounds (default 3)")
    ap.add_argument("--sizes", default=None, help="VIEWSxIMAGExTEXTURE,... for the rho_d / --ambient-texture sweep")
    ap.add_argument("--solver", default="auto",
                    help="with --free-textures: phongfit.fit._texshine.SOLVER, auto (default), reduced or joint (the "
                         "reference); a comma list, e.g. reduced,joint, runs each in turn per config")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.free_textures.split(",") if n.strip()]
    if "rho_d" not in names or not set(names) <= {"rho_d", "rho_s", "shininess"}:
        ap.error("--free-textures: rho_d, and optionally rho_s and shininess")
    quick = args.quick or "PYTEST_CURRENT_TEST" in os.environ
    if args.memory:
        return memory(args, quick)
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import phongfit as pf

    if args.memory_child:
        n_views, size, tex = (4, 64, 64) if quick else (12, 256, 1024)
        row = run(pf, n_views, size, tex, args.dtype, repeat=False)
        print(json.dumps(row))
        return row
    configs = [(4, 64, 32)] if quick else [(4, 64, 32), (8, 128, 64), (8, 128, 128), (8, 256, 128), (8, 256, 256)]
    rows = []
    print(f"seed {SEED}; load average {os.getloadavg()}; {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    if names != ["rho_d"]:
        if args.mitsuba:
            ap.error("--free-textures with --mitsuba: not measured (phongfit's renders only)")
        configs = [(4, 64, 32)] if quick else [(4, 64, 32), (8, 128, 64), (8, 256, 128), (8, 256, 256)]
        if args.rtol is not None:
            from phongfit.fit import _texshine

            _texshine.RTOL = args.rtol
        if args.configs:
            configs = [tuple(int(x) for x in c.split("x")) for c in args.configs.split(",")]
        solvers = [x.strip() for x in args.solver.split(",")]
        if not solvers or not set(solvers) <= {"auto", "reduced", "joint"}:
            ap.error("--solver: auto, reduced, joint, or a comma list of them")
        atols = [None if a.strip() == "default" else float(a) for a in args.atol.split(",")]
        for (n_views, size, tex), solver, atol in ((c, s, a) for c in configs for s in solvers for a in atols):
            row = run_specular(pf, n_views, size, tex, args.dtype, names, solver=solver, atol=atol, ambient=args.ambient_texture,
                               smoothness=args.smoothness)
            rows.append(row)
            errs = ", ".join(f"{k} {row[k]['texel_rel_rms']:.2e} ({row[k]['determined']}/{row[k]['texels']} determined)"
                             for k in names + (["rho_a"] if args.ambient_texture else []))
            print(f"{solver}, atol {row['atol']:g}: {n_views} views {size}^2, textures {tex}^2: texel rel RMS {errs}; image RMSE {row['image_rmse']:.2e}, "
                  f"{row['iterations']} iterations, fit {row['fit_seconds']:.2f} s + raster {row['raster_seconds']:.2f} s "
                  f"(first call's compile {row['compile_seconds_first_call']:.2f} s), converged {row['converged']}, "
                  f"peak RSS {row['peak_rss_mib']:.0f} MiB, load {os.getloadavg()[0]:.1f}", flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        extra = ("_ambient" if args.ambient_texture else "") + (f"_smooth{args.smoothness:g}" if args.smoothness is not None else "")
        (args.out / f"results_{'_'.join(names)}{extra}.json").write_text(json.dumps({"seed": SEED, "load": os.getloadavg(), "rows": rows}, indent=1))
        return rows
    if args.mitsuba and args.ambient_texture:
        ap.error("--ambient-texture with --mitsuba: not measured (phongfit's renders only)")
    if args.sizes:
        configs = [tuple(int(x) for x in c.split("x")) for c in args.sizes.split(",")]
    for n_views, size, tex in configs:
        row = run(pf, n_views, size, tex, args.dtype, mitsuba=args.mitsuba, ambient=args.ambient_texture,
                  smoothness=args.smoothness, rounds=args.rounds)
        rows.append(row)
        amb = (f"rho_a texel rel RMS {row['rho_a']['texel_rel_rms']:.2e} ({row['rho_a']['determined']} determined), "
               if "rho_a" in row else "")
        print(f"{row['targets']}: {n_views} views {size}^2 ({row['images']} images), texture {tex}^2: texel rel RMS "
              f"{row['texel_rel_rms']:.2e} ({row['determined']}/{row['texels']} determined), {amb}"
              f"s error {row['shininess_rel_error']:.1e}, "
              f"image RMSE {row['image_rmse']:.2e}, fit {row['fit_seconds']:.2f} s + raster {row['raster_seconds']:.2f} s "
              f"(first call's compile {row['compile_seconds_first_call']:.2f} s), peak RSS {row['peak_rss_mib']:.0f} MiB, "
              f"load {os.getloadavg()[0]:.1f}", flush=True)
        if "prior" in row:
            pr = row["prior"]
            each = "; ".join(f"{k}: {v['filled']} filled, their rel RMS {v['filled_rel_rms']:.2e}, determined texels moved "
                             f"{v['determined_change_rel_rms']:.1e} (rel RMS to truth {v['determined_rel_rms']:.2e})"
                             for k, v in pr.items() if isinstance(v, dict))
            print(f"  prior {pr['smoothness']:g}: fit seconds with/without, median of {pr['rounds']} interleaved rounds "
                  f"{pr['prior_over_plain']:.2f}x (with {np.median(pr['fit_seconds_prior']):.2f} s, without "
                  f"{np.median(pr['fit_seconds_plain']):.2f} s); {each}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "results_mitsuba.json" if args.mitsuba else "results.json"
    if args.ambient_texture or args.smoothness is not None:
        name = name.replace(".json", ("_ambient" if args.ambient_texture else "") +
                            (f"_smooth{args.smoothness:g}" if args.smoothness is not None else "") + ".json")
    (args.out / name).write_text(json.dumps({"seed": SEED, "load": os.getloadavg(), "rows": rows}, indent=1))
    return rows


def memory(args, quick):
    """The memory bar's fit in a fresh process: its peak RSS (ru_maxrss of the child)."""
    cmd = [sys.executable, __file__, "--memory-child", "--dtype", args.dtype] + (["--quick"] if quick else [])
    load = os.getloadavg()
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    row = json.loads(done.stdout.strip().splitlines()[-1])
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    row["peak_rss_mib"] = max(row["peak_rss_mib"], child)
    print(f"memory bar: {row['views']} views {row['size']}^2, texture {row['texture']}^2: peak RSS "
          f"{row['peak_rss_mib']:.0f} MiB ({row['peak_rss_mib'] / 1024:.2f} GiB, a fresh process, renders included); "
          f"texel rel RMS {row['texel_rel_rms']:.2e} ({row['determined']}/{row['texels']} determined), "
          f"fit {row['fit_seconds']:.1f} s + raster {row['raster_seconds']:.1f} s (compile {row['compile_seconds_first_call']:.1f} s); "
          f"load {load}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results_memory.json").write_text(json.dumps({"seed": SEED, "load": load, "row": row}, indent=1))
    return row


if __name__ == "__main__":
    main()
