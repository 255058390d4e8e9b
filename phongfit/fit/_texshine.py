r"""Fitting textured `rho_s` and `shininess` with a textured `rho_d`: a
Levenberg-Marquardt of the joint problem, on the host.

Two solvers share the model, the start, the stopping rule, the determined rule
and the result (`SOLVER`): `"reduced"` (`_texreduced`: the `rho_d`
texels and a free `rho_a` eliminated exactly with the constant factorisation of
`_textured._Problem`, the step on `rho_s` and $u$ by preconditioned conjugate
gradients) and `"joint"`, described here (the reference: one sparse direct solve
of the whole joint system per iteration); the default, `"auto"`, takes the joint
one for a free `rho_s` texture in a small problem (`JOINT_MAX_UNKNOWNS`), the
reduced one otherwise.

`fit_textured` (`_textured.py`) comes here when the start material's `rho_s` or
`shininess` is a `Texture` (docs/textures.md, "Fitting textures"). At a fitted
pixel $p$ (one sample per pixel) and channel $c$,

$$I_{pc} = D_{pc}\, \rho_d(p)_c + \rho_{a,c} A_c + \rho_s(p)_c\, S_{pc}, \qquad
  S_{pc} = \textstyle\sum_k \pi_{pk} \sum_l L_{s,lc}\, w_{lq} \exp(s_q \log x_{lq}),$$

with $\rho_d(p)$, $\rho_s(p)$ the textures sampled at the pixel's texture
coordinates (four bilinear taps, `_texture.taps`), the sum over $k$ the scheme's
gather of its shading points $q = q_{pk}$ to the pixel (`_model.factors_at_points`:
one point for Phong, three vertices for Gouraud, the provoking vertex for flat),
$w_{lq}$ the specular weight (attenuation, visibility) and $x_{lq} = \max(-r\cdot
e, 0)$ there, and $s_q = \sum_a \omega_{qa} \exp(u_{j_{qa}})$ the shininess texture
sampled at the *point's* texture coordinates (`_texturing`: the lighting factors
are computed where the scheme computes them; the reflectances are sampled per
fragment). $u = \log s$ per texel, as the fitter fits log-shininess everywhere.

**Unknowns**: the texels of `rho_d`, of a free textured `rho_a` (sampled per
fragment like `rho_d`, times the ambient factor $A_c$; its own size and wrap) and
of a free textured `rho_s` (1 or 3 channels), the log-shininess texels, and the
free values (`rho_a`, a `rho_s` or `shininess` value: each a 1x1 "texture" whose
one tap has weight 1). Given $u$ the image is linear in all but $u$. A fixed
`rho_a` (a value or a texture) is its share of the image, `_Joint.ambient_fixed`.

**The smoothness prior** (`texture_smoothness`) on the `rho_d` and `rho_a`
textures is the reduced solver's (`_texreduced`: the linear block's normal
equations gain it, `_textured._Linear`); the joint one refuses it.

**Why a joint LM, not alternation**: `rho_s` sets a highlight's height and $u$ its
width at the same pixels, so alternating between them converges slowly; the joint
Gauss-Newton matrix $J^T J$ couples them exactly. It is sparse (a pixel couples
its 4 taps of each texture and the $4K$ shininess taps of its points: per block a
9-point stencil for Phong), assembled from COO triplets: the constant part (the
`rho_d` and `rho_a` columns) once, the `rho_s` and $u$ columns at each iteration,
entries below `DROP` times their block's largest left out of the matrix (they
only change the step, not the fixed point: the gradient $J^T r$ is exact). It is
factored by SuperLU (symmetric mode) with Marquardt's damping $\mu\,\mathrm{diag}$,
and a Tikhonov term of `TIKHONOV` times each block's median diagonal towards the
start; $u$ stays inside `S_BOUNDS` (a step is clipped there) and a step is taken
only when it lowers the RSS ($\mu$ / 3 on success, x 4 on failure). It stops when
an accepted step lowers the RSS by less than `RTOL` (relative), its largest
change is below `XTOL`, the RSS is below `RSS_FLOOR` of $\|y\|^2$, or after
`max_steps`. A first stage fits one `rho_s` and one shininess value (the start
textures' means) beside the `rho_d` texels, stopping at `STAGE1_RTOL`, and the
texels start from its values. At the end the linear unknowns are solved again
exactly at the final $u$ (one undamped Gauss-Newton step is exact for them), and
the undetermined texels of every texture go back to the start.

**Cost** of `"joint"`: one sparse factorisation of the joint system per
iteration; at 256^2 textures (327k unknowns) that is tens of minutes on a 2-core
machine. `"reduced"` factors only the rho_d stencil, once (docs/textures.md,
"Error against run time").

**Undetermined texels**: `rho_d` (and a `rho_a` texture) by `_textured`'s rule
(the diagonal and variance inflation of their normal equations, jointly over
both: `_Problem.verdicts`, `_Linear.verdicts`); with the prior they are filled, not reset. A `rho_s` or shininess texel is
undetermined when its diagonal of $J^T J$ (at the fitted values; when the two
textures have one size, conditional on the other parameter at the same texel,
$d_u - h^2 / d_s$ and $d_s - h^2 / d_u$: a highlight's height and width trade
off on its flanks) is below
`SPECULAR_DETERMINED` times the `SPECULAR_QUANTILE` quantile of that diagonal over
the texels some pixel touches: a highlight's sensitivity decays like
$x^s$ away from its peak, so a median over every touched texel would be set by
the lobes' tails. (No variance-inflation test for them.)

**Standard errors** ($\sigma^2 = \text{RSS} / (n - p)$): `rho_d` as in
`_textured`; `rho_s` and shininess texels $\sigma / \sqrt{(J^T J)_{kk}}$ (the error
were their neighbours known: a lower bound), times $s$ for the shininess (delta
method in $u$); the free values $\sigma \sqrt{[(J^T J)^{-1}]_{kk}}$; `inf` for the
undetermined.
"""

