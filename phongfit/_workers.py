"""Worker processes for `fit_many` and the tiled photometric fit, started so that
they never re-run the calling script.

A process started by `multiprocessing` with "spawn" (and a `dask.distributed`
`LocalCluster`'s Nanny, which uses it) first runs the parent's `__main__` file
again under the name `__mp_main__`. A research script that calls `fit_many` or
`photometric_stereo(..., executor="dask")` at module level, without
`if __name__ == "__main__":`, then calls it again in every worker, which dies
("Nanny failed to start", "a worker process died"). So:

- **Dask** (`DaskWorkers`): with no scheduler given, the scheduler runs in this
  process (a `LocalCluster` with no workers of its own) and each worker is a
  separate program, `python -m dask worker ADDRESS --no-nanny --nthreads 1`
  started with `subprocess`: a program of its own, it imports phongfit when a task
  needs it and never the calling script. The workers are the same single-threaded
  processes as before, so the throughput is the same; they end with the run, and
  on their own (`--death-timeout`) if this process dies. With a scheduler address,
  or a `distributed.Client` the caller made, the tasks go there and nothing is
  started (a given client is not closed).
- **Local worker processes** (`ProcessPoolExecutor`, spawned: JAX does not survive
  a fork) cannot be started without re-running `__main__`. `unguarded_caller()`
  tells when the call comes from a script's top level outside a main guard; the
  local executor then runs the jobs in this process, with one warning line.
"""

import ast
import inspect
import logging
import os
import subprocess
import sys
import time

__all__ = ["DaskWorkers", "bounded", "unguarded_caller", "WorkersWarning"]


class WorkersWarning(UserWarning):
    """The jobs could not go to worker processes and ran in this process instead."""


def bounded(submit, items, limit: int, wait_first):
    """Submit `items` keeping at most `limit` in flight; yield each finished one's
    result as it finishes. `wait_first(futures) -> (done, not_done)`."""
    inflight = set()
    for item in items:
        inflight.add(submit(item))
        if len(inflight) >= limit:
            done, inflight = wait_first(inflight)
            for f in done:
                yield f.result()
    while inflight:
        done, inflight = wait_first(inflight)
        for f in done:
            yield f.result()


def _is_main_guard(node) -> bool:
    if not isinstance(node, ast.If) or not isinstance(node.test, ast.Compare):
        return False
    t = node.test
    if len(t.ops) != 1 or not isinstance(t.ops[0], ast.Eq):
        return False
    sides = [t.left, t.comparators[0]]
    names = [s for s in sides if isinstance(s, ast.Name) and s.id == "__name__"]
    consts = [s for s in sides if isinstance(s, ast.Constant) and s.value == "__main__"]
    return len(names) == 1 and len(consts) == 1


def _guarded_lines(source: str) -> list[tuple[int, int]]:
    """Line ranges of the bodies of `if __name__ == "__main__":` blocks."""
    tree = ast.parse(source)
    return [(node.body[0].lineno, node.end_lineno) for node in ast.walk(tree) if _is_main_guard(node)]


def unguarded_caller() -> bool:
    """True when a spawned worker process would run this call again: the caller is
    the top level of the `__main__` file (run as `python script.py` or
    `python -m module`), outside any `if __name__ == "__main__":` block. False in
    a notebook, an interactive session, under a main guard, or from a package's
    `__main__.py` (which spawn does not re-run)."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if main is None or path is None:
        return False
    name = getattr(getattr(main, "__spec__", None), "name", None)
    if name is not None and (name == "__main__" or name.endswith(".__main__")):
        return False
    frame = inspect.currentframe()
    line = None
    while frame is not None:
        if frame.f_globals is main.__dict__ and frame.f_code.co_name == "<module>":
            line = frame.f_lineno
            break
        frame = frame.f_back
    del frame
    if line is None:
        return False
    try:
        with open(path, encoding="utf-8") as f:
            guards = _guarded_lines(f.read())
    except (OSError, SyntaxError, ValueError, UnicodeDecodeError):
        return True  # cannot tell: assume a worker would re-run it
    return not any(a <= line <= b for a, b in guards)


def _worker_env() -> dict:
    """The workers' environment: this one, this process's import path (as spawn
    passes it: the same phongfit, even one put on sys.path by the script), and
    distributed's logs at error level (its start-up lines would fill stderr)."""
    env = dict(os.environ)
    paths = [p for p in sys.path if p and os.path.exists(p)]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    env.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
    return env


class DaskWorkers:
    """A Dask client: to a `distributed.Client` given as `scheduler` (used as is,
    not closed), to the scheduler at the address `scheduler`, or, with None, to a
    scheduler in this process and `workers` single-threaded worker programs
    (module docstring). `error(message)`: the exception class for one-line
    refusals (no scheduler, workers that do not start)."""

    START_TIMEOUT = 120.0

    def __init__(self, workers: int, scheduler, error):
        from ._optional import require

        self.distributed = distributed = require("distributed", "executor='dask'")
        self.cluster = None
        self.procs = []
        self.own_client = True
        try:
            if isinstance(scheduler, distributed.Client):
                self.client, self.own_client = scheduler, False
            elif scheduler:
                self.client = distributed.Client(
                    scheduler, timeout=os.environ.get("PHONGFIT_DASK_CONNECT_TIMEOUT", "30s"))
            else:
                self._start_local(workers, error)
        except (OSError, TimeoutError) as err:
            self.close()
            text = " ".join(str(err).split()) or type(err).__name__
            raise error(f"scheduler: cannot reach the Dask scheduler at {scheduler} ({text})") from None
        except BaseException:
            self.close()
            raise
        self.workers = max(len(self.client.scheduler_info().get("workers", {})), workers, 1)

    def _start_local(self, workers: int, error) -> None:
        distributed = self.distributed
        self.cluster = distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None,
                                                host="127.0.0.1", protocol="tcp://", silence_logs=logging.ERROR)
        self.client = distributed.Client(self.cluster)
        address = self.cluster.scheduler_address
        cmd = [sys.executable, "-m", "dask", "worker", address, "--nthreads", "1", "--no-nanny",
               "--no-dashboard", "--host", "127.0.0.1", "--death-timeout", "60"]
        env = _worker_env()
        for i in range(workers):
            self.procs.append(subprocess.Popen([*cmd, "--name", f"phongfit-{i}"], env=env,
                                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
        deadline = time.monotonic() + self.START_TIMEOUT
        while len(self.client.scheduler_info().get("workers", {})) < workers:
            dead = [p for p in self.procs if p.poll() is not None]
            if dead:
                raise error(f"executor: a Dask worker exited with status {dead[0].returncode} while starting "
                            "(its error is above)")
            if time.monotonic() > deadline:
                raise error(f"executor: the Dask workers did not start within {self.START_TIMEOUT:.0f} s")
            time.sleep(0.05)

    def map(self, fn, items):
        """`fn(*item)` for every item on the workers, at most two a worker in flight;
        yields the results as they finish."""
        distributed = self.distributed

        def wait_first(fs):
            res = distributed.wait(list(fs), return_when="FIRST_COMPLETED")
            return res.done, set(res.not_done)

        submit = lambda item: self.client.submit(fn, *item, pure=False)  # noqa: E731
        yield from bounded(submit, items, 2 * self.workers, wait_first)

    def run(self, fn, *args):
        """`fn(*args)` on every worker; {worker address: result}."""
        return self.client.run(fn, *args)

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None and self.own_client:
            client.close()
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs = []
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
