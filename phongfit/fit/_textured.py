r"""Fitting a UV texture: the texels of a textured `rho_d`, solved exactly.

`fit` comes here when a scene's `rho_d` is a `Texture` (docs/textures.md,
"Fitting textures"). The image is linear in the texels (`_texturing`): at a fitted
pixel $p$ (one sample per pixel) and channel $c$,

$$I_{pc} = D_{pc} \textstyle\sum_{a=1}^4 w_{pa}\, t_{k_{pa} c}
  + \rho_{a,c} A_{pc} + \rho_{s,c} S_{pc}(s),$$

with $D_{pc} = \sum_l L_{d,lc} \max(-n\cdot l, 0)\,\text{att}$ the diffuse factor
(at the scheme's shading points, carried to the pixel: `_model.factors_at_points`),
$(k_{pa}, w_{pa})$ the four bilinear taps of the pixel's texture coordinates
(`_texture.taps`), $A_{pc} = \sum_l L_{a,lc}$ and $S_{pc}(s)$ the specular factor.
Several scenes (views: other cameras and lights) share the texture; their pixels
are stacked.

**The linear unknowns** (the texels, and a free `rho_a` / `rho_s` value) are
solved exactly for a given $s$. The normal equations over the texels are sparse:
each pixel couples its 4 taps, so per channel $J^T J$ is a 9-point stencil
$A_c = \sum_p D_{pc}^2 w_p w_p^T$, assembled by scatter-adds (`np.bincount` of the
16 tap pairs of each pixel into 9 stencil slots per texel) and factored once per
channel by a sparse direct solver (`scipy.sparse.linalg.splu`, on the host, in
float64 whatever the fit's dtype). A tiny Tikhonov term, `TIKHONOV` times the
median diagonal, is added to the diagonal (for conditioning only: it moves an
exact fit's texels by less than 1e-9 relative). The few free values (`rho_a`,
`rho_s`: one unknown per channel, or one shared) are eliminated by their Schur
complement and solved non-negative exactly (every active set); the texels
themselves are not bounded.

**Undetermined texels**: a texel whose diagonal of $J^T J$ is below
`DETERMINED` times the median diagonal of the texels some pixel touches (in any
channel), or whose variance inflation (Hutchinson's estimate with `PROBES` probes,
plus two of the estimate's own standard errors) exceeds `MAX_INFLATION`, keeps
its start value, and is counted and mapped in `result.textures["rho_d"]`.

**A grey (1-channel) texture** multiplies every colour channel by one texel
value: its normal equations are the RGB ones summed over the colour channels,
one stencil and one factorisation.

**A free shininess** (a value) is found by variable projection, as for untextured
fits: the reduced RSS as a function of $u = \log s$ (everything linear solved
exactly at each $u$) is scanned over `SCAN_RANGE` and minimised by bounded
Brent iterations (`scipy.optimize.minimize_scalar`) in the best grid cell. The
factorisations do not depend on $s$, so each evaluation is a few triangular solves.

**Standard errors** use $\sigma^2 = \text{RSS} / (n - p)$: a texel's is
$\sqrt{\sigma^2 / (J^T J)_{kk}}$, the error it would have were its neighbours known
(a lower bound of the diagonal of $\sigma^2 (J^T J)^{-1}$, which is not formed);
the free values' from the Schur complement at the fitted $s$ (s held fixed); the
shininess's from the curvature of the profile RSS in $u$ (the profile-likelihood
standard error). Textured `rho_s` and `shininess` (beside the rho_d texture) go to
`_texshine` (a joint Levenberg-Marquardt over every texel).

**A textured rho_a** (`_Linear`) is sampled per fragment and multiplies the
ambient factor $A_c$: $I_{pc}$ gains $A_c \sum_a w'_{pa} t'_{k'_{pa} c}$ with the
taps $(k', w')$ of the same texture coordinates in the rho_a texture (its own size
and wrap), so the image stays linear in both textures' texels. They are solved
jointly and exactly: the unknowns of both blocks in one sparse $J$ (the three
colour channels' rows stacked), $J^T J$ by a sparse product (per channel a 2x2
block system of stencils, rho_d-rho_d, rho_d-rho_a, rho_a-rho_a), factored once
per channel (shared by channels whose factors are proportional, as above;
once in all when a texture is grey: a grey texel couples the channels), the free values by Schur complement and the shininess by varpro as
above. The undetermined rule is `_Problem`'s over the joint system: the
variance inflation sees ambient and diffuse trade off at a texel whose diffuse
factor hardly varies over the pixels that see it (one view under one light),
and calls both texels undetermined. A fixed (not free) rho_a texture's share of
the image is subtracted from the targets.

**The smoothness prior** (`texture_smoothness=lam`, `_Linear`): the penalty
$\lambda_b \sum_{(i,j)} \lVert t_i - t_j \rVert^2$ over the 4-neighbour edges of
each textured block's texel grid (across the image's edges with `repeat`, not
with `clamp`) is added to the normal equations, $\lambda_b$ = `lam` times that
block's (and texel channel's) median diagonal of $J^T J$, so one value means the
same at every size and exposure. Every texel is then solved (a second
factorisation, of $J^T J + \lambda L$ over all texels), and the undetermined ones
(decided from the data alone, as without the prior, from the factorisation of
$J^T J$) are filled from their neighbours and counted as `filled`. Without it
(None) and without a rho_a texture the fit is `_Problem`'s, unchanged. Not done: normal-mapped meshes,
supersampling, free light colours.
"""

import math
import time

import jax.numpy as jnp
import numpy as np

from .. import _prepare
from .._prepare import FrameProgram
from .._scene_io import Scene
from .._shading import group_order
from .._texture import Texture, taps
from ._grid import laplacian
from ._model import check_target, factors_at_points, used_pixels
from ._params import FitError, parse_free_names
from ._report import FitResult, jsonable
from ._varpro import S_BOUNDS, SCAN_RANGE

#: A texel is determined when its diagonal of J^T J is at least this fraction of the
#: median diagonal over the texels some fitted pixel touches (in every channel).
DETERMINED = 0.05
#: ... and its variance inflation diag(J^T J)_kk diag((J^T J)^-1)_kk at most this (its
#: standard error at most 4x the one it would have were its neighbours known),
MAX_INFLATION = 16.0
#: estimated with this many random probes (Hutchinson's estimator of a diagonal).
PROBES = 32
#: The right-hand sides one SuperLU solve takes (`_lu_solve`).
SOLVE_COLUMNS = 8
#: The Tikhonov term (towards the start texels) added to the solved texels' diagonal,
#: relative to the median diagonal.
TIKHONOV = 1e-10
#: Points of the coarse scan of log s over `SCAN_RANGE` (then bounded Brent in the best cell).
SCAN_POINTS = 13

_RHOS = ("rho_a", "rho_d", "rho_s")
_TERM = {"rho_a": "ambient", "rho_d": "diffuse", "rho_s": "specular"}


