r"""Material fitting: `fit(scene, target, free=...)`.

The model image is linear in $\rho_a, \rho_d, \rho_s$ (and in the lights' $L_a, L_d,
L_s$) once the shininess $s$ is fixed (see `_fit_model`). The default solver,
`"varpro"` (variable projection, Golub & Pereyra 1973), uses it: for a given
$u = \log s$ the linear coefficients solve a small non-negative least-squares problem
exactly, and only $u$ is left to a nonlinear solver. A coarse scan over
$s \in [10^{-1}, 10^5]$ picks the basin, so the answer does not depend on the start;
Gauss-Newton with a trust region on the 1-D projected residual then converges in a
few steps.

For comparison, `"lm"`, `"gauss_newton"`, `"dogleg"` and `"bfgs"` run optimistix's
solvers on all free parameters at once, in log space ($\rho = e^z$, $s = e^u$), from
the scene's material. docs/fitting.md has the measurements.

Identifiability: $\rho_d$ and $L_d$ (and $\rho_s$ and $L_s$) enter the image only as
products, and the ambient term only as $\rho_a \sum_l L_a$; `fit` refuses the free
sets in which such a product cannot be split.
"""

import dataclasses
import math
import re
import time
from typing import Any, Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._fit_model import (
    FitError,
    SceneData,
    coefficients,
    gram,
    model_image,
    model_residual,
    prepare,
    specular_basis,
)
from ._render import float_dtype
from ._scene import Scene

SOLVERS = ("varpro", "lm", "gauss_newton", "dogleg", "bfgs")
DEFAULT_FREE = ("rho_a", "rho_d", "rho_s", "shininess")
_RHOS = ("rho_a", "rho_d", "rho_s")
_COMPONENT = ("ambient", "diffuse", "specular")
_LIGHT_KEYS = ("L_a", "L_d", "L_s")
# The coarse scan of the projected problem: s from 1e-1 to 1e5.
SCAN_RANGE = (1e-1, 1e5)
SCAN_POINTS = 48


# -- free parameters ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which parameters are free (static: it decides the compiled program)."""

    rho_size: tuple  # (m_a, m_d, m_s): 1 for a scalar rho, 3 for RGB
    rho_free: tuple  # three bools
    s_free: bool
    lights_free: tuple  # ((component index, light index), ...)

    def names(self) -> list[tuple[str, int]]:
        """(name, size) of the natural free vector's pieces, in order."""
        out = [(name, m) for name, m, f in zip(_RHOS, self.rho_size, self.rho_free) if f]
        if self.s_free:
            out.append(("shininess", 1))
        out += [(f"lights[{l}].{_LIGHT_KEYS[x]}", 3) for x, l in self.lights_free]
        return out

    @property
    def size(self) -> int:
        return sum(m for _, m in self.names())

    @property
    def num_linear(self) -> int:
        return sum(m for m, f in zip(self.rho_size, self.rho_free) if f) + 3 * len(self.lights_free)

    def product(self, x: int, n_lights: int) -> tuple:
        """Per light: is coefficient row (x, l) a free product rho_x L_x[l]?"""
        return tuple(self.rho_free[x] and (x, l) in self.lights_free for l in range(n_lights))


_LIGHT_RE = re.compile(r"^lights\[(\d+)\]\.(L_a|L_d|L_s)$")


