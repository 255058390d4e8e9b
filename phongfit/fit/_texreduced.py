r"""The fast solver of textured `rho_s` / `shininess` fits: the `rho_d` texels
(and a free `rho_a`) eliminated exactly with one constant factorisation, a
Levenberg-Marquardt on the rest by preconditioned conjugate gradients.

`_texshine.fit_specular_textures` comes here by default (`_texshine.SOLVER =
"reduced"`; `"joint"` is the reference: one sparse factorisation of the whole
joint $J^T J$ per iteration). The model and the unknowns are `_texshine`'s.

**The two blocks.** The *linear block* $l$ is the unknowns whose columns of $J$
do not depend on the others: the `rho_d` texels (every texel some pixel touches)
and a free `rho_a` value. Its normal matrix $H_{ll}$ is the 9-point stencil of
`_textured._Problem`, factored once per channel (SuperLU, float64; channels with
proportional diffuse factors share one factorisation) with `_textured`'s
Tikhonov term, and a free `rho_a` by its small Schur complement: $H_{ll}^{-1}$ is
a few triangular solves, the same for every iteration (`_ChannelTexels`). With a
free `rho_a` texture or the smoothness prior the texels are `_textured._Linear`'s
(`_JointTexels`: rho_d's and rho_a's in one sparse $J_l$, their $J_l^T J_l$ plus
the prior $\lambda L$ factored once). The prior's rows do not involve the
iterated block, so the step below keeps its form with
$H_{ll} = J_l^T J_l + \lambda L$; the objective is then the RSS plus the penalty
$x^T \lambda L x$ at the linear block's solve. The *iterated block* $i$
is the rest: the `rho_s` texels or value (when free) and $u = \log s$ per
shininess texel (or one $u$ for a value). Its columns are
$\partial I_{pc}/\partial \rho_{s,k} = S_{pc}\, w_{pa}$ and
$\partial I_{pc}/\partial u_j = \rho_s(p)_c \sum_k \pi_{pk}\, G_{q c}\, \omega_{qa} e^{u_j}$
($G = \sum_l L_s w \log x\, x^s$ at point $q = q_{pk}$), a fixed sparsity pattern
whose values are recomputed each iteration (vectorised; one CSR matrix).

**The step.** For a given iterated state the linear block is solved exactly (its
right-hand side changes, its matrix does not), so the residual $r$ is
orthogonal to the linear columns. The joint Gauss-Newton step with the linear
block eliminated (the Kaufman step of variable projection) is
$(J_i^T (I - P) J_i + \mu\,\mathrm{diag}) \delta = J_i^T r$ with $P = J_l H_{ll}^{-1}
J_l^T$ the projection onto the linear columns. It is solved matrix-free by
preconditioned conjugate gradients (`CG_RTOL`, at most `CG_MAXITER`): a product is
$J_i v$, $J_l^T$ of it, $H_{ll}^{-1}$ (triangular solves), $J_l$, $J_i^T$. The
preconditioner is the unprojected $J_i^T J_i + \mu\,\mathrm{diag}$, formed
sparse (a highlight pixel couples its taps: a 9-point stencil in $u$ for Phong)
and factored by SuperLU for each new $J_i$ (kept after a refused step: a stale
one from an earlier iterate took 5-10x the iterations at 256^2); as $P$ only
removes, the preconditioned spectrum lies
in $(0, 1]$. Only the *active* iterated unknowns take part: those whose column
norm $\|J_{:k}\|^2$ is at least `ACTIVE` times the `SPECULAR_QUANTILE` quantile of
their block's (recomputed at every iteration; the highlights reach a small part
of the texture), the rest keep their values. The damping, its floor, the step
limits, the acceptance rule and the stopping rule are `_texshine`'s.

**Grey.** When every light's `L_s` is grey and `rho_s` is grey (a value or a
one-channel texture), $J_i$'s three colour rows of a pixel are equal; when `rho_d`'s
colours share one factorisation ($D_c = \beta_c D_0$, $H_c = \beta_c^2 H_0$) and no
`rho_a` value is free, the projection is the same for each colour,
$P_c = D_c J_w H_c^{-1} J_w^T D_c = P_0$ (with `_Linear`'s texels likewise, when
every colour's unknowns share the first's factorisation: their blocks' factors,
rho_d's and rho_a's, proportional across the colours, $J_c = \beta_c J_0$,
$H_c = \beta_c^2 H_0$, the prior scaled alike). Then one row per pixel, $\sqrt 3$ times
the colours' row, has their $J_i^T J_i$ and $J_i^T (I - P) J_i$: the CG products,
the preconditioner's $J_i^T J_i$ and the projection (one right-hand side, not three)
cost a third to a half, and the steps are the same (the gradient is formed from
the three colours' residuals). The preconditioner's fill-reducing ordering is
computed once and kept while the active unknowns barely change (`REORDER`).

**The end.** As in `_texshine`: a first stage of one `rho_s` and one shininess
value, then every texel; after it the iterated linear unknowns (`rho_s`) are
solved again at the final $u$ (CG solves to `FINAL_CG_RTOL`, each step kept only
when it lowers the RSS: unguarded, weakly seen texels went to 1e8), the linear block
exactly, then the undetermined texels go back to the start. The determined
rule and the per-texel standard errors use the unprojected diagonal of $J^T J$
at the fitted values, as `_texshine`; the free values' standard errors
$[(J^T J)^{-1}]_{kk}$ by block elimination (a CG solve of the reduced system).

**Cost** (docs/textures.md, "Error against run time"): at 8 views of 256^2 and
256^2 textures, a rho_d and a shininess texture, grey lights, the time is spread
over the constant factorisation's triangular solves (one per CG iteration), the
preconditioner's factorisations and solves, and forming $J_i$; with a rho_s
texture the CG iterations grow (its columns lie close to rho_d's on the same
pixels, and the unprojected preconditioner is poor there).
"""

