"""Frame times of phongfit's renderer against Mesa's llvmpipe, in paired rounds.

The scene: a unit icosphere (subdivisions 3, 5, 6: 1280, 20480, 81920
triangles), Phong shading, the default scene's one point light and material, a
512x512 image, written as a scene file (experiments/out/bench_render/
scene_SUBDIV_SIZE.json) and read back with `pf.load_scene`, as a user does. Every
frame moves the eye by 0.01 rad about the target (around the up axis), so no frame
can reuse the previous one's result; the moved scenes are made before timing by
`scene.replace(camera={"eye": [...]})` on the loaded scene (numpy leaves, the mesh
object kept).

**Paired, interleaved rounds.** Each renderer runs in its own process, started
once and kept warm (its scenes loaded, its programs compiled, its warm-up frames
done): phongfit (this checkout), llvmpipe, and with `--baseline DIR` the phongfit
of another checkout. The driver then runs `--rounds` rounds (at least 5); in a
round each process in turn (phongfit, llvmpipe, baseline: A B A B ...) renders
`--frames` frames while the others wait idle on a pipe, and reports their median.
The result per size is the median over the rounds of the per-round ratio
phongfit / llvmpipe, with its min-max and interquartile range: a round's two sides
ran seconds apart, so a noisy minute moves both, and one noisy round moves one
ratio of several. The share of the cores other processes used during each round
is recorded ("others' load", from /proc/stat).

What one frame is:

- phongfit, `pf.render`: `np.asarray(pf.render(scene))` on the moved numpy
  scene: conversion of the scene's small leaves, the visibility pass, the
  compiled shading and image, and the read-back into numpy (which waits for the
  result). This is the call a user makes.
- llvmpipe: `phongfit.gl.GLRenderer().render(scene)` on the same moved scenes
  (the project's GLSL shaders through moderngl on Mesa's llvmpipe, EGL, float32
  framebuffer): uniforms, clear, one draw, the float32 read-back and the flip to
  top row first. Context, programs, buffers and framebuffer are made before the
  rounds.

**Compile time apart.** Each phongfit process starts with an empty
`PHONGFIT_CACHE_DIR` (a new folder, removed after; `--cache-dir` names another):
its first frame of each size (tracing, compiling, first dispatch) minus the
median warm frame is reported as "compile s", and never enters a round. A frame's
programs compile in tiers (`phongfit._cache._Tiered`): quick code for the first
calls, XLA's tuned code asked for at the `TUNE_AT_CALL`-th (8) and compiled on
phongfit's "tune" thread. After the warm-up frames the worker waits for it (`_cache.settle()`; the
seconds waited are reported as "tuning wait s") and renders two more frames, so
every round times the tuned code.

**Stages.** After the rounds, the phongfit process times its frame's stages, each
as a program of its own on the same frames (so their sum exceeds the fused
frame, which XLA runs as one program after the visibility pass): visibility
(`prepare`, waiting for the visible triangle of every pixel), gather /
interpolation (`frame.points()`: barycentrics, the interpolated world position
and normal), shading (`shade_points`), compose (over the background, alpha,
flip to top row first: `_render.compose`) and copy to host (`np.asarray` of the
finished image). Each in ms and in ns per pixel, next to a floor: the bytes a
stage must touch per pixel over the memory bandwidth, and its arithmetic per
pixel over the FLOP rate, both measured in the same process (numpy copy and a
jitted `x * a + b` over 64 MiB: bandwidth; a jitted float32 Horner polynomial
over 1 Mi elements, in cache: the element-wise FLOP rate XLA reaches). The
bytes and operation counts per stage are the model in `STAGE_MODEL` (per
pixel, per covered pixel, per candidate fragment), written down there.

    python experiments/bench_render.py                 # full run, writes docs/performance.md
    python experiments/bench_render.py --quick         # smoke test: 2 tiny sizes, 5 short rounds, no docs
    python experiments/bench_render.py --baseline /work/main --no-docs
"""

