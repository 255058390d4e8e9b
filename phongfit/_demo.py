"""`phongfit demo`: render a target with a hidden material, fit it back, report.

The target comes from the most independent renderer that works here: Mitsuba 3
(its `gl_phong` BSDF, path traced) when the Mitsuba bridge loads, else the GLSL
reference shaders, else phongfit itself; the demo says which.
"""

import json
import os
import time

import numpy as np

from ._atomic import atomic_path, together

HIDDEN = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 40.0}
MITSUBA_SPP = 64


def _target(scene, hidden, console):
    """(backend name, fitting scene, target image, note)."""
    shown = scene.replace(material=hidden)
    try:
        import phongfit.mitsuba as pfm

        pfm.require_mitsuba()
        # Mitsuba's point lights fall off as 1/d^2: the fitting scene says so too,
        # with the light's colours scaled by d^2 at the object's centre so that the
        # image is as bright as the default scene's.
        lights = scene.to_dict()["lights"]
        for light in lights:
            if light["type"] == "point":
                d2 = float(np.sum(np.square(light["position"])))
                light["attenuation"] = [0, 0, 1]
                for k in ("L_d", "L_s"):
                    light[k] = [c * d2 for c in light[k]]
        fit_scene = scene.replace(lights=lights)
        img = pfm.render_mitsuba(fit_scene.replace(material=hidden), spp=MITSUBA_SPP, bsdf="gl_phong")
        note = (f"Mitsuba 3, gl_phong BSDF, {MITSUBA_SPP} spp (point light 1/d^2; partly covered "
                "silhouette pixels left out)")
        return "mitsuba", fit_scene, np.asarray(img, np.float64), note
    except Exception as err:  # noqa: BLE001
        console.print(f"[dim]Mitsuba target unavailable ({str(err).splitlines()[0][:120]}); trying GLSL[/dim]")
    try:
        from phongfit.gl import render_glsl

        img = render_glsl(shown)
        return "glsl", scene, np.asarray(img, np.float64), "the GLSL reference shaders (float32 framebuffer)"
    except Exception as err:  # noqa: BLE001
        console.print(f"[dim]GLSL target unavailable ({str(err).splitlines()[0][:120]}); using phongfit[/dim]")
    import phongfit as pf

    return "phongfit", scene, np.asarray(pf.render(shown), np.float64), "phongfit's own renderer (JAX)"


def _fmt(v):
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return f"{v:.4g}"


def run_demo(out_dir: str | None = None) -> int:
    """Run the demo; write report.png, result.json and target.npy into `out_dir`
    (default `phongfit-demo/`). **Returns:** the exit status. Needs the `demo`
    extra (matplotlib for the report, rich for the tables)."""
    from ._optional import check

    for module in ("matplotlib", "rich"):
        check(module, "the demo", "demo")
    from rich.console import Console
    from rich.table import Table

    from ._fitplot import plot_fit_report
    from ._scene_io import default_scene
    from .fit import fit

    console = Console()
    out_dir = os.path.abspath(out_dir or "phongfit-demo")
    os.makedirs(out_dir, exist_ok=True)
    t_all = time.perf_counter()
    scene = default_scene()
    console.print(f"[bold]phongfit demo[/bold]: the built-in blob, {scene.camera.width}x{scene.camera.height}, "
                  f"{scene.shading} shading")
    t0 = time.perf_counter()
    backend, fit_scene, target, note = _target(scene, HIDDEN, console)
    t_target = time.perf_counter() - t0
    console.print(f"target rendered by {note} in {t_target:.1f} s")
    start = fit_scene.to_dict()["material"]
    with console.status("fitting rho_a, rho_d, rho_s, shininess (varpro)..."):
        result = fit(fit_scene, target, truth=HIDDEN)

    table = Table(title=f"true vs recovered (target: {backend})")
    for col in ("parameter", "true", "start", "recovered", "std. error", "rel. error"):
        table.add_column(col, justify="right" if col != "parameter" else "left")
    for k in result.free:
        got, want = result.material[k], HIDDEN[k]
        err = float(np.max(np.abs(np.asarray(got) - want) / abs(want)))
        se = result.standard_errors.get(k)
        table.add_row(k, _fmt(want), _fmt(start[k]), _fmt(got), "-" if se is None else _fmt(se), f"{err:.2e}")
    console.print(table)
    console.print(
        f"converged: {result.converged} ({result.reason}), {result.iterations} iterations; "
        f"fit {result.fit_seconds * 1e3:.1f} ms after compile ({result.compile_seconds:.1f} s), "
        f"rasterization and precomputation {result.raster_seconds:.2f} s; image RMSE {result.rmse:.3g} "
        f"over {result.pixels[0]['used']} pixels"
    )
    for w in result.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")
    d = result.to_dict()
    d["demo"] = {"target_backend": backend, "target_note": note, "hidden_material": HIDDEN,
                 "target_seconds": t_target}
    with together():  # the three files, or none
        report = plot_fit_report(fit_scene, target, result, os.path.join(out_dir, "report.png"),
                                 title=f"target: {note}")
        with atomic_path(os.path.join(out_dir, "result.json")) as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(d, f, indent=2, allow_nan=False)
        with atomic_path(os.path.join(out_dir, "target.npy"), ".npy") as tmp:
            np.save(tmp, target.astype(np.float32))
    console.print(f"wrote {report}, result.json and target.npy in {out_dir}/ "
                  f"(total {time.perf_counter() - t_all:.1f} s)")
    return 0
