"""Compiled programs kept between processes (docs/conventions.md section 9).

Everything lives in `$PHONGFIT_CACHE_DIR` (default `~/.cache/phongfit`;
`PHONGFIT_CACHE_DIR=off` turns it off), built on public JAX mechanisms only:

- `programs/<environment>/*.pfx`: phongfit's own programs (the render, its
  visibility pass, the fit's precomputation, solve and statistics, `transform`,
  `rasterize`) as **`jax.export` serialized StableHLO**, keyed by what decides
  them: the function, its static arguments, the pytree structure and avals of its
  arguments, the JAX settings a trace reads (x64, dtype promotion, matmul
  precision), and the environment (phongfit's source files, JAX's and jaxlib's
  versions, the backend, the CPU's features, `XLA_FLAGS`). A second process
  deserializes them instead of tracing and lowering the Python code (a warm
  README example spent 1.3 s on that). A folder of another environment (an older
  phongfit or JAX) is removed once it has been unused for a week.
- `xla/`: **JAX's persistent compilation cache** (`jax_compilation_cache_dir`,
  with no minimum compile time or entry size), which keeps the compiled code of
  those programs and of every other program (the user's own `jit`s).
- `xla-digests/`: one small JSON file per entry of `xla/` that a phongfit
  process saw JAX write, with the entry's SHA-256.

Nothing is unpickled; what is read is checked before use:

- The folder is created `0o700`. A folder that another user owns, or that group
  or others can write, is not used: one line is logged (logger `phongfit.cache`,
  on stderr when logging is not configured) naming the folder and why, and the
  process runs uncached.
- Every file is written whole or not at all (a temporary file, then a rename).
- A program entry carries a header (format, the environment's digest, JAX's and
  jaxlib's versions, its key) and the SHA-256 of its payload; an entry that does
  not check out (corrupt, truncated, another format, tampered) is compiled again
  and replaced; it is never deserialized.
- JAX loads `xla/` entries as compiled code, so before JAX is pointed at the
  folder each entry is compared with its digest file, and an entry without one,
  or whose bytes do not match it, is removed (JAX then compiles that program
  again). The digests of entries JAX writes later are recorded after each of
  phongfit's compiles and at exit.

The digests guard against corruption and against files that are not the user's;
they are not a signature: someone who can already write as the user can change
an entry and its digest together (as they could change the user's code).

Programs with host callbacks are not stored: phongfit's have none, except a
render traced in float32 with a traced camera (its visibility pass runs on the
host) and a fit asked for live progress (`progress=`). Stored programs are not
used where JAX runs with `jax_debug_nans`, `jax_debug_infs` or `jax_disable_jit`,
or with more than one device (`jax.jit` applies there as usual). A folder the
user has configured JAX with (`jax_compilation_cache_dir`) is left to JAX as
configured: phongfit neither checks nor sweeps it.
"""

import atexit
import concurrent.futures
import contextlib
import dataclasses
import functools
import gc
import hashlib
import importlib
import inspect
import itertools
import json
import logging
import os
import stat
import threading
import time
import warnings
import weakref

import jax
import numpy as np

OFF = ("off", "0", "false", "no", "")

LOG = logging.getLogger("phongfit.cache")

_LOCK = threading.RLock()
_PROGRAMS_DIR = "programs"
_XLA_DIR = "xla"
_DIGESTS_DIR = "xla-digests"
#: Bump when the stored format changes.
_FORMAT = 2
_MAGIC = b"phongfit-cache-entry\n"
_SUBFOLDERS = (_PROGRAMS_DIR, _XLA_DIR, _DIGESTS_DIR, "meshes")
_SUFFIX = ".pfx"
#: A folder of another environment unused for this long is removed.
_PRUNE_SECONDS = 7 * 24 * 3600
#: What JAX warns when it cannot read one of its own entries (a cache miss).
_JAX_CACHE_WARNINGS = r"Error (reading|writing) persistent compilation cache entry"

# The verdict on each folder (None: usable, else why not), so that the line is
# logged once per process.
_VERDICTS: dict[str, str | None] = {}
# Entries of `xla/` that this process checked or recorded.
_KNOWN: set[str] = set()
_STATE = {"xla": None}


def _configured() -> str | None:
    value = os.environ.get("PHONGFIT_CACHE_DIR")
    if value is None:
        return os.path.join(os.path.expanduser("~"), ".cache", "phongfit")
    if value.strip().lower() in OFF:
        return None
    return os.path.abspath(os.path.expanduser(value))


def _refusal(folder: str) -> str | None:
    """Why `folder` must not be used (None: it is this user's own)."""
    try:
        st = os.stat(folder)
    except OSError as err:
        return f"it cannot be read ({err.strerror})"
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a folder"
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        return f"it is owned by another user (uid {st.st_uid}, this process runs as uid {os.geteuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"group or others can write it (mode {stat.S_IMODE(st.st_mode):04o})"
    return None


def _make(folder: str) -> None:
    """Create `folder` (and missing parents) as the user's own, `0o700`."""
    if not os.path.isdir(folder):
        parent = os.path.dirname(folder)
        if parent and not os.path.isdir(parent):
            os.makedirs(parent, exist_ok=True)
        try:
            os.mkdir(folder, 0o700)
        except FileExistsError:  # another process made it: checked like any other
            return
        os.chmod(folder, 0o700)  # whatever the umask


