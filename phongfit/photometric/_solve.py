r"""The photometric-stereo solver: a robust least-squares start, then the Phong model
per pixel (normal and diffuse colour) with the specular lobe shared by the object.

The model of observation $y_{kc}$ of a pixel (normal $n$) under light $k$ (unit
direction $d_k$ towards the light, RGB intensity $E_{kc}$), seen by an orthographic
camera looking along $-z$ (docs/conventions.md sections 1 and 8: the light travels
along $l = -d_k$, $e = (0, 0, -1)$, $r = l - 2 \langle n, l\rangle n$):

$$y_{kc} = \rho_{d,c}\, E_{kc} \max(n\cdot d_k, 0)^{p} + \rho_{s,c}\, E_{kc} \max(-r\cdot e, 0)^{s}$$

with $p = 1$ for Phong. The factors come from `phongfit._shading.light_terms`, the
renderer's own function, so what is fitted is what `pf.render` draws.

Stages (two compiled programs per capture size: stages 1-3 per configuration,
stage 4 alone, which the normal field's prior of `_smooth` (stage 5, numpy) runs
again on the normals it gives):

1. **Start** (Woodham's least squares, made robust): per pixel, the grey values
   $g_k = \mathrm{mean}_c(y_{kc} / E_{kc})$ of the usable observations (no channel
   saturated, brighter than `dark`) are ranked; the darkest `trim[0]` and the
   brightest `trim[1]` fractions are dropped (attached and cast shadows at the
   bottom, highlights at the top; at most as many as leave three), and
   $b = \arg\min \sum_k (d_k\cdot b - g_k)^2$ over the rest; $n = b / |b|$. A pixel
   with fewer than three usable observations, or whose kept lights do not span
   three dimensions ($\det A < $ `CONDITION` $(\operatorname{tr} A / 3)^3$ for
   $A = \sum d_k d_k^T$: the product of its eigenvalues against their mean cubed), is *undetermined*: reported, never given a normal.
2. **Refinement**, `iterations` rounds of: the observations each pixel uses
   (unsaturated, lit by the current normal, $n\cdot d_k > 0$, and not an outlier:
   an RGB residual above `outlier` times the robust scale $1.4826\,
   \mathrm{median}|r|$ of the previous round: cast shadows, inter-reflections and
   the highlight's core, which one lobe does not follow), then `lm_steps` steps of
   Levenberg-Marquardt on every pixel's normal in its tangent plane (2 unknowns a
   pixel, $\rho_d$ eliminated in closed form: variable projection, clipped at 0)
   *jointly* with the shared parameters ($p$ when `fit_exponent`, $\log s$,
   $\rho_s$): the normal equations are P independent 2 x 2 blocks bordered by a
   few shared rows, solved through the blocks' Schur complement (on a subset of at
   most `SCAN_PIXELS` pixels for the shared step). The lobe starts from a grid and
   golden-section search in $\log s$ ($\rho_s$ in closed form, every pixel's
   $\rho_d$ projected out), because its RSS has several minima in $s$.
   `fit_exponent` frees the diffuse fall-off $p$ of the normal stage: the DiLiGenT
   ball darkens faster than Lambert's cosine towards grazing light, and a cosine
   there tilts every normal outwards (measured: docs/photos.md).
   `skirt` > 0 adds a second, broad lobe to the normal stage ($\rho_{s2}$ RGB from
   0, $\log s_2$ from $\log$ `skirt`, both shared, in the same bordered system):
   a glossy surface's wide skirt, which one sharp lobe leaves to the diffuse term.
3. **Final robust round** (`final`, after at least one refinement round):
   `final_steps` LM steps on the normals with the shared lobe, $p$ kept, on every
   unsaturated lit observation, no outlier excluded: Cauchy IRLS weights
   $1 / (1 + (r / (\mathrm{robust}\,\sigma))^2)$, $\sigma = 1.4826\,\mathrm{median}|r|$.
   The highlights' cores, left out of the rounds above, inform the normals here.
4. **Material**: with the normals fixed, the Phong material ($p = 1$), fitted to
   every unsaturated observation the normals light: the lobe by the same search,
   then $\rho_d$ per pixel in closed form. This is what `Capture` renders.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import compile_lowered
from .._numerics import normalize
from .._shading import light_terms, lobe_value

__all__ = ["SolveConfig", "solve", "solve_fixed", "woodham"]

#: det(A) / (tr(A) / 3)^3 of the kept lights' A = sum d d^T below this: undetermined.
CONDITION = 1e-3
#: The shared parameters are searched on at most this many pixels.
SCAN_PIXELS = 2048
#: log(s) range of the shininess search.
LOG_S_RANGE = (0.0, float(np.log(1e4)))
#: The diffuse exponent's range when fitted.
P_RANGE = (0.7, 1.6)

STATUS = ("fitted", "saturated", "dark", "undetermined")
#: The status map's value off the object's mask.
BACKGROUND = -1


def status_names() -> dict:
    """The status map's codes and names."""
    return {BACKGROUND: "background", **dict(enumerate(STATUS))}


