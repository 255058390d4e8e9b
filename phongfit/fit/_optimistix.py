"""The solvers other than varpro: optimistix's, through its public entry points
(`optx.least_squares`, `optx.minimise`), with `Recording`, a solver that wraps the
chosen one and keeps the accepted iterates. Imported when such a solver is used
(optimistix takes 0.15 s to import), not by `import phongfit.fit`; `_solve`'s
docstring describes the coordinates they work in.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ._coordinates import SOLVERS, Coordinates, natural_residual
from ._lm import MoreLevenbergMarquardt, ScaledDampedNewton
from ._params import FitError
from ._progress import report
from ._varpro import profile_of


def make_solver(name: str, rtol: float, atol: float, capped: tuple = ()):
    """optimistix's solver `name`; for lm, `capped` marks the coordinates whose step
    is capped at 1 (log s)."""
    if name == "lm":
        return MoreLevenbergMarquardt(rtol=rtol, atol=atol, descent=ScaledDampedNewton(capped=capped, cap=1.0))
    if name == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise FitError(f"solver: unknown value {name!r} (expected one of: {', '.join(SOLVERS)})")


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


def _outer(dtype):
    """The solvers' own dtype: float64 whenever JAX has it (optimistix mixes its float
    constants with y's dtype), while the pixels are computed in the fit's dtype."""
    return jnp.float64 if jax.config.jax_enable_x64 else dtype


def solve(fs, name, rtol, atol, max_steps, data, base, v0, token):
    dt = v0.dtype
    outer = _outer(dt)
    scale = 1 / jnp.sqrt(sum(sd.count for sd in data))
    coords = Coordinates.of(fs, "linear" if name == "lm" else "log", data)
    model_data = coords.model_data(data)
    coords = eqx.tree_at(lambda c: c.log_peak, coords, coords.log_peak.astype(outer))

    def fn(z, args):
        r = (natural_residual(fs, coords.to_model(z).astype(dt), base, model_data) * scale).astype(outer)
        return r, jnp.sqrt(jnp.sum(r * r))

    inner = make_solver(name, rtol, atol, coords.s_mask)
    z0 = coords.of_v(v0.astype(outer))
    if name == "bfgs":
        solver = RecordingMinimiser(inner, max_steps, token)
        fmin = lambda z, args: (0.5 * fn(z, args)[1] ** 2, fn(z, args)[1])  # noqa: E731
        sol = optx.minimise(fmin, solver, z0, has_aux=True, max_steps=max_steps, throw=False)
    else:
        solver = RecordingLeastSquares(inner, max_steps, token)
        sol = optx.least_squares(fn, solver, z0, has_aux=True, max_steps=max_steps, throw=False)
    k = sol.stats["num_steps"]
    ys = sol.state.ys
    hist_v = jax.vmap(coords.to_v)(ys)

    def rmse_at(i):
        return jax.lax.cond(
            i < k,
            lambda: fn(ys[i], None)[1],
            lambda: jnp.asarray(jnp.nan, outer),
        )

    hist_r = jax.lax.map(rmse_at, jnp.arange(max_steps + 1))
    v = coords.to_v(sol.value).astype(dt)
    profile = profile_of(fs, data, base, rtol, atol)
    return v, k, _code(sol.result), coords.at_bound(sol.value), (hist_v.astype(dt), hist_r.astype(dt)), profile


