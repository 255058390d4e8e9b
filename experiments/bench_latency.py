"""Fresh-process wall times of phongfit's entry points, against the floor of starting JAX.

Every measurement is one new process, timed by this script from its launch to its
exit (`time.clock_gettime(CLOCK_MONOTONIC)`, the clock `time.perf_counter` reads on
Linux, so a child's own stamps share it):

- `floor`: `python -c "import jax, jax.numpy as jnp; jnp.zeros(1).block_until_ready()"`,
  the least a JAX program can cost;
- `import`: `python -c "import phongfit"`;
- `readme`: the code block of README.md's "Ten lines of Python" (`README_BLOCK`
  below, copied from README.md) minus its file-writing line (`pf.save_image`): import,
  render a target with a changed material, fit it, print, render once more (flat,
  specular), transform, rasterize. A stamp is taken after every statement (the
  statements run unchanged, as one module), which gives the per-statement times;
- `render`: `phongfit render scene.json --out img.exr` (the venv's `phongfit` script);
- `fit`: `phongfit fit scene.json --target target.exr --out result.json`, the target
  rendered once, untimed, from the same scene with the README's changed material.

`scene.json` is README.md's scene file (the default scene: the blob, 256x256).
`readme`, `render` and `fit` run with a *cold* cache (`PHONGFIT_CACHE_DIR` a new,
empty folder for every run) and a *warm* one (one folder per checkout and workload,
filled by one untimed run before timing). The script reports whether anything
was written there: a checkout without a persistent cache leaves the folder empty,
and then cold and warm are the same measurement. `JAX_COMPILATION_CACHE_DIR` and
any other `JAX_*CACHE*` variable are removed from the children's environment.

Several checkouts can be timed in one run: give `--repo DIR` (and `--python PATH`,
default `DIR/.venv/bin/python`) once per checkout. The children get
`PYTHONPATH=DIR`, and the script checks that `import phongfit` resolves into DIR.
`--env K=V[,K=V]` (once per `--repo`, `-` for none) sets variables for one side's
processes: the same checkout twice, `--repo . --repo . --env - --env
PHONGFIT_COMPILE_THREAD=0 --label thread --label no-thread`, times an option.
Runs are interleaved: repetition, then workload, then checkout (A, B, A, B, ...),
so that the machine's load falls on every checkout alike; before each timed run the
script waits (at most `--idle-wait` s) until other processes use less than
`--idle-below` of the cores, and it reports the share of the cores other processes
used during each run ("others' load", from /proc/stat minus the run's own CPU
time). Reported: the median and
the minimum of `--runs` (>= 5) runs, and the median divided by the median of the
same checkout's floor in the same run; also the median CPU time (user + system,
`os.wait4`), which the load of other processes inflates less than the wall time.

`--compiles` also runs the README block once more per checkout and cache state with
JAX's monitoring listeners on (`jax.monitoring.register_event_duration_secs_listener`;
they are registered before the block, so `import jax` moves out of its first
statement): per statement, the number of programs traced
(`/jax/core/compile/jaxpr_trace_duration` events), lowered to MLIR
(`.../jaxpr_to_mlir_module_duration`) and compiled by XLA
(`.../backend_compile_duration`; a persistent-cache hit is counted there too, and
apart in `/jax/compilation_cache/cache_hits`), their summed durations, and the
names of the compiled programs. Eager operations outside `jit` (`jnp.asarray`,
`astype`, ...) compile a small program each the first time: they are counted too.

    python experiments/bench_latency.py                            # this checkout and its .venv
    python experiments/bench_latency.py --compiles --runs 7
    python experiments/bench_latency.py --repo /work/wt/baseline --repo .   # before / after

Writes experiments/out/bench_latency/results.json and table.md, and prints the table.
"""

import argparse
import ast
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from _machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "out" / "bench_latency"

FLOOR = "import jax, jax.numpy as jnp; jnp.zeros(1).block_until_ready()"

