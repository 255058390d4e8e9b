r"""Spatially varying specular lobes of a capture: `specular="clusters"` (K
materials, each its own `rho_s` RGB and shininess) and `specular="pixel"` (a lobe
per pixel under a smoothness prior). Both run after the normal stage and its prior
(`_solve`, `_smooth`): the normals are fixed and shaped by the object's shared lobe;
what changes is the material the capture renders and predicts with.

**Clusters** (`cluster_material`):

1. *Start*: k-means (Lloyd's iterations from two seedings, the quantiles of the
   first principal component and farthest points, the lower inertia kept) on the shared fit's
   diffuse colour, features its $(r, g)$ chromaticity, standardised: materials
   that differ in lobe usually differ in colour.
2. *EM by residual*, `EM_ROUNDS` rounds: every cluster's lobe is fitted as the
   shared lobe is (grid and golden-section search in $\log s$, $\rho_s$ in closed
   form, every pixel's $\rho_d$ projected out: the variable projection, blockwise
   -- given the cluster's two parameters, the pixels are independent), on at most
   `CLUSTER_SCAN` of its pixels; then every pixel moves to the cluster whose lobe
   gives it the lowest RSS, when that is lower than its own cluster's by more than
   `SWITCH` robust variances of one observation (so that pixels without a
   highlight, which no lobe explains better than another, stay where the colour
   put them).
3. *K* (`clusters=None`): K = 1 .. `K_MAX` fitted on the even positions of the
   photographs and scored on the odd ones (the held-out RSS, each pixel's
   $\rho_d$ from the fitting half); the smallest K whose held-out RSS is within
   `K_TOLERANCE` of the best is chosen, then fitted on every photograph.
4. *Standard errors* per cluster: $\sigma^2 = \mathrm{RSS} / (N - \text{params})$;
   $\log s$ from the profiled RSS's curvature, $\mathrm{se} = \sqrt{2\sigma^2 /
   f''}$ ($\rho_s$, $\rho_d$ projected out); $\rho_s$ per channel given $s$,
   $\sqrt{\sigma^2 / B^T(I - P_a)B}$.

**Per pixel** (`pixel_material`): a MAP estimate with Gaussian priors. The data
term is the pixel's RSS over $\sigma^2$ (the robust variance of one observation);
$\rho_s$ (RGB) is pulled towards the shared lobe's with a standard deviation of
`RHO_PRIOR` times it, $\log s$ towards the Gaussian-weighted (`NEIGHBOUR_SIGMA`
pixels) mean of its neighbours' with a standard deviation of `LOG_S_PRIOR`. For
each of `PIXEL_GRID` values of $\log s$ the pixel's $(\rho_d, \rho_s)$ per channel
is a 2 x 2 ridge solve (non-negative), which gives the pixel's curve of cost against
$\log s$; `PIXEL_ROUNDS` rounds of (neighbours' mean, each pixel's minimum of its
curve plus the prior, refined by a parabola through the grid's three points) follow.
A pixel whose curve varies by less than `FLAT` over the grid has *no highlight*:
its $\log s$ is its neighbours' (their confidence-weighted mean, the object's
median where none is near), its $\rho_s$ the shared one; they are counted and
mapped (`Capture.specular_info`).
"""

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import compile_lowered
from ._solve import (
    LOG_S_RANGE,
    SolveConfig,
    _lights,
    _rows,
    _safe_div,
    _shared,
    _terms,
    numerics,
    pixel_step,
    pixel_system,
)

__all__ = ["cluster_material", "pixel_material", "pixel_model", "K_MAX"]

#: clusters=None tries K = 1 .. K_MAX.
K_MAX = 4
#: The smallest K whose held-out RSS is within this fraction of the best is chosen.
K_TOLERANCE = 0.10
#: A cluster's lobe is searched on at most this many of its pixels.
CLUSTER_SCAN = 1024
#: Rounds of (lobes, reassignment).
EM_ROUNDS = 3
#: A pixel changes cluster when its RSS falls by more than this many robust variances.
SWITCH = 4.0
#: Lloyd iterations of the k-means start.
KMEANS_ITERATIONS = 20
#: Per pixel: log s grid, rounds, priors.
PIXEL_GRID = 24
PIXEL_ROUNDS = 4
LOG_S_PRIOR = 0.5
RHO_PRIOR = 0.5
NEIGHBOUR_SIGMA = 2.0
#: A pixel's cost curve (in robust variances) varying less than this: no highlight.
FLAT = 4.0


