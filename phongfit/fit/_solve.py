"""The solve: one compiled program per free set, solver and data shape.

`"varpro"` runs `_varpro.varpro`. The other solvers are optimistix's (`_optimistix`,
imported when one is used), on all free parameters at once, through its public
entry points (`optx.least_squares`, `optx.minimise`) with `Recording`, a solver
that wraps the chosen one and keeps each accepted iterate in its state: the history
needs no host callback, so the program can be kept between processes.

Their coordinates (`Coordinates`): `"lm"` (Levenberg-Marquardt with Moré's scaling,
`_lm`) works on the coefficients themselves, kept >= 0 as $\\rho = |z|$ (the model
is even in z, so a coefficient reaches 0, to the solver's tolerance, and can leave
it again; in log space 0 is infinitely far), on $u = \\log s$,
and measures the specular coefficient by the highlight it makes at the brightest
fitted point, $\\rho_s x_{max}^s$, rather than by $\\rho_s$: the image is nearly a
function of that product when few pixels see the highlight, and in $(\\rho_s, s)$
the valley along it is curved so that a local solver crawls. `"gauss_newton"`,
`"dogleg"` and `"bfgs"` work in log space ($\\rho = e^z$, $s = e^u$). Every solver
keeps $s$ in `S_BOUNDS` (u is reflected at the bounds, `Coordinates.log_s`) and
reports an answer on a bound.

Each program also returns the varpro profile (`_varpro.Profile`): for varpro its
own scan, for the others the scan and optimum that varpro finds, so that `fit` can
say when a solver stopped above the least RSS (a local minimum).

Only when a caller asks for live progress (`progress=` in `fit`) does the
program report each iteration to the host (`jax.debug.callback`), and then the
history's times are measured rather than spread evenly over the solve.

Programs are compiled ahead of time (`jax.jit(...).lower(...).compile()`, so that
`fit` can report the compile time apart) and kept in `ProgramCache`, keyed by
everything static; nothing about a running fit lives at module level, so fits in
two threads do not interfere.
"""


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._cache import ProgramCache
from ._model import map_logx, residual
from ._params import FreeSet, Params
from ._varpro import S_BOUNDS, log_peak, varpro

SOLVERS = ("varpro", "lm", "gauss_newton", "dogleg", "bfgs")

#: Why a solve stopped.
REASONS = {
    0: "tolerances met",
    1: "step limit reached",
    2: "a non-finite value appeared",
    3: "the solver failed",
}


def natural_residual(fs: FreeSet, v, base: Params, data) -> jax.Array:
    """Model minus target at every fitted pixel of every scene, flattened."""
    _, unravel = fs.ravel(base)
    params = unravel(v)
    own = not fs.lights_free
    return jnp.concatenate([residual(sd, params, own) for sd in data])


class Coordinates(eqx.Module):
    """The map from a solver's coordinates z to the free vector (see the module
    docstring): `"linear"` (lm) or `"log"` (the others).

    In the linear kind with rho_s and s both free, the residual is evaluated on
    scenes whose log x is relative to the brightest fitted point (`model_data`) and
    the rho_s entries of the model vector (`to_model`) are the highlight there,
    $\\rho_s x_{max}^s$: no $x_{max}^{-s}$ is ever formed, which overflows (float32
    from $s \\approx 88 / |\\log x_{max}|$). `to_v` gives the natural vector (rho_s
    itself: inf where it is beyond the float range)."""

    kind: str = eqx.field(static=True)
    s_mask: tuple = eqx.field(static=True)  # (p,) bools: the shininess entry
    amp_mask: tuple = eqx.field(static=True)  # (p,) bools: the rho_s entries, measured at x_max
    log_peak: jax.Array  # max log x over the fitted points (<= 0)

    @classmethod
    def of(cls, fs: FreeSet, kind: str, data) -> "Coordinates":
        names = [n for n, m in zip(fs.names(), fs.sizes()) for _ in range(m)]
        is_s = [n == "shininess" for n in names]
        is_amp = [kind == "linear" and fs.s_free and n == "rho_s" for n in names]
        return cls(kind, tuple(is_s), tuple(is_amp), log_peak(data))

    @property
    def is_s(self) -> np.ndarray:
        return np.asarray(self.s_mask, bool)

    @property
    def is_amp(self) -> np.ndarray:
        return np.asarray(self.amp_mask, bool)

    def _bounds(self, dt):
        return (jnp.asarray(float(np.log(b)), dt) for b in S_BOUNDS)

    def log_s(self, z):
        """log s from its coordinate: z folded into [log 1e-3, log 1e5] by reflection at
        the bounds (a triangle wave: slope +-1 everywhere, so that a step beyond a bound
        lands inside and can come back, where a clip would hold it with a zero slope)."""
        lo, hi = self._bounds(z.dtype)
        w = hi - lo
        t = jnp.mod(z - lo, 2 * w)
        return lo + jnp.where(t <= w, t, 2 * w - t)

    def model_data(self, data):
        """The scenes the residual is evaluated on (log x shifted when rho_s is measured at x_max)."""
        if not self.is_amp.any():
            return data
        m = self.log_peak.astype(data[0].y.dtype)
        return tuple(map_logx(sd, lambda sw, logx: jnp.where(sw > 0, logx - m, 0)) for sd in data)

    def to_model(self, z):
        """The free vector of the model on `model_data`."""
        s = jnp.exp(self.log_s(z))
        if self.kind == "log":
            return jnp.where(self.is_s, s, jnp.exp(z))
        return jnp.where(self.is_s, s, jnp.abs(z))

    def to_v(self, z):
        """The natural free vector."""
        v = self.to_model(z)
        if self.is_amp.any():
            s = jnp.sum(jnp.where(self.is_s, v, 0))
            v = jnp.where(self.is_amp, jnp.where(v == 0, 0, v * jnp.exp(-s * self.log_peak)), v)
        return v

    def of_v(self, v):
        """The coordinates of a natural free vector (the start)."""
        if self.kind == "log":
            return jnp.log(v)
        z = jnp.where(self.is_s, jnp.log(jnp.where(self.is_s, v, 1)), v)
        if self.is_amp.any():
            s = jnp.sum(jnp.where(self.is_s, v, 0))
            z = jnp.where(self.is_amp, z * jnp.exp(s * self.log_peak), z)
        return z

    def at_bound(self, z):
        """s within 0.1% of a bound."""
        lo, hi = self._bounds(z.dtype)
        u = self.log_s(z)
        return jnp.any(self.is_s & ((u <= lo + 1e-3) | (u >= hi - 1e-3)))


def program(fs: FreeSet, solver: str, rtol: float, atol: float, max_steps: int, live: bool):
    """The whole solve as one function of (data, base, start[, token]), to be compiled once.

    It returns `(v, iterations, code, at_bound, (history_v, history_rmse), profile)`."""

    def run(data, base, v0, token=None):
        if solver == "varpro":
            out = varpro(fs, data, base, max_steps, rtol, atol, token=token)
        else:
            from ._optimistix import solve  # optimistix is imported when it is used (0.15 s)

            out = solve(fs, solver, rtol, atol, max_steps, data, base, v0, token)
        return out

    if live:
        return run
    return lambda data, base, v0: run(data, base, v0, None)


# -- compiled programs ---------------------------------------------------------------------


def shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((l.shape, str(l.dtype)) for l in leaves)


PROGRAMS = ProgramCache()
