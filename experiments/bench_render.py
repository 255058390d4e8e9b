"""Frame times of phongfit's renderer against Mesa's llvmpipe and jaxrenderer.

The scene: a unit icosphere (subdivisions 3, 5, 6: 1280, 20480, 81920
triangles), Phong shading, the default scene's one point light and material, a
512x512 image, written as a scene file (experiments/out/bench_render/
scene_SUBDIV_SIZE.json) and read back with `pf.load_scene`, as a user does. Every
frame moves the eye by 0.01 rad about the target (around the up axis), so no frame
can reuse the previous one's result. The moved scenes are made before timing, one
per frame, by `scene.replace(camera={"eye": [...]})` on the loaded scene (numpy
leaves, the mesh object kept); none of that is timed.

What is timed, per frame (wall clock, `time.perf_counter`):

- phongfit, "pf.render" (the main column): `np.asarray(pf.render(scene))` on the
  moved numpy scene: the conversion of the scene to JAX arrays, the clip-space
  transform, the visibility pass (float64 edge functions, its capacity taken from
  the previous frame), the compiled barycentrics + shading + image call, and the
  read-back of the image into numpy (which waits for the result). This is the
  call a user makes.
- phongfit, "to_jax": the same, on scenes converted to JAX arrays
  (`pf.to_jax(scene)`) before timing (the second column; the conversion is then
  not in the frame). After the main column's first call, the two columns' frames
  alternate in the same process (numpy scene, converted scene, ...).
- llvmpipe: `phongfit.gl.GLRenderer().render(scene)` on the same moved numpy
  scenes (the project's GLSL shaders through moderngl on Mesa's llvmpipe, EGL,
  float32 framebuffer): the uniforms (view-projection and normal matrices computed
  in numpy, lights, material), clear, one draw, the float32 read-back into numpy
  and the flip to top row first (the layout `pf.render` returns, so both sides pay
  for it). Context, programs, vertex and index buffers and the framebuffer are
  made once, before timing; the worker checks that the buffers are not re-made
  during the frames (`scene.replace` keeps the mesh object). As a check that this
  includes nothing a GL user would not pay, the worker also times the least a GL
  frame with a moved eye and the same image can cost: write the `view_projection`
  and `eye` uniforms, clear, draw, `fbo.read`, flip (no other uniforms, no state
  calls); it is reported as "llvmpipe lean", with the ratio to it. The
  difference is moderngl's Python work for the other uniforms (lights, material,
  normal matrix: a GL application with a moving eye would not re-send them).
- jaxrenderer 0.3.2 (its own venv): one jitted frame of `renderer.render` with a
  Phong point-light shader, read back into numpy (experiments/jaxrenderer_driver.py).

Each renderer, checkout and size runs in a fresh subprocess, started once the
machine is idle (other processes below `--idle-below` of the cores, waiting at most
`--idle-wait` s; the share they took during each worker is reported as "others'
load", from /proc/stat: see bench_latency.py), so that its compile
time and peak resident memory (`getrusage` ru_maxrss: the whole process, Python,
JAX or Mesa included) are its own; `--baseline DIR` also times the phongfit of
another checkout (its own `.venv/bin/python` if it has one, `PYTHONPATH=DIR`), in
the same run, next to this one. Reported: the median of the timed frames after
warm-up frames (at least 7 frames); compile = the first call minus that median
(the first call of the main column, in a fresh process: tracing, compiling, and
the eager conversions' first dispatch). The workers get `PHONGFIT_CACHE_DIR` set to
a new, empty folder each (removed after), so that the compile time is a first
run's and nothing is read from or written to `~/.cache/phongfit`; `--cache-dir`
names another folder (or `off`).

    python experiments/bench_render.py             # full run, writes docs/performance.md
    python experiments/bench_render.py --quick     # 2 sizes, fewer frames, no jaxrenderer, no big scene
    python experiments/bench_render.py --baseline /work/wt/baseline --no-docs
"""