def _verdict(root: str) -> tuple[str, str | None]:
    """`(folder, why it must not be used)` for the cache folder `root` and the
    subfolders phongfit keeps in it (created `0o700`); `(root, None)` when all are
    this user's own."""

    def check(folder: str) -> str | None:
        try:
            _make(folder)
        except OSError as err:
            return f"it cannot be created ({err.strerror})"
        return _refusal(folder)

    reason = check(root)
    if reason is not None:
        return root, reason
    folders = [os.path.join(root, name) for name in _SUBFOLDERS]
    programs = os.path.join(root, _PROGRAMS_DIR)
    try:
        folders += [os.path.join(programs, name) for name in sorted(os.listdir(programs))]
    except OSError:
        pass
    for folder in folders:
        reason = check(folder)
        if reason is not None:
            return folder, reason
    return root, None


def cache_dir() -> str | None:
    """phongfit's cache folder, or None where the cache is off or the folder is
    not safe to use (see the module docstring; the first refusal logs one line)."""
    root = _configured()
    if root is None:
        return None
    with _LOCK:
        if root not in _VERDICTS:
            folder, reason = _verdict(root)
            _VERDICTS[root] = reason
            if reason is not None:
                where = "" if folder == root else f"{folder}: "
                LOG.warning("phongfit: not using the cache folder %s (%s%s); running without a cache", root, where, reason)
        return None if _VERDICTS[root] else root


def _subfolder(name: str) -> str | None:
    """A folder inside the cache (checked with it), or None where it is unusable."""
    root = cache_dir()
    return None if root is None else os.path.join(root, name)


def _write(path: str, data: bytes) -> None:
    """`data` to `path`, whole or not at all."""
    from ._atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


# -- JAX's own cache: its entries checked against their digests ----------------------------


def _jaxlib_version() -> str:
    import jaxlib

    return jaxlib.__version__