# README.md, "Ten lines of Python" (as of dfefe1c); the file-writing line is dropped
# by `readme_statements`.
README_BLOCK = '''\
import phongfit as pf

scene = pf.default_scene()                     # the blob, one bluish point light
target = pf.render(scene.replace(material={"rho_d": 0.7, "rho_s": 0.4, "shininess": 40}))
result = pf.fit(scene, target)                 # starts from the scene's material
print(result.material, result.rmse, result.fit_seconds)

img = pf.render(scene, shading="flat", components=("specular",))  # (H, W, 4), top row first
pf.save_image("flat_specular.exr", img)        # R, G, B linear float32 + A coverage
geom = pf.transform(pf.to_jax(scene))          # world and clip positions: the stages are public
frags = pf.rasterize(geom.pos_clip, scene.mesh.faces, (256, 256))  # triangle id, barycentrics, depth
'''
FILE_WRITING = ("pf.save_image(",)

# README.md's scene file (= phongfit's default scene).
SCENE = {
    "mesh": {"builtin": "blob", "subdivisions": 4, "seed": 0},
    "model": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0],
               "fov_y": 40.0, "near": 0.1, "far": 100.0, "width": 256, "height": 256},
    "lights": [{"type": "point", "position": [2, 2, 3],
                "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9], "L_s": [0.6, 0.6, 0.9],
                "attenuation": [1, 0, 0]}],
    "material": {"rho_a": 1.0, "rho_d": 1.0, "rho_s": 1.0, "shininess": 10.0},
    "shading": "phong",
    "components": ["ambient", "diffuse", "specular"],
    "background": [0, 0, 0],
}
TARGET_MATERIAL = {"rho_d": 0.7, "rho_s": 0.4, "shininess": 40}  # the README's

MARK = "BENCH_LATENCY_JSON "
EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_read",
}


def now() -> float:
    return time.clock_gettime(time.CLOCK_MONOTONIC)


# -- the README block as a script with stamps ----------------------------------------


def readme_statements(block: str = README_BLOCK):
    """(label, source) of every top-level statement of the block, minus file writing."""
    tree = ast.parse(block)
    lines = block.splitlines()
    out = []
    for node in tree.body:
        src = "\n".join(lines[node.lineno - 1 : node.end_lineno])
        code = ast.get_source_segment(block, node)
        if any(f in code for f in FILE_WRITING):
            continue
        out.append((code.split("\n")[0][:70], src))
    return out


def readme_script(compiles: bool) -> str:
    """The README block, statement by statement, each followed by a stamp; the
    stamps (and with `compiles` the JAX compile events) go to stderr as JSON."""
    head = [
        "import time as _bl_time, json as _bl_json, sys as _bl_sys",
        "_bl_stamps = [('start', _bl_time.clock_gettime(_bl_time.CLOCK_MONOTONIC))]",
    ]
    if compiles:
        head += [
            "_bl_events = []",
            "import jax.monitoring as _bl_mon",
            "_bl_mon.register_event_duration_secs_listener(",
            "    lambda ev, d, **kw: _bl_events.append((len(_bl_stamps), ev, float(d), str(kw.get('fun_name', '')))))",
            "_bl_mon.register_event_listener(",
            "    lambda ev, **kw: _bl_events.append((len(_bl_stamps), ev, 0.0, '')))",
            "_bl_stamps.append(('import jax.monitoring (not in the README)', _bl_time.clock_gettime(_bl_time.CLOCK_MONOTONIC)))",
        ]
    body = []
    for label, src in readme_statements():
        body += [src, f"_bl_stamps.append(({label!r}, _bl_time.clock_gettime(_bl_time.CLOCK_MONOTONIC)))"]
    tail = [
        "_bl_out = {'stamps': _bl_stamps}",
        "_bl_out['result'] = {k: getattr(result, k, None) for k in "
        "('fit_seconds', 'compile_seconds', 'raster_seconds', 'iterations', 'converged')}",
        "_bl_out['result']['material'] = {k: float(__import__('numpy').mean(v)) for k, v in "
        "(result.material.items() if isinstance(result.material, dict) else [])}",
        "_bl_out['phongfit'] = pf.__file__",
    ]
    if compiles:
        tail.append("_bl_out['events'] = _bl_events")
    tail.append(f"_bl_sys.stderr.write({MARK!r} + _bl_json.dumps(_bl_out, default=str) + '\\n')")
    return "\n".join(head + body + tail) + "\n"


