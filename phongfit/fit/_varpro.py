r"""Variable projection (Golub & Pereyra 1973): exact linear coefficients for each shininess.

The model image is linear in $\rho_a, \rho_d, \rho_s$ (and in the lights' $L_a, L_d,
L_s$) once $s$ is fixed. For a given $u = \log s$ the linear unknowns solve a small
non-negative least-squares problem exactly (`nnls`, every active set tried), so only
$u$ is left: a coarse scan over $s$ picks the basin, and a Gauss-Newton trust region
on the 1-D projected residual (`refine`) converges in a few steps. $u$ is kept inside
`S_BOUNDS`; an optimum on a bound is reported as such, not as converged.

The scan is also the fit's *profile*: the least RSS at each $s$ of the grid, with
the linear coefficients that reach it (`Profile`). Every solver returns it, so the
report can judge from the data whether $s$ is determined (the RSS may stay within
the noise over a wide range of $s$), and whether another solver's answer is the
least-squares one (`fit` says when the profile finds a lower RSS). Where the
verdict reads it (within 10x of the least RSS, rounding included), its RSS is
the sum of the squared residuals themselves, not the expansion
$y^T y - 2 c^T B y + c^T G c$, which cancels to nothing in float32 when the
highlight is faint; elsewhere the expansion is used (it needs no pass over the
pixels beyond the Gram matrix's: the scan of a 128x128 fit takes 2.5 ms instead
of 6.9).

A light whose $L_x$ is free while $\rho_x$ is free too enters as the product
$P = \rho_x L_x$ (a free RGB triple); the lights whose $L_x$ is fixed set $\rho_x$'s scale.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._model import (
    SceneBatch,
    SceneData,
    coefficients,
    gram,
    map_logx,
    model_residual,
    scan_batch_size,
    shift_target,
    specular_basis,
)
from ._params import FreeSet, Params
from ._progress import report

#: The coarse scan of the projected problem: s from 1e-1 to 1e5.
SCAN_RANGE = (1e-1, 1e5)
SCAN_POINTS = 48
#: The refinement keeps s inside the range the model is documented for.
S_BOUNDS = (1e-3, 1e5)


def _subsets(p: int) -> np.ndarray:
    return ((np.arange(2**p)[:, None] >> np.arange(p)[None]) & 1).astype(bool)


def nnls(G, b, lo=None):
    """argmin_{x >= lo} x^T G x - 2 b^T x (lo = 0 by default) for p <= 10 unknowns, by
    trying every active set: the feasible candidate with the least objective is the
    exact optimum.

    The 2^p candidates are solved side by side, one lane each: every entry of the
    (Jacobi-scaled) system is an array over the candidates, and the elimination
    (without pivoting: the scaled system is symmetric positive definite; a singular
    one gives non-finite values, and that candidate is dropped) is unrolled on those
    arrays, so that XLA fuses it into a few element-wise loops instead of many small
    matrix operations (4x faster for p = 5, its derivative too)."""
    p = b.shape[0]
    d = jnp.sqrt(jnp.diagonal(G))
    d = jnp.where(d > 0, d, 1)
    Gs = G / (d[:, None] * d[None, :])
    bs = b / d
    ls = jnp.zeros_like(b) if lo is None else lo * d
    subsets = _subsets(p)  # (2^p, p): which unknowns are free (not on their bound)
    m = [jnp.asarray(subsets[:, i]) for i in range(p)]
    g = [[Gs[i, j] for j in range(p)] for i in range(p)]
    fixed = [jnp.where(m[j], 0, ls[j]) for j in range(p)]
    A = [[jnp.where(m[i] & m[j], g[i][j], float(i == j)) for j in range(p)] for i in range(p)]
    r = [jnp.where(m[i], bs[i] - sum(g[i][j] * fixed[j] for j in range(p)), 0) for i in range(p)]
    for k in range(p):
        for i in range(k + 1, p):
            f = A[i][k] / A[k][k]
            for j in range(k + 1, p):
                A[i][j] = A[i][j] - f * A[k][j]
            r[i] = r[i] - f * r[k]
    x = [None] * p
    for k in reversed(range(p)):
        x[k] = (r[k] - sum((A[k][j] * x[j] for j in range(k + 1, p)), 0)) / A[k][k]
    x = [jnp.where(m[i], x[i], ls[i]) for i in range(p)]
    ok = jnp.ones(len(subsets), bool)
    for i in range(p):
        ok = ok & (x[i] >= ls[i]) & jnp.isfinite(x[i])
    obj = sum(x[i] * sum(g[i][j] * x[j] for j in range(p)) for i in range(p)) - 2 * sum(bs[i] * x[i] for i in range(p))
    best = jnp.argmin(jnp.where(ok, obj, jnp.inf))
    return jnp.stack([xi[best] for xi in x]) / d


def log_peak(data) -> jax.Array:
    """max log x over the fitted points of every light and scene (0 when none is lit)."""
    dt = data[0].y.dtype
    items = [getattr(sd, "items", sd) for sd in data]  # a SceneBatch: its scenes' points
    peaks = [jnp.max(jnp.where(sd.sw > 0, sd.logx, -jnp.inf)) for sd in items if sd.sw.size]
    m = jnp.max(jnp.stack(peaks)) if peaks else jnp.zeros((), dt)
    return jnp.where(jnp.isfinite(m), m, 0).astype(dt)


def _linear_mask(fs: FreeSet) -> Params:
    return eqx.tree_at(lambda m: m.shininess, fs.mask, False)


class Projected(eqx.Module):
    r"""The variable-projection problem: for u = log s, the exact linear coefficients.

    The normal equations are formed on the target minus a reference model (the best
    fit without the specular term, `theta_ref`), not on the target itself: their
    right-hand side is then a sum of small numbers instead of a difference of two
    large ones, which in float32 would cancel a faint highlight away. The unknowns
    are the offsets from `theta_ref`, bounded below by `-theta_ref`.

    The specular bases are carried relative to the brightest fitted point of any
    light, $\exp(s (\log x - \max \log x))$, and the specular unknowns ($\rho_s$,
    free $L_s$) in units of $\exp(s \max \log x)$, the lobe there: at high s the
    basis itself is far below 1 and its Gram matrix would underflow (float32, from
    s ~ 1e5 on the blob), and the unknowns grow as fast as it shrinks."""

    fs: FreeSet = eqx.field(static=True)
    data: tuple  # the scenes with y - (the reference model's fixed rows), log x - max log x
    log_peak: jax.Array  # max log x over the fitted points of every light and scene
    base: Params
    C0: tuple  # coefficients at the reference (its fixed rows, in y already, zeroed)
    K: tuple
    theta_ref: jax.Array
    yy: jax.Array
    n: jax.Array
    MT: tuple  # per scene, its M transposed (None for a SceneBatch, which has its own)

    @classmethod
    def build(cls, fs: FreeSet, data, base: Params):
        p = fs.num_linear
        dt = data[0].y.dtype
        C0, K = [], []
        for sd in data:
            zero = jnp.zeros(p, dt)
            f = lambda th, sd=sd: _coefficients_theta(fs, th, base, sd)  # noqa: E731
            C0.append(f(zero))
            K.append(jax.jacfwd(f)(zero))  # (nb, 3, p); exact: f is affine
        # The reference: the exact fit by the fixed rows (coverage, diffuse) alone.
        G = jnp.zeros((p, p), dt)
        b = jnp.zeros(p, dt)
        # (A leading axis, a SceneBatch's scenes, is summed over.)
        for sd, c0, k in zip(data, C0, K):
            n0 = sd.B0.shape[-2]
            GB, By = sd.G0[..., :n0], sd.G0[..., n0:]
            G = G + jnp.einsum("...bcj,...be,...eck->jk", k[..., :n0, :, :], GB, k[..., :n0, :, :])
            b = b + jnp.einsum("...bcj,...bc->j", k[..., :n0, :, :], By - GB @ c0[..., :n0, :])
        theta_ref = nnls(G, b) if p else jnp.zeros(0, dt)
        shifted, C_ref = [], []
        for sd, c0, k in zip(data, C0, K):
            n0 = sd.B0.shape[-2]
            c = c0 + k @ theta_ref
            shifted.append(shift_target(sd, c))
            C_ref.append(c.at[..., :n0, :].set(0))
        m = log_peak(data)
        shifted = [map_logx(sd, lambda sw, logx: jnp.where(sw > 0, logx - m, 0)) for sd in shifted]
        yy = sum(jnp.sum(sd.y * sd.y) for sd in shifted)
        n = sum(sd.count for sd in data)
        MT = tuple(sd.gram_operand() for sd in shifted)  # once, not per solve
        return cls(fs, tuple(shifted), m, base, tuple(C_ref), tuple(K), theta_ref, yy, n, MT)

    @property
    def specular_unknowns(self) -> np.ndarray:
        """Which linear unknowns enter only the specular rows (rho_s, free L_s)."""
        names = [nm for nm, k in zip(self.fs.names(), self.fs.sizes()) if nm != "shininess" for _ in range(k)]
        return np.array([nm == "rho_s" or nm.endswith("L_s") for nm in names], bool)

    def s_of(self, u):
        return jnp.exp(u) if self.fs.s_free else self.base.shininess

    def _bases(self, s) -> list:
        """Per scene, its specular bases at s (relative to the brightest point) and
        its fixed coefficients with their specular rows in the same units."""
        f = jnp.exp(s * self.log_peak)  # the lobe at the brightest point
        return [(specular_basis(sd, s), C0.at[..., sd.B0.shape[-2] :, :].multiply(f)) for sd, C0 in zip(self.data, self.C0)]

    def solve(self, u):
        """Exact non-negative linear coefficients at u, their offsets from the
        reference, s and the specular bases."""
        dt = self.yy.dtype
        s = self.s_of(jnp.asarray(u, dt))
        p = self.fs.num_linear
        G = jnp.zeros((p, p), dt)
        b = jnp.zeros(p, dt)
        parts = []
        for sd, (S, C0), K, MT in zip(self.data, self._bases(s), self.K, self.MT):
            GB, By = gram(sd, S, MT)
            # A leading axis (a SceneBatch: many scenes of one shape) is summed over.
            G = G + jnp.einsum("...bcj,...be,...eck->jk", K, GB, K)
            b = b + jnp.einsum("...bcj,...bc->j", K, By - GB @ C0)
            parts.append((S, C0, GB, By))
        delta = nnls(G, b, -self.theta_ref) if p else jnp.zeros(0, dt)
        # The specular unknowns back in natural units (inf where the lobe underflows).
        spec = self.specular_unknowns
        natural = jnp.where(delta == 0, 0, delta * jnp.exp(-s * self.log_peak))
        theta = jnp.maximum(self.theta_ref + jnp.where(spec, natural, delta), 0)
        return theta, delta, s, parts

    def _scaled_residual(self, delta, bases):
        """The residual (scaled by 1/sqrt(n)) at the linear offsets `delta`, with each
        scene's `(S, C0)` of `_bases`."""
        rs = [model_residual(sd, S, C0 + K @ delta).ravel() for sd, (S, C0), K in zip(self.data, bases, self.K)]
        return jnp.concatenate(rs) / jnp.sqrt(self.n)

    def residual(self, u, args=None):
        """The projected residual at u (scaled by 1/sqrt(n)), and the natural free vector."""
        theta, delta, s, parts = self.solve(u)
        r = self._scaled_residual(delta, [(S, C0) for S, C0, _, _ in parts])
        return r, theta_to_natural(self.fs, theta, s, self.base)

    def rss_at(self, u, delta):
        """The least RSS at u, from the residuals themselves (accurate in float32),
        with the linear offsets `delta` that `solve(u)` finds already known
        (`quick_point`'s): one pass over the pixels, no Gram matrix or solve."""
        s = self.s_of(jnp.asarray(u, self.yy.dtype))
        r = self._scaled_residual(delta, self._bases(s))
        return jnp.sum(r * r) * self.n

    def point(self, u):
        """`(rss, natural free vector)` at u."""
        r, v = self.residual(u)
        return jnp.sum(r * r) * self.n, v

    def quick_point(self, u):
        r"""`(rss, bound, natural free vector, delta)` at u with the RSS from the normal
        equations, $y^T y - 2 C \cdot By + C \cdot G C$ on the shifted target: no pass
        over the pixels beyond the Gram matrix's. `bound` bounds its rounding error
        (the expansion cancels: where the RSS is small against its terms, only
        `rss` from the residuals is accurate; `rss_at(u, delta)` gives it)."""
        theta, delta, s, parts = self.solve(u)
        rss = self.yy
        size = jnp.abs(self.yy)
        for (_, C0, GB, By), K in zip(parts, self.K):
            C = C0 + K @ delta
            cb, cgc = jnp.sum(C * By), jnp.sum(C * (GB @ C))
            rss = rss - 2 * cb + cgc
            size = size + 2 * jnp.abs(cb) + jnp.abs(cgc)
        bound = 64 * jnp.finfo(rss.dtype).eps * size
        return rss, bound, theta_to_natural(self.fs, theta, s, self.base), delta

    def residual_shape(self):
        return (sum(int(sd.y.size) for sd in self.data),)