def pixel_model(n, lights, E, rho_d, rho_s, s):
    """The model (3, K, P) with a lobe per pixel: `rho_s` (3, P), `s` (P,)."""
    cos_d, lobe = _terms(_rows(n), lights, s, None)
    return rho_d[:, None, :] * cos_d[None] * E + rho_s[:, None, :] * lobe[None] * E


#: LM steps of the normals under each pixel's own lobe (clusters with K > 1, pixel).
NORMAL_STEPS = 6


def _residual(n, Y, w, lights, E, rho_s, s, p):
    """Weighted residual (3, K, P) of normals `n` (unit or not) with each pixel's lobe
    (`rho_s` (3, P), `s` (P,)), the diffuse fall-off `p` and rho_d projected out."""
    from .._numerics import normalize

    cos_d, lobe = _terms(normalize(_rows(n))[0], lights, s, p)
    a = cos_d[None] * E
    yt = Y - rho_s[:, None, :] * lobe[None] * E
    wa = w[None] * a
    rho_d = jnp.maximum(_safe_div(jnp.sum(wa * yt, 1), jnp.sum(wa * a, 1)), 0)
    return jnp.sqrt(w)[None] * (rho_d[:, None, :] * a - yt)


@jax.jit
def _refine_normals(n0, Y, w, d, E, rho_s, s, p, fitted):
    """NORMAL_STEPS steps of Levenberg-Marquardt on every pixel's normal in its
    tangent plane (2 unknowns a pixel, independent given the lobes), each pixel's
    own lobe fixed; a pixel keeps a step that lowers its RSS."""
    from ._solve import _basis

    lights = _lights(d)
    dt = Y.dtype
    P = n0.shape[1]
    model = lambda n: _residual(n, Y, w, lights, E, rho_s, s, p)  # noqa: E731

    def step(_, st):
        n, lam = st
        t1, t2 = _basis(n)
        r, m = pixel_step(model, n, t1, t2, lam)
        m = m / jnp.linalg.norm(m, axis=0, keepdims=True)
        r1 = model(m)
        better = (jnp.sum(r1 * r1, (0, 1)) < jnp.sum(r * r, (0, 1))) & jnp.all(jnp.isfinite(r1), (0, 1)) & fitted
        return jnp.where(better[None], m, n), jnp.where(better, lam * 0.3, lam * 10)

    n, _ = jax.lax.fori_loop(0, NORMAL_STEPS, step, (n0, jnp.full((P,), 1e-3, dt)))
    return n