class SolveConfig(NamedTuple):
    """The solver's static options (one compiled program per value)."""

    iterations: int = 3
    lm_steps: int = 4
    specular: bool = True
    fit_exponent: bool = True
    outlier: float = 6.0
    trim: tuple = (0.25, 0.25)
    dark: float = 1e-3
    grid: int = 16
    golden: int = 10
    final: int = 0
    final_steps: int = 3
    robust: float = 2.0
    skirt: float = 0.0
    #: False: the program stops at the normals; `material` fits the material.
    material: bool = True


class _Lights(NamedTuple):
    """K directional lights as `light_terms` wants one: `incident` gives the way the
    light travels (minus the direction towards it), the same at every point."""

    travel: tuple

    def incident(self, p):
        return self.travel, None


def _lights(d):
    """`d` (K, 3) towards the lights -> the way they travel, as (K, 1) columns."""
    return _Lights(tuple(-d[:, c : c + 1] for c in range(3)))


def _terms(n, lights, s=None, p=None, s2=None):
    """(diffuse factor max(n.d, 0)^p, lobe max(-r.e, 0)^s or None), (K, P), of the
    normals `n` (a Vec3 of (1, P) rows); with `s2`, a third item: the skirt's lobe
    max(-r.e, 0)^s2."""
    dt = jnp.result_type(n[0])
    zero = jnp.zeros((), dt)
    e = (zero, zero, -jnp.ones((), dt))
    cos_d, lobe, _ = light_terms(n, n, e, lights, specular=s is not None)  # p: unused by directional lights
    if p is not None:
        pos = cos_d > 0
        cos_d = jnp.where(pos, jnp.exp(p * jnp.log(jnp.where(pos, cos_d, 1))), 0)
    spec = None if s is None else lobe_value(lobe, s)
    if s2 is not None:
        return cos_d, spec, lobe_value(lobe, s2)
    return cos_d, spec


def _rows(n):
    """(3, P) normals as a Vec3 of (1, P) rows."""
    return n[0:1], n[1:2], n[2:3]


def _safe_div(a, b):
    ok = b > 0
    return jnp.where(ok, a / jnp.where(ok, b, 1), 0)


# The layout inside: observations Y (3, K, P) (channel, light, pixel: the pixels are
# the minor axis, where XLA on CPU vectorises best), weights (K, P), normals (3, P),
# intensities E (3, K, 1).

# -- the start -----------------------------------------------------------------------


def _start(Y, usable, d, E, cfg):
    """Robust Woodham: (normals (3, P), kept (K, P), status (P,))."""
    g = jnp.mean(Y / E, axis=0)  # (K, P): under unit light
    bright = jnp.max(Y, axis=0) > cfg.dark
    n_u = jnp.sum(usable, axis=0)
    cand = usable & bright
    n_c = jnp.sum(cand, axis=0)
    key = jnp.where(cand, g, jnp.inf).T  # sorted along the minor axis
    rank = jnp.argsort(jnp.argsort(key, axis=1), axis=1).T  # candidates first, darkest first
    most = jnp.maximum(n_c - 3, 0) // 2
    lo = jnp.minimum(jnp.floor(cfg.trim[0] * n_c).astype(n_c.dtype), most)
    hi = jnp.minimum(jnp.floor(cfg.trim[1] * n_c).astype(n_c.dtype), most)
    kept = cand & (rank >= lo[None]) & (rank < (n_c - hi)[None])
    w = kept.astype(Y.dtype)
    A = jnp.einsum("kp,ki,kj->pij", w, d, d)
    r = jnp.einsum("kp,kp,ki->pi", w, g, d)
    ok = (jnp.sum(kept, axis=0) >= 3) & (jnp.linalg.det(A) > CONDITION * (jnp.trace(A, axis1=1, axis2=2) / 3) ** 3)
    A = jnp.where(ok[:, None, None], A, jnp.eye(3, dtype=Y.dtype))
    b = jnp.linalg.solve(A, r[..., None])[..., 0].T
    n = jnp.stack(normalize((b[0], b[1], b[2]))[0])
    ok = ok & jnp.any(n != 0, axis=0)
    status = jnp.where(n_u < 3, 1, jnp.where(n_c < 3, 2, jnp.where(ok, 0, 3)))
    n = jnp.where((status == 0)[None], n, jnp.asarray([[0], [0], [1]], Y.dtype))
    return n, kept, status


