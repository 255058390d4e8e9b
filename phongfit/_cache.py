"""Compiled programs kept between processes (docs/conventions.md section 9).

Two stores, both in `$PHONGFIT_CACHE_DIR` (default `~/.cache/phongfit`):

- **phongfit's own programs** (the render, its visibility pass, the fit's
  precomputation, solve and statistics, `transform` and `rasterize`) are kept as
  serialized executables in `programs/<environment>/`, keyed by what decides them:
  the function, its static arguments, the pytree structure and avals of its
  arguments, the JAX settings a trace reads (x64, dtype promotion, matmul
  precision), and the environment (phongfit's source files, JAX's and jaxlib's
  versions, the backend, the CPU's features, `XLA_FLAGS`). A second process loads
  them **without tracing or lowering them** (`Program`, `load_or_compile`): JAX's
  own cache, keyed by the lowered module, saves the compile only, and a warm
  README example spent 1.3 s tracing and lowering. A folder of another environment
  (an older phongfit) is removed once it has been unused for a week.
- **JAX's persistent compilation cache** is pointed at the same folder, with no
  minimum compile time, for every other program (the user's own `jit`s, calls
  under a trace).

`PHONGFIT_CACHE_DIR=off` (or an empty value) turns both off and leaves JAX's
configuration alone; a cache directory the user has already configured
(`jax_compilation_cache_dir`) is used for both.

Programs with host callbacks are not stored: phongfit's have none, except a
render traced in float32 with a traced camera (its visibility pass runs on the
host) and a fit asked for live progress (`progress=`). Stored programs are not
used where JAX runs with `jax_debug_nans`, `jax_debug_infs` or `jax_disable_jit`,
or with more than one device (`jax.jit` applies there as usual).

The stored files are pickles that load compiled code: like JAX's cache, the
folder must be the user's own.
"""

import copyreg
import functools
import hashlib
import inspect
import os
import pickle
import threading
import time

import jax
import numpy as np

OFF = ("off", "0", "false", "no", "")


def cache_dir() -> str | None:
    """The folder phongfit asks JAX to keep compiled programs in, or None (off)."""
    value = os.environ.get("PHONGFIT_CACHE_DIR")
    if value is None:
        return os.path.join(os.path.expanduser("~"), ".cache", "phongfit")
    if value.strip().lower() in OFF:
        return None
    return os.path.abspath(os.path.expanduser(value))


def enable() -> str | None:
    """Turn the persistent cache on (idempotent); returns the folder in use, or None."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    folder = cache_dir()
    if folder is None:
        return None
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache rather than fail
    jax.config.update("jax_compilation_cache_dir", folder)
    # Cache every program, not only those that took more than a second to compile:
    # loading a small program costs milliseconds, compiling it a good part of a second.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


# -- phongfit's programs, stored as executables ------------------------------------------
#
# They are compiled with JAX's persistent cache off: an executable that JAX loaded
# from its cache serializes without its code (jaxlib 0.10 on CPU: "Function ... not
# found", or a crash, when the reloaded copy runs).

_LOCK = threading.RLock()
_PROGRAMS_DIR = "programs"
#: Bump when the stored format changes.
_FORMAT = 1
#: A folder of another environment unused for this long is removed.
_PRUNE_SECONDS = 7 * 24 * 3600


def _equinox_missing():
    from equinox._module._flatten import MISSING

    return MISSING


def _register_pickling() -> bool:
    """Equinox's flattening uses a sentinel that must unpickle as itself."""
    try:
        from equinox._module._flatten import _Missing
    except ImportError:  # another equinox: programs are then kept in memory only
        return False
    copyreg.pickle(_Missing, lambda _: (_equinox_missing, ()))
    return True


