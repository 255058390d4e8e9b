r"""Levenberg-Marquardt with Moré's scaling, as an optimistix solver.

optimistix's `LevenbergMarquardt` damps with $\lambda I$: a step solves
$\min |J\delta + r|^2 + \lambda|\delta|^2$, so a parameter whose Jacobian column is
small (the shininess when few pixels see the highlight: the column's norm falls
like $s^{-1/2}$) is damped far more than the others and the solve crawls. Moré
(1978, "The Levenberg-Marquardt algorithm: implementation and theory") damps with
$\lambda D^2$ instead, $D$ the running maximum of the column norms of $J$, which
makes the iteration invariant to a rescaling of each parameter. `ScaledDampedNewton`
is that descent; `MoreLevenbergMarquardt` pairs it with optimistix's
`ClassicalTrustRegion` in optimistix's Gauss-Newton loop (the same acceptance and
termination as `optx.LevenbergMarquardt`).

The descent can also cap the step in some coordinates (`capped`, `cap`): the whole
step is shortened until none of them moves by more than `cap`. The fitter caps
log s at 1 (s changes by at most a factor e per step): the model is doubly
exponential in log s, so its linearisation holds only that far, and a long first
step that switches the highlight off (s -> 1e5) lowers the RSS, is accepted, and
leaves the solver on a plateau where nothing depends on s.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx


class _ScaledState(eqx.Module):
    jac: jax.Array  # (m, p) the Jacobian at the last accepted point
    residual: jax.Array  # (m,)
    scale: jax.Array  # (p,) Moré's D: the running maximum of the column norms


class ScaledDampedNewton(optx.AbstractDescent):
    r"""The step $\delta = \arg\min |J\delta + r|^2 + \lambda |D\delta|^2$ with
    $\lambda = 1 / \text{step size}$ (least squares on the stacked system, by QR),
    shortened so that no `capped` coordinate moves by more than `cap`."""

    capped: tuple = eqx.field(static=True, default=())
    cap: float = eqx.field(static=True, default=1.0)

    def init(self, y, f_info_struct):
        m = f_info_struct.residual.size
        return _ScaledState(jnp.zeros((m, y.size), y.dtype), jnp.zeros(m, y.dtype), jnp.zeros(y.size, y.dtype))

    def query(self, y, f_info, state):
        J = f_info.jac.as_matrix()
        scale = jnp.maximum(state.scale, jnp.sqrt(jnp.sum(J * J, axis=0)))
        return _ScaledState(J, f_info.residual.reshape(-1), scale)

    def step(self, step_size, state):
        dt = state.jac.dtype
        p = state.jac.shape[1]
        ok = step_size > jnp.finfo(dt).eps
        lam = jnp.where(ok, 1 / jnp.where(ok, step_size, 1), jnp.finfo(dt).max)
        d = jnp.where(state.scale > 0, state.scale, 1)
        A = jnp.concatenate([state.jac / d, jnp.sqrt(lam) * jnp.eye(p, dtype=dt)], 0)
        b = jnp.concatenate([state.residual, jnp.zeros(p, dt)])
        sol = lx.linear_solve(lx.MatrixLinearOperator(A), b, lx.QR(), throw=False)
        step = -sol.value / d
        if any(self.capped):
            big = jnp.max(jnp.where(jnp.asarray(self.capped), jnp.abs(step), 0))
            step = step * jnp.minimum(1, self.cap / jnp.where(big > 0, big, 1))
        return step, optx.RESULTS.promote(sol.result)


def _quiet(**kwargs) -> None:
    pass


class MoreLevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg-Marquardt with Moré's scaled damping (see the module docstring)."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: Any = ScaledDampedNewton()
    search: Any = optx.ClassicalTrustRegion()
    verbose: Callable = _quiet