import math
import time

import numpy as np

from .. import _prepare
from .._prepare import FrameProgram
from .._shading import group_order
from .._texture import Texture, taps
from ._model import check_target, factors_at_points, used_pixels
from ._params import FitError
from ._report import FitResult, jsonable
from ._varpro import S_BOUNDS

#: A rho_s or shininess texel is determined when its diagonal of J^T J is at least this
#: fraction of the SPECULAR_QUANTILE quantile of the diagonal over the touched texels.
SPECULAR_DETERMINED = 0.02
SPECULAR_QUANTILE = 0.9
#: Entries of the varying Jacobian columns below this fraction of their block's largest
#: are left out of J^T J (not of the gradient).
DROP = 1e-8
#: Tikhonov term towards the start, relative to each block's median diagonal.
TIKHONOV = 1e-10
#: The largest step (in u = log s and in the texels) at which the iterations stop.
XTOL = 1e-9
#: The iterations stop when an accepted step lowers the RSS by less than RTOL of
#: itself (the first stage, one rho_s and one shininess value, by STAGE1_RTOL) or by
#: less than ATOL times the targets' sum of squares, or when the RSS is below
#: RSS_FLOOR times that sum (1e4 times that after a refused step). ATOL = 1e-10: the
#: step changes the images by less than 1e-5 of their RMS, below a 16-bit image's
#: quantisation step (1.5e-5 of full scale), where further steps on exact (rendered)
#: targets only polish texels well past any bar (8 views of 256^2, 256^2 rho_d and
#: shininess textures: 13 iterations, shininess 4e-6 relative RMS; 1e-12 took 19 for
#: 3e-8). The first stage only starts the second: STAGE1_RTOL = 1e-2.
RTOL = 1e-3
STAGE1_RTOL = 1e-2
ATOL = 1e-10
RSS_FLOOR = 1e-18
#: Refinement steps of the final linear solve (with its one factorisation).
REFINE = 2
#: The damping's floor, relative to each block's quantile of the diagonal.
DAMP_FLOOR = 1e-2
#: The largest step in u per iteration.
MAX_DU = 2.0
#: The solver: "reduced" (`_texreduced`: the rho_d texels eliminated with one constant
#: factorisation, conjugate gradients on the rest), "joint" (the reference: one
#: sparse factorisation of the whole joint J^T J per iteration) or "auto" (the
#: default): "joint" for a free rho_s texture with at most JOINT_MAX_UNKNOWNS
#: unknowns in all, where the reduced solver's conjugate gradients need 25 to 100
#: iterations a step for want of a preconditioner of the rho_s texels (4 views of
#: 64², 32² textures: 2.7 s joint, 19.6 s reduced), else "reduced" (a shininess
#: texture beside a rho_s value: reduced 0.85 s against 1.35 s at that size, 5.5 s
#: against 24.7 s at 8 x 128², 64²).
SOLVER = "auto"
JOINT_MAX_UNKNOWNS = 25_000


def _solver(prob, start, smoothness=None):
    """The solver `SOLVER` names ("auto": see `SOLVER`); the smoothness prior is the
    reduced solver's only."""
    if smoothness is not None:
        if SOLVER == "joint":
            raise FitError("texture_smoothness: beside rho_s / shininess textures the prior is taken by the reduced solver only")
        return "reduced"
    if SOLVER != "auto":
        return SOLVER
    return "joint" if isinstance(start["rho_s"], Texture) and prob.n <= JOINT_MAX_UNKNOWNS else "reduced"


def _factors(frame):
    """`factors_at_points` and the taps of the textured parameters: rho_d and rho_s
    at the fragments' texture coordinates, shininess at the points'."""
    import jax.numpy as jnp

    out = list(factors_at_points(frame))
    at = frame.points()
    m = frame.material
    u, v = at.recipe.fragment_uv(at.raster, at.points)
    for name in ("rho_d", "rho_s", "rho_a"):
        tex = getattr(m, name)
        if isinstance(tex, Texture):
            tp = taps(tex.texels.shape[:2], u, v, tex.wrap)
            out += [jnp.stack(tp.index), jnp.stack(tp.weight)]
    if isinstance(m.shininess, Texture):
        pts = at.points
        pu, pv = (jnp.broadcast_to(a, pts.shape).reshape(-1) for a in pts.uv)
        tp = taps(m.shininess.texels.shape[:2], pu, pv, m.shininess.wrap)
        out += [jnp.stack(tp.index), jnp.stack(tp.weight)]
    return tuple(out)


_program = FrameProgram(_factors)


def _one_tap(n):
    w = np.zeros((n, 4))
    w[:, 0] = 1.0
    return np.zeros((n, 4), np.int64), w