@jax.jit
def _joint_clusters(n0, Y, w, d, E, rho_s, log_s, p, labels, idx, fitted):
    """Levenberg-Marquardt on every pixel's normal (tangent plane, 2 unknowns a
    pixel) jointly with the clusters' lobes (`rho_s` (C, 3), `log_s` (C,)): the
    pixels are independent given the lobes, so the normal equations are P 2 x 2
    blocks bordered by 4C rows, solved through the blocks' Schur complement (on the
    clusters' scan pixels `idx` for the lobes' step, as `_solve._lm` does for the
    shared lobe), then every pixel's step at the new lobes."""
    from ._solve import _basis

    lights = _lights(d)
    dt = Y.dtype
    P = n0.shape[1]
    C = rho_s.shape[0]
    q = 4 * C

    def model(n, v, Y=Y, w=w, lab=labels):
        rs, ls = jnp.maximum(v[: 3 * C].reshape(C, 3), 0), v[3 * C :]
        return _residual(n, Y, w, lights, E, rs[lab].T, jnp.exp(ls[lab]), p)

    def step(_, st):
        n, v, lam, mu = st
        t1, t2 = _basis(n)
        # The lobes' step on the scan pixels (the Schur complement of their blocks).
        Ys, ws, ns, t1s, t2s, labs = Y[..., idx], w[:, idx], n[:, idx], t1[:, idx], t2[:, idx], labels[idx]
        Ps = ns.shape[1]
        f = lambda x: model(ns + x[0][0:1] * t1s + x[0][1:2] * t2s, v + x[1], Ys, ws, labs)  # noqa: E731
        r, lin = jax.linearize(f, (jnp.zeros((2, Ps), dt), jnp.zeros(q, dt)))
        ju = lin((jnp.zeros((2, Ps), dt).at[0].set(1), jnp.zeros(q, dt)))
        jv = lin((jnp.zeros((2, Ps), dt).at[1].set(1), jnp.zeros(q, dt)))
        gu, gv, solve2 = pixel_system(r, ju, jv, lam[idx])
        jt = jax.vmap(lambda e: lin((jnp.zeros((2, Ps), dt), e)))(jnp.eye(q, dtype=dt))  # (q, 3, K, Ps)
        hut, hvt = jnp.sum(ju[None] * jt, (1, 2)), jnp.sum(jv[None] * jt, (1, 2))
        flat_t = jt.reshape(q, -1)
        htt, gt = flat_t @ flat_t.T, flat_t @ r.reshape(-1)
        xu, xv = solve2(hut, hvt)
        S = htt - xu @ hut.T - xv @ hvt.T
        rhs = gt - xu @ gu - xv @ gv
        S = S + mu * jnp.diag(jnp.diag(S)) + (1e-12 * jnp.trace(S) + 1e-30) * jnp.eye(q, dtype=dt)
        dv = -jnp.linalg.solve(S, rhs)
        v_new = v + jnp.where(jnp.all(jnp.isfinite(dv)), dv, 0)
        v_new = v_new.at[: 3 * C].set(jnp.maximum(v_new[: 3 * C], 0))
        v_new = v_new.at[3 * C :].set(jnp.clip(v_new[3 * C :], LOG_S_RANGE[0], LOG_S_RANGE[1]))
        # Every pixel's step at the new lobes.
        r0 = model(n, v)
        _, m = pixel_step(lambda x: model(x, v_new), n, t1, t2, lam)
        m = m / jnp.linalg.norm(m, axis=0, keepdims=True)
        r1 = model(m, v_new)
        old, new = jnp.sum(r0 * r0, (0, 1)), jnp.sum(r1 * r1, (0, 1))
        better = (new < old) & jnp.all(jnp.isfinite(r1), (0, 1)) & fitted
        keep = jnp.sum(jnp.where(better, new, old)) < jnp.sum(old)
        better = better & keep
        return (jnp.where(better[None], m, n), jnp.where(keep, v_new, v), jnp.where(better, lam * 0.3, lam * 10),
                jnp.where(keep, mu * 0.3, mu * 10))

    v0 = jnp.concatenate([rho_s.reshape(-1), log_s])
    n, v, _, _ = jax.lax.fori_loop(0, JOINT_STEPS, step, (n0, v0, jnp.full((P,), 1e-3, dt), jnp.asarray(1e-3, dt)))
    return n, jnp.maximum(v[: 3 * C].reshape(C, 3), 0), v[3 * C :]


#: Joint LM steps of the normals and the clusters' lobes.
JOINT_STEPS = 6


def joint_clusters(n, Y, used, d, E, rho_s, s, p, labels, fitted):
    """The normals (3, P) and the clusters' lobes refined jointly (numpy out)."""
    with numerics():
        dt = Y.dtype
        C = rho_s.shape[0]
        idx, valid = _scan(labels, C, C, fitted)
        sel = idx[valid].astype(np.int32)
        w = jnp.asarray(used, dt) * jnp.asarray(fitted, dt)[None]
        out = _call(_joint_clusters, jnp.asarray(n, dt), Y, w, d, E, jnp.asarray(rho_s, dt),
                    jnp.asarray(np.log(s), dt), jnp.asarray(p, dt), jnp.asarray(labels, jnp.int32),
                    jnp.asarray(sel), jnp.asarray(fitted))
        return tuple(np.asarray(x) for x in out)


def refine_normals(n, Y, used, d, E, rho_s, s, p, fitted):
    """The normals (3, P) again under each pixel's lobe: `rho_s` (3, P), `s` (P,),
    the normal stage's diffuse exponent `p` (numpy out)."""
    with numerics():
        dt = Y.dtype
        w = jnp.asarray(used, dt) * jnp.asarray(fitted, dt)[None]
        out = _call(_refine_normals, jnp.asarray(n, dt), Y, w, d, E, jnp.asarray(rho_s, dt), jnp.asarray(s, dt),
                    jnp.asarray(p, dt), jnp.asarray(fitted))
        return np.asarray(out)