import argparse
import importlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import cpu_model
from _machine import versions as _versions

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "out" / "bench_render"
DOC = ROOT / "docs" / "performance.md"
FIG = ROOT / "docs" / "figures" / "perf_frame_time.png"
TRIANGLES = {k: 20 * 4**k for k in range(9)}
STAGES = ("visibility", "gather", "shading", "compose", "copy")
KEEP = "<!-- written by hand below this line: bench_render.py keeps it -->"

#: What a stage must touch and compute, the floor's model: bytes and float
#: operations per pixel (`px`), per covered pixel (`cov`) and per candidate
#: fragment (`cand`, a bounding-box pixel the visibility pass tests), for float32
#: images. visibility: a 64-bit depth key per pixel written, read and turned into
#: a 4-byte id; per candidate three edge functions and the depth plane (4 x 2
#: multiply-adds) and the key's read-modify-write (16 B). gather: per pixel the id
#: read (4 B) and per covered pixel the 27 vertex values of its triangle (clip x,
#: y, w; world position; normal: 108 B) gathered and the position and normal
#: written (24 B); about 60 operations (barycentrics 25, interpolation 27, the
#: normalisation 8). shading: per covered pixel position and normal read (24 B),
#: RGBA written (16 B); about 100 operations (light and eye directions, two
#: normalisations, n.l, the reflection, r.e, log1p and exp of the lobe, three
#: channels). compose: RGBA and coverage read, the flipped image written (33 B).
#: copy: nothing: on the CPU `np.asarray` of a JAX array shares its buffer (the
#: stage measures the wait and the hand-over).
STAGE_MODEL = {
    "visibility": {"bytes": {"px": 20, "cand": 16}, "flops": {"cand": 16}},
    "gather": {"bytes": {"px": 4, "cov": 132}, "flops": {"cov": 60}},
    "shading": {"bytes": {"cov": 40}, "flops": {"cov": 100}},
    "compose": {"bytes": {"px": 33}, "flops": {}},
    "copy": {"bytes": {}, "flops": {}},
}


# -- the scene -----------------------------------------------------------------


def scene_dict(subdivisions: int, size: int) -> dict:
    """The benchmark's scene file: README.md's default scene (light, material, camera
    placement) with a unit icosphere and a `size` x `size` image, Phong shading."""
    return {
        "mesh": {"builtin": "icosphere", "subdivisions": subdivisions},
        "model": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
        "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0],
                   "fov_y": 40.0, "near": 0.1, "far": 100.0, "width": size, "height": size},
        "lights": [{"type": "point", "position": [2, 2, 3],
                    "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9], "L_s": [0.6, 0.6, 0.9],
                    "attenuation": [1, 0, 0]}],
        "material": {"rho_a": 1.0, "rho_d": 1.0, "rho_s": 1.0, "shininess": 10.0},
        "shading": "phong",
        "components": ["ambient", "diffuse", "specular"],
        "background": [0, 0, 0],
    }


def scene_file(subdivisions: int, size: int) -> Path:
    """Write the scene file (once) and return its path."""
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"scene_{subdivisions}_{size}.json"
    text = json.dumps(scene_dict(subdivisions, size), indent=1)
    if not path.exists() or path.read_text() != text:
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path


def eyes(scene, n: int, step: float = 0.01) -> np.ndarray:
    """The eye rotated about the target, around the up axis, by `step` rad per frame."""
    c, t = np.asarray(scene.camera.eye, float), np.asarray(scene.camera.target, float)
    u = np.asarray(scene.camera.up, float)
    u = u / np.linalg.norm(u)
    out = []
    for i in range(n):
        a = step * i
        v = c - t
        v = v * np.cos(a) + np.cross(u, v) * np.sin(a) + u * np.dot(u, v) * (1 - np.cos(a))
        out.append(t + v)
    return np.stack(out)


def moved_scenes(scene, n: int):
    """One scene per frame, the eye moved (made before timing)."""
    return [scene.replace(camera={"eye": e.tolist()}) for e in eyes(scene, n)]


# -- the workers (one warm process per renderer) ----------------------------------


class _Frames:
    """A size's moved scenes, handed out in order, so that no two frames of a
    process (warm-up, rounds, stages) see the same eye."""

    def __init__(self, scene, n):
        self.scenes = moved_scenes(scene, n)
        self.i = 0

    def take(self, n):
        out = [self.scenes[(self.i + j) % len(self.scenes)] for j in range(n)]
        self.i += n
        return out