class View:
    """One scene's fitted pixels (host, float64): the diffuse and ambient factors, the
    specular factors at the points the pixels gather, and the taps of each texture.
    `D, A, y, taps, weights, n` are what `_textured._Problem` reads (rho_d's taps)."""

    def __init__(self, scene, target, mask, dtype, saturation, what):
        tgt = check_target(scene, target, what)
        out, self.compile_seconds = _prepare.run_on_scene(_program, scene, dtype)
        cosd, sw, logx, idx, wts, cov = out[:6]
        rest = out[6:]
        back = np.argsort(np.asarray(group_order(scene.lights)))
        cosd, sw, logx = cosd[back], sw[back], logx[back]
        H, W = scene.camera.height, scene.camera.width
        K = idx.shape[-1]
        cov_p = cov[::-1].reshape(H, W).astype(np.float64)
        self.used, self.counts = used_pixels(tgt, cov_p, mask, saturation, H, W)
        sel = np.flatnonzero(self.used.ravel())
        q = idx[::-1].reshape(H * W, K)[sel]
        pw = wts[::-1].reshape(H * W, K)[sel].astype(np.float64)
        L_a, L_d, L_s = (np.reshape([np.asarray(getattr(li, k), np.float64) for li in scene.lights], (-1, 3))
                         for k in ("L_a", "L_d", "L_s"))
        self.D = np.einsum("lnk,nk->ln", cosd[:, q].astype(np.float64), pw).T @ L_d  # (n, 3)
        self.A = np.broadcast_to(L_a.sum(0), self.D.shape).copy() if "ambient" in scene.components else np.zeros_like(self.D)
        self.specular = "specular" in scene.components
        pts, inv = np.unique(q, return_inverse=True)
        self.q, self.pw = inv.reshape(q.shape), pw  # (n, K): into this view's points
        self.sw = sw[:, pts].astype(np.float64)  # (L, Q)
        self.logx = logx[:, pts].astype(np.float64)
        self.L_s = L_s
        self.Q = len(pts)
        frag = lambda a: np.stack([x[::-1].ravel()[sel] for x in a], 1)  # noqa: E731 -- raster order -> top first
        m = scene.material
        self.taps, self.weights = frag(rest[0]).astype(np.int64), frag(rest[1]).astype(np.float64)
        rest = rest[2:]
        if isinstance(m.rho_s, Texture):
            self.s_taps, self.s_weights = frag(rest[0]).astype(np.int64), frag(rest[1]).astype(np.float64)
            rest = rest[2:]
        else:
            self.s_taps, self.s_weights = _one_tap(len(sel))
        if isinstance(m.rho_a, Texture):  # (the names `_textured`'s blocks read)
            self.taps_a, self.weights_a = frag(rest[0]).astype(np.int64), frag(rest[1]).astype(np.float64)
            rest = rest[2:]
        if isinstance(m.shininess, Texture):
            self.u_taps = np.stack([x[pts] for x in rest[0]], 1).astype(np.int64)  # (Q, 4)
            self.u_weights = np.stack([x[pts] for x in rest[1]], 1).astype(np.float64)
        else:
            self.u_taps, self.u_weights = _one_tap(self.Q)
        rows = tgt.reshape(H * W, tgt.shape[2])[sel, :3].astype(np.float64)
        self.y = rows - np.asarray(scene.background, np.float64) * (1 - cov_p.ravel()[sel])[:, None]
        self.n = len(sel)

    def lobes(self, s_q):
        """At the points, shininess s_q (Q,): `E` (Q, 3), the specular factor, and
        `G` (Q, 3), its derivative in log s times 1 / s (sum_l L_s w log x x^s)."""
        if not self.specular:
            z = np.zeros((self.Q, 3))
            return z, z
        with np.errstate(under="ignore"):
            xs = self.sw * np.exp(s_q[None, :] * self.logx)  # (L, Q); log x <= 0, s > 0: no overflow
        return xs.T @ self.L_s, (xs * self.logx).T @ self.L_s


class _Block:
    """A group of linear unknowns: `K` texels of `C` channels, sampled at the pixels
    with `taps`, `weights` (N, 4), times a factor (N, 3)."""

    def __init__(self, name, start, taps_, weights):
        self.name = name
        t = np.asarray(start, np.float64)
        self.shape = t.shape
        self.C = 1 if t.ndim < 3 and t.size == 1 else (t.shape[-1] if t.ndim == 3 else t.size)
        self.t0 = t.reshape(-1, self.C).copy()
        self.K = len(self.t0)
        self.taps, self.weights = taps_, weights

    def sample(self, t):
        """(N, C): the block at the pixels."""
        return np.einsum("na,nac->nc", self.weights, t[self.taps])

    def entries(self, factor, off):
        """The Jacobian's COO triplets (row, col, value) of the block: row 3p + c."""
        n = len(self.taps)
        p = np.arange(n)
        rows, cols, vals = [], [], []
        for c in range(3):
            cc = c if self.C == 3 else 0
            for a in range(4):
                rows.append(3 * p + c)
                cols.append(off + self.taps[:, a] * self.C + cc)
                vals.append(factor[:, c] * self.weights[:, a])
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)