def _texture_factors(frame):
    """The point factors (`factors_at_points`) and the samples' texture taps."""
    cosd, sw, logx, idx, wts, covered = factors_at_points(frame)
    at = frame.points()
    u, v = at.recipe.fragment_uv(at.raster, at.points)
    tex = frame.material.rho_d
    h, w = tex.texels.shape[0], tex.texels.shape[1]
    tp = taps((h, w), u, v, tex.wrap)
    out = (cosd, sw, logx, idx, wts, covered, jnp.stack(tp.index), jnp.stack(tp.weight))
    amb = frame.material.rho_a
    if isinstance(amb, Texture):  # a textured rho_a: its own taps (its size and wrap)
        ta = taps((amb.texels.shape[0], amb.texels.shape[1]), u, v, amb.wrap)
        out = out + (jnp.stack(ta.index), jnp.stack(ta.weight))
    return out


_texture_program = FrameProgram(_texture_factors)


def is_texture_fit(scenes) -> bool:
    """Whether `fit` takes these scenes to the textured fit (some material has a texture)."""
    return any(isinstance(s, Scene) and s.material.textures for s in scenes)


class History(list):
    """A fit's history (a list of `{"t", "rmse", ...}`), which also hands each entry
    to `progress` (`pf.fit`'s) as it is appended, as `{"iteration", "t", "rmse"}`."""

    def __init__(self, progress=None):
        super().__init__()
        self._progress = progress

    def append(self, entry) -> None:
        super().append(entry)
        if self._progress is not None:
            self._progress({"iteration": len(self), "t": entry["t"], "rmse": entry["rmse"]})


def check_tolerances(rtol, atol) -> None:
    """`fit`'s `rtol` and `atol`: None or a finite number >= 0 (else `FitError`)."""
    for name, v in (("rtol", rtol), ("atol", atol)):
        if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v >= 0):
            raise FitError(f"{name}: expected a finite number >= 0, got {v!r}")


