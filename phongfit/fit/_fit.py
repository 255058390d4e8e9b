r"""`fit(scene, target, free=...)`: validate, prepare, compile (cached), solve, report."""

import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._render import check_dtype, to_device
from .._scene import Scene, SceneError
from ._model import model_image, prepare_many, scene_item, stack_scenes
from ._params import (
    COLOURS,
    FitError,
    FreeSet,
    LightColours,
    Params,
    default_free,
    lights_list,
    material_dict,
    parse_free,
)
from ._progress import REPORTERS
from ._report import FitResult, jsonable, param_error, statistics, verdict
from ._solve import PROGRAMS, SOLVERS, program, shape_key


def _default_tols(dtype):
    if np.dtype(dtype) == np.float64:
        return 1e-8, 1e-10
    return 1e-5, 1e-7


def _as_list(x, what: str, n: int | None = None) -> list:
    if isinstance(x, (list, tuple)):
        return list(x)
    return [x] * (n or 1)


def _check_options(scenes, targets, masks, solver, dtype, max_steps, rtol, atol, saturation, progress):
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise FitError("scene: expected a phongfit Scene (or a list of them)")
    if len(targets) != len(scenes):
        raise FitError(f"target: {len(scenes)} scene(s) but {len(targets)} target(s)")
    if len(masks) != len(scenes):
        raise FitError(f"mask: {len(scenes)} scene(s) but {len(masks)} mask(s)")
    if not isinstance(solver, str) or solver not in SOLVERS:
        raise FitError(f"solver: unknown value {solver!r} (expected one of: {', '.join(SOLVERS)})")
    try:
        dt = check_dtype(dtype)
    except SceneError as err:
        raise FitError(str(err)) from None
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise FitError(f"max_steps: expected an integer >= 1, got {max_steps!r}")
    for name, v in (("rtol", rtol), ("atol", atol)):
        if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise FitError(f"{name}: expected a finite number >= 0, got {v!r}")
    if saturation is not None and not (
        isinstance(saturation, (int, float, np.integer, np.floating)) and not isinstance(saturation, bool)
        and np.isfinite(saturation) and saturation > 0
    ):
        raise FitError(f"saturation: expected a finite number > 0 (or None), got {saturation!r}")
    if progress is not None and not callable(progress):
        raise FitError(f"progress: expected a callable, got {type(progress).__name__}")
    return dt


def _truth_vector(fs: FreeSet, truth, scene: Scene, base: Params) -> np.ndarray | None:
    """The ground truth as a free vector (for `param_error`)."""
    if truth is None:
        return None
    if isinstance(truth, Scene):
        d = truth.to_dict()
        mat, lights = d["material"], d["lights"]
    elif isinstance(truth, dict):
        mat = dict(truth)
        lights = mat.pop("lights", None)
    else:
        raise FitError(f"truth: expected a material dict or a Scene, got {type(truth).__name__}")
    unknown = set(mat) - {"rho_a", "rho_d", "rho_s", "shininess", "bsdf"}
    if unknown:
        raise FitError(f"truth: unknown key {sorted(unknown)[0]!r} (expected rho_a, rho_d, rho_s, shininess, lights)")
    try:
        t = Params(
            *(np.broadcast_to(np.asarray(mat.get(k, getattr(base, k)), np.float64), np.shape(getattr(base, k)))
              for k in ("rho_a", "rho_d", "rho_s", "shininess")),
            tuple(
                LightColours(*(np.asarray((lights[i] if lights else {}).get(k, getattr(l, k)), np.float64) for k in COLOURS))
                for i, l in enumerate(base.lights)
            ),
        )
    except (ValueError, TypeError, IndexError) as err:
        raise FitError(f"truth: cannot be read as the scene's material ({err})") from None
    return np.asarray(fs.ravel(t, np)[0], np.float64)


class _Clock:
    """Host-side times of each iteration, for a fit that asked for live progress."""

    def __init__(self, progress):
        self.progress = progress
        self.t0 = time.perf_counter()
        self.times: list[float] = []
        self.error: BaseException | None = None

    def __call__(self, step: int, rmse: float) -> None:
        t = time.perf_counter() - self.t0
        self.times.append(t)
        if self.error is None:
            try:
                self.progress({"iteration": step, "t": t, "rmse": rmse})
            except Exception as err:  # noqa: BLE001 -- re-raised after the solve
                self.error = err


