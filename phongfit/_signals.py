"""SIGINT and SIGTERM for the command line: the run stops, nothing half-written stays.

Python's default SIGINT handler raises `KeyboardInterrupt` at whatever bytecode
the main thread runs next, and under JAX that is often a place that swallows it:

- a bare `except:` in JAX's tracing code (`jax._src.core.is_constant_dim`,
  `jax._src.api._is_ref`, ... run for every traced value), which returns as if
  nothing happened;
- a garbage-collector callback (`jax._src.lib._xla_gc_callback`, run at every
  collection), where an exception is only printed as "Exception ignored in";
- a C extension's initialisation (jaxlib's), which turns it into an `ImportError`.

The run then carries on and overwrites `--out`: that was the "SIGINT during
start-up is lost" of issue 13. And while the main thread is inside XLA (a
compilation can take many seconds) no Python handler runs at all; SIGTERM's
default action kills the process with its temporary file still there.

`handled()` (used by `phongfit._cli.main`) makes both signals reliable:

1. The handler records the signal and raises `Interrupted` (a
   `KeyboardInterrupt`): the normal path, which unwinds through
   `phongfit._atomic.atomic_path` and removes its temporary file.
2. The signal stays *pending*: `check()` raises it again. `atomic_path` calls it
   before it creates a temporary file and before its rename (under `files_lock`),
   so a swallowed interrupt can never commit a file, and the CLI takes any error
   raised while a signal is pending for the interrupt.
3. In a process (`process=True`), a watchdog thread is woken by the C-level
   handler through `signal.set_wakeup_fd` (so also while the main thread is inside
   XLA) and ends the process `GRACE` seconds after the first signal, or at once
   on a second one, if the main thread has not done so: it removes the
   temporary files still registered, prints the one line and exits with status
   128 + signum (130 for SIGINT, 143 for SIGTERM) through `os._exit`. The main
   thread ends the same way (`finish`) once it has unwound: `os._exit`, because
   an interpreter shutdown while XLA threads are still compiling can crash
   (a segmentation fault instead of status 130).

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

#: Seconds the main thread has to unwind after a signal before the watchdog ends the process.
GRACE = 2.0

SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: Held while a temporary file is created and registered, and while one is renamed.
files_lock = threading.Lock()

_temporaries: set[str] = set()
_pending: list[int] = []  # the signals received inside `handled()`, in order
_exit_lock = threading.Lock()
_finishing = False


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
    """The first signal received inside `handled()` and not yet cleared, or None."""
    return _pending[0] if _pending else None


def check() -> None:
    """Raise `Interrupted` when a signal is pending (it was perhaps swallowed)."""
    if _pending:
        raise Interrupted(_pending[0])


def register(path: str) -> None:
    """A temporary file that a forced exit must remove."""
    _temporaries.add(path)


def forget(path: str) -> None:
    """The temporary file is gone (renamed or removed)."""
    _temporaries.discard(path)


def _remove_temporaries() -> None:
    for path in list(_temporaries):
        with contextlib.suppress(OSError):
            os.remove(path)
        _temporaries.discard(path)


def finish(status: int, line: str) -> None:
    """End the process now: remove the registered temporary files, write `line` to
    stderr and `os._exit(status)`. Only one thread gets through; another one that
    calls it waits for the exit."""
    global _finishing
    _finishing = True  # from here on the handler no longer raises
    with contextlib.suppress(ValueError, OSError):
        signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    _exit_lock.acquire()
    got_files = files_lock.acquire(timeout=1.0)  # no rename or new temporary file after this
    del got_files
    _remove_temporaries()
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
    if not _finishing:
        raise Interrupted(_pending[0])


def _watch(read_fd: int, line: str) -> None:
    """The watchdog: wakes on the signal numbers the C-level handler writes to
    `read_fd`; ends the process `GRACE` seconds after the first SIGINT or SIGTERM,
    or at the second."""
    first, deadline = None, None
    while True:
        timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            ready, _, _ = select.select([read_fd], [], [], timeout)
            if not ready:
                finish(128 + first, line)
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            if signum not in SIGNALS:
                continue
            if first is not None:
                finish(128 + first, line)
            first, deadline = signum, time.monotonic() + GRACE


def _unraisable(previous):
    """An `Interrupted` raised inside a gc callback or `__del__` is only reported as
    "Exception ignored": say nothing (the interrupt is still pending)."""

    def hook(unraisable):
        if isinstance(unraisable.exc_value, Interrupted):
            return
        previous(unraisable)

    return hook


@contextlib.contextmanager
def handled(*, process: bool, line: str = "phongfit: error: interrupted"):
    """SIGINT and SIGTERM raise `Interrupted` inside the block (and stay pending).

    **Arguments:**

    - `process`: True when the caller is the whole process (the console script):
      adds the watchdog that ends it `GRACE` seconds after a signal, and leaves the
      handlers in place after the block (the caller exits next). False (a call
      from Python): handlers only, restored after the block.
    - `line`: what a forced exit writes on stderr.

    Outside the main thread nothing is installed (Python allows handlers there only).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _pending.clear()
    previous = {}
    for signum in SIGNALS:
        old = signal.getsignal(signum)
        if old is signal.SIG_IGN:
            continue  # inherited as ignored: keep it so
        previous[signum] = old
        signal.signal(signum, _handler)
    wakeup = None
    old_hook = sys.unraisablehook
    if process and previous:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        wakeup = (read_fd, write_fd, signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False))
        threading.Thread(target=_watch, args=(read_fd, line), name="phongfit-signals", daemon=True).start()
        sys.unraisablehook = _unraisable(old_hook)
    try:
        yield
    finally:
        if not process:
            for signum, old in previous.items():
                signal.signal(signum, old if old is not None else signal.SIG_DFL)
            _pending.clear()
            if wakeup is not None:  # pragma: no cover - process=False never sets one
                signal.set_wakeup_fd(wakeup[2])
                sys.unraisablehook = old_hook
