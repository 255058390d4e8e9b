"""Where the jobs run: this process (`"inline"`, the default), worker processes
(`"local"`), or Dask distributed (`"dask"`).

Each executor takes chunks of jobs and yields result lines as chunks finish, in
any order; the caller alone writes the results file. At most a few
chunks per worker are in flight, so that a long job file is not all sent at once.
"""

import os
import warnings

from .._workers import DaskWorkers, WorkersWarning, bounded, unguarded_caller
from ._errors import ExecutorError
from ._run import _chunks, current_config, run_chunk, run_jobs

EXECUTORS = ("inline", "local", "dask")

__all__ = ["EXECUTORS", "ExecutorError", "run"]


def inline(jobs, config):
    """In this process (`"inline"`, or `"local"` with `workers=0`): one pipelined
    stream of stacks. Works wherever Python runs: a script without a main guard,
    a notebook cell, a thread."""
    return run_jobs(jobs, batch_size=config["batch_size"], mode=config["mode"])


def local(chunks, config, workers: int):
    """Worker processes on this machine (spawned: JAX does not survive a fork)."""
    import concurrent.futures as cf
    import multiprocessing
    from concurrent.futures.process import BrokenProcessPool

    def wait_first(fs):
        done, rest = cf.wait(fs, return_when=cf.FIRST_COMPLETED)
        return done, rest

    ctx = multiprocessing.get_context("spawn")
    try:
        with cf.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            for lines in bounded(lambda c: pool.submit(run_chunk, c, config), chunks, 2 * workers, wait_first):
                yield from lines
    except BrokenProcessPool:
        raise ExecutorError(
            "a worker process died (its error is above: out of memory, or a crash in a worker); "
            "rerun with the same out file to go on where it stopped"
        ) from None


def dask(chunks, config, workers: int, scheduler=None):
    """Dask distributed (`phongfit._workers.DaskWorkers`): the cluster at
    `scheduler` (an address or a `distributed.Client`), or a local one of `workers`
    single-threaded worker programs. Workers need phongfit installed and the jobs'
    files at the same paths (a shared file system)."""
    with DaskWorkers(workers, scheduler, ExecutorError) as pool:
        for lines in pool.map(run_chunk, ((chunk, config) for chunk in chunks)):
            yield from lines


def run(jobs, *, executor: str, workers: int | None, scheduler, batch_size: int, mode):
    """Yield the jobs' result lines from the chosen executor, as they finish."""
    config = current_config(batch_size, mode)
    chunks = _chunks(jobs, batch_size)
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "inline":
        return inline(jobs, config)
    if workers is None:
        workers = os.cpu_count() or 1
    if executor == "local":
        if workers == 0:
            return inline(jobs, config)
        if unguarded_caller():
            warnings.warn(
                "executor='local': the calling script runs fit_many outside `if __name__ == '__main__':`, so "
                "worker processes would run it again; running the jobs in this process (executor='dask' starts "
                "workers that do not)", WorkersWarning, stacklevel=3)
            return inline(jobs, config)
        return local(chunks, config, workers)
    return dask(chunks, config, max(workers, 1), scheduler)
