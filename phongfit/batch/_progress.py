"""The progress bar of `fit_many`: done / total, fits per second, time left (rich,
imported only when a bar is shown; without rich (`phongfit[progress]`) none is)."""

import sys


def _rate_column():
    from rich.progress import ProgressColumn
    from rich.text import Text

    class Rate(ProgressColumn):
        """Fits per second over this run (jobs skipped as done are not counted)."""

        def render(self, task) -> Text:
            done = task.completed - task.fields.get("skipped", 0)
            elapsed = task.elapsed or 0.0
            rate = done / elapsed if elapsed > 0 else 0.0
            return Text(f"{rate:6.1f} fits/s")

    return Rate()


class Bar:
    """A rich progress bar on stderr, or nothing (`enabled` False, or None where
    `phongfit._bars` shows none: stderr not a terminal, or `PHONGFIT_QUIET`).
    `advance()` counts one finished job; the jobs skipped as done start the bar."""

    def __init__(self, total: int, skipped: int, enabled: bool | None = None):
        from .._bars import enabled as bars_enabled
        from .._bars import have_rich

        self.total, self.skipped, self.errors, self.seconds = total, skipped, 0, 0.0
        self.enabled = (bars_enabled(None, sys.stderr) if enabled is None else bool(enabled)) and have_rich()
        self._progress = None
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            console = Console(file=sys.stderr)
            self._progress = Progress(
                TextColumn("fit-many"),
                BarColumn(),
                MofNCompleteColumn(),
                _rate_column(),
                TextColumn("{task.fields[errors]} errors"),
                TextColumn("left"),
                TimeRemainingColumn(),
                console=console,
            )
            self._task = self._progress.add_task("fit-many", total=total, completed=skipped, skipped=skipped, errors=0)

    def advance(self, error: bool = False) -> None:
        self.errors += bool(error)
        if self._progress is not None:
            self._progress.update(self._task, advance=1, errors=self.errors)

    def __enter__(self):
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.stop()