import argparse
import json
import os
import platform
import resource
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
        path.write_text(text)
    return path


def load(args):
    import phongfit as pf

    return pf.load_scene(args.scene_file)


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


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _summary(first, times):
    med = float(np.median(times))
    return {
        "first_call_s": first,
        "frame_ms": [1e3 * t for t in times],
        "median_ms": 1e3 * med,
        "min_ms": 1e3 * float(np.min(times)),
        "compile_s": first - med,
    }


def _time_frames(frame, items, warmup):
    """(first call seconds, timed frame seconds): `frame(items[0])` first, then the
    rest, the first `warmup - 1` of them untimed."""
    t0 = time.perf_counter()
    out = frame(items[0])
    first = time.perf_counter() - t0
    times = []
    for i, x in enumerate(items[1:]):
        t0 = time.perf_counter()
        out = frame(x)
        dt = time.perf_counter() - t0
        if i >= warmup - 1:
            times.append(dt)
    return first, times, out


# -- workers (one per subprocess) ------------------------------------------------


def work_phongfit(args):
    import jax

    import phongfit as pf

    to_jax = getattr(pf, "to_jax", None)
    if to_jax is None:  # older layouts
        from phongfit._render import to_jax
    scene = load(args)
    n = args.warmup + args.frames  # the first call, warmup - 1 untimed frames, then `frames` timed ones
    scenes = moved_scenes(scene, n)
    rss_before = current_rss_mb()
    out = {"triangles": int(np.asarray(scene.mesh.faces).shape[0]), "size": args.size, "phongfit": pf.__file__}

    # The main column: the public call, numpy scene in, numpy image out. Its first
    # call (compile) comes first; then, with the second column, the frames of the
    # two columns alternate (numpy scene, converted scene, ...), so that neither
    # gets the quieter or the noisier part of the process's life.
    frame = lambda s: np.asarray(pf.render(s))  # noqa: E731
    if args.main_only:
        first, times, img = _time_frames(frame, scenes, args.warmup)
        out["render"] = _summary(first, times)
    else:
        converted = [to_jax(s) for s in scenes]  # scenes converted to JAX arrays before timing
        jax.block_until_ready(converted)
        t0 = time.perf_counter()
        img = frame(scenes[0])
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        frame(converted[0])
        first_converted = time.perf_counter() - t0
        times, times_converted = [], []
        for i in range(1, len(scenes)):
            for s, ts in ((scenes[i], times), (converted[i], times_converted)):
                t0 = time.perf_counter()
                img = frame(s)
                dt = time.perf_counter() - t0
                if i >= args.warmup:
                    ts.append(dt)
        out["render"] = _summary(first, times)
        out["to_jax"] = _summary(first_converted, times_converted)
    try:  # diagnostics; not every version has them public
        c0 = to_jax(scenes[0])
        out["fragment_count"] = int(pf.fragment_count(pf.transform(c0).pos_clip, c0.mesh.faces, (args.size, args.size)))
    except Exception as err:  # noqa: BLE001
        out["diagnostics_error"] = f"{type(err).__name__}: {err}"
    out["coverage"] = float(img[..., 3].mean())
    out["rss_before_mb"] = rss_before
    out["peak_rss_mb"] = peak_rss_mb()
    out["jax"] = jax.__version__
    out["x64"] = bool(jax.config.jax_enable_x64)
    out["dtype"] = str(img.dtype)
    return out