class _Joint:
    """The stacked views and the joint nonlinear least squares (module docstring)."""

    def __init__(self, views, start, free):
        cat = lambda f: np.concatenate([f(v) for v in views])  # noqa: E731
        self.views = views
        self.D, self.A, self.y = cat(lambda v: v.D), cat(lambda v: v.A), cat(lambda v: v.y)
        self.N = len(self.y)
        ones = _one_tap(self.N)
        self.free = free
        self.start = start
        blocks = {"rho_d": _Block("rho_d", start["rho_d"].texels, cat(lambda v: v.taps), cat(lambda v: v.weights))}
        s_tex = isinstance(start["rho_s"], Texture)
        rs = start["rho_s"].texels if s_tex else start["rho_s"]
        rs_block = _Block("rho_s", rs, *((cat(lambda v: v.s_taps), cat(lambda v: v.s_weights)) if s_tex else ones))
        a0 = start["rho_a"]
        if isinstance(a0, Texture):
            amb = _Block("rho_a", a0.texels, cat(lambda v: v.taps_a), cat(lambda v: v.weights_a))
        else:
            amb = _Block("rho_a", a0, *ones)
        if "rho_a" in free:
            blocks["rho_a"] = amb
        # A fixed rho_a (a value or a texture): its share of the image, (N, 3).
        self.ambient_fixed = 0.0 if "rho_a" in free else self.A * amb.sample(amb.t0)
        self.rho_s = rs_block
        if "rho_s" in free:
            blocks["rho_s"] = rs_block
        self.blocks = blocks
        # the points of every view, stacked; each pixel's points offset into them
        offs = np.cumsum([0] + [v.Q for v in views])
        self.q = np.concatenate([v.q + o for v, o in zip(views, offs[:-1])])
        self.pw = cat(lambda v: v.pw)
        sh = start["shininess"]
        if isinstance(sh, Texture):
            self.u_taps = np.concatenate([v.u_taps for v in views])
            self.u_weights = np.concatenate([v.u_weights for v in views])
        else:
            self.u_taps, self.u_weights = _one_tap(int(offs[-1]))
        self.qoffs = offs
        s0 = np.asarray(sh.texels if isinstance(sh, Texture) else sh, np.float64).reshape(-1)
        self.u_shape = np.shape(sh.texels) if isinstance(sh, Texture) else ()
        self.u0 = np.log(s0)
        self.u_free = "shininess" in free
        self.lo, self.hi = math.log(S_BOUNDS[0]), math.log(S_BOUNDS[1])
        # the unknowns' layout: the linear blocks, then u
        self.offs, n = {}, 0
        for name, b in blocks.items():
            self.offs[name] = n
            n += b.K * b.C
        self.n_lin = n
        self.n_u = len(self.u0) if self.u_free else 0
        self.n = n + self.n_u

    # -- the model --------------------------------------------------------------
    def lobes(self, u):
        s = np.einsum("qa,qa->q", self.u_weights, np.exp(u)[self.u_taps])
        E, G = zip(*(v.lobes(s[a:b]) for v, a, b in zip(self.views, self.qoffs[:-1], self.qoffs[1:])))
        return np.concatenate(E), np.concatenate(G)

    def specular(self, E):
        return np.einsum("nk,nkc->nc", self.pw, E[self.q])

    def predict(self, state):
        E, _ = self.lobes(state["u"])
        S = self.specular(E)
        pred = self.D * self.blocks["rho_d"].sample(state["rho_d"])
        pred = pred + S * self.rho_s.sample(state["rho_s"])
        if "rho_a" in self.blocks:
            pred = pred + self.A * self.blocks["rho_a"].sample(state["rho_a"])
        else:
            pred = pred + self.ambient_fixed
        return pred

    def rss(self, state):
        r = self.predict(state) - self.y
        return float(np.sum(r * r)), r

    def jacobian(self, state, which=None):
        """COO triplets of J at `state` (rows 3p + c): the linear blocks `which` (all by
        default) and, when u is free, u's columns."""
        if state is not None:
            E, G = self.lobes(state["u"])
            S = self.specular(E)
        rows, cols, vals = [], [], []
        for name, b in self.blocks.items():
            if which is not None and name not in which:
                continue
            r_, c_, v_ = b.entries(self.D if name == "rho_d" else (self.A if name == "rho_a" else S), self.offs[name])
            rows.append(r_), cols.append(c_), vals.append(v_)
        if self.u_free and (which is None or "u" in which):
            R = self.rho_s.sample(state["rho_s"])  # (N, C_s)
            R = np.broadcast_to(R, (self.N, 3))
            es = np.exp(state["u"])
            p = np.arange(self.N)
            for k in range(self.q.shape[1]):
                qk = self.q[:, k]
                for a in range(4):
                    j = self.u_taps[qk, a]
                    base = self.pw[:, k] * self.u_weights[qk, a] * es[j]
                    for c in range(3):
                        rows.append(3 * p + c)
                        cols.append(self.n_lin + j)
                        vals.append(R[:, c] * G[qk, c] * base)
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)

    def _constant(self):
        """J's constant columns (rho_d, rho_a: their factors do not depend on u) as CSR,
        and their J^T J, built once."""
        import scipy.sparse as sp

        if getattr(self, "_const", None) is None:
            names = [n for n in self.blocks if n != "rho_s"]
            rows, cols, vals = self.jacobian(None, names)
            Jc = sp.csr_matrix((vals, (rows, cols)), shape=(3 * self.N, self.n))
            touched = np.bincount(cols, weights=vals * vals, minlength=self.n) > 0
            self._const = (Jc, (Jc.T @ Jc).tocsc(), touched)
        return self._const

    def gram(self, state, which=None):
        """(J^T J as CSC, gradient J^T r, r, rss); `which`: None for every unknown, or
        the linear ones (u held). The gradient is exact; J^T J leaves out the varying
        columns' entries below DROP times their block's largest, and its varying part
        is formed on the rows those columns reach."""
        import scipy.sparse as sp

        rss, r = self.rss(state)
        Jc, Hcc, touched_c = self._constant()
        varying = [n for n in ("rho_s",) if n in self.blocks] + (["u"] if self.u_free and (which is None or "u" in which) else [])
        rf = r.ravel()
        g = Jc.T @ rf
        touched = touched_c.copy()
        H = Hcc
        if varying:
            rows, cols, vals = self.jacobian(state, varying)
            g = g + np.bincount(cols, weights=vals * rf[rows], minlength=self.n)
            touched |= np.bincount(cols, weights=vals * vals, minlength=self.n) > 0
            big = np.zeros(len(vals), bool)
            for lo, hi in self.spans(varying):
                inb = (cols >= lo) & (cols < hi)
                top = np.max(np.abs(vals[inb]), initial=0.0)
                big |= inb & (np.abs(vals) > DROP * max(top, np.finfo(np.float64).tiny))
            Jv = sp.csr_matrix((vals[big], (rows[big], cols[big])), shape=(3 * self.N, self.n))
            R = np.unique(rows[big])
            X = Jc[R].T @ Jv[R]
            H = (Hcc + X + X.T + Jv.T @ Jv).tocsc()
        self.touched = touched
        return H, g, r, rss

    def spans(self, names):
        """The unknowns' index ranges of `names` (blocks, or "u")."""
        out = []
        for n in names:
            if n == "u":
                out.append((self.n_lin, self.n))
            else:
                out.append((self.offs[n], self.offs[n] + self.blocks[n].K * self.blocks[n].C))
        return out

    # -- the state as one vector -------------------------------------------------
    def pack(self, state):
        parts = [state[name].ravel() for name in self.blocks]
        if self.u_free:
            parts.append(state["u"])
        return np.concatenate(parts)

    def unpack(self, x, state):
        out = dict(state)
        for name, b in self.blocks.items():
            o = self.offs[name]
            out[name] = x[o : o + b.K * b.C].reshape(b.K, b.C)
        if self.u_free:
            out["u"] = np.clip(x[self.n_lin :], self.lo, self.hi)
        return out