def woodham(Y, d, E, usable=None):
    """Woodham's least squares on every given observation (the benchmark's
    baseline): the grey values under unit light, $b = (L^T L)^{-1} L^T g$, per pixel.
    `Y` `(P, K, 3)`; returns unit normals `(P, 3)` (numpy, float64)."""
    Y = np.asarray(Y, np.float64)
    d = np.asarray(d, np.float64)
    g = np.mean(Y / np.asarray(E, np.float64)[None], axis=-1)
    if usable is None:
        b = np.linalg.lstsq(d, g.T, rcond=None)[0].T
    else:
        w = np.asarray(usable, np.float64)
        A = np.einsum("pk,ki,kj->pij", w, d, d) + 1e-12 * np.eye(3)
        b = np.linalg.solve(A, np.einsum("pk,pk,ki->pi", w, g, d)[..., None])[..., 0]
    return b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-300)


# -- the shared parameters -------------------------------------------------------------


def _profile(n, Y, w, lights, E, s, p, specular):
    """RSS with every pixel's rho_d and the shared rho_s (per channel) solved in closed
    form, and that rho_s: the variable projection of the shared lobe."""
    cos_p, lobe = _terms(_rows(n), lights, s if specular else None, p)
    a = cos_p[None] * E
    wa = w[None] * a
    aa = jnp.sum(wa * a, 1)
    ay = jnp.sum(wa * Y, 1)
    yy = jnp.sum(w[None] * Y * Y, 1) - _safe_div(ay * ay, aa)
    if not specular:
        return jnp.sum(yy), jnp.zeros(3, Y.dtype)
    B = lobe[None] * E
    wB = w[None] * B
    ab = jnp.sum(wa * B, 1)
    bb = jnp.sum(wB * B, 1) - _safe_div(ab * ab, aa)
    by = jnp.sum(wB * Y, 1) - _safe_div(ab * ay, aa)
    BB, BY = jnp.sum(bb, 1), jnp.sum(by, 1)
    rho_s = jnp.maximum(_safe_div(BY, BB), 0)
    rss = jnp.sum(yy) - jnp.sum(2 * rho_s * BY - rho_s * rho_s * BB)
    return rss, rho_s


def _golden(f, lo, hi, steps):
    """The minimiser of a unimodal `f` on [lo, hi], by golden-section search."""
    phi = (5.0**0.5 - 1) / 2  # a Python float: weak, keeps the dtype
    a, b = lo, hi
    c, e = b - phi * (b - a), a + phi * (b - a)
    fc, fe = f(c), f(e)

    def step(_, st):
        a, b, c, e, fc, fe = st
        left = fc < fe
        a2 = jnp.where(left, a, c)
        b2 = jnp.where(left, e, b)
        c2 = jnp.where(left, b2 - phi * (b2 - a2), e)
        e2 = jnp.where(left, c, a2 + phi * (b2 - a2))
        x_new = jnp.where(left, c2, e2)
        f_new = f(x_new)
        fc2 = jnp.where(left, f_new, fe)
        fe2 = jnp.where(left, fc, f_new)
        return a2, b2, c2, e2, fc2, fe2

    a, b, c, e, fc, fe = jax.lax.fori_loop(0, steps, step, (a, b, c, e, fc, fe))
    return jnp.where(fc < fe, c, e)


def _search(f, lo, hi, grid, golden, dtype):
    """A grid of `grid` points on [lo, hi], then golden section between the best
    point's neighbours."""
    xs = jnp.linspace(lo, hi, grid, dtype=dtype)
    vals = jax.lax.map(f, xs)
    i = jnp.argmin(vals)
    a = xs[jnp.maximum(i - 1, 0)]
    b = xs[jnp.minimum(i + 1, grid - 1)]
    return _golden(f, a, b, golden)


def _shared(n, Y, w, lights, E, p, cfg, fit_p):
    """(rho_s, s, p) on the scan subset."""
    dt = Y.dtype
    lo, hi = jnp.asarray(P_RANGE[0], dt), jnp.asarray(P_RANGE[1], dt)
    if not cfg.specular:
        if fit_p:
            p = _golden(lambda q: _profile(n, Y, w, lights, E, None, q, False)[0], lo, hi, cfg.golden)
        return jnp.zeros(3, dt), jnp.ones((), dt), p
    f = lambda ls: _profile(n, Y, w, lights, E, jnp.exp(ls), p, True)[0]  # noqa: E731
    s = jnp.exp(_search(f, LOG_S_RANGE[0], LOG_S_RANGE[1], cfg.grid, cfg.golden, dt))
    if fit_p:
        p = _golden(lambda q: _profile(n, Y, w, lights, E, s, q, True)[0], lo, hi, cfg.golden)
    _, rho_s = _profile(n, Y, w, lights, E, s, p, True)
    return rho_s, s, p


# -- per pixel ---------------------------------------------------------------------