def _digest_of(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _digest_record(digests: str, name: str) -> dict | None:
    try:
        with open(os.path.join(digests, name + ".json"), "rb") as f:
            record = json.loads(f.read(4096))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("format") != 1 or not isinstance(record.get("sha256"), str):
        return None
    return record


def _sweep(xla: str, digests: str) -> None:
    """Remove every entry of JAX's cache folder that phongfit did not see written, or
    whose bytes changed since; and every digest file without its entry. Entries of
    another jaxlib are removed a week after they were written."""
    now = time.time()
    try:
        names = os.listdir(xla)
    except OSError:
        return
    for name in names:
        path = os.path.join(xla, name)
        record = _digest_record(digests, name)
        ok = False
        try:
            if record is not None and os.path.isfile(path) and not os.path.islink(path):
                ok = os.path.getsize(path) == record.get("size") and _digest_of(path) == record["sha256"]
                if ok and record.get("jaxlib") != _jaxlib_version():
                    ok = now - os.path.getmtime(path) < _PRUNE_SECONDS
            if not ok:
                if os.path.isdir(path) and not os.path.islink(path):
                    import shutil

                    shutil.rmtree(path, ignore_errors=True)
                else:
                    _remove(path)
                _remove(os.path.join(digests, name + ".json"))
            else:
                _KNOWN.add(name)
        except OSError:
            pass
    try:
        for entry in os.listdir(digests):
            if not entry.endswith(".json") or entry[: -len(".json")] not in _KNOWN:
                _remove(os.path.join(digests, entry))
    except OSError:
        pass


def record_new_entries() -> None:
    """Record the digest of each entry JAX wrote into its cache folder since the
    sweep (by this process or another of this user's)."""
    xla = _STATE["xla"]
    if xla is None:
        return
    digests = os.path.join(os.path.dirname(xla), _DIGESTS_DIR)
    with _LOCK:
        try:
            names = [n for n in os.listdir(xla) if n not in _KNOWN]
        except OSError:
            return
        for name in names:
            path = os.path.join(xla, name)
            try:
                if not os.path.isfile(path) or os.path.islink(path):
                    continue
                if _digest_record(digests, name) is None:
                    record = {"format": 1, "sha256": _digest_of(path), "size": os.path.getsize(path),
                              "jaxlib": _jaxlib_version()}
                    _write(os.path.join(digests, name + ".json"), json.dumps(record).encode())
                _KNOWN.add(name)
            except OSError:
                pass


def _forget_legacy(root: str) -> None:
    """phongfit 0.2 kept JAX's entries at the top of the folder and its programs as
    pickles (`*.bin`): remove them, unread."""
    try:
        for name in os.listdir(root):
            if name.endswith(("-cache", "-atime")) and os.path.isfile(os.path.join(root, name)):
                _remove(os.path.join(root, name))
        programs = os.path.join(root, _PROGRAMS_DIR)
        for env in os.listdir(programs) if os.path.isdir(programs) else ():
            folder = os.path.join(programs, env)
            for name in os.listdir(folder) if os.path.isdir(folder) else ():
                if name.endswith(".bin"):
                    _remove(os.path.join(folder, name))
    except OSError:
        pass


def enable() -> str | None:
    """Turn the persistent cache on (idempotent); returns JAX's cache folder in
    use, or None (off, or the folder is not safe to use)."""
    with _LOCK:
        current = jax.config.jax_compilation_cache_dir
        if current:
            return current
        root = cache_dir()
        if root is None:
            return None
        xla, digests = _subfolder(_XLA_DIR), _subfolder(_DIGESTS_DIR)
        if xla is None or digests is None:
            return None
        _forget_legacy(root)
        _sweep(xla, digests)  # before JAX may read any of them
        _STATE["xla"] = xla
        jax.config.update("jax_compilation_cache_dir", xla)
        # Cache every program, not only those that took more than a second to compile:
        # loading a small program costs milliseconds, compiling it a good part of a second.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        # XLA's own caches (GPU autotuning) would be files that nothing checks.
        jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
        atexit.register(record_new_entries)
        return xla


# -- phongfit's programs, stored as serialized StableHLO --------------------------------


@functools.lru_cache(maxsize=1)
def _environment() -> str:
    """What else decides a compiled program: phongfit's source, JAX, the machine."""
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
    parts = (jax.__version__, _jaxlib_version(), backend.platform, backend.platform_version,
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


def _program_file(text: str) -> str | None:
    if " at 0x" in text:  # a static value without a stable repr: not comparable across processes
        return None
    root = cache_dir()
    if root is None:
        return None
    env = _environment()
    digest = hashlib.sha256((env + text).encode()).hexdigest()
    return os.path.join(root, _PROGRAMS_DIR, env[:24], digest[:40] + _SUFFIX)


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


# The pytree structure of a program's outputs, as JSON: tuples, lists, dicts with
# string keys, None, array leaves, and phongfit's own equinox Modules (by their
# dataclass fields; static fields must be JSON values). Anything else: the program
# is kept in memory only.

_LEAF = {"t": "leaf"}


class _Unstorable(Exception):
    pass


def _static_json(value):
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, tuple):
        return {"tuple": [_static_json(v) for v in value]}
    raise _Unstorable(type(value).__name__)


def _static_value(data):
    if isinstance(data, dict):
        return tuple(_static_value(v) for v in data["tuple"])
    return data


def _encode(obj):
    import equinox as eqx

    if obj is None:
        return {"t": "none"}
    if isinstance(obj, (jax.Array, np.ndarray, jax.ShapeDtypeStruct)):
        return _LEAF
    if type(obj) is tuple or type(obj) is list:
        return {"t": type(obj).__name__, "c": [_encode(v) for v in obj]}
    if type(obj) is dict and all(isinstance(k, str) for k in obj):
        return {"t": "dict", "c": {k: _encode(v) for k, v in obj.items()}}
    cls = type(obj)
    if isinstance(obj, eqx.Module) and cls.__module__.split(".")[0] == "phongfit" and "<" not in cls.__qualname__:
        fields, statics = {}, {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if f.metadata.get("static", False):
                statics[f.name] = _static_json(value)
            else:
                fields[f.name] = _encode(value)
        return {"t": "module", "m": cls.__module__, "q": cls.__qualname__, "c": fields, "s": statics}
    raise _Unstorable(cls.__name__)


def _decode(data, leaves):
    """The object `data` describes, its leaves taken in order from the iterator `leaves`."""
    import equinox as eqx

    kind = data["t"]
    if kind == "leaf":
        return next(leaves)
    if kind == "none":
        return None
    if kind in ("tuple", "list"):
        items = [_decode(v, leaves) for v in data["c"]]
        return tuple(items) if kind == "tuple" else items
    if kind == "dict":
        return {k: _decode(v, leaves) for k, v in data["c"].items()}
    if kind == "module":
        module = data["m"]
        if module.split(".")[0] != "phongfit":
            raise ValueError("a class from outside phongfit")
        cls = importlib.import_module(module)
        for part in data["q"].split("."):
            cls = getattr(cls, part)
        if not (isinstance(cls, type) and issubclass(cls, eqx.Module)):
            raise ValueError("not an equinox Module")
        obj = object.__new__(cls)  # as equinox's own unflattening builds a Module
        names = {f.name for f in dataclasses.fields(cls)}
        if set(data["c"]) | set(data["s"]) != names:
            raise ValueError("the fields differ")
        for f in dataclasses.fields(cls):
            if f.name in data["c"]:
                value = _decode(data["c"][f.name], leaves)
            else:
                value = _static_value(data["s"][f.name])
            object.__setattr__(obj, f.name, value)
        return obj
    raise ValueError(f"unknown node {kind!r}")


def _structure(data, num_leaves: int):
    """The treedef `data` describes (checked to have `num_leaves` leaves)."""
    example = _decode(data, iter(range(num_leaves)))
    treedef = jax.tree_util.tree_structure(example)
    if treedef.num_leaves != num_leaves:
        raise ValueError("another number of outputs")
    return treedef


def _versions() -> dict:
    return {"format": _FORMAT, "jax": jax.__version__, "jaxlib": _jaxlib_version()}


def _digest(header: dict, payload: bytes) -> str:
    """SHA-256 of an entry's header (less its digest) and payload."""
    h = hashlib.sha256(json.dumps({k: v for k, v in header.items() if k != "sha256"}, sort_keys=True).encode())
    h.update(b"\n")
    h.update(payload)
    return h.hexdigest()


def write_entry(path: str, kind: str, key_text: str, payload: bytes, **extra) -> None:
    """Store `payload` at `path` (whole or not at all) behind a header: the entry's
    kind, the format, JAX's and jaxlib's versions, the SHA-256 of its key text, what
    `extra` adds (JSON values), and a SHA-256 of all that and the payload."""
    header = {"kind": kind, **_versions(), "key": hashlib.sha256(key_text.encode()).hexdigest(),
              "size": len(payload), **extra}
    header["sha256"] = _digest(header, payload)
    _write(path, _MAGIC + json.dumps(header, sort_keys=True, separators=(",", ":")).encode() + b"\n" + payload)


def read_entry(path: str, kind: str, key_text: str) -> tuple[bytes, dict]:
    """`(payload, header)` of an entry `write_entry` stored, checked: ValueError (or
    OSError) where it is not one, is of another kind, format, version or key, or where
    its bytes do not match its digest (truncated, corrupt, tampered)."""
    with open(path, "rb") as f:
        data = f.read()
    if not data.startswith(_MAGIC):
        raise ValueError("not a phongfit cache entry")
    end = data.find(b"\n", len(_MAGIC))
    if end < 0:
        raise ValueError("truncated")
    header = json.loads(data[len(_MAGIC) : end])
    payload = data[end + 1 :]
    if not isinstance(header, dict):
        raise ValueError("no header")
    expected = {"kind": kind, **_versions(), "key": hashlib.sha256(key_text.encode()).hexdigest()}
    for name, value in expected.items():
        if header.get(name) != value:
            raise ValueError(f"another {name}")
    if header.get("size") != len(payload) or header.get("sha256") != _digest(header, payload):
        raise ValueError("the entry does not match its digest")
    return payload, header


def _entry_folder(path: str) -> None:
    """Create a program's environment folder (`0o700`); prune the others."""
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        _make(os.path.dirname(folder))
        _make(folder)
        _prune(folder)


class _Loaded:
    """A compiled flat program called with the original pytree arguments."""

    def __init__(self, compiled, out_tree):
        self._compiled = compiled
        self._out_tree = out_tree

    def __call__(self, *args, **kwargs):
        out = self._compiled(*jax.tree_util.tree_leaves((args, kwargs)))
        return jax.tree_util.tree_unflatten(self._out_tree, out)


#: XLA options of phongfit's compiles (read by the CPU compiler only). XLA's MLIR
#: fusion emitters (its default) take about twice the compile time of its classic
#: elemental emitters (docs/latency.md, "Compile options"), and the code of the
#: fit's programs runs as fast or faster with the classic ones. A frame's programs
#: (the visibility pass, 10-60% slower with them, and the render's image, 1.47x
#: slower at 81,920 triangles) are compiled in tiers (`Program(..., xla_defaults=True)`,
#: `_Tiered`): with these options for their first calls, with XLA's defaults after.
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
# Set to False when this JAX refuses an option (one line logged, then the defaults).
_OPTIONS_OK = {"ok": True}


def _switch(name: str, default: bool = False) -> bool:
    """An on/off environment variable of phongfit's (`off`, `0`, `false`, `no`: off;
    any other value: on; unset or empty: `default`)."""
    value = os.environ.get(name, "").strip().lower()
    return default if not value else value not in OFF


def compiler_options() -> dict | None:
    """The XLA options phongfit compiles its programs with (None: XLA's defaults).
    `PHONGFIT_XLA_DEFAULTS=1` keeps XLA's defaults (for comparisons)."""
    if not _OPTIONS_OK["ok"] or _switch("PHONGFIT_XLA_DEFAULTS"):
        return None
    # CPU options only: other backends' compilers do not read them.
    return dict(CPU_COMPILER_OPTIONS)


def compile_lowered(lowered, xla_defaults: bool = False):
    """`lowered.compile()` with phongfit's compiler options (`compiler_options()`;
    XLA's own with `xla_defaults`)."""
    options = None if xla_defaults else compiler_options()
    if options is None:
        return lowered.compile()
    try:
        return lowered.compile(compiler_options=options)
    except Exception as e:  # noqa: BLE001 -- a JAX that does not know an option
        if "option" not in str(e).lower() and "flag" not in str(e).lower():
            raise
        _OPTIONS_OK["ok"] = False
        LOG.info("XLA refused phongfit's compiler options %s (%s): compiling with its defaults", options, e)
        return lowered.compile()


#: phongfit's compile threads, made on first use: "compile" for the programs a call
#: will wait for (`load_or_compile(..., background=True)`; another name, e.g. "side",
#: for one that should not queue behind them: `background="side"`), "tune" for a tiered
#: program's tuned code (`_Tiered`), which nobody waits for.
_COMPILER: dict = {}


def _pool(name: str):
    with _LOCK:
        pool = _COMPILER.get(name)
        if pool is None:
            pool = _COMPILER[name] = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"phongfit-{name}")
        return pool


def _in_background(job, pool: str = "compile"):
    """`job()` (an XLA compile: it releases the GIL) on one of phongfit's compile
    threads, as a callable that waits for it on its first call. The "compile"
    thread: a cold render's image program compiles there while its visibility pass
    compiles on the caller's (a machine of 2 cores compiles both at once); an error
    is raised by the call. `PHONGFIT_COMPILE_THREAD=0` compiles on the caller's
    thread instead (A/B runs)."""
    if not _switch("PHONGFIT_COMPILE_THREAD", True):  # (A/B runs)
        return job()

    def compile_and_record():
        compiled = job()
        record_new_entries()
        return compiled

    return _Later(_pool(pool).submit(compile_and_record))


class _Exiting(Exception):
    """A tuning compile not started because the interpreter is exiting."""


def _tune(lowered):
    """A tiered program's tuned code, compiled on the "tune" thread (`_Tiered`). A
    compile still waiting there when the interpreter exits is dropped (the main
    thread has ended: the interpreter then joins the threads before its exit
    handlers), so that a process does not wait at exit for code it will not run;
    one already compiling ends first."""

    def job():
        if not threading.main_thread().is_alive():
            raise _Exiting("the interpreter is exiting")
        return compile_lowered(lowered, True)

    return _in_background(job, "tune")


class _Later:
    """A program compiling on phongfit's compile thread: called, it waits for it."""

    def __init__(self, future):
        self._future = future
        self._compiled = None

    def done(self) -> bool:
        """Whether the compile has ended (compiled or failed)."""
        return self._future.done()

    def failed(self) -> BaseException | None:
        """The compile's error, once it has ended with one (else None)."""
        return self._future.exception() if self._future.done() else None

    def wait(self) -> float:
        """Wait for the compile (its error is raised here); the seconds waited (0 once
        it has been waited for)."""
        if self._compiled is not None:
            return 0.0
        t0 = time.perf_counter()
        self._compiled = self._future.result()
        return time.perf_counter() - t0

    def __call__(self, *args, **kwargs):
        self.wait()
        return self._compiled(*args, **kwargs)


def wait_compiled(program) -> float:
    """Wait until `program` (what `load_or_compile` returned) has compiled, when it
    compiles on a compile thread (`background`), so that a caller can count the
    wait as compile time rather than run time (`fit`): the seconds waited, 0 when
    it was compiled already or waited for before."""
    inner = program._compiled if isinstance(program, _Loaded) else program
    return inner.wait() if isinstance(inner, _Later) else 0.0


def settle() -> None:
    """Wait until every compile phongfit's compile threads were given so far has
    ended (benchmarks call it before timing tuned frames: `_Tiered`)."""
    for name in list(_COMPILER):
        pool = _COMPILER.get(name)
        if pool is not None:
            pool.submit(lambda: None).result()  # (one thread each: it runs after all of them)


#: A tiered program (`_Tiered`) asks for its tuned code on this call: the quick
#: code's frames are 1.08-1.63x slower at 512² (1,280 to 81,920 triangles: 1-25 ms)
#: and the tuned code costs a compile of 1-2 s of CPU, so a program called a few
#: times (a test, a fit's few views) keeps its quick code.
TUNE_AT_CALL = 8


def _tiers_on() -> bool:
    """`PHONGFIT_TIERS=0` compiles a tiered program's tuned code on its first call
    (as phongfit did before tiers: for A/B runs)."""
    return _switch("PHONGFIT_TIERS", True)


class _Tiered:
    """A frame's program (`Program(..., xla_defaults=True)`) in two tiers. Its first
    calls run the quick code: compiled with phongfit's options, XLA's classic
    emitters, in about half the time. At its `TUNE_AT_CALL`-th call, the same
    lowered module is compiled with XLA's defaults (its fusion emitters) on
    phongfit's "tune" thread (`_tune`: not the thread of the compiles that calls
    wait for, so a first frame never waits behind a tuning); the calls go on with
    the quick code until that has ended, then run the tuned one (10-60% faster on
    large meshes). A process that calls a program a few times, such as the README's
    job, never pays for the second compile; JAX's persistent cache keeps both
    codes. A failed tuning compile is logged and the quick code kept."""

    def __init__(self, quick, lowered):
        self._code = quick
        self._lowered = lowered
        self._calls = 0  # (None once the tuned code runs, or its compile failed)
        self._tuned = None
        self._lock = threading.Lock()

    def _step(self) -> None:
        with self._lock:
            if self._calls is None:
                return
            if self._tuned is None:
                self._calls += 1
                if self._calls >= TUNE_AT_CALL:
                    lowered, self._lowered = self._lowered, None
                    self._tuned = _tune(lowered)
            elif self._tuned.done():
                error = self._tuned.failed()
                if error is None:
                    self._code = self._tuned
                else:
                    LOG.info("a frame program's tuned compile failed (%s): its quick code stays", error)
                self._calls = None

    def __call__(self, *args, **kwargs):
        if self._calls is not None:
            self._step()
        return self._code(*args, **kwargs)


def _compile(lowered, xla_defaults: bool, background: bool | str):
    """`lowered` compiled: on the compile thread with `background` (True: "compile",
    or the named thread); a program whose
    steady code needs XLA's defaults (`xla_defaults`) in tiers (`_Tiered`), unless
    phongfit's options are XLA's defaults or `PHONGFIT_TIERS=0`."""
    tiered = xla_defaults and _tiers_on() and compiler_options() is not None
    options = False if tiered else xla_defaults
    if background:
        pool = background if isinstance(background, str) else "compile"
        code = _in_background(lambda: compile_lowered(lowered, options), pool)
    else:
        code = compile_lowered(lowered, options)
    return _Tiered(code, lowered) if tiered else code


def _compile_exported(exported, leaves, loaded: bool, xla_defaults: bool = False, background: bool | str = False):
    """Compile an exported program (`_compile`): JAX's persistent cache supplies the
    code when an earlier process compiled the same module. For a `loaded` one (a
    cache hit expected), the warning JAX gives where it cannot read its entry
    (possible only while another process writes it: the sweep removed any other) is
    silenced, under the lock, as `warnings.catch_warnings` is not thread-safe: that
    case is a cache miss, and must not stop a job run with warnings as errors."""
    lowered = jax.jit(exported.call).lower(*leaves)
    if not loaded:
        return _compile(lowered, xla_defaults, background)
    with _LOCK, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_JAX_CACHE_WARNINGS)
        return _compile(lowered, xla_defaults, False)