def _lm(prob, state, max_steps, ts, history, rtol=None, atol=None):
    """Levenberg-Marquardt from `state` (module docstring): `(state, converged, reason,
    iterations)`; `rtol`, `atol` default to `RTOL`, `ATOL` (read at the call)."""
    rtol = RTOL if rtol is None else rtol
    atol = ATOL if atol is None else atol
    yy = float(np.sum(prob.y**2))
    linear_only = not prob.u_free
    mu = 0.0 if linear_only else 1e-3
    converged, reason = False, f"the maximum number of steps was reached (max_steps={max_steps})"
    iterations = 0
    rss = prob.rss(state)[0]
    H, g, _, _ = prob.gram(state)
    diag = H.diagonal()
    active = prob.touched  # (an unknown whose entries are all dropped is damped by the floor)
    lam = _block_lam(prob, diag)
    floor = _block_floor(prob, diag)
    x0 = prob.pack(_start_state(prob))
    while iterations < max_steps:
        iterations += 1
        x = prob.pack(state)
        try:
            step, _, _ = _solve_step(H, g + lam * (x - x0), active, mu, lam, floor)
        except RuntimeError:  # a singular damped matrix: more damping
            mu = max(mu * 4, 1e-6)
            continue
        if prob.u_free:
            step[prob.n_lin :] = np.clip(step[prob.n_lin :], -MAX_DU, MAX_DU)
        cand = prob.unpack(x + step, state)
        rss_new = prob.rss(cand)[0]
        history.append({"t": time.perf_counter() - ts, "rmse": math.sqrt(max(min(rss, rss_new), 0) / (3 * prob.N))})
        if np.isfinite(rss_new) and rss_new <= rss:
            moved = float(np.max(np.abs(prob.pack(cand) - x), initial=0.0))
            small = rss - rss_new <= max(rtol * rss, atol * yy)
            state, rss = cand, rss_new
            mu = mu / 3
            if linear_only or moved < XTOL or small or rss <= RSS_FLOOR * yy:
                converged, reason = True, "the solver met its tolerances"
                break
            H, g, _, _ = prob.gram(state)
        else:
            mu = max(mu * 4, 1e-6)
            if mu > 1e12 or rss <= 1e4 * RSS_FLOOR * yy:
                converged, reason = True, "the solver met its tolerances (no step lowers the RSS)"
                break
    return state, converged, reason, iterations


def _block_floor(prob, diag):
    """The damping's floor: DAMP_FLOOR times each block's SPECULAR_QUANTILE quantile
    of the touched diagonal (a weakly seen texel is damped as a well seen one)."""
    out = np.zeros(prob.n)
    spans = [(prob.offs[n], prob.offs[n] + b.K * b.C) for n, b in prob.blocks.items()]
    if prob.u_free:
        spans.append((prob.n_lin, prob.n))
    for a, b in spans:
        d = diag[a:b]
        touched = d > 0
        out[a:b] = DAMP_FLOOR * (np.quantile(d[touched], SPECULAR_QUANTILE) if touched.any() else 0.0)
    return out


def _solve_step(H, g, active, mu, lam, floor=None):
    """The damped Gauss-Newton step over the active unknowns:
    -(H + mu max(diag H, floor) + lam)^-1 g."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    idx = np.flatnonzero(active)
    Ha = H[idx][:, idx]
    d = Ha.diagonal() if floor is None else np.maximum(Ha.diagonal(), floor[idx])
    M = (Ha + sp.diags(mu * d + lam[idx])).tocsc()
    lu = splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    step = np.zeros(len(g))
    step[idx] = -lu.solve(g[idx])
    return step, lu, idx


def _block_lam(prob, diag):
    """TIKHONOV times each block's median diagonal over its touched unknowns."""
    lam = np.zeros(prob.n)
    spans = [(prob.offs[n], prob.offs[n] + b.K * b.C) for n, b in prob.blocks.items()]
    if prob.u_free:
        spans.append((prob.n_lin, prob.n))
    for a, b in spans:
        d = diag[a:b]
        touched = d > 0
        lam[a:b] = TIKHONOV * (np.median(d[touched]) if touched.any() else 0.0)
    return lam


def _specular_determined(d):
    """SPECULAR_DETERMINED times the SPECULAR_QUANTILE quantile of the touched
    texels' diagonal, as a mask (module docstring)."""
    touched = d > 0
    if not touched.any():
        return np.zeros(len(d), bool)
    ref = np.quantile(d[touched], SPECULAR_QUANTILE)
    return touched & (d >= SPECULAR_DETERMINED * ref)


def check(scenes, names):
    """What this path refuses beyond `_textured._check` (one line each)."""
    m0 = scenes[0].material
    for name in ("rho_s", "shininess"):
        p0 = getattr(m0, name)
        for i, s in enumerate(scenes):
            p = getattr(s.material, name)
            if isinstance(p, Texture) != isinstance(p0, Texture) or (
                    isinstance(p0, Texture) and (p.shape != p0.shape or p.wrap != p0.wrap)):
                raise FitError(f"material.{name}: scene {i}'s {name} is not scene 0's kind of texture: a joint fit shares one texture")
        if isinstance(p0, Texture):
            if not all("specular" in s.components for s in scenes):
                raise FitError(f"material.{name}: a texture is fitted through the specular term: every scene needs the specular component")
            if name == "shininess" and p0.channels != 1:
                raise FitError(f"material.shininess: a texture of the exponent s has 1 channel, this one has {p0.channels}")
            if name == "rho_s" and p0.channels not in (1, 3):
                raise FitError(f"material.rho_s: a {p0.channels}-channel texture is not fitted (give 1, grey, or 3, RGB)")