def work_llvmpipe(args):
    from phongfit.gl import GLRenderer

    scene = load(args)
    n = args.warmup + args.frames  # the first call, warmup - 1 untimed frames, then `frames` timed ones
    scenes = moved_scenes(scene, n)
    rss_before = current_rss_mb()
    gl = GLRenderer()
    first, times, img = _time_frames(gl.render, scenes, args.warmup)
    out = {"triangles": int(np.asarray(scene.mesh.faces).shape[0]), "size": args.size, "gl": _summary(first, times)}
    buffers = tuple(id(b) for b in gl._buffers)
    # Every moved scene shares the mesh object, so no frame re-uploads the buffers.
    gl.render(scenes[-1])
    out["buffers_reused"] = buffers == tuple(id(b) for b in gl._buffers) and all(s.mesh is scene.mesh for s in scenes)
    out["gl_min_frame"] = _summary(*_gl_min_frames(gl, scenes, args.warmup)[:2])
    out["info"] = gl.info
    out["coverage"] = float(img[..., 3].mean())
    out["rss_before_mb"] = rss_before
    out["peak_rss_mb"] = peak_rss_mb()
    out["LP_NUM_THREADS"] = os.environ.get("LP_NUM_THREADS", f"unset (default: {os.cpu_count()} = cores)")
    gl.close()
    return out


def _gl_min_frames(gl, scenes, warmup):
    """The least a GL frame with a moved eye costs for the image `pf.render` returns:
    after one full `render` (which sets every uniform and state), only
    `view_projection` and `eye` change; clear, draw, read the float32 colour buffer,
    flip it to top row first (one copy)."""
    from phongfit.gl._renderer import _mat, _rgb, view_projection_np

    s0 = scenes[0]
    gl.render(s0)
    prog, vao = gl.program(s0.shading), gl._vao(s0.shading)
    fbo = gl._framebuffer(s0.camera.width, s0.camera.height)
    mgl = gl._mgl
    bg = _rgb(s0.background)
    h, w = s0.camera.height, s0.camera.width
    # The matrices are what a GL program computes on the host per frame; made here
    # before timing, as they cost microseconds.
    uniforms = [(_mat(view_projection_np(s.camera)), _rgb(s.camera.eye)) for s in scenes]

    def frame(u):
        prog["view_projection"].write(u[0])
        if "eye" in prog:
            prog["eye"].value = u[1]
        fbo.clear(bg[0], bg[1], bg[2], 0.0, depth=1.0)
        vao.render(mgl.TRIANGLES)
        data = fbo.read(components=4, dtype="f4")
        return np.ascontiguousarray(np.frombuffer(data, np.float32).reshape(h, w, 4)[::-1])

    return _time_frames(frame, uniforms, warmup)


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


IDLE = {"below": 0.25, "wait": 60.0}  # set from --idle-below / --idle-wait
CACHE = {"dir": None}  # --cache-dir: None = a new, empty PHONGFIT_CACHE_DIR per worker


def run_worker(kind, subdivisions, size, frames, warmup, extra=(), python=None, pythonpath=None):
    """One worker in a fresh process: `python` (default: this one) with `pythonpath`
    first on the path (a checkout's phongfit). It starts once other processes use
    less than IDLE["below"] of the cores (waiting at most IDLE["wait"] s), and the
    share of the cores they used while it ran is recorded (`others_frac`)."""
    from bench_latency import cpu_ticks, others_cpu, wait_for_idle

    cmd = [python or sys.executable, __file__, "--worker", kind, "--subdivisions", str(subdivisions),
           "--size", str(size), "--frames", str(frames), "--warmup", str(warmup),
           "--scene-file", str(scene_file(subdivisions, size)), *extra]
    env = dict(os.environ, PYTHONPATH=str(pythonpath or ROOT))
    # The compile time of a first-time user: the persistent cache (phongfit >= the
    # cache commit) in a fresh folder, unless --cache-dir names one (or "off").
    fresh = tempfile.mkdtemp(prefix="bench_render_cache_") if CACHE["dir"] is None else None
    env["PHONGFIT_CACHE_DIR"] = fresh or CACHE["dir"]
    waited = wait_for_idle(IDLE["below"], IDLE["wait"])
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load0, t0 = cpu_ticks(), time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall, load1 = time.perf_counter() - t0, cpu_ticks()
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    own = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    if fresh:
        shutil.rmtree(fresh, ignore_errors=True)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out.update(others_cpu(load0, load1, own, wall), waited_for_idle_s=waited)
    return out