def _pixel_fit(n, Y, w, lights, E, rho_s, s):
    """rho_d (3, P) in closed form given each pixel's lobe, and each pixel's RSS (P,)."""
    cos_d, lobe = _terms(_rows(n), lights, s, None)
    a = cos_d[None] * E
    yt = Y - rho_s[:, None, :] * lobe[None] * E
    wa = w[None] * a
    rho_d = jnp.maximum(_safe_div(jnp.sum(wa * yt, 1), jnp.sum(wa * a, 1)), 0)
    r = rho_d[:, None, :] * a - yt
    return rho_d, jnp.sum(w[None] * r * r, (0, 1))


def _cfg():
    return SolveConfig()


@jax.jit
def _lobes(n, Y, w, d, E, idx, valid):
    lights = _lights(d)
    one = jnp.ones((), Y.dtype)

    def fit(ix, ok):
        wi = w[:, ix] * ok[None].astype(Y.dtype)
        rho_s, s, _ = _shared(n[:, ix], Y[..., ix], wi, lights, E, one, _cfg(), False)
        return rho_s, s

    return jax.vmap(fit)(idx, valid)


@jax.jit
def _rss_all(n, Y, w, d, E, rho_s, s):
    """Every pixel's RSS under every cluster's lobe: (C, P)."""
    lights = _lights(d)
    P = n.shape[1]

    def one(rs, sc):
        return _pixel_fit(n, Y, w, lights, E, jnp.broadcast_to(rs[:, None], (3, P)), jnp.broadcast_to(sc, (P,)))[1]

    return jax.lax.map(lambda a: one(*a), (rho_s, s))


@jax.jit
def _assigned(n, Y, w, d, E, rho_s, s, labels):
    """rho_d (3, P), RSS (P,) and the model (3, K, P) with each pixel's cluster's lobe."""
    lights = _lights(d)
    rs, sp = rho_s[labels].T, s[labels]
    rho_d, rss = _pixel_fit(n, Y, w, lights, E, rs, sp)
    return rho_d, rss, pixel_model(n, lights, E, rho_d, rs, sp)


@jax.jit
def _curvature(n, Y, w, d, E, rho_s, s, labels, h):
    """Per cluster: the profiled RSS (rho_s and every rho_d in closed form) at
    log s - h, log s, log s + h, and B^T (I - P_a) B per channel (C, 3)."""
    from ._solve import _profile

    lights = _lights(d)
    one = jnp.ones((), Y.dtype)

    def per(c):
        wc = w * (labels == c)[None].astype(Y.dtype)
        f = lambda ls: _profile(n, Y, wc, lights, E, jnp.exp(ls), one, True)[0]  # noqa: E731
        ls = jnp.log(s[c])
        cos_p, lobe = _terms(_rows(n), lights, s[c], None)
        a, B = cos_p[None] * E, lobe[None] * E
        wa = wc[None] * a
        aa, ab, bb = jnp.sum(wa * a, 1), jnp.sum(wa * B, 1), jnp.sum(wc[None] * B * B, 1)
        return jnp.stack([f(ls - h), f(ls), f(ls + h)]), jnp.sum(bb - _safe_div(ab * ab, aa), 1)

    return jax.lax.map(per, jnp.arange(rho_s.shape[0]))


_COMPILED: dict = {}


def _call(fn, *args):
    """`fn(*args)` through its compiled program for these shapes (compiled once, by
    `warm` before the clock or on first use)."""
    key = (fn, tuple((tuple(a.shape), str(a.dtype)) for a in args))
    prog = _COMPILED.get(key)
    if prog is None:
        prog = _COMPILED[key] = compile_lowered(fn.lower(*args))
    return prog(*args)


def _spec(shape, dtype):
    return jax.ShapeDtypeStruct(tuple(shape), dtype)