def fit_specular_textures(scenes, targets, masks, names, *, dt, max_steps, saturation, diffuse_problem, rtol=None,
                          atol=None, history=None, smoothness=None):
    """`fit` of scenes whose rho_d and rho_s and/or shininess are textures.
    `diffuse_problem`: `_textured.linear_problem` (the normal equations of rho_d, and
    of a free rho_a texture), passed in by the caller so that the two modules do not
    import each other. `rtol`, `atol`: the stopping rule's (`RTOL`, `ATOL` where
    None). `history`: the list the iterations are appended to (`_textured.History`,
    which reports them). `smoothness`: the prior on the rho_d and rho_a textures
    (`_textured`, "The smoothness prior"), or None."""
    check(scenes, names)
    m0 = scenes[0].material
    start = {"rho_a": m0.rho_a, "rho_d": m0.rho_d, "rho_s": m0.rho_s, "shininess": m0.shininess}
    t0 = time.perf_counter()
    whats = ["target"] if len(scenes) == 1 else [f"target[{i}]" for i in range(len(scenes))]
    views = [View(sc, tg, mk, dt, saturation, w) for sc, tg, mk, w in zip(scenes, targets, masks, whats)]
    for w, v in zip(whats, views):
        if v.n == 0:
            raise FitError(f"{w}: no pixel is left to fit ({v.counts})")
    compile_seconds = sum(v.compile_seconds for v in views)
    raster_seconds = time.perf_counter() - t0 - compile_seconds
    ts = time.perf_counter()
    free = [n for n in names if n != "rho_d"]
    # rho_d's (and a rho_a texture's) determined texels and standard errors: their
    # normal equations
    diffuse = diffuse_problem(views, start, names, smoothness)
    verdicts = diffuse.verdicts()
    prob = _Joint(views, start, set(names))
    prob.verdicts, prob.smoothness = verdicts, smoothness
    history = [] if history is None else history
    solve = _solve_reduced if _solver(prob, start, smoothness) == "reduced" else _solve_joint
    tols = (RTOL if rtol is None else float(rtol), ATOL if atol is None else float(atol))
    state, converged, reason, iterations, und, diag_i, inv_scalars = solve(
        prob, views, start, names, diffuse, max_steps, ts, history, tols)
    rss, res = prob.rss(state)
    if not np.isfinite(rss):
        converged, reason = False, "a value is not finite"
    fit_seconds = time.perf_counter() - ts
    # Statistics (module docstring).
    n_values = 3 * prob.N
    p = sum(prob.blocks[k].C * int(det.sum()) for k, (det, _) in verdicts.items())
    p += sum(int((~m).sum()) * (prob.blocks["rho_s"].C if k == "rho_s" else 1) for k, m in und.items())
    scalars = [n for n in free if not isinstance(start[n], Texture)]
    p += sum(prob.blocks[n].C if n in prob.blocks else 1 for n in scalars)
    sigma2 = rss / max(n_values - p, 1)
    se = {}
    for name, (det, unit) in verdicts.items():
        e = np.sqrt(sigma2 * unit)
        e[~det] = np.inf
        se[name] = e.reshape(start[name].shape)
    with np.errstate(divide="ignore"):
        if "rho_s" in und:
            b = prob.blocks["rho_s"]
            e = np.sqrt(sigma2 / diag_i["rho_s"]).reshape(b.K, b.C)
            e[und["rho_s"]] = np.inf
            se["rho_s"] = e.reshape(start["rho_s"].shape)
        if "shininess" in und:
            e = np.exp(state["u"]) * np.sqrt(sigma2 / diag_i["shininess"])
            e[und["shininess"]] = np.inf
            se["shininess"] = e.reshape(prob.u_shape)
    for name in scalars:
        vals = [math.sqrt(sigma2) * v for v in inv_scalars.get(name, [math.inf])]
        vals = [vals[0] * (math.exp(state["u"][0]) if name == "shininess" else 1.0)] if len(vals) == 1 else vals
        se[name] = vals[0] if len(vals) == 1 else vals
    # The material.
    material = {}
    warnings = []
    textures = {}
    clipped = {}
    for name in ("rho_a", "rho_d", "rho_s"):
        if name in prob.blocks or name == "rho_s":
            t = state[name]
            neg = np.zeros(t.shape[0], bool) if name not in prob.blocks else np.any(t < 0, 1)
            if name in verdicts:
                neg &= verdicts[name][0] if smoothness is None else True
            elif name in und:
                neg &= ~und[name]
            clipped[name] = int(np.count_nonzero(neg))
            t = np.maximum(t, 0)
            if isinstance(start[name], Texture):
                material[name] = t.reshape(start[name].shape)
            else:
                v = t.reshape(-1)
                material[name] = float(v[0]) if np.ndim(start[name]) == 0 else v.tolist()
        elif isinstance(start[name], Texture):  # (a fixed texture: the scene's, as given)
            material[name] = np.asarray(start[name].texels, np.float64)
        else:
            material[name] = jsonable(np.asarray(start[name], np.float64))
    s_fit = np.exp(state["u"]) if prob.u_free else np.asarray(
        start["shininess"].texels if isinstance(start["shininess"], Texture) else start["shininess"], np.float64).reshape(-1)
    if "shininess" in und:  # the start's texels exactly (not exp(log s))
        s_fit[und["shininess"]] = np.asarray(start["shininess"].texels, np.float64).reshape(-1)[und["shininess"]]
    material["shininess"] = s_fit.reshape(prob.u_shape) if isinstance(start["shininess"], Texture) else float(s_fit[0])
    for name, (det, _) in verdicts.items():
        und[name] = ~det
    for name in ("rho_a", "rho_d", "rho_s", "shininess"):
        if not isinstance(start[name], Texture) or name not in names:
            continue  # (a fixed texture is the scene's, not fitted: nothing to report)
        tex = start[name]
        m = und[name].reshape(tex.shape[:2])
        linear = name in verdicts
        textures[name] = {"shape": list(tex.shape), "wrap": tex.wrap, "determined": int((~m).sum()),
                          "undetermined": int(m.sum()), "undetermined_map": m,
                          "threshold": 0.05 if linear else SPECULAR_DETERMINED, "tikhonov": TIKHONOV,
                          "clipped": clipped.get(name, 0)}
        filled = linear and smoothness is not None
        if filled:
            textures[name].update(smoothness=smoothness, filled=int(m.sum()))
        if m.any():
            what = "filled from their neighbours by the smoothness prior" if filled else "kept at their start values"
            warnings.append(f"{name}: {int(m.sum())} of {m.size} texels are not determined by the views "
                            f"({what}; result.textures['{name}']['undetermined_map'])")
        if clipped.get(name):
            warnings.append(f"{name}: {clipped[name]} fitted texels came out below 0 and are clipped to 0")
    sizes = [v.n for v in views]
    offs = np.cumsum([0] + sizes)
    pred = res + prob.y

    def model_fn(i):
        def image():
            v = views[i]
            out = np.full(v.used.shape + (3,), np.nan)
            out[v.used] = pred[offs[i] : offs[i + 1]]
            return out

        return image

    start_material = {k: (v.texels if isinstance(v, Texture) else jsonable(np.asarray(v, np.float64))) for k, v in start.items()}
    return FitResult(
        material=material, converged=bool(converged), reason=reason, iterations=iterations, fit_seconds=fit_seconds,
        compile_seconds=compile_seconds, raster_seconds=raster_seconds, rmse=math.sqrt(rss / n_values),
        history=history, history_timing="measured", standard_errors=se, warnings=warnings,
        pixels=[v.counts for v in views], solver="varpro", free=list(names), dtype=str(np.dtype(dt)),
        start=start_material, textures=textures, _model=[model_fn(i) for i in range(len(views))], _scene=scenes[0],
        _scenes=list(scenes),
    )