def parse_free(free, scenes: Sequence[Scene]) -> Layout:
    """Check `free` against the scenes; refuse what the image cannot determine."""
    if isinstance(free, str):
        free = [f.strip() for f in free.split(",") if f.strip()]
    free = list(free)
    if not free:
        raise FitError("free: nothing to fit (name at least one of rho_a, rho_d, rho_s, shininess)")
    n_lights = len(scenes[0].lights)
    rho_free = [False, False, False]
    s_free = False
    lights = set()
    for name in free:
        if name in _RHOS:
            rho_free[_RHOS.index(name)] = True
        elif name in ("shininess", "s"):
            s_free = True
        elif name in _LIGHT_KEYS:
            lights |= {(_LIGHT_KEYS.index(name), l) for l in range(n_lights)}
        elif m := _LIGHT_RE.match(name):
            l = int(m.group(1))
            if l >= n_lights:
                raise FitError(f"free: {name}: the scene has {n_lights} light(s)")
            lights.add((_LIGHT_KEYS.index(m.group(2)), l))
        else:
            raise FitError(
                f"free: unknown parameter {name!r} (expected rho_a, rho_d, rho_s, shininess, "
                "L_a, L_d, L_s or lights[i].L_a, lights[i].L_d, lights[i].L_s)"
            )
    if lights and len(scenes) > 1:
        raise FitError("free: the lights' L_a, L_d, L_s can be fitted on one scene only, not jointly")
    for x, comp in enumerate(_COMPONENT):
        uses = rho_free[x] or any(xx == x for xx, _ in lights)
        for sc in scenes:
            if uses and comp not in sc.components:
                raise FitError(
                    f"free: the scene's components leave out {comp}, so {_RHOS[x]} and "
                    f"{_LIGHT_KEYS[x]} do not enter the image"
                )
    if s_free and any("specular" not in sc.components for sc in scenes):
        raise FitError("free: the scene's components leave out specular, so shininess does not enter the image")
    n_amb = rho_free[0] + sum(1 for x, _ in lights if x == 0)
    if n_amb > 1:
        raise FitError(
            "free: the ambient term is rho_a * (L_a of all lights summed): free at most one "
            "of rho_a and a single light's L_a"
        )
    for x in (1, 2):
        mine = {l for xx, l in lights if xx == x}
        if rho_free[x] and len(mine) == n_lights:
            raise FitError(
                f"free: {_RHOS[x]} and {_LIGHT_KEYS[x]} enter only as a product: with "
                f"{_LIGHT_KEYS[x]} free for every light, {_RHOS[x]} is not identifiable; fix "
                f"{_RHOS[x]} or one light's {_LIGHT_KEYS[x]}"
            )
    m0 = scenes[0].material
    sizes = tuple(int(np.size(getattr(m0, r))) for r in _RHOS)
    for sc in scenes[1:]:
        if tuple(int(np.size(getattr(sc.material, r))) for r in _RHOS) != sizes:
            raise FitError("scenes: a joint fit needs the same material shapes (scalar or RGB) in every scene")
    return Layout(sizes, tuple(rho_free), s_free, tuple(sorted(lights)))


# -- the parametrised model --------------------------------------------------------


def _rho(v, m):
    return v[0] if m == 1 else v


def _take_rhos(lay: Layout, v, base):
    """The rho's, free ones read from the head of v; and the offset after them."""
    rhos = list(base["rho"])
    off = 0
    for x in range(3):
        if lay.rho_free[x]:
            m = lay.rho_size[x]
            rhos[x] = _rho(v[off : off + m], m)
            off += m
    return rhos, off


def _take_lights(lay: Layout, v, off, sd: SceneData):
    """The lights' (L_a, L_d, L_s), free ones read from v at `off` on."""
    L = [sd.L_a, sd.L_d, sd.L_s]
    for x, l in lay.lights_free:
        L[x] = L[x].at[l].set(v[off : off + 3])
        off += 3
    return L


def unpack(lay: Layout, v, base, sd: SceneData):
    """Natural free vector -> (rho_a, rho_d, rho_s, s, L_a, L_d, L_s) for one scene."""
    rhos, off = _take_rhos(lay, v, base)
    s = base["s"]
    if lay.s_free:
        s = v[off]
        off += 1
    return (*rhos, s, *_take_lights(lay, v, off, sd))


def _coefficients_theta(lay: Layout, theta, base, sd: SceneData):
    """The coefficient matrix from the linear unknowns theta (affine in theta).

    A light whose L_x is free while rho_x is free too enters as the product
    P = rho_x L_x[l] (a free RGB triple); the other lights fix rho_x's scale."""
    rhos, off = _take_rhos(lay, theta, base)
    L = _take_lights(lay, theta, off, sd)
    C = coefficients(sd, rhos[0], rhos[1], rhos[2], *L)
    n = sd.num_lights
    for x in (1, 2):
        prod = lay.product(x, n)
        if any(prod):
            rows = 1 + (x - 1) * n + np.flatnonzero(prod)
            C = C.at[rows].set(L[x][np.flatnonzero(prod)])
    return C


