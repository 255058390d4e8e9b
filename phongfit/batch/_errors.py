"""The error of the executors, apart so that `_run` and `_executors` both import it
(no import circle)."""

from .._errors import PhongfitError


class ExecutorError(PhongfitError, RuntimeError):
    """The executor cannot go on (a worker died, no scheduler); one line."""
