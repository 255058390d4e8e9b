"""The solve: one compiled program per free set, solver and data shape.

`"varpro"` runs `_varpro.varpro`. The other solvers are optimistix's, on all free
parameters at once in log space ($\\rho = e^z$, $s = e^u$), through its public
entry points (`optx.least_squares`, `optx.minimise`) with `Recording`, a solver that
wraps the chosen one and keeps each accepted iterate in its state: the history
needs no host callback, so the program can be kept in the persistent compilation
cache. Only when a caller asks for live progress (`progress=` in `fit`) does the
program report each iteration to the host (`jax.debug.callback`), and then the
history's times are measured rather than spread evenly over the solve.

Programs are compiled ahead of time (`jax.jit(...).lower(...).compile()`, so that
`fit` can report the compile time apart) and kept in `ProgramCache`, keyed by
everything static; nothing about a running fit lives at module level, so fits in
two threads do not interfere.
"""

import threading
import time
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ._model import residual
from ._params import FitError, FreeSet, Params
from ._progress import report
from ._varpro import varpro

SOLVERS = ("varpro", "lm", "gauss_newton", "dogleg", "bfgs")

#: Why a solve stopped.
REASONS = {
    0: "tolerances met",
    1: "step limit reached",
    2: "a non-finite value appeared",
    3: "the solver failed",
}


def make_solver(name: str, rtol: float, atol: float):
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise FitError(f"solver: unknown value {name!r} (expected one of: {', '.join(SOLVERS)})")


# -- optimistix with a recorded history ------------------------------------------------------


class _RecState(eqx.Module):
    inner: Any
    ys: jax.Array  # (max_steps + 1, p): the accepted iterate after each step
    k: jax.Array


class _Recording(eqx.Module):
    """Wraps an optimistix solver; its state also keeps the accepted iterates."""

    solver: Any
    max_steps: int = eqx.field(static=True)
    token: Any = None

    @property
    def rtol(self):
        return self.solver.rtol

    @property
    def atol(self):
        return self.solver.atol

    @property
    def norm(self):
        return self.solver.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        inner = self.solver.init(fn, y, args, options, f_struct, aux_struct, tags)
        ys = jnp.full((self.max_steps + 1, y.size), jnp.nan, y.dtype)
        return _RecState(inner, ys, jnp.array(0))

    def step(self, fn, y, args, options, state, tags):
        y, inner, aux = self.solver.step(fn, y, args, options, state.inner, tags)
        ys = state.ys.at[state.k].set(y)
        report(self.token, state.k + 1, aux)
        return y, _RecState(inner, ys, state.k + 1), aux

    def terminate(self, fn, y, args, options, state, tags):
        return self.solver.terminate(fn, y, args, options, state.inner, tags)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.solver.postprocess(fn, y, aux, args, options, state.inner, tags, result)


class RecordingLeastSquares(_Recording, optx.AbstractLeastSquaresSolver):
    pass


class RecordingMinimiser(_Recording, optx.AbstractMinimiser):
    pass


def _code(result) -> jax.Array:
    R = optx.RESULTS
    return jnp.where(
        result == R.successful,
        0,
        jnp.where(result == R.nonlinear_max_steps_reached, 1, jnp.where(result == R.nonfinite, 2, 3)),
    )


def natural_residual(fs: FreeSet, v, base: Params, data) -> jax.Array:
    """Model minus target at every fitted pixel of every scene, flattened."""
    _, unravel = fs.ravel(base)
    params = unravel(v)
    own = not fs.lights_free
    return jnp.concatenate([residual(sd, params, own) for sd in data])


def _outer(dtype):
    """The solvers' own dtype: float64 whenever JAX has it (optimistix mixes its float
    constants with y's dtype), while the pixels are computed in the fit's dtype."""
    return jnp.float64 if jax.config.jax_enable_x64 else dtype


def _optimistix(fs, name, rtol, atol, max_steps, data, base, v0, token):
    dt = v0.dtype
    outer = _outer(dt)
    scale = 1 / jnp.sqrt(sum(sd.count for sd in data))

    def fn(z, args):
        r = (natural_residual(fs, jnp.exp(z).astype(dt), base, data) * scale).astype(outer)
        return r, jnp.sqrt(jnp.sum(r * r))

    inner = make_solver(name, rtol, atol)
    z0 = jnp.log(v0).astype(outer)
    if name == "bfgs":
        solver = RecordingMinimiser(inner, max_steps, token)
        fmin = lambda z, args: (0.5 * fn(z, args)[1] ** 2, fn(z, args)[1])  # noqa: E731
        sol = optx.minimise(fmin, solver, z0, has_aux=True, max_steps=max_steps, throw=False)
    else:
        solver = RecordingLeastSquares(inner, max_steps, token)
        sol = optx.least_squares(fn, solver, z0, has_aux=True, max_steps=max_steps, throw=False)
    k = sol.stats["num_steps"]
    ys = sol.state.ys
    hist_v = jnp.exp(ys)

    def rmse_at(i):
        return jax.lax.cond(
            i < k,
            lambda: fn(ys[i], None)[1],
            lambda: jnp.asarray(jnp.nan, outer),
        )

    hist_r = jax.lax.map(rmse_at, jnp.arange(max_steps + 1))
    return jnp.exp(sol.value).astype(dt), k, _code(sol.result), jnp.array(False), (hist_v.astype(dt), hist_r.astype(dt))


def program(fs: FreeSet, solver: str, rtol: float, atol: float, max_steps: int, live: bool):
    """The whole solve as one function of (data, base, start[, token]), to be compiled once.

    It returns `(v, iterations, code, at_bound, (history_v, history_rmse))`."""

    def run(data, base, v0, token=None):
        if solver == "varpro":
            out = varpro(fs, data, base, max_steps, rtol, atol, token=token)
        else:
            out = _optimistix(fs, solver, rtol, atol, max_steps, data, base, v0, token)
        return out

    if live:
        return run
    return lambda data, base, v0: run(data, base, v0, None)


# -- compiled programs ---------------------------------------------------------------------


def shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((l.shape, str(l.dtype)) for l in leaves)


class ProgramCache:
    """Compiled fit programs, keyed by everything static (thread-safe)."""

    def __init__(self, maxsize: int = 64):
        self._lock = threading.Lock()
        self._items: dict = {}
        self._maxsize = maxsize

    def get(self, key, build: Callable[[], Any]):
        """`(compiled, seconds spent compiling now)`: built on the first use of `key`."""
        with self._lock:
            hit = self._items.get(key)
        if hit is not None:
            return hit, 0.0
        t0 = time.perf_counter()
        compiled = build()
        seconds = time.perf_counter() - t0
        with self._lock:
            if len(self._items) >= self._maxsize:
                self._items.pop(next(iter(self._items)))
            self._items[key] = compiled
        return compiled, seconds


PROGRAMS = ProgramCache()
