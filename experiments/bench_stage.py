"""Render and fit times of two checkouts, in paired alternating rounds.

Each round runs one fresh process per checkout (baseline first, then this one, or
the other way round on odd rounds), each of which times:

- `pf.render` of the default scene at `--size` x `--size` (float32), with a
  slightly different eye each frame: the median of `--frames` after `--warmup`
  warm-up frames; the first frame (compile or cache load) is reported apart;
- `pf.fit` of the default scene (float32, varpro, the README's free set) to its
  own render from a perturbed start: the median `fit_seconds` of `--fits` fits
  after one warm-up fit (compile_seconds apart).

    python experiments/bench_stage.py --baseline /work/wt/baseline --rounds 4

The machine is shared: each figure comes with the spread over the rounds.
Writes experiments/out/bench_stage/results.json.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

CHILD = r"""
import json, sys, time
import numpy as np
import phongfit as pf
size, frames, warmup, fits = (int(a) for a in sys.argv[1:5])
scene = pf.default_scene(camera={"width": size, "height": size})
eye = np.asarray(scene.camera.eye, np.float64)
out = {}
t0 = time.perf_counter()
np.asarray(pf.render(scene))
out["render_first_s"] = time.perf_counter() - t0
times = []
for i in range(warmup + frames):
    s = scene.replace(camera={"eye": (eye + [0.01 * (i + 1), -0.005 * (i + 1), 0.0]).tolist()})
    t0 = time.perf_counter()
    np.asarray(pf.render(s))
    if i >= warmup:
        times.append(time.perf_counter() - t0)
out["render_ms"] = 1e3 * float(np.median(times))
target = np.asarray(pf.render(scene))
start = scene.replace(material={"rho_a": 0.5, "rho_d": 0.4, "rho_s": 0.8, "shininess": 25.0})
r = pf.fit(start, target)
out["fit_compile_s"] = r.compile_seconds
fs = [pf.fit(start, target).fit_seconds for _ in range(fits)]
out["fit_ms"] = 1e3 * float(np.median(fs))
t0 = time.perf_counter()
pf.fit(start, target)
out["fit_call_ms"] = 1e3 * (time.perf_counter() - t0)
out["rmse"] = r.rmse
print(json.dumps(out))
"""


def child(path, args, cache):
    env = dict(os.environ, PYTHONPATH=path, PHONGFIT_CACHE_DIR=cache)
    cmd = [sys.executable, "-c", CHILD, str(args.size), str(args.frames), str(args.warmup), str(args.fits)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="the other checkout (its root)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--fits", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(HERE, "out", "bench_stage"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    sides = {"baseline": os.path.abspath(args.baseline), "this": ROOT}
    caches = {k: os.path.join(args.out, f"cache-{k}") for k in sides}
    rows = {k: [] for k in sides}
    for r in range(args.rounds):
        order = list(sides) if r % 2 == 0 else list(sides)[::-1]
        for k in order:
            got = child(sides[k], args, caches[k])
            rows[k].append(got)
            print(f"round {r} {k:8s} " + " ".join(f"{n}={v:.4g}" for n, v in got.items()), flush=True)
    summary = {}
    for k, rs in rows.items():
        summary[k] = {n: {"median": statistics.median(r[n] for r in rs), "min": min(r[n] for r in rs),
                          "max": max(r[n] for r in rs)} for n in rs[0]}
    for n in ("render_ms", "fit_ms", "fit_call_ms"):
        b, t = summary["baseline"][n], summary["this"][n]
        print(f"{n}: baseline {b['median']:.3f} [{b['min']:.3f}, {b['max']:.3f}]  this {t['median']:.3f} "
              f"[{t['min']:.3f}, {t['max']:.3f}]  ratio {t['median'] / b['median']:.3f}")
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump({"args": vars(args), "rows": rows, "summary": summary, "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}, f, indent=1)


if __name__ == "__main__":
    main()