import math
import time

import numpy as np

#: Entries of J_i below this fraction of their block's largest are left out of the
#: step's operator (not of the gradient).
DROP = 1e-8
#: An iterated unknown takes part in an iteration when its column norm is at least
#: this fraction of the SPECULAR_QUANTILE quantile of its block's: ACTIVE for u,
#: ACTIVE_RHO_S for rho_s (its value error scales as its column: every touched one).
ACTIVE = 1e-12
ACTIVE_RHO_S = 1e-12
#: The conjugate gradients' relative residual and iteration limit per step.
CG_RTOL = 1e-3
CG_MAXITER = 100
#: ... for the final solve of the iterated linear unknowns and the standard errors.
FINAL_CG_RTOL = 1e-10
FINAL_CG_MAXITER = 500
#: ... for the free values' standard errors (at the bar case, 8 x 256^2, their value moves
#: by 4e-5 relative between 1e-6 and 1e-3).
SE_CG_RTOL = 1e-4
#: The preconditioner's ordering is computed again when more than this fraction of
#: the active unknowns are new to it.
REORDER = 0.05
#: The damping's factor down after an accepted step (up after a refused one: x 4).
MU_DOWN = 3.0


def _pcg(apply, precond, b, rtol, maxiter):
    """Preconditioned conjugate gradients from 0: `(x, iterations)`."""
    x = np.zeros_like(b)
    r = b.copy()
    bn = math.sqrt(float(np.sum(b * b)))  # (not BLAS: its threads spin on a loaded machine)
    if bn == 0 or not np.isfinite(bn):
        return x, 0
    z = precond(r)
    p = z.copy()
    rz = float(np.sum(r * z))
    for it in range(1, maxiter + 1):
        q = apply(p)
        pq = float(np.sum(p * q))
        if not pq > 0:
            return x, it
        a = rz / pq
        x += a * p
        r -= a * q
        if math.sqrt(float(np.sum(r * r))) <= rtol * bn:
            return x, it
        z = precond(r)
        rz_new = float(np.sum(r * z))
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, maxiter


