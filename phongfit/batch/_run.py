"""Jobs to result lines in one process: load, prepare, stack by static shape, solve.

The jobs are taken `batch_size` at a time (a chunk). A chunk's jobs are loaded, the
scenes among them that differ only in their lights are rasterized together
(`fit._batch.shared_factors`), each is set up as `fit` sets it up, and those with
one static shape are solved as one stack (`fit._batch.launch_batch`). A job whose
material has a texture, or whose free parameters name the mesh's normal map, is
fitted alone, as `pf.fit` fits it (`fit._textured`: sparse solves on the host, no
stack), in the process that runs its chunk; its result line holds the fitted
textures inline (`FitResult.to_dict()`: nested lists, image order; a fitted normal
map as `"normal_map"`) and `"batch": {"size": 1, "devices": 1, "mode": "host"}`. The solve of
a chunk is dispatched before the results of the previous chunk are reported, so
that the host's work (loading, preparing, reporting) overlaps the device's, and
the next chunk's light factors are dispatched before the previous chunk is
reported.
"""

import itertools
import json


def _bad_input() -> tuple:
    """The errors that mean a bad job (its files or options): reported as their
    message; anything else is reported as unexpected, with its type."""
    from .._files import InputFileError
    from .._optional import MissingExtra
    from .._scene import SceneError
    from ..fit._params import FitError
    from ..io import ImageError, MeshFileError
    from ._errors import ExecutorError
    from ._jobs import JobError

    return (FitError, SceneError, ImageError, MeshFileError, JobError, InputFileError, MissingExtra, ExecutorError)


def one_line(err: BaseException) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    text = " ".join(lines) if lines else type(err).__name__
    if not isinstance(err, _bad_input()):
        text = f"unexpected {type(err).__name__}: {text}"
    return text


def error_line(job: dict, err: BaseException) -> dict:
    return {"id": job["id"], "error": one_line(err)}


def result_line(job: dict, result, launched) -> dict:
    line = {"id": job["id"]}
    line.update(result.to_dict())
    line["batch"] = {"size": launched.n, "devices": launched.devices, "mode": launched.mode}
    return line


def textured_line(job: dict, scene, target, kwargs) -> dict:
    """A textured job's result line (module docstring), or its error line."""
    from ..fit._fit import fit

    try:
        result = fit(scene, target, **kwargs)
    except Exception as err:  # noqa: BLE001 -- one error line, the run goes on
        return error_line(job, err)
    line = {"id": job["id"]}
    line.update(result.to_dict())
    line["batch"] = {"size": 1, "devices": 1, "mode": "host"}
    return line


def _alone(scene, kwargs) -> bool:
    """Whether a job is fitted alone (`textured_line`): a textured material, a mesh's
    normal map among its free parameters (which `pf.fit` fits beside a rho_d
    texture, or refuses with its own line), or `texture_smoothness` (`pf.fit`'s
    line refuses it for an untextured fit)."""
    from ..fit._texnormal import split_free

    return bool(scene.material.textures) or split_free(kwargs.get("free"))[1] or "texture_smoothness" in kwargs


def _chunks(items, size: int):
    it = iter(items)
    while chunk := list(itertools.islice(it, size)):
        yield chunk


def _finish(pending):
    for launched, jobs in pending:
        try:
            results = launched.results()
        except Exception as err:  # noqa: BLE001 -- the stack's jobs get error lines, the run goes on
            for job in jobs:
                yield error_line(job, err)
            continue
        for job, result in zip(jobs, results):
            yield result_line(job, result, launched)


def _setup_chunk(loaded, factors):
    """Each loaded job set up as `fit` sets it up, grouped by static shape: `(groups,
    error lines)`."""
    from ..fit._fit import setup

    groups: dict = {}
    errors = []
    for (job, scene, target, kwargs), fc in zip(loaded, factors):
        try:
            p = setup(scene, target, factors=[fc], host=True, **kwargs)
        except Exception as err:  # noqa: BLE001 -- one error line, the run goes on
            errors.append(error_line(job, err))
            continue
        groups.setdefault(p.key, []).append((job, p))
    return list(groups.values()), errors