def _coefficients_theta(fs: FreeSet, theta, base: Params, sd: SceneData | SceneBatch):
    """The coefficient matrix from the linear unknowns theta (affine in theta)."""
    free, fixed = eqx.partition(base, _linear_mask(fs), is_leaf=lambda x: x is None)
    _, unravel = ravel_pytree(free)
    params = eqx.combine(unravel(theta), fixed)
    own = not fs.lights_free
    C = coefficients(sd, params, own)
    n = fs.num_lights
    for x in (1, 2):
        prod = np.flatnonzero(fs.product(x))
        if prod.size:
            key = ("L_a", "L_d", "L_s")[x]
            rows = 1 + (x - 1) * n + prod
            C = C.at[rows].set(jnp.stack([getattr(params.lights[l], key) for l in prod]))
    return C


def theta_to_natural(fs: FreeSet, theta, s, base: Params):
    """Linear unknowns (and s) -> the natural free vector (products divided back)."""
    free, fixed = eqx.partition(base, _linear_mask(fs), is_leaf=lambda x: x is None)
    _, unravel = ravel_pytree(free)
    params = eqx.combine(unravel(theta), fixed)
    params = eqx.tree_at(lambda q: q.shininess, params, jnp.asarray(s, jnp.result_type(theta)))
    for x in (1, 2):
        key = ("L_a", "L_d", "L_s")[x]
        r = jnp.broadcast_to(getattr(params, ("rho_a", "rho_d", "rho_s")[x]), (3,))
        for l in np.flatnonzero(fs.product(x)):
            P = getattr(params.lights[l], key)
            params = eqx.tree_at(
                lambda q, l=l, key=key: getattr(q.lights[l], key), params, jnp.where(r > 0, P / jnp.where(r > 0, r, 1), 0)
            )
    return fs.ravel(params)[0] if fs.size else jnp.zeros(0, jnp.result_type(theta))


