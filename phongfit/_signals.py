"""SIGINT and SIGTERM for the command line: the run stops, nothing half-written stays.

Python's default SIGINT handler raises `KeyboardInterrupt` at whatever bytecode
the main thread runs next. Under JAX that is often a place where it is lost or
does harm (each one seen in a real `phongfit render`, issue 13):

- a bare `except:` in JAX's tracing code (`jax._src.core.is_constant_dim`,
  `jax._src.api._is_ref`, ..., run for every traced value) swallows it;
- a garbage-collector callback (`jax._src.lib._xla_gc_callback`, run at every
  collection) only prints it as "Exception ignored in";
- a C extension's initialisation turns it into an `ImportError` (jaxlib), prints
  a traceback (numpy) or aborts the process (SIGABRT: jaxlib's nanobind modules);

so the run carried on and overwrote `--out` ("SIGINT during start-up is lost").
And while the main thread is inside XLA (a compilation can take many seconds)
no Python-level handler runs at all, while SIGTERM's default action kills the
process with its temporary file still there.

So `handled()` (used by `phongfit._cli.main`) installs handlers for both:

- When the caller is the whole process (`process=True`: the console script),
  the handler ends the process at once, raising nothing: it removes the
  temporary files of `phongfit._atomic` still registered, writes the one line and
  calls `os._exit(128 + signum)` (130 for SIGINT, 143 for SIGTERM) (`finish`).
  `os._exit`, because an interpreter shutdown while XLA threads still compile
  can crash (a segmentation fault instead of status 130). Inside the few
  statements that create or rename a temporary file (`critical()`) the signal
  waits until they are done. A watchdog thread, woken by the C-level handler
  through `signal.set_wakeup_fd`, does the same `GRACE` seconds after the
  signal when the main thread is inside C code and cannot run the handler.
- When the caller is Python code (`process=False`: `main([...])`, tests), the
  handler raises `Interrupted` (a `KeyboardInterrupt`), which unwinds through
  `phongfit._atomic.atomic_path` and removes its temporary file; the signal
  stays *pending*, so that a swallowed one still stops the next `critical()`
  (no file is created or renamed after it) and the CLI takes any error raised
  while a signal is pending for the interrupt. The handlers are restored after.

A signal that the process inherited as ignored (`nohup`; a non-interactive
shell's background job `phongfit ... &` ignores SIGINT) stays ignored, as POSIX
programs do. SIGKILL cannot be caught: see docs/cli.md.

This module imports only the standard library: `phongfit._cli` installs it
before any heavy import.
"""

import contextlib
import os
import select
import signal
import sys
import threading
import time

#: Seconds after a signal before the watchdog ends a process whose main thread is inside C code.
GRACE = 1.0

SIGNALS = (signal.SIGINT, signal.SIGTERM)

