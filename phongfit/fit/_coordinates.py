"""The solvers' names and the coordinates the optimistix solvers work in
(`_solve`'s docstring describes them): below both `_solve` and `_optimistix`,
which import them from here (so that neither imports the other back).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._model import map_logx, residual
from ._params import FreeSet, Params
from ._varpro import S_BOUNDS, log_peak

SOLVERS = ("varpro", "lm", "gauss_newton", "dogleg", "bfgs")


def natural_residual(fs: FreeSet, v, base: Params, data) -> jax.Array:
    """Model minus target at every fitted pixel of every scene, flattened."""
    _, unravel = fs.ravel(base)
    params = unravel(v)
    own = not fs.lights_free
    return jnp.concatenate([residual(sd, params, own) for sd in data])


class Coordinates(eqx.Module):
    """The map from a solver's coordinates z to the free vector (see `_solve`'s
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
