"""Where a fresh process spends its time on phongfit's stored programs, one program at a time.

Runs README.md's "Ten lines of Python" block (the copy in `bench_latency.py`, less
the file write) in fresh processes of one checkout: once with an empty
`PHONGFIT_CACHE_DIR` (cold), then `--runs` times with the folder that run filled
(warm). In each process every call of `phongfit._cache.load_or_compile` (the one
door of phongfit's programs to JAX) is timed, with JAX's monitoring events inside
it, so that each program gets:

- cold: trace and export (`jax.export`, Python tracing and lowering), XLA compile;
- warm: lowering the stored program (`jax.jit(exported.call).lower`, which also
  parses its StableHLO; the first one on CPU initializes JAX's LAPACK kernels,
  importing SciPy) and loading its compiled code from JAX's persistent cache;
- its StableHLO size (kB).

It also reports the process's wall and CPU time, and how many seconds the first
lowering spent initializing LAPACK (`import scipy.linalg` timed in a separate
fresh process, after `import jax`).

    python experiments/latency_programs.py --repo . --runs 3

The machine's load inflates every figure; compare figures of one run. Writes
experiments/out/latency_programs/results.json and prints a table.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_latency import readme_statements  # noqa: E402

OUT = HERE / "out" / "latency_programs"
MARK = "LATENCY_PROGRAMS_JSON "

HEAD = r'''
import json as _lp_json, sys as _lp_sys, time as _lp_time
import jax.monitoring as _lp_mon
_lp_rows, _lp_events = [], []
_lp_mon.register_event_duration_secs_listener(lambda ev, d, **kw: _lp_events.append((ev, float(d))))
import phongfit._cache as _lp_cache
_lp_inner = _lp_cache.load_or_compile

def _lp_timed(key, fn, args=(), kwargs=None, *rest, **kw):
    n0, t0 = len(_lp_events), _lp_time.perf_counter()
    out = _lp_inner(key, fn, args, kwargs, *rest, **kw)
    evs = _lp_events[n0:]
    name = key[0] if isinstance(key, tuple) and key and isinstance(key[0], str) else repr(key)[:60]
    if name == "phongfit.fit.compile_program":
        name += "." + str(key[-1])
    s = lambda e: sum(d for ev, d in evs if ev.endswith(e))  # noqa: E731
    _lp_rows.append({"program": name.replace("phongfit.", ""), "seconds": _lp_time.perf_counter() - t0,
                     "trace": s("jaxpr_trace_duration"), "lower": s("jaxpr_to_mlir_module_duration"),
                     "compile": s("backend_compile_duration"), "cache_read": s("cache_retrieval_time_sec")})
    return out

_lp_cache.load_or_compile = _lp_timed
'''

TAIL = r'''
import glob as _lp_glob, os as _lp_os
_lp_sizes = sorted(_lp_os.path.getsize(p) // 1024 for p in _lp_glob.glob(
    _lp_os.path.join(_lp_os.environ["PHONGFIT_CACHE_DIR"], "programs", "*", "*.pfx")))
_lp_sys.stderr.write(MARK + _lp_json.dumps({"rows": _lp_rows, "sizes_kb": _lp_sizes,
                     "scipy": "scipy.linalg" in _lp_sys.modules}) + "\n")
'''


def script() -> str:
    body = "\n".join(src for _, src in readme_statements())
    return HEAD + body + "\n" + TAIL.replace("MARK", repr(MARK))


def run(python, repo, cache, path):
    env = {k: v for k, v in os.environ.items() if not (k.startswith("JAX_") and "CACHE" in k)}
    env.update(PYTHONPATH=str(repo), PHONGFIT_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    p = subprocess.Popen([python, str(path)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode(errors="replace")
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(err[-2000:])
    data = next(json.loads(ln[len(MARK):]) for ln in err.splitlines() if ln.startswith(MARK))
    data.update(wall_s=wall, cpu_s=ru.ru_utime + ru.ru_stime)
    return data


def scipy_import(python) -> float:
    code = "import jax, time; t = time.perf_counter(); import scipy.linalg; print(time.perf_counter() - t)"
    return float(subprocess.run([python, "-c", code], capture_output=True, text=True, check=True).stdout)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", default=str(HERE.parent))
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--runs", type=int, default=3, help="warm processes")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="latency_programs_"))
    path = work / "readme.py"
    path.write_text(script())
    cache = work / "cache"
    cold = run(a.python, a.repo, cache, path)
    warm = [run(a.python, a.repo, cache, path) for _ in range(a.runs)]
    scipy_s = statistics.median(scipy_import(a.python) for _ in range(3))
    med = lambda xs: statistics.median(xs)  # noqa: E731
    lines = ["| program | cold: trace s | cold: XLA compile s | warm: lower s | warm: load s |", "|---|---|---|---|---|"]
    for i, row in enumerate(cold["rows"]):
        wl = med([w["rows"][i]["lower"] for w in warm])
        wc = med([w["rows"][i]["compile"] for w in warm])
        lines.append(f"| `{row['program']}` | {row['trace'] + row['lower']:.2f} | {row['compile']:.2f} | {wl:.3f} | {wc:.3f} |")
    tot = lambda rows, k: sum(r[k] for r in rows)  # noqa: E731
    lines.append(f"| total ({len(cold['rows'])} programs) | {tot(cold['rows'], 'trace') + tot(cold['rows'], 'lower'):.2f} | "
                 f"{tot(cold['rows'], 'compile'):.2f} | {med([tot(w['rows'], 'lower') for w in warm]):.3f} | "
                 f"{med([tot(w['rows'], 'compile') for w in warm]):.3f} |")
    lines += ["", f"cold process: {cold['wall_s']:.2f} s wall, {cold['cpu_s']:.2f} s CPU; warm (median of {a.runs}): "
              f"{med([w['wall_s'] for w in warm]):.2f} s wall, {med([w['cpu_s'] for w in warm]):.2f} s CPU; "
              f"StableHLO sizes (kB): {cold['sizes_kb']}; `import scipy.linalg` after `import jax`: {scipy_s:.3f} s "
              f"(SciPy imported by the warm run: {warm[0]['scipy']}); load average {os.getloadavg()[0]:.1f}"]
    table = "\n".join(lines)
    print(table)
    (out / "results.json").write_text(json.dumps({"cold": cold, "warm": warm, "scipy_import_s": scipy_s,
                                                  "repo": a.repo, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}, indent=1))
    (out / "table.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