def pixel_system(r, ju, jv, lam):
    """Each pixel's damped 2 x 2 Gauss-Newton system in its tangent-plane step
    (u, v): the gradient `(gu, gv)` and `solve2(bu, bv)`, the damped block's inverse
    applied per pixel (0 where the block is singular). `ju`, `jv`, `r`: (images,
    channels, pixels)-shaped Jacobian columns and residual; `lam` per pixel."""
    huu, huv, hvv = (jnp.sum(a * b, (0, 1)) for a, b in ((ju, ju), (ju, jv), (jv, jv)))
    gu, gv = jnp.sum(ju * r, (0, 1)), jnp.sum(jv * r, (0, 1))
    tiny = 1e-12 * (huu + hvv) + 1e-30
    duu, dvv = huu * (1 + lam) + tiny, hvv * (1 + lam) + tiny
    det = duu * dvv - huv * huv
    ok = det > 0
    det = jnp.where(ok, det, 1)

    def solve2(bu, bv):
        return jnp.where(ok, (dvv * bu - huv * bv) / det, 0), jnp.where(ok, (duu * bv - huv * bu) / det, 0)

    return gu, gv, solve2


def pixel_step(f, n, t1, t2, lam):
    """Every pixel's damped Gauss-Newton step of its normal `n` (3, P) in its tangent
    plane `t1`, `t2`: `(r, m)`, the residual `f(n)` and the stepped (not yet
    normalised) normals."""
    z = jnp.zeros((2, n.shape[1]), n.dtype)
    r, lin = jax.linearize(lambda uv: f(n + uv[0:1] * t1 + uv[1:2] * t2), z)
    gu, gv, solve2 = pixel_system(r, lin(z.at[0].set(1)), lin(z.at[1].set(1)), lam)
    du, dv = solve2(gu, gv)
    return r, n - du[None] * t1 - dv[None] * t2


def _basis(n):
    """Two unit tangents of unit normals `n` (3, P)."""
    dt = n.dtype
    a = jnp.where((jnp.abs(n[2]) < 0.9)[None], jnp.asarray([[0], [0], [1]], dt), jnp.asarray([[1], [0], [0]], dt))
    t1 = jnp.cross(n, a, axis=0)
    t1 = t1 / jnp.linalg.norm(t1, axis=0, keepdims=True)
    return t1, jnp.cross(n, t1, axis=0)


def pixel_model(n, Y, w, lights, E, rho_s, s, p, skirt=None):
    """Every pixel at once: (weighted residual (3, K, P), rho_d (3, P)) of normals `n`
    (3, P), unit or not, with rho_d eliminated in closed form (clipped at 0).
    `skirt`: None or (rho_s2 (3,), s2), a second, broad lobe of the normal stage."""
    nv = normalize(_rows(n))[0]
    if skirt is None:
        cos_p, lobe = _terms(nv, lights, s, p)
    else:
        cos_p, lobe, lobe2 = _terms(nv, lights, s, p, skirt[1])
    a = cos_p[None] * E
    yt = Y if lobe is None else Y - lobe[None] * (E * rho_s[:, None, None])
    if skirt is not None:
        yt = yt - lobe2[None] * (E * skirt[0][:, None, None])
    wa = w[None] * a
    rho_d = jnp.maximum(_safe_div(jnp.sum(wa * yt, 1), jnp.sum(wa * a, 1)), 0)
    return jnp.sqrt(w)[None] * (rho_d[:, None, :] * a - yt), rho_d