def _export(flat, leaves):
    """`jax.export` of `flat` on `leaves`, its MLIR locations without Python
    tracebacks: a module a third the size, which a later process parses faster."""
    with _LOCK:
        previous = jax.config.jax_include_full_tracebacks_in_locations
        jax.config.update("jax_include_full_tracebacks_in_locations", False)
        try:
            return jax.export.export(jax.jit(flat))(*leaves)
        finally:
            jax.config.update("jax_include_full_tracebacks_in_locations", previous)


_GC = {"depth": 0, "was_enabled": False}


@contextlib.contextmanager
def _collector_paused():
    """Python's cyclic garbage collector off while a program is traced and lowered
    (then on again, as it was): a trace makes hundreds of thousands of short-lived
    objects, and each of the collections they set off walks every object of the
    process (JAX's, SciPy's, the user's). The README's cold job spent 0.43 s in
    them; what is cyclic garbage is collected by the next collection after."""
    with _LOCK:
        if _GC["depth"] == 0:
            _GC["was_enabled"] = gc.isenabled()
            gc.disable()
        _GC["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _GC["depth"] -= 1
            if _GC["depth"] == 0 and _GC["was_enabled"]:
                gc.enable()


_EXIT = {"hooked": False}


def _freeze_at_exit() -> bool:
    """Whether `_at_exit` freezes the collector (`PHONGFIT_EXIT_GC=1` keeps the
    interpreter's last collections)."""
    return not _switch("PHONGFIT_EXIT_GC")


def _at_exit() -> None:
    """At interpreter exit, after the other exit handlers registered since phongfit's
    first compile (`atexit` runs them last registered first): `gc.freeze()`, so that
    the interpreter's last garbage collections skip the objects alive at that point.
    A process that traced phongfit's programs holds millions of objects (JAX's
    traces and caches); those collections took 0.4-0.6 s of the README job's 7 s,
    after its last statement. What changes: objects in reference cycles that are
    still alive at exit are freed with the process, their `__del__` not run, which
    Python does not promise anyway ("It is not guaranteed that `__del__()` methods
    are called for objects that still exist when the interpreter exits", the data
    model). Exit handlers, `weakref.finalize` and objects freed by their reference
    counts run as before. `PHONGFIT_EXIT_GC=1` turns it off."""
    if _freeze_at_exit():
        gc.freeze()


def _hook_exit() -> None:
    with _LOCK:
        if not _EXIT["hooked"]:
            _EXIT["hooked"] = True
            atexit.register(_at_exit)


def load_or_compile(key, fn, args=(), kwargs=None, xla_defaults: bool = False, background: bool | str = False):
    """The compiled program of `fn` (a function JAX can trace, e.g. a `jax.jit`) on
    `args` and `kwargs` (pytrees of arrays), called as `compiled(*args, **kwargs)`.
    `key` is a tuple with a stable repr that says everything static about it. See
    `_load_or_compile`, which this calls with the garbage collector paused
    (`_collector_paused`). The first call sets up `_at_exit`."""
    if not _EXIT["hooked"]:
        _hook_exit()
    with _collector_paused():
        return _load_or_compile(key, fn, args, kwargs, xla_defaults, background)


def _load_or_compile(key, fn, args=(), kwargs=None, xla_defaults: bool = False, background: bool | str = False):
    """`load_or_compile`'s work. Where the cache is on, the program is loaded from `$PHONGFIT_CACHE_DIR/programs`
    when an earlier process stored it (checked: see the module docstring), else
    exported (`jax.export`), stored for the next process and compiled; JAX's
    persistent cache then keeps its compiled code. Without a cache (or for a key
    without a stable repr), `jax.jit(fn).lower(...).compile()`. Compiled with
    phongfit's XLA options (`compiler_options`); with `xla_defaults`, in tiers:
    those first, XLA's own from its `TUNE_AT_CALL`-th call (`_Tiered`).

    `args` may hold `jax.ShapeDtypeStruct`s (the program is called later with
    arrays of those shapes). With `background`, a program that has to be compiled
    is traced and lowered here and compiled on phongfit's compile thread (or the
    thread `background` names), while
    the caller goes on; its first call waits for it (`_in_background`)."""
    kwargs = {} if kwargs is None else kwargs

    def compile_now(lowered):
        return _compile(lowered, xla_defaults, background)

    settings = _settings()
    text = repr((key, settings))
    path = None if settings is None else _program_file(text)
    if path is None:
        return compile_now(jax.jit(fn).lower(*args, **kwargs))
    leaves, in_tree = jax.tree_util.tree_flatten((args, kwargs))
    if os.path.exists(path):
        try:
            payload, header = read_entry(path, "program", text)
            if header.get("environment") != _environment():
                raise ValueError("another environment")
            exported = jax.export.deserialize(bytearray(payload))
            out_tree = _structure(header["out"], len(exported.out_avals))
            loaded = _Loaded(_compile_exported(exported, leaves, True, xla_defaults), out_tree)
            os.utime(os.path.dirname(path))  # this environment's folder is in use
            return loaded
        except Exception:  # noqa: BLE001 -- unreadable, tampered, another build: compiled again
            pass
    box = {}

    def flat(*xs):
        a, k = jax.tree_util.tree_unflatten(in_tree, xs)
        out = fn(*a, **k)
        ys, box["tree"] = jax.tree_util.tree_flatten(out)
        box["example"] = out
        return ys

    try:
        exported = _export(flat, leaves)
    except Exception:  # noqa: BLE001 -- not exportable (a host callback, a custom call): not stored
        return compile_now(jax.jit(fn).lower(*args, **kwargs))
    try:
        out_data = _encode(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), box["example"]))
        if _structure(out_data, box["tree"].num_leaves) != box["tree"]:
            raise _Unstorable("the structure does not round-trip")
    except Exception:  # noqa: BLE001 -- outputs of another kind: this process only
        out_data = None
    compiled = _Loaded(_compile_exported(exported, leaves, False, xla_defaults, background), box["tree"])
    if out_data is not None:
        try:
            _entry_folder(path)
            write_entry(path, "program", text, bytes(exported.serialize()), environment=_environment(), out=out_data)
        except Exception:  # noqa: BLE001 -- a full disk, no flatbuffers: compiled again next time
            pass
    if not background:
        record_new_entries()
    return compiled