class _ChannelTexels:
    """The linear block's texels as `_textured._Problem` solves them: the rho_d texels
    some pixel touches, one array per texel channel (`_textured._Problem.F`)."""

    def __init__(self, d, D):
        self.d, self.D = d, D
        self.JwF = d.Jw[:, d.F].tocsr()
        self.held_part = d.held_part
        self.tikhonov = [d.lam[ch] * d.t0F[:, ch] for ch in range(d.C)]

    def jt(self, w):
        """J_tex^T w for w (N, 3, k): one (|F|, k) array per texel channel."""
        return self.d.jt(w)

    def solve(self, g):
        return self.d.solve_channels(g)

    def zeros(self, k):
        return [np.zeros((len(self.d.F), k)) for _ in range(self.d.C)]

    def image(self, x, D=None, Jw=None):
        """J_tex x at the pixels (N, 3, k) (or at the rows whose D and Jw are given)."""
        D = self.D if D is None else D
        Jw = self.JwF if Jw is None else Jw
        if self.d.C == 1:
            return D[:, :, None] * (Jw @ x[0])[:, None, :]
        return np.stack([D[:, c, None] * (Jw @ x[c]) for c in range(3)], 1)

    def rows(self, R):
        """J_tex on the pixels R: `(jt, image)` for w (|R|, 3, k)."""
        D, Jw = self.D[R], self.JwF[R]

        def jt(w):
            if self.d.C == 1:
                return [Jw.T @ np.einsum("nc,nck->nk", D, w)]
            return [Jw.T @ (D[:, c, None] * w[:, c]) for c in range(3)]

        return jt, lambda x: self.image(x, D, Jw)

    def grey(self):
        """Whether the texel channels project each colour alike (one factorisation
        shared by the three colour channels, their diffuse factors proportional)."""
        d = self.d
        return d.C == 3 and len(d.lus) == 1 and d.lus[0][1] is not None

    def grey_rows(self, R):
        """(I - P_0) on the pixels R for one colour's rows, w (|R|, 1, k) (`Reduced`, "Grey")."""
        ref = self.d.lus[0][0]
        D0, Jw = self.D[R, ref][:, None], self.JwF[R]
        return lambda w: w - (D0 * (Jw @ self.d.solve_channel(ref, Jw.T @ (D0 * w[:, 0]))))[:, None, :]

    def penalty(self, x):
        return 0.0

    def texels(self, x):
        """{"rho_d": the full texels (K, C)} from the solved ones."""
        t = self.d.t0.copy()
        for ch in range(self.d.C):
            t[self.d.F, ch] = x[ch]
        return {"rho_d": t}


class _JointTexels:
    """The linear block's texels as `_textured._Linear` solves them: rho_d's and a
    free textured rho_a's jointly (and the smoothness prior, when given), as one
    array over its solved unknowns (`_Linear.S_cols`)."""

    def __init__(self, lin):
        import scipy.sparse as sp

        self.lin, self.N = lin, lin.N
        self.S = lin.S_cols
        self.JS = lin.J[:, self.S].tocsr()  # (its transpose's products as CSC: no second copy)
        self.held_part = lin.held_part
        self.tikhonov = [lin.lam[self.S] * lin.x0[self.S]]
        self.prior = None
        if lin.smoothness is not None:  # (every unknown solved: S is all of them)
            self.prior = sp.csr_matrix(lin.prior)[self.S][:, self.S]

    def jt(self, w):
        return [self.JS.T @ np.moveaxis(w, 1, 0).reshape((3 * len(w),) + w.shape[2:])]

    def solve(self, g):
        full = np.zeros((self.lin.n,) + g[0].shape[1:])
        full[self.S] = g[0]
        return [self.lin.solve_groups(full)[self.S]]

    def zeros(self, k):
        return [np.zeros((len(self.S), k))]

    def image(self, x):
        return np.moveaxis((self.JS @ x[0]).reshape(3, self.N, -1), 0, 1)

    def rows(self, R):
        n = len(R)
        JR = self.JS[np.concatenate([c * self.N + R for c in range(3)])]
        JRT = JR.T.tocsr()

        def jt(w):
            return [JRT @ np.moveaxis(w, 1, 0).reshape(3 * n, -1)]

        return jt, lambda x: np.moveaxis((JR @ x[0]).reshape(3, n, -1), 0, 1)

    def grey(self):
        """Whether every colour channel's unknowns share the first's factorisation (its
        blocks' factors proportional, as under grey lights)."""
        lin = self.lin
        return (len(lin.groups) == 3 and all(sh is not None and sh[0] == 0 for sh in lin.share[1:])
                and lin.lus[0][1] is not None)

    def grey_rows(self, R):
        """(I - P_0) on the pixels R for the first colour's rows, w (|R|, 1, k)."""
        F0, lu, _ = self.lin.lus[0]
        J0 = self.lin.J[R][:, F0].tocsr()  # (the first N rows: the first colour's)
        J0T = J0.T.tocsr()
        return lambda w: w - (J0 @ lu.solve(np.asfortranarray(J0T @ w[:, 0])))[:, None, :]

    def penalty(self, x):
        """The prior's share of the objective, x^T P x (0 without a prior)."""
        if self.prior is None:
            return 0.0
        v = x[0].reshape(len(self.S), -1)[:, 0]
        return float(v @ (self.prior @ v))

    def texels(self, x):
        t = self.lin.x0.copy()
        t[self.S] = x[0].reshape(len(self.S))
        return {b.name: self.lin.texels(t, i) for i, b in enumerate(self.lin.blocks)}


