"""Compiled programs kept between processes (docs/conventions.md section 9).

On `import phongfit`, JAX's persistent compilation cache is pointed at
`$PHONGFIT_CACHE_DIR` (default `~/.cache/phongfit`), with no minimum compile time,
so that a second process that renders or fits a scene of the same static shape
loads its programs instead of compiling them. `PHONGFIT_CACHE_DIR=off` (or an
empty value) leaves JAX's configuration alone; so does a cache directory the
user has already configured (`jax_compilation_cache_dir`).

Programs with host callbacks cannot be cached: phongfit's have none, except a
render traced in float32 with a traced camera (its visibility pass runs on the
host) and a fit asked for live progress (`progress=`).
"""

import os

import jax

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