def _aval(x, abstract: bool = False):
    shape, dtype = getattr(x, "shape", None), getattr(x, "dtype", None)
    if abstract and isinstance(x, jax.ShapeDtypeStruct):
        return (tuple(shape), str(dtype), bool(getattr(x, "weak_type", False)))
    if shape is None or dtype is None or not isinstance(x, (np.ndarray, jax.Array)) or isinstance(x, jax.core.Tracer):
        return None  # (a tracer is a jax.Array too)
    return (tuple(shape), str(dtype), bool(getattr(x, "weak_type", False)))


#: Every `ProgramCache`, for `clear_caches` and `_relieve`.
_ALL_CACHES: "weakref.WeakSet[ProgramCache]" = weakref.WeakSet()
#: The last use of an entry, for the least recently used across all caches.
_USES = itertools.count()
#: Programs built by all caches; the maps are counted on every `_CHECK_EVERY`-th
#: (reading /proc/self/maps costs ~1 ms per 1,000 maps; a program holds ~100-3,000).
_BUILDS = itertools.count(1)
_CHECK_EVERY = 4


def clear_caches() -> None:
    """Drop every compiled program this process keeps in memory: phongfit's own
    (each `Program`'s and the fit's) and JAX's (`jax.clear_caches`). The programs
    stored on disk stay, so the next call loads its program instead of tracing it.

    Each compiled program holds its machine code in memory maps of its own (a
    render of the default scene: about 500), and Linux allows a process
    `vm.max_map_count` of them (65,530 by default). A process that keeps more
    than about a hundred such programs runs out, and then XLA and `malloc` fail
    (`Failed to materialize symbols`, `SystemError`, a silent exit). phongfit
    drops its own least recently used programs by itself when the process's maps
    pass half that limit (`MAP_BUDGET`); call this to drop JAX's as well, e.g.
    between unrelated batches of work in a long-running process.

    It also drops the device geometry and the visibility passes kept for the
    meshes in use (`_sources.GEOMETRY`, `_sources.VISIBILITY`: up to 512 and 256
    MiB), which hold no memory maps."""
    for cache in list(_ALL_CACHES):
        cache.clear()
    for clear in _CLEARED_WITH:
        clear()
    jax.clear_caches()