def refine(prob: Projected, u0, max_steps: int, rtol: float, atol: float, bounds=S_BOUNDS, token=None):
    """Gauss-Newton on the 1-D projected residual r(u), u = log s, with a trust region
    and u kept in log(`bounds`).

    One Jacobian-vector product per iteration gives the residual and its exact
    derivative (through the non-negative solve: Golub and Pereyra's full Jacobian) at
    the trial point; the step is accepted when the RSS does not grow by more than its
    rounding error (on a plateau, where the RSS changes by less than that, the
    iteration so moves on, to the bound if the plateau reaches it, rather than
    stalling between rejected steps). Converged: an accepted step, or a trust
    radius, below atol + rtol |u|, or three accepted steps in a row that change the
    RSS by no more than its rounding (nothing is left to gain: a minimum at the
    rounding floor, or a plateau, which the report then judges from the profile).

    **Returns:** `(u, v, iterations, code, at_bound, history, rss)` with `history`
    the natural vector and RMSE of the accepted point after each iteration
    (`(max_steps + 1, p)` and `(max_steps + 1,)`, valid up to `iterations`), and
    `rss` the least RSS at u (inf if no point was finite).
    """
    dt = jnp.result_type(u0)
    lo, hi = (jnp.asarray(math.log(b), dt) for b in bounds)
    p = prob.fs.size
    eps = jnp.finfo(dt).eps
    ymax = jnp.max(jnp.stack([jnp.max(jnp.abs(sd.y)) for sd in prob.data]))
    f_floor = 4 * jnp.square(eps * ymax)  # a mean square of residuals that are rounding alone

    def eval_at(u):
        (r, v), (dr, _) = jax.jvp(prob.residual, (u,), (jnp.ones((), dt),))
        return r, dr, v

    def cond(c):
        return (~c[1]) & (c[0] < max_steps + 1)

    def body(c):
        k, _, u, f, r, J, v, u_try, radius, stall, hv, hr = c
        r_new, J_new, v_new = eval_at(u_try)
        f_new = jnp.sum(r_new * r_new)
        step = u_try - u
        f_tol = 64 * eps * f + f_floor
        accept = jnp.isfinite(f_new) & (f_new <= f + f_tol)
        stall = jnp.where(accept & (jnp.abs(f_new - f) <= f_tol), stall + 1, jnp.where(accept, 0, stall))
        u, f, r, J, v = jax.tree_util.tree_map(
            lambda a, b: jnp.where(accept, a, b), (u_try, f_new, r_new, J_new, v_new), (u, f, r, J, v)
        )
        tol = atol + rtol * jnp.abs(u)
        radius = jnp.where(accept, jnp.maximum(radius, 2 * jnp.abs(step)), jnp.abs(step) / 4)
        H = jnp.sum(J * J)
        g = jnp.sum(J * r)
        nxt = jnp.clip(jnp.where(H > 0, -g / jnp.where(H > 0, H, 1), 0), -radius, radius)
        # On a bound, a step that leaves the range is cut at the bound: a zero step
        # there ends the iteration.
        u_next = jnp.clip(u + nxt, lo, hi)
        done = (k > 0) & ((accept & (jnp.abs(step) <= tol)) | (stall >= 3) | (radius <= tol) | (u_next == u)) | (H == 0)
        hv = hv.at[k].set(v.astype(hv.dtype))
        hr = hr.at[k].set(jnp.sqrt(f).astype(hr.dtype))
        report(token, k + 1, jnp.sqrt(f))
        return k + 1, done, u, f, r, J, v, u_next, radius, stall, hv, hr

    zero_r = jnp.zeros(prob.residual_shape(), dt)
    v0 = jnp.zeros(p, dt)
    inf = jnp.asarray(jnp.inf, dt)
    u0 = jnp.clip(u0, lo, hi)
    hv = jnp.full((max_steps + 1, p), jnp.nan, dt)
    hr = jnp.full((max_steps + 1,), jnp.nan, dt)
    c = (jnp.array(0), jnp.array(False), u0, inf, zero_r, zero_r, v0, u0, jnp.ones((), dt), jnp.array(0), hv, hr)
    k, done, u, f, r, J, v, _, _, _, hv, hr = jax.lax.while_loop(cond, body, c)
    finite = jnp.all(jnp.isfinite(v)) & jnp.isfinite(u)
    code = jnp.where(~finite, 2, jnp.where(done, 0, 1))
    at_bound = (u <= lo) | (u >= hi)
    return u, v, k, code, at_bound, (hv, hr), f * prob.n


