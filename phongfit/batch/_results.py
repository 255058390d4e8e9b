"""The results file: JSON lines appended whole, one write and one fsync per line.

A run killed at any moment (SIGKILL included) leaves only complete lines, but for
at most a last line cut short by a full disk or a crash inside the write; opening
the file again drops such a tail, and the ids of the complete lines are done.
"""

import json
import math
import os

from .._errors import PhongfitError


class ResultsFileError(PhongfitError, ValueError):
    """A results file that is not one phongfit wrote (one line)."""


def _plain(x):
    """Plain JSON: numpy scalars and arrays as Python values, non-finite floats as None."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "tolist"):
        return _plain(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def dumps(line: dict) -> str:
    return json.dumps(_plain(line), allow_nan=False, separators=(",", ":")) + "\n"


class ResultsFile:
    """Append-only results; `done` holds the ids already written (by this run or one before)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.done: dict = {}
        self.lines: list[dict] = []
        if os.path.exists(self.path):
            self._read()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)

    def _read(self):
        with open(self.path, "rb") as f:
            data = f.read()
        end = data.rfind(b"\n") + 1
        if end < len(data):  # a line cut short: not a result
            with open(self.path, "r+b") as f:
                f.truncate(end)
                os.fsync(f.fileno())
        for n, raw in enumerate(data[:end].splitlines(), 1):
            if not raw.strip():
                continue
            try:
                line = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise ResultsFileError(f"--out: {self.path}: line {n} is not JSON (not a phongfit results file?)") from None
            if not isinstance(line, dict) or "id" not in line:
                raise ResultsFileError(f"--out: {self.path}: line {n} has no \"id\" (not a phongfit results file?)")
            key = json.dumps(line["id"])
            if key not in self.done:
                self.done[key] = line
                self.lines.append(line)

    def has(self, job_id) -> bool:
        return json.dumps(job_id) in self.done

    def append(self, line: dict) -> None:
        """Write one result line whole (one `write`), then flush it to the disk."""
        data = dumps(line).encode("utf-8")
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self.done[json.dumps(line["id"])] = line
        self.lines.append(line)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
