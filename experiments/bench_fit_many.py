"""Fits per second for many jobs: a loop over `pf.fit`, stacked programs, worker processes, Dask.

The jobs: the default scene's blob (subdivisions 4, 5120 triangles), Phong
shading, 128x128 pixels, one light per job of a random type (point or
directional), position and colours, and a target rendered with a random
material (rho_a, RGB rho_d, rho_s, shininess in [5, 200]); every fit starts from
one material and frees rho_a, rho_d, rho_s and shininess (the default). The jobs
are written as files (a scene JSON and a .npy target each, and JOBS.jsonl).

The rows, each in a fresh subprocess (its peak memory is its own: the resident
memory of its whole process tree, sampled every 20 ms, and the process's own
`ru_maxrss`):

- loop: the jobs loaded into memory first, then `for job: pf.fit(scene, target)`.
- stacked (map / vmap): the same in-memory jobs through `pf.fit_many(jobs,
  workers=0)`: shared rasterization, stacks of one static shape solved in one
  program (mapped or vmapped on the device).
- stacked, from the files: `pf.fit_many(JOBS.jsonl, workers=0)`, loading included.
- paired: rounds of the loop and of the stacked program (map), alternated in one
  process: the ratio of their fits per second with the same background load.
- local executor, 2 workers; Dask local cluster, 2 workers: `pf.fit_many(JOBS.jsonl,
  executor=..., workers=2)`, end to end (the workers' start included).

The in-process rows are timed after a warm-up in the same process that compiles
their programs (the loop: its first 8 jobs; the stacked rows: a first pass over
all jobs); the executors' workers start fresh and load the programs that the
earlier rows put in the persistent cache. The sweep:
throughput of the stacked program against the batch size (in-memory jobs).
Each row's materials are compared with the loop's (max relative difference).

    python experiments/bench_fit_many.py                 # 500 jobs, writes docs/scale.md
    python experiments/bench_fit_many.py --jobs 64 --quick --no-doc
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "out" / "bench_fit_many"
DOC = ROOT / "docs" / "scale.md"
START = {"rho_a": 0.2, "rho_d": [0.5, 0.5, 0.5], "rho_s": 0.5, "shininess": 20.0}


# -- the jobs ------------------------------------------------------------------


def make_jobs(folder: Path, n: int, size: int, seed: int) -> Path:
    import phongfit as pf

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = pf.default_scene(camera={"width": size, "height": size}, material=START)
    lines = []
    for i in range(n):
        colour = lambda lo, hi: [float(x) for x in rng.uniform(lo, hi, 3)]  # noqa: E731
        light = {"L_a": colour(0, 0.3), "L_d": colour(0.4, 1), "L_s": colour(0.4, 1)}
        if rng.random() < 0.5:
            light |= {"type": "point", "position": [float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)), float(rng.uniform(2, 4))]}
        else:
            light |= {"type": "directional", "direction": [float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), -1.0]}
        truth = {"rho_a": float(rng.uniform(0.05, 0.4)), "rho_d": colour(0.2, 0.9),
                 "rho_s": float(rng.uniform(0.1, 0.8)), "shininess": float(rng.uniform(5, 200))}
        scene = base.replace(lights=[light])
        (folder / f"job{i:04d}.json").write_text(json.dumps(scene.to_dict()))
        np.save(folder / f"job{i:04d}.npy", np.asarray(pf.render(scene.replace(material=truth)), np.float32))
        lines.append(json.dumps({"id": f"job{i:04d}", "scene": f"job{i:04d}.json", "target": f"job{i:04d}.npy"}))
    path = folder / "jobs.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


# -- one row (in its own process) ---------------------------------------------------


class PeakMemory:
    """The peak resident memory of this process and its children (sampled)."""

    def __init__(self):
        import psutil

        self.proc = psutil.Process()
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self):
        total = 0
        for p in [self.proc, *self.proc.children(recursive=True)]:
            try:
                total += p.memory_info().rss
            except Exception:  # noqa: BLE001 -- a child that just ended
                pass
        self.peak = max(self.peak, total)

    def _run(self):
        while not self._stop.wait(0.02):
            self._sample()

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        self._sample()
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return max(self.peak, own) / 2**20


def run_row(args) -> dict:
    import phongfit as pf
    from phongfit.batch._jobs import load_job, read_jobs

    mem = PeakMemory()
    jobs_file = Path(args.jobs_file)
    file_jobs = read_jobs(jobs_file)
    loaded = []
    for job in file_jobs:
        scene, target, _ = load_job(job)
        loaded.append({"id": job["id"], "scene": scene, "target": target})
    kind, lines = args.row, None
    if kind == "loop":
        for j in loaded[:8]:  # both light types compiled
            pf.fit(j["scene"], j["target"])
        t0 = time.perf_counter()
        results = [pf.fit(j["scene"], j["target"]) for j in loaded]
        seconds = time.perf_counter() - t0
        lines = [{"id": j["id"], **r.to_dict()} for j, r in zip(loaded, results)]
    elif kind == "paired":
        # Rounds of the loop and the stacked program on the same jobs, alternated in one
        # process, so that both see the same background load (this machine is shared).
        for j in loaded[:8]:
            pf.fit(j["scene"], j["target"])
        pf.fit_many(loaded, workers=0, batch_size=args.batch_size, mode="map")
        rounds = []
        n = len(loaded)
        for _ in range(args.rounds):
            t0, c0 = time.perf_counter(), time.process_time()
            for j in loaded:
                pf.fit(j["scene"], j["target"])
            t1, c1 = time.perf_counter(), time.process_time()
            lines = pf.fit_many(loaded, workers=0, batch_size=args.batch_size, mode="map")
            t2, c2 = time.perf_counter(), time.process_time()
            rounds.append({"loop": n / (t1 - t0), "stacked": n / (t2 - t1),
                           "loop_cpu_ms": 1e3 * (c1 - c0) / n, "stacked_cpu_ms": 1e3 * (c2 - c1) / n})
        peak = mem.stop()
        Path(args.results).write_text("".join(json.dumps(line) + "\n" for line in lines))
        ratios = sorted(r["stacked"] / r["loop"] for r in rounds)
        return {"row": kind, "fits": len(lines), "errors": sum("error" in line for line in lines),
                "rounds": rounds, "median_ratio": ratios[len(ratios) // 2], "fits_per_s": rounds[-1]["stacked"],
                "peak_mb": peak, "seconds": 0.0}
    elif kind.startswith("stacked"):
        mode = "vmap" if kind.endswith("vmap") else "map"
        source = str(jobs_file) if kind.startswith("stacked-files") else loaded
        # A first pass compiles every program the timed pass runs (stack sizes, light
        # counts per type), as the loop's warm-up does for its own.
        pf.fit_many(loaded, workers=0, batch_size=args.batch_size, mode=mode)
        t0 = time.perf_counter()
        lines = pf.fit_many(source, workers=0, batch_size=args.batch_size, mode=mode)
        seconds = time.perf_counter() - t0
    else:
        executor = "dask" if kind == "dask" else "local"
        out = Path(args.results)
        out.unlink(missing_ok=True)
        t0 = time.perf_counter()
        lines = pf.fit_many(jobs_file, out=out, executor=executor, workers=args.workers, batch_size=args.batch_size)
        seconds = time.perf_counter() - t0
    peak = mem.stop()
    Path(args.results).write_text("".join(json.dumps(line) + "\n" for line in lines))
    errors = sum("error" in line for line in lines)
    return {"row": kind, "fits": len(lines), "errors": errors, "seconds": seconds,
            "fits_per_s": len(lines) / seconds, "peak_mb": peak}


# -- the parent -----------------------------------------------------------------------


def subprocess_row(row: str, jobs_file: Path, batch_size: int, workers: int, out: Path, rounds: int = 5) -> dict:
    results = out / f"results-{row}-{batch_size}.jsonl"
    cmd = [sys.executable, __file__, "--row", row, "--jobs-file", str(jobs_file), "--batch-size", str(batch_size),
           "--workers", str(workers), "--results", str(results), "--rounds", str(rounds)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"row {row} failed:\n{proc.stderr[-4000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["results"] = str(results)
    print(f"  {row:14s} batch {batch_size:4d}: {res['fits_per_s']:7.1f} fits/s, peak {res['peak_mb']:.0f} MB", flush=True)
    return res


def _materials(path) -> dict:
    out = {}
    for t in Path(path).read_text().splitlines():
        line = json.loads(t)
        if "error" not in line:
            m = line["material"]
            out[line["id"]] = np.concatenate([np.ravel(m[k]) for k in ("rho_a", "rho_d", "rho_s", "shininess")])
    return out


def max_rel_diff(path, ref) -> float:
    got = _materials(path)
    return max(float(np.max(np.abs(got[k] - v) / np.abs(v))) for k, v in ref.items())


def machine() -> dict:
    import jax

    cpu = cpu_model()
    versions = {}
    for name in ("jax", "jaxlib", "numpy", "dask", "distributed"):
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = "-"
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "versions": versions, "devices": str(jax.devices()),
            "XLA_FLAGS": os.environ.get("XLA_FLAGS"), "x64": bool(jax.config.jax_enable_x64)}


def _median(rounds, key) -> float:
    values = sorted(r[key] for r in rounds)
    return values[len(values) // 2]


BEGIN, END = "<!-- bench_fit_many: begin (generated) -->", "<!-- bench_fit_many: end -->"


def write_doc(res: dict, path: Path) -> None:
    """Replace the generated part of docs/scale.md (between its markers)."""
    text = path.read_text() if path.exists() else f"# Many fits\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(head + BEGIN + "\n" + generated(res) + "\n" + END + tail)


def generated(res: dict) -> str:
    m = res["machine"]
    rows = {r["row"]: r for r in res["rows"]}
    loop = rows["loop"]["fits_per_s"]
    names = {
        "loop": "Python loop over `pf.fit` (in-memory jobs)",
        "stacked-map": "stacked program, `mode=\"map\"` (in-memory jobs, this process)",
        "stacked-vmap": "stacked program, `mode=\"vmap\"` (in-memory jobs, this process)",
        "stacked-files": "stacked program from JOBS.jsonl (loading included, this process)",
        "local": f"local executor, {res['workers']} workers (JOBS.jsonl, end to end)",
        "dask": f"Dask local cluster, {res['workers']} workers (JOBS.jsonl, end to end)",
    }
    lines = [
        f"## {res['jobs']} jobs of the blob at {res['size']}x{res['size']}",
        "",
        f"{res['jobs']} jobs: the default scene's blob, Phong shading, one light per job of a random type, "
        "position and colours, a target rendered with a random material, and a fit of "
        "rho_a, RGB rho_d, rho_s and shininess (varpro, float32) from one start. Batch size "
        f"{res['batch_size']}. *vs loop*: the row's fits per second over the loop's, measured in the same run; "
        "*max rel. diff*: the largest relative difference of any fitted parameter from the loop's result.",
        "",
        "| how | fits/s | vs loop | peak memory MB | max rel. diff |",
        "|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(f"| {names[r['row']]} | {r['fits_per_s']:.1f} | {r['fits_per_s'] / loop:.2f}x | "
                     f"{r['peak_mb']:.0f} | {r['diff']:.1e} |")
    p = res.get("paired")
    if p:
        per = ", ".join(f"{r['loop']:.0f} / {r['stacked']:.0f}" for r in p["rounds"])
        lines += [
            "",
            f"**Loop and stacked program alternated in one process** ({len(p['rounds'])} rounds over the same "
            f"{res['jobs']} jobs, so that both see the same background load): the stacked program (`map`) gives "
            f"**{p['median_ratio']:.2f}x** the loop's fits per second (median of the rounds; loop / stacked fits/s "
            f"per round: {per}; max rel. diff {p['diff']:.1e}). CPU time per fit (all of the process's threads, "
            f"median): loop {_median(p['rounds'], 'loop_cpu_ms'):.1f} ms, stacked "
            f"{_median(p['rounds'], 'stacked_cpu_ms'):.1f} ms.",
        ]
    lines += [
        "",
        "### Throughput against the batch size",
        "",
        f"The stacked program in this process on the same in-memory jobs ({res['sweep_jobs']} of them), "
        "by batch size (the most jobs taken at a time, and so the largest stack):",
        "",
        "| batch size | map fits/s | vmap fits/s |",
        "|---|---|---|",
    ]
    for b in res["sweep"]:
        lines.append(f"| {b['batch_size']} | {b['map']:.1f} | {b.get('vmap', float('nan')):.1f} |")
    lines += ["", *NOTES, "", "### Machine and command", "",
              f"- CPU: {m['cpu']}, {m['cores']} cores (shared), Python {m['python']}, {m['platform']}",
              "- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
              f"- JAX devices: {m['devices']}; XLA_FLAGS: {m['XLA_FLAGS']}",
              f"- load average before / after: {res['load_before']} / {res['load_after']}",
              f"- command: `{res['command']}` ({res['date']})"]
    return "\n".join(lines)


NOTES = [
    "Notes:",
    "",
    "- The stacked rows share one rasterization among the jobs that differ only in their",
    "  lights (here all of them: one mesh, one camera), solve the stacks in one compiled",
    "  program each, and dispatch a stack's solve before reporting the previous stack,",
    "  so host and device work overlap. The loop pays, per fit, the rasterization, the",
    "  light factors, several dispatches and the solve.",
    "- `map` solves a stack's fits one after another inside one program; `vmap` vectorises",
    "  them. On this CPU XLA runs the vmapped solve slower than the mapped one (the",
    "  vectorised while loop runs until its slowest fit stops, and its batched matrix",
    "  products are slow on XLA's CPU backend), so `map` is the default on CPUs and `vmap`",
    "  on accelerators.",
    "- The executors' rows include starting the workers (a fresh Python and JAX each,",
    "  their programs loaded from the persistent cache) and reading the job files.",
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=500)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sweep", default="1,4,16,64,128", help="batch sizes of the sweep")
    ap.add_argument("--sweep-jobs", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the paired loop / stacked measurement")
    ap.add_argument("--quick", action="store_true", help="no vmap in the sweep, no Dask")
    ap.add_argument("--no-doc", action="store_true", help="do not write docs/scale.md")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--doc-from", metavar="RESULTS.json", help="only write docs/scale.md from a run's results.json")
    ap.add_argument("--row", help=argparse.SUPPRESS)
    ap.add_argument("--jobs-file", help=argparse.SUPPRESS)
    ap.add_argument("--results", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.row:
        print(json.dumps(run_row(args)))
        return 0

    if args.doc_from:
        write_doc(json.loads(Path(args.doc_from).read_text()), DOC)
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"bench_fit_many: {args.jobs} jobs at {args.size}x{args.size}, seed {args.seed}, in {out}", flush=True)
    jobs_file = make_jobs(out / "jobs", args.jobs, args.size, args.seed)
    load_before = " ".join(f"{x:.2f}" for x in os.getloadavg())
    rows = ["loop", "stacked-map", "stacked-vmap", "stacked-files", "local"] + ([] if args.quick else ["dask"])
    res = {"jobs": args.jobs, "size": args.size, "batch_size": args.batch_size, "workers": args.workers,
           "rows": [], "sweep": [], "sweep_jobs": min(args.sweep_jobs, args.jobs)}
    for row in rows:
        res["rows"].append(subprocess_row(row, jobs_file, args.batch_size, args.workers, out))
    res["paired"] = subprocess_row("paired", jobs_file, args.batch_size, 0, out, args.rounds)
    ref = _materials(res["rows"][0]["results"])
    for r in res["rows"] + [res["paired"]]:
        r["diff"] = max_rel_diff(r["results"], ref)
    sweep_file = out / "jobs" / "sweep.jsonl"
    sweep_file.write_text("".join(jobs_file.read_text().splitlines(keepends=True)[: res["sweep_jobs"]]))
    for b in (int(x) for x in args.sweep.split(",")):
        entry = {"batch_size": b, "map": subprocess_row("stacked-map", sweep_file, b, 0, out)["fits_per_s"]}
        if not args.quick:
            entry["vmap"] = subprocess_row("stacked-vmap", sweep_file, b, 0, out)["fits_per_s"]
        res["sweep"].append(entry)
    res["load_before"] = load_before
    res["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    res["machine"] = machine()
    res["command"] = "python experiments/bench_fit_many.py" + (" " + " ".join(argv or sys.argv[1:])).rstrip()
    res["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    (out / "results.json").write_text(json.dumps(res, indent=2))
    if not args.no_doc:
        write_doc(res, DOC)
        print(f"bench_fit_many: wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