def _launch(groups, devices, mode):
    """Dispatch the solve of each group (asynchronous): `(launched, error lines)`."""
    from ..fit._batch import launch_batch

    launched, errors = [], []
    for members in groups:
        try:
            launched.append((launch_batch([p for _, p in members], devices, mode), [j for j, _ in members]))
        except Exception as err:  # noqa: BLE001
            errors += [error_line(job, err) for job, _ in members]
    return launched, errors


def run_jobs(jobs, *, batch_size: int = 32, mode: str | None = None, devices=None):
    """Yield one result line per job (a dict: the id and the keys of RESULT.json, and
    `"batch"`: the stack's size, devices and mode; or the id and `"error"`), in the
    order they finish.

    A pipeline over chunks of `batch_size` jobs. For chunk k: its jobs are loaded
    and its light factors dispatched; chunk k-1's stacks are dispatched after them;
    while the device computes both, the host reports chunk k-2, then takes chunk
    k's factors and sets it up (while the device solves chunk k-1)."""
    from .._render import float_dtype
    from ..fit._batch import dispatch_shared_factors
    from ._jobs import load_job

    ready, solving = [], []  # chunk k-1: set up, not dispatched; chunk k-2: dispatched
    for chunk in _chunks(jobs, batch_size):
        scenes: dict = {}  # scene files loaded once per chunk
        loaded = []
        for job in chunk:
            try:
                loaded.append((job, *load_job(job, scenes)))
            except Exception as err:  # noqa: BLE001 -- one error line, the run goes on
                yield error_line(job, err)
        alone = [_alone(x[1], x[3]) for x in loaded]
        textured = [x for x, a in zip(loaded, alone) if a]
        loaded = [x for x, a in zip(loaded, alone) if not a]
        try:
            factors = dispatch_shared_factors([sc for _, sc, _, _ in loaded], float_dtype())
        except Exception:  # noqa: BLE001 -- each job then prepares alone and reports its own error
            factors = None
        launched, errors = _launch(ready, devices, mode)
        yield from errors
        yield from _finish(solving)
        for job, scene, target, kwargs in textured:  # (on the host, while the stacks solve)
            yield textured_line(job, scene, target, kwargs)
        try:
            factors = factors() if factors is not None else [None] * len(loaded)
        except Exception:  # noqa: BLE001
            factors = [None] * len(loaded)
        ready, errors = _setup_chunk(loaded, factors)
        yield from errors
        solving = launched
    launched, errors = _launch(ready, devices, mode)
    yield from errors
    yield from _finish(solving)
    yield from _finish(launched)


def configure(config: dict) -> None:
    """Apply the caller's JAX settings in a worker process (x64, dtype promotion)."""
    import jax

    if jax.config.jax_enable_x64 != config["x64"]:
        jax.config.update("jax_enable_x64", config["x64"])
    if jax.config.jax_numpy_dtype_promotion != config["promotion"]:
        jax.config.update("jax_numpy_dtype_promotion", config["promotion"])


def run_chunk(jobs: list, config: dict) -> list:
    """What a worker runs: the result lines of `jobs` (a list, in any order)."""
    from .. import _cache

    _cache.enable()  # the programs the caller's process compiled are loaded, not compiled again
    configure(config)
    return list(run_jobs(jobs, batch_size=config["batch_size"], mode=config["mode"]))


def current_config(batch_size: int, mode) -> dict:
    import jax

    return {
        "x64": bool(jax.config.jax_enable_x64),
        "promotion": str(jax.config.jax_numpy_dtype_promotion),
        "batch_size": int(batch_size),
        "mode": mode,
    }


def job_key(job_id) -> str:
    return json.dumps(job_id)