def _lm(n0, Y, w, lights, E, theta, steps, names, idx):
    """Levenberg-Marquardt on every pixel's normal in its tangent plane (two unknowns
    a pixel) jointly with the shared parameters `theta` (a dict: "p" the diffuse
    exponent, "log_s", "rho_s" (3,); `names` those that are free). The pixels are
    independent given the shared parameters, so the normal equations are P
    separate 2 x 2 blocks bordered by a few shared rows, solved through the Schur
    complement of the blocks. The shared step is solved on the scan subset `idx`
    (its pixels' blocks and the shared rows: the Schur complement is a sum over
    pixels), every pixel's step with the shared parameters at their new values.
    Each pixel keeps its step where it lowers the pixel's RSS, the shared step is
    kept when the total falls; damping per pixel and for the shared block."""
    dt = Y.dtype
    P = n0.shape[1]
    names = tuple(names)

    def flat(th):  # the free shared parameters as one vector
        return jnp.concatenate([jnp.ravel(th[k]) for k in names]) if names else jnp.zeros(0, dt)

    def unflat(th, v):
        out, off = dict(th), 0
        for k in names:
            size = int(np.size(th[k]))
            out[k] = v[off : off + size].reshape(jnp.shape(th[k]))
            off += size
        return out

    def model(n, th, Y=Y, w=w):
        return pixel_model(n, Y, w, lights, E, th.get("rho_s"), *_lobes(th))[0]

    def shared_step(n0, t1, t2, th, lam, mu):
        """The shared step from the subset's joint system (its Schur complement)."""
        v0 = flat(th)
        q = v0.shape[0]
        Ys, ws, n_s, t1s, t2s = Y[..., idx], w[:, idx], n0[:, idx], t1[:, idx], t2[:, idx]
        Ps = n_s.shape[1]

        def f(x):
            uv, dv = x
            return model(n_s + uv[0:1] * t1s + uv[1:2] * t2s, unflat(th, v0 + dv), Ys, ws)

        r, lin = jax.linearize(f, (jnp.zeros((2, Ps), dt), jnp.zeros(q, dt)))
        ju = lin((jnp.zeros((2, Ps), dt).at[0].set(1), jnp.zeros(q, dt)))
        jv = lin((jnp.zeros((2, Ps), dt).at[1].set(1), jnp.zeros(q, dt)))
        gu, gv, solve2 = pixel_system(r, ju, jv, lam[idx])
        jt = [lin((jnp.zeros((2, Ps), dt), jnp.zeros(q, dt).at[i].set(1))) for i in range(q)]
        hut = jnp.stack([jnp.sum(ju * a, (0, 1)) for a in jt])  # (q, Ps)
        hvt = jnp.stack([jnp.sum(jv * a, (0, 1)) for a in jt])
        htt = jnp.stack([jnp.stack([jnp.sum(a * b) for b in jt]) for a in jt])
        gt = jnp.stack([jnp.sum(a * r) for a in jt])
        xu, xv = solve2(hut, hvt)
        S = htt - xu @ hut.T - xv @ hvt.T
        rhs = gt - xu @ gu - xv @ gv
        S = S + mu * jnp.diag(jnp.diag(S)) + 1e-12 * jnp.trace(S) * jnp.eye(q, dtype=dt)
        dth = -jnp.linalg.solve(S, rhs)
        th_new = unflat(th, v0 + jnp.where(jnp.all(jnp.isfinite(dth)), dth, 0))
        if "rho_s" in th_new:
            th_new["rho_s"] = jnp.maximum(th_new["rho_s"], 0)
        if "rho_s2" in th_new:
            th_new["rho_s2"] = jnp.maximum(th_new["rho_s2"], 0)
        return th_new

    def step(_, st):
        n0, th, lam, mu = st
        t1, t2 = _basis(n0)
        th_new = shared_step(n0, t1, t2, th, lam, mu) if names else th
        r0 = model(n0, th)
        _, m = pixel_step(lambda n: model(n, th_new), n0, t1, t2, lam)
        r1 = model(m, th_new)
        old, new = jnp.sum(r0 * r0, (0, 1)), jnp.sum(r1 * r1, (0, 1))
        better = (new < old) & jnp.all(jnp.isfinite(r1), (0, 1))
        keep = jnp.sum(jnp.where(better, new, old)) < jnp.sum(old)
        m = m / jnp.linalg.norm(m, axis=0, keepdims=True)
        better = better & keep
        th_out = {k: jnp.where(keep, th_new[k], th[k]) for k in th}
        return (jnp.where(better[None], m, n0), th_out, jnp.where(better, lam * 0.3, lam * 10),
                jnp.where(keep, mu * 0.3, mu * 10))

    n, theta, _, _ = jax.lax.fori_loop(0, steps, step, (n0, theta, jnp.full((P,), 1e-3, dt), jnp.asarray(1e-3, dt)))
    return n, theta


def _lobes(th):
    """(s, p, skirt) of a shared-parameter dict, as `pixel_model` takes them."""
    s = None if th.get("log_s") is None else jnp.exp(th["log_s"])
    skirt = (th["rho_s2"], jnp.exp(th["log_s2"])) if "log_s2" in th else None
    return s, th.get("p"), skirt


def _model_all(n, lights, E, rho_d, rho_s, s, p, skirt=None):
    """The model (3, K, P)."""
    if skirt is None:
        cos_p, lobe = _terms(_rows(n), lights, s, p)
    else:
        cos_p, lobe, lobe2 = _terms(_rows(n), lights, s, p, skirt[1])
    m = rho_d[:, None, :] * cos_p[None] * E
    if lobe is not None:
        m = m + rho_s[:, None, None] * lobe[None] * E
    if skirt is not None:
        m = m + skirt[0][:, None, None] * lobe2[None] * E
    return m


def _rho_d(n, Y, w, lights, E, rho_s, s, p, skirt=None):
    return pixel_model(n, Y, w, lights, E, rho_s, s, p, skirt)[1]


def _weights(n, usable, d, outlier_mask):
    return usable & (d @ n > 0) & ~outlier_mask


def _outliers(n, Y, w, lights, E, rho_d, rho_s, s, p, k, idx, skirt=None, sigma=None):
    """(Observations whose RGB residual exceeds k times the robust scale of the used
    ones, that scale): 1.4826 median |r|, the median taken over the scan subset's,
    or `sigma` when given (the tiled fit's, from its first pass)."""
    m = _model_all(n, lights, E, rho_d, rho_s, s, p, skirt)
    r = jnp.sqrt(jnp.mean((m - Y) ** 2, 0))
    if sigma is None:
        used = jnp.where(w[:, idx], r[:, idx], jnp.nan)
        sigma = 1.4826 * jnp.nanmedian(used)
    return r > k * sigma, sigma