def _check(scenes, free, solver, progress, max_steps):
    if not all(isinstance(s, Scene) for s in scenes):
        raise FitError("scene: expected a phongfit Scene (or a list of them)")
    first = scenes[0].material.rho_d
    for i, s in enumerate(scenes):
        m = s.material
        amb = scenes[0].material.rho_a
        if isinstance(m.rho_a, Texture) != isinstance(amb, Texture) or (
                isinstance(amb, Texture) and (m.rho_a.shape != amb.shape or m.rho_a.wrap != amb.wrap)):
            what = lambda a: f"{a.shape} ({a.wrap})" if isinstance(a, Texture) else "a value"  # noqa: E731
            raise FitError(f"material.rho_a: scene {i}'s is {what(m.rho_a)}, scene 0's {what(amb)}: "
                           "a joint fit shares one rho_a")
        if not isinstance(m.rho_d, Texture):
            other = next((k for k in ("rho_s", "shininess") if isinstance(getattr(m, k), Texture)), None)
            if other is not None:
                raise FitError(f"material.{other}: a {other} texture is fitted beside a rho_d texture: "
                               "give rho_d as a texture too (a pf.Texture start)")
            raise FitError("material.rho_d: a joint textured fit needs the same rho_d texture in every scene")
        if m.rho_d.shape != first.shape or m.rho_d.wrap != first.wrap:
            raise FitError(f"material.rho_d: scene {i}'s texture is {m.rho_d.shape} ({m.rho_d.wrap}), scene 0's "
                           f"{first.shape} ({first.wrap}): a joint fit shares one texture")
        if s.supersample != 1:
            raise FitError(f"supersample: a textured fit takes one sample per pixel, got {s.supersample}")
        if "diffuse" not in s.components or not s.lights:
            raise FitError("material.rho_d: a texture is fitted through the diffuse term: the scene needs lights and the diffuse component")
    for name in ("rho_d", "rho_a"):
        tex = getattr(scenes[0].material, name)
        if isinstance(tex, Texture) and tex.channels not in (1, 3):
            raise FitError(f"material.{name}: a {tex.channels}-channel texture is not fitted (give 1, grey, or 3, RGB)")
    names = parse_free_names(("rho_a", "rho_d", "rho_s", "shininess") if free is None else free)
    bad = [n for n in names if n not in ("rho_a", "rho_d", "rho_s", "shininess")]
    if bad:
        raise FitError(f"free: {bad[0]}: a textured fit frees rho_a, rho_d (the texels), rho_s and shininess only")
    if "rho_d" not in names:
        raise FitError("free: a textured fit fits the rho_d texture: free needs rho_d")
    names = [n for n in names if n == "rho_d" or all(_TERM.get(n, "specular") in s.components for s in scenes)]
    if free is not None and len(names) != len(parse_free_names(free)):
        gone = sorted(set(parse_free_names(free)) - set(names))[0]
        raise FitError(f"free: {gone}: the scenes' components leave its term out")
    if solver != "varpro":
        raise FitError(f"solver: a textured fit uses variable projection (solver='varpro'), got {solver!r}")
    if progress is not None and not callable(progress):
        raise FitError(f"progress: expected a callable, got {type(progress).__name__}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise FitError(f"max_steps: expected an integer >= 1, got {max_steps!r}")
    return names


def _value_columns(free, fixed, A, S):
    """The free values' columns (rho_a on the ambient factor `A`, rho_s on the
    specular factor `S`, (N, 3) each: one for a grey value, one per channel for an
    RGB one), and their names and channels."""
    cols, names = [], []
    for name, basis in (("rho_a", A), ("rho_s", S)):
        if name not in free:
            continue
        if np.ndim(fixed[name]) == 0:
            cols.append(basis)
            names.append((name, None))
        else:
            for ch in range(3):
                z = np.zeros_like(basis)
                z[:, ch] = basis[:, ch]
                cols.append(z)
                names.append((name, ch))
    return cols, names


def _values(names, z):
    """The solved free values by name: a float, or [r, g, b] per channel."""
    values = {}
    for (name, ch), zj in zip(names, z):
        if ch is None:
            values[name] = float(zj)
        else:
            values.setdefault(name, [0.0, 0.0, 0.0])[ch] = float(zj)
    return values


def _fixed_values_image(free, fixed, A, S):
    """The image of the fixed (not free) rho_a and rho_s values, (N, 3), from their
    per-pixel bases A and S (a fixed texture is None in `fixed`: not here)."""
    out = np.zeros_like(A)
    for name, basis in (("rho_a", A), ("rho_s", S)):
        if name not in free and fixed.get(name) is not None:
            out = out + np.broadcast_to(np.asarray(fixed[name], np.float64), (3,)) * basis
    return out


class _View:
    """One scene's fitted pixels: factors, taps and target (host, float64)."""

    def __init__(self, scene, target, mask, dtype, saturation, what):
        tgt = check_target(scene, target, what)
        out, self.compile_seconds = _prepare.run_on_scene(_texture_program, scene, dtype)
        cosd, sw, logx, idx, wts, cov, tidx, twt = out[:8]
        back = np.argsort(np.asarray(group_order(scene.lights)))
        cosd, sw, logx = cosd[back], sw[back], logx[back]
        H, W = scene.camera.height, scene.camera.width
        K = idx.shape[-1]
        flip = lambda a, k: a[::-1].reshape(H * W, k)  # noqa: E731 -- raster order -> top row first
        cov_p = cov[::-1].reshape(H, W).astype(np.float64)
        used, self.counts = used_pixels(tgt, cov_p, mask, saturation, H, W)
        self.used = used
        sel = np.flatnonzero(used.ravel())
        q = flip(idx, K)[sel]
        w = flip(wts, K)[sel].astype(np.float64)
        L_a, L_d, L_s = (np.reshape([np.asarray(getattr(l, k), np.float64) for l in scene.lights], (-1, 3))
                         for k in ("L_a", "L_d", "L_s"))
        D = np.einsum("lnk,nk->ln", cosd[:, q].astype(np.float64), w)  # (L, n)
        self.D = D.T @ L_d  # (n, 3)
        self.A = np.broadcast_to(L_a.sum(0), self.D.shape).copy() if "ambient" in scene.components else np.zeros_like(self.D)
        self.specular = "specular" in scene.components
        self.sw = sw[:, q].astype(np.float64) * w  # (L, n, K)
        self.logx = logx[:, q].astype(np.float64)
        self.L_s = L_s
        self.taps = np.stack([a[::-1].ravel()[sel] for a in tidx], 1).astype(np.int64)  # (n, 4)
        self.weights = np.stack([a[::-1].ravel()[sel] for a in twt], 1).astype(np.float64)
        if len(out) > 8:  # a textured rho_a's taps
            self.taps_a = np.stack([a[::-1].ravel()[sel] for a in out[8]], 1).astype(np.int64)
            self.weights_a = np.stack([a[::-1].ravel()[sel] for a in out[9]], 1).astype(np.float64)
        rows = tgt.reshape(H * W, tgt.shape[2])[sel, :3].astype(np.float64)
        self.y = rows - np.asarray(scene.background, np.float64) * (1 - cov_p.ravel()[sel])[:, None]
        self.n = len(sel)

    def spec(self, s):
        """The specular factor at shininess s, (n, 3)."""
        if not self.specular:
            return np.zeros_like(self.D)
        with np.errstate(under="ignore"):
            lobe = np.sum(self.sw * np.exp(s * self.logx), -1)  # (L, n)
        return lobe.T @ self.L_s


class _Problem:
    """The stacked views, the texel normal equations factored per channel, and the
    exact linear solve at a shininess (`solve`)."""

    def __init__(self, views, start, fixed, free):
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        tex = start["rho_d"]
        self.h, self.w, C = tex.shape
        self.C = C  # texel channels: 3 (RGB), or 1 (grey: one texel value times every colour channel)
        Kt = self.h * self.w
        self.K = Kt
        cat = lambda f: np.concatenate([f(v) for v in views])  # noqa: E731
        self.views = views
        self.D, self.A, self.y = cat(lambda v: v.D), cat(lambda v: v.A), cat(lambda v: v.y)
        self.T, self.Wt = cat(lambda v: v.taps), cat(lambda v: v.weights)
        self.free, self.fixed = free, fixed
        t0 = np.asarray(tex.texels, np.float64).reshape(Kt, C)
        # The stencil: tap pair (a, b) of a pixel -> slot (dr, dc) of texel k_a.
        r, c = self.T // self.w, self.T % self.w
        slots, diag = [], np.zeros((Kt, C))
        vals = [[] for _ in range(C)]
        D2 = self.D**2 if C == 3 else np.sum(self.D**2, 1, keepdims=True)
        for a in range(4):
            for b in range(4):
                dr = _offset(r[:, b] - r[:, a], self.h)
                dc = _offset(c[:, b] - c[:, a], self.w)
                slots.append(self.T[:, a] * 9 + (dr + 1) * 3 + (dc + 1))
                ww = self.Wt[:, a] * self.Wt[:, b]
                for ch in range(C):
                    vals[ch].append(ww * D2[:, ch])
        keys = np.concatenate(slots)
        stencil = [np.bincount(keys, weights=np.concatenate(vals[ch]), minlength=9 * Kt).reshape(Kt, 9) for ch in range(C)]
        kk = np.arange(Kt)
        rows_k, cols_k = np.repeat(kk, 9), np.empty(9 * Kt, np.int64)
        for s_ in range(9):
            dr, dc = s_ // 3 - 1, s_ % 3 - 1
            cols_k[s_::9] = ((kk // self.w + dr) % self.h) * self.w + (kk % self.w + dc) % self.w
        mats = [sp.coo_matrix((st.ravel(), (rows_k, cols_k)), shape=(Kt, Kt)).tocsc() for st in stencil]
        for ch in range(C):
            diag[:, ch] = mats[ch].diagonal()
        touched = np.any(diag > 0, 1)
        med = np.array([np.median(diag[touched, ch]) if touched.any() else 0.0 for ch in range(C)])
        seen = np.all(diag >= DETERMINED * np.maximum(med, np.finfo(np.float64).tiny), 1) & touched
        self.diag = diag
        self.t0 = t0
        # Every texel some pixel touches is solved for (a barely seen one would
        # otherwise bias its neighbours); the undetermined ones are reset afterwards.
        F = np.flatnonzero(np.all(diag > 0, 1))
        self.F = F
        lam = self.lam = TIKHONOV * med
        # One factorisation per channel, shared by channels whose diffuse factors are
        # proportional (grey lights: A_c = beta_c^2 A_0), symmetric mode (SPD: no pivoting).
        self.which, self.scale, self.lus = [], [], []
        for ch in range(C):
            for j, (ref, _) in enumerate(self.lus):
                beta = np.sum(self.D[:, ch] * self.D[:, ref]) / max(np.sum(self.D[:, ref] ** 2), np.finfo(np.float64).tiny)
                if beta > 0 and np.max(np.abs(self.D[:, ch] - beta * self.D[:, ref])) <= 1e-12 * np.max(np.abs(self.D[:, ch])):
                    self.which.append(j)
                    self.scale.append(beta**2)
                    break
            else:
                M = mats[ch][F][:, F] + sp.identity(len(F), format="csc") * lam[ch]
                lu = splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                          options={"SymmetricMode": True}) if len(F) else None
                self.which.append(len(self.lus))
                self.scale.append(1.0)
                self.lus.append((ch, lu))
        # The diagonal of (J^T J)^-1 over F, estimated with PROBES random +-1 probes
        # (Hutchinson): a texel's variance inflation, diag(J^T J) diag((J^T J)^-1) >= 1,
        # says whether the views determine it or only a combination with its neighbours.
        rng = np.random.default_rng(0)
        probes = rng.choice(np.array([-1.0, 1.0]), size=(len(F), PROBES)) if len(F) else np.zeros((0, PROBES))
        self.inv_diag = np.zeros((len(F), C))
        inv_err = np.zeros((len(F), C))
        for j, (_, lu) in enumerate(self.lus):
            if lu is not None:
                each = probes * _lu_solve(lu, probes)  # (|F|, PROBES): one estimate per probe
                est = np.mean(each, 1)
                err = np.std(each, 1, ddof=1) / math.sqrt(PROBES)  # the estimate's own standard error
                del each
                for ch in range(C):
                    if self.which[ch] == j:
                        self.inv_diag[:, ch] = est / self.scale[ch]
                        inv_err[:, ch] = err / self.scale[ch]
        # Judged by the estimate plus two of its standard errors: a texel whose
        # estimate is noise (far below its floor of 1, even negative: the inverse's
        # off-diagonal entries in its row are huge) is not called determined.
        inflation = np.max(diag[F] * (self.inv_diag + 2 * inv_err), 1) if len(F) else np.zeros(0)
        self.determined = np.zeros(Kt, bool)
        self.determined[F] = seen[F] & (inflation <= MAX_INFLATION)
        self.reset = ~self.determined[F]
        # The texels held at their start: their share of the image is fixed.
        held = ~np.all(diag > 0, 1)[self.T]  # (N, 4)
        self.held_part = self.D * np.stack(
            [np.sum(self.Wt * held * t0[self.T, ch], 1) for ch in range(C)], 1)
        self.diag_F = diag[F]
        self.t0F = np.asfortranarray(t0[F])
        # The bilinear weights as a sparse (N, K) matrix: J = diag(D_c) Jw per channel.
        n = len(self.T)
        self.Jw = sp.csr_matrix((self.Wt.ravel(), (np.repeat(np.arange(n), 4), self.T.ravel())), shape=(n, Kt))
        self.JwT = self.Jw.T.tocsr()
        self._x0 = None

    def verdicts(self) -> dict:
        """{"rho_d": (determined (K,), the unit variance max([(J^T J)^-1]_kk, 1 / (J^T J)_kk)
        (K, C), inf off the solved texels)}: the standard error over sigma, squared."""
        unit = np.full((self.K, self.C), np.inf)
        unit[self.F] = np.maximum(self.inv_diag, 1 / self.diag_F)
        return {"rho_d": (self.determined, unit)}

    def solve_channels(self, rhs):
        """`A_c^-1 rhs[c]` for the texel channels (one call per factorisation)."""
        out = [None] * self.C
        for j, (_, lu) in enumerate(self.lus):
            chans = [ch for ch in range(self.C) if self.which[ch] == j]
            if lu is None:
                for ch in chans:
                    out[ch] = np.zeros_like(rhs[ch])
                continue
            sol = _lu_solve(lu, np.column_stack([rhs[ch] for ch in chans]))
            off = 0
            for ch in chans:
                k = rhs[ch].shape[1] if rhs[ch].ndim == 2 else 1
                out[ch] = sol[:, off : off + k].reshape(rhs[ch].shape) / self.scale[ch]
                off += k
        return out

    def solve_channel(self, ch, rhs):
        """`A_ch^-1 rhs` for one texel channel (its factorisation must exist)."""
        return _lu_solve(self.lus[self.which[ch]][1], rhs) / self.scale[ch]

    def jt(self, x):
        """J^T x over the solved texels, one `(|F|, k)` array per texel channel, for
        x `(N, 3, k)` per-pixel, per-colour values (a grey texel sums the colours)."""
        dx = self.D[:, :, None] * x
        if self.C == 1:
            return [(self.JwT @ dx.sum(1))[self.F]]
        return [(self.JwT @ dx[:, ch])[self.F] for ch in range(3)]

    def texel_image(self, t):
        """The texture's share of the image, (N, 3), for full texels t (K, 3)."""
        return self.D * (self.Jw @ t)

    def columns(self, S):
        """The free values' columns, (N, 3) each, and their names and channels."""
        return _value_columns(self.free, self.fixed, self.A, S)

    def solve(self, s, full=True):
        """The exact linear solve at shininess s: `(rss, texels (K, 3), values, (Schur
        complement, its unknowns), residual (N, 3))`; the texels below the threshold
        back at their start values (the RSS is that of the joint solve)."""
        S = np.zeros_like(self.D) if s is None else np.concatenate([v.spec(s) for v in self.views])
        s_dependent = "rho_s" not in self.free and s is not None
        if self._x0 is not None and not s_dependent:
            target = self._x0[3]
        else:
            target = self.y - self.held_part
            target = target - _fixed_values_image(self.free, self.fixed, self.A, S)
        cols, names = self.columns(S)
        m = len(cols)
        E = np.array([[np.sum(a * b) for b in cols] for a in cols]).reshape(m, m)
        hvec = np.array([np.sum(a * target) for a in cols])
        h0 = hvec.copy()
        # The target's own solve does not change with s when no fixed term does: kept.
        rhs = self.jt(np.stack(cols, -1) if m else np.zeros(target.shape + (0,)))
        if self._x0 is None or s_dependent:
            g = [x[:, 0] + self.lam[ch] * self.t0F[:, ch] for ch, x in enumerate(self.jt(target[:, :, None]))]  # Tikhonov: towards the start
            sols = self.solve_channels([np.column_stack([gc, rc]) for gc, rc in zip(g, rhs)])
            if not s_dependent:
                self._x0 = ([x[:, :1] for x in sols], g, float(np.sum(target * target)), target)
        else:
            x0, g = self._x0[:2]
            sols = [np.column_stack([x, y]) for x, y in zip(x0, self.solve_channels(rhs))]
        rhs = [np.column_stack([gc, rc]) for gc, rc in zip(g, rhs)]
        X = list(zip(rhs, sols))
        if m:
            for rh, sol in X:
                E = E - rh[:, 1:].T @ sol[:, 1:]
                hvec = hvec - rh[:, 1:].T @ sol[:, 0]
        z = _nnls(E, hvec) if m else np.zeros(0)
        tF = [sol[:, 0] - sol[:, 1:] @ z for _, sol in X]
        if not full:
            # The least RSS from the normal equations, ||y||^2 - g.t - h.z (the
            # profile over s: no pass of the texels over the pixels; float64).
            yy = self._x0[2] if self._x0 is not None and not s_dependent else float(np.sum(target * target))
            gt = sum((rh[:, 0] - self.lam[ch] * self.t0F[:, ch]) @ tF[ch] for ch, (rh, _) in enumerate(X))
            return float(yy - gt - h0 @ z)
        t = self.t0.copy()
        for ch in range(self.C):
            t[self.F, ch] = tF[ch]
        final = t.copy()
        final[self.F[self.reset]] = self.t0[self.F[self.reset]]
        pred = self.texel_image(t) + sum((zj * cj for zj, cj in zip(z, cols)), np.zeros_like(self.D))
        pred = pred + _fixed_values_image(self.free, self.fixed, self.A, S)
        res = pred - self.y
        values = _values(names, z)
        # (res: of the joint least-squares texels, as the profile over s needs; the
        # residual of the reported texels adds the reset ones' change.)
        return float(np.sum(res * res)), final, values, (E, names), res + self.texel_image(final - t)


def _lu_solve(lu, b):
    """`lu.solve(b)`, SOLVE_COLUMNS columns at a time (at 54k texels 32 columns take
    0.32 s one at a time, 0.14 s eight at a time, 0.18 s all at once)."""
    if b.ndim == 1 or b.shape[1] <= SOLVE_COLUMNS:
        return lu.solve(b)
    return np.column_stack([lu.solve(b[:, i : i + SOLVE_COLUMNS]) for i in range(0, b.shape[1], SOLVE_COLUMNS)])


def _offset(d, size):
    """A tap pair's index difference as -1, 0 or 1 (across the wrap of `repeat`)."""
    d = np.where(d > 1, d - size, d)
    return np.where(d < -1, d + size, d)


def _nnls(G, b):
    """argmin_{x >= 0} x^T G x - 2 b^T x for a few unknowns, by every active set."""
    m = len(b)
    best, best_obj = np.zeros(m), 0.0
    for mask in range(1, 2**m):
        on = np.array([(mask >> i) & 1 for i in range(m)], bool)
        try:
            x_on = np.linalg.solve(G[np.ix_(on, on)], b[on])
        except np.linalg.LinAlgError:
            continue
        if not np.all(np.isfinite(x_on)) or np.any(x_on < 0):
            continue
        x = np.zeros(m)
        x[on] = x_on
        obj = x @ G @ x - 2 * b @ x
        if obj < best_obj:
            best, best_obj = x, obj
    return best


class _Block:
    """One textured linear parameter (`rho_d`, a textured `rho_a`): its start texels,
    the fitted pixels' taps into it and the factor each tap's weight multiplies."""

    def __init__(self, name, texture, taps_, weights, factor):
        self.name, self.wrap = name, texture.wrap
        self.h, self.w, self.C = texture.shape
        self.K = self.h * self.w
        self.t0 = np.asarray(texture.texels, np.float64).reshape(self.K, self.C)
        self.taps, self.weights, self.factor = taps_, weights, factor  # (N, 4), (N, 4), (N, 3)


class _Linear:
    """The joint exact linear solve of several textured parameters (`rho_d`, and a
    free textured `rho_a`), the free values by Schur complement, and an optional
    smoothness prior: the general form of `_Problem` (module docstring, "A textured
    rho_a" and "The smoothness prior")."""

    def __init__(self, views, blocks, fixed, free, offset, smoothness):
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        self.views, self.blocks, self.fixed, self.free = views, blocks, fixed, free
        self.names = [b.name for b in blocks]
        cat = lambda f: np.concatenate([f(v) for v in views])  # noqa: E731
        self.D, self.A, self.y = cat(lambda v: v.D), cat(lambda v: v.A), cat(lambda v: v.y) - offset
        N = self.N = len(self.y)
        # The unknowns: block b's texel channel tc at column off[b] + tc K_b + k.
        self.off = np.cumsum([0] + [b.K * b.C for b in blocks])
        n = self.n = int(self.off[-1])
        rows, cols, vals = [], [], []
        for c in range(3):
            for b, o in zip(blocks, self.off):
                tc = c if b.C == 3 else 0
                rows.append(np.repeat(c * N + np.arange(N), 4))
                cols.append((o + tc * b.K + b.taps).ravel())
                vals.append((b.weights * b.factor[:, c : c + 1]).ravel())
        # J: the stacked colour channels' rows (3N, n); J^T J its normal matrix.
        self.J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * N, n))
        self.JT = self.J.T.tocsr()
        NJ = (self.JT @ self.J).tocsc()
        diag = NJ.diagonal()
        # Independent groups of unknowns: one per colour channel when every block is
        # RGB, else one (a grey texel couples the channels).
        col_c = [np.concatenate([o + c * b.K + np.arange(b.K) for b, o in zip(blocks, self.off)]) for c in range(3)]
        self.groups = col_c if all(b.C == 3 for b in blocks) else [np.arange(n)]
        tiny = np.finfo(np.float64).tiny
        med = np.zeros(n)  # each column's block-and-channel median diagonal (over touched texels)
        for b, o in zip(blocks, self.off):
            for tc in range(b.C):
                sl = slice(o + tc * b.K, o + (tc + 1) * b.K)
                d = diag[sl]
                med[sl] = np.median(d[d > 0]) if np.any(d > 0) else 0.0
        self.diag, self.med = diag, med
        self.lam = TIKHONOV * med
        seen = (diag > 0) & (diag >= DETERMINED * np.maximum(med, tiny))
        # The unknowns solved from the data: the texels some pixel touches in every
        # channel (as `_Problem`), each block's with one set of random +-1 probes
        # (drawn as `_Problem` draws them: the same verdicts for a rho_d alone).
        rng = np.random.default_rng(0)
        touched = np.zeros(n, bool)
        probe_of = np.zeros((n, PROBES))
        for b, o in zip(blocks, self.off):
            Fb = np.flatnonzero(np.all(diag[o : o + b.K * b.C].reshape(b.C, b.K) > 0, 0))
            pb = rng.choice(np.array([-1.0, 1.0]), size=(len(Fb), PROBES))
            for tc in range(b.C):
                touched[o + tc * b.K + Fb] = True
                probe_of[o + tc * b.K + Fb] = pb
        # The data's own factorisations over them, and each unknown's variance
        # inflation from them (Hutchinson, as `_Problem`).
        # Channels whose factors (every block's) are proportional, beta times an
        # earlier channel's (white lights), have beta^2 times its matrices: they share
        # its factorisations (as `_Problem`'s channels do).
        self.share = [None] * len(self.groups)  # (earlier group, beta^2) or None
        if len(self.groups) == 3:
            fac = [np.concatenate([b.factor[:, c] for b in blocks]) for c in range(3)]
            for c in range(1, 3):
                for j in range(c):
                    if self.share[j] is not None:
                        continue
                    beta = np.sum(fac[c] * fac[j]) / max(np.sum(fac[j] ** 2), tiny)
                    if beta > 0 and np.max(np.abs(fac[c] - beta * fac[j])) <= 1e-12 * np.max(np.abs(fac[c])) and \
                            (smoothness is None or np.all(med[self.groups[j]] > 0)):
                        self.share[c] = (j, beta**2)
                        break
        self.inv_diag = np.zeros(n)
        inflation = np.full(n, np.inf)
        data_lus, inv_err = [], {}
        for i, g in enumerate(self.groups):
            F = g[touched[g]]
            if self.share[i] is not None:
                j, scale = self.share[i]
                data_lus.append((F, data_lus[j][1], scale))
                if j not in inv_err:  # (no texel touched)
                    continue
                est, err = self.inv_diag[data_lus[j][0]] / scale, inv_err[j] / scale
            else:
                lu = _spd_lu(splu, NJ[F][:, F] + sp.diags(self.lam[F]).tocsc()) if len(F) else None
                data_lus.append((F, lu, 1.0))
                if lu is None:
                    continue
                probes = probe_of[F]
                each = probes * _lu_solve(lu, probes)
                est, err = np.mean(each, 1), np.std(each, 1, ddof=1) / math.sqrt(PROBES)
            inv_err[i] = err
            self.inv_diag[F] = est
            inflation[F] = diag[F] * (est + 2 * err)
        ok = seen & (inflation <= MAX_INFLATION)
        # A texel is determined when every channel of it is.
        self.determined = []
        for b, o in zip(blocks, self.off):
            self.determined.append(np.all(ok[o : o + b.K * b.C].reshape(b.C, b.K), 0))
        det_col = np.concatenate([np.tile(d, b.C) for d, b in zip(self.determined, blocks)])
        self.det_col = det_col
        self.smoothness = smoothness
        self.prior = None  # (the prior's matrix P: its penalty is x^T P x)
        if smoothness is None:
            self.lus = data_lus
        else:
            # The prior: lam_b sum_edges (t_i - t_j)^2 per block and texel channel, lam_b
            # `smoothness` times that channel's median data diagonal; every texel solved.
            P = sp.block_diag([sp.kron(sp.identity(b.C), laplacian(b.h, b.w, b.wrap)) for b in blocks]).tocsr()
            P = sp.diags(smoothness * med) @ P  # (the row scale: per block and channel, so symmetric)
            self.prior = P
            # (a block or channel no pixel touches has med 0: its prior is 0, and the
            # unit Tikhonov below holds it at its start)
            M = (NJ + P).tocsc()
            self.lus = []
            for i, g in enumerate(self.groups):
                if self.share[i] is not None:
                    j, scale = self.share[i]
                    self.lus.append((g, self.lus[j][1], scale))
                    continue
                lam_g = np.where(med[g] > 0, self.lam[g], 1.0)
                self.lus.append((g, _spd_lu(splu, M[g][:, g] + sp.diags(lam_g).tocsc()), 1.0))
            self.lam = np.where(med > 0, self.lam, 1.0)
        self.S_cols = np.concatenate([F for F, _, _ in self.lus]) if self.lus else np.zeros(0, np.int64)
        self.x0 = np.concatenate([b.t0.T.ravel() for b in blocks])  # column order: tc-major per block
        solved = np.zeros(n, bool)
        solved[self.S_cols] = True
        held = self.x0 * ~solved
        self.held_part = _unstack(self.J @ held, N)
        self._x0 = None

    def verdicts(self) -> dict:
        """As `_Problem.verdicts`, per block: {name: (determined (K,), unit variance (K, C))}."""
        out = {}
        for i, b in enumerate(self.blocks):
            inv, diag = self.texels(self.inv_diag, i), self.texels(self.diag, i)
            with np.errstate(divide="ignore"):
                out[b.name] = (self.determined[i], np.where(diag > 0, np.maximum(inv, 1 / np.where(diag > 0, diag, 1.0)),
                                                            np.inf))
        return out

    def solve_groups(self, rhs):
        """`M^-1 rhs` over the solved unknowns, rhs (n, k) (only the solved rows read)."""
        out = np.zeros(rhs.shape)
        for F, lu, scale in self.lus:
            if lu is not None and len(F):
                out[F] = _lu_solve(lu, rhs[F]).reshape(out[F].shape) / scale
        return out

    def jt(self, x):
        """J^T x for per-pixel, per-colour x (N, 3) or (N, 3, k): (n,) or (n, k)."""
        flat = np.moveaxis(x, 1, 0).reshape((3 * self.N,) + x.shape[2:])
        return self.JT @ flat

    def columns(self, S):
        """The free values' columns, (N, 3) each, and their names and channels."""
        return _value_columns(self.free, self.fixed, self.A, S)

    def solve(self, s, full=True):
        """As `_Problem.solve`: `(rss, texels (n,), values, (Schur complement, its
        unknowns), residual (N, 3))`, the texels in the column order; without the
        prior the undetermined ones back at their start; `full=False`: the profile
        objective (the data's RSS, plus the prior's penalty when there is one)."""
        S = np.zeros_like(self.D) if s is None else np.concatenate([v.spec(s) for v in self.views])
        s_dependent = "rho_s" not in self.free and s is not None
        mask = np.zeros(self.n, bool)
        mask[self.S_cols] = True
        if self._x0 is not None and not s_dependent:
            target = self._x0[3]
        else:
            target = self.y - self.held_part
            target = target - _fixed_values_image(self.free, self.fixed, self.A, S)
        cols, names = self.columns(S)
        m = len(cols)
        E = np.array([[np.sum(a * b) for b in cols] for a in cols]).reshape(m, m)
        hvec = np.array([np.sum(a * target) for a in cols])
        h0 = hvec.copy()
        R = self.jt(np.stack(cols, -1)) * mask[:, None] if m else np.zeros((self.n, 0))
        if self._x0 is None or s_dependent:
            g = self.jt(target) * mask
            g_t = g + self.lam * self.x0 * mask  # Tikhonov: towards the start
            x_t = self.solve_groups(g_t[:, None])[:, 0]
            if not s_dependent:
                self._x0 = (x_t, g, float(np.sum(target * target)), target)
        else:
            x_t, g = self._x0[:2]
        X = self.solve_groups(R) if m else np.zeros((self.n, 0))
        if m:
            E = E - R.T @ X
            hvec = hvec - R.T @ x_t
        z = _nnls(E, hvec) if m else np.zeros(0)
        x = x_t - X @ z
        if not full:
            yy = self._x0[2] if self._x0 is not None and not s_dependent else float(np.sum(target * target))
            return float(yy - g @ x - h0 @ z)
        t = self.x0.copy()
        t[mask] = x[mask]
        final = t.copy()
        if self.smoothness is None:
            final[~self.det_col] = self.x0[~self.det_col]
        pred = _unstack(self.J @ t, self.N) + sum((zj * cj for zj, cj in zip(z, cols)), np.zeros_like(self.D))
        pred = pred + _fixed_values_image(self.free, self.fixed, self.A, S)
        res = pred - self.y
        values = _values(names, z)
        return float(np.sum(res * res)), final, values, (E, names), res + _unstack(self.J @ (final - t), self.N)

    def texels(self, x, i):
        """Block i's texels (K, C) from the unknowns x (n,)."""
        b, o = self.blocks[i], self.off[i]
        return x[o : o + b.K * b.C].reshape(b.C, b.K).T