def warm(Y, d, mode, clusters):
    """Compile the programs `mode` ("clusters" or "pixel") runs on observations of
    `Y`'s shape, before the solve's clock starts."""
    dt = Y.dtype
    _, K, P = Y.shape
    n, w, dd, E = _spec((3, P), dt), _spec((K, P), dt), _spec(d.shape, dt), _spec((3, K, 1), dt)
    Ys = _spec(Y.shape, dt)
    with numerics():
        if mode == "clusters":
            C = _padded(clusters)
            S = min(CLUSTER_SCAN, P)
            progs = [(_lobes, (n, Ys, w, dd, E, _spec((C, S), jnp.int32), _spec((C, S), bool))),
                     (_rss_all, (n, Ys, w, dd, E, _spec((C, 3), dt), _spec((C,), dt))),
                     (_assigned, (n, Ys, w, dd, E, _spec((C, 3), dt), _spec((C,), dt), _spec((P,), jnp.int32))),
                     (_curvature, (n, Ys, w, dd, E, _spec((C, 3), dt), _spec((C,), dt), _spec((P,), jnp.int32),
                                   _spec((), dt)))]
        else:
            progs = [(_curves, (n, Ys, w, dd, E, _spec((3,), dt), _spec((3,), dt), _spec((PIXEL_GRID,), dt))),
                     (_pixel_final, (n, Ys, w, dd, E, _spec((3, P), dt), _spec((P,), dt)))]
        progs.append((_refine_normals, (n, Ys, w, dd, E, _spec((3, P), dt), _spec((P,), dt), _spec((), dt),
                                        _spec((P,), bool))))
        for fn, args in progs:
            key = (fn, tuple((tuple(a.shape), str(a.dtype)) for a in args))
            if key not in _COMPILED:
                _COMPILED[key] = compile_lowered(fn.lower(*args))


def _padded(clusters):
    """The number of cluster slots the programs hold (one program for every K tried)."""
    return K_MAX if clusters is None else max(int(clusters), 1)


def _lloyd(x, centres, iterations):
    labels = np.zeros(len(x), np.int32)
    for _ in range(iterations):
        labels = np.argmin(((x[:, None, :] - centres[None]) ** 2).sum(-1), 1).astype(np.int32)
        for c in range(len(centres)):
            if np.any(labels == c):
                centres[c] = x[labels == c].mean(0)
    inertia = float(np.sum((x - centres[labels]) ** 2))
    return labels, inertia


def _kmeans(features, k, iterations=KMEANS_ITERATIONS):
    """Labels (P,) of k-means (deterministic): Lloyd's iterations from two seedings,
    the quantiles of the features' first principal component and farthest points
    from the median, the one of lower inertia kept."""
    if len(features) < k:
        return np.arange(len(features), dtype=np.int32)
    x = (features - features.mean(0)) / np.maximum(features.std(0), 1e-12)
    axis = np.linalg.svd(x - x.mean(0), full_matrices=False)[2][0]
    t = x @ axis
    qs = np.quantile(t, (np.arange(k) + 0.5) / k)
    seeds = [np.array([x[np.argmin(np.abs(t - q))] for q in qs])]
    far = [x[np.argmin(np.sum((x - np.median(x, 0)) ** 2, 1))]]
    for _ in range(1, k):
        far.append(x[np.argmax(np.min([np.sum((x - c) ** 2, 1) for c in far], 0))])
    seeds.append(np.array(far))
    runs = [_lloyd(x, c.copy(), iterations) for c in seeds]
    return min(runs, key=lambda r: r[1])[0]


def _features(rho_d):
    """(P, 2) k-means features of rho_d (3, P): its chromaticity r, g (brightness left
    out: shading's errors and a highlight leaking into rho_d move it most)."""
    rho_d = np.asarray(rho_d, np.float64)
    total = np.maximum(rho_d.sum(0), 1e-12)
    return np.stack([rho_d[0] / total, rho_d[1] / total], 1)


def _scan(labels, k, C, fitted, limit=CLUSTER_SCAN):
    """(C, S) indices and validity: at most `limit` fitted pixels of each of the `k`
    clusters, evenly spread (slots k .. C-1 empty)."""
    limit = min(limit, len(labels))
    idx = np.zeros((C, limit), np.int32)
    valid = np.zeros((C, limit), bool)
    for c in range(k):
        ids = np.flatnonzero((labels == c) & fitted)
        if len(ids) > limit:
            ids = ids[np.linspace(0, len(ids) - 1, limit).round().astype(int)]
        idx[c, : len(ids)] = ids
        valid[c, : len(ids)] = True
    return idx, valid