def pooled(runs):
    """Workers' results of the same configuration (--repeat): frame times pooled,
    the median taken again; the first call and compile time: their medians."""
    runs = [r for r in runs if "error" not in r]
    if not runs:
        return {}
    out = dict(runs[0])
    for col in ("render", "to_jax", "gl", "gl_min_frame"):
        if col in runs[0]:
            frames = [t for r in runs for t in r[col]["frame_ms"]]
            first = float(np.median([r[col]["first_call_s"] for r in runs]))
            med = float(np.median(frames))
            out[col] = {"first_call_s": first, "frame_ms": frames, "median_ms": med, "min_ms": float(np.min(frames)),
                        "compile_s": float(np.median([r[col]["compile_s"] for r in runs])), "repeats": len(runs)}
    out["peak_rss_mb"] = float(np.median([r["peak_rss_mb"] for r in runs]))
    out["others_frac"] = [r.get("others_frac") for r in runs]
    return out


# -- the report --------------------------------------------------------------------


def machine():
    cpu = cpu_model()
    versions = _versions(("jax", "jaxlib", "numpy", "moderngl"))
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "versions": versions,
        "XLA_FLAGS": os.environ.get("XLA_FLAGS"),
        "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS"),
    }


def _fmt(x, spec):
    return "–" if x is None else format(x, spec)


def _ratio(a, b, spec=".2f"):
    return _fmt(a / b if a and b else None, spec)


def _load(row) -> str:
    """The largest share of the cores other processes used during this row's workers."""
    fr = [f for k in ("phongfit", "phongfit_baseline", "llvmpipe") for f in
          (row.get(k, {}).get("others_frac") or []) if isinstance(row.get(k, {}).get("others_frac"), list) and f is not None]
    return f"max {max(fr):.0%}" if fr else "–"