def _unstack(v, N):
    """(3N,) stacked colour channels -> (N, 3)."""
    return v.reshape(3, N).T


def _spd_lu(splu, M):
    return splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def linear_problem(views, start, names, smoothness):
    """The normal equations of the textured linear parameters beside textured `rho_s` /
    `shininess` (`_texshine`): `_Problem` (rho_d) or, with a free rho_a texture or the
    smoothness prior, `_Linear` over rho_d's and rho_a's texels (no free values: the
    caller eliminates them; a fixed rho_a is the caller's too)."""
    if not (isinstance(start["rho_a"], Texture) and "rho_a" in names) and smoothness is None:
        return _Problem(views, start, {}, [])
    cat = lambda f: np.concatenate([f(v) for v in views])  # noqa: E731
    blocks = [_Block("rho_d", start["rho_d"], cat(lambda v: v.taps), cat(lambda v: v.weights), cat(lambda v: v.D))]
    if isinstance(start["rho_a"], Texture) and "rho_a" in names:
        blocks.append(_Block("rho_a", start["rho_a"], cat(lambda v: v.taps_a), cat(lambda v: v.weights_a), cat(lambda v: v.A)))
    return _Linear(views, blocks, {}, [], np.zeros((sum(v.n for v in views), 3)), smoothness)


