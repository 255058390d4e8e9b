"""Input files: regular files only, with a size cap, read whole.

Every path phongfit reads (scene files, meshes, images, photometric-stereo
folders) goes through `read_input`: a FIFO, a device (`/dev/zero`), a folder or a
file over the cap is refused with one line before anything is read, and the
file is opened without blocking (`O_NONBLOCK`) and checked again on the open
descriptor, so that swapping a FIFO in after the check cannot hang the process.
Callers turn `InputFileError` into their own one-line error that names the field.
"""

import os
import stat

from ._errors import PhongfitError

MiB = 1 << 20
GiB = 1 << 30

#: The size caps (docs/scene_format.md lists them).
MAX_BYTES = {
    "scene": 64 * MiB,
    "mesh": 2 * GiB,
    "image": 1 * GiB,
    "text": 16 * MiB,
}


class InputFileError(PhongfitError, ValueError):
    """An input path is not a readable regular file within its size cap (one line)."""


def _size(n: int) -> str:
    for unit, k in (("GiB", GiB), ("MiB", MiB), ("KiB", 1 << 10)):
        if n >= k:
            return f"{n / k:.3g} {unit}"
    return f"{n} bytes"


def _why(err: OSError) -> str:
    if isinstance(err, FileNotFoundError):
        return "no such file"
    return (err.strerror or str(err)).lower()


def _check_stat(st: os.stat_result, path: str, kind: str, max_bytes: int) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise InputFileError(f"{path}: is a folder, not a {kind} file")
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(f"{path}: not a regular file (a FIFO, socket or device cannot be a {kind} file)")
    if st.st_size > max_bytes:
        raise InputFileError(
            f"{path}: {_size(st.st_size)}, more than the {_size(max_bytes)} limit for a {kind} file"
        )


def check_input(path, kind: str, max_bytes: int | None = None) -> str:
    """`path` as a string, after checking that it is a regular file within the
    cap of `kind` (a key of `MAX_BYTES`); raises `InputFileError`."""
    path = os.fspath(path)
    cap = MAX_BYTES[kind] if max_bytes is None else max_bytes
    try:
        st = os.stat(path)
    except OSError as err:
        raise InputFileError(f"{path}: cannot read the {kind} file ({_why(err)})") from None
    except ValueError as err:  # a NUL byte in the name: no file can have it
        raise InputFileError(f"{path!r}: not a file name ({err})") from None
    _check_stat(st, path, kind, cap)
    return path


def read_input(path, kind: str, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file within the cap of `kind`; raises `InputFileError`."""
    path = check_input(path, kind, max_bytes)
    cap = MAX_BYTES[kind] if max_bytes is None else max_bytes
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise InputFileError(f"{path}: cannot read the {kind} file ({_why(err)})") from None
    try:
        _check_stat(os.fstat(fd), path, kind, cap)
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, min(16 * MiB, cap + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > cap:
                raise InputFileError(f"{path}: more than the {_size(cap)} limit for a {kind} file")
        return b"".join(chunks)
    except OSError as err:
        raise InputFileError(f"{path}: cannot read the {kind} file ({_why(err)})") from None
    finally:
        os.close(fd)