@functools.partial(jax.jit, static_argnames=("cfg",))
def _solve(Y, usable, d, E, scan_idx, *, cfg: SolveConfig):
    """Y (3, K, P), usable (K, P), d (K, 3), E (3, K, 1)."""
    dt = Y.dtype
    lights = _lights(d)
    n_start, kept, status = _start(Y, usable, d, E, cfg)
    fitted = status == 0
    usable = usable & fitted[None]
    p = jnp.ones((), dt)
    s = jnp.ones((), dt)
    rho_s = jnp.zeros(3, dt)
    spec_s = lambda s: s if cfg.specular else None  # noqa: E731
    out_mask = jnp.zeros_like(usable)
    n = n_start
    sub = lambda a: a[..., scan_idx]  # noqa: E731
    use_skirt = cfg.specular and cfg.skirt > 0
    free = (("p",) if cfg.fit_exponent else ()) + (("log_s", "rho_s") if cfg.specular else ())
    free = free + (("log_s2", "rho_s2") if use_skirt else ())

    def refine(i, n, theta, out_mask, sigmas):
        """One round: the observations used, then the joint LM, then the outliers."""
        w = _weights(n, usable, d, out_mask)
        wf = w.astype(dt)
        n, theta = _lm(n, Y, wf, lights, E, theta, cfg.lm_steps, free, scan_idx)
        n = jnp.where(fitted[None], n, jnp.asarray([[0], [0], [1]], dt))
        if cfg.outlier > 0:
            s, p_, skirt = _lobes(theta)
            rho_d = _rho_d(n, Y, wf, lights, E, theta.get("rho_s"), s, p_, skirt)
            out_mask, sigma = _outliers(n, Y, w, lights, E, rho_d, theta.get("rho_s"), s, p_, cfg.outlier, scan_idx, skirt)
            out_mask = out_mask & usable
            sigmas = sigmas.at[i].set(sigma)
        return n, theta, out_mask, sigmas

    theta = {"p": p}
    sigmas = jnp.zeros(max(cfg.iterations, 1), dt)
    if cfg.iterations:
        # A global search for the lobe first (its RSS has several minima in s).
        w0 = _weights(n, usable, d, out_mask).astype(dt)
        rho_s, s, _ = _shared(sub(n), sub(Y), sub(w0), lights, E, p, cfg, False)
        if cfg.specular:
            theta.update(log_s=jnp.log(s), rho_s=rho_s)
        if use_skirt:
            theta.update(log_s2=jnp.log(jnp.asarray(cfg.skirt, dt)), rho_s2=jnp.zeros(3, dt))
        n, theta, out_mask, sigmas = jax.lax.fori_loop(0, cfg.iterations, lambda i, st: refine(i, *st),
                                                       (n, theta, out_mask, sigmas))
    p = theta["p"]
    skirt_out = jnp.concatenate([theta["rho_s2"], jnp.exp(theta["log_s2"])[None]]) if use_skirt else jnp.zeros(4, dt)
    w = _weights(n, usable, d, jnp.zeros_like(out_mask))
    if cfg.final and cfg.iterations:
        # The lobe of the material on the refined normals starts the final round.
        rho_s, s, _ = _shared(sub(n), sub(Y), sub(w).astype(dt), lights, E, jnp.ones((), dt), cfg, False)
        # The final robust round: every pixel's normal (rho_d projected out) with
        # the shared lobe, the normal stage's exponent p kept, on EVERY unsaturated
        # lit observation (no hard outlier exclusion: the highlights' cores are the
        # observations that place a normal best where the lobe is narrow), Cauchy
        # weights 1 / (1 + (r / (robust sigma))^2) from the current residuals
        # (IRLS, sigma = 1.4826 median |r| on the scan subset).
        th = {"p": p, **({"log_s": jnp.log(s), "rho_s": rho_s} if cfg.specular else {})}
        names = ("log_s", "rho_s") if cfg.specular else ()
        if use_skirt:  # the skirt stays beside the lobe, as in the rounds above
            th.update(log_s2=theta["log_s2"], rho_s2=theta["rho_s2"])
            names = names + ("log_s2", "rho_s2")

        def final_round(_, st):
            n, th = st
            wb = _weights(n, usable, d, jnp.zeros_like(out_mask))
            wf = wb.astype(dt)
            if cfg.robust > 0:
                s_, p_, sk = _lobes(th)
                rho_d = _rho_d(n, Y, wf, lights, E, th.get("rho_s"), s_, p_, sk)
                m = _model_all(n, lights, E, rho_d, th.get("rho_s"), s_, p_, sk)
                r = jnp.sqrt(jnp.mean((m - Y) ** 2, 0))
                sigma = 1.4826 * jnp.nanmedian(jnp.where(wb[:, scan_idx], r[:, scan_idx], jnp.nan))
                wf = wf / (1 + (r / (cfg.robust * sigma)) ** 2)
            n, th = _lm(n, Y, wf, lights, E, th, cfg.final_steps, names, scan_idx)
            return jnp.where(fitted[None], n, jnp.asarray([[0], [0], [1]], dt)), th

        n, _ = jax.lax.fori_loop(0, cfg.final, final_round, (n, th))
        w = _weights(n, usable, d, jnp.zeros_like(out_mask))
    normal_stage = {"normals": n, "start": n_start, "exponent": p, "status": status, "outliers": out_mask,
                    "kept_start": kept, "skirt": skirt_out, "theta": theta, "sigmas": sigmas}
    if not cfg.material:  # the caller runs `_material_stage` (one program for it, whoever calls)
        return normal_stage
    # The Phong material with the normals fixed (p = 1): the least-squares fit to
    # every unsaturated observation the normals light (outliers included: what
    # predicts unseen lights best; the outlier rule is for the normals).
    rho_s, s, _ = _shared(sub(n), sub(Y), sub(w).astype(dt), lights, E, jnp.ones((), dt), cfg, False)
    rho_d = _rho_d(n, Y, w.astype(dt), lights, E, rho_s, spec_s(s), None)
    rho_d = jnp.where(fitted[None], rho_d, 0)
    model = _model_all(n, lights, E, rho_d, rho_s, spec_s(s), None)
    return {
        "normals": n,
        "start": n_start,
        "rho_d": rho_d,
        "rho_s": rho_s,
        "shininess": s,
        "exponent": p,
        "status": status,
        "used": w,
        "outliers": out_mask,
        "kept_start": kept,
        "skirt": skirt_out,
        "model": model,
        "theta": theta,
        "sigmas": sigmas,
    }