def fit(
    scene: Scene | Sequence[Scene],
    target,
    *,
    free=None,
    solver: str = "varpro",
    mask=None,
    dtype=None,
    truth=None,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    saturation: float | None = None,
    progress: Callable[[dict], None] | None = None,
) -> FitResult:
    r"""Fit the scene's material (and optionally its lights' colours) to a target image.

    **Arguments:**

    - `scene`: the scene (geometry, camera, lights, shading); its material is the start.
      A list of scenes with a list of targets fits one material to all jointly;
      scenes that share their geometry object, camera and options (photographs of
      one object under many lights, `load_photometric_stereo`) are rasterized once,
      and scenes of one static shape are solved as one stacked batch.
    - `target`: `(H, W, 3)` or `(H, W, 4)` linear RGB(A), top row first, the camera's size.
      Pixels that are not finite, whose alpha is below 1, that `mask` leaves out, that are
      saturated (any channel >= `saturation`, when given) or that the model does not
      cover are left out and counted in `result.pixels`.
    - `free`: names among `rho_a`, `rho_d`, `rho_s`, `shininess`, `L_a`, `L_d`, `L_s`
      (every light's) and `lights[i].L_a` etc. Combinations that only enter as a
      product are refused with `FitError`. Default: the parameters of the
      components the scenes have (`rho_a` when some light has an `L_a`, `rho_d`,
      `rho_s` and `shininess`).
    - `solver`: `"varpro"` (default), `"lm"`, `"gauss_newton"`, `"dogleg"`, `"bfgs"`.
    - `mask`: `(H, W)` booleans, True where the pixel is fitted (a list for joint fits).
    - `dtype`: float32 or float64 (default: JAX's).
    - `truth`: a material dict (with an optional `"lights"` list) or a `Scene`: adds
      `param_error` (max relative error over the free parameters) to the history.
    - `max_steps`, `rtol`, `atol`: the solver's limits (defaults depend on the dtype).
    - `progress`: called with `{"iteration", "t", "rmse"}` after each iteration (the
      program then reports to the host, and the history's times are measured).

    **Returns:** a `FitResult`.
    """
    # -- validate
    scenes = list(scene) if isinstance(scene, (list, tuple)) else [scene]
    if isinstance(target, (list, tuple)) and not isinstance(scene, (list, tuple)):
        raise FitError("target: a list of targets needs a list of scenes (one per target)")
    targets = _as_list(target, "target")
    masks = list(mask) if isinstance(mask, (list, tuple)) else [mask] * len(scenes)
    dtype = _check_options(scenes, targets, masks, solver, dtype, max_steps, rtol, atol, saturation, progress)
    fs = parse_free(default_free(scenes) if free is None else free, scenes)
    if solver == "varpro" and fs.num_linear > 10:
        raise FitError(
            f"free: {fs.num_linear} linear unknowns are too many for the varpro solver's exact "
            "non-negative solve (at most 10); use solver='lm'"
        )
    d_rtol, d_atol = _default_tols(dtype)
    rtol = d_rtol if rtol is None else float(rtol)
    atol = d_atol if atol is None else float(atol)

    # -- prepare: scenes that share their geometry are rasterized once; scenes of one
    # static shape are stacked, so that the program does not grow with their number.
    t0 = time.perf_counter()
    whats = ["target"] if len(scenes) == 1 else [f"target[{i}]" for i in range(len(scenes))]
    prepared = prepare_many(scenes, targets, masks, dtype=dtype, saturation=saturation, whats=whats)
    for what, (_, counts, _) in zip(whats, prepared):
        if counts["used"] == 0:
            raise FitError(f"{what}: no pixel is left to fit ({counts})")
    data, where = stack_scenes([p[0] for p in prepared])
    pixels = [p[1] for p in prepared]
    used_maps = [p[2] for p in prepared]
    del prepared
    jax.block_until_ready(data)
    raster_seconds = time.perf_counter() - t0
    if sum(c["used"] for c in pixels) * 3 <= fs.size:
        raise FitError(f"target: {sum(c['used'] for c in pixels)} pixels are too few for {fs.size} unknowns")
    start = Params.of_scene(scenes[0])
    base = jax.tree.map(lambda x: to_device(x, dtype), start)
    v0_np = np.asarray(fs.ravel(start, np)[0], np.float64)
    # Log-space solvers cannot start at 0.
    v0 = to_device(np.maximum(v0_np, 1e-3), dtype)
    truth_v = _truth_vector(fs, truth, scenes[0], start)

    # -- compile (cached)
    live = progress is not None
    key = (fs, solver, rtol, atol, max_steps, live, shape_key((data, base, v0)))
    args = (data, base, v0) + ((jnp.asarray(0, jnp.int32),) if live else ())

    def build():
        run = jax.jit(program(fs, solver, rtol, atol, max_steps, live)).lower(*args).compile()
        stats = jax.jit(lambda v, b, d: statistics(fs, v, b, d)).lower(v0, base, data).compile()
        return run, stats

    (compiled, stats), compile_seconds = PROGRAMS.get(key, build)

    # -- solve
    clock = _Clock(progress) if live else None
    token = REPORTERS.open(clock) if live else None
    try:
        ts = time.perf_counter()
        if clock is not None:
            clock.t0 = ts
        out = compiled(data, base, v0, jnp.asarray(token, jnp.int32)) if live else compiled(data, base, v0)
        v, n_iter, code, at_bound, (hist_v, hist_r), profile = jax.device_get(out)
        if live:
            jax.effects_barrier()
        fit_seconds = time.perf_counter() - ts
    finally:
        if token is not None:
            REPORTERS.close(token)
    if clock is not None and clock.error is not None:
        raise clock.error

    # -- report
    return _report(
        fs, scenes, data, where, used_maps, pixels, base, start, stats, solver, dtype, max_steps,
        v, int(n_iter), int(code), bool(at_bound), hist_v, hist_r, clock, truth_v,
        fit_seconds, compile_seconds, raster_seconds, v0_np, profile,
    )