def _stage1(views, start, names):
    """The first stage's start: one rho_s and one shininess value (the free textures'
    means; a fixed texture stays), or None when there is no first stage."""
    free_textures = [n for n in ("rho_s", "shininess") if n in names and isinstance(start[n], Texture)]
    if "shininess" not in names or not free_textures:
        return None
    start1 = dict(start)
    for name in free_textures:
        if isinstance(start[name], Texture):
            t = np.asarray(start[name].texels, np.float64).reshape(-1, start[name].channels)
            start1[name] = float(np.exp(np.mean(np.log(t)))) if name == "shininess" else (
                float(t.mean()) if t.shape[1] == 1 else t.mean(0).tolist())
    return _Joint(views, start1, set(names))


def _from_stage1(prob, state1):
    state = {k: v.copy() for k, v in _start_state(prob).items()}
    state["rho_d"] = state1["rho_d"]
    if "rho_a" in state1:
        state["rho_a"] = state1["rho_a"]
    if "rho_s" in prob.blocks:  # (a fixed rho_s texture keeps its texels)
        state["rho_s"] = np.broadcast_to(state1["rho_s"].reshape(1, -1), state["rho_s"].shape).copy()
    state["u"] = np.full(state["u"].shape, state1["u"][0])
    return state


def _undetermined(prob, start, d_s, d_u, h):
    """The rho_s and shininess texels the views do not determine (module docstring),
    from the diagonals d_s (K, C), d_u (K,) of J^T J and, when the textures have one
    size, their cross terms h (K, C)."""
    und = {}
    if not (isinstance(start["rho_s"], Texture) and "rho_s" in prob.blocks):
        d_s = None
    if not (prob.u_free and isinstance(start["shininess"], Texture)):
        d_u = None
    if d_s is not None and d_u is not None and len(d_s) == len(d_u):
        # Each texel's own rho_s and u trade off (a highlight's height and width):
        # judge each by its diagonal conditional on the other at the same texel.
        with np.errstate(divide="ignore", invalid="ignore"):
            d_u_s = d_u - np.sum(np.where(d_s > 0, h**2 / d_s, 0), 1)
            d_s_u = d_s - np.where(d_u[:, None] > 0, h**2 / d_u[:, None], 0)
        d_s, d_u = np.maximum(d_s_u, 0), np.maximum(d_u_s, 0)
    if d_s is not None:
        und["rho_s"] = ~_specular_determined(d_s.min(1))
    if d_u is not None:
        und["shininess"] = ~_specular_determined(d_u)
    return und


def _reset(prob, diffuse, state, und):
    state = dict(state)
    if prob.smoothness is None:  # (with the prior the undetermined rho_d, rho_a texels are filled)
        for name, (det, _) in prob.verdicts.items():
            state[name] = state[name].copy()
            state[name][~det] = prob.blocks[name].t0[~det]
    if "rho_s" in und:
        state["rho_s"] = state["rho_s"].copy()
        state["rho_s"][und["rho_s"]] = prob.rho_s.t0[und["rho_s"]]
    if "shininess" in und:
        state["u"] = np.where(und["shininess"], prob.u0, state["u"])
    return state


def _solve_reduced(prob, views, start, names, diffuse, max_steps, ts, history, tols):
    """The fast solver (`_texreduced`): `(state, converged, reason, iterations, und,
    diag_i, inv_scalars)`: the fitted state (undetermined texels reset), the iterated
    unknowns' diagonal of J^T J there, the free values' unit standard errors."""
    from . import _texreduced as tr

    opts = dict(rtol=tols[0], atol=tols[1], xtol=XTOL, rss_floor=RSS_FLOOR, max_du=MAX_DU, damp_floor=DAMP_FLOOR, quantile=SPECULAR_QUANTILE)
    prob1 = _stage1(views, start, names)
    it1 = 0
    if prob1 is not None:
        red1 = tr.Reduced(prob1, diffuse, set(names))
        state1, _, _, it1 = tr.lm(red1, _start_state(prob1), max_steps, ts, history, **dict(opts, rtol=STAGE1_RTOL))
        state = _from_stage1(prob, state1)
    else:
        state = {k: v.copy() for k, v in _start_state(prob).items()}
    red = tr.Reduced(prob, diffuse, set(names))
    state, converged, reason, iterations = tr.lm(red, state, max_steps, ts, history, **opts)
    iterations += it1
    # Which specular texels the views determine, at the fitted values.
    d_s, d_u, h = _reduced_diagonals(red, state)
    und = _undetermined(prob, start, d_s, d_u, h)
    state = tr.final_linear(red, state, SPECULAR_QUANTILE)
    state = _reset(prob, diffuse, state, und)
    d_s, d_u, _ = _reduced_diagonals(red, state, cross=False)
    diag_i = {"rho_s": None if d_s is None else d_s.ravel(), "shininess": d_u}
    scalars = [n for n in names if n != "rho_d" and not isinstance(start[n], Texture)]
    inv = tr.inverse_diagonal(red, state, scalars, SPECULAR_QUANTILE) if scalars else {}
    prob.cg_iterations = red.cg_iterations + (red1.cg_iterations if prob1 is not None else [])
    return state, converged, reason, iterations, und, diag_i, inv