def _robust_var(n, Y, w, d, E, rho_s, s, labels, fitted):
    _, _, model = _call(_assigned, n, Y, w, d, E, rho_s, s, labels)
    r = np.asarray(model) - np.asarray(Y)
    used = np.asarray(w) > 0
    vals = np.abs(r[:, used]) if used.any() else np.zeros(1)
    return float((1.4826 * np.median(vals)) ** 2) + 1e-30


def _em(n, Y, w, d, E, labels, k, C, fitted):
    """EM_ROUNDS rounds of (cluster lobes, reassignment by residual) for `k` clusters
    in `C` slots; returns (labels, rho_s (C, 3), s (C,), moved per round)."""
    moved = []
    for r in range(EM_ROUNDS):
        idx, valid = _scan(labels, k, C, fitted)
        rho_s, s = (np.array(v) for v in _call(_lobes, n, Y, w, d, E, jnp.asarray(idx), jnp.asarray(valid)))
        rho_s[k:], s[k:] = 0, 1
        if r == EM_ROUNDS - 1 or k == 1:
            break
        rss = np.array(_call(_rss_all, n, Y, w, d, E, jnp.asarray(rho_s, Y.dtype), jnp.asarray(s, Y.dtype)))
        rss[k:] = np.inf
        var = _robust_var(n, Y, w, d, E, jnp.asarray(rho_s, Y.dtype), jnp.asarray(s, Y.dtype), jnp.asarray(labels), fitted)
        own = rss[labels, np.arange(len(labels))]
        best = np.argmin(rss, 0)
        move = fitted & (rss[best, np.arange(len(labels))] < own - SWITCH * var)
        labels = np.where(move, best, labels).astype(np.int32)
        moved.append(int(move.sum()))
        if not move.any():
            break
    return labels, rho_s, s, moved


def _held_out_rss(n, Y, w_fit, w_test, d, E, rho_s, s, labels):
    """RSS on the test lights, each pixel's rho_d fitted on the fitting lights."""
    rho_d, _, model = _call(_assigned, n, Y, w_fit, d, E, jnp.asarray(rho_s, Y.dtype), jnp.asarray(s, Y.dtype),
                            jnp.asarray(labels))
    r = np.asarray(model) - np.asarray(Y)
    return float(np.sum(np.asarray(w_test)[None] * r * r))


def cluster_material(n, Y, used, d, E, rho_d0, fitted, clusters, labels=None):
    """The clusters' material on fixed normals `n` (3, P) (device arrays in the
    solve's layout: Y (3, K, P), used (K, P), d (K, 3), E (3, K, 1)); `rho_d0`
    (3, P) the shared fit's (for the start), `fitted` (P,) bool, `clusters` K or
    None (chosen); `labels` (P,): a previous call's assignment to start from (K
    then is its count, not chosen again). Returns a dict of numpy arrays and the
    choice's record."""
    with numerics():
        w = jnp.asarray(used, Y.dtype) * jnp.asarray(fitted, Y.dtype)[None]
        feats = _features(np.asarray(rho_d0)[:, fitted])
        info = {}
        C = _padded(clusters)

        def labels_for(k):
            lab = np.zeros(n.shape[1], np.int32)
            lab[fitted] = _kmeans(feats, k) if k > 1 else 0
            return lab

        if labels is not None:
            k_chosen = int(labels.max(initial=0)) + 1
            labels_for = lambda k: labels  # noqa: E731
        elif clusters is None:
            K = Y.shape[1]
            even = jnp.asarray((np.arange(K) % 2 == 0)[:, None], Y.dtype)
            w_fit, w_test = w * even, w * (1 - even)
            scores = []
            for k in range(1, min(K_MAX, int(fitted.sum())) + 1):
                lab, rs, s, _ = _em(n, Y, w_fit, d, E, labels_for(k), k, C, fitted)
                scores.append(_held_out_rss(n, Y, w_fit, w_test, d, E, rs, s, lab))
            best = min(scores)
            k_chosen = next(k for k, v in enumerate(scores, 1) if v <= best * (1 + K_TOLERANCE))
            info.update(criterion="held-out RSS (fit on the even positions of the photographs, scored on the odd)",
                        tried=list(range(1, len(scores) + 1)), held_out_rss=scores, tolerance=K_TOLERANCE)
        else:
            k_chosen = int(clusters)
            info.update(criterion="given")
        labels, rho_s, s, moved = _em(n, Y, w, d, E, labels_for(k_chosen), k_chosen, C, fitted)
        rs_j, s_j, lab_j = jnp.asarray(rho_s, Y.dtype), jnp.asarray(s, Y.dtype), jnp.asarray(labels)
        rho_d, _, model = _call(_assigned, n, Y, w, d, E, rs_j, s_j, lab_j)
        # Standard errors per cluster.
        h = 0.05
        fs, bb = (np.asarray(v, np.float64) for v in _call(_curvature, n, Y, w, d, E, rs_j, s_j, lab_j,
                                                               jnp.asarray(h, Y.dtype)))
        wn = np.asarray(w)
        se_log_s, se_rho_s, sizes = [], [], []
        for c in range(k_chosen):
            inc = fitted & (labels == c)
            n_obs = 3 * float(wn[:, inc].sum())
            dof = max(n_obs - 3 * inc.sum() - 4, 1.0)
            var = max(fs[c, 1], 0.0) / dof
            curv = (fs[c, 0] - 2 * fs[c, 1] + fs[c, 2]) / h**2
            se_log_s.append(float(np.sqrt(2 * var / curv)) if curv > 0 else None)
            se_rho_s.append([float(np.sqrt(var / b)) if b > 0 else None for b in bb[c]])
            sizes.append(int(inc.sum()))
        info.update(k=k_chosen, moved=moved, pixels=sizes, standard_errors={
            "log_shininess": se_log_s, "rho_s": se_rho_s,
            "how": "sigma^2 = RSS / (N - params) per cluster; log s from the profiled RSS's curvature; rho_s given s"})
        return {"rho_d": np.asarray(rho_d), "model": np.asarray(model),
                "rho_s": np.asarray(rho_s[:k_chosen], np.float64), "shininess": np.asarray(s[:k_chosen], np.float64),
                "labels": labels}, info