def _report(fs, scenes, data, where, used_maps, pixels, base, start, stats, solver, dtype, max_steps,
            v, n_iter, code, at_bound, hist_v, hist_r, clock, truth_v,
            fit_seconds, compile_seconds, raster_seconds, v0_np, profile) -> FitResult:
    v = np.asarray(v, np.float64)
    _, unravel = fs.ravel(start, np)
    n_hist = min(n_iter, len(hist_r))
    if clock is not None and len(clock.times) >= n_hist:
        times, timing = clock.times[:n_hist], "measured"
    else:
        times, timing = [fit_seconds * (i + 1) / max(n_hist, 1) for i in range(n_hist)], "interpolated"
    history = []
    for i in range(n_hist):
        vi = np.asarray(hist_v[i], np.float64)
        entry = {"t": times[i], "rmse": float(hist_r[i]), "material": material_dict(unravel(vi))}
        if fs.lights_free:
            entry["lights"] = fs.values(vi)
        if truth_v is not None:
            entry["param_error"] = param_error(vi, truth_v)
        history.append(entry)

    st = jax.device_get(stats(to_device(v, dtype), base, data))
    se = np.asarray(st[0], np.float64)
    rmse = float(np.sqrt(np.float64(st[1]) / np.float64(st[2])))
    converged, reason, warnings = verdict(fs, v, st, code, at_bound, profile, max_steps, dtype)
    fitted = unravel(v)
    own = not fs.lights_free

    def model_fn(i):
        return lambda: model_image(scene_item(data, where[i]), used_maps[i], scenes[i].background, jax.tree.map(
            lambda x: jnp.asarray(x, dtype), fitted), own)

    return FitResult(
        material=material_dict(fitted),
        converged=bool(converged),
        reason=reason,
        iterations=n_iter,
        fit_seconds=fit_seconds,
        compile_seconds=compile_seconds,
        raster_seconds=raster_seconds,
        rmse=float(rmse),
        history=history,
        history_timing=timing,
        standard_errors=jsonable(fs.values(se)),
        warnings=warnings,
        pixels=pixels,
        solver=solver,
        free=fs.names(),
        dtype=str(np.dtype(dtype)),
        start=material_dict(unravel(v0_np)),
        lights=lights_list(fitted) if fs.lights_free else None,
        truth=None if truth_v is None else jsonable(fs.values(truth_v)),
        param_error=None if truth_v is None else param_error(v, truth_v),
        _model=[model_fn(i) for i in range(len(scenes))],
    )
