r"""What a fit reports: statistics at the solution, the verdict, warnings, and `FitResult`.

Standard errors come from the Gauss-Newton covariance $\sigma^2 (J^T J)^{-1}$ with
$\sigma^2 = \text{RSS} / (n - p)$, $J$ the Jacobian of the residual in the natural
parameters at the solution; a direction that the (Jacobi-scaled) $J^T J$ cannot see
makes the standard errors of its parameters infinite (reported as None).

Those standard errors are a linearisation. Whether the data determine a parameter
is judged from the fit itself (`verdict`): the scaled $J^T J$ (singular: not
identifiable), each standard error against its value, and, when the shininess is
free, the profile of the least RSS over $s$ (`_varpro.Profile`): if it stays within
`PROFILE_LEVEL` $\sigma^2$ of the fit's RSS at an $s$ farther than `PROFILE_SPREAD`
standard errors of $\log s$ (and 5%), the RSS is not the quadratic bowl the standard errors
assume (a second basin, or a plateau: a highlight that only a pixel or two sees,
under noise), and the warning says over which range of $s$ the data fit as well.
The profile also certifies the other solvers: an answer whose RSS lies above the
profile's least one, at parameters more than 5% away, is a local minimum and is
not called converged.
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._jsonio import jsonable
from ._model import coefficients, model_residual, residual, specular_basis
from ._params import FitError, FreeSet
from ._solve import REASONS
from ._varpro import S_BOUNDS, SCAN_RANGE

#: A profile point whose RSS is within this many sigma^2 of the fit's fits the data
#: as well (a 3-sigma likelihood-ratio interval for one parameter)...
PROFILE_LEVEL = 9.0
#: ... and one farther than this many standard errors of log s from the fit shows
#: that the standard errors understate the uncertainty (twice the 3-sigma Wald interval),
PROFILE_SPREAD = 6.0
#: when it is also more than 5% away in s (or, for the linear coefficients, in value).
PROFILE_MIN_SPREAD = 0.05


def statistics(fs: FreeSet, v, base, data):
    """What the report needs from the data at the solution, in the compiled program:
    `(J^T J, RSS, number of fitted values, largest |target|)`. `summary` turns it
    into standard errors on the host (its eigendecomposition of a p x p matrix needs
    no pass over the pixels, and keeps LAPACK out of the program).

    $J^T J$ of a scene is taken from the Gram matrix of its basis rows (`_gram_jtj`),
    a stack of scenes' (`SceneBatch`) from the Jacobian itself (`_dense_jtj`)."""
    _, unravel = fs.ravel(base)
    own = not fs.lights_free
    p = v.shape[0]
    JTJ = jnp.zeros((p, p), v.dtype)
    rss = jnp.zeros((), v.dtype)
    for sd in data:
        jtj, r = (_dense_jtj if sd.dense_statistics else _gram_jtj)(sd, unravel, v, own)
        JTJ = JTJ + jtj
        rss = rss + jnp.sum(r * r)
    n = sum(sd.count for sd in data)
    ymax = jnp.max(jnp.stack([jnp.max(jnp.abs(sd.y)) for sd in data]))
    return JTJ, rss, n, ymax


def _dense_jtj(sd, unravel, v, own):
    """`(J^T J, residual)` of one scene (or stack) from its Jacobian, one column per free value."""
    r, lin = jax.linearize(lambda vv: residual(sd, unravel(vv), own), v)
    Jt = jax.vmap(lin)(jnp.eye(v.shape[0], dtype=v.dtype))  # (p, 3 N): the pixels minor
    return Jt @ Jt.T, r


def _gram_jtj(sd, unravel, v, own):
    r"""`(J^T J, residual)` of one scene without forming J (3 N x p).

    The residual is $B^T C(v) - y$, with B the basis rows [B0; S(s)] and C the
    coefficients (`_model.coefficients`). Its derivative in $v_j$ is
    $B_{ext}^T D_j$, with $B_{ext} = [B_0; S; \partial S / \partial s]$ and $D_j$ the
    derivative of C, stacked on the specular rows of C times $\partial s / \partial v_j$.
    So $J^T J_{ij} = \sum_c D_{i,c}^T (B_{ext} B_{ext}^T) D_{j,c}$: one Gram matrix of
    1 + 3L rows, one pass over the pixels (the Jacobian took p of them)."""
    params = unravel(v)
    S, dS = jax.jvp(lambda s: specular_basis(sd, s), (params.shininess,), (jnp.ones_like(params.shininess),))
    C = coefficients(sd, params, own)  # (1 + 2L, 3)
    r = model_residual(sd, S, C).ravel()
    n0 = sd.B0.shape[0]
    dC = jax.jacfwd(lambda vv: coefficients(sd, unravel(vv), own))(v)  # (1 + 2L, 3, p)
    ds = jax.jacfwd(lambda vv: unravel(vv).shininess)(v)  # (p,)
    D = jnp.concatenate([dC, C[n0:, :, None] * ds[None, None, :]], 0)  # (1 + 3L, 3, p)
    B = jnp.concatenate([sd.B0, S, dS], 0)  # (1 + 3L, N)
    G = B @ B.T
    return jnp.einsum("kci,km,mcj->ij", D, G, D), r