#: What else `clear_caches` empties (`register_clear`).
_CLEARED_WITH: list = []


def register_clear(fn) -> None:
    """Have `clear_caches` call `fn()` too (a cache of another module)."""
    _CLEARED_WITH.append(fn)


def _map_limit() -> int | None:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


#: The number of memory maps above which phongfit drops compiled programs (half
#: of Linux's `vm.max_map_count`; None where there is no such limit to read).
MAP_BUDGET = None if (_limit := _map_limit()) is None else _limit // 2


def maps_in_use() -> int | None:
    """How many memory maps this process holds (Linux), else None."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def _relieve() -> None:
    """Where the process holds more than `MAP_BUDGET` memory maps, drop the least
    recently used half of phongfit's compiled programs (all caches together), and,
    if that is not enough, JAX's caches too (`clear_caches`), logging one line."""
    if MAP_BUDGET is None:
        return
    used = maps_in_use()
    if used is None or used <= MAP_BUDGET:
        return
    entries = sorted(((use, key, cache) for cache in list(_ALL_CACHES) for key, use in cache._uses()), key=lambda e: e[0])
    for _, key, cache in entries[: (len(entries) + 1) // 2]:
        cache._drop(key)
    after = maps_in_use()
    if after is not None and after > MAP_BUDGET:
        clear_caches()
        after = maps_in_use()
    LOG.info("%d memory maps in use (budget %d): compiled programs dropped, %s now", used, MAP_BUDGET, after)


class ProgramCache:
    """Compiled programs in memory, keyed by everything static (thread-safe; the
    oldest is dropped beyond `maxsize`, and the least recently used of all caches
    when the process's memory maps pass `MAP_BUDGET`): the fit's
    (`fit._solve.PROGRAMS`) and each `Program`'s."""

    def __init__(self, maxsize: int = 64):
        self._lock = threading.Lock()
        self._items: dict = {}
        self._used: dict = {}
        self._maxsize = maxsize
        _ALL_CACHES.add(self)

    def get(self, key, build):
        """`(compiled, seconds spent compiling now)`: built on the first use of `key`."""
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._used[key] = next(_USES)
                return hit, 0.0
        t0 = time.perf_counter()
        compiled = build()
        seconds = time.perf_counter() - t0
        with self._lock:
            if len(self._items) >= self._maxsize:
                self._drop_locked(next(iter(self._items)))
            self._items[key] = compiled
            self._used[key] = next(_USES)
        if next(_BUILDS) % _CHECK_EVERY == 0:
            _relieve()
        return compiled, seconds

    def _uses(self) -> list:
        with self._lock:
            return list(self._used.items())

    def _drop_locked(self, key) -> None:
        self._items.pop(key, None)
        self._used.pop(key, None)

    def _drop(self, key) -> None:
        with self._lock:
            self._drop_locked(key)

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._used.clear()


class Program:
    """A jitted function (`static_argnames` as `jax.jit` takes them) whose concrete
    calls run ahead-of-time compiled programs, one per set of static arguments and
    argument avals, kept in memory and between processes (`load_or_compile`). Calls
    with traced arguments (inside the user's `jit`/`grad`), or with leaves that are
    not arrays, go through `jax.jit` as usual (or `jitted`, e.g. `eqx.filter_jit(fn)`)."""

    def __init__(self, fn, static_argnames=(), jitted=None, xla_defaults: bool = False):
        self.fn = fn
        self.xla_defaults = xla_defaults
        self.name = f"{fn.__module__}.{fn.__qualname__}"
        self._jit = jax.jit(fn, static_argnames=static_argnames)
        self.jitted = self._jit if jitted is None else jitted
        self.static_argnames = tuple(static_argnames)
        self._params = list(inspect.signature(fn).parameters)
        # The first position a static argument may be given at (as jax.jit allows).
        self._first_static = min((self._params.index(k) for k in static_argnames if k in self._params), default=None)
        self._items = ProgramCache()
        functools.update_wrapper(self, fn)

    def _split(self, args, kwargs):
        """`(statics, args, kwargs)` of a call: the static arguments by name."""
        statics = {k: kwargs.pop(k) for k in self.static_argnames if k in kwargs}
        if self._first_static is not None and len(args) > self._first_static:
            # Positional arguments from the first static one on, by name.
            cut = self._first_static
            for name, value in zip(self._params[cut:], args[cut:]):
                (statics if name in self.static_argnames else kwargs)[name] = value
            args = args[:cut]
        return statics, args, kwargs

    def _entry(self, statics, args, kwargs, abstract=False):
        """`(key, build)` of a call's program, or None where the call is traced
        (`build(background)` compiles it: `load_or_compile`)."""
        settings = _settings()
        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        avals = tuple(_aval(x, abstract) for x in leaves)
        if settings is None or None in avals:
            return None
        key = (tuple(sorted(statics.items())), treedef, avals, settings)
        fn = functools.partial(self.fn, **statics)
        name = (self.name, str(treedef), key[0], avals)
        return key, lambda background=False: load_or_compile(name, fn, args, kwargs, self.xla_defaults, background)

    def __call__(self, *args, **kwargs):
        statics, args, kwargs = self._split(args, kwargs)
        entry = self._entry(statics, args, kwargs)
        if entry is None:
            return self.jitted(*args, **kwargs, **statics)
        key, build = entry
        compiled, _ = self._items.get(key, build)
        return compiled(*args, **kwargs)

    def ahead(self, *args, **kwargs) -> None:
        """Start compiling the program of a later call on arguments of these shapes
        (arrays or `jax.ShapeDtypeStruct`s, statics by name as `__call__` takes them):
        traced and lowered now, compiled on phongfit's compile thread while the
        caller goes on (`load_or_compile(..., background=True)`). Nothing happens
        where the program is in memory already, or where the call would be traced."""
        entry = self._entry(*self._split(args, kwargs), abstract=True)
        if entry is not None:
            key, build = entry
            self._items.get(key, lambda: build(background=True))

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return len(self._items)

    def clear_cache(self) -> None:
        self._items.clear()
        self.jitted.clear_cache()


def program(fn=None, *, static_argnames=(), xla_defaults: bool = False):
    """`Program` as a decorator (`@program` or `@program(static_argnames=...)`)."""
    if fn is None:
        return functools.partial(program, static_argnames=static_argnames, xla_defaults=xla_defaults)
    return Program(fn, static_argnames, xla_defaults=xla_defaults)