_files_lock = threading.Lock()  # held inside critical(), and by finish() from the watchdog
_exit_lock = threading.Lock()
_temporaries: set[str] = set()
_pending: list[int] = []  # the signals received inside `handled()`, in order
_state = {"process": False, "line": "", "critical": 0, "finishing": False, "committed": False}


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM was received (a `KeyboardInterrupt`, so `except Exception`
    does not catch it)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = int(signum)

    @property
    def status(self) -> int:
        """The exit status: 128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + self.signum

    def __str__(self) -> str:
        return "interrupted"


def pending() -> int | None:
    """The first signal received inside `handled()` and not yet cleared, or None
    (also after `committed()`: a signal then is too late to count)."""
    return _pending[0] if _pending and not _state["committed"] else None


def committed() -> None:
    """The run's outputs are all written (`phongfit._atomic.together`, called inside
    `critical()`): from here on to the end of `handled()` a signal is too late to
    undo them, so it no longer stops the run, which then ends as the success it is
    (a run that says it was interrupted has left every output as it was). In
    process mode SIGINT and SIGTERM are then ignored for the rest of the process:
    the interpreter's shutdown puts the default actions back for signals that
    have Python handlers, and a signal there would kill the finished run."""
    _state["committed"] = True
    if _state["process"] and threading.current_thread() is threading.main_thread():
        for signum in SIGNALS:
            with contextlib.suppress(ValueError, OSError):
                if signal.getsignal(signum) is _handler:
                    signal.signal(signum, signal.SIG_IGN)


def check() -> None:
    """Act on a pending signal: end the process (process mode) or raise `Interrupted`."""
    if _pending and not _state["committed"]:
        if _state["process"]:
            finish(128 + _pending[0], _state["line"])
        raise Interrupted(_pending[0])


@contextlib.contextmanager
def critical():
    """A few statements that create or rename a temporary file: a signal waits
    until they are done; one that came before (perhaps swallowed) stops them
    from starting."""
    with _files_lock:
        _state["critical"] += 1
        try:
            check()
            yield
        finally:
            _state["critical"] -= 1
    check()


def register(path: str) -> None:
    """A temporary file that a forced exit must remove (call inside `critical()`)."""
    _temporaries.add(path)


def forget(path: str) -> None:
    """The temporary file is gone (renamed or removed)."""
    _temporaries.discard(path)


def finish(status: int, line: str) -> None:
    """End the process now: remove the registered temporary files, write `line` to
    stderr and `os._exit(status)`. Only one thread gets through; another one that
    calls it waits for the exit."""
    _state["finishing"] = True  # from here on the handler does nothing
    with contextlib.suppress(ValueError, OSError):
        signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    _exit_lock.acquire()
    if threading.current_thread() is not threading.main_thread():
        locked = _files_lock.acquire(timeout=1.0)  # let the main thread finish a rename
        if _state["committed"]:  # the outputs were committed meanwhile: the run ends as a success
            if locked:
                _files_lock.release()
            _state["finishing"] = False
            _exit_lock.release()
            return
    for path in list(_temporaries):
        with contextlib.suppress(OSError):
            os.remove(path)
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    with contextlib.suppress(OSError):
        show_cursor = b"\x1b[?25h" if os.isatty(2) else b""  # a progress bar may have hidden it
        os.write(2, show_cursor + line.encode() + b"\n")
    os._exit(status)


def _handler(signum, frame):
    _pending.append(signum)
    if _state["finishing"] or _state["critical"] or _state["committed"]:
        return  # critical() acts on it when it is done; after the commit it is too late
    check()


def _watch(read_fd: int) -> None:
    """The watchdog: wakes on the signal numbers the C-level handler writes to
    `read_fd`; ends the process `GRACE` seconds after the first SIGINT or SIGTERM
    (if the main thread has not by then)."""
    deadline, first = None, None
    while True:
        timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            ready, _, _ = select.select([read_fd], [], [], timeout)
            if not ready:
                if not _state["committed"]:
                    finish(128 + first, _state["line"])
                deadline = None  # committed: the run ends as a success
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            if signum in SIGNALS and first is None:
                first, deadline = signum, time.monotonic() + GRACE


@contextlib.contextmanager
def handled(*, process: bool, line: str = "phongfit: error: interrupted"):
    """Inside the block, SIGINT and SIGTERM end the process (`process=True`) or
    raise `Interrupted` (`process=False`); see the module's docstring.

    **Arguments:**

    - `process`: True when the caller is the whole process (the console script):
      a signal ends it with `line` and status 128 + signum, and the handlers stay
      in place after the block (the caller exits next). False (a call from
      Python): a signal raises `Interrupted`; the handlers are restored after.
    - `line`: what the process writes on stderr when a signal ends it.

    Outside the main thread nothing is installed (Python allows handlers there only).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _pending.clear()
    _state.update(process=process, line=line, committed=False)
    previous = {}
    for signum in SIGNALS:
        old = signal.getsignal(signum)
        if old is signal.SIG_IGN:
            continue  # inherited as ignored: keep it so
        previous[signum] = old
        signal.signal(signum, _handler)
    if process and previous:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        threading.Thread(target=_watch, args=(read_fd,), name="phongfit-signals", daemon=True).start()
    try:
        yield
    finally:
        if not process:
            for signum, old in previous.items():
                signal.signal(signum, old if old is not None else signal.SIG_DFL)
            _pending.clear()
            _state.update(process=False, line="", committed=False)
