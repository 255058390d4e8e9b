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
    made = []
    try:
        with _signals.critical():
            fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
            os.close(fd)
            made.append(tmp)
            _signals.register(tmp)
    except BaseException:  # a signal that came while it was made
        for tmp in made:
            _remove(tmp)
        raise
    return made[0]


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
    tmp, renamed = None, False
    try:
        tmp = _temporary(folder, "." + os.path.basename(path) + ".", ".tmp" + suffix)
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        with _signals.critical():  # not after a signal, even a swallowed one
            os.replace(tmp, path)
            renamed = True
            _signals.forget(tmp)
    except BaseException:
        if tmp is not None and not renamed:
            _remove(tmp)
        raise


def probe_folder(folder) -> None:
    """Create and remove a file in `folder`: raises `OSError` when it cannot be
    written (tried, not guessed: `os.access` says yes to root on a read-only file
    system)."""
    _remove(_temporary(os.fspath(folder), ".phongfit-probe.", ""))