class Reduced:
    """The linear block of a `_texshine._Joint` eliminated with the factorisations of
    `_textured._Problem` (rho_d) or `_textured._Linear` (rho_d and a textured rho_a,
    the smoothness prior) (module docstring). `free`: the fit's free names."""

    def __init__(self, joint, diffuse, free):
        self.j, self.d = joint, diffuse
        A = joint.A
        N = self.N = joint.N
        start = joint.start
        # The linear block's free values (rho_a), as columns (N, 3, m).
        cols = []
        if "rho_a" in free and "rho_a" not in getattr(diffuse, "names", ()):  # (a rho_a texture: in the texels)
            if np.ndim(start["rho_a"]) == 0:
                cols.append(A)
            else:
                for c in range(3):
                    z = np.zeros_like(A)
                    z[:, c] = A[:, c]
                    cols.append(z)
        self.m = len(cols)
        self.rho_a_scalar = self.m == 1
        self.cols = np.stack(cols, -1) if cols else np.zeros((N, 3, 0))
        self.T = _JointTexels(diffuse) if hasattr(diffuse, "blocks") else _ChannelTexels(diffuse, joint.D)
        self.B = self.T.jt(self.cols)
        self.Y = self.T.solve(self.B) if self.m else None
        if self.m:
            Sa = np.einsum("ncm,nck->mk", self.cols, self.cols) - sum(b.T @ y for b, y in zip(self.B, self.Y))
            self.Sa_inv = np.linalg.inv(Sa)
        base = joint.y - self.T.held_part - joint.ambient_fixed
        self.base = base
        self.g_base = [x[:, 0] + tk for x, tk in zip(self.T.jt(base[:, :, None]), self.T.tikhonov)]
        self.a_base = np.einsum("ncm,nc->m", self.cols, base)
        # The iterated block: rho_s (when free) then u (when free); a fixed pattern.
        rs = joint.rho_s
        self.s_free = "rho_s" in joint.blocks
        self.u_free = joint.u_free
        self.n_s = rs.K * rs.C if self.s_free else 0
        self.n_u = joint.n_u
        self.n2 = self.n_s + self.n_u
        # The pixels the specular term reaches (some light's weight > 0 at a point);
        # elsewhere J_i's rows are 0.
        self.P = np.flatnonzero(np.any(np.concatenate([v.sw > 0 for v in joint.views], 1).T[joint.q], (1, 2)))
        P = self.P
        self.qP = joint.q[P]
        self.s_wP, self.s_tP = rs.weights[P], rs.taps[P]
        parts, self.block_of = [], []
        if self.s_free:
            ch = np.arange(3) if rs.C == 3 else np.zeros(3, np.int64)
            parts.append(self.s_tP[:, None, :] * rs.C + ch[None, :, None])  # (|P|, 3, 4)
            self.block_of += [0] * 4
        if self.u_free:
            self.u_tq = joint.u_taps[self.qP]  # (|P|, K, 4)
            colu = self.n_s + self.u_tq
            self.wq = joint.pw[P, :, None] * joint.u_weights[self.qP]
            Kq = colu.shape[1]
            parts.append(np.broadcast_to(colu.reshape(len(P), 1, Kq * 4), (len(P), 3, Kq * 4)))
            self.block_of += [1] * (Kq * 4)
        self.block_of = np.asarray(self.block_of, np.int64)
        self.cols2 = np.concatenate(parts, -1) if parts else np.zeros((len(P), 3, 0), np.int64)
        # Grey (module docstring, "Grey"): J_i's rows equal across colours and the
        # projection the same for each; one row per pixel stands for three.
        self.grey = self._is_grey(joint, diffuse)
        self.c = 1 if self.grey else 3
        if self.grey:
            self.cols2 = np.ascontiguousarray(self.cols2[:, :1])
        self.nnz = self.cols2.shape[-1]
        self.indptr = np.arange(self.c * len(P) + 1, dtype=np.int64) * self.nnz
        self.cg_iterations = []
        self._rank = None  # each unknown's place in the preconditioner's ordering
        self.sizes = []  # (active unknowns, rows) per step

    def _is_grey(self, joint, diffuse):
        """Whether J_i's three colour rows of a pixel are equal (every light's L_s grey,
        a grey rho_s) and the linear block projects each colour alike (rho_d's colours
        share one factorisation, their factors proportional; no rho_a value)."""
        grey_s = joint.rho_s.C == 1 and all(np.all(v.L_s == v.L_s[:, :1]) for v in joint.views)
        return bool(grey_s and self.T.grey() and self.m == 0)

    # -- the linear block -----------------------------------------------------
    def solve_ll(self, g_tex, g_a):
        """H_ll^-1 [g_tex; g_a]: texels (one (|F|, k) array per texel channel), values (m, k)."""
        x = self.T.solve(g_tex)
        if not self.m:
            return x, np.zeros((0,) + g_tex[0].shape[1:])
        z = self.Sa_inv @ (g_a - sum(b.T @ xc for b, xc in zip(self.B, x)))
        return [xc - y @ z for xc, y in zip(x, self.Y)], z

    def image_ll(self, x, z):
        """J_l [x; z] at the pixels, (N, 3, k)."""
        out = self.T.image(x)
        if self.m:
            out = out + np.einsum("ncm,mk->nck", self.cols, z)
        return out

    def project_out(self, w):
        """(I - P) w for w (N, 3, k)."""
        x, z = self.solve_ll(self.T.jt(w), np.einsum("ncm,nck->mk", self.cols, w))
        return w - self.image_ll(x, z)

    # -- the iterated block ---------------------------------------------------
    def specular(self, state):
        """(S (N, 3), G at the points of the pixels P (|P|, K, 3)): the specular factor
        and its derivative factor at state's u."""
        E, G = self.j.lobes(state["u"])
        return self.j.specular(E), G[self.qP]

    def residual(self, state, S=None):
        """The linear block solved exactly at state's iterated unknowns: `(objective, e =
        y - model (N, 3), texels (list, `T`'s), values (m,))`; the objective is the
        RSS plus the smoothness prior's penalty, when there is one."""
        if S is None:
            S = self.specular(state)[0]
        spec = S * np.broadcast_to(self.j.rho_s.sample(state["rho_s"]), S.shape)
        g = [gb - x[:, 0] for gb, x in zip(self.g_base, self.T.jt(spec[:, :, None]))]
        ga = self.a_base - np.einsum("ncm,nc->m", self.cols, spec)
        x, z = self.solve_ll([gc[:, None] for gc in g], ga[:, None])
        e = self.base - spec - self.image_ll(x, z)[:, :, 0]
        return float(np.sum(e * e)) + self.T.penalty(x), e, [xc[:, 0] for xc in x], z[:, 0]

    def jacobian(self, state, S, Gq):
        """J_i's values at the pixels P, (|P|, 3, nnz), on the fixed pattern `cols2`."""
        parts = []
        SP = S[self.P]
        if self.grey:
            SP, Gq = SP[:, :1], Gq[:, :, :1]
        if self.s_free:
            parts.append(SP[:, :, None] * self.s_wP[:, None, :])
        if self.u_free:
            R = np.broadcast_to(np.einsum("na,nac->nc", self.s_wP, state["rho_s"][self.s_tP]), SP.shape)
            base = self.wq * np.exp(state["u"])[self.u_tq]  # (|P|, K, 4)
            v = (R[:, :, None] * Gq.transpose(0, 2, 1))[:, :, :, None] * base[:, None, :, :]  # (|P|, 3, K, 4)
            parts.append(v.reshape(len(self.P), self.c, -1))
        vals = np.concatenate(parts, -1) if parts else np.zeros((len(self.P), self.c, 0))
        return vals * math.sqrt(3) if self.grey else vals  # one row for three: the same J^T J

    def column_norms(self, vals):
        return np.bincount(self.cols2.ravel(), weights=(vals * vals).ravel(), minlength=self.n2)

    def gradient(self, vals, e):
        """J_i^T e (n2,), exact (every entry)."""
        eP = e[self.P]
        if self.grey:  # the three colours' rows are vals / sqrt(3)
            eP = eP.sum(1, keepdims=True) / math.sqrt(3)
        return np.bincount(self.cols2.ravel(), weights=(vals * eP[:, :, None]).ravel(), minlength=self.n2)

    def full_matrix(self, vals):
        """J_i, every entry, on the rows of P: CSR (3 |P|, n2) (grey: (|P|, n2), with
        J_i's J^T J)."""
        import scipy.sparse as sp

        return sp.csr_matrix((vals.ravel(), self.cols2.ravel(), self.indptr), shape=(self.c * len(self.P), self.n2))

    def operator(self, vals, active):
        """J_i over the active unknowns on the rows it reaches: its entries below DROP
        times their block's largest left out (they change the step, not the fixed
        point: the gradient is exact). Sets the rows R and the linear block's
        columns there, for `project_out_rows`; returns J_i as CSR (3 |R|, n_active)
        (grey: (|R|, n_active), with J_i's J^T J)."""
        import scipy.sparse as sp

        na = int(active.sum())
        mag = np.abs(vals)
        thr = np.zeros(self.nnz)
        for blk in (0, 1):
            on = self.block_of == blk
            if on.any():
                thr[on] = DROP * max(float(np.max(mag[:, :, on], initial=0.0)), np.finfo(np.float64).tiny)
        keep = (mag > thr) & active[self.cols2]
        R = np.flatnonzero(keep.any((1, 2)))
        cmap = np.zeros(self.n2, np.int64)
        cmap[active] = np.arange(na)
        data = np.where(keep[R], vals[R], 0.0)
        n = len(R)
        cols = self.cols2[R]
        R = self.P[R]  # (into the pixels)
        self.R, self.active = R, active.copy()
        self.cols_R = self.cols[R]
        if self.grey:
            self.grey_R = self.T.grey_rows(R)  # (its rows gathered once per operator, not per CG product)
        else:
            self.jt_R, self.image_R = self.T.rows(R)
        return sp.csr_matrix((data.ravel(), cmap[cols].ravel(), np.arange(self.c * n + 1, dtype=np.int64) * self.nnz),
                             shape=(self.c * n, na))

    def project_out_rows(self, w):
        """(I - P) w on the rows R, for w (|R|, 3, k) zero off R (grey: (|R|, 1, k),
        each colour's rows)."""
        if self.grey:
            return self.grey_R(w)
        x, z = self.solve_ll(self.jt_R(w), np.einsum("ncm,nck->mk", self.cols_R, w))
        out = self.image_R(x)
        if self.m:
            out = out + np.einsum("ncm,mk->nck", self.cols_R, z)
        return w - out

    def pack(self, state):
        parts = []
        if self.s_free:
            parts.append(state["rho_s"].ravel())
        if self.u_free:
            parts.append(state["u"])
        return np.concatenate(parts) if parts else np.zeros(0)

    def unpack(self, x2, state):
        out = dict(state)
        if self.s_free:
            out["rho_s"] = x2[: self.n_s].reshape(state["rho_s"].shape)
        if self.u_free:
            out["u"] = np.clip(x2[self.n_s :], self.j.lo, self.j.hi)
        return out

    def spans(self):
        out = []
        if self.s_free:
            out.append((0, self.n_s))
        if self.u_free:
            out.append((self.n_s, self.n2))
        return out

    def active_of(self, norms, quantile):
        act = np.zeros(self.n2, bool)
        for a, b in self.spans():
            d = norms[a:b]
            touched = d > 0
            frac = ACTIVE_RHO_S if (self.s_free and a == 0) else ACTIVE
            if touched.any():
                act[a:b] = touched & (d >= frac * np.quantile(d[touched], quantile))
        return act

    def floor_of(self, norms, frac, quantile):
        out = np.zeros(self.n2)
        for a, b in self.spans():
            d = norms[a:b]
            touched = d > 0
            out[a:b] = frac * (np.quantile(d[touched], quantile) if touched.any() else 0.0)
        return out

    def step(self, J, g, damp, rtol, maxiter, precond=None):
        """The damped reduced Gauss-Newton step `(J_i^T (I - P) J_i + diag(damp))^-1 g`
        over J's columns (`operator`: its rows R), by PCG: `(step, apply, precond)`;
        `precond` (from an earlier step over the same unknowns) is reused when given."""
        import scipy.sparse as sp

        JT = J.T.tocsr()
        if precond is None:
            Mp = (JT @ J).tocsc() + sp.diags(damp)
            try:
                precond = self._factor(Mp)
            except RuntimeError:  # a singular preconditioner: Jacobi
                dd = Mp.diagonal()
                precond = lambda r: r / np.where(dd > 0, dd, 1.0)  # noqa: E731
        n = len(self.R)

        def apply(v):
            w = (J @ v).reshape(n, self.c, 1)
            return JT @ self.project_out_rows(w).ravel() + damp * v

        x, its = _pcg(apply, precond, g, rtol, maxiter)
        self.cg_iterations.append(its)
        self.sizes.append((J.shape[1], n))
        return x, apply, precond

    def _factor(self, M):
        """The preconditioner's solve: SuperLU (symmetric mode, no pivoting) of M. The
        fill-reducing ordering (half the factorisation's time at 256^2) is computed once
        and kept for the next iterates, whose active unknowns barely change: they keep
        its order, the few new ones go last; past REORDER new ones it is computed again."""
        from scipy.sparse.linalg import splu

        opts = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        cols = np.flatnonzero(self.active)
        rank = None if self._rank is None else self._rank[cols]
        if rank is None or np.count_nonzero(rank == np.iinfo(np.int64).max) > REORDER * len(cols):
            lu = splu(M, permc_spec="MMD_AT_PLUS_A", **opts)
            if np.array_equal(lu.perm_r, lu.perm_c):
                self._rank = np.full(self.n2, np.iinfo(np.int64).max)
                self._rank[cols] = lu.perm_c
            return lu.solve
        q = np.argsort(rank, kind="stable")  # the new ones (rank max) last, in index order
        lu = splu(M[q][:, q].tocsc(), permc_spec="NATURAL", **opts)

        def solve(r):
            x = np.empty_like(r)
            x[q] = lu.solve(r[q])
            return x

        return solve