# -- the machine's load ---------------------------------------------------------------


def cpu_ticks():
    """(busy, total) CPU seconds of the whole machine so far (/proc/stat, all cores)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return None
    hz = os.sysconf("SC_CLK_TCK")
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return (sum(v[:8]) - idle) / hz, sum(v[:8]) / hz


def wait_for_idle(below: float, max_wait: float, window: float = 2.0) -> float:
    """Wait until the machine was busy less than `below` of its cores over `window`
    seconds (other users' processes), at most `max_wait` seconds; returns the wait."""
    t0 = now()
    while max_wait > 0:
        a = cpu_ticks()
        if a is None:
            break
        time.sleep(window)
        b = cpu_ticks()
        if b[1] > a[1] and (b[0] - a[0]) / (b[1] - a[1]) < below:
            break
        if now() - t0 > max_wait:
            break
    return now() - t0


def others_cpu(before, after, own_cpu_s: float, wall_s: float) -> dict:
    """CPU seconds other processes used during a run (the machine's busy time minus
    the run's own), and as a fraction of the cores' time."""
    if before is None or after is None:
        return {}
    other = max(0.0, (after[0] - before[0]) - own_cpu_s)
    return {"others_cpu_s": other, "others_frac": other / max(wall_s * (os.cpu_count() or 1), 1e-9)}


# -- running one process ------------------------------------------------------------


def child_env(repo: Path, cache_dir: str | None, extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not (k.startswith("JAX_") and "CACHE" in k) and k != "PHONGFIT_CACHE_DIR"}
    env["PYTHONPATH"] = str(repo)
    env.update(extra or {})
    if cache_dir is not None:
        env["PHONGFIT_CACHE_DIR"] = cache_dir
    return env


def run_process(cmd, env, cwd, timeout: float) -> dict:
    """One fresh process: wall time from launch to exit, CPU time, peak RSS."""
    with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
        load0 = cpu_ticks()
        t0 = now()
        p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=so, stderr=se, stdin=subprocess.DEVNULL)
        timer = threading.Timer(timeout, p.kill)
        timer.start()
        try:
            _, status, ru = os.wait4(p.pid, 0)
        finally:
            timer.cancel()
        t1 = now()
        load1 = cpu_ticks()
        p.returncode = os.waitstatus_to_exitcode(status)
        so.seek(0)
        se.seek(0)
        stdout, stderr = so.read().decode(errors="replace"), se.read().decode(errors="replace")
    out = {"wall_s": t1 - t0, "t_launch": t0, "cpu_s": ru.ru_utime + ru.ru_stime,
           "peak_rss_mb": ru.ru_maxrss / 1024, "rc": p.returncode}
    out.update(others_cpu(load0, load1, out["cpu_s"], out["wall_s"]))
    for line in stderr.splitlines():
        if line.startswith(MARK):
            out["child"] = json.loads(line[len(MARK):])
    if p.returncode != 0:
        out["error"] = (stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1][:500]
    out["stdout_tail"] = stdout.strip()[-300:]
    return out


def files_in(folder) -> int:
    return sum(len(f) for _, _, f in os.walk(folder)) if folder and os.path.isdir(folder) else 0


class Checkout:
    def __init__(self, repo: str, python: str | None, label: str | None, env: dict | None = None):
        self.repo = Path(repo).resolve()
        self.env = dict(env or {})  # variables set for this side's processes (`--env`)
        venv = self.repo / ".venv" / "bin" / "python"
        # Not resolved: a venv's python is a link to the base interpreter, and only
        # the link's path makes it use the venv.
        self.python = os.path.abspath(python) if python else str(venv if venv.exists() else sys.executable)
        script = Path(self.python).parent / "phongfit"
        # The console script the user runs; `python -m phongfit` where there is none.
        self.cli = [str(script)] if script.exists() else [self.python, "-m", "phongfit"]
        self.commit = _git(self.repo, "rev-parse", "--short", "HEAD")
        dirty = _git(self.repo, "status", "--porcelain", "--untracked-files=no")
        self.label = label or f"{self.repo.name}@{self.commit}{'+dirty' if dirty else ''}"

    def describe(self, work: Path) -> dict:
        code = ("import json, sys, jax, phongfit; print(json.dumps({'phongfit': phongfit.__file__, "
                "'version': getattr(phongfit, '__version__', None), 'jax': jax.__version__, "
                "'python': sys.version.split()[0], 'executable': sys.executable}))")
        r = run_process([self.python, "-c", code], child_env(self.repo, None), work, 300)
        if r["rc"] != 0:
            raise SystemExit(f"{self.label}: {self.python} cannot import phongfit: {r.get('error')}")
        info = json.loads(r["stdout_tail"].splitlines()[-1])
        if not Path(info["phongfit"]).resolve().is_relative_to(self.repo):
            raise SystemExit(f"{self.label}: import phongfit gives {info['phongfit']}, not a file under {self.repo}")
        return {"label": self.label, "repo": str(self.repo), "commit": self.commit, "python_path": self.python,
                "cli": self.cli, "env": self.env, **info}


