"""Many fits: `fit_many(jobs, out=...)` and `phongfit fit-many JOBS.jsonl --out RESULTS.jsonl`.

- Jobs: JSON lines (`_jobs`), one fit each, as `phongfit fit` takes its inputs.
- Results (`_results`): one JSON line per job, appended whole (one write, flushed
  and fsynced); a rerun with the same file skips the ids already there, so a run
  killed at any moment loses no job and writes none twice.
- Stacks (`fit._batch`): jobs that share a static shape are solved together in one
  compiled program, sharded across the devices.
- Executors (`_executors`): `"inline"` (the default: this process, where the
  stacks give the speed; works in a script without a main guard and in a
  notebook), `"local"` (worker processes on this machine, for more cores: the
  calling script needs `if __name__ == "__main__":`; 0 workers: this process) or
  `"dask"` (Dask distributed: a local cluster, or the one at `scheduler`). Dask is
  imported only when asked for (`pip install 'phongfit[dask]'`).
"""

import os
import time

from .._workers import WorkersWarning as WorkersWarning
from ._errors import ExecutorError as ExecutorError
from ._executors import EXECUTORS as EXECUTORS
from ._jobs import JobError as JobError
from ._jobs import JobFileError as JobFileError
from ._jobs import check_jobs, read_jobs
from ._results import ResultsFile
from ._results import ResultsFileError as ResultsFileError


def fit_many(
    jobs,
    *,
    out=None,
    executor: str = "inline",
    workers: int | None = None,
    scheduler=None,
    batch_size: int = 32,
    mode: str | None = None,
    progress: bool | None = None,
) -> list[dict]:
    r"""Fit many jobs: stacked by static shape, in this process (or on worker processes or Dask), resumable.

    **Arguments:**

    - `jobs`: a JSON-lines file (one job per line) or a list of dicts. A job is
      `{"id", "scene", "target"}` and optionally `"mask"`, `"free"`, `"solver"`,
      `"max_steps"`, `"rtol"`, `"atol"`, `"saturation"`: paths as `phongfit fit`
      takes them (relative to the job file's folder), or in Python a `Scene` and an
      image array. Ids must be unique.
    - `out`: a results file (JSON lines) to append to; the ids already in it are
      skipped, so a run that was stopped goes on where it stopped. None: keep the
      results in memory only.
    - `executor`: `"inline"` (the default: this process; works at the top level of
      a script and in a notebook), `"local"` (worker processes on this machine,
      spawned: each re-imports the calling script, so a script that calls
      `fit_many` outside `if __name__ == "__main__":` gets its jobs run in this
      process instead, with a `phongfit.batch.WorkersWarning`) or `"dask"` (Dask distributed;
      needs `phongfit[dask]`; its local workers are programs of their own and
      work from any script).
    - `workers`: with `"local"` or `"dask"`, the number of worker processes
      (default: the CPU count); 0 with `"local"` runs the jobs in this process.
      `"inline"` takes none (None or 0).
    - `scheduler`: with `"dask"`, the address of a running scheduler, or a
      `distributed.Client` (used, not closed); default: a scheduler in this process
      and `workers` single-threaded worker processes started as
      `python -m dask worker` programs, closed at the end.
    - `batch_size`: the jobs taken at a time (and the largest stack solved at once).
    - `mode`: how a stack is solved on each device, `"vmap"` or `"map"` (default:
      `"map"` on CPUs, `"vmap"` on accelerators; see docs/scale.md).
    - `progress`: show a progress bar on stderr (default: when stderr is a terminal
      and `PHONGFIT_QUIET` is not set).

    A job whose material has a texture is fitted alone, as `pf.fit` fits it, not
    stacked; its line holds the fitted textures inline (docs/scale.md, "Textured
    jobs").

    **Returns:** one result line per job, in the jobs' order: `{"id", ...RESULT.json's
    keys, "batch": {"size", "devices", "mode"}}`, or `{"id", "error"}` for a job that
    could not run (a bad scene, target or option: the other jobs go on).
    """
    from ._progress import Bar

    if isinstance(jobs, (str, os.PathLike)):
        jobs = read_jobs(jobs)
    else:
        jobs = check_jobs(list(jobs))
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise _fit_error(f"batch_size: expected an integer >= 1, got {batch_size!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise _fit_error(f"workers: expected an integer >= 0, got {workers!r}")
    if executor == "inline" and workers:
        raise _fit_error(
            f"workers={workers} asks for worker processes: pass executor='local' (worker processes; the script "
            "must call fit_many under `if __name__ == '__main__':`) or executor='dask'"
        )
    results = ResultsFile(out) if out is not None else None
    lines: dict = {}
    try:
        todo = []
        for job in jobs:
            if results is not None and results.has(job["id"]):
                lines[_key(job["id"])] = results.done[_key(job["id"])]
            else:
                todo.append(job)
        with Bar(len(jobs), len(jobs) - len(todo), progress) as bar:
            t0 = time.perf_counter()
            if todo:
                from ._executors import run

                stream = run(todo, executor=executor, workers=workers, scheduler=scheduler,
                             batch_size=batch_size, mode=mode)
                for line in stream:
                    key = _key(line["id"])
                    if key in lines:  # never twice (a job retried by Dask after its result came)
                        continue
                    if results is not None:
                        results.append(line)
                    lines[key] = line
                    bar.advance(error="error" in line)
            bar.seconds = time.perf_counter() - t0
    finally:
        if results is not None:
            results.close()
    return [lines[_key(job["id"])] for job in jobs if _key(job["id"]) in lines]


def _key(job_id) -> str:
    import json

    return json.dumps(job_id)


__all__ = ["fit_many", "JobError", "JobFileError", "ResultsFileError", "ExecutorError", "WorkersWarning"]


def _fit_error(message: str):
    """A `phongfit.FitError` for a bad option (imported here only: phongfit.fit imports JAX)."""
    from ..fit._params import FitError

    return FitError(message)
