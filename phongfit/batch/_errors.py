"""The error of the executors, apart so that `_run` and `_executors` both import it
(no import circle)."""


class ExecutorError(RuntimeError):
    """The executor cannot go on (a worker died, no scheduler); one line."""