def summary(stats, dtype):
    """`statistics`' output (host arrays) -> `(standard errors, RSS, number of fitted
    values, largest |target|, number of unseen directions, condition number of the
    Jacobi-scaled J^T J)`; the rounding thresholds are those of the fit's `dtype`.
    Stacked statistics (a leading axis: `fit_many`'s stacks) give stacked outputs,
    in one batched eigendecomposition."""
    JTJ, rss, n, ymax = (np.asarray(x, np.float64) for x in stats)
    p = JTJ.shape[-1]
    eps = float(np.finfo(dtype).eps)
    sigma2 = rss / np.maximum(n - p, 1)
    d = np.sqrt(np.maximum(np.diagonal(JTJ, axis1=-2, axis2=-1), 0))
    ds = np.where(d > 0, d, 1)
    A = JTJ / (ds[..., :, None] * ds[..., None, :])
    finite = np.all(np.isfinite(A), axis=(-2, -1))
    if p:
        evals, evecs = np.linalg.eigh(np.where(finite[..., None, None], A, np.eye(p)))
    else:
        evals, evecs = np.zeros(A.shape[:-1]), np.zeros(A.shape)
    evals = np.where(finite[..., None], evals, np.nan)
    evecs = np.where(finite[..., None, None], evecs, np.nan)
    top = np.max(evals, axis=-1, initial=-np.inf)
    tol = eps * p * 1e3 * top
    good = evals > tol[..., None]
    inv = (evecs * np.where(good, 1 / np.where(good, evals, 1), 0)[..., None, :]) @ np.swapaxes(evecs, -1, -2)
    var = sigma2[..., None] * np.diagonal(inv, axis1=-2, axis2=-1) / (ds * ds)
    # A parameter is in an unseen direction when it has a share of it above rounding.
    share = max(1e-6, math.sqrt(eps))
    weak = np.any((~good)[..., None, :] & (np.abs(evecs) > share), axis=-1) | (d == 0)
    se = np.where(weak, np.inf, np.sqrt(np.maximum(var, 0)))
    low = np.min(evals, axis=-1, initial=np.inf)
    cond = top / np.maximum(low, float(np.finfo(dtype).tiny))
    return se, rss, n, ymax, np.sum(~good, axis=-1), cond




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
    - `textures`: for a textured fit (docs/textures.md, "Fitting textures"), per fitted
      texture (`"rho_d"`): its shape and wrap, how many texels the views determine,
      `undetermined` (a count) and `undetermined_map` (`(H, W)` booleans, image order:
      the texels kept at their start values), the thresholds used, and how many
      texels were clipped to 0. `material["rho_d"]` is then the fitted `(H, W, 3)`
      texels (linear, image order) and `standard_errors["rho_d"]` theirs (`inf` where
      not determined); `texture("rho_d")` gives it as a `phongfit.Texture`.
    - `normal_map`: with `"normal_map"` free, the mesh's fitted map, `(H, W, 3)` unit
      tangent-space normals in image order (`textures["normal_map"]`, its angular
      standard errors in radians in `standard_errors`; `texture("normal_map")`).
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
    textures: dict | None = None
    normal_map: Any = None
    _model: Any = dataclasses.field(default=None, repr=False)
    _scene: Any = dataclasses.field(default=None, repr=False)
    _scenes: Any = dataclasses.field(default=None, repr=False)  # (every view, for `save`)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("_")}
        for k in ("lights", "truth", "param_error", "textures", "normal_map"):
            if d[k] is None:
                del d[k]
        return jsonable(d)

    def texture(self, name: str = "rho_d"):
        """A fitted texture as a `phongfit.Texture` (the start's wrap mode), for
        `scene.replace(material={name: result.texture(name)})`."""
        from .._texture import Texture

        if not self.textures or name not in self.textures:
            raise FitError(f"texture: {name} is not a fitted texture of this result")
        if name == "normal_map":  # the mesh's, not the material's
            return Texture(np.asarray(self.normal_map, np.float64), self.textures[name]["wrap"])
        return Texture(np.asarray(self.material[name], np.float64), self.textures[name]["wrap"])

    def fitted_material(self) -> dict:
        """The fitted material as `scene.replace(material=...)` takes it (fitted
        textures as `phongfit.Texture`s; a fixed texture is the scene's own)."""
        from .._texture import Texture

        out = dict(self.material)
        for name in self.textures or ():
            if name != "normal_map":
                out[name] = self.texture(name)
        start = getattr(self._scene, "material", None)
        for name in out:
            given = getattr(start, name, None)
            if isinstance(given, Texture) and name not in (self.textures or ()):
                out[name] = given  # fixed, not fitted
        return out

    def save(self, folder) -> dict:
        """Write the result to `folder`: `result.json` and, for a textured fit, the
        fitted textures (PNG sRGB 16-bit and EXR linear), their standard errors and
        undetermined maps, a `scene.json` that uses them (the first view's camera
        and lights; `scene_1.json`, ... the other views') and an OBJ + MTL, all together or none (`phongfit.fit._save`,
        docs/textures.md "Saving a textured fit"). **Returns:** the paths written."""
        from ._save import save_fit

        return save_fit(self, folder)

    def model_images(self) -> list:
        """The fitted model at the fitted pixels, (H, W, 3) per target, NaN elsewhere."""
        return [f() for f in (self._model or [])]


