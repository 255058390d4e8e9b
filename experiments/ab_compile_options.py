"""phongfit's XLA compile options against XLA's defaults, in paired rounds.

`phongfit._cache.CPU_COMPILER_OPTIONS` (XLA's classic elemental emitters instead
of its MLIR fusion emitters, on every program but the visibility pass, which keeps
XLA's defaults on both sides) against XLA's defaults (`PHONGFIT_XLA_DEFAULTS=1`),
the same source, each workload in fresh processes with an empty
`PHONGFIT_CACHE_DIR`, the two sides alternated round by round (A B A B ...).
Per workload and side, what a user sees:

- `first s`: the first call in the process (trace, compile, run);
- `steady ms`: the median of the later calls (the compiled programs reused);
- `compile s`: XLA's compile time in the process (`jax.monitoring`'s
  backend-compile events), everything included.

The workloads:

- `render-N`: `np.asarray(pf.render(scene))` on a 512x512 Phong icosphere of N
  triangles (a scene file read with `pf.load_scene`), the eye moved each frame;
- `fit4`: the README's blob at 256x256, `pf.fit` of rho_a, rho_d, rho_s and the
  shininess (`result.fit_seconds`);
- `ball`: `pf.fit` of the 48 DiLiGenT photographs (`pf.load_photometric_stereo`),
  skipped where the folder is absent;
- `texture`: the README's six-view rho_d texture fit (64x64 texels, 256x256).

    python experiments/ab_compile_options.py --rounds 3
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DILIGENT = Path(os.environ.get("PHONGFIT_DILIGENT", ROOT.parent / "shared" / "data" / "diligent_ball"))
MARK = "AB_COMPILE_OPTIONS "

CHILD = r'''
import json, statistics, sys, time
import jax.monitoring as mon
compiles = []
mon.register_event_duration_secs_listener(
    lambda ev, d, **kw: compiles.append(d) if ev.endswith("backend_compile_duration") else None)
import numpy as np
import phongfit as pf
work, folder, steady = sys.argv[1], sys.argv[2], int(sys.argv[3])

def timed(f):
    t = time.perf_counter(); f(); return time.perf_counter() - t

if work.startswith("render-"):
    sub = {"1280": 3, "20480": 5, "81920": 6}[work.split("-")[1]]
    path = folder + "/scene.json"
    sys.path.insert(0, sys.argv[5])
    from bench_render import scene_dict
    json.dump(scene_dict(sub, 512), open(path, "w"))
    scene = pf.load_scene(path)
    eyes = [[4 * np.sin(0.01 * i), 0.0, 4 * np.cos(0.01 * i)] for i in range(steady + 1)]
    scenes = [scene.replace(camera={"eye": e}) for e in eyes]
    first = timed(lambda: np.asarray(pf.render(scenes[0])))
    times = [timed(lambda s=s: np.asarray(pf.render(s))) for s in scenes[1:]]
elif work == "fit4":
    scene = pf.default_scene()
    target = pf.render(scene.replace(material={"rho_a": 0.2, "rho_d": 0.7, "rho_s": 0.4, "shininess": 40}))
    free = ["rho_a", "rho_d", "rho_s", "shininess"]
    first = timed(lambda: pf.fit(scene, target, free=free))
    times = [pf.fit(scene, target, free=free).fit_seconds for _ in range(steady)]
elif work == "ball":
    scenes, targets = pf.load_photometric_stereo(sys.argv[4])
    first = timed(lambda: pf.fit(scenes, targets))
    times = [pf.fit(scenes, targets).fit_seconds for _ in range(steady)]
elif work == "texture":
    truth = pf.Texture(np.random.default_rng(0).uniform(0.2, 0.8, (64, 64, 3)))
    base = pf.default_scene().replace(mesh={"builtin": "uv_sphere"})
    views = [base.replace(camera={"eye": [3 * np.sin(a), 1.0, 3 * np.cos(a)]})
             for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    photos = [pf.render(v.replace(material={"rho_d": truth})) for v in views]
    start = [v.replace(material={"rho_d": pf.Texture(np.full((64, 64, 3), 0.5))}) for v in views]
    first = timed(lambda: pf.fit(start, photos))
    times = [pf.fit(start, photos).fit_seconds for _ in range(steady)]
print("AB_COMPILE_OPTIONS " + json.dumps({"first": first, "steady": statistics.median(times),
                                         "compile": sum(compiles)}))
'''


def run(work: str, defaults: bool, steady: int) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        env = {k: v for k, v in os.environ.items() if k != "PHONGFIT_XLA_DEFAULTS"}
        env.update(PHONGFIT_CACHE_DIR=os.path.join(folder, "cache"), PYTHONPATH=str(ROOT))
        if defaults:
            env["PHONGFIT_XLA_DEFAULTS"] = "1"
        out = subprocess.run([sys.executable, "-c", CHILD, work, folder, str(steady), str(DILIGENT), str(ROOT / "experiments")],
                             env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(next(ln for ln in out.splitlines() if ln.startswith(MARK))[len(MARK):])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steady", type=int, default=7, help="calls after the first, per process (their median)")
    ap.add_argument("--work", default="render-1280,render-20480,render-81920,fit4,ball,texture")
    args = ap.parse_args(argv)
    works = [w for w in args.work.split(",") if w != "ball" or DILIGENT.is_dir()]
    rows = {w: {"phongfit": [], "defaults": []} for w in works}
    for r in range(args.rounds):
        for w in works:
            for side in ("phongfit", "defaults"):
                res = run(w, side == "defaults", args.steady)
                rows[w][side].append(res)
                print(f"round {r + 1}/{args.rounds} {w:13s} {side:8s} first {res['first']:.2f} s, "
                      f"steady {1e3 * res['steady']:.1f} ms, compile {res['compile']:.2f} s", flush=True)
    med = lambda xs, k: statistics.median(x[k] for x in xs)  # noqa: E731
    print("\n| workload | compile s (options / defaults) | first s | steady ms | steady ratio (per round, median, min-max) |")
    print("|---|---|---|---|---|")
    for w, sides in rows.items():
        a, b = sides["phongfit"], sides["defaults"]
        ratios = sorted(x["steady"] / y["steady"] for x, y in zip(a, b))
        print(f"| {w} | {med(a, 'compile'):.2f} / {med(b, 'compile'):.2f} | {med(a, 'first'):.2f} / {med(b, 'first'):.2f} | "
              f"{1e3 * med(a, 'steady'):.1f} / {1e3 * med(b, 'steady'):.1f} | "
              f"{statistics.median(ratios):.2f} ({ratios[0]:.2f}-{ratios[-1]:.2f}) |")
    print(f"\n{args.rounds} paired rounds; `python experiments/ab_compile_options.py {' '.join(argv or sys.argv[1:])}`")


if __name__ == "__main__":
    main()