def _state_out(red, state, x, z):
    """The _Joint state of an iterated state and its linear solve."""
    out = dict(state)
    out.update(red.T.texels(x))
    if red.m:
        out["rho_a"] = z.reshape(1, -1) if not red.rho_a_scalar else z.reshape(1, 1)
    return out


def lm(red, state, max_steps, ts, history, *, rtol, atol, xtol, rss_floor, max_du, damp_floor, quantile):
    """Levenberg-Marquardt on the iterated block (module docstring): `(state,
    converged, reason, iterations)`; state carries the exact linear block."""
    yy = float(np.sum(red.j.y ** 2))
    linear_only = not red.u_free
    mu = 0.0 if linear_only else 1e-3
    converged, reason = False, f"the maximum number of steps was reached (max_steps={max_steps})"
    iterations = 0
    S, Gq = red.specular(state)
    rss, e, x, z = red.residual(state, S)
    state = _state_out(red, state, x, z)
    need = True
    pre = None
    while iterations < max_steps and red.n2:
        iterations += 1
        if need:
            vals = red.jacobian(state, S, Gq)
            norms = red.column_norms(vals)
            active = red.active_of(norms, quantile)
            pre = None  # a new J: a new preconditioner (a stale one took 5-10x the CG iterations)
            floor = red.floor_of(norms, damp_floor, quantile)
            J = red.operator(vals, active)
            g = red.gradient(vals, e)[active]
            dscale = np.maximum(norms, floor)[active]
            need = False
        x2 = red.pack(state)
        d, _, used = red.step(J, g, mu * dscale + (0 if mu else 1e-300), CG_RTOL if mu else FINAL_CG_RTOL,
                              CG_MAXITER if mu else FINAL_CG_MAXITER, precond=pre)
        pre = used  # reused after a refused step (the same J, more damping)
        full = np.zeros(red.n2)
        full[active] = d
        if red.u_free:
            full[red.n_s :] = np.clip(full[red.n_s :], -max_du, max_du)
        cand = red.unpack(x2 + full, state)
        S_c, Gq_c = red.specular(cand)
        rss_new, e_c, x_c, z_c = red.residual(cand, S_c)
        history.append({"t": time.perf_counter() - ts, "rmse": math.sqrt(max(min(rss, rss_new), 0) / (3 * red.N))})
        if np.isfinite(rss_new) and rss_new <= rss:
            moved = float(np.max(np.abs(red.pack(cand) - x2), initial=0.0))
            small = rss - rss_new <= max(rtol * rss, atol * yy)
            state, rss, e, S, Gq = _state_out(red, cand, x_c, z_c), rss_new, e_c, S_c, Gq_c
            mu = mu / MU_DOWN
            need = True
            if linear_only or moved < xtol or small or rss <= rss_floor * yy:
                converged, reason = True, "the solver met its tolerances"
                break
        else:
            mu = max(mu * 4, 1e-6)
            if mu > 1e12 or rss <= 1e4 * rss_floor * yy:
                converged, reason = True, "the solver met its tolerances (no step lowers the RSS)"
                break
    if not red.n2:
        converged, reason = True, "the solver met its tolerances"
    return state, converged, reason, iterations