def verdict(fs: FreeSet, v, stats, code: int, at_bound: bool, profile, max_steps: int, dtype):
    """`(converged, reason, warnings)`: the solver's word, checked against the fit itself.

    **Arguments:** `v` the natural free vector (host), `stats` what `statistics`
    returns (host), `code` and `at_bound` the solver's, `profile` a `Profile` (host)."""
    se, rss, n, ymax, n_weak, _ = (np.asarray(x, np.float64) for x in stats)
    rss, n, ymax = float(rss), float(n), float(ymax)
    v = np.asarray(v, np.float64)
    reason = REASONS[code]
    converged = code == 0
    if code == 1:
        reason += f" (max_steps={max_steps})"
    if at_bound and converged:
        converged = False
        reason = f"shininess at the bound of its range [{S_BOUNDS[0]:g}, {S_BOUNDS[1]:g}]"
    if not np.isfinite(rss) and converged:
        converged, reason = False, REASONS[2]
    pu, prss, pv = (np.asarray(x, np.float64) for x in (profile.u, profile.rss, profile.v))
    ok = np.isfinite(prss)
    pu, prss, pv = pu[ok], prss[ok], pv[ok]
    # A lower RSS on the profile: the answer is not the least-squares one.
    eps = float(np.finfo(dtype).eps)
    # (a relative 1e-6, or the rounding of an RSS: residuals each rounded by eps |y|)
    tol = 1e-6 * rss + 4 * math.sqrt(max(rss, 0) * n) * eps * ymax + n * (eps * ymax) ** 2
    best = int(np.argmin(prss)) if prss.size else 0
    if converged and prss.size and np.isfinite(rss) and rss - prss[best] > tol and _apart(v, pv[best]):
        where = f" at s = {math.exp(pu[best]):.4g}" if fs.s_free else ""
        converged = False
        reason = (f"a local minimum: RSS {rss:.4g}, where varpro's profile reaches {prss[best]:.4g}{where}")
    values = fs.values(v)
    # The RSS as low at an end of the scan range, far from the answer: s runs off
    # (an estimate on a plateau that reaches the end is no better than the end).
    # Not where rho_s is not significantly above 0: s then means nothing, and the
    # warnings say that rho_s is at 0 or not determined.
    amp = values.get("rho_s")
    specular = amp is None or _significant(amp, fs.values(se)["rho_s"])
    if converged and fs.s_free and specular and prss.size > 1 and np.isfinite(rss):
        j = [nm for nm, m in zip(fs.names(), fs.sizes()) for _ in range(m)].index("shininess")
        grid_u, grid_rss = pu[:-1], prss[:-1]
        for end in (int(np.argmax(grid_u)), int(np.argmin(grid_u))):
            if grid_rss[end] <= rss + tol and abs(grid_u[end] - math.log(v[j])) > PROFILE_MIN_SPREAD:
                converged = False
                reason = (f"shininess runs off: the RSS at s = {math.exp(grid_u[end]):.3g}, an end of the "
                          f"scan range [{SCAN_RANGE[0]:g}, {SCAN_RANGE[1]:g}], is as low as at the answer")
                break
    warnings = warnings_for(fs, values, se, int(n_weak))
    if fs.s_free and prss.size > 1 and np.isfinite(rss):
        w = _profile_warning(fs, v, se, rss, n, pu, prss, pv)
        if w:
            warnings.append(w)
    return bool(converged), reason, warnings


