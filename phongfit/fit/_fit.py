r"""`fit(scene, target, free=...)`: validate and prepare (`setup`), compile (cached,
`compile_program`), solve (`solve`), report (`report`).

The stages are separate so that `fit_many` runs the same lines for each job and
vmaps only the solve (`_batch`): a `Prepared` job holds everything that a solve
and its report need, and its `key` is everything static about its program.
"""

import dataclasses
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float, Float64

from .._cache import compile_lowered, load_or_compile, wait_compiled
from .._prepare import check_dtype, to_device
from .._scene import SceneError
from .._scene_io import Scene
from .._typing import AnyMask, AnyTarget, Leaf, Mask, Target
from ._model import direct_data_spec, model_image, on_host, prepare, prepare_many, scene_item, stack_scenes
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
from ._report import FitResult, jsonable, param_error, statistics, summary, verdict
from ._solve import PROGRAMS, SOLVERS, program, shape_key
from ._texnormal import split_free
from ._textured import check_tolerances, fit_textured, is_texture_fit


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
    for s in scenes:
        if s.material.textures:
            name = next(iter(s.material.textures))
            raise FitError(f"material.{name}: a texture is fitted by the textured path (pf.fit, fit_many: one job at a time), not by a stacked solve")
    for name in ("rho_d", "rho_s", "shininess"):
        if any(np.ndim(getattr(s.material, name)) >= 2 for s in scenes if name not in s.material.textures):
            raise FitError(f"material.{name}: a per-pixel map is not fitted by pf.fit (pf.photometric_stereo fits maps)")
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
    check_tolerances(rtol, atol)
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
    return np.asarray(fs.vector(t), np.float64)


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


MATERIAL = ("rho_a", "rho_d", "rho_s", "shininess")


@dataclasses.dataclass
class Prepared:
    """One fit, validated and prepared: what its solve and its report need.

    `key` is everything static about its program (free set, solver, tolerances, step
    limit and the shapes of `(data, base, v0)`): fits with equal keys can share one
    compiled program, and `fit_many` solves them together.
    """

    fs: FreeSet
    solver: str
    dtype: np.dtype
    rtol: float
    atol: float
    max_steps: int
    scenes: list
    data: tuple  # SceneData, and SceneBatch for scenes stacked (`_model.stack_scenes`)
    where: list  # per scene, its place in `data` (`_model.scene_item`)
    pixels: list
    used_maps: list
    start: Params
    base: Params
    # the free vector (P values), on the device (or the host, `host=True`)
    v0: Float[Leaf, "P"]  # noqa: F821 -- a shape, not a name
    v0_np: Float64[np.ndarray, "P"]  # noqa: F821
    truth_v: Float[np.ndarray, "P"] | None  # noqa: F821
    raster_seconds: float
    # seconds `setup` spent tracing the solve ahead (`_Ahead`): compile time
    ahead_seconds: float = 0.0

    @property
    def key(self) -> tuple:
        key = self.__dict__.get("_key")
        if key is None:
            key = program_key(self.fs, self.solver, self.rtol, self.atol, self.max_steps, self.args)
            self.__dict__["_key"] = key
        return key

    @property
    def args(self) -> tuple:
        return self.data, self.base, self.v0


def program_key(fs: FreeSet, solver: str, rtol: float, atol: float, max_steps: int, args) -> tuple:
    """Everything static about a solve's program (`Prepared.key`): `args` is
    `(data, base, v0)`, arrays or their shapes."""
    return (fs, solver, rtol, atol, max_steps, shape_key(args))


@dataclasses.dataclass
class _Ahead:
    """A solve compiled ahead by `setup`, from its data's shapes (`direct_data_spec`)
    once the coverage is known: it compiles on phongfit's compile thread while the
    factors compile and run on the caller's (the cold README job: 0.90x the time
    before, paired; docs/latency.md). Its program is `compile_program`'s for the fit's `Prepared`, which
    then finds it in `PROGRAMS`; one whose shapes turn out otherwise is not used."""

    fs: FreeSet
    solver: str
    rtol: float
    atol: float
    max_steps: int
    base: Params
    v0: jax.Array
    scene: Scene
    dtype: np.dtype
    seconds: float = 0.0

    def __call__(self, i: int, n: int) -> None:
        self.data = (direct_data_spec(self.scene, n, self.dtype),)
        self.seconds += compile_program(self, background=True)[1]  # (0 when found in PROGRAMS)

    @property
    def key(self) -> tuple:
        return program_key(self.fs, self.solver, self.rtol, self.atol, self.max_steps, self.args)

    @property
    def args(self) -> tuple:
        return self.data, self.base, self.v0