# -- per pixel ------------------------------------------------------------------------


@jax.jit
def _curves(n, Y, w, d, E, rho0, mu, log_s):
    """Per pixel and grid value of log s: the cost (rss + mu |rho_s - rho0|^2) (G, P)
    and rho_s (G, 3, P) of the 2 x 2 ridge solve per channel (non-negative)."""
    lights = _lights(d)

    def at(ls):
        cos_d, lobe = _terms(_rows(n), lights, jnp.exp(ls), None)
        a, B = cos_d[None] * E, lobe[None] * E
        wa, wB = w[None] * a, w[None] * B
        aa, ab, bb = jnp.sum(wa * a, 1), jnp.sum(wa * B, 1), jnp.sum(wB * B, 1)
        ay, by, yy = jnp.sum(wa * Y, 1), jnp.sum(wB * Y, 1), jnp.sum(w[None] * Y * Y, 1)
        r0 = rho0[:, None]
        mu_ = mu[:, None]
        bbm, bym = bb + mu_, by + mu_ * r0
        det = aa * bbm - ab * ab
        rd = _safe_div(bbm * ay - ab * bym, det)
        rs = _safe_div(aa * bym - ab * ay, det)
        # Non-negative: a negative one set to 0 and the other solved alone.
        rs = jnp.where(rd < 0, _safe_div(bym, bbm), rs)
        rd = jnp.where(rd < 0, 0, rd)
        neg = rs < 0
        rs = jnp.where(neg, 0, rs)
        rd = jnp.where(neg, jnp.maximum(_safe_div(ay, aa), 0), rd)
        cost = yy - 2 * rd * ay - 2 * rs * by + rd * rd * aa + 2 * rd * rs * ab + rs * rs * bb + mu_ * (rs - r0) ** 2
        return jnp.sum(cost, 0), rs

    return jax.lax.map(at, log_s)


@jax.jit
def _pixel_final(n, Y, w, d, E, rho_s, s):
    lights = _lights(d)
    rho_d, _ = _pixel_fit(n, Y, w, lights, E, rho_s, s)
    return rho_d, pixel_model(n, lights, E, rho_d, rho_s, s)


