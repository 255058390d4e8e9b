"""A `phongfit` process with a hook that stops at a chosen moment, for tests/test_signals.py.

    python tests/_signal_child.py SCENARIO MARKER phongfit-arguments...

The hook writes MARKER (so the test knows where the process is: no blind
sleeps), then waits for the test's signal in the way SCENARIO names, and then
lets the run carry on. Then it runs `phongfit._cli.main()` as the console
script does (argv None: the whole process).

- `import_swallowed`: at the first `import jax` (inside `main`, after the
  handlers are installed), waits inside a bare `except:` that swallows the
  interrupt, as JAX's tracing code does (`jax._src.core.is_constant_dim`).
- `gc_swallowed`: at the first `import jax`, waits inside a garbage-collector
  callback, where an exception is only printed as "ignored" (as for JAX's
  `_xla_gc_callback`).
- `write`: `phongfit.io`'s EXR writer writes part of the temporary file, then
  waits in Python (interruptible).
- `write_stuck`: the same, but waits inside a C call with the signals blocked
  in the main thread (as it is while XLA compiles): no Python handler can run.
- `write_release`: the EXR writer waits until MARKER + ".go" exists.
- `plot`: (for `fit --out R.json --plot P.png`) the report figure writes part of
  its temporary file (the result JSON is staged by then), then waits in Python.
- `commit`: the commit of the staged outputs (`phongfit._atomic.together`) renames
  the first one, marks, and waits until the test's signal has arrived; then goes on.
- `exit`: marks at the interpreter's exit (after the run's commit) and sleeps 1 s.
- `plain`: marks at the first `import jax` (inside `main`, the handlers in place)
  and runs unchanged (the test signals after a delay).

The `write*` scenarios replace the render by a constant image: the write is
what they test, and a compilation would cost seconds.
"""

import ctypes
import gc
import os
import signal
import sys
import time

scenario, marker = sys.argv[1], sys.argv[2]
sys.argv = ["phongfit", *sys.argv[3:]]
LIMIT = 60.0  # never wait longer than this for the test's signal


def _mark() -> None:
    with open(marker + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(marker + ".tmp", marker)


def _wait_python() -> None:
    end = time.monotonic() + LIMIT
    while time.monotonic() < end:
        time.sleep(0.01)


def _stuck_in_c() -> None:
    """Mark, then block in C with the signals blocked in this thread: they go to
    another thread (the C-level handler still runs there), and the main thread,
    like one inside XLA, never gets back to Python to run the handler."""
    r, w = os.pipe()
    libc = ctypes.CDLL(None, use_errno=True)
    buf = ctypes.create_string_buffer(1)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    _mark()
    libc.read(r, buf, 1)  # nobody writes: blocks until the process ends


class _AtJax:
    """A meta-path finder that runs `action` once, when `jax` is first imported."""

    def __init__(self, action):
        self.action = action

    def find_spec(self, name, path=None, target=None):
        if name == "jax" and self.action is not None:
            action, self.action = self.action, None
            action()
        return None


def _swallowed() -> None:
    try:
        _mark()  # inside the try: the signal cannot come before the marker is there
        _wait_python()
    except:  # noqa: E722 -- the point: a bare except, as in JAX
        pass


def _in_gc_callback() -> None:
    def callback(phase, info):
        if phase == "start" and callback.armed:
            callback.armed = False
            _mark()
            _wait_python()

    callback.armed = True
    gc.callbacks.append(callback)
    gc.collect()


def _no_render() -> None:
    """The write is what is tested: skip the compilation (seconds) of a real render."""
    import numpy as np

    from phongfit import _render

    _render.render = lambda scene, **kw: np.full((scene.camera.height, scene.camera.width, 4), 0.5, np.float32)


def _patch_writer(wait, mark=True) -> None:
    from phongfit.io import _image

    _no_render()

    def write_exr(path, a):
        with open(path, "wb") as f:
            f.write(b"v/1\x01 half written")
        if mark:
            _mark()
        wait()
        raise RuntimeError("the test's signal did not come")

    _image._write_exr = write_exr


def _wait_release() -> None:
    end = time.monotonic() + LIMIT
    while not os.path.exists(marker + ".go") and time.monotonic() < end:
        time.sleep(0.01)


if scenario == "import_swallowed":
    sys.meta_path.insert(0, _AtJax(_swallowed))
elif scenario == "gc_swallowed":
    sys.meta_path.insert(0, _AtJax(_in_gc_callback))
elif scenario == "write":
    _patch_writer(_wait_python)
elif scenario == "write_stuck":
    _patch_writer(_stuck_in_c, mark=False)
elif scenario == "write_release":
    from phongfit.io import _image

    _no_render()
    _real = _image._write_exr

    def _released(path, a):
        _mark()
        _wait_release()
        _real(path, a)

    _image._write_exr = _released
elif scenario == "plot":
    from phongfit import _fitplot
    from phongfit._atomic import atomic_path

    def _plot(scene, target, result, path, **kw):
        with atomic_path(path, ".png") as tmp:
            with open(tmp, "wb") as f:
                f.write(b"\x89PNG half written")
            _mark()
            _wait_python()
        raise RuntimeError("the test's signal did not come")

    _fitplot.plot_fit_report = _plot
elif scenario == "commit":
    from phongfit import _atomic, _signals

    _real_rename = _atomic._rename
    _first = []

    def _rename_then_wait(tmp, path):
        _real_rename(tmp, path)
        if not _first:
            _first.append(path)
            _mark()
            end = time.monotonic() + LIMIT
            while _signals._pending == [] and time.monotonic() < end:
                time.sleep(0.01)  # the handler runs here, and defers: inside critical()

    _atomic._rename = _rename_then_wait
elif scenario == "exit":
    import atexit

    def _at_exit():
        _mark()
        time.sleep(1.0)  # the test's signal comes here, after the commit

    atexit.register(_at_exit)
elif scenario == "plain":
    sys.meta_path.insert(0, _AtJax(_mark))  # at the first `import jax`: the handlers are in place
else:
    raise SystemExit(f"unknown scenario {scenario!r}")

from phongfit._cli import main  # noqa: E402

sys.exit(main())