def _reduced_diagonals(red, state, cross=True):
    """The unprojected diagonal of J^T J over rho_s (K, C) and u (K,), and the rho_s-u
    cross terms at the same texel (K, C) when the two have one size."""
    S, Gq = red.specular(state)
    vals = red.jacobian(state, S, Gq)
    norms = red.column_norms(vals)
    rs = red.j.rho_s
    d_s = norms[: red.n_s].reshape(rs.K, rs.C) if red.s_free else None
    d_u = norms[red.n_s :] if red.u_free else None
    h = None
    if cross and d_s is not None and d_u is not None and len(d_s) == len(d_u):
        J = red.full_matrix(vals)
        X = (J[:, : red.n_s].T @ J[:, red.n_s : red.n2]).tocsr()
        k = np.arange(len(d_u))
        h = np.stack([np.asarray(X[k * rs.C + c, k]).ravel() for c in range(rs.C)], 1)
    return d_s, d_u, h


def _solve_joint(prob, views, start, names, diffuse, max_steps, ts, history, tols):
    """The reference solver (one factorisation of the joint J^T J per iteration):
    `_solve_reduced`'s outputs."""
    from scipy.sparse.linalg import splu

    prob1 = _stage1(views, start, names)
    if prob1 is not None:
        state1, _, _, it1 = _lm(prob1, _start_state(prob1), max_steps, ts, history, rtol=STAGE1_RTOL, atol=tols[1])
        state = _from_stage1(prob, state1)
    else:
        state, it1 = {k: v.copy() for k, v in _start_state(prob).items()}, 0
    state, converged, reason, iterations = _lm(prob, state, max_steps, ts, history, *tols)
    iterations += it1
    # Which specular texels the views determine, at the fitted values.
    H, g, _, _ = prob.gram(state)
    diag = H.diagonal()
    active = prob.touched
    lam = _block_lam(prob, diag)
    d_s = d_u = h = None
    if "rho_s" in prob.blocks:
        o, b = prob.offs["rho_s"], prob.blocks["rho_s"]
        d_s = diag[o : o + b.K * b.C].reshape(b.K, b.C)
    if prob.u_free:
        d_u = diag[prob.n_lin :]
    if d_s is not None and d_u is not None and len(d_s) == len(d_u):
        k = np.arange(len(d_u))
        h = np.stack([np.asarray(H[o + k * b.C + c, prob.n_lin + k]).ravel() for c in range(b.C)], 1)  # (K, C)
    und = _undetermined(prob, start, d_s, d_u, h)
    # The linear unknowns again, exactly, at the final u: an undamped Gauss-Newton
    # step, refined (J^T J leaves out the entries below DROP; the gradient is exact).
    lin = [n for n in prob.blocks]
    act_l = active.copy()
    act_l[prob.n_lin :] = False
    x0 = prob.pack(_start_state(prob))
    lu = None
    for _ in range(1 + REFINE):
        Hl, gl, _, _ = prob.gram(state, which=lin)
        x = prob.pack(state)
        if lu is None:
            step, lu, idx = _solve_step(Hl, gl + lam * (x - x0), act_l, 0.0, lam)
        else:
            step = np.zeros(len(x))
            step[idx] = -lu.solve((gl + lam * (x - x0))[idx])
        state = prob.unpack(x + step, state)
    state = _reset(prob, diffuse, state, und)
    H, _, _, _ = prob.gram(state)
    diag = H.diagonal()
    diag_i = {"rho_s": None, "shininess": None}
    if "rho_s" in prob.blocks:
        o, b = prob.offs["rho_s"], prob.blocks["rho_s"]
        diag_i["rho_s"] = diag[o : o + b.K * b.C]
    if prob.u_free:
        diag_i["shininess"] = diag[prob.n_lin :]
    inv = {}
    scalars = [n for n in names if n != "rho_d" and not isinstance(start[n], Texture)]
    if scalars:
        idx = np.flatnonzero(diag > 0)
        lu = splu(H[idx][:, idx].tocsc() + _diag_csc(lam[idx]))
        pos = {j: i for i, j in enumerate(idx)}
        for name in scalars:
            o = prob.offs[name] if name in prob.blocks else prob.n_lin
            C = prob.blocks[name].C if name in prob.blocks else 1
            vals = []
            for c in range(C):
                if o + c not in pos:
                    vals.append(math.inf)
                    continue
                e = np.zeros(len(idx))
                e[pos[o + c]] = 1.0
                v = lu.solve(e)[pos[o + c]]
                vals.append(math.sqrt(v) if v > 0 else math.inf)
            inv[name] = vals
    return state, converged, reason, iterations, und, diag_i, inv


def _diag_csc(d):
    import scipy.sparse as sp

    return sp.diags(d).tocsc()


def _start_state(prob):
    out = {name: b.t0 for name, b in prob.blocks.items()}
    out["rho_s"] = prob.rho_s.t0
    out["u"] = prob.u0
    return out


__all__ = ["DROP", "MAX_DU", "SPECULAR_DETERMINED", "SPECULAR_QUANTILE", "TIKHONOV", "View", "XTOL", "fit_specular_textures"]