def check_smoothness(value):
    """`texture_smoothness`: None (no prior) or a finite number > 0 (one line otherwise)."""
    if value is None:
        return None
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not math.isfinite(float(value)) or float(value) <= 0:
        raise FitError(f"texture_smoothness: expected a finite number > 0 (or None: no prior), got {value!r}")
    return float(value)


def fit_textured(scenes, targets, masks, *, free, solver, dtype, truth, max_steps, rtol, atol, saturation, progress,
                 texture_smoothness=None):
    """`fit` of scenes whose `rho_d` is a texture (see the module docstring); `truth`:
    the result's errors against it (`_textruth`)."""
    from . import _textruth

    if not all(isinstance(s, Scene) for s in scenes):
        raise FitError("scene: expected a phongfit Scene (or a list of them)")
    known = _textruth.NAMES + ("normal_map",)
    truth = _textruth.check(truth, scenes, known)
    result = _fit_textured(scenes, targets, masks, free=free, solver=solver, dtype=dtype, max_steps=max_steps, rtol=rtol,
                           atol=atol, saturation=saturation, progress=progress, texture_smoothness=texture_smoothness)
    return _textruth.apply(result, truth)


def _fit_textured(scenes, targets, masks, *, free, solver, dtype, max_steps, rtol, atol, saturation, progress,
                  texture_smoothness=None):
    from scipy.optimize import minimize_scalar

    from .._prepare import check_dtype
    from .._scene import SceneError
    from ._texnormal import fit_normal_map, split_free

    smoothness = check_smoothness(texture_smoothness)
    rest, wants_map = split_free(free)  # (the mesh's normal map too: `_texnormal`)
    if wants_map and rest is not None and "rho_d" not in rest:
        raise FitError("free: a textured fit fits the rho_d texture: free needs rho_d (beside normal_map)")
    names = _check(scenes, rest if wants_map else free, solver, progress, max_steps)
    check_tolerances(rtol, atol)
    try:
        dt = check_dtype(dtype)
    except SceneError as err:
        raise FitError(str(err)) from None
    if len(targets) != len(scenes):
        raise FitError(f"target: {len(scenes)} scene(s) but {len(targets)} target(s)")
    if wants_map:  # rounds of the material (this function, the map held) and the map

        def fit_material(views):
            return _fit_textured(views, targets, masks, free=rest, solver=solver, dtype=dt, max_steps=max_steps,
                                 rtol=rtol, atol=atol, saturation=saturation, progress=None,
                                 texture_smoothness=texture_smoothness)

        return fit_normal_map(scenes, targets, masks, fit_material=fit_material, dtype=dt, max_steps=max_steps,
                              rtol=rtol, atol=atol, saturation=saturation, history=History(progress),
                              smoothness=smoothness)
    if any(isinstance(getattr(s.material, k), Texture) for s in scenes for k in ("rho_s", "shininess")):
        from ._texshine import fit_specular_textures  # textured rho_s / shininess: a joint LM

        return fit_specular_textures(scenes, targets, masks, names, dt=dt, max_steps=max_steps, saturation=saturation,
                                     diffuse_problem=linear_problem, rtol=rtol, atol=atol, history=History(progress),
                                     smoothness=smoothness)
    m0 = scenes[0].material
    start = {"rho_a": m0.rho_a, "rho_d": m0.rho_d, "rho_s": m0.rho_s, "shininess": m0.shininess}
    fixed = {k: (np.asarray(v, np.float64) if not isinstance(v, Texture) else None) for k, v in start.items()}
    fixed = {k: (float(v) if v is not None and v.ndim == 0 else v) for k, v in fixed.items()}
    t0 = time.perf_counter()
    whats = ["target"] if len(scenes) == 1 else [f"target[{i}]" for i in range(len(scenes))]
    views = [_View(sc, tg, mk, dt, saturation, w) for sc, tg, mk, w in zip(scenes, targets, masks, whats)]
    for w, v in zip(whats, views):
        if v.n == 0:
            raise FitError(f"{w}: no pixel is left to fit ({v.counts})")
    compile_seconds = sum(v.compile_seconds for v in views)
    raster_seconds = time.perf_counter() - t0 - compile_seconds
    ts = time.perf_counter()
    values_free = [n for n in names if n not in ("rho_d", "shininess") and not isinstance(start[n], Texture)]
    ambient_texture = isinstance(start["rho_a"], Texture)
    if ambient_texture or smoothness is not None:
        cat = lambda f: np.concatenate([f(v) for v in views])  # noqa: E731
        blocks = [_Block("rho_d", start["rho_d"], cat(lambda v: v.taps), cat(lambda v: v.weights), cat(lambda v: v.D))]
        offset = np.zeros((sum(v.n for v in views), 3))
        if ambient_texture:
            amb = _Block("rho_a", start["rho_a"], cat(lambda v: v.taps_a), cat(lambda v: v.weights_a), cat(lambda v: v.A))
            if "rho_a" in names:
                blocks.append(amb)
            else:  # a fixed rho_a texture: its share of the image is subtracted
                t = amb.t0 if amb.C == 3 else np.repeat(amb.t0, 3, 1)
                offset = amb.factor * np.einsum("na,nac->nc", amb.weights, t[amb.taps])
        prob = _Linear(views, blocks, fixed, values_free, offset, smoothness)
    else:
        prob = _Problem(views, start, fixed, values_free)
    s_free = "shininess" in names
    any_spec = any(v.specular for v in views)
    history = History(progress)

    def rss_u(u):
        rss = prob.solve(math.exp(u) if any_spec else None, full=False)
        history.append({"t": time.perf_counter() - ts, "rmse": math.sqrt(max(rss, 0) / (3 * len(prob.y))),
                        "shininess": math.exp(u)})
        return rss

    converged, reason = True, "the solver met its tolerances"
    iterations = 1
    if s_free and any_spec:
        lo, hi = math.log(SCAN_RANGE[0]), math.log(SCAN_RANGE[1])
        grid = np.linspace(lo, hi, SCAN_POINTS)
        scan = np.array([rss_u(u) for u in grid])
        j = int(np.argmin(scan))
        a = grid[max(j - 1, 0)] if j > 0 else math.log(S_BOUNDS[0])
        b = grid[min(j + 1, len(grid) - 1)] if j < len(grid) - 1 else math.log(S_BOUNDS[1])
        xatol = max(atol if atol is not None else 0.0, (rtol if rtol is not None else 1e-6), 1e-9)
        res = minimize_scalar(rss_u, bounds=(a, b), method="bounded", options={"xatol": xatol, "maxiter": int(max_steps)})
        u = float(res.x)
        iterations = int(res.nfev)
        if not res.success:
            converged, reason = False, f"the maximum number of steps was reached (max_steps={max_steps})"
        elif min(u - math.log(S_BOUNDS[0]), math.log(S_BOUNDS[1]) - u) < 10 * xatol:
            converged, reason = False, f"shininess at the bound of its range [{S_BOUNDS[0]:g}, {S_BOUNDS[1]:g}]"
        s = math.exp(u)
    else:
        s = float(fixed["shininess"])
        u = math.log(s)
    rss, t, values, (schur, znames), res = prob.solve(s if any_spec else None)
    rss_reported = float(np.sum(res * res))
    fit_seconds = time.perf_counter() - ts
    n_values = 3 * len(prob.y)
    # Per fitted texture: (its block, determined (K,), final texels (K, C), unit variance (K, C)).
    verdicts = prob.verdicts()
    if isinstance(prob, _Linear):
        fitted = [(b, *verdicts[b.name][:1], prob.texels(t, i), verdicts[b.name][1]) for i, b in enumerate(prob.blocks)]
    else:
        fitted = [(_Block("rho_d", start["rho_d"], None, None, None), *verdicts["rho_d"][:1], t, verdicts["rho_d"][1])]
    p = sum(b.C * int(det.sum()) for b, det, *_ in fitted) + len(znames) + int(s_free)
    sigma2 = rss / max(n_values - p, 1)
    if not np.isfinite(rss):
        converged, reason = False, "a value is not finite"
    # Standard errors (see the module docstring).
    se = {}
    for b, det, _, unit in fitted:
        se_tex = np.full((b.K, b.C), np.inf)
        se_tex[det] = np.sqrt(sigma2 * unit[det])
        se[b.name] = se_tex.reshape(b.h, b.w, b.C)
    if znames:
        try:
            cov = sigma2 * np.linalg.inv(schur)
            d = np.sqrt(np.maximum(np.diagonal(cov), 0))
        except np.linalg.LinAlgError:
            d = np.full(len(znames), np.inf)
        for (name, ch), e in zip(znames, d):
            if ch is None:
                se[name] = float(e)
            else:
                se.setdefault(name, [0.0, 0.0, 0.0])[ch] = float(e)
    if s_free and any_spec:
        hstep = 1e-3
        mid = prob.solve(s, full=False)
        curv = (prob.solve(math.exp(u + hstep), full=False) - 2 * mid + prob.solve(math.exp(u - hstep), full=False)) / hstep**2
        se["shininess"] = s * math.sqrt(2 * sigma2 / curv) if curv > 0 else math.inf
    material = {k: fixed[k] for k in start}
    material.update(values)
    material["shininess"] = s
    textures, warnings = {}, []
    for b, det, tex, *_ in fitted:
        solved = det if smoothness is None else np.ones(b.K, bool)
        negative = int(np.count_nonzero(tex[solved] < 0))
        material[b.name] = np.maximum(tex, 0).reshape(b.h, b.w, b.C)
        undetermined = ~det.reshape(b.h, b.w)
        n_und = int(undetermined.sum())
        if n_und:
            what = ("filled from their neighbours by the smoothness prior" if smoothness is not None
                    else "kept at their start values")
            warnings.append(f"{b.name}: {n_und} of {b.K} texels are not determined by the views "
                            f"({what}; result.textures['{b.name}']['undetermined_map'])")
        if negative:
            warnings.append(f"{b.name}: {negative} fitted texels came out below 0 and are clipped to 0")
        info = {
            "shape": [b.h, b.w, b.C],
            "wrap": b.wrap,
            "determined": int(det.sum()),
            "undetermined": n_und,
            "undetermined_map": undetermined,
            "threshold": DETERMINED,
            "tikhonov": TIKHONOV,
            "clipped": negative,
        }
        if smoothness is not None:
            info["smoothness"] = smoothness
            info["filled"] = n_und  # (every undetermined texel: the prior solves them all)
        textures[b.name] = info
    if ambient_texture and "rho_a" not in names:
        material["rho_a"] = np.asarray(start["rho_a"].texels, np.float64)
    material = {k: (v.tolist() if isinstance(v, np.ndarray) and v.ndim == 1 else v) for k, v in material.items()}
    sizes = [v.n for v in views]
    offs = np.cumsum([0] + sizes)
    pred = res + prob.y + (offset if isinstance(prob, _Linear) else 0.0)

    def model_fn(i):
        def image():
            v = views[i]
            out = np.full(v.used.shape + (3,), np.nan)
            bg = np.asarray(scenes[i].background, np.float64)
            cov = 1.0  # every fitted pixel is covered (one sample per pixel)
            out[v.used] = pred[offs[i] : offs[i + 1]] + bg * (1 - cov)
            return out

        return image

    start_material = {k: (v.texels if isinstance(v, Texture) else jsonable(np.asarray(v, np.float64))) for k, v in start.items()}
    return FitResult(
        material=material,
        converged=bool(converged),
        reason=reason,
        iterations=iterations,
        fit_seconds=fit_seconds,
        compile_seconds=compile_seconds,
        raster_seconds=raster_seconds,
        rmse=math.sqrt(rss_reported / n_values),
        history=history,
        history_timing="measured",
        standard_errors=se,
        warnings=warnings,
        pixels=[v.counts for v in views],
        solver="varpro",
        free=list(names),
        dtype=str(np.dtype(dt)),
        start=start_material,
        textures=textures,
        _model=[model_fn(i) for i in range(len(views))],
        _scene=scenes[0],
        _scenes=list(scenes),
    )


__all__ = ["DETERMINED", "SCAN_POINTS", "TIKHONOV", "check_smoothness", "fit_textured", "is_texture_fit"]