def _neighbour_mean(values, conf, pix, shape):
    """The confidence-weighted Gaussian mean of `values` (P,) over each pixel's
    neighbours (NEIGHBOUR_SIGMA pixels), the object's weighted median where none is near."""
    from scipy.ndimage import gaussian_filter

    h, w = shape
    v = np.zeros(h * w)
    c = np.zeros(h * w)
    v[pix], c[pix] = values * conf, conf
    num = gaussian_filter(v.reshape(h, w), NEIGHBOUR_SIGMA, mode="constant").ravel()[pix]
    den = gaussian_filter(c.reshape(h, w), NEIGHBOUR_SIGMA, mode="constant").ravel()[pix]
    if conf.sum() > 0:
        order = np.argsort(values)
        cum = np.cumsum(conf[order])
        fallback = values[order][np.searchsorted(cum, cum[-1] / 2)]
    else:
        fallback = float(np.median(values))
    near = den > 1e-3
    return np.where(near, num / np.where(near, den, 1), fallback)


def pixel_material(n, Y, used, d, E, rho_s0, s0, fitted, var, pix, shape):
    """The per-pixel material on fixed normals (the solve's layout, as
    `cluster_material`), starting from the shared lobe `rho_s0` (3,), `s0`; `var`
    the robust variance of one observation. Returns a dict and the record."""
    with numerics():
        dt = Y.dtype
        w = jnp.asarray(used, dt) * jnp.asarray(fitted, dt)[None]
        rho0 = np.maximum(np.asarray(rho_s0, np.float64), 1e-6)
        mu = var / (RHO_PRIOR * rho0) ** 2
        grid = np.linspace(LOG_S_RANGE[0], LOG_S_RANGE[1], PIXEL_GRID)
        cost, rs = _call(_curves, n, Y, w, d, E, jnp.asarray(rho0, dt), jnp.asarray(mu, dt), jnp.asarray(grid, dt))
        cost = np.asarray(cost, np.float64) / var  # (G, P) in robust variances
        rs = np.asarray(rs, np.float64)  # (G, 3, P)
        P = cost.shape[1]
        flat = (cost.max(0) - cost.min(0)) < FLAT
        determined = fitted & ~flat
        conf = determined.astype(np.float64)
        x = np.full(P, float(np.log(s0)))
        step = grid[1] - grid[0]
        lam = 1.0 / LOG_S_PRIOR**2
        ar = np.arange(P)
        for _ in range(PIXEL_ROUNDS):
            xbar = _neighbour_mean(x[fitted], conf[fitted], pix[fitted], shape)
            xb = np.full(P, float(np.log(s0)))
            xb[fitted] = xbar
            total = cost + lam * (grid[:, None] - xb[None]) ** 2
            i = np.clip(np.argmin(total, 0), 1, PIXEL_GRID - 2)
            f0, f1, f2 = total[i - 1, ar], total[i, ar], total[i + 1, ar]
            den = f0 - 2 * f1 + f2
            off = np.where(den > 0, 0.5 * (f0 - f2) / np.where(den > 0, den, 1), 0.0)
            x = np.where(determined, grid[i] + np.clip(off, -1, 1) * step, xb)
        # rho_s at the chosen log s: interpolated between the grid's neighbours.
        t = np.clip((x - grid[0]) / step, 0, PIXEL_GRID - 1)
        j = np.clip(np.floor(t).astype(int), 0, PIXEL_GRID - 2)
        frac = (t - j)[None]
        rho = (1 - frac) * rs[j, :, ar].T + frac * rs[j + 1, :, ar].T
        rho = np.where(determined[None], rho, rho0[:, None])
        s = np.exp(x)
        rho_d, model = _call(_pixel_final, n, Y, w, d, E, jnp.asarray(rho, dt), jnp.asarray(s, dt))
        info = {"no_highlight": int((fitted & flat).sum()), "determined": int(determined.sum()),
                "prior": {"log_s_sd": LOG_S_PRIOR, "rho_s_sd_fraction": RHO_PRIOR, "neighbour_sigma": NEIGHBOUR_SIGMA,
                          "grid": PIXEL_GRID, "rounds": PIXEL_ROUNDS, "flat": FLAT},
                "rule": f"a pixel whose cost varies by less than {FLAT:g} robust variances over log s in "
                        f"[{LOG_S_RANGE[0]:g}, {LOG_S_RANGE[1]:.2f}] has no highlight: neighbours' log s, the shared rho_s"}
        return {"rho_d": np.asarray(rho_d), "model": np.asarray(model), "rho_s": rho, "shininess": s,
                "determined": determined}, info