def setup(
    scene: Scene | Sequence[Scene],
    target,
    *,
    # The options as given (fit_many passes a job file's values): `_check_options`
    # refuses a wrong type with FitError's one line.
    free=None,
    solver="varpro",
    mask=None,
    dtype=None,
    truth=None,
    max_steps=200,
    rtol=None,
    atol=None,
    saturation=None,
    progress=None,
    factors=None,
    host: bool = False,
) -> Prepared:
    """Validate a fit's arguments (as `fit` takes them) and prepare its model.

    `factors`: per scene, its `_model.point_factors` when already computed (or None:
    scenes that share their geometry are then rasterized once, `_model.prepare_many`,
    and scenes of one static shape stacked into a `SceneBatch`, so that the program
    does not grow with their number). `host`: keep the arrays in numpy (for a caller
    that stacks many fits first; the scenes are then not stacked).
    Raises `FitError` with one line for a fit that cannot be set up.
    """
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
    start = Params.of_scene(scenes[0])
    put = on_host if host else to_device
    base = jax.tree.map(lambda x: put(x, dtype), start)
    v0_np = np.asarray(fs.vector(start), np.float64)
    # Log-space solvers cannot start at 0.
    v0 = put(np.maximum(v0_np, 1e-3), dtype)
    ahead = None
    if factors is None and not host and progress is None and len(scenes) == 1:
        ahead = _Ahead(fs, solver, rtol, atol, max_steps, base, v0, scenes[0], np.dtype(dtype))
    t0 = time.perf_counter()
    whats = ["target"] if len(scenes) == 1 else [f"target[{i}]" for i in range(len(scenes))]
    if factors is None and not host:
        prepared = prepare_many(scenes, targets, masks, dtype=dtype, saturation=saturation, whats=whats, ahead=ahead)
    else:
        factors = [None] * len(scenes) if factors is None else list(factors)
        prepared = [
            prepare(sc, tg, mask=mk, dtype=dtype, saturation=saturation, what=what, factors=fc, host=host)
            for sc, tg, mk, fc, what in zip(scenes, targets, masks, factors, whats)
        ]
    for what, (_, counts, _) in zip(whats, prepared):
        if counts["used"] == 0:
            raise FitError(f"{what}: no pixel is left to fit ({counts})")
    pixels = [p[1] for p in prepared]
    used_maps = [p[2] for p in prepared]
    if host:
        data, where = tuple(p[0] for p in prepared), [(i, None) for i in range(len(prepared))]
    else:
        data, where = stack_scenes([p[0] for p in prepared])
        data = tuple(data)
        jax.block_until_ready(data)
    del prepared
    ahead_seconds = 0.0 if ahead is None else ahead.seconds
    raster_seconds = time.perf_counter() - t0 - ahead_seconds
    if sum(c["used"] for c in pixels) * 3 <= fs.size:
        raise FitError(f"target: {sum(c['used'] for c in pixels)} pixels are too few for {fs.size} unknowns")
    truth_v = _truth_vector(fs, truth, scenes[0], start)
    return Prepared(fs, solver, dtype, rtol, atol, max_steps, scenes, data, where, pixels, used_maps,
                    start, base, v0, v0_np, truth_v, raster_seconds, ahead_seconds)


def compile_program(p: Prepared | _Ahead, live: bool = False, args=None, wrap=None, tag=(), background: bool = False):
    """The compiled solve and statistics of `p`'s key, built on first use (cached).

    `wrap` (e.g. `jax.vmap`) transforms both functions before they are compiled for
    `args` (`(data, base, v0)`, default `p.args`); `tag` tells such programs apart
    in the cache. `background`: the solve compiles on phongfit's compile thread
    (its first call waits: `_cache.wait_compiled`), as the statistics always do.

    **Returns:** `((solve, stats), seconds spent compiling now)`.
    """
    fs = p.fs
    args = p.args if args is None else args
    wrap = (lambda f: f) if wrap is None else wrap
    run_args = args + ((jnp.asarray(0, jnp.int32),) if live else ())

    def build():
        data, base, v0 = args
        run = jax.jit(wrap(program(fs, p.solver, p.rtol, p.atol, p.max_steps, live)))
        stats = jax.jit(wrap(lambda v, b, d: statistics(fs, v, b, d)))
        if live:  # host callbacks: not kept between processes
            return compile_lowered(run.lower(*run_args)), compile_lowered(stats.lower(v0, base, data))
        name = ("phongfit.fit.compile_program", p.key, tuple(tag))
        if background:  # the solve on the compile thread, the statistics beside it (not queued behind)
            run_program = load_or_compile(name + ("run",), run, run_args, background=True)
            return run_program, load_or_compile(name + ("stats",), stats, (v0, base, data), background="side")
        # the statistics compile on phongfit's compile thread while the solve compiles here
        stats_program = load_or_compile(name + ("stats",), stats, (v0, base, data), background=True)
        return load_or_compile(name + ("run",), run, run_args), stats_program

    return PROGRAMS.get(p.key + (live,) + tuple(tag), build)


