r"""What a fit reports: statistics at the solution, warnings, and `FitResult`.

Standard errors come from the Gauss-Newton covariance $\sigma^2 (J^T J)^{-1}$ with
$\sigma^2 = \text{RSS} / (n - p)$, $J$ the Jacobian of the residual in the natural
parameters at the solution; a direction that the (Jacobi-scaled) $J^T J$ cannot see
makes the standard errors of its parameters infinite (reported as None).
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._model import lobe_peak
from ._params import FreeSet
from ._solve import natural_residual


def statistics(fs: FreeSet, v, base, data):
    """`(standard errors, rmse, lobe peak, number of unseen directions, scaled condition number)`."""
    r = natural_residual(fs, v, base, data)
    J = jax.jacfwd(lambda vv: natural_residual(fs, vv, base, data))(v)
    p = J.shape[1]
    n = sum(sd.count for sd in data)
    rss = jnp.sum(r * r)
    sigma2 = rss / jnp.maximum(n - p, 1)
    JTJ = J.T @ J
    d = jnp.sqrt(jnp.diagonal(JTJ))
    ds = jnp.where(d > 0, d, 1)
    A = JTJ / (ds[:, None] * ds[None, :])
    evals, evecs = jnp.linalg.eigh(A)
    tol = jnp.finfo(A.dtype).eps * p * 1e3 * jnp.max(evals)
    good = evals > tol
    inv = (evecs * jnp.where(good, 1 / jnp.where(good, evals, 1), 0)) @ evecs.T
    var = sigma2 * jnp.diagonal(inv) / (ds * ds)
    weak = jnp.any((~good)[None, :] & (jnp.abs(evecs) > 1e-6), axis=1) | (d == 0)
    se = jnp.where(weak, jnp.inf, jnp.sqrt(jnp.maximum(var, 0)))
    _, unravel = fs.ravel(base)
    s = unravel(v).shininess
    peak = jnp.max(jnp.stack([lobe_peak(sd, s) for sd in data]))
    cond = jnp.max(evals) / jnp.maximum(jnp.min(evals), jnp.finfo(A.dtype).tiny)
    return se, jnp.sqrt(rss / n), peak, jnp.sum(~good), cond


def jsonable(x):
    """Plain JSON data: arrays as lists, non-finite floats as None."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


@dataclasses.dataclass
class FitResult:
    r"""What `fit` returns; `to_dict()` has the same keys as the CLI's RESULT.json.

    - `material`: the fitted material in the scene file's form (each rho keeps its shape).
    - `lights`: the lights' fitted L_a, L_d, L_s (only when some were free).
    - `converged`, `reason`: whether the solver met its tolerances, and why it stopped.
    - `iterations`, `fit_seconds` (the solve alone, after compilation),
      `compile_seconds` (what this call paid: 0 when the program was cached in this
      process, the load time when it came from the persistent cache),
      `raster_seconds` (rasterization and precomputation), `rmse` (over the fitted
      pixels and channels).
    - `history`: one entry per iteration: `t` (seconds from the start of the solve),
      `rmse`, `material` (and `param_error` when a ground truth was given).
      `history_timing` says how `t` was had: `"measured"` (a fit with `progress=`
      reports each iteration to the host) or `"interpolated"` (spread evenly over
      `fit_seconds`: the program had no host callback).
    - `standard_errors`: from the Gauss-Newton covariance $\sigma^2 (J^T J)^{-1}$,
      $\sigma^2 = \text{RSS} / (n - p)$ (None where not identifiable).
    - `warnings`, `pixels` (per target: how many were fitted, and why others were left out).
    """

    material: dict
    converged: bool
    reason: str
    iterations: int
    fit_seconds: float
    compile_seconds: float
    raster_seconds: float
    rmse: float
    history: list
    standard_errors: dict
    warnings: list
    pixels: list
    solver: str
    free: list
    dtype: str
    start: dict
    history_timing: str = "interpolated"
    lights: list | None = None
    truth: dict | None = None
    param_error: float | None = None
    _model: Any = dataclasses.field(default=None, repr=False)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("_")}
        for k in ("lights", "truth", "param_error"):
            if d[k] is None:
                del d[k]
        return jsonable(d)

    def model_images(self) -> list:
        """The fitted model at the fitted pixels, (H, W, 3) per target, NaN elsewhere."""
        return [f() for f in (self._model or [])]


def warnings_for(fs: FreeSet, values: dict, se: np.ndarray, peak: float, n_weak: int) -> list:
    """The warnings a user should read next to the numbers."""
    out = []
    if (fs.rho_free[2] or fs.s_free) and peak < 0.5:
        out.append("no pixel sees the highlight: rho_s and shininess are not identifiable")
    if n_weak:
        weak = [name for name, val in fs.values(se).items() if val is None or not np.all(np.isfinite(val))]
        out.append("J^T J is singular at the solution: " + (", ".join(weak) or "some parameters") + " not identifiable")
    for name, val in values.items():
        if name.startswith("rho") and np.any(np.asarray(val) == 0):
            out.append(f"{name} is at its bound 0")
    return out


def param_error(v, truth) -> float:
    v = np.asarray(v, np.float64)
    scale = np.where(np.abs(truth) > 0, np.abs(truth), 1)
    return float(np.max(np.abs(v - truth) / scale))