def theta_to_natural(lay: Layout, theta, s, base):
    """Linear unknowns (and s) -> the natural free vector."""
    out = []
    off = 0
    rhos = list(base["rho"])
    for x in range(3):
        if lay.rho_free[x]:
            m = lay.rho_size[x]
            out.append(theta[off : off + m])
            rhos[x] = _rho(theta[off : off + m], m)
            off += m
    if lay.s_free:
        out.append(jnp.reshape(s, (1,)))
    for x, l in lay.lights_free:
        vals = theta[off : off + 3]
        off += 3
        if lay.rho_free[x]:
            r = jnp.broadcast_to(rhos[x], (3,))
            vals = jnp.where(r > 0, vals / jnp.where(r > 0, r, 1), 0)
        out.append(vals)
    return jnp.concatenate(out) if out else jnp.zeros(0)


def natural_residual(lay: Layout, v, base, data) -> jax.Array:
    """Model minus target at every fitted pixel of every scene, flattened."""
    rs = []
    for sd in data:
        ra, rd, rs_, s, La, Ld, Ls = unpack(lay, v, base, sd)
        C = coefficients(sd, ra, rd, rs_, La, Ld, Ls)
        rs.append(model_residual(sd, specular_basis(sd, s), C).ravel())
    return jnp.concatenate(rs)


# -- non-negative least squares for the few linear unknowns --------------------------


def _subsets(p: int) -> np.ndarray:
    return ((np.arange(2**p)[:, None] >> np.arange(p)[None]) & 1).astype(bool)


def _spd_solve(A, b):
    """Gaussian elimination without pivoting, unrolled (A is symmetric positive
    definite after Jacobi scaling; a singular one gives non-finite values)."""
    p = b.shape[0]
    rows = jnp.arange(p)
    for k in range(p):
        below = rows > k
        f = jnp.where(below, A[:, k] / A[k, k], 0)
        A = A - f[:, None] * A[k][None, :]
        b = b - f * b[k]
    x = jnp.zeros_like(b)
    for k in reversed(range(p)):
        x = x.at[k].set((b[k] - A[k] @ x) / A[k, k])
    return x


def nnls(G, b):
    """argmin_{x >= 0} x^T G x - 2 b^T x for p <= 10 unknowns, by trying every active
    set: the feasible candidate with the least objective is the exact optimum."""
    p = b.shape[0]
    d = jnp.sqrt(jnp.diagonal(G))
    d = jnp.where(d > 0, d, 1)
    Gs = G / (d[:, None] * d[None, :])
    bs = b / d
    eye = jnp.eye(p, dtype=G.dtype)

    def one(m):
        A = jnp.where(m[:, None] & m[None, :], Gs, eye)
        x = jnp.where(m, _spd_solve(A, jnp.where(m, bs, 0)), 0)
        ok = jnp.all(x >= 0) & jnp.all(jnp.isfinite(x))
        obj = x @ (Gs @ x) - 2 * bs @ x
        return x, jnp.where(ok, obj, jnp.inf)

    xs, objs = jax.vmap(one)(jnp.asarray(_subsets(p)))
    return xs[jnp.argmin(objs)] / d


class _Projected(eqx.Module):
    """The variable-projection problem: for u = log s, the exact linear coefficients."""

    lay: Layout = eqx.field(static=True)
    data: tuple
    base: dict
    C0: tuple
    K: tuple
    yy: jax.Array
    n: jax.Array

    @classmethod
    def build(cls, lay, data, base):
        p = lay.num_linear
        C0, K = [], []
        for sd in data:
            f = lambda th, sd=sd: _coefficients_theta(lay, th, base, sd)
            zero = jnp.zeros(p, sd.y.dtype)
            C0.append(f(zero))
            K.append(jax.jacfwd(f)(zero))  # (nb, 3, p); exact: f is affine
        yy = sum(jnp.sum(sd.y * sd.y) for sd in data)
        n = sum(sd.count for sd in data)
        return cls(lay, tuple(data), base, tuple(C0), tuple(K), yy, n)

    def s_of(self, u):
        return jnp.exp(u) if self.lay.s_free else self.base["s"]

    def solve(self, u):
        """Exact non-negative linear coefficients at u, the specular bases, and the RSS."""
        s = self.s_of(jnp.asarray(u, self.yy.dtype))
        p = self.lay.num_linear
        dt = self.yy.dtype
        G = jnp.zeros((p, p), dt)
        b = jnp.zeros(p, dt)
        parts = []
        for sd, C0, K in zip(self.data, self.C0, self.K):
            S = specular_basis(sd, s)
            GB, By = gram(sd, S)
            G = G + jnp.einsum("bcj,be,eck->jk", K, GB, K)
            b = b + jnp.einsum("bcj,bc->j", K, By - GB @ C0)
            parts.append((S, GB, By))
        theta = nnls(G, b) if p else jnp.zeros(0, dt)
        rss = self.yy
        for (S, GB, By), C0, K in zip(parts, self.C0, self.K):
            C = C0 + K @ theta
            rss = rss - 2 * jnp.sum(C * By) + jnp.sum(C * (GB @ C))
        return theta, s, parts, rss

    def residual(self, u, args=None):
        theta, s, parts, _ = self.solve(u)
        rs = []
        for sd, (S, _, _), C0, K in zip(self.data, parts, self.C0, self.K):
            rs.append(model_residual(sd, S, C0 + K @ theta).ravel())
        r = jnp.concatenate(rs) / jnp.sqrt(self.n)
        return r.astype(_outer(r.dtype)), theta_to_natural(self.lay, theta, s, self.base).astype(_outer(r.dtype))

    def rss(self, u):
        return self.solve(u)[3]

    def residual_shape(self):
        return (sum(int(sd.y.size) for sd in self.data),)