def solve(compiled, args, token=None):
    """Run a compiled solve on `args`; the outputs on the host, and the seconds taken."""
    ts = time.perf_counter()
    out = compiled(*args, jnp.asarray(token, jnp.int32)) if token is not None else compiled(*args)
    out = jax.device_get(out)
    if token is not None:
        jax.effects_barrier()
    return out, time.perf_counter() - ts


def fit(
    scene: Scene | Sequence[Scene],
    target: Target | Sequence[AnyTarget],
    *,
    free=None,
    solver: str = "varpro",
    mask: Mask | Sequence[AnyMask | None] | None = None,
    dtype=None,
    truth=None,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    saturation: float | None = None,
    progress: Callable[[dict], None] | None = None,
    texture_smoothness=None,
) -> FitResult:
    r"""Fit the scene's material (and optionally its lights' colours) to a target image.

    **Arguments:**

    - `scene`: the scene (geometry, camera, lights, shading); its material is the start.
      A list of scenes with a list of targets fits one material to all jointly.
    - `target`: `(H, W, 3)` or `(H, W, 4)` linear RGB(A), top row first, the camera's size.
      Pixels that are not finite, whose alpha is below 1, that `mask` leaves out, that are
      saturated (any channel >= `saturation`, when given) or that the model does not
      cover are left out and counted in `result.pixels`.
    - `free`: names among `rho_a`, `rho_d`, `rho_s`, `shininess`, `L_a`, `L_d`, `L_s`
      (every light's) and `lights[i].L_a` etc., and `normal_map` (the mesh's, in a
      textured fit). Combinations that only enter as a product are refused with
      `FitError`.
    - `solver`: `"varpro"` (default), `"lm"`, `"gauss_newton"`, `"dogleg"`, `"bfgs"`.
    - `mask`: `(H, W)` booleans, True where the pixel is fitted (a list for joint fits).
    - `dtype`: float32 or float64 (default: JAX's).
    - `truth`: a material dict (with an optional `"lights"` list) or a `Scene`: adds
      `param_error` (max relative error over the free parameters) to the history
      (a textured fit: to the result, and each texture's errors to `result.textures`).
    - `max_steps`, `rtol`, `atol`: the solver's limits (defaults depend on the dtype).
      A fit of `rho_s` / `shininess` textures stops when a step lowers the RSS by less
      than `rtol` of itself or `atol` of the targets' sum of squares (defaults 1e-3
      and 1e-10: the images then change by less than 1e-5 of their RMS; pass
      `atol=0` on exact, rendered targets to go on to the rounding floor).
    - `progress`: called with `{"iteration", "t", "rmse"}` after each iteration (the
      program then reports to the host, and the history's times are measured).

    A scene whose `rho_d` is a `Texture` has its texels fitted (docs/textures.md,
    "Fitting textures"; `phongfit.fit._textured`): from one view or several (a list of
    scenes sharing one texture), with the solver `"varpro"`; a textured `rho_a` beside
    it too. `texture_smoothness`: None (default: no prior; texels no view determines
    keep their start values) or a number > 0, the weight of a smoothness prior on the
    `rho_d` / `rho_a` texels (and a fitted normal map's tilts) relative to the data
    (docs/textures.md, "The smoothness prior"): texels no view determines are then
    filled from their neighbours.
    A normal-mapped mesh is fitted with the map's normals; `"normal_map"` in `free`
    fits the map's texels too, beside a `rho_d` texture (docs/textures.md, "Fitting a
    normal map"; `result.normal_map`).

    **Returns:** a `FitResult`.
    """
    scenes = list(scene) if isinstance(scene, (list, tuple)) else [scene]
    if split_free(free)[1] and not is_texture_fit(scenes):
        raise FitError("free: normal_map: the mesh's normal map is fitted beside a rho_d texture: give rho_d as a "
                       "pf.Texture (1 x 1 for one value)")
    if is_texture_fit(scenes):
        if isinstance(target, (list, tuple)) and not isinstance(scene, (list, tuple)):
            raise FitError("target: a list of targets needs a list of scenes (one per target)")
        targets = _as_list(target, "target")
        masks = list(mask) if isinstance(mask, (list, tuple)) else [mask] * len(scenes)
        if len(masks) != len(scenes):
            raise FitError(f"mask: {len(scenes)} scene(s) but {len(masks)} mask(s)")
        return fit_textured(scenes, targets, masks, free=free, solver=solver, dtype=dtype, truth=truth,
                            max_steps=max_steps, rtol=rtol, atol=atol, saturation=saturation, progress=progress,
                            texture_smoothness=texture_smoothness)
    if texture_smoothness is not None:
        raise FitError("texture_smoothness: applies to a textured fit only (a pf.Texture rho_d)")
    p = setup(scene, target, free=free, solver=solver, mask=mask, dtype=dtype, truth=truth, max_steps=max_steps,
              rtol=rtol, atol=atol, saturation=saturation, progress=progress)
    live = progress is not None
    (compiled, stats), compile_seconds = compile_program(p, live)
    # a solve compiled ahead (`_Ahead`) may still be compiling: its wait is compile time
    compile_seconds += p.ahead_seconds + wait_compiled(compiled)

    clock = _Clock(progress) if live else None
    token = REPORTERS.open(clock) if live else None
    try:
        if clock is not None:
            clock.t0 = time.perf_counter()
        out, fit_seconds = solve(compiled, p.args, token)
    finally:
        if token is not None:
            REPORTERS.close(token)
    if clock is not None and clock.error is not None:
        raise clock.error
    st = jax.device_get(stats(to_device(out[0], p.dtype), p.base, p.data))
    return report(p, out, st, fit_seconds, compile_seconds, clock)