def _git(repo, *args) -> str:
    try:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


# -- workloads --------------------------------------------------------------------------


def commands(c: Checkout, work: Path, files: dict) -> dict:
    """workload -> (argv, uses the cache)."""
    return {
        "floor": ([c.python, "-c", FLOOR], False),
        "import": ([c.python, "-c", "import phongfit"], False),
        "readme": ([c.python, str(files["readme"])], True),
        "render": ([*c.cli, "render", str(files["scene"]), "--out", str(work / "img.exr")], True),
        "fit": ([*c.cli, "fit", str(files["scene"]), "--target", str(files["target"]),
                 "--out", str(work / "result.json")], True),
    }


def summarize(runs):
    walls = [r["wall_s"] for r in runs if r["rc"] == 0]
    if not walls:
        return {"median_s": None, "min_s": None, "n": 0}
    return {"median_s": float(np.median(walls)), "min_s": float(np.min(walls)),
            "max_s": float(np.max(walls)), "n": len(walls),
            "cpu_median_s": float(np.median([r["cpu_s"] for r in runs if r["rc"] == 0])),
            "peak_rss_mb": float(np.max([r["peak_rss_mb"] for r in runs if r["rc"] == 0])),
            "others_frac_median": float(np.median([r.get("others_frac", np.nan) for r in runs if r["rc"] == 0]))}


def stage_table(runs):
    """Median seconds per README statement (from the child's stamps)."""
    per = {}
    for r in runs:
        st = r.get("child", {}).get("stamps")
        if not st:
            continue
        prev = r["t_launch"]
        for label, t in st:
            per.setdefault(label, []).append(t - prev)
            prev = t
        per.setdefault("(exit: interpreter shutdown)", []).append(r["t_launch"] + r["wall_s"] - prev)
    return {k: float(np.median(v)) for k, v in per.items()}


def compile_summary(run):
    """Per README statement: programs traced / lowered / compiled, summed seconds, names."""
    child = run.get("child", {})
    labels = [s[0] for s in child.get("stamps", [])]
    out = []
    for i, label in enumerate(labels[1:], start=1):
        evs = [e for e in child.get("events", []) if e[0] == i]
        row = {"statement": label}
        for ev, name in EVENTS.items():
            xs = [e for e in evs if e[1] == ev]
            row[f"{name}_n"] = len(xs)
            row[f"{name}_s"] = float(sum(e[2] for e in xs))
        row["cache_hits"] = sum(1 for e in evs if e[1] == "/jax/compilation_cache/cache_hits")
        row["cache_misses"] = sum(1 for e in evs if e[1] == "/jax/compilation_cache/cache_misses")
        row["compiled"] = [f"{e[3]} {e[2]:.3f}s" for e in evs if e[1] == "/jax/core/compile/backend_compile_duration"]
        out.append(row)
    return out


# -- the report -------------------------------------------------------------------------


def fmt(x, spec=".2f"):
    return "–" if x is None else format(x, spec)