# -- the solve loop, with a host callback per iteration --------------------------------

_RECORD: list = []
_PROGRESS: list = [None]


def _record(step, v, rmse):
    _RECORD.append((time.perf_counter(), int(step), np.asarray(v), float(rmse)))
    cb = _PROGRESS[0]
    if cb is not None:
        cb({"iteration": len(_RECORD) - 1, "t": _RECORD[-1][0] - _RECORD[0][0], "rmse": float(rmse)})


def _callback(step, v, rmse):
    jax.debug.callback(_record, step, v, rmse, ordered=True)


def _iterate(solver, fn, y0, max_steps: int, minimise: bool):
    """optimistix's iterative_solve loop, reporting every step to the host."""
    tags = frozenset()
    opts: dict[str, Any] = {}
    f_struct, aux_struct = jax.eval_shape(lambda y: fn(y, None), y0)
    state = solver.init(fn, y0, None, opts, f_struct, aux_struct, tags)
    dyn0, static = eqx.partition(state, eqx.is_array)
    R = optx.RESULTS

    def cond(c):
        _, n, _, done, res = c
        return (~done) & (res == R.successful) & (n < max_steps)

    def body(c):
        y, n, dyn, _, _ = c
        st = eqx.combine(static, dyn)
        y, st, _ = solver.step(fn, y, None, opts, st, tags)
        done, res = solver.terminate(fn, y, None, opts, st, tags)
        finite = jnp.all(jnp.isfinite(y))
        res = R.where(finite, res, R.nonfinite)
        if minimise:
            rmse = jnp.sqrt(2 * jnp.maximum(st.f_info.f, 0))
        else:
            rmse = jnp.sqrt(jnp.sum(st.f_info.residual**2))
        _callback(n + 1, st.aux, rmse)
        dyn, _ = eqx.partition(st, eqx.is_array)
        return y, n + 1, dyn, done, res

    c = (y0, jnp.array(0), dyn0, jnp.array(False), R.successful)
    y, n, dyn, done, res = jax.lax.while_loop(cond, body, c)
    st = eqx.combine(static, dyn)
    code = jnp.where(
        res == R.nonfinite, 2, jnp.where(res != R.successful, 3, jnp.where(done, 0, 1))
    )
    return y, st.aux, n, code


