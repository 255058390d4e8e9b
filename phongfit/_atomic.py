"""Files written whole or not at all.

The temporary file is removed on every exit path a process can catch: an
exception, `KeyboardInterrupt`, and (in the command line, whose handlers turn
them into `phongfit._signals.Interrupted`) SIGINT and SIGTERM, also when the
interrupt is swallowed on the way (the rename checks for a pending signal) or
arrives while the main thread is inside C code (the command line's watchdog
removes the registered temporary files before it exits). Only SIGKILL (or a
power cut) can leave one behind: a hidden `.NAME.*.tmp*` file beside `path`,
never a half-written `path` itself.
"""

import contextlib
import os
import tempfile

from . import _signals


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _temporary(folder: str, prefix: str, suffix: str) -> str:
    """Create an empty temporary file, registered for removal on a forced exit."""
    with _signals.files_lock:
        _signals.check()  # an interrupt that was swallowed: write nothing more
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
        _signals.register(tmp)
    os.close(fd)
    return tmp


def _remove(tmp: str) -> None:
    with contextlib.suppress(OSError):
        os.remove(tmp)
    _signals.forget(tmp)


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary file name in `path`'s folder to write to. When the block
    succeeds the file gets the permissions of a newly created file and is renamed
    to `path`; when it fails (any exception, `KeyboardInterrupt`, a signal) the
    temporary file is removed. `OSError` from creating the temporary file
    propagates before the block runs."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    tmp = _temporary(folder, "." + os.path.basename(path) + ".", ".tmp" + suffix)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        with _signals.files_lock:
            _signals.check()  # never commit after an interrupt, even a swallowed one
            os.replace(tmp, path)
            _signals.forget(tmp)
    except BaseException:
        _remove(tmp)
        raise


def probe_folder(folder) -> None:
    """Create and remove a file in `folder`: raises `OSError` when it cannot be
    written (tried, not guessed: `os.access` says yes to root on a read-only file
    system)."""
    tmp = _temporary(os.fspath(folder), ".phongfit-probe.", "")
    _remove(tmp)
