"""Frame times of phongfit's renderer against Mesa's llvmpipe and jaxrenderer.

The scene: a unit icosphere (subdivisions 3, 5, 6: 1280, 20480, 81920
triangles), Phong shading, the default scene's one point light and material, a
512x512 image. Every frame moves the eye by 0.01 rad about the target (around
the up axis), so no frame can reuse the previous one's result.

What is timed, per frame (wall clock, `time.perf_counter`):

- phongfit, "jit": `pf.render(scene)` on scenes converted to JAX arrays
  (`phongfit._render.to_jax`) before timing, then `np.asarray(image)` (which
  waits for the result): the clip-space transform, the visibility pass (float64
  edge functions, its capacity taken from the previous frame), then one compiled
  call for barycentrics, Phong shading and the image.
- phongfit, "pf.render": the same call on the numpy scene (`scene.replace`
  output), which also converts the scene to JAX arrays.
- llvmpipe: `phongfit.gl.GLRenderer().render(scene)` (the project's GLSL
  shaders through moderngl on Mesa's llvmpipe, EGL, float32 framebuffer):
  uniforms, clear, one draw, the float32 readback into numpy. Buffers and
  programs are made once, before timing.
- jaxrenderer 0.3.2 (its own venv): one jitted frame of `renderer.render` with a
  Phong point-light shader, read back into numpy (experiments/jaxrenderer_driver.py).

Each renderer and size runs in a fresh subprocess, so that its peak resident
memory (`getrusage` ru_maxrss: the whole process, Python, JAX or Mesa included)
is its own. Reported: the median of the timed frames after warm-up frames; the
compile time is the first call minus that median.

    python experiments/bench_render.py             # full run, writes docs/performance.md
    python experiments/bench_render.py --quick     # 2 sizes, fewer frames, no jaxrenderer, no big scene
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
OUT = ROOT / "experiments" / "out" / "bench_render"
DOC = ROOT / "docs" / "performance.md"
FIG = ROOT / "docs" / "figures" / "perf_frame_time.png"
TRIANGLES = {k: 20 * 4**k for k in range(9)}


# -- the scene -----------------------------------------------------------------


def make_scene(subdivisions: int, size: int):
    import phongfit as pf

    return pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": subdivisions},
        camera={"width": size, "height": size},
        shading="phong",
    )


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
        "compile_s": first - med,
    }


# -- workers (one per subprocess) ------------------------------------------------


def work_phongfit(args):
    import jax

    import phongfit as pf
    from phongfit import _render as R

    scene = make_scene(args.subdivisions, args.size)
    n = args.warmup + args.frames
    scenes = [scene.replace(camera={"eye": e.tolist()}) for e in eyes(scene, n)]
    rss_before = current_rss_mb()
    out = {"triangles": int(scene.mesh.faces.shape[0]), "size": args.size}

    # Scenes converted to JAX arrays before timing.
    converted = [R.to_jax(s) for s in scenes]
    jax.block_until_ready(converted)
    t0 = time.perf_counter()
    img = np.asarray(pf.render(converted[0]))
    first = time.perf_counter() - t0
    times = []
    for i, s in enumerate(converted[1:]):
        t0 = time.perf_counter()
        img = np.asarray(pf.render(s))
        dt = time.perf_counter() - t0
        if i >= args.warmup - 1:
            times.append(dt)
    out["jit"] = _summary(first, times)
    out["capacity"] = int(R.scene_capacity(scenes[0]))
    out["fragment_count"] = int(
        R.fragment_count(R.transform(converted[0]).pos_clip, converted[0].mesh.faces, (args.size, args.size))
    )
    out["coverage"] = float(img[..., 3].mean())

    # The public call (numpy scene in, numpy image out).
    if not args.jit_only:
        t0 = time.perf_counter()
        img = np.asarray(pf.render(scenes[0]))
        first = time.perf_counter() - t0
        times = []
        for i, s in enumerate(scenes[1:]):
            t0 = time.perf_counter()
            img = np.asarray(pf.render(s))
            dt = time.perf_counter() - t0
            if i >= args.warmup - 1:
                times.append(dt)
        out["render"] = _summary(first, times)
    out["rss_before_mb"] = rss_before
    out["peak_rss_mb"] = peak_rss_mb()
    out["jax"] = jax.__version__
    out["x64"] = bool(jax.config.jax_enable_x64)
    out["dtype"] = str(img.dtype)
    return out


def work_llvmpipe(args):
    from phongfit.gl import GLRenderer

    scene = make_scene(args.subdivisions, args.size)
    n = args.warmup + args.frames
    scenes = [scene.replace(camera={"eye": e.tolist()}) for e in eyes(scene, n)]
    rss_before = current_rss_mb()
    gl = GLRenderer()
    t0 = time.perf_counter()
    img = gl.render(scenes[0])
    first = time.perf_counter() - t0
    times = []
    for i, s in enumerate(scenes[1:]):
        t0 = time.perf_counter()
        img = gl.render(s)
        dt = time.perf_counter() - t0
        if i >= args.warmup - 1:
            times.append(dt)
    out = {"triangles": int(scene.mesh.faces.shape[0]), "size": args.size, "gl": _summary(first, times)}
    out["info"] = gl.info
    out["coverage"] = float(img[..., 3].mean())
    out["rss_before_mb"] = rss_before
    out["peak_rss_mb"] = peak_rss_mb()
    out["LP_NUM_THREADS"] = os.environ.get("LP_NUM_THREADS", f"unset (default: {os.cpu_count()} = cores)")
    gl.close()
    return out


def run_jaxrenderer(python, subdivisions, size, frames, timeout):
    """jaxrenderer in its own venv: write the mesh and the eyes, run the driver."""
    scene = make_scene(subdivisions, size)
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


def run_worker(kind, subdivisions, size, frames, warmup, extra=(), pythonpath=None):
    cmd = [sys.executable, __file__, "--worker", kind, "--subdivisions", str(subdivisions), "--size", str(size),
           "--frames", str(frames), "--warmup", str(warmup), *extra]
    env = dict(os.environ, PYTHONPATH=pythonpath) if pythonpath else None
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]}
    return json.loads(p.stdout.strip().splitlines()[-1])


# -- the report --------------------------------------------------------------------


def machine():
    cpu = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for mod in ("jax", "jaxlib", "numpy", "moderngl"):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            versions[mod] = None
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


def write_docs(res):
    rows = []
    for r in res["sizes"]:
        pf_, gl, jr = r.get("phongfit", {}), r.get("llvmpipe", {}), r.get("jaxrenderer", {})
        pf_ms = pf_.get("jit", {}).get("median_ms")
        pr_ms = pf_.get("render", {}).get("median_ms")
        gl_ms = gl.get("gl", {}).get("median_ms")
        jr_ms = jr.get("median_ms")
        base_ms = r.get("phongfit_baseline", {}).get("jit", {}).get("median_ms")
        rows.append(
            f"| {r['subdivisions']} | {r['triangles']} | {_fmt(pf_ms, '.1f')} | {_fmt(pr_ms, '.1f')} | "
            f"{_fmt(base_ms, '.1f')} | "
            f"{_fmt(pf_.get('jit', {}).get('compile_s'), '.1f')} | {_fmt(pf_.get('peak_rss_mb'), '.0f')} | "
            f"{_fmt(gl_ms, '.1f')} | {_fmt(gl.get('peak_rss_mb'), '.0f')} | "
            f"{_fmt(pf_ms / gl_ms if pf_ms and gl_ms else None, '.1f')} | "
            f"{_fmt(jr_ms, '.0f') if jr_ms else jr.get('note', jr.get('error', '–'))} | "
            f"{_fmt(jr_ms / pf_ms if jr_ms and pf_ms else None, '.0f')} |"
        )
    m = res["machine"]
    big = res.get("big")
    lines = [
        "# Performance",
        "",
        "Frame times of `phongfit.render` against Mesa's llvmpipe (the project's GLSL shaders",
        "through moderngl) and jaxrenderer 0.3.2, on the CPU, measured by",
        "`experiments/bench_render.py` (generated file: rerun the script to update it).",
        "",
        f"Scene: unit icosphere, Phong shading, one point light, {res['size']}x{res['size']} pixels,",
        "the eye moved by 0.01 rad every frame. A frame is: transform, rasterize, shade and read the",
        "image back into numpy. Times are medians of "
        f"{res['frames']} frames after {res['warmup']} warm-up frames; compile = first call minus the median;",
        "peak MB = the peak resident memory (ru_maxrss) of a fresh process that rendered only that",
        "configuration (Python and the library included).",
        "",
        "| subdiv | triangles | phongfit ms (jit) | phongfit ms (pf.render) | before ms (jit) | compile s | "
        "phongfit peak MB | llvmpipe ms | llvmpipe peak MB | phongfit / llvmpipe | jaxrenderer ms | "
        "jaxrenderer / phongfit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "- *jit*: `pf.render` on scenes converted to JAX arrays before timing: clip-space transform,",
        "  visibility (float64 edge functions), then one compiled call for barycentrics, Phong shading",
        "  and the image, read back with `np.asarray`. *pf.render*: the same call on the numpy scene",
        "  (`scene.replace` output), which also converts the scene to JAX arrays.",
        "- *before*: the same (jit) frame with the rasterizer as it was before the tiled visibility pass",
        f"  ({res.get('baseline') or 'not measured in this run'}).",
        "- llvmpipe: `phongfit.gl.GLRenderer().render(scene)`: uniforms, clear, draw, float32 readback;",
        f"  {res['llvmpipe_info'].get('renderer')}, LP_NUM_THREADS {res['lp_num_threads']}.",
        "- jaxrenderer: the same mesh, camera, light and material through a custom Phong point-light",
        "  `Shader` on its `renderer.render` pipeline (jax 0.4.13); it tests every pixel against every",
        "  triangle, so its cost grows with pixels times triangles. Sizes it could not finish in time",
        "  are marked; see `jaxrenderer_driver.py` for what differs.",
        "",
    ]
    if big:
        b = big.get("phongfit", {})
        lines += [
            "## Scaling",
            "",
            f"{big['size']}x{big['size']} pixels, icosphere subdivisions {big['subdivisions']} "
            f"({big['triangles']} triangles), same scene: "
            + (
                f"{_fmt(b.get('jit', {}).get('median_ms'), '.0f')} ms a frame (jit), compile "
                f"{_fmt(b.get('jit', {}).get('compile_s'), '.1f')} s, peak resident memory "
                f"{_fmt(b.get('peak_rss_mb'), '.0f')} MB ({_fmt(b.get('peak_rss_mb', 0) / 1024, '.2f')} GiB; "
                f"{_fmt(b.get('rss_before_mb'), '.0f')} MB before the first frame), "
                f"{b.get('fragment_count')} candidate fragments (capacity {b.get('capacity')})."
                if "jit" in b
                else f"failed: {b.get('error')}"
            ),
            "",
        ]
    lines += [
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
        ("phongfit (jit)", lambda r: r.get("phongfit", {}).get("jit", {}).get("median_ms")),
        ("phongfit (pf.render)", lambda r: r.get("phongfit", {}).get("render", {}).get("median_ms")),
        ("phongfit before (jit)", lambda r: r.get("phongfit_baseline", {}).get("jit", {}).get("median_ms")),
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
    ap.add_argument("--quick", action="store_true", help="sizes 3 and 5, 5 frames, no jaxrenderer, no big scene")
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 5, 6], help="icosphere subdivisions")
    ap.add_argument("--size", type=int, default=512, help="image width = height")
    ap.add_argument("--frames", type=int, default=9, help="timed frames (median)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed frames after the first call")
    ap.add_argument("--jaxrenderer-python", default="/tmp/jaxrenderer-venv/bin/python",
                    help="python of a venv with jaxrenderer==0.3.2 jax==0.4.13 jaxlib==0.4.13")
    ap.add_argument("--jaxrenderer-frames", type=int, default=2)
    ap.add_argument("--jaxrenderer-max-frame-s", type=float, default=60.0,
                    help="try a bigger mesh only if its predicted frame time (pixels x triangles) is below this")
    ap.add_argument("--no-jaxrenderer", action="store_true")
    ap.add_argument("--big", type=int, nargs=2, default=[7, 1024], metavar=("SUBDIV", "SIZE"),
                    help="the scaling check (default: 327680 triangles at 1024x1024)")
    ap.add_argument("--no-big", action="store_true")
    ap.add_argument("--baseline", metavar="DIR",
                    help="also time the phongfit package found in DIR (PYTHONPATH), e.g. an older version")
    ap.add_argument("--baseline-label", default="git HEAD b7e6ea8's phongfit/_raster.py")
    ap.add_argument("--no-docs", action="store_true", help="do not write docs/performance.md and the figure")
    ap.add_argument("--worker", choices=["phongfit", "llvmpipe"], help=argparse.SUPPRESS)
    ap.add_argument("--subdivisions", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--jit-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        work = work_phongfit if args.worker == "phongfit" else work_llvmpipe
        print(json.dumps(work(args)))
        return

    if args.quick:
        args.sizes, args.frames = [3, 5], 5
        args.no_jaxrenderer = args.no_big = True
    command = "python experiments/bench_render.py " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {
        "machine": machine(),
        "size": args.size,
        "frames": args.frames,
        "warmup": args.warmup,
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
        row["phongfit"] = run_worker("phongfit", k, args.size, args.frames, args.warmup)
        if args.baseline:
            row["phongfit_baseline"] = run_worker("phongfit", k, args.size, args.frames, args.warmup,
                                                  ["--jit-only"], pythonpath=args.baseline)
        row["llvmpipe"] = run_worker("llvmpipe", k, args.size, args.frames, args.warmup)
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
        print(json.dumps({k: {n: v.get("jit", v.get("gl", v)).get("median_ms") if isinstance(v, dict) else v
                              for n, v in row.items()}}), file=sys.stderr)
    info = next((r["llvmpipe"].get("info") for r in res["sizes"] if "info" in r["llvmpipe"]), {})
    res["llvmpipe_info"] = info or {}
    if not args.no_big:
        k, size = args.big
        res["big"] = {"subdivisions": k, "size": size, "triangles": TRIANGLES[k],
                      "phongfit": run_worker("phongfit", k, size, 3, 1, ["--jit-only"])}
    res["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "results.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {OUT / 'results.json'}", file=sys.stderr)
    if not args.no_docs:
        write_docs(res)
        plot(res)
        print(f"wrote {DOC} and {FIG}", file=sys.stderr)


if __name__ == "__main__":
    main()