@functools.lru_cache(maxsize=1)
def _environment() -> str:
    """What else decides a compiled program: phongfit's source, JAX, the machine."""
    import jaxlib

    h = hashlib.sha256()
    root = os.path.dirname(os.path.abspath(__file__))
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    backend = jax.devices()[0].client
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln for ln in f if ln.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    parts = (_FORMAT, jax.__version__, jaxlib.__version__, backend.platform, backend.platform_version,
             jax.devices()[0].device_kind, len(jax.devices()), cpu, os.environ.get("XLA_FLAGS", ""))
    h.update(repr(parts).encode())
    return h.hexdigest()


def _settings() -> tuple | None:
    """The JAX settings a trace depends on, or None where programs must not be reused
    (debugging checks, jit disabled, several devices)."""
    cfg = jax.config
    if cfg.jax_debug_nans or cfg.jax_debug_infs or cfg.jax_disable_jit or len(jax.devices()) != 1:
        return None
    x64 = jax.dtypes.canonicalize_dtype(np.float64) == np.float64  # inside jax.enable_x64 too
    return (x64, cfg.jax_numpy_dtype_promotion, str(cfg.jax_default_matmul_precision), cfg.jax_numpy_rank_promotion)


def _program_file(key) -> str | None:
    folder = jax.config.jax_compilation_cache_dir
    if not folder or _PICKLING is False:
        return None
    text = repr(key)
    if " at 0x" in text:  # a static value without a stable repr: not comparable across processes
        return None
    env = _environment()
    digest = hashlib.sha256((env + text).encode()).hexdigest()
    return os.path.join(folder, _PROGRAMS_DIR, env[:24], digest[:40] + ".bin")


def _prune(folder: str) -> None:
    """Remove the folders of other environments unused for `_PRUNE_SECONDS`."""
    parent, own = os.path.split(folder)
    now = time.time()
    try:
        for name in os.listdir(parent):
            path = os.path.join(parent, name)
            if name != own and os.path.isdir(path) and now - os.stat(path).st_mtime > _PRUNE_SECONDS:
                for entry in os.listdir(path):
                    os.remove(os.path.join(path, entry))
                os.rmdir(path)
    except OSError:  # another process pruning at the same time, a read-only folder
        pass


@functools.lru_cache(maxsize=1)
def _custom_calls() -> None:
    """Register LAPACK's kernels, which a program that calls them needs (tracing one
    registers them; loading one does not; registering imports scipy, 0.08 s)."""
    try:
        from jax._src.lax import linalg

        linalg.initialize_lapack()
    except Exception:  # noqa: BLE001 -- another jax: its own loading then applies
        pass


def _load(path: str):
    from jax.experimental import serialize_executable as se

    with open(path, "rb") as f:
        fmt, lapack, payload, in_tree, out_tree = pickle.load(f)
    if fmt != _FORMAT:
        raise ValueError("another format")
    if lapack:
        _custom_calls()
    compiled = se.deserialize_and_load(payload, in_tree, out_tree)
    os.utime(os.path.dirname(path))  # this environment's folder is in use
    return compiled