def _material(fs: FreeSet, start: dict, v) -> dict:
    """The material at free vector `v` in the scene file's form (host side)."""
    values = fs.values(v)
    return {k: values.get(k, start[k]) for k in MATERIAL}


def report(p: Prepared, out, stats, fit_seconds: float, compile_seconds: float, clock=None, summarized=None) -> FitResult:
    """The `FitResult` of `p` from its solve's outputs `(v, iterations, code, at_bound,
    (history_v, history_rmse), profile)` and `statistics` at the solution (host
    arrays); `summarized`: its `summary`, when already made (a stack's, at once)."""
    fs, dtype, truth_v = p.fs, p.dtype, p.truth_v
    stats = summary(stats, dtype) if summarized is None else summarized
    v, n_iter, code, at_bound, (hist_v, hist_r), profile = out
    n_iter, code, at_bound = int(n_iter), int(code), bool(at_bound)
    v = np.asarray(v, np.float64)
    start = material_dict(p.start)
    n_hist = min(n_iter, len(hist_r))
    if clock is not None and len(clock.times) >= n_hist:
        times, timing = clock.times[:n_hist], "measured"
    else:
        times, timing = [fit_seconds * (i + 1) / max(n_hist, 1) for i in range(n_hist)], "interpolated"
    history = []
    for i in range(n_hist):
        vi = np.asarray(hist_v[i], np.float64)
        entry = {"t": times[i], "rmse": float(hist_r[i]), "material": _material(fs, start, vi)}
        if fs.lights_free:
            entry["lights"] = fs.values(vi)
        if truth_v is not None:
            entry["param_error"] = param_error(vi, truth_v)
        history.append(entry)

    se = np.asarray(stats[0], np.float64)
    rmse = float(np.sqrt(np.float64(stats[1]) / np.float64(stats[2])))
    converged, reason, warnings = verdict(fs, v, stats, code, at_bound, profile, p.max_steps, dtype)
    unravel = fs.ravel(p.start, np)[1] if fs.lights_free else None
    own = not fs.lights_free

    def model_fn(i):
        def image():
            fitted = fs.ravel(p.start, np)[1](v)
            params = jax.tree.map(lambda x: jnp.asarray(x, dtype), fitted)
            return model_image(scene_item(p.data, p.where[i]), p.used_maps[i], p.scenes[i].background, params, own)

        return image

    return FitResult(
        material=_material(fs, start, v),
        converged=bool(converged),
        reason=reason,
        iterations=n_iter,
        fit_seconds=fit_seconds,
        compile_seconds=compile_seconds,
        raster_seconds=p.raster_seconds,
        rmse=float(rmse),
        history=history,
        history_timing=timing,
        standard_errors=jsonable(fs.values(se)),
        warnings=warnings,
        pixels=p.pixels,
        solver=p.solver,
        free=fs.names(),
        dtype=str(np.dtype(dtype)),
        start=_material(fs, start, p.v0_np),
        lights=lights_list(unravel(v)) if unravel is not None else None,
        truth=None if truth_v is None else jsonable(fs.values(truth_v)),
        param_error=None if truth_v is None else param_error(v, truth_v),
        _model=[model_fn(i) for i in range(len(p.scenes))],
    )