def markdown(res) -> str:
    labels = [c["label"] for c in res["checkouts"]]
    head = "| workload | cache | " + " | ".join(
        f"{lab} median s | min s | / floor | CPU s | others' load" for lab in labels) + (" | " + " / ".join(labels[1:]) + " vs " + labels[0] if len(labels) > 1 else "") + " |"
    ncol = 2 + 5 * len(labels) + (1 if len(labels) > 1 else 0)
    lines = [head, "|" + "---|" * ncol]
    for key in res["order"]:
        wl, cache = key.split("/") if "/" in key else (key, "–")
        cells = []
        meds = []
        for lab in labels:
            s = res["summary"][lab].get(key, {})
            floor = res["summary"][lab].get("floor", {}).get("median_s")
            med = s.get("median_s")
            meds.append(med)
            cells += [fmt(med), fmt(s.get("min_s")), fmt(med / floor if med and floor else None) + "x",
                      fmt(s.get("cpu_median_s")), fmt(s.get("others_frac_median"), ".0%")]
        if len(labels) > 1:
            cells.append(", ".join(fmt(m / meds[0] if m and meds[0] else None) + "x" for m in meds[1:]))
        lines.append(f"| {wl} | {cache} | " + " | ".join(cells) + " |")
    lines.append("")
    for lab in labels:
        note = res["cache_note"].get(lab)
        if note:
            lines.append(f"- {lab}: {note}")
    for lab in labels:
        st = res["stages"].get(lab, {}).get("readme/cold")
        if st:
            lines += ["", f"README block, cold, {lab}: median seconds per statement (from launch)", "",
                      "| statement | s |", "|---|---|"]
            lines += [f"| `{k}` | {v:.3f} |" for k, v in st.items()]
    for lab in labels:
        for cache in ("cold", "warm"):
            rows = res.get("compiles", {}).get(lab, {}).get(cache)
            if not rows:
                continue
            lines += ["", f"Programs, README block, {cache} cache, {lab} (jax.monitoring events)", "",
                      "| statement | traced | trace s | lowered | lower s | XLA compiles | compile s | cache hits |",
                      "|---|---|---|---|---|---|---|---|"]
            tot = {k: 0 for k in ("trace_n", "trace_s", "lower_n", "lower_s", "compile_n", "compile_s", "cache_hits")}
            for r in rows:
                lines.append(f"| `{r['statement']}` | {r['trace_n']} | {r['trace_s']:.2f} | {r['lower_n']} | "
                             f"{r['lower_s']:.2f} | {r['compile_n']} | {r['compile_s']:.2f} | {r['cache_hits']} |")
                for k in tot:
                    tot[k] += r[k]
            lines.append(f"| total | {tot['trace_n']} | {tot['trace_s']:.2f} | {tot['lower_n']} | {tot['lower_s']:.2f} | "
                         f"{tot['compile_n']} | {tot['compile_s']:.2f} | {tot['cache_hits']} |")
            lines.append("")
            for r in rows:
                if r["compiled"]:
                    names = {}
                    for c in r["compiled"]:
                        name, sec = c.rsplit(" ", 1)
                        n, t = names.get(name, (0, 0.0))
                        names[name] = (n + 1, t + float(sec.rstrip("s")))
                    top = sorted(names.items(), key=lambda kv: -kv[1][1])
                    lines.append(f"- `{r['statement'][:40]}`: " + ", ".join(
                        f"{name} x{n} {t:.2f} s" for name, (n, t) in top))
    lines += ["", f"{res['runs']} runs each, interleaved; load average before / after: "
              f"{res['load_before']} / {res['load_after']}; {res['machine']['cpu']}, {res['machine']['cores']} cores; "
              f"`{res['command']}` ({res['date']})"]
    return "\n".join(lines) + "\n"