def _save(path: str, compiled) -> None:
    from jax.experimental import serialize_executable as se

    lapack = "lapack" in compiled.as_text()
    data = pickle.dumps((_FORMAT, lapack, *se.serialize(compiled)), protocol=pickle.HIGHEST_PROTOCOL)
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        os.makedirs(folder, exist_ok=True)
        _prune(folder)
    tmp = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _compile_fresh(lower):
    """`lower().compile()` with JAX's persistent cache off (see above)."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    with _LOCK:
        previous = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        cc.reset_cache()
        try:
            return lower().compile()
        finally:
            jax.config.update("jax_enable_compilation_cache", previous)
            cc.reset_cache()


def load_or_compile(key, lower):
    """The compiled program of `key` (a tuple with a stable repr: everything static):
    loaded from `$PHONGFIT_CACHE_DIR/programs` when an earlier process stored it,
    else `lower().compile()`, stored for the next process. Without a cache folder (or
    for a key without a stable repr), `lower().compile()`."""
    settings = _settings()
    path = None if settings is None else _program_file((key, settings))
    if path is None:
        return lower().compile()
    if os.path.exists(path):
        try:
            return _load(path)
        except Exception:  # noqa: BLE001 -- unreadable or from another build: compiled again
            pass
    compiled = _compile_fresh(lower)
    try:
        _save(path, compiled)
    except Exception:  # noqa: BLE001 -- a read-only folder, a program that cannot be serialized
        pass
    return compiled


def _aval(x):
    shape, dtype = getattr(x, "shape", None), getattr(x, "dtype", None)
    if shape is None or dtype is None or not isinstance(x, (np.ndarray, jax.Array)) or isinstance(x, jax.core.Tracer):
        return None  # (a tracer is a jax.Array too)
    return (tuple(shape), str(dtype), bool(getattr(x, "weak_type", False)))


class ProgramCache:
    """Compiled programs in memory, keyed by everything static (thread-safe; the
    oldest is dropped beyond `maxsize`): the fit's (`fit._solve.PROGRAMS`) and each
    `Program`'s."""

    def __init__(self, maxsize: int = 64):
        self._lock = threading.Lock()
        self._items: dict = {}
        self._maxsize = maxsize

    def get(self, key, build):
        """`(compiled, seconds spent compiling now)`: built on the first use of `key`."""
        with self._lock:
            hit = self._items.get(key)
        if hit is not None:
            return hit, 0.0
        t0 = time.perf_counter()
        compiled = build()
        seconds = time.perf_counter() - t0
        with self._lock:
            if len(self._items) >= self._maxsize:
                self._items.pop(next(iter(self._items)))
            self._items[key] = compiled
        return compiled, seconds

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


class Program:
    """A jitted function (`static_argnames` as `jax.jit` takes them) whose concrete
    calls run ahead-of-time compiled programs, one per set of static arguments and
    argument avals, kept in memory and between processes (`load_or_compile`). Calls
    with traced arguments (inside the user's `jit`/`grad`), or with leaves that are
    not arrays, go through `jax.jit` as usual (or `jitted`, e.g. `eqx.filter_jit(fn)`)."""

    def __init__(self, fn, static_argnames=(), jitted=None):
        self.fn = fn
        self.name = f"{fn.__module__}.{fn.__qualname__}"
        self._jit = jax.jit(fn, static_argnames=static_argnames)  # what is stored
        self.jitted = self._jit if jitted is None else jitted
        self.static_argnames = tuple(static_argnames)
        self._params = list(inspect.signature(fn).parameters)
        # The first position a static argument may be given at (as jax.jit allows).
        self._first_static = min((self._params.index(k) for k in static_argnames if k in self._params), default=None)
        self._items = ProgramCache()
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        statics = {k: kwargs.pop(k) for k in self.static_argnames if k in kwargs}
        if self._first_static is not None and len(args) > self._first_static:
            # Positional arguments from the first static one on, by name.
            cut = self._first_static
            for name, value in zip(self._params[cut:], args[cut:]):
                (statics if name in self.static_argnames else kwargs)[name] = value
            args = args[:cut]
        settings = _settings()
        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        avals = tuple(_aval(x) for x in leaves)
        if settings is None or None in avals:
            return self.jitted(*args, **kwargs, **statics)
        key = (tuple(sorted(statics.items())), treedef, avals, settings)
        lower = lambda: self._jit.lower(*args, **kwargs, **statics)  # noqa: E731
        compiled, _ = self._items.get(key, lambda: load_or_compile((self.name, str(treedef), key[0], avals), lower))
        return compiled(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return len(self._items)

    def clear_cache(self) -> None:
        self._items.clear()
        self.jitted.clear_cache()


def program(fn=None, *, static_argnames=()):
    """`Program` as a decorator (`@program` or `@program(static_argnames=...)`)."""
    if fn is None:
        return functools.partial(program, static_argnames=static_argnames)
    return Program(fn, static_argnames)


_PICKLING = _register_pickling()