@functools.partial(jax.jit, static_argnames=("cfg",))
def _solve_fixed(Y, usable, d, E, theta, sigmas, rho_s, s, *, cfg: SolveConfig):
    """Stages 1, 2 and 4 of `_solve` on one tile of pixels with every shared
    parameter fixed (the tiled fit's second pass): the normal stage's `theta` and
    round scales `sigmas`, the material's lobe `rho_s`, `s`, all from the first
    pass. Given them the pixels are independent, so a tile's result does not
    depend on the other pixels. Returns the per-pixel maps and the per-photograph
    sums of the score (squared error, squared photo, count)."""
    dt = Y.dtype
    lights = _lights(d)
    n_start, kept, status = _start(Y, usable, d, E, cfg)
    fitted = status == 0
    usable = usable & fitted[None]
    out_mask = jnp.zeros_like(usable)
    n = n_start
    unit_z = jnp.asarray([[0], [0], [1]], dt)

    def refine(i, st):
        n, out_mask = st
        wf = _weights(n, usable, d, out_mask).astype(dt)
        n, _ = _lm(n, Y, wf, lights, E, theta, cfg.lm_steps, (), None)
        n = jnp.where(fitted[None], n, unit_z)
        if cfg.outlier > 0:
            s_, p_, skirt = _lobes(theta)
            rho_d = _rho_d(n, Y, wf, lights, E, theta.get("rho_s"), s_, p_, skirt)
            out_mask, _ = _outliers(n, Y, wf > 0, lights, E, rho_d, theta.get("rho_s"), s_, p_, cfg.outlier, None,
                                    skirt, sigma=sigmas[i])
            out_mask = out_mask & usable
        return n, out_mask

    if cfg.iterations:
        n, out_mask = jax.lax.fori_loop(0, cfg.iterations, refine, (n, out_mask))
    w = _weights(n, usable, d, jnp.zeros_like(out_mask))
    s_ = s if cfg.specular else None
    rho_d = jnp.where(fitted[None], _rho_d(n, Y, w.astype(dt), lights, E, rho_s, s_, None), 0)
    model = _model_all(n, lights, E, rho_d, rho_s, s_, None)
    diff = jnp.where(w[None], model - Y, 0)
    n_used = jnp.sum(w, 0)
    residual = jnp.where(fitted & (n_used > 0), jnp.sqrt(jnp.sum(diff * diff, (0, 1)) / jnp.maximum(3 * n_used, 1)),
                         jnp.nan)
    scored = usable & fitted[None]
    d_all = jnp.where(scored[None], model - Y, 0)
    t_all = jnp.where(scored[None], Y, 0)
    return {
        "normals": n, "start": n_start, "rho_d": rho_d, "status": status, "used": n_used,
        "outliers": jnp.sum(out_mask, 0), "residual": residual,
        "sq_error": jnp.sum(d_all * d_all, (0, 2)), "sq_photo": jnp.sum(t_all * t_all, (0, 2)),
        "scored": jnp.sum(scored, 1),
    }