def table(res) -> str:
    """The Markdown table of a run (also printed)."""
    base = bool(res.get("baseline"))
    head = ["subdiv", "triangles", "pf.render ms", "pf.render / llvmpipe", "to_jax ms", "to_jax / llvmpipe",
            "compile s", "phongfit peak MB"]
    if base:
        head += ["baseline pf.render ms", "baseline to_jax ms", "baseline compile s", "pf.render / baseline"]
    head += ["llvmpipe ms", "llvmpipe lean ms", "pf.render / lean", "llvmpipe peak MB", "jaxrenderer ms",
             "others' load"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["sizes"]:
        pf_, gl, jr, b = r.get("phongfit", {}), r.get("llvmpipe", {}), r.get("jaxrenderer", {}), r.get("phongfit_baseline", {})
        ms = pf_.get("render", {}).get("median_ms")
        cv = pf_.get("to_jax", {}).get("median_ms")
        gl_ms = gl.get("gl", {}).get("median_ms")
        jr_ms = jr.get("median_ms")
        cells = [r["subdivisions"], r["triangles"], _fmt(ms, ".1f"), _ratio(ms, gl_ms), _fmt(cv, ".1f"), _ratio(cv, gl_ms),
                 _fmt(pf_.get("render", {}).get("compile_s"), ".1f"), _fmt(pf_.get("peak_rss_mb"), ".0f")]
        if "error" in pf_:
            cells[2] = f"error: {pf_['error']}"
        if base:
            bms = b.get("render", {}).get("median_ms")
            cells += [_fmt(bms, ".1f") if "error" not in b else f"error: {b['error']}",
                      _fmt(b.get("to_jax", {}).get("median_ms"), ".1f"),
                      _fmt(b.get("render", {}).get("compile_s"), ".1f"), _ratio(ms, bms)]
        cells += [_fmt(gl_ms, ".1f") if "error" not in gl else f"error: {gl['error']}",
                  _fmt(gl.get("gl_min_frame", {}).get("median_ms"), ".1f"),
                  _ratio(ms, gl.get("gl_min_frame", {}).get("median_ms")), _fmt(gl.get("peak_rss_mb"), ".0f"),
                  _fmt(jr_ms, ".0f") if jr_ms else jr.get("note", jr.get("error", "–")),
                  _load(r)]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    big = res.get("big")
    if big:
        b = big.get("phongfit", {})
        lines += ["", f"Scaling: {big['size']}x{big['size']} pixels, icosphere subdivisions {big['subdivisions']} "
                  f"({big['triangles']} triangles): " + (
                      f"{_fmt(b['render'].get('median_ms'), '.0f')} ms a frame (pf.render, median of "
                      f"{len(b['render']['frame_ms'])}), compile {_fmt(b['render'].get('compile_s'), '.1f')} s, "
                      f"peak resident memory {_fmt(b.get('peak_rss_mb'), '.0f')} MB "
                      f"({_fmt(b.get('peak_rss_mb', 0) / 1024, '.2f')} GiB; {_fmt(b.get('rss_before_mb'), '.0f')} MB "
                      f"before the first frame), {b.get('fragment_count')} candidate fragments "
                      f"(capacity {b.get('capacity')})." if "render" in b else f"failed: {b.get('error')}")]
    return "\n".join(lines) + "\n"


def write_docs(res):
    m = res["machine"]
    lines = [
        "# Performance",
        "",
        "Frame times of `phongfit.render` against Mesa's llvmpipe (the project's GLSL shaders",
        "through moderngl) and jaxrenderer 0.3.2, on the CPU, measured by",
        "`experiments/bench_render.py` (generated file: rerun the script to update it).",
        "",
        f"Scene: unit icosphere, Phong shading, one point light, {res['size']}x{res['size']} pixels,",
        "loaded from a scene file with `pf.load_scene`; the eye moved by 0.01 rad every frame",
        "(`scene.replace(camera=...)`, before timing). Times are medians of "
        f"{res['frames']} frames after {res['warmup']} warm-up frames;",
        "compile = first call minus the median; peak MB = the peak resident memory (ru_maxrss) of a",
        "fresh process that rendered only that configuration (Python and the library included).",
        "",
        table(res),
        "- *pf.render*: `np.asarray(pf.render(scene))` on the moved numpy scene, as a user calls it:",
        "  the conversion to JAX arrays, clip-space transform, visibility (float64 edge functions),",
        "  barycentrics, Phong shading and the image, read back into numpy. *to_jax*: the same call on",
        "  scenes converted with `pf.to_jax` before timing.",
        "- llvmpipe: `phongfit.gl.GLRenderer().render(scene)` on the same scenes: uniforms, clear, draw,",
        "  float32 read-back and flip to top row first; *lean*: only the view-projection and eye",
        "  uniforms, clear, draw, read-back, flip (the least a GL frame with a moved eye costs);",
        f"  {res['llvmpipe_info'].get('renderer')}, LP_NUM_THREADS {res['lp_num_threads']}.",
        "- jaxrenderer: the same mesh, camera, light and material through a custom Phong point-light",
        "  `Shader` on its `renderer.render` pipeline (jax 0.4.13); it tests every pixel against every",
        "  triangle, so its cost grows with pixels times triangles. Sizes it could not finish in time",
        "  are marked; see `jaxrenderer_driver.py` for what differs.",
    ]
    if res.get("baseline"):
        lines.append(f"- *baseline*: {res['baseline']}, timed in the same run.")
    lines += [
        "",
        "## Machine and command",
        "",
        f"- CPU: {m['cpu']}, {m['cores']} cores (shared), Python {m['python']}, {m['platform']}",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
        f"- XLA_FLAGS: {m['XLA_FLAGS']}; load average before / after: {res['load_before']} / {res['load_after']}",
        f"- command: `{res['command']}` ({res['date']})",
        "",
        "![frame time](figures/perf_frame_time.png)",
        "",
    ]
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text("\n".join(lines))


def plot(res):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    series = [
        ("phongfit (pf.render)", lambda r: r.get("phongfit", {}).get("render", {}).get("median_ms")),
        ("phongfit (to_jax)", lambda r: r.get("phongfit", {}).get("to_jax", {}).get("median_ms")),
        ("baseline (pf.render)", lambda r: r.get("phongfit_baseline", {}).get("render", {}).get("median_ms")),
        ("llvmpipe", lambda r: r.get("llvmpipe", {}).get("gl", {}).get("median_ms")),
        ("jaxrenderer", lambda r: r.get("jaxrenderer", {}).get("median_ms")),
    ]
    for name, get in series:
        pts = [(r["triangles"], get(r)) for r in res["sizes"] if get(r)]
        if pts:
            ax.plot(*zip(*pts), "o-", label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("triangles (icosphere)")
    ax.set_ylabel(f"ms per {res['size']}x{res['size']} frame (median)")
    ax.set_title("Phong shading, one point light, CPU")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    FIG.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIG, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sizes 3 and 5, 7 frames, no jaxrenderer, no big scene")
    ap.add_argument("--sizes", type=int, nargs="*", default=[3, 5, 6], help="icosphere subdivisions (none: only the scaling check)")
    ap.add_argument("--size", type=int, default=512, help="image width = height")
    ap.add_argument("--frames", type=int, default=9, help="timed frames (median; at least 7)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed frames after the first call")
    ap.add_argument("--repeat", type=int, default=1,
                    help="fresh processes per renderer and size, interleaved; frame times pooled")
    ap.add_argument("--jaxrenderer-python", default="/tmp/jaxrenderer-venv/bin/python",
                    help="python of a venv with jaxrenderer==0.3.2 jax==0.4.13 jaxlib==0.4.13")
    ap.add_argument("--jaxrenderer-frames", type=int, default=2)
    ap.add_argument("--jaxrenderer-max-frame-s", type=float, default=60.0,
                    help="try a bigger mesh only if its predicted frame time (pixels x triangles) is below this")
    ap.add_argument("--no-jaxrenderer", action="store_true")
    ap.add_argument("--big", type=int, nargs=2, default=[7, 1024], metavar=("SUBDIV", "SIZE"),
                    help="the scaling check (default: 327680 triangles at 1024x1024; 8 2048 for 1.3M at 2048x2048)")
    ap.add_argument("--big-frames", type=int, default=3, help="timed frames of the scaling check (pf.render only)")
    ap.add_argument("--no-big", action="store_true")
    ap.add_argument("--baseline", metavar="DIR",
                    help="also time the phongfit of the checkout DIR (PYTHONPATH=DIR), in the same run")
    ap.add_argument("--baseline-python", metavar="PATH",
                    help="the interpreter for --baseline (default: DIR/.venv/bin/python if there, else this one)")
    ap.add_argument("--baseline-label", help="its name in the docs (default: DIR and its commit)")
    ap.add_argument("--idle-below", type=float, default=0.25,
                    help="start each worker once other processes use less than this fraction of the cores")
    ap.add_argument("--idle-wait", type=float, default=60, help="... waiting at most this many seconds (0: never wait)")
    ap.add_argument("--cache-dir", help="PHONGFIT_CACHE_DIR for the phongfit workers (default: a new empty "
                    "folder per worker, so compile times are a first run's; 'off' turns the cache off)")
    ap.add_argument("--results", default="results", help="name of the JSON and Markdown files in experiments/out/bench_render")
    ap.add_argument("--no-docs", action="store_true", help="do not write docs/performance.md and the figure")
    ap.add_argument("--worker", choices=["phongfit", "llvmpipe"], help=argparse.SUPPRESS)
    ap.add_argument("--subdivisions", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--scene-file", help=argparse.SUPPRESS)
    ap.add_argument("--main-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        work = work_phongfit if args.worker == "phongfit" else work_llvmpipe
        print(json.dumps(work(args)))
        return

    IDLE.update(below=args.idle_below, wait=args.idle_wait)
    CACHE["dir"] = args.cache_dir
    if args.quick:
        args.sizes, args.frames = [3, 5], 7
        args.no_jaxrenderer = args.no_big = True
    if args.frames < 7:
        print(f"warning: --frames {args.frames} < 7: a smoke test, not a measurement", file=sys.stderr)
    base_python = None
    if args.baseline:
        venv = Path(args.baseline) / ".venv" / "bin" / "python"
        base_python = args.baseline_python or (str(venv) if venv.exists() else sys.executable)
        if not args.baseline_label:
            commit = subprocess.run(["git", "-C", args.baseline, "rev-parse", "--short", "HEAD"],
                                    capture_output=True, text=True).stdout.strip()
            args.baseline_label = f"{os.path.abspath(args.baseline)} at {commit or '?'} ({base_python})"
    command = "python experiments/bench_render.py " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {
        "machine": machine(),
        "size": args.size,
        "frames": args.frames,
        "warmup": args.warmup,
        "repeat": args.repeat,
        "command": command.strip(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_before": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS", f"unset (default = {os.cpu_count()} cores)"),
        "sizes": [],
        "baseline": args.baseline_label if args.baseline else None,
    }
    jr_python = None if args.no_jaxrenderer else args.jaxrenderer_python
    if jr_python and not Path(jr_python).exists():
        print(f"jaxrenderer: {jr_python} not found, skipped", file=sys.stderr)
        jr_python = None
    jr_last = None  # (triangles, frame seconds) of the last jaxrenderer run
    for k in args.sizes:
        row = {"subdivisions": k, "triangles": TRIANGLES[k]}
        runs = {"phongfit": [], "phongfit_baseline": [], "llvmpipe": []}
        for _ in range(args.repeat):  # interleaved: this checkout, the baseline, llvmpipe, again
            runs["phongfit"].append(run_worker("phongfit", k, args.size, args.frames, args.warmup))
            if args.baseline:
                runs["phongfit_baseline"].append(run_worker("phongfit", k, args.size, args.frames, args.warmup,
                                                            python=base_python, pythonpath=args.baseline))
            runs["llvmpipe"].append(run_worker("llvmpipe", k, args.size, args.frames, args.warmup))
        for name, rs in runs.items():
            if rs:
                row[name] = pooled(rs) or rs[0]
        if jr_python is None:
            row["jaxrenderer"] = {"note": "not run"}
        else:
            predicted = None if jr_last is None else jr_last[1] * TRIANGLES[k] / jr_last[0]
            if predicted is not None and predicted > args.jaxrenderer_max_frame_s:
                row["jaxrenderer"] = {"note": f"skipped (~{predicted:.0f} s/frame predicted)"}
            else:
                timeout = 60 + 3 * (args.jaxrenderer_frames + 1) * (predicted or args.jaxrenderer_max_frame_s)
                row["jaxrenderer"] = run_jaxrenderer(jr_python, k, args.size, args.jaxrenderer_frames, timeout)
                if row["jaxrenderer"].get("median_ms"):
                    jr_last = (TRIANGLES[k], row["jaxrenderer"]["median_ms"] / 1e3)
        res["sizes"].append(row)
        print(json.dumps({k: {n: (v.get("render") or v.get("gl") or v).get("median_ms", v.get("error"))
                              for n, v in row.items() if isinstance(v, dict)}}), file=sys.stderr)
    info = next((r["llvmpipe"].get("info") for r in res["sizes"] if "info" in r.get("llvmpipe", {})), {})
    res["llvmpipe_info"] = info or {}
    if not args.no_big:
        k, size = args.big
        res["big"] = {"subdivisions": k, "size": size, "triangles": TRIANGLES[k],
                      "phongfit": run_worker("phongfit", k, size, args.big_frames, 1, ["--main-only"])}
    res["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{args.results}.json").write_text(json.dumps(res, indent=2))
    md = table(res)
    (OUT / f"{args.results}.md").write_text(md)
    print(md)
    print(f"wrote {OUT / (args.results + '.json')} and .md", file=sys.stderr)
    if not args.no_docs:
        write_docs(res)
        plot(res)
        print(f"wrote {DOC} and {FIG}", file=sys.stderr)


if __name__ == "__main__":
    main()
