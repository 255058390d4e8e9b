"""Live progress of a fit, for callers that ask for it, without module state per fit."""

import threading
from collections.abc import Callable

import jax


class _Reporters:
    """Live-progress receivers of the fits that asked for one, by token (thread-safe)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._next = 0
        self._by_token: dict[int, Callable] = {}

    def open(self, fn: Callable) -> int:
        with self._lock:
            self._next += 1
            self._by_token[self._next] = fn
            return self._next

    def close(self, token: int) -> None:
        with self._lock:
            self._by_token.pop(token, None)

    def __call__(self, token, step, rmse) -> None:
        fn = self._by_token.get(int(token))
        if fn is not None:
            fn(int(step), float(rmse))


REPORTERS = _Reporters()


def report(token, step, rmse):
    """In a program built with live progress: tell the host about one iteration."""
    if token is not None:
        jax.debug.callback(REPORTERS, token, step, rmse, ordered=True)