def _refine(prob, u0, max_steps: int, rtol: float, atol: float):
    """Gauss-Newton on the 1-D projected residual r(u), u = log s, with a trust region.

    One Jacobian-vector product per iteration gives the residual and its exact
    derivative (through the non-negative solve: Golub and Pereyra's full Jacobian) at
    the trial point; the step is accepted when the RSS does not grow. Converged: an
    accepted step, or a trust radius, below atol + rtol |u|."""
    dt = jnp.result_type(u0)

    def eval_at(u):
        (r, v), (dr, _) = jax.jvp(prob.residual, (u,), (jnp.ones((), dt),))
        return r, dr, v

    # The state holds the last accepted point (u, r, J, v) and the trial point; the
    # first iteration evaluates the start, which is always accepted (f = inf before).
    def cond(c):
        return (~c[1]) & (c[0] < max_steps + 1)

    def body(c):
        k, _, u, f, r, J, v, u_try, radius = c
        r_new, J_new, v_new = eval_at(u_try)
        f_new = jnp.sum(r_new * r_new)
        step = u_try - u
        accept = jnp.isfinite(f_new) & (f_new <= f)
        u, f, r, J, v = jax.tree_util.tree_map(
            lambda a, b: jnp.where(accept, a, b), (u_try, f_new, r_new, J_new, v_new), (u, f, r, J, v)
        )
        tol = atol + rtol * jnp.abs(u)
        radius = jnp.where(accept, jnp.maximum(radius, 2 * jnp.abs(step)), jnp.abs(step) / 4)
        H = jnp.sum(J * J)
        g = jnp.sum(J * r)
        nxt = jnp.clip(jnp.where(H > 0, -g / jnp.where(H > 0, H, 1), 0), -radius, radius)
        done = (k > 0) & ((accept & (jnp.abs(step) <= tol)) | (radius <= tol)) | (H == 0)
        _callback(k + 1, v, jnp.sqrt(f))
        return k + 1, done, u, f, r, J, v, u + nxt, radius

    n = prob.n.astype(dt)
    zero_r = jnp.zeros(prob.residual_shape(), dt)
    v0 = jnp.zeros(prob.lay.size, dt)
    inf = jnp.asarray(jnp.inf, dt)
    c = (jnp.array(0), jnp.array(False), u0, inf, zero_r, zero_r, v0, u0, jnp.ones((), dt))
    k, done, u, f, r, J, v, _, _ = jax.lax.while_loop(cond, body, c)
    del n
    finite = jnp.all(jnp.isfinite(v)) & jnp.isfinite(u)
    code = jnp.where(~finite, 2, jnp.where(done, 0, 1))
    return u, v, k, code


def _outer(dtype):
    """The solvers' own dtype: float64 whenever JAX has it (optimistix mixes its float
    constants with y's dtype), while the pixels are computed in the fit's dtype."""
    return jnp.float64 if jax.config.jax_enable_x64 else dtype


def _make_solver(name, rtol, atol):
    if name == "varpro":
        return None  # its own 1-D refinement, `_refine`
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise FitError(f"solver: unknown value {name!r} (expected one of: {', '.join(SOLVERS)})")


def _program(lay: Layout, solver_name: str, rtol: float, atol: float, max_steps: int):
    """The whole solve as one function of (data, base, start), to be compiled once."""
    solver = _make_solver(solver_name, rtol, atol)

    if solver_name == "varpro":

        def run(data, base, v0):
            prob = _Projected.build(lay, data, base)
            dt = prob.yy.dtype
            if not lay.s_free:  # linear least squares: one exact solve
                r, v = prob.residual(jnp.zeros((), dt))
                _callback(1, v, jnp.sqrt(jnp.sum(r**2)))
                return v, jnp.array(1), jnp.array(0)
            grid = jnp.linspace(math.log(SCAN_RANGE[0]), math.log(SCAN_RANGE[1]), SCAN_POINTS, dtype=dt)
            rss = jax.lax.map(prob.rss, grid, batch_size=16)
            rss = jnp.where(jnp.isfinite(rss), rss, jnp.inf)
            u0 = grid[jnp.argmin(rss)].astype(_outer(dt))
            u, v, n, code = _refine(prob, u0, max_steps - 1, rtol, atol)
            return v, n, code

        return run

    def run(data, base, v0):
        dt = v0.dtype
        scale = 1 / jnp.sqrt(sum(sd.count for sd in data))

        def fn(z, args):
            v = jnp.exp(z.astype(dt))
            r = natural_residual(lay, v, base, data) * scale
            return r.astype(z.dtype), v.astype(z.dtype)

        if solver_name == "bfgs":

            def fmin(z, args):
                r, v = fn(z, args)
                return 0.5 * jnp.sum(r**2), v

            _, v, k, code = _iterate(solver, fmin, jnp.log(v0).astype(_outer(dt)), max_steps, True)
        else:
            _, v, k, code = _iterate(solver, fn, jnp.log(v0).astype(_outer(dt)), max_steps, False)
        return v.astype(dt), k, code

    return run


_COMPILED: dict = {}


def _shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((l.shape, str(l.dtype)) for l in leaves)