def final_linear(red, state, quantile):
    """The iterated linear unknowns (rho_s) solved again at state's u, then the linear
    block exactly: reduced Gauss-Newton steps over rho_s alone (the unknowns `lm`
    takes part, a 1e-10 Tikhonov term of the 90th-percentile column norm), to
    FINAL_CG_RTOL, each kept only when it lowers the RSS. A rho_s value is left as
    `lm` fitted it (jointly with u, to its stopping rule)."""
    S, Gq = red.specular(state)
    rss, e, x, z = red.residual(state, S)
    if red.s_free and red.j.rho_s.K > 1:
        vals = red.jacobian(state, S, Gq)
        norms = red.column_norms(vals)
        active = red.active_of(norms, quantile)
        active[red.n_s :] = False
        if active.any():
            J = red.operator(vals, active)
            lam = 1e-10 * np.quantile(norms[active], quantile)
            for _ in range(2):
                g = red.gradient(vals, e)[active]
                d, _, _ = red.step(J, g, np.full(int(active.sum()), lam), FINAL_CG_RTOL, FINAL_CG_MAXITER)
                full = np.zeros(red.n2)
                full[active] = d
                cand = red.unpack(red.pack(state) + full, state)
                rss_c, e_c, x_c, z_c = red.residual(cand, S)
                if not (np.isfinite(rss_c) and rss_c <= rss):
                    break
                state, rss, e, x, z = cand, rss_c, e_c, x_c, z_c
    return _state_out(red, state, x, z)