def _timed(frame, scenes):
    times = []
    for s in scenes:
        t0 = time.perf_counter()
        frame(s)
        times.append(time.perf_counter() - t0)
    return times


def _phongfit_side(args):
    import jax

    import phongfit as pf

    def frame(s):
        return np.asarray(pf.render(s))

    info = {"phongfit": pf.__file__, "jax": jax.__version__, "x64": bool(jax.config.jax_enable_x64)}
    return frame, info


def _gl_side(args):
    from phongfit.gl import GLRenderer

    gl = GLRenderer()
    return gl.render, {"info": gl.info, "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "unset")}


def worker(args):
    """A warm renderer answering the driver on stdin/stdout, one JSON line each way."""
    import phongfit as pf

    frame, info = (_phongfit_side if args.worker == "phongfit" else _gl_side)(args)
    per_size = args.rounds * args.frames + args.warmup + 6 + (args.stage_frames + 1) * len(STAGES) + 2
    sizes, first = {}, {}
    for k in args.sizes:
        scene = pf.load_scene(scene_file(k, args.size))
        fr = sizes[k] = _Frames(scene, per_size)
        t0 = time.perf_counter()
        img = frame(fr.take(1)[0])
        first[k] = time.perf_counter() - t0
        warm = _timed(frame, fr.take(args.warmup))
        if args.worker == "phongfit":
            # A frame's programs compile in tiers (phongfit._cache._Tiered): the
            # tuned code asked for at the TUNE_AT_CALL-th call compiles on phongfit's "tune"
            # thread. Wait for it (its seconds reported apart), and swap it in.
            cache = importlib.import_module("phongfit._cache")
            settle, ask_at = getattr(cache, "settle", None), getattr(cache, "TUNE_AT_CALL", 0)
            _timed(frame, fr.take(max(0, ask_at - 1 - args.warmup)))  # (the call that asks for it)
            t0 = time.perf_counter()
            if settle is not None:
                settle()
            info.setdefault("tuning_wait_s", {})[k] = time.perf_counter() - t0
            _timed(frame, fr.take(2))
        info.setdefault("coverage", {})[k] = float(np.asarray(img)[..., 3].mean())
        info.setdefault("warmup_ms", {})[k] = [1e3 * t for t in warm]
        info.setdefault("dtype", str(np.asarray(img).dtype))
    print(json.dumps({"ready": True, "first_call_s": first, **info}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd.get("quit"):
            break
        k = cmd["size"]
        if cmd.get("stages"):
            out = stages(sizes[k], args.stage_frames)
        elif cmd.get("floor"):
            out = machine_floor()
        else:
            c0 = time.process_time()
            ms = [1e3 * t for t in _timed(frame, sizes[k].take(args.frames))]
            out = {"frame_ms": ms, "cpu_s": time.process_time() - c0}
        print(json.dumps(out), flush=True)


def stages(frames, n):
    """Each stage of phongfit's frame as a program of its own, median ms of `n` frames."""
    import jax

    import phongfit as pf
    from phongfit._prepare import FrameProgram, prepare
    from phongfit._render import compose
    from phongfit._shading import shade_points

    def points(frame):
        pts = frame.points().points
        return pts.p, pts.n

    def shading(frame, p, n):
        spec = frame.spec
        e = frame.camera.eye_direction(p)
        return shade_points(p, n, e, frame.light_groups, frame.material, spec.components, spec.specular_gate,
                            frame.dtype, 4)

    progs = {"gather": FrameProgram(points), "shading": FrameProgram(shading), "compose": FrameProgram(compose)}
    scenes = frames.take(n + 1)
    # Warm each program once (compiles: not timed).
    fr = prepare(scenes[0])
    p, nrm = progs["gather"](fr)
    rgba = progs["shading"](fr, p, nrm)
    jax.block_until_ready(progs["compose"](fr, rgba))
    times = {s: [] for s in STAGES}
    for s in scenes[1:]:
        t0 = time.perf_counter()
        fr = prepare(s)
        jax.block_until_ready(fr.vis)
        t1 = time.perf_counter()
        p, nrm = jax.block_until_ready(progs["gather"](fr))
        t2 = time.perf_counter()
        rgba = jax.block_until_ready(progs["shading"](fr, p, nrm))
        t3 = time.perf_counter()
        img = jax.block_until_ready(progs["compose"](fr, rgba))
        t4 = time.perf_counter()
        np.asarray(img)
        t5 = time.perf_counter()
        for name, dt in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            times[name].append(dt)
    s0 = scenes[0]
    c0 = pf.to_jax(s0)
    h, w = s0.camera.height, s0.camera.width
    from phongfit._raster import candidate_count

    # the pixels of the triangles' bands of rows, which the visibility pass tests
    cand = candidate_count(pf.transform(c0).pos_clip, c0.mesh.faces, (h, w))
    return {"stage_ms": {k: 1e3 * float(np.median(v)) for k, v in times.items()}, "pixels": h * w,
            "candidates": cand, "covered": int(np.asarray(img)[..., 3].sum())}


def machine_floor():
    """Memory bandwidth and element-wise FLOP rate, measured now (best of 7)."""
    import jax
    import jax.numpy as jnp

    def best(f, reps=7):
        f()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    n = 16 << 20  # 16 Mi float32 = 64 MiB
    a = np.ones(n, np.float32)
    b = np.empty_like(a)
    bw_np = 2 * a.nbytes / best(lambda: np.copyto(b, a))
    x = jnp.ones(n, jnp.float32)
    axpb = jax.jit(lambda x: x * 1.0001 + 0.5)
    bw_jax = 2 * a.nbytes / best(lambda: axpb(x).block_until_ready())
    m, terms = 1 << 20, 64
    y = jnp.linspace(0, 1, m, dtype=jnp.float32)

    def horner(y):
        acc = jnp.zeros_like(y)
        for i in range(terms):
            acc = acc * y + (1.0 + i * 1e-3)
        return acc

    hj = jax.jit(horner)
    flops = 2 * terms * m / best(lambda: hj(y).block_until_ready())
    return {"bandwidth_numpy_GBs": bw_np / 1e9, "bandwidth_jax_GBs": bw_jax / 1e9,
            "bandwidth_GBs": max(bw_np, bw_jax) / 1e9, "flops_elementwise_G": flops / 1e9}


# -- the driver -------------------------------------------------------------------


class Side:
    """One warm worker process."""

    def __init__(self, name, kind, args, python=None, pythonpath=None):
        self.name = name
        cmd = [python or sys.executable, __file__, "--worker", kind, "--sizes", *map(str, args.sizes),
               "--size", str(args.size), "--frames", str(args.frames), "--warmup", str(args.warmup),
               "--rounds", str(args.rounds), "--stage-frames", str(args.stage_frames)]
        env = dict(os.environ, PYTHONPATH=str(pythonpath or ROOT))
        self.cache = None
        if kind == "phongfit":
            if args.cache_dir is None:
                self.cache = tempfile.mkdtemp(prefix="bench_render_cache_")
            env["PHONGFIT_CACHE_DIR"] = self.cache or args.cache_dir
        self.p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=env)
        self.ready = self._read()

    def _read(self):
        line = self.p.stdout.readline()
        if not line:
            err = self.p.stderr.read().strip().splitlines()
            raise RuntimeError(f"{self.name}: worker failed: {err[-1] if err else self.p.wait()}")
        return json.loads(line)

    def ask(self, **cmd):
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        return self._read()

    def close(self):
        if self.p.poll() is None:
            try:
                self.p.stdin.write(json.dumps({"quit": True}) + "\n")
                self.p.stdin.close()
                self.p.wait(timeout=60)
            except (OSError, subprocess.TimeoutExpired):
                self.p.kill()
        if self.cache:
            shutil.rmtree(self.cache, ignore_errors=True)


def _spread(xs):
    xs = np.asarray(xs, float)
    q1, q3 = np.percentile(xs, [25, 75])
    return {"median": float(np.median(xs)), "min": float(xs.min()), "max": float(xs.max()),
            "q1": float(q1), "q3": float(q3), "values": xs.tolist()}


def floors(st, fl):
    """Each stage's floor from `STAGE_MODEL`, the measured bandwidth and FLOP rate."""
    px, cov, cand = st["pixels"], st["covered"], st["candidates"]
    counts = {"px": px, "cov": cov, "cand": cand}
    out = {}
    for name, model in STAGE_MODEL.items():
        nbytes = sum(v * counts[k] for k, v in model["bytes"].items())
        nflops = sum(v * counts[k] for k, v in model["flops"].items())
        t_mem = nbytes / (fl["bandwidth_GBs"] * 1e9)
        t_ops = nflops / (fl["flops_elementwise_G"] * 1e9)
        out[name] = {"bytes_per_px": nbytes / px, "flops_per_px": nflops / px, "floor_ms": 1e3 * max(t_mem, t_ops),
                     "bound": "none" if not (nbytes or nflops) else "memory" if t_mem >= t_ops else "arithmetic"}
    return out


def run(args):
    from bench_latency import cpu_ticks

    sides = [Side("phongfit", "phongfit", args)]
    if not args.no_gl:
        try:
            sides.append(Side("llvmpipe", "llvmpipe", args))
        except RuntimeError as err:
            print(f"llvmpipe: {err}", file=sys.stderr)
    if args.baseline:
        venv = Path(args.baseline) / ".venv" / "bin" / "python"
        python = args.baseline_python or (str(venv) if venv.exists() else sys.executable)
        sides.append(Side("baseline", "phongfit", args, python=python, pythonpath=args.baseline))
    res = {"sizes": []}
    try:
        for side in sides:
            res[side.name] = {k: v for k, v in side.ready.items() if k != "ready"}
        for k in args.sizes:
            row = {"subdivisions": k, "triangles": TRIANGLES[k], "rounds": []}
            for _ in range(args.rounds):
                rnd = {}
                for side in sides:  # A B A B ...: the same order every round
                    c0 = cpu_ticks()
                    rep = side.ask(size=k)
                    c1 = cpu_ticks()
                    rnd[side.name] = {"median_ms": float(np.median(rep["frame_ms"])), "frame_ms": rep["frame_ms"]}
                    if c0 and c1:  # the share of the cores others used while this side ran
                        other = max(0.0, (c1[0] - c0[0]) - rep["cpu_s"])
                        rnd[side.name]["others_frac"] = other / max(c1[1] - c0[1], 1e-9)
                row["rounds"].append(rnd)
            for side in sides:
                row[side.name] = _spread([rnd[side.name]["median_ms"] for rnd in row["rounds"]])
                first = side.ready["first_call_s"][str(k)]
                row[side.name]["compile_s"] = first - float(np.median(side.ready["warmup_ms"][str(k)] or [0])) / 1e3
                row[side.name]["tuning_wait_s"] = side.ready.get("tuning_wait_s", {}).get(str(k))
            if "llvmpipe" in row:
                for name in ("phongfit", "baseline"):
                    if name in row:
                        row[f"{name}/llvmpipe"] = _spread([rnd[name]["median_ms"] / rnd["llvmpipe"]["median_ms"]
                                                           for rnd in row["rounds"]])
            if "baseline" in row:
                row["phongfit/baseline"] = _spread([rnd["phongfit"]["median_ms"] / rnd["baseline"]["median_ms"]
                                                    for rnd in row["rounds"]])
            row["busy"] = [max(v.get("others_frac", 0) for v in rnd.values()) for rnd in row["rounds"]]
            row["stages"] = sides[0].ask(size=k, stages=True)
            res["sizes"].append(row)
            print(json.dumps({k: {n: round(v["median"], 3) for n, v in row.items() if isinstance(v, dict) and "median" in v}}),
                  file=sys.stderr)
        res["floor"] = sides[0].ask(size=args.sizes[0], floor=True)
        for row in res["sizes"]:
            row["floors"] = floors(row["stages"], res["floor"])
    finally:
        for side in sides:
            side.close()
    return res


def run_jaxrenderer(python, subdivisions, size, frames, timeout):
    """jaxrenderer in its own venv: write the mesh and the eyes, run the driver."""
    import phongfit as pf

    scene = pf.load_scene(scene_file(subdivisions, size))
    light, m = scene.lights[0], scene.material
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"jaxrenderer_mesh_{subdivisions}_{size}.npz"
    np.savez(
        path,
        positions=scene.mesh.positions,
        normals=scene.mesh.normals,
        faces=scene.mesh.faces,
        width=size,
        height=size,
        target=scene.camera.target,
        up=scene.camera.up,
        fov_y=scene.camera.fov_y,
        near=scene.camera.near,
        far=scene.camera.far,
        light=np.stack([light.position, light.L_a, light.L_d, light.L_s]),
        rho=np.array([float(np.mean(m.rho_a)), float(np.mean(m.rho_d)), float(np.mean(m.rho_s)), float(m.shininess)]),
        eyes=eyes(scene, frames + 1),
    )
    cmd = [python, str(ROOT / "experiments" / "jaxrenderer_driver.py"), str(path), "--frames", str(frames)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit {p.returncode}"}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["triangles"] = int(scene.mesh.faces.shape[0])
    out["size"] = size
    return out


# -- the report --------------------------------------------------------------------


def machine():
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "versions": _versions(("jax", "jaxlib", "numpy", "moderngl")),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS"),
        "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS"),
    }


def _fmt(x, spec):
    return "–" if x is None else format(x, spec)


def _ratio_cell(r):
    if not r:
        return "–"
    return f"{r['median']:.2f} ({r['min']:.2f}-{r['max']:.2f}; IQR {r['q1']:.2f}-{r['q3']:.2f})"


def table(res) -> str:
    """The Markdown tables of a run (also printed)."""
    base = any("baseline" in r for r in res["sizes"])
    head = ["subdiv", "triangles", "pf.render ms", "llvmpipe ms", "pf.render / llvmpipe: median (min-max; IQR)",
            "compile s", "tuning wait s"]
    if base:
        head += ["baseline ms", "baseline / llvmpipe", "pf.render / baseline", "baseline compile s"]
    head += ["others' load (busiest round)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["sizes"]:
        pf_, gl, b = r.get("phongfit", {}), r.get("llvmpipe", {}), r.get("baseline", {})
        cells = [r["subdivisions"], r["triangles"], _fmt(pf_.get("median"), ".1f"), _fmt(gl.get("median"), ".1f"),
                 _ratio_cell(r.get("phongfit/llvmpipe")), _fmt(pf_.get("compile_s"), ".1f"),
                 _fmt(pf_.get("tuning_wait_s"), ".1f")]
        if base:
            cells += [_fmt(b.get("median"), ".1f"), _ratio_cell(r.get("baseline/llvmpipe")),
                      _ratio_cell(r.get("phongfit/baseline")), _fmt(b.get("compile_s"), ".1f")]
        cells.append(f"{max(r['busy']):.0%}" if r.get("busy") else "–")
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    lines += ["", "Stages of phongfit's frame (each its own program; median of "
              f"{res['stage_frames']} frames), ms and ns per pixel, against the floor:", ""]
    head = ["triangles", "candidates / px", "covered / px"]
    for s in STAGES:
        head += [f"{s} ms", f"{s} ns/px", f"{s} floor ns/px"]
    head += ["sum ms", "fused frame ms", "floor sum ms"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["sizes"]:
        st, fl = r["stages"], r["floors"]
        px = st["pixels"]
        cells = [r["triangles"], f"{st['candidates'] / px:.2f}", f"{st['covered'] / px:.2f}"]
        for s in STAGES:
            ms = st["stage_ms"][s]
            floor = "0" if fl[s]["bound"] == "none" else f"{1e6 * fl[s]['floor_ms'] / px:.2f} ({fl[s]['bound'][:3]})"
            cells += [f"{ms:.2f}", f"{1e6 * ms / px:.1f}", floor]
        cells += [f"{sum(st['stage_ms'].values()):.1f}", _fmt(r.get("phongfit", {}).get("median"), ".1f"),
                  f"{sum(f['floor_ms'] for f in fl.values()):.2f}"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    f = res["floor"]
    lines += ["", f"Measured in the phongfit process: memory bandwidth {f['bandwidth_GBs']:.1f} GB/s (numpy copy "
              f"{f['bandwidth_numpy_GBs']:.1f}, jitted x*a+b {f['bandwidth_jax_GBs']:.1f}; bytes read + written), "
              f"element-wise float32 rate {f['flops_elementwise_G']:.1f} GFLOP/s (jitted Horner polynomial, "
              "1 Mi elements)."]
    return "\n".join(lines) + "\n"


def write_docs(res):
    m = res["machine"]
    lines = [
        "# Performance",
        "",
        "Frame times of `phongfit.render` against Mesa's llvmpipe (the project's GLSL shaders",
        "through moderngl), on the CPU, measured by `experiments/bench_render.py` (generated",
        "file: rerun the script to update it; its docstring says what is timed).",
        "",
        f"Scene: unit icosphere, Phong shading, one point light, {res['size']}x{res['size']} pixels,",
        "loaded from a scene file with `pf.load_scene`; the eye moved by 0.01 rad every frame.",
        f"Each renderer is a warm process of its own; {res['rounds']} paired rounds, in each of which",
        f"phongfit and then llvmpipe{' and then the baseline' if res.get('baseline_label') else ''} render "
        f"{res['frames']} frames (their median), the others idle. The ratio is the median over the",
        "rounds of the per-round ratio, with its min-max and interquartile range; the ms columns are",
        "the medians of the per-round medians. compile s: a fresh process's first frame of that size",
        "(empty cache) minus a warm frame: the quick tier of its programs. tuning wait s: how long the",
        "worker then waited, after its warm-up frames, for the tuned tier compiling on phongfit's tune",
        "thread (docs/latency.md, \"A frame's programs in two tiers\"); every round times the tuned code.",
        "",
        table(res),
        "- *pf.render*: `np.asarray(pf.render(scene))` on the moved numpy scene, as a user calls it.",
        "- *llvmpipe*: `phongfit.gl.GLRenderer().render(scene)` on the same scenes: uniforms, clear, draw,",
        f"  float32 read-back, flip to top row first; {res['llvmpipe_info'].get('renderer', '?')}, "
        f"LP_NUM_THREADS {res['lp_num_threads']}.",
        "- *stages*: visibility = `prepare` until the visible triangle of every pixel is known; gather =",
        "  barycentrics and the interpolated position and normal; shading = `shade_points`; compose =",
        "  over the background, alpha, flip; copy = the finished image into numpy. The floor of a stage",
        "  is the larger of its bytes over the bandwidth and its operations over the FLOP rate",
        "  (`STAGE_MODEL` in the script: an estimate of what the stage must do, not a measurement).",
    ]
    if res.get("baseline_label"):
        lines.append(f"- *baseline*: {res['baseline_label']}, timed in the same rounds.")
    lines += [
        "",
        "## Machine and command",
        "",
        f"- CPU: {m['cpu']}, {m['cores']} cores (shared), Python {m['python']}, {m['platform']}",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
        f"- XLA_FLAGS: {m['XLA_FLAGS']}; load average before / after: {res['load_before']} / {res['load_after']}",
        f"- command: `{res['command']}` ({res['date']})",
    ]
    if res.get("note"):
        lines += ["", res["note"]]
    if res.get("jaxrenderer"):
        lines += ["", "jaxrenderer 0.3.2 (its own venv, one process, not paired): " + ", ".join(
            f"{r.get('triangles')} triangles: {_fmt(r.get('median_ms'), '.0f')} ms" if r.get("median_ms")
            else f"{r.get('triangles')}: {r.get('error', r.get('note', '?'))}" for r in res["jaxrenderer"])]
    lines += ["", "Fresh-process start-up (the README example, `phongfit render`, `phongfit fit`, cold and",
              "warm cache, against the floor of starting JAX) is in [latency.md](latency.md).", ""]
    # The hand-written part of the page (below the marker) is kept as it is.
    kept = DOC.read_text().split(KEEP, 1) if DOC.exists() else []
    if len(kept) == 2:
        lines += [KEEP + kept[1].rstrip("\n"), ""]
    DOC.parent.mkdir(parents=True, exist_ok=True)
    tmp = DOC.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, DOC)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: sizes 1 and 2 at 64x64, 5 rounds of 2 frames, no jaxrenderer, no docs")
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 5, 6], help="icosphere subdivisions")
    ap.add_argument("--size", type=int, default=512, help="image width = height")
    ap.add_argument("--rounds", type=int, default=7, help="paired rounds (at least 5)")
    ap.add_argument("--frames", type=int, default=7, help="frames per side and round (their median)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed frames after the first call, per size")
    ap.add_argument("--stage-frames", type=int, default=9, help="frames of the stage breakdown")
    ap.add_argument("--no-gl", action="store_true", help="phongfit only (no ratio)")
    ap.add_argument("--baseline", metavar="DIR", help="also time the phongfit of the checkout DIR, in the same rounds")
    ap.add_argument("--baseline-python", metavar="PATH",
                    help="the interpreter for --baseline (default: DIR/.venv/bin/python if there, else this one)")
    ap.add_argument("--baseline-label", help="its name in the docs (default: DIR and its commit)")
    ap.add_argument("--jaxrenderer-python", default="/tmp/jaxrenderer-venv/bin/python",
                    help="python of a venv with jaxrenderer==0.3.2 (run once per size, not paired)")
    ap.add_argument("--jaxrenderer-frames", type=int, default=2)
    ap.add_argument("--no-jaxrenderer", action="store_true")
    ap.add_argument("--cache-dir", help="PHONGFIT_CACHE_DIR of the phongfit workers (default: a new empty folder each)")
    ap.add_argument("--note", help="a line for the docs (e.g. the machine's load)")
    ap.add_argument("--results", default="results", help="name of the JSON and Markdown files in experiments/out/bench_render")
    ap.add_argument("--no-docs", action="store_true", help="do not write docs/performance.md")
    ap.add_argument("--docs-from", metavar="JSON", help="write docs/performance.md from a results file, run nothing")
    ap.add_argument("--worker", choices=["phongfit", "llvmpipe"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.size, args.rounds, args.frames, args.warmup, args.stage_frames = [1, 2], 64, 5, 2, 1, 2
        args.no_jaxrenderer = args.no_docs = True
    if args.worker:
        worker(args)
        return
    if args.docs_from:
        res = json.loads(Path(args.docs_from).read_text())
        if args.note:
            res["note"] = args.note
        write_docs(res)
        print(f"wrote {DOC}", file=sys.stderr)
        return
    if args.rounds < 5:
        print(f"warning: --rounds {args.rounds} < 5: a smoke test, not a measurement", file=sys.stderr)
    if args.baseline and not args.baseline_label:
        commit = subprocess.run(["git", "-C", args.baseline, "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True).stdout.strip()
        args.baseline_label = f"{os.path.abspath(args.baseline)} at {commit or '?'}"
    command = "python experiments/bench_render.py " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {
        "machine": machine(),
        "size": args.size,
        "rounds": args.rounds,
        "frames": args.frames,
        "warmup": args.warmup,
        "stage_frames": args.stage_frames,
        "command": command.strip(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_before": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS", f"unset (default = {os.cpu_count()} cores)"),
        "baseline_label": args.baseline_label if args.baseline else None,
        "note": args.note,
    }
    res.update(run(args))
    res["llvmpipe_info"] = res.get("llvmpipe", {}).get("info") or {}
    jr_python = None if args.no_jaxrenderer else args.jaxrenderer_python
    if jr_python and Path(jr_python).exists():
        res["jaxrenderer"] = [run_jaxrenderer(jr_python, k, args.size, args.jaxrenderer_frames, 600)
                              for k in args.sizes if TRIANGLES[k] <= 1280]
    res["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{args.results}.json").write_text(json.dumps(res, indent=2))
    md = table(res)
    (OUT / f"{args.results}.md").write_text(md)
    print(md)
    print(f"wrote {OUT / (args.results + '.json')} and .md", file=sys.stderr)
    if not args.no_docs:
        write_docs(res)
        print(f"wrote {DOC}", file=sys.stderr)


if __name__ == "__main__":
    main()