def _statistics(lay: Layout, v, base, data):
    """Gauss-Newton covariance sigma^2 (J^T J)^-1, sigma^2 = RSS / (n - p), and the peak
    of the specular lobe over the fitted pixels."""
    r = natural_residual(lay, v, base, data)
    J = jax.jacfwd(lambda vv: natural_residual(lay, vv, base, data))(v)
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
    # A direction that J^T J cannot see makes the variance of its parameters infinite.
    weak = jnp.any((~good)[None, :] & (jnp.abs(evecs) > 1e-6), axis=1) | (d == 0)
    se = jnp.where(weak, jnp.inf, jnp.sqrt(jnp.maximum(var, 0)))
    peaks = []
    for sd in data:
        s = unpack(lay, v, base, sd)[3]
        lobe = jnp.where(sd.sw > 0, jnp.exp(s * sd.logx), 0)
        peaks.append(jnp.max(lobe) if lobe.size else jnp.zeros((), lobe.dtype))
    return se, jnp.sqrt(rss / n), jnp.max(jnp.stack(peaks)), jnp.sum(~good)


# -- results ----------------------------------------------------------------------


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return _jsonable(np.asarray(x).tolist())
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
      `compile_seconds` (0 when cached), `raster_seconds` (rasterization and
      precomputation), `rmse` (over the fitted pixels and channels).
    - `history`: one entry per iteration: `t` (seconds from the start of the solve),
      `rmse`, `material` (and `param_error` when a ground truth was given).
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
    lights: list | None = None
    truth: dict | None = None
    param_error: float | None = None
    _model: Any = dataclasses.field(default=None, repr=False)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("_")}
        for k in ("lights", "truth", "param_error"):
            if d[k] is None:
                del d[k]
        return _jsonable(d)

    def model_images(self) -> list:
        """The fitted model at the fitted pixels, (H, W, 3) per target, NaN elsewhere."""
        return [f() for f in (self._model or [])]


def _material_dict(lay: Layout, v, base_np) -> dict:
    out = {}
    off = 0
    rhos = list(base_np["rho"])
    for x in range(3):
        if lay.rho_free[x]:
            m = lay.rho_size[x]
            rhos[x] = v[off : off + m] if m == 3 else v[off]
            off += m
    s = base_np["s"]
    if lay.s_free:
        s = v[off]
    for name, r in zip(_RHOS, rhos):
        r = np.asarray(r, np.float64)
        out[name] = float(r) if r.ndim == 0 else [float(t) for t in r]
    out["shininess"] = float(s)
    return out


def _split(lay: Layout, v) -> dict:
    """Natural free vector -> {name: value (float or list)}."""
    out = {}
    off = 0
    for name, m in lay.names():
        piece = np.asarray(v[off : off + m], np.float64)
        out[name] = float(piece[0]) if m == 1 else [float(t) for t in piece]
        off += m
    return out


def _truth_vector(lay: Layout, truth, scene: Scene) -> np.ndarray | None:
    if truth is None:
        return None
    if isinstance(truth, Scene):
        mat = truth.to_dict()["material"]
        lights = truth.to_dict()["lights"]
    else:
        mat = dict(truth)
        lights = mat.pop("lights", None)
    parts = []
    for x in range(3):
        if lay.rho_free[x]:
            val = np.asarray(mat[_RHOS[x]], np.float64)
            parts.append(np.broadcast_to(val, (lay.rho_size[x],)) if lay.rho_size[x] == 3 else val.reshape(1))
    if lay.s_free:
        parts.append(np.array([float(mat["shininess"])]))
    for x, l in lay.lights_free:
        src = lights if lights is not None else scene.to_dict()["lights"]
        parts.append(np.asarray(src[l].get(_LIGHT_KEYS[x], [0, 0, 0]), np.float64))
    return np.concatenate(parts)


def _param_error(v, truth):
    v = np.asarray(v, np.float64)
    scale = np.where(np.abs(truth) > 0, np.abs(truth), 1)
    return float(np.max(np.abs(v - truth) / scale))


_REASONS = {
    0: "tolerances met",
    1: "step limit reached",
    2: "a non-finite value appeared",
    3: "the solver failed",
}


def _default_tols(dtype):
    if jnp.dtype(dtype) == jnp.float64:
        return 1e-8, 1e-10
    return 1e-5, 1e-7