def _significant(value, error) -> bool:
    """Some channel of a coefficient is more than 3 standard errors above 0 (an
    infinite standard error counts: the coefficient may be anything)."""
    value, error = np.asarray(value, np.float64), np.asarray(error, np.float64)
    return bool(np.any((value > 0) & (~np.isfinite(error) | (value > 3 * error))))


def _apart(v, w) -> bool:
    """Two free vectors differ by more than PROFILE_MIN_SPREAD (relative) somewhere:
    another basin, not the same minimum reached to a solver's tolerance."""
    scale = np.maximum(np.maximum(np.abs(v), np.abs(w)), np.finfo(np.float64).tiny)
    return bool(np.any(np.abs(v - w) / scale > PROFILE_MIN_SPREAD))


def _profile_warning(fs: FreeSet, v, se, rss, n, pu, prss, pv) -> str | None:
    """The warning when the profile over s is far wider than the standard errors say."""
    names = [nm for nm, m in zip(fs.names(), fs.sizes()) for _ in range(m)]
    j = names.index("shininess")
    s_hat = v[j]
    sigma2 = rss / max(n - fs.size, 1)
    if not (s_hat > 0 and sigma2 > 0):
        return None
    se_u = se[j] / s_hat
    if not np.isfinite(se_u):
        return None  # already reported as not identifiable
    near = (prss - rss) <= PROFILE_LEVEL * sigma2
    far = np.abs(pu - math.log(s_hat)) > max(PROFILE_SPREAD * se_u, PROFILE_MIN_SPREAD)
    if not np.any(near & far):
        return None
    us = np.append(pu[near], math.log(s_hat))
    vs = np.vstack([pv[near], v[None]])
    loose = ["shininess"]
    spans = []
    for k, name in enumerate(names):
        if k == j or name in loose:
            continue
        lo, hi = vs[:, k].min(), vs[:, k].max()
        if hi - lo > max(PROFILE_SPREAD * se[k], PROFILE_MIN_SPREAD * abs(v[k])):
            loose.append(name)
            spans.append(f"{name} from {lo:.3g} to {hi:.3g}")
    there = f" ({', '.join(spans)} there)" if spans else ""
    return (
        f"the data do not determine {', '.join(loose)}: s from {math.exp(us.min()):.3g} to "
        f"{math.exp(us.max()):.3g} fits as well (RSS within {PROFILE_LEVEL:g} sigma^2 of the fit's){there}; "
        "their standard errors understate the uncertainty"
    )


def warnings_for(fs: FreeSet, values: dict, se: np.ndarray, n_weak: int) -> list:
    """The warnings a user should read next to the numbers (from J^T J and the standard errors)."""
    out = []
    errors = fs.values(se)
    if n_weak:
        weak = [name for name, val in errors.items() if val is None or not np.all(np.isfinite(val))]
        out.append("J^T J is singular at the solution: " + (", ".join(weak) or "some parameters") + " not identifiable")
    for name, val in values.items():
        val = np.asarray(val, np.float64)
        err = np.asarray(errors[name], np.float64)
        if name.startswith("rho") and np.any(val == 0):
            out.append(f"{name} is at its bound 0")
        elif np.all(np.isfinite(err)) and np.any(err > np.abs(val)):
            out.append(f"{name} is not determined by the data: its standard error exceeds its value")
        elif name == "rho_s" and fs.s_free and not _significant(val, err):
            # No channel of rho_s is 3 standard errors above 0: the highlight is not in
            # the data, so the shininess fitted with it means nothing (whatever the
            # profile's rounding-level differences say at an exact target).
            out.append("rho_s is not significantly above 0 (no channel is 3 standard errors above it): "
                       "the data do not determine shininess")
    return out


def param_error(v, truth) -> float:
    v = np.asarray(v, np.float64)
    scale = np.where(np.abs(truth) > 0, np.abs(truth), 1)
    return float(np.max(np.abs(v - truth) / scale))