def solve_fixed(Y, usable, d, E, shared: dict, cfg: SolveConfig, dtype=np.float32) -> dict:
    """`_solve_fixed` on `(3, K, P)` observations and `(K, P)` usable flags with the
    first pass's `shared` parameters (`theta`, `sigmas`, `rho_s`, `shininess`);
    numpy in and out (one compiled program per tile size and configuration)."""
    with numerics():
        theta = {k: jnp.asarray(np.asarray(v, dtype)) for k, v in shared["theta"].items()}
        out = _solve_fixed(jnp.asarray(np.asarray(Y, dtype)), jnp.asarray(np.asarray(usable, bool)),
                           jnp.asarray(np.asarray(d, dtype)), jnp.asarray(np.asarray(E, dtype).T[:, :, None]), theta,
                           jnp.asarray(np.asarray(shared["sigmas"], dtype)), jnp.asarray(np.asarray(shared["rho_s"], dtype)),
                           jnp.asarray(np.asarray(shared["shininess"], dtype)), cfg=cfg)
        return {k: np.asarray(v) for k, v in jax.block_until_ready(out).items()}


@functools.partial(jax.jit, static_argnames=("cfg",))
def _material_stage(n, Y, usable, d, E, scan_idx, fitted, *, cfg: SolveConfig):
    """Stage 4 alone, on given normals `n` (3, P) (after the prior of `_smooth`):
    the Phong material fitted to every unsaturated observation the normals light."""
    dt = Y.dtype
    lights = _lights(d)
    usable = usable & fitted[None]
    w = _weights(n, usable, d, jnp.zeros_like(usable))
    sub = lambda a: a[..., scan_idx]  # noqa: E731
    rho_s, s, _ = _shared(sub(n), sub(Y), sub(w).astype(dt), lights, E, jnp.ones((), dt), cfg, False)
    s_ = s if cfg.specular else None
    rho_d = jnp.where(fitted[None], _rho_d(n, Y, w.astype(dt), lights, E, rho_s, s_, None), 0)
    model = _model_all(n, lights, E, rho_d, rho_s, s_, None)
    return {"rho_d": rho_d, "rho_s": rho_s, "shininess": s, "used": w, "model": model}


def material(n, args, cfg: SolveConfig):
    """The compiled stage 4 on normals `n` (3, P) and `solve`'s `args`; returns
    (compiled function, its args)."""
    Y, usable, d, E, idx = args
    # Only what stage 4 reads, so that one program serves every configuration.
    cfg = SolveConfig(specular=cfg.specular, grid=cfg.grid, golden=cfg.golden)
    with numerics():
        n = jnp.asarray(np.asarray(n, Y.dtype))
        fitted = jnp.any(n != 0, axis=0)
        margs = (n, Y, usable, d, E, idx, fitted)
        return compile_lowered(_material_stage.lower(*margs, cfg=cfg)), margs


def scan_subset(fitted: np.ndarray, limit: int = SCAN_PIXELS) -> np.ndarray:
    """Indices of at most `limit` fitted pixels, spread evenly (the shared scan's)."""
    idx = np.flatnonzero(fitted)
    if len(idx) > limit:
        idx = idx[np.linspace(0, len(idx) - 1, limit).round().astype(int)]
    return idx.astype(np.int32)


def solve(Y, usable, d, E, cfg: SolveConfig | None = None, dtype=np.float32):
    """Run the solver on `(3, K, P)` observations and `(K, P)` usable flags; returns (compiled function, args)
    so that the caller can time compilation and the solve apart."""
    cfg = SolveConfig() if cfg is None else cfg
    with numerics():
        return _solve_in(Y, usable, d, E, cfg, dtype)


def numerics():
    """The JAX settings this module is written for (standard dtype promotion, rank
    promotion allowed), whatever the caller's: one context for tracing."""
    import contextlib

    stack = contextlib.ExitStack()
    stack.enter_context(jax.numpy_dtype_promotion("standard"))
    stack.enter_context(jax.numpy_rank_promotion("allow"))
    return stack


def _solve_in(Y, usable, d, E, cfg, dtype):
    Y = jnp.asarray(np.asarray(Y, dtype))
    usable = jnp.asarray(np.asarray(usable, bool))
    d = jnp.asarray(np.asarray(d, dtype))
    E = jnp.asarray(np.asarray(E, dtype).T[:, :, None])
    # The scan subset: pixels with three usable observations (the start decides the
    # rest inside the program; an undetermined pixel in the subset has zero weight).
    idx = jnp.asarray(scan_subset(np.asarray(jnp.sum(usable, axis=0) >= 3)))
    args = (Y, usable, d, E, idx)
    compiled = compile_lowered(_solve.lower(*args, cfg=cfg))
    return compiled, args
