"""Where a stacked fit's time goes: `fit_many`'s stages run one after another on one stack.

Takes the first 64 jobs of `bench_fit_many.py`'s job file (run that first), and
times per job, median of 5 passes after 2 warm-ups: the light factors at the shared
shading points (`fit._batch.shared_factors`), the set-up on the host
(`fit._fit.setup`), the dispatch of the stack (`launch_batch`), the wait for its
solve and statistics programs, and the report; each with the process's CPU time
(all threads). In `fit_many` these overlap (the next chunk is set up while the
device solves this one), so the sum is more than a stacked fit's wall time.

    python experiments/fit_many_stages.py
"""

import time
from pathlib import Path

import jax
import numpy as np

from phongfit._render import float_dtype
from phongfit.batch._jobs import load_job, read_jobs
from phongfit.fit._batch import launch_batch, shared_factors
from phongfit.fit._fit import setup

FOLDER = Path(__file__).resolve().parent / "out" / "bench_fit_many"


def main(n: int = 64) -> None:
    jobs_file = next(FOLDER.rglob("jobs.jsonl"), None)
    if jobs_file is None:
        raise SystemExit(f"fit_many_stages: no jobs.jsonl under {FOLDER} (run experiments/bench_fit_many.py first)")
    loaded = [load_job(j) for j in read_jobs(jobs_file)[:n]]

    def one_pass() -> tuple:
        wall, cpu = {}, {}

        def clock(name, fn):
            t, c = time.perf_counter(), time.process_time()
            out = fn()
            wall[name], cpu[name] = time.perf_counter() - t, time.process_time() - c
            return out

        factors = clock("factors", lambda: shared_factors([s for s, _, _ in loaded], float_dtype()))
        preps = clock("setup", lambda: [setup(s, t, factors=[f], host=True, **kw) for (s, t, kw), f in zip(loaded, factors)])
        groups: dict = {}
        for p in preps:
            groups.setdefault(p.key, []).append(p)
        launched = clock("dispatch", lambda: [launch_batch(g) for g in groups.values()])
        clock("solve", lambda: [jax.block_until_ready((x._out, x._stats)) for x in launched])
        clock("report", lambda: [x.results() for x in launched])
        return wall, cpu, len(groups)

    for _ in range(2):
        one_pass()
    passes = [one_pass() for _ in range(5)]
    print(f"{n} jobs, {passes[0][2]} stack(s); ms per job, median of {len(passes)} passes:")
    for name in passes[0][0]:
        w = np.median([p[0][name] for p in passes]) * 1e3 / n
        c = np.median([p[1][name] for p in passes]) * 1e3 / n
        print(f"  {name:9s} wall {w:6.2f}  cpu {c:6.2f}")
    total = np.median([sum(p[0].values()) for p in passes]) * 1e3 / n
    print(f"  {'total':9s} wall {total:6.2f}")


if __name__ == "__main__":
    main()