class Profile(eqx.Module):
    """The projected problem on the scan's grid and at the refined point (the last
    entry): log s, the least RSS there, and the natural free vector that reaches it.
    Empty (no entries) where the linear unknowns are too many for the exact solve."""

    u: jax.Array  # (G,)
    rss: jax.Array  # (G,)
    v: jax.Array  # (G, p)

    @classmethod
    def empty(cls, p: int, dtype) -> "Profile":
        return cls(jnp.zeros(0, dtype), jnp.zeros(0, dtype), jnp.zeros((0, p), dtype))


def scan_grid(dtype) -> jax.Array:
    return jnp.linspace(math.log(SCAN_RANGE[0]), math.log(SCAN_RANGE[1]), SCAN_POINTS, dtype=dtype)


def varpro(fs: FreeSet, data, base: Params, max_steps: int, rtol: float, atol: float, token=None):
    """The whole variable-projection solve: `(v, iterations, code, at_bound, history, profile)`."""
    prob = Projected.build(fs, data, base)
    dt = prob.yy.dtype
    if not fs.s_free:  # linear least squares: one exact solve
        r, v = prob.residual(jnp.zeros((), dt))
        rss = jnp.sum(r**2)
        report(token, 1, jnp.sqrt(rss))
        profile = Profile(jnp.zeros(1, dt), (rss * prob.n)[None], v[None])
        return v, jnp.array(1), jnp.array(0), jnp.array(False), (v[None], jnp.sqrt(rss)[None]), profile
    grid = scan_grid(dt)
    rss, bound, vs, deltas = jax.lax.map(prob.quick_point, grid, batch_size=scan_batch_size(data, SCAN_POINTS))
    # The profile's RSS from the residuals themselves wherever the verdict reads it:
    # at the points that may lie within 10x of the least (an answer there may be
    # "as low", or lower); far above, the normal equations' value is good enough.
    floor = jnp.min(jnp.where(jnp.isfinite(rss), rss + bound, jnp.inf))
    near = jnp.isfinite(rss) & (rss - bound <= 10 * floor)
    # (A loop over those points alone: a map over all of them with a `cond` each
    # costs a step per grid point.)
    at = jnp.nonzero(near, size=SCAN_POINTS, fill_value=0)[0]
    rss = jax.lax.fori_loop(0, jnp.sum(near), lambda i, r: r.at[at[i]].set(prob.rss_at(grid[at[i]], deltas[at[i]])), rss)
    rss = jnp.where(jnp.isfinite(rss), rss, jnp.inf)
    u0 = grid[jnp.argmin(rss)]
    u, v, n, code, at_bound, hist, rss_u = refine(prob, u0, max_steps - 1, rtol, atol, token=token)
    profile = Profile(jnp.append(grid, u), jnp.append(rss, rss_u), jnp.concatenate([vs, v[None]]))
    return v, n, code, at_bound, hist, profile


def profile_of(fs: FreeSet, data, base: Params, rtol: float, atol: float, max_steps: int = 50) -> Profile:
    """The profile a varpro solve finds (its scan and refined optimum), as a certificate
    for another solver's answer; empty where varpro cannot run (over 10 linear unknowns)."""
    if fs.num_linear > 10:
        return Profile.empty(fs.size, data[0].y.dtype)
    return varpro(fs, data, base, max_steps, rtol, atol)[5]