def inverse_diagonal(red, state, names, quantile):
    """Unit standard errors (the square root of [(J^T J)^-1]_kk) of the free values
    `names` (rho_a in the linear block; rho_s and shininess values in the
    iterated one), by block elimination: {name: [per channel]}. Over the unknowns
    `lm` takes part (the others' columns are below 1e-12 of their block's: they
    change nothing) and every touched value."""
    S, Gq = red.specular(state)
    vals = red.jacobian(state, S, Gq)
    norms = red.column_norms(vals)
    active = red.active_of(norms, quantile)
    if red.s_free and "rho_s" in names:
        active[: red.n_s] |= norms[: red.n_s] > 0
    if red.u_free and "shininess" in names:
        active[red.n_s :] |= norms[red.n_s :] > 0
    na = int(active.sum())
    pos = np.full(red.n2, -1)
    pos[active] = np.arange(na)
    lam = np.full(na, 1e-10 * (np.median(norms[active]) if na else 0.0))
    out = {}
    if na:
        J = red.operator(vals, active)
        JT = J.T.tocsr()
        _, apply, precond = red.step(J, np.zeros(na), lam, FINAL_CG_RTOL, 1)

    def iterated(k):
        if k < 0:
            return math.inf
        b = np.zeros(na)
        b[k] = 1.0
        y, _ = _pcg(apply, precond, b, SE_CG_RTOL, FINAL_CG_MAXITER)
        return math.sqrt(y[k]) if y[k] > 0 else math.inf

    if "rho_a" in names and red.m:
        vals_a = []
        for a in range(red.m):
            ea = np.zeros((red.m, 1))
            ea[a] = 1.0
            x, z = red.solve_ll(red.T.zeros(1), ea)
            v = float(z[a, 0])
            if na:
                b = JT @ red.image_ll(x, z)[red.R].ravel()
                y, _ = _pcg(apply, precond, b, SE_CG_RTOL, FINAL_CG_MAXITER)
                v += float(b @ y)
            vals_a.append(math.sqrt(v) if v > 0 else math.inf)
        out["rho_a"] = vals_a
    if "rho_s" in names and red.s_free:
        out["rho_s"] = [iterated(int(pos[c])) for c in range(red.n_s)]
    if "shininess" in names and red.u_free:
        out["shininess"] = [iterated(int(pos[red.n_s]))]
    return out


__all__ = ["ACTIVE", "CG_MAXITER", "CG_RTOL", "Reduced", "final_linear", "inverse_diagonal", "lm"]