def machine():
    cpu = cpu_model()
    env = {k: os.environ.get(k) for k in ("XLA_FLAGS", "PYTHONDONTWRITEBYTECODE", "JAX_ENABLE_X64", "OMP_NUM_THREADS")}
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "env": env}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", action="append", metavar="DIR", help="a checkout to time (repeat for several; default: this one)")
    ap.add_argument("--python", action="append", metavar="PATH",
                    help="its interpreter (repeat, in the order of --repo; default: DIR/.venv/bin/python)")
    ap.add_argument("--label", action="append", help="its name in the table (repeat; default: folder@commit)")
    ap.add_argument("--env", action="append", metavar="K=V[,K=V]",
                    help="variables for its processes (repeat, in the order of --repo; '-' for none), e.g. the same "
                         "checkout twice: --repo . --repo . --env - --env PHONGFIT_COMPILE_THREAD=0 --label a --label b")
    ap.add_argument("--runs", type=int, default=5, help="timed runs per workload and checkout (>= 5 to report)")
    ap.add_argument("--only", default="floor,import,readme,render,fit", help="comma-separated workloads")
    ap.add_argument("--caches", default="cold,warm", help="cache states for readme, render, fit")
    ap.add_argument("--compiles", action="store_true", help="also count the README block's programs (one run per checkout and cache state)")
    ap.add_argument("--timeout", type=float, default=600, help="seconds per process")
    ap.add_argument("--idle-below", type=float, default=0.25,
                    help="before each run, wait until other processes use less than this fraction of the cores")
    ap.add_argument("--idle-wait", type=float, default=60,
                    help="... for at most this many seconds per run (0: do not wait)")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)

    repos = a.repo or [str(ROOT)]
    pythons = a.python or []
    if len(pythons) > len(repos):
        ap.error("more --python than --repo")
    pythons += [None] * (len(repos) - len(pythons))
    labels = (a.label or []) + [None] * (len(repos) - len(a.label or []))
    envs = a.env or []
    if len(envs) > len(repos):
        ap.error("more --env than --repo")
    envs += ["-"] * (len(repos) - len(envs))
    try:
        envs = [{} if e.strip() in ("-", "") else dict(kv.split("=", 1) for kv in e.split(",")) for e in envs]
    except ValueError:
        ap.error("--env: expected K=V[,K=V] or -")
    checkouts = [Checkout(r, p, lab, e) for r, p, lab, e in zip(repos, pythons, labels, envs)]
    if len({c.label for c in checkouts}) < len(checkouts):
        ap.error("two checkouts with the same label: pass --label")
    if a.runs < 5:
        print(f"warning: --runs {a.runs} < 5: a smoke test, not a measurement", file=sys.stderr)
    workloads = a.only.split(",")
    caches = a.caches.split(",")

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    base = Path(tempfile.mkdtemp(prefix="bench_latency_"))
    work = base / "work"
    work.mkdir()
    files = {"scene": out / "scene.json", "target_scene": out / "target_scene.json", "target": out / "target.exr",
             "readme": out / "readme_example.py", "readme_compiles": out / "readme_example_compiles.py"}
    files["scene"].write_text(json.dumps(SCENE, indent=1))
    files["target_scene"].write_text(json.dumps({**SCENE, "material": {**SCENE["material"], **TARGET_MATERIAL}}, indent=1))
    files["readme"].write_text(readme_script(False))
    files["readme_compiles"].write_text(readme_script(True))

    res = {
        "command": "python experiments/bench_latency.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": machine(),
        "runs": a.runs,
        "readme_block": README_BLOCK,
        "readme_statements": [s for _, s in readme_statements()],
        "load_before": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "checkouts": [c.describe(work) for c in checkouts],
    }
    for c in checkouts:
        readme = c.repo / "README.md"
        if readme.exists() and README_BLOCK.strip() not in readme.read_text():
            print(f"note: {c.label}'s README.md no longer holds README_BLOCK verbatim; timing the copy in this script",
                  file=sys.stderr)
    # The target image, once (untimed), by the first checkout's CLI.
    r = run_process([*checkouts[0].cli, "render", str(files["target_scene"]), "--out", str(files["target"])],
                    child_env(checkouts[0].repo, None), work, a.timeout)
    if r["rc"] != 0:
        raise SystemExit(f"could not render the target: {r.get('error')}")

    keys = []
    for wl in workloads:
        cached = wl in ("readme", "render", "fit")
        keys += [f"{wl}/{cs}" for cs in caches] if cached else [wl]
    res["order"] = keys
    raw = {c.label: {k: [] for k in keys} for c in checkouts}
    warm_dirs = {(c.label, k): str(base / f"warm_{i}_{k.replace('/', '_')}") for i, c in enumerate(checkouts) for k in keys}
    cmds = {c.label: commands(c, work, files) for c in checkouts}

    def one(c, key, timed=True):
        wl, _, cs = key.partition("/")
        argv_, uses_cache = cmds[c.label][wl]
        if cs == "cold":
            cache = tempfile.mkdtemp(prefix="cold_", dir=base)
        elif cs == "warm":
            cache = warm_dirs[(c.label, key)]
            os.makedirs(cache, exist_ok=True)
        else:
            cache = None
        before = files_in(cache)
        waited = wait_for_idle(a.idle_below, a.idle_wait) if timed else 0.0
        r = run_process(argv_, child_env(c.repo, cache, c.env), work, a.timeout)
        r["waited_for_idle_s"] = waited
        r["cache_files_before"], r["cache_files_after"] = before, files_in(cache)
        if cs == "cold":
            shutil.rmtree(cache, ignore_errors=True)
        if r["rc"] != 0:
            print(f"{c.label} {key}: exit {r['rc']}: {r.get('error')}", file=sys.stderr)
        return r

    # Untimed: one floor per checkout (the file cache), and the warm caches filled.
    for c in checkouts:
        one(c, "floor", timed=False)
    res["priming"] = {c.label: {} for c in checkouts}
    for c in checkouts:
        for key in keys:
            if key.endswith("/warm"):
                res["priming"][c.label][key] = one(c, key, timed=False)
    t_start = now()
    for i in range(a.runs):
        for key in keys:
            for c in checkouts:
                r = one(c, key)
                raw[c.label][key].append(r)
                print(f"run {i + 1}/{a.runs} {key:12s} {c.label}: {r['wall_s']:.2f} s, CPU {r['cpu_s']:.2f} s, "
                      f"others {r.get('others_frac', float('nan')):.0%} (waited {r['waited_for_idle_s']:.0f} s)"
                      + (f" (exit {r['rc']})" if r["rc"] else ""), file=sys.stderr, flush=True)
    res["timed_s"] = now() - t_start
    if a.compiles:
        res["compiles"] = {c.label: {} for c in checkouts}
        res["compiles_raw"] = {c.label: {} for c in checkouts}
        for c in checkouts:
            for cs in caches:
                cache = tempfile.mkdtemp(prefix="compiles_", dir=base) if cs == "cold" else warm_dirs[(c.label, f"readme/{cs}")]
                os.makedirs(cache, exist_ok=True)
                r = run_process([c.python, str(files["readme_compiles"])], child_env(c.repo, cache, c.env), work, a.timeout)
                res["compiles_raw"][c.label][cs] = r
                res["compiles"][c.label][cs] = compile_summary(r) if r["rc"] == 0 else [{"statement": "error", "error": r.get("error")}]
    res["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    res["raw"] = raw
    res["summary"] = {lab: {k: summarize(v) for k, v in d.items()} for lab, d in raw.items()}
    res["stages"] = {lab: {k: stage_table(v) for k, v in d.items() if k.startswith("readme")} for lab, d in raw.items()}
    res["cache_note"] = {}
    for c in checkouts:
        warm = [r for k, v in raw[c.label].items() if k.endswith("/warm") for r in v]
        cold = [r for k, v in raw[c.label].items() if k.endswith("/cold") for r in v]
        if warm or cold:
            nw = max([r["cache_files_before"] for r in warm] or [0])
            nc = max([r["cache_files_after"] for r in cold] or [0])
            res["cache_note"][c.label] = (
                "PHONGFIT_CACHE_DIR stayed empty (no persistent cache): cold and warm are the same measurement"
                if nw == 0 and nc == 0 else
                f"PHONGFIT_CACHE_DIR in use: a cold run leaves up to {nc} files, the warm runs found {nw}")
    failed = [(lab, k) for lab, d in raw.items() for k, v in d.items() if any(r["rc"] != 0 for r in v)]
    res["failed"] = failed
    (out / "results.json").write_text(json.dumps(res, indent=1, default=str))
    md = markdown(res)
    (out / "table.md").write_text(md)
    print(md)
    print(f"wrote {out / 'results.json'} and {out / 'table.md'}", file=sys.stderr)
    shutil.rmtree(base, ignore_errors=True)
    if failed:
        print("failed: " + ", ".join(f"{lab} {k}" for lab, k in failed), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
