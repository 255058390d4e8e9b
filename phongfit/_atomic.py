"""Files written whole or not at all, and outputs committed together.

The temporary file is removed on every exit path a process can catch: an
exception, `KeyboardInterrupt`, and (in the command line, whose handlers turn
them into `phongfit._signals.Interrupted`) SIGINT and SIGTERM, also when the
interrupt is swallowed on the way (the rename checks for a pending signal) or
arrives while the main thread is inside C code (the command line's watchdog
removes the registered temporary files before it exits). Only SIGKILL (or a
power cut) can leave one behind: a hidden `.NAME.*.tmp*` file beside `path`,
never a half-written `path` itself.

`together()` makes the outputs of one command one commit: inside it, each
`atomic_path` stages its temporary file instead of renaming it, and when the
block ends without an error and without a signal they are all renamed, in one
`phongfit._signals.critical()` section (a signal that comes during the renames
waits until they are done, and the command then ends as a success: it is too late
to be undone); on an error or a signal before that, every staged file is removed
and every `path` is left as it was.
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


_staging: list[list] = []  # the open `together()` blocks' staged (temporary, path) pairs


def _rename(tmp: str, path: str) -> None:
    os.replace(tmp, path)


@contextlib.contextmanager
def together():
    """Inside the block, `atomic_path` stages its files; they replace their paths
    together when the block succeeds and no signal came (see the module's
    docstring), else none does. A `together()` inside another joins it."""
    if _staging:
        yield
        return
    staged: list = []
    _staging.append(staged)
    try:
        yield
    except BaseException:
        _staging.remove(staged)
        for tmp, _ in staged:
            _remove(tmp)
        raise
    _staging.remove(staged)
    done = 0
    try:
        with _signals.critical():  # not after a signal, even a swallowed one; one waits until all are renamed
            for tmp, path in staged:
                _rename(tmp, path)
                done += 1
                _signals.forget(tmp)
            _signals.committed()
    except BaseException:
        for tmp, _ in staged[done:]:
            _remove(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary file name in `path`'s folder to write to. When the block
    succeeds the file gets the permissions of a newly created file and is renamed
    to `path`; when it fails (any exception, `KeyboardInterrupt`, a signal) the
    temporary file is removed. Inside `together()` the rename waits for the end
    of that block. `OSError` from creating the temporary file propagates before
    the block runs."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    tmp, renamed = None, False
    try:
        tmp = _temporary(folder, "." + os.path.basename(path) + ".", ".tmp" + suffix)
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        if _staging:
            _staging[-1].append((tmp, path))  # `together()` renames it, or removes it
            renamed = True
            return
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
