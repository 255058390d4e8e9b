"""Where the jobs run: this process (`"inline"`, the default), worker processes
(`"local"`), or Dask distributed (`"dask"`).

Each executor takes chunks of jobs and yields result lines as chunks finish, in
any order; the caller alone writes the results file. At most a few
chunks per worker are in flight, so that a long job file is not all sent at once.
"""

import os

from ._errors import ExecutorError
from ._run import _chunks, current_config, one_line, run_chunk, run_jobs

EXECUTORS = ("inline", "local", "dask")

__all__ = ["EXECUTORS", "ExecutorError", "run"]


def inline(jobs, config):
    """In this process (`"inline"`, or `"local"` with `workers=0`): one pipelined
    stream of stacks. Works wherever Python runs: a script without a main guard,
    a notebook cell, a thread."""
    return run_jobs(jobs, batch_size=config["batch_size"], mode=config["mode"])


def _bounded(submit, chunks, limit, wait_first):
    """Submit chunks keeping at most `limit` in flight; yield each finished one's lines."""
    inflight = set()
    for chunk in chunks:
        inflight.add(submit(chunk))
        if len(inflight) >= limit:
            done, inflight = wait_first(inflight)
            for f in done:
                yield from f.result()
    while inflight:
        done, inflight = wait_first(inflight)
        for f in done:
            yield from f.result()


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
            yield from _bounded(lambda c: pool.submit(run_chunk, c, config), chunks, 2 * workers, wait_first)
    except BrokenProcessPool:
        raise ExecutorError(
            "a worker process died (its error is above: out of memory, or a script that calls fit_many "
            "outside `if __name__ == '__main__':`); rerun with the same out file to go on where it stopped"
        ) from None


def dask(chunks, config, workers: int, scheduler: str | None = None):
    """Dask distributed: the cluster at `scheduler`, or a local one of `workers`
    single-threaded worker processes. Workers need phongfit installed and the jobs'
    files at the same paths (a shared file system)."""
    import logging

    from .._optional import require

    distributed = require("distributed", "executor='dask'")
    cluster = None
    try:
        if scheduler:
            client = distributed.Client(scheduler, timeout=os.environ.get("PHONGFIT_DASK_CONNECT_TIMEOUT", "30s"))
        else:
            cluster = distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            client = distributed.Client(cluster)
    except (OSError, TimeoutError) as err:
        raise ExecutorError(f"scheduler: cannot reach the Dask scheduler at {scheduler} ({one_line(err)})") from None

    def wait_first(fs):
        res = distributed.wait(list(fs), return_when="FIRST_COMPLETED")
        return res.done, set(res.not_done)

    try:
        n = max(len(client.scheduler_info().get("workers", {})), workers, 1)
        submit = lambda c: client.submit(run_chunk, c, config, pure=False)  # noqa: E731
        yield from _bounded(submit, chunks, 2 * n, wait_first)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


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
        return local(chunks, config, workers)
    return dask(chunks, config, max(workers, 1), scheduler)
