"""`pf.fit_many(jobs)` against a loop of `pf.fit`, measured the way a research script calls it.

This file is itself such a script: `main()` is called at the top level, with no
`if __name__ == "__main__":` guard (as most research scripts and every notebook
cell are written), so it also checks that the default executor works there
(worker processes would re-import this file and die).

The jobs are experiments/bench_fit_many.py's (its `make_jobs`: the default
scene's blob, 128x128, one random light per job, a target rendered with a random
material; fits of rho_a, RGB rho_d, rho_s and shininess from one start), loaded
into memory as `{"id", "scene", "target"}` dicts. Both sides are called with
their defaults, `pf.fit_many(jobs)` and `[pf.fit(scene, target) for ...]`:

- first calls: the first `pf.fit_many(jobs)` of the process and the first loop,
  each paying its own compilation (or its load from the persistent cache);
- paired rounds: the loop and `pf.fit_many(jobs)` alternated, so that both see the
  same background load (this machine is shared); the median ratio of their fits
  per second is the figure docs/scale.md quotes.

    python experiments/bench_fit_many_script.py               # 500 jobs, 5 rounds
    python experiments/bench_fit_many_script.py --jobs 64 --rounds 3

Writes experiments/out/bench_fit_many_script/results.json and prints one line per round.
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "out" / "bench_fit_many_script"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=500)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)

    sys.path.insert(0, str(HERE))
    from bench_fit_many import make_jobs

    import phongfit as pf
    from phongfit.batch._jobs import load_job, read_jobs

    OUT.mkdir(parents=True, exist_ok=True)
    jobs_file = make_jobs(OUT / "jobs", args.jobs, args.size, args.seed)
    jobs = []
    for job in read_jobs(jobs_file):
        scene, target, _ = load_job(job)
        jobs.append({"id": job["id"], "scene": scene, "target": target})
    print(f"bench_fit_many_script: {len(jobs)} jobs at {args.size}x{args.size}, seed {args.seed}", flush=True)

    t0 = time.perf_counter()
    lines = pf.fit_many(jobs)
    first_many = time.perf_counter() - t0
    t0 = time.perf_counter()
    loop = [pf.fit(job["scene"], job["target"]) for job in jobs]
    first_loop = time.perf_counter() - t0
    assert not any("error" in line for line in lines), [line for line in lines if "error" in line][:1]
    print(f"  first calls: fit_many {len(jobs) / first_many:.1f} fits/s, loop {len(jobs) / first_loop:.1f} fits/s "
          f"({first_loop / first_many:.2f}x)", flush=True)

    rounds = []
    for k in range(args.rounds):
        t0 = time.perf_counter()
        loop = [pf.fit(job["scene"], job["target"]) for job in jobs]
        t1 = time.perf_counter()
        lines = pf.fit_many(jobs)
        t2 = time.perf_counter()
        r = {"loop": len(jobs) / (t1 - t0), "fit_many": len(jobs) / (t2 - t1)}
        r["ratio"] = r["fit_many"] / r["loop"]
        rounds.append(r)
        print(f"  round {k + 1}: loop {r['loop']:.1f} fits/s, fit_many {r['fit_many']:.1f} fits/s: {r['ratio']:.2f}x",
              flush=True)
    ratios = sorted(r["ratio"] for r in rounds)
    median = ratios[len(ratios) // 2]
    diff = 0.0
    for line, result in zip(lines, loop):
        for key, want in result.material.items():
            want = np.asarray(want, np.float64)
            diff = max(diff, float(np.max(np.abs(np.asarray(line["material"][key]) - want) / np.abs(want))))
    res = {"jobs": len(jobs), "size": args.size, "first_calls": {"fit_many_s": first_many, "loop_s": first_loop},
           "rounds": rounds, "median_ratio": median, "max_rel_diff": diff,
           "batch": lines[0]["batch"], "python": platform.python_version(), "cores": os.cpu_count(),
           "load_after": os.getloadavg(), "command": "python experiments/bench_fit_many_script.py " + " ".join(argv or sys.argv[1:]),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (OUT / "results.json").write_text(json.dumps(res, indent=2))
    print(f"bench_fit_many_script: median of {len(rounds)} rounds {median:.2f}x the loop (max rel. diff {diff:.1e}; "
          f"stacks: {lines[0]['batch']})", flush=True)
    return 0


# Called at the top level on purpose: no `if __name__ == "__main__":` (see the docstring).
sys.exit(main())