def fit(
    scene: Scene | Sequence[Scene],
    target,
    *,
    free=DEFAULT_FREE,
    solver: str = "varpro",
    mask=None,
    dtype=None,
    truth=None,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    saturation: float | None = None,
    progress: Callable[[dict], None] | None = None,
) -> FitResult:
    r"""Fit the scene's material (and optionally its lights' colours) to a target image.

    **Arguments:**

    - `scene`: the scene (geometry, camera, lights, shading); its material is the start.
      A list of scenes with a list of targets fits one material to all jointly.
    - `target`: `(H, W, 3)` or `(H, W, 4)` linear RGB(A), top row first, the camera's size.
      Pixels that are not finite, whose alpha is below 1, that `mask` leaves out, that are
      saturated (any channel >= `saturation`, when given) or that the model does not
      cover are left out and counted in `result.pixels`.
    - `free`: names among `rho_a`, `rho_d`, `rho_s`, `shininess`, `L_a`, `L_d`, `L_s`
      (every light's) and `lights[i].L_a` etc. Combinations that only enter as a
      product are refused with `FitError`.
    - `solver`: `"varpro"` (default), `"lm"`, `"gauss_newton"`, `"dogleg"`, `"bfgs"`.
    - `mask`: `(H, W)` booleans, True where the pixel is fitted (a list for joint fits).
    - `dtype`: float32 or float64 (default: JAX's).
    - `truth`: a material dict (with an optional `"lights"` list) or a `Scene`: adds
      `param_error` (max relative error over the free parameters) to the history.
    - `max_steps`, `rtol`, `atol`: the solver's limits (defaults depend on the dtype).
    - `progress`: called with `{"iteration", "t", "rmse"}` after each iteration.

    **Returns:** a `FitResult`.
    """
    scenes = list(scene) if isinstance(scene, (list, tuple)) else [scene]
    targets = list(target) if isinstance(target, (list, tuple)) else [target]
    if len(targets) != len(scenes):
        raise FitError(f"target: {len(scenes)} scene(s) but {len(targets)} target(s)")
    masks = list(mask) if isinstance(mask, (list, tuple)) else [mask] * len(scenes)
    if len(masks) != len(scenes):
        raise FitError(f"mask: {len(scenes)} scene(s) but {len(masks)} mask(s)")
    if solver not in SOLVERS:
        raise FitError(f"solver: unknown value {solver!r} (expected one of: {', '.join(SOLVERS)})")
    dtype = jnp.dtype(dtype or float_dtype())
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise FitError("dtype: float64 needs jax_enable_x64 (jax.config.update('jax_enable_x64', True))")
    if dtype not in (jnp.float32, jnp.float64):
        raise FitError(f"dtype: expected float32 or float64, got {dtype}")
    lay = parse_free(free, scenes)
    if solver == "varpro" and lay.num_linear > 10:
        raise FitError(
            f"free: {lay.num_linear} linear unknowns are too many for the varpro solver's exact "
            "non-negative solve (at most 10); use solver='lm'"
        )
    d_rtol, d_atol = _default_tols(dtype)
    rtol = d_rtol if rtol is None else rtol
    atol = d_atol if atol is None else atol

    t0 = time.perf_counter()
    data, pixels, used_maps = [], [], []
    for i, (sc, tg, mk) in enumerate(zip(scenes, targets, masks)):
        what = "target" if len(scenes) == 1 else f"target[{i}]"
        sd, counts, used = prepare(sc, tg, mask=mk, dtype=dtype, saturation=saturation, what=what)
        if counts["used"] == 0:
            raise FitError(f"{what}: no pixel is left to fit ({counts})")
        data.append(sd)
        pixels.append(counts)
        used_maps.append(used)
    data = tuple(data)
    jax.block_until_ready(data)
    raster_seconds = time.perf_counter() - t0
    if sum(c["used"] for c in pixels) * 3 <= lay.size:
        raise FitError(f"target: {sum(c['used'] for c in pixels)} pixels are too few for {lay.size} unknowns")

    m0 = scenes[0].material
    base_np = {
        "rho": [np.asarray(getattr(m0, r), np.float64) for r in _RHOS],
        "s": np.asarray(m0.shininess, np.float64),
    }
    base = {"rho": [jnp.asarray(r, dtype) for r in base_np["rho"]], "s": jnp.asarray(base_np["s"], dtype)}
    start_parts = []
    for x in range(3):
        if lay.rho_free[x]:
            start_parts.append(np.broadcast_to(base_np["rho"][x], (lay.rho_size[x],)).ravel())
    if lay.s_free:
        start_parts.append(base_np["s"].reshape(1))
    for x, l in lay.lights_free:
        start_parts.append(np.asarray(getattr(scenes[0].lights[l], _LIGHT_KEYS[x]), np.float64))
    v0_np = np.concatenate(start_parts)
    # Log-space solvers cannot start at 0.
    v0 = jnp.asarray(np.maximum(v0_np, 1e-3), dtype)

    key = (lay, solver, rtol, atol, max_steps, _shape_key((data, base, v0)))
    compile_seconds = 0.0
    if key not in _COMPILED:
        tc = time.perf_counter()
        program = jax.jit(_program(lay, solver, rtol, atol, max_steps)).lower(data, base, v0).compile()
        stats = jax.jit(lambda v, b, d: _statistics(lay, v, b, d)).lower(v0, base, data).compile()
        compile_seconds = time.perf_counter() - tc
        _COMPILED[key] = program, stats
    compiled, stats = _COMPILED[key]

    _RECORD.clear()
    _PROGRESS[0] = progress
    try:
        ts = time.perf_counter()
        _RECORD.append((ts, 0, None, math.nan))  # the clock's origin
        v, n_iter, code = compiled(data, base, v0)
        v = np.asarray(v, np.float64)
        jax.effects_barrier()
        fit_seconds = time.perf_counter() - ts
        records = list(_RECORD[1:])
    finally:
        _PROGRESS[0] = None
        _RECORD.clear()

    truth_v = _truth_vector(lay, truth, scenes[0])
    history = []
    for t, _, vv, rm in records:
        entry = {"t": t - ts, "rmse": rm, "material": _material_dict(lay, vv, base_np)}
        if lay.lights_free:
            entry["lights"] = _split(lay, vv)
        if truth_v is not None:
            entry["param_error"] = _param_error(vv, truth_v)
        history.append(entry)

    se, rmse, peak, n_weak = stats(jnp.asarray(v, dtype), base, data)
    se = np.asarray(se, np.float64)
    code = int(code)
    reason = _REASONS[code]
    if code == 1:
        reason += f" (max_steps={max_steps})"
    warnings = []
    if (lay.rho_free[2] or lay.s_free) and float(peak) < 0.5:
        warnings.append("no pixel sees the highlight: rho_s and shininess are not identifiable")
    if int(n_weak):
        weak = [name for name, val in _split(lay, se).items() if val is None or not np.all(np.isfinite(val))]
        warnings.append(
            "J^T J is singular at the solution: " + (", ".join(weak) or "some parameters") + " not identifiable"
        )
    names = _split(lay, v)
    for name, val in names.items():
        if name.startswith("rho") and np.any(np.asarray(val) == 0):
            warnings.append(f"{name} is at its bound 0")

    lights_out = None
    if lay.lights_free:
        lights_out = []
        for l, light in enumerate(scenes[0].lights):
            entry = {k: [float(t) for t in np.asarray(getattr(light, k))] for k in _LIGHT_KEYS}
            lights_out.append(entry)
        for name, val in names.items():
            if m := _LIGHT_RE.match(name):
                lights_out[int(m.group(1))][m.group(2)] = val

    def model_fn(i):
        def f():
            sd = data[i]
            args = unpack(lay, jnp.asarray(v, dtype), base, sd)
            ra, rd, rs_, s, La, Ld, Ls = args
            return model_image(sd, used_maps[i], scenes[i].background, ra, rd, rs_, s, La, Ld, Ls)

        return f

    return FitResult(
        material=_material_dict(lay, v, base_np),
        converged=code == 0,
        reason=reason,
        iterations=int(n_iter),
        fit_seconds=fit_seconds,
        compile_seconds=compile_seconds,
        raster_seconds=raster_seconds,
        rmse=float(rmse),
        history=history,
        standard_errors={k: v_ for k, v_ in _jsonable(_split(lay, se)).items()},
        warnings=warnings,
        pixels=pixels,
        solver=solver,
        free=[name for name, _ in lay.names()],
        dtype=str(dtype),
        start=_material_dict(lay, v0_np, base_np),
        lights=lights_out,
        truth=None if truth_v is None else _jsonable(_split(lay, truth_v)),
        param_error=None if truth_v is None else _param_error(v, truth_v),
        _model=[model_fn(i) for i in range(len(scenes))],
    )


__all__ = ["fit", "FitResult", "FitError", "SOLVERS", "DEFAULT_FREE"]
