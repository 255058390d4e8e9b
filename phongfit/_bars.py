"""Progress bars (rich) for work that takes more than a couple of seconds.

A bar shows only where someone can see it: on a terminal (stderr), unless
`quiet` is asked or `PHONGFIT_QUIET` is set, and only when rich is installed
(`pip install 'phongfit[progress]'`): without it the work runs the same, with no
bar (a bar is never needed to get a result, so its absence is no error). Elsewhere (CI logs, pipes, tests)
`progress` hands back a no-op, so callers write the same code either way:

    with progress("Mitsuba passes", total=len(passes)) as advance:
        for p in passes:
            ...
            advance()
"""

import contextlib
import os
import sys
from collections.abc import Iterator


def have_rich() -> bool:
    """Whether rich (the `progress` extra) is installed (looked up, not imported)."""
    from ._optional import available

    return available("rich")


def enabled(quiet: bool | None = None, stream=None) -> bool:
    """Whether a bar would be shown: not quiet, the stream is a terminal, and rich
    is installed."""
    if quiet or (quiet is None and os.environ.get("PHONGFIT_QUIET")):
        return False
    if not have_rich():
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


@contextlib.contextmanager
def progress(description: str, total: int | None = None, *, quiet: bool | None = None, unit: str = "") -> Iterator:
    """A rich progress bar on stderr, as a context that yields `advance(n=1)`.

    **Arguments:** `description`: what is being done; `total`: the number of
    steps (None: a spinner with the elapsed time); `quiet`: never show it
    (default: `PHONGFIT_QUIET`); `unit`: a rate column ("fits/s") when given.
    """
    if not enabled(quiet):
        yield lambda n=1: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class Rate(ProgressColumn):
        def render(self, task):
            speed = task.finished_speed or task.speed
            return Text(f"{speed:.1f} {unit}" if speed else f"- {unit}")

    columns = [SpinnerColumn(), TextColumn("{task.description}")]
    if total is not None:
        columns += [BarColumn(), MofNCompleteColumn()]
    if unit:
        columns.append(Rate())
    columns.append(TimeElapsedColumn())
    if total is not None:
        columns.append(TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n=1: bar.advance(task, n)
