r"""Fitting a mesh's tangent-space normal map beside its material: the map's texels
and the textures alternate, each solved given the other.

`pf.fit(..., free=[..., "normal_map"])` comes here (through `_textured.fit_textured`)
when the scenes' mesh carries a `normal_map` texture: its texels are fitted at its
resolution (give a flat start, `pf.Texture(np.tile([0, 0, 1], (h, w, 1)))`, of the
size you want), beside the material textures `_textured` and `_texshine` fit
(docs/textures.md, "Fitting a normal map").

**The unknowns.** Texel $j$ of the map is $t_j = (a_j, b_j, 1) / \|(a_j, b_j, 1)\|$:
two unknowns a texel, a unit normal on the surface's side ($z > 0$), no scale to
drift (the renderer normalises after the bilinear lookup, so a texel's length
would otherwise matter only relative to its neighbours'). A start map is taken to
this form ($a = x / z$, $b = y / z$): its texels must have $z > 0$. $(a, b)$ stays
inside the disc of radius `MAX_TILT` (a normal leans at most atan 2 = 63.4 degrees
from the surface's: beyond it, a texel seen at a grazing angle or shadowed wanders
off and its neighbours fit around it).

**The model** is the renderer's (`_texturing`): at a shading point $q$ (a pixel for
Phong, a vertex for Gouraud, the provoking vertex for flat) the map is sampled,
$m_q = \sum_k \omega_{qk} t_{j_{qk}}$ (`_texture.taps`), the normal is
$\mathrm{normalize}(m_x t + m_y b + m_z n)$, and the diffuse and specular factors
$D_q(m_q)$, $S_q(m_q)$ (3 colours each) are computed there; a pixel gathers them
(`pixel_map`) and multiplies the reflectances sampled at its fragment:
$I_{pc} = \sum_i \pi_{pi} [\rho_d(p)_c D_{q_i c} + \rho_s(p)_c S_{q_i c}] + \text{ambient}$.
One compiled program per view (`_terms`) returns the image and the derivatives
$\partial D_q / \partial m_q$, $\partial S_q / \partial m_q$ (three forward-mode
products: $D_q$ depends on $m_q$ only), so the Jacobian in the texels' $(a, b)$ is
assembled exactly and sparsely on the host (a pixel touches the 4 taps of each of
its points).

**The rounds.** From the start map: (1) the material is fitted given the map,
exactly as without one (`_textured.fit_textured`: varpro, the specular LM, the
priors); (2) the map is fitted given the material, by up to `MAP_STEPS`
Levenberg-Marquardt steps (the damped Gauss-Newton system, a 9-point stencil of
2 x 2 blocks, factored by SuperLU; a step only when it lowers the RSS, judged on the
image before its Jacobian is assembled; each texel's $(a, b)$ moves
at most `MAX_STEP`, and a texel on the tilt bound whose descent points out of it
stays there for the step). Both lower the RSS, so the rounds do; they stop
when a round lowers it by less than `rtol` (default `RTOL`) of itself, when it is
below `RSS_FLOOR` of the targets' sum of squares, or after `max_steps` rounds.
Alternation, not a joint solve: at 256^2 textures the joint system of the map and
the `rho_d` texels would be factored at every step (`_texshine`, "Cost"); the price
is linear convergence where the albedo and the normal trade off (few lights).

**Undetermined texels** (no view sees them, one light only, grazing angles): a
texel's 2 x 2 block of $J^T J$ (at the fitted material, in the texel's own tangent
plane; when the map and the rho_d texture have one size, with the same texel's
albedo taken out, the Schur complement: at a grazing angle a tilt and the albedo
trade off) has its smaller eigenvalue below `DETERMINED` times the `QUANTILE`
quantile of that eigenvalue over the touched texels; the rho_d texel of an
undetermined normal is then undetermined too. (No test against the neighbours'
texels.) A texel no view sees keeps its start. The others move, with
a pull towards the start of `PULL` times the quantile of the map's diagonal in the
objective, so that a direction no view constrains stays where it started. They
are not set back to the start at the end, as the material textures' undetermined
texels are: such a texel still shades the pixels it is seen in, and its
neighbours would fit around the reset value (a 16 x 32 uv sphere seen by 4
cameras x 3 lights at 96^2, 32^2 textures, before the albedo entered the verdict:
rho_d 1.0e-4 relative RMS as here, 2.2e-2 with the undetermined held at the
start). **Standard errors:** the angle of each determined
texel's normal, $\sigma / \sqrt{\lambda_{\min}}$ radians with $\sigma^2 =
\mathrm{RSS} / (n - p)$ and $\lambda_{\min}$ the verdict's (its own albedo free, its neighbours
and the rest of the material known: a lower bound);
`inf` for the undetermined.

**The smoothness prior** (`texture_smoothness=lam`, as `_textured`'s on the rho_d
texels): the map steps' objective adds $\lambda_m \sum_{(i,j)} \lVert \theta_i -
\theta_j \rVert^2$ over the map's 4-neighbour texel edges (their $(a, b)$), and the
rho_d texels' $\lambda_c \sum_{(i,j)} (x_{ic} - x_{jc})^2$ that the material fit
adds; $\lambda_m$ is `lam` times the median touched diagonal of the map's $J^T J$,
$\lambda_c$ that of each rho_d channel (`_Map.set_prior`, at the start of each
round's steps). The texels no view determines are then filled from their
neighbours (counted as `filled`); which they are is still decided from the data
alone.
"""

import dataclasses
import hashlib
import math
import time

import numpy as np

from .. import _prepare
from .._prepare import FrameProgram
from .._scene import Material
from .._texture import Texture, taps
from ._grid import laplacian
from ._model import check_target, used_pixels
from ._params import FitError

#: A round that lowers the RSS by less than RTOL of itself, or a step on the map that
#: lowers it by less than STEP_RTOL, or either by less than ATOL times the targets' sum
#: of squares, ends the rounds (the steps); below RSS_FLOOR times that sum they end too
#: (rtol=, atol= override RTOL, ATOL; ATOL: `_texshine.ATOL`). RTOL = 1e-3 as
#: `_texshine.RTOL`: where the albedo and the tilt trade off (3 cameras on one side of
#: a sphere) later rounds lower the RSS by 0.1-0.4% each, 147 of them in 240 s at
#: RTOL 1e-6; on the benchmark's rows the second round already changed it by < 1e-3.
RTOL = 1e-3
STEP_RTOL = 1e-6
ATOL = 1e-10
RSS_FLOOR = 1e-22
#: Levenberg-Marquardt steps on the map (and the rho_d texels) per round, at most.
MAP_STEPS = 30
#: The largest change of a texel's (a, b) in one step, and the largest |(a, b)| (the
#: tilt from the surface's normal: atan 2 = 63.4 degrees).
MAX_STEP = 0.5
MAX_TILT = 2.0
#: A texel is determined when the smaller eigenvalue of its 2 x 2 block of J^T J (its
#: albedo taken out) is at least DETERMINED times the QUANTILE quantile of it over the
#: touched texels (1e-3 let through texels 15 degrees off at a sphere's pole, from 4
#: cameras; experiments/bench_normal_fit.py --configs 4x64x16).
DETERMINED = 1e-2
QUANTILE = 0.9
#: The pull of the map's (a, b) towards the start: PULL times the QUANTILE quantile of
#: the map's diagonal of J^T J (a weakly seen texel's unseen direction stays near its
#: start instead of drifting, and the well seen ones move by a negligible bias).
PULL = 1e-8
#: Damping floor (relative to the QUANTILE quantile of the diagonal) and Tikhonov term.
DAMP_FLOOR = 1e-6
TIKHONOV = 1e-12


def split_free(free):
    """`free` without "normal_map", and whether it named it."""
    if free is None:
        return None, False
    names = [f.strip() for f in free.split(",") if f.strip()] if isinstance(free, str) else free
    if not isinstance(names, (list, tuple)) or "normal_map" not in names:
        return free, False
    rest = [n for n in names if n != "normal_map"]
    return rest, True


def check(scenes):
    """The map every scene shares, or one line naming what is wrong."""
    first = scenes[0].mesh.normal_map if scenes[0].mesh is not None else None
    if first is None:
        raise FitError("free: normal_map: the scenes' mesh has no normal map to fit: give it a start "
                       "(mesh normal_map, e.g. pf.Texture(np.tile([0, 0, 1], (h, w, 1))))")
    for i, s in enumerate(scenes):
        nm = s.mesh.normal_map if s.mesh is not None else None
        if nm is None or nm.shape != first.shape or nm.wrap != first.wrap:
            raise FitError(f"mesh.normal_map: scene {i}'s is {'missing' if nm is None else f'{nm.shape} ({nm.wrap})'}, "
                           f"scene 0's {first.shape} ({first.wrap}): a joint fit shares one normal map")
        if s.shading == "flat_face":
            raise FitError('mesh.normal_map: the "flat_face" scheme has no tangent frame for a normal map; '
                           'use "flat", "gouraud" or "phong"')
    t = np.asarray(first.texels, np.float64)
    if not (t[..., 2] > 0).all():
        raise FitError("mesh.normal_map: a fitted normal map's start texels need z > 0 "
                       f"({int((t[..., 2] <= 0).sum())} have not)")
    return first


def texels(theta):
    """The unit texels (T, 3) of `theta` (T, 2) and their derivatives (T, 3, 2)."""
    v = np.concatenate([theta, np.ones((len(theta), 1))], 1)
    norm = np.linalg.norm(v, axis=1)
    t = v / norm[:, None]
    P = (np.eye(3)[None] - t[:, :, None] * t[:, None, :]) / norm[:, None, None]
    return t, P[:, :, :2]


def _terms(frame):
    """The image at the samples, the coverage, the points' D and S (Q, 3) and their
    derivatives in the sampled map value (3, Q, 3), the map's taps at the points, the
    pixel map and the reflectances at the fragments (module docstring)."""
    import jax
    import jax.numpy as jnp

    from .._numerics import normalize
    from .._shading import term_factors
    from .._texture import sample_channels
    from .._texturing import cross, evaluate, shade

    spec, dtype = frame.spec, frame.dtype
    comps = spec.components
    at = frame.points()
    pts, raster = at.points, at.raster
    nm = raster.normal_map
    material = frame.material
    shape = pts.shape
    s = material.shininess
    if isinstance(s, Texture) and "specular" in comps:
        s = evaluate(s, pts.uv)[..., 0]
    e = frame.camera.eye_direction(pts.p) if "specular" in comps else None
    t, w = pts.tangent
    b = tuple(w * c for c in cross(pts.n, t))
    lit = [k for k in ("diffuse", "specular") if k in comps]

    def factors(m):
        n = normalize(tuple(m[0] * t[c] + m[1] * b[c] + m[2] * pts.n[c] for c in range(3)))[0]
        f = term_factors(pts.p, n, e, frame.light_groups, s, lit, spec.specular_gate, dtype)
        z = jnp.zeros(shape + (3,), dtype)
        return tuple(f.get(k, z).reshape(-1, 3) for k in ("diffuse", "specular"))

    uv = tuple(jnp.broadcast_to(a, shape) for a in pts.uv)
    m = sample_channels(nm, *uv)
    one, zero = jnp.ones(shape, dtype), jnp.zeros(shape, dtype)
    (D, S) = factors(m)
    dD, dS = zip(*(jax.jvp(factors, (m,), (tuple(one if c == k else zero for c in range(3)),))[1] for k in range(3)))
    tp = taps(nm.texels.shape[:2], uv[0].reshape(-1), uv[1].reshape(-1), nm.wrap)
    idx, wts = at.pixel_map()
    image = shade(frame, 3)
    fuv = at.recipe.fragment_uv(raster, pts)
    res = raster.resolution
    rho = [jnp.broadcast_to(jnp.asarray(evaluate(getattr(material, k), fuv), dtype), (*res, 3)) for k in ("rho_d", "rho_s")]
    rd = material.rho_d  # (a texture: `_textured._check`)
    td = taps(rd.texels.shape[:2], *fuv, rd.wrap)
    return (image, at.covered, D, S, jnp.stack(dD), jnp.stack(dS), jnp.stack(tp.index), jnp.stack(tp.weight),
            idx, wts, *rho, jnp.stack(td.index, -1), jnp.stack(td.weight, -1))


_program = FrameProgram(_terms)



class _View:
    """One scene's fitted pixels: which they are and their targets (fixed), and the
    model and its map Jacobian at a material and map (`evaluate`)."""

    def __init__(self, scene, target, mask, saturation, what):
        self.tgt = check_target(scene, target, what)
        self.mask, self.saturation = mask, saturation
        self.H, self.W = scene.camera.height, scene.camera.width
        self.bg = np.asarray(scene.background, np.float64)
        self.sel = None
        self.last = None  # (the last scene evaluated and the program's outputs there)

    def evaluate(self, scene, dtype, jacobian=True):
        """The model at the fitted pixels, pred (n, 3); with `jacobian`, also the map's
        pieces `(taps (n,), G (n, 3, 3))` per point and tap (the pixel's channels in
        the sampled map value, times the gather and tap weights) and the rho_d
        columns `(taps (n, 4), weights (n, 4), D (n, 3))`. The first call also finds
        the fitted pixels and their targets. (One program either way: a second one
        for the image alone cost its compile and saved nothing measurable, 143 s
        against 132 s at 8 x 3 x 128².) The same scene object as the last call's
        reuses that call's outputs: a trial step judged on its image, once
        accepted, has its Jacobian assembled without running the program again."""
        H, W = self.H, self.W
        flip = lambda a: a[::-1].reshape(H * W, *a.shape[2:])  # noqa: E731 -- raster order -> top first
        if self.last is not None and self.last[0] is scene:  # (an accepted trial step's Jacobian)
            out = self.last[1]
        else:
            out, seconds = _prepare.run_on_scene(_program, scene, dtype)
            if seconds:
                self.compile_seconds = getattr(self, "compile_seconds", 0.0) + seconds
            self.last = (scene, out)  # (the scene itself, not its id: ids are reused)
        image, cov, D, S, dD, dS, ti, tw, idx, wts, rd, rs, di, dw = out
        if self.sel is None:
            cov_p = cov[::-1].reshape(H, W).astype(np.float64)
            used, self.counts = used_pixels(self.tgt, cov_p, self.mask, self.saturation, H, W)
            self.used = used
            self.sel = np.flatnonzero(used.ravel())
            rows = self.tgt.reshape(H * W, self.tgt.shape[2])[self.sel, :3].astype(np.float64)
            self.y = rows - self.bg * (1 - cov_p.ravel()[self.sel])[:, None]
            self.n = len(self.sel)
        sel = self.sel
        pred = flip(image)[sel].astype(np.float64)
        if not jacobian:
            return pred
        q = flip(idx)[sel].astype(np.int64)  # (n, K)
        pw = flip(wts)[sel].astype(np.float64)
        rd, rs = flip(rd)[sel].astype(np.float64), flip(rs)[sel].astype(np.float64)
        K = q.shape[1]
        # the rho_d texels' columns: their taps at the fragment times the gathered D
        Dpix = np.einsum("nk,nkc->nc", pw, D[q].astype(np.float64))
        albedo = (flip(di)[sel].astype(np.int64), flip(dw)[sel].astype(np.float64), Dpix)
        pieces = []
        for k in range(K):
            qk = q[:, k]
            # G[n, c, comp]: the pixel's channel c in the point's sampled map component comp
            G = (rd[:, :, None] * np.moveaxis(dD[:, qk, :], 0, 2) + rs[:, :, None] * np.moveaxis(dS[:, qk, :], 0, 2))
            G *= pw[:, k, None, None]
            for a in range(4):
                pieces.append((ti[a, qk].astype(np.int64), tw[a, qk].astype(np.float64)[:, None, None] * G))
        return pred, pieces, albedo


class _Map:
    """The views and the map's (a, b) least squares given the material."""

    def __init__(self, views, scenes, start, dtype, smoothness=None):
        self.views, self.dtype = views, dtype
        self.smoothness = smoothness
        self.start = start
        self.shape = start.shape
        h, w = self.shape[:2]
        self.T = h * w
        rd = scenes[0].material.rho_d
        self.albedo_shape, self.albedo_wrap = rd.texels.shape, rd.wrap
        self.C = rd.texels.shape[2]
        self.n = 2 * self.T + rd.texels.size  # the map's (a, b), then the rho_d texels
        t0 = np.asarray(start.texels, np.float64).reshape(-1, 3)
        self.theta0 = t0[:, :2] / t0[:, 2:]
        self.scenes = scenes
        digest = lambda m: hashlib.sha1(b"".join(np.ascontiguousarray(a).tobytes()  # noqa: E731
                                                 for a in (m.positions, m.faces, m.normals, m.uv))).hexdigest()
        self.geometry = [digest(sc.mesh) for sc in scenes]

    pull = None
    prior = None  # (the smoothness prior's matrix over every unknown, `set_prior`)

    def penalty(self, theta, x):
        """The objective's terms beside the RSS at the map `theta` and the rho_d texels
        `x`: the pull towards the start map, and the smoothness prior's `u^T P u`."""
        out = 0.0 if self.pull is None else float(self.pull * np.sum((theta - self.theta0) ** 2))
        if self.prior is not None:
            u = np.concatenate([theta.reshape(-1), x])
            out += float(u @ (self.prior @ u))
        return out

    def set_prior(self, H):
        """The smoothness prior (`texture_smoothness`; module docstring) scaled from
        the data's J^T J `H`: `lam` times the median of its touched diagonal over the
        map's (a, b), and over each channel of the rho_d texels, as `_textured`'s."""
        import scipy.sparse as sp

        if self.smoothness is None:
            return
        d = H.diagonal()
        med = lambda v: float(np.median(v[v > 0])) if (v > 0).any() else 0.0  # noqa: E731
        h, w = self.shape[:2]
        lam_map = self.smoothness * med(d[: 2 * self.T])
        lam_rho = [self.smoothness * med(d[2 * self.T + c :: self.C]) for c in range(self.C)]
        L_map = sp.kron(laplacian(h, w, self.start.wrap), sp.identity(2))  # (unknown 2 j + i)
        hd, wd = self.albedo_shape[:2]
        L_rho = sp.kron(laplacian(hd, wd, self.albedo_wrap), sp.diags(lam_rho))  # (unknown j C + c)
        self.prior = sp.block_diag([lam_map * L_map, L_rho]).tocsc()

    def x0(self, x):
        """The pull's centre over every unknown: the start map, and `x` itself for the
        rho_d texels (not pulled)."""
        return np.concatenate([self.theta0.reshape(-1), x])

    def with_albedo(self, materials, x):
        """`materials` with the rho_d texels `x` (flat)."""
        tex = Texture(x.reshape(self.albedo_shape), self.albedo_wrap)
        made = {}
        for m in materials:
            if id(m) not in made:
                d = dict(m) if isinstance(m, dict) else {k: getattr(m, k) for k in ("rho_a", "rho_d", "rho_s", "shininess")}
                d["rho_d"] = tex
                made[id(m)] = d
        return [made[id(m)] for m in materials]

    def scenes_at(self, theta, materials):
        tex = Texture(texels(theta)[0].reshape(self.shape), self.start.wrap)
        out, meshes, made = [], {}, {}
        for s, key, mat in zip(self.scenes, self.geometry, materials):
            m = s.mesh
            if key not in meshes:  # (views of one geometry share one mesh: one source, one tangent frame)
                meshes[key] = m.with_normal_map(tex)  # (its arrays, device arrays and raster shared)
            if id(mat) not in made:  # (validated once: `replace` is the scene file's round trip)
                made[id(mat)] = mat if isinstance(mat, Material) else s.replace(material=mat).material
            out.append(dataclasses.replace(s, mesh=meshes[key], material=made[id(mat)]))  # (the mesh as it is)
        return out

    def rss(self, scenes):
        preds = [v.evaluate(s, self.dtype, jacobian=False) for v, s in zip(self.views, scenes)]
        return float(sum(np.sum((p - v.y) ** 2) for p, v in zip(preds, self.views)))

    def gram(self, theta, scenes):
        """(J^T J, J^T r, rss) in (a, b), every texel. J is built in CSR form, a row a
        pixel's channel: the map's 4 taps at each of its K points, two unknowns each,
        and its 4 rho_d texels (`8 K + 4` entries a row; duplicates, where taps
        coincide, are summed by the product)."""
        import scipy.sparse as sp

        _, P = texels(theta)
        data, cols, rs = [], [], []
        rss = 0.0
        for v, s in zip(self.views, scenes):
            pred, pieces, (di, dw, Dpix) = v.evaluate(s, self.dtype)
            r = pred - v.y
            rss += float(np.sum(r * r))
            rs.append(r.ravel())
            jm = np.stack([j for j, _ in pieces], 1)  # (n, 4 K): the map texels
            n, L = jm.shape
            Jm = np.matmul(np.stack([G for _, G in pieces], 1), P[jm])  # (n, 4 K, 3, 2)
            m_vals = np.swapaxes(Jm, 1, 2).reshape(n, 3, 2 * L)  # (pixel, channel, tap and unknown)
            m_cols = np.broadcast_to((2 * jm[:, :, None] + np.arange(2)).reshape(n, 1, 2 * L), (n, 3, 2 * L))
            a_vals = dw[:, None, :] * Dpix[:, :, None]  # (n, 3, 4)
            a_cols = 2 * self.T + di[:, None, :] * self.C + (np.arange(3)[None, :, None] if self.C == 3 else 0)
            data.append(np.concatenate([m_vals, a_vals], 2).reshape(3 * n, -1))
            cols.append(np.concatenate([m_cols, np.broadcast_to(a_cols, (n, 3, 4))], 2).astype(np.int32).reshape(3 * n, -1))
        data, cols = np.concatenate(data), np.concatenate(cols)
        rows, width = data.shape
        ptr = np.arange(0, rows * width + 1, width, dtype=np.int64 if rows * width >= 2**31 else np.int32)
        J = sp.csr_matrix((data.ravel(), cols.ravel(), ptr), shape=(rows, self.n))
        r = np.concatenate(rs)
        return (J.T @ J).tocsc(), J.T @ r, rss


def _blocks(H, T):
    """Each texel's 2 x 2 block of H: (T, 2, 2)."""
    d = H.diagonal()[: 2 * T]
    off = np.asarray(H[np.arange(0, 2 * T, 2), np.arange(1, 2 * T, 2)]).ravel()
    B = np.empty((T, 2, 2))
    B[:, 0, 0], B[:, 1, 1], B[:, 0, 1], B[:, 1, 0] = d[0::2], d[1::2], off, off
    return B


def _tangent_blocks(B, theta):
    """The blocks in each texel's own tangent plane (orthonormal coordinates: angles)."""
    _, P = texels(theta)
    R = np.linalg.qr(P)[1]  # P = E R, E orthonormal
    Ri = np.linalg.inv(R)
    return np.einsum("tji,tjk,tkl->til", Ri, B, Ri)


def _joint_blocks(H, prob):
    """Each map texel's 2 x 2 block of H with its own rho_d texel taken out (the Schur
    complement: the normal's information once the albedo there is free too; at a
    grazing angle a tilt and the albedo trade off) when the map and the rho_d texture
    have one size (texel j over texel j), else the plain blocks; and whether it is
    the joint one."""
    B = _blocks(H, prob.T)
    if tuple(prob.albedo_shape[:2]) != tuple(prob.shape[:2]):
        return B, False
    T, C = prob.T, prob.C
    j = np.arange(T)
    albedo = 2 * T + j[:, None] * C + np.arange(C)[None, :]  # (T, C)
    entry = lambda r, c: np.asarray(H[r, c]).ravel()  # noqa: E731 -- paired indices: one entry each
    cross = np.stack([np.stack([entry(2 * j + i, albedo[:, c]) for c in range(C)], -1) for i in range(2)], 1)
    Bd = np.stack([np.stack([entry(albedo[:, a], albedo[:, c]) for c in range(C)], -1) for a in range(C)], 1)
    scale = np.maximum(np.trace(Bd, axis1=1, axis2=2) / C, np.finfo(np.float64).tiny)
    Bd = Bd + (1e-12 * scale)[:, None, None] * np.eye(C)
    return B - np.einsum("tic,tck->tik", cross, np.linalg.solve(Bd, np.swapaxes(cross, 1, 2))), True


def determined(B_angle):
    """The texels whose block's smaller eigenvalue passes DETERMINED (module docstring),
    and that eigenvalue."""
    lmin = np.linalg.eigvalsh(B_angle)[:, 0]
    touched = np.trace(B_angle, axis1=1, axis2=2) > 0
    if not touched.any():
        return np.zeros(len(lmin), bool), lmin
    ref = np.quantile(lmin[touched], QUANTILE)
    return touched & (lmin > 0) & (lmin >= DETERMINED * ref), lmin


def _map_steps(prob, theta, materials, steps, mu, rtol, atol):
    """Up to `steps` LM steps on the map and the rho_d texels together, until a step
    lowers the RSS by less than `rtol` of itself or `atol` of the targets' sum of
    squares, or the RSS is below `RSS_FLOOR` of it. Returns `(theta, materials, rss, mu)`."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    x = _albedo(materials)
    H, g, rss = prob.gram(theta, prob.scenes_at(theta, materials))
    if prob.pull is None:  # (set once, from the first Gauss-Newton matrix)
        d = H.diagonal()[: 2 * prob.T]
        prob.pull = PULL * (np.quantile(d[d > 0], QUANTILE) if (d > 0).any() else 0.0)
    prob.set_prior(H)  # (its scale from this call's first matrix: fixed over its steps)
    rss = rss + prob.penalty(theta, x)  # (the objective: the RSS, the pull and the prior)
    prior = prob.prior
    small = False
    for _ in range(steps):
        # every touched unknown moves; the pull holds a weakly seen map texel near its
        # start; a texel on the tilt bound whose descent points out of it is held there
        # (the step's model would not hold for it once projected back)
        if prior is not None:  # (J^T J and J^T r of the objective: the prior's terms added)
            H = H + prior
            g = g + prior @ np.concatenate([theta.reshape(-1), x])
        movable = H.diagonal() > 0
        r = np.linalg.norm(theta, axis=1)
        out = (r >= MAX_TILT * (1 - 1e-9)) & (np.einsum("ti,ti->t", g[: 2 * prob.T].reshape(-1, 2), theta) < 0)
        movable[: 2 * prob.T] &= np.repeat(~out, 2)
        idx = np.flatnonzero(movable)
        if not len(idx):
            break
        Ha = H[idx][:, idx]
        d = Ha.diagonal()
        mapped = idx < 2 * prob.T
        floor = np.where(mapped, DAMP_FLOOR * np.quantile(d[mapped], QUANTILE) if mapped.any() else 0.0,
                         DAMP_FLOOR * np.quantile(d[~mapped], QUANTILE) if (~mapped).any() else 0.0)
        lam = TIKHONOV * np.median(d)
        pull = np.zeros(prob.n)
        pull[: 2 * prob.T] = prob.pull
        grad = g + pull * (np.concatenate([theta.reshape(-1), x]) - prob.x0(x))
        while True:
            M = (Ha + sp.diags(mu * np.maximum(d, floor) + lam + pull[idx])).tocsc()
            try:
                step = -splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options={"SymmetricMode": True}).solve(grad[idx])
            except RuntimeError:  # (a singular damped matrix: more damping)
                mu = max(mu * 4, 1e-8)
                if mu > 1e10:
                    return theta, materials, rss, mu
                continue
            full = np.concatenate([theta.reshape(-1), x])
            full[idx] += np.where(mapped, np.clip(step, -MAX_STEP, MAX_STEP), step)
            cand = _bound(full[: 2 * prob.T].reshape(theta.shape))
            cand_x = np.maximum(full[2 * prob.T :], 0.0)  # (a reflectance: projected onto >= 0)
            cand_m = prob.with_albedo(materials, cand_x)
            at = prob.scenes_at(cand, cand_m)
            new = prob.rss(at) + prob.penalty(cand, cand_x)  # (the image only: a refused step costs no Jacobian)
            if np.isfinite(new) and new <= rss:
                small = rss - new <= max(rtol * rss, atol * prob.yy) or new <= RSS_FLOOR * prob.yy
                theta, x, materials, mu, rss = cand, cand_x, cand_m, mu / 3, new
                if not small:
                    H, g, _ = prob.gram(theta, at)
                break
            mu = max(mu * 4, 1e-8)
            if mu > 1e10 or rss <= 1e4 * RSS_FLOOR * prob.yy:
                return theta, materials, rss, mu
        if small:
            break
    return theta, materials, rss, mu


def _albedo(materials):
    """The rho_d texels of the (shared) fitted material, flat."""
    return np.asarray(materials[0]["rho_d"].texels, np.float64).reshape(-1)


def _bound(theta):
    """(a, b) inside the disc of radius MAX_TILT (the normal within atan(MAX_TILT) of
    the surface's)."""
    r = np.linalg.norm(theta, axis=1, keepdims=True)
    return theta * np.minimum(1.0, MAX_TILT / np.maximum(r, 1e-300))


def fit_normal_map(scenes, targets, masks, *, fit_material, dtype, max_steps, rtol, atol, saturation, history,
                   smoothness=None):
    """`fit` with the mesh's normal map free (module docstring). `fit_material(scenes)`
    fits the material of `scenes` (the map held) and returns its `FitResult`;
    `smoothness`: the prior's `lam` (`texture_smoothness`) or None."""
    start = check(scenes)
    rtol = RTOL if rtol is None else rtol
    atol = ATOL if atol is None else atol
    whats = ["target"] if len(scenes) == 1 else [f"target[{i}]" for i in range(len(scenes))]
    views = [_View(sc, tg, mk, saturation, w) for sc, tg, mk, w in zip(scenes, targets, masks, whats)]
    prob = _Map(views, scenes, start, dtype, smoothness)
    ts = time.perf_counter()
    prob.rss(prob.scenes_at(prob.theta0, [s.material for s in scenes]))  # (the views' pixels and targets)
    prob.yy = float(sum(np.sum(v.y**2) for v in views))
    theta = prob.theta0.copy()
    materials = [s.material for s in scenes]
    result = fit_material(prob.scenes_at(theta, materials))
    compile_seconds = result.compile_seconds
    start_material = result.start  # (the later rounds start from the previous one's fit)
    materials = [result.fitted_material()] * len(scenes)
    rss = prob.rss(prob.scenes_at(theta, materials))
    yy = prob.yy
    n_values = 3 * sum(v.n for v in views)
    history.append({"t": time.perf_counter() - ts, "rmse": math.sqrt(rss / n_values)})
    converged, reason = False, f"the maximum number of rounds was reached (max_steps={max_steps})"
    mu = 1e-3
    rounds = 0
    while rounds < max_steps:
        rounds += 1
        if rss <= RSS_FLOOR * yy:
            converged, reason = True, "the solver met its tolerances"
            break
        before = (theta, _albedo(materials))
        theta, stepped, _, mu = _map_steps(prob, theta, materials, MAP_STEPS, mu, STEP_RTOL, atol)
        result = fit_material(prob.scenes_at(theta, stepped))
        materials = [result.fitted_material()] * len(scenes)
        rss_new = prob.rss(prob.scenes_at(theta, materials))
        history.append({"t": time.perf_counter() - ts, "rmse": math.sqrt(rss_new / n_values)})
        # the round's change of the objective (the pull and the prior at this round's scale)
        old, new = rss + prob.penalty(*before), rss_new + prob.penalty(theta, _albedo(materials))
        small = old - new <= max(rtol * old, atol * yy)
        rss = rss_new
        if small:
            converged, reason = True, "the solver met its tolerances"
            break
    # the verdicts at the end (the texels stay where the fit left them: module docstring)
    final = prob.scenes_at(theta, materials)
    H, _, rss = prob.gram(theta, final)
    joint, with_albedo = _joint_blocks(H, prob)
    det, lmin = determined(_tangent_blocks(joint, theta))
    compile_seconds += sum(getattr(v, "compile_seconds", 0.0) for v in views)
    fit_seconds = time.perf_counter() - ts - compile_seconds
    p = 2 * int(det.sum()) + sum(int(i.get("determined", 0)) * i["shape"][2] for i in (result.textures or {}).values())
    sigma = math.sqrt(rss / max(n_values - p, 1))
    se = np.full(prob.T, np.inf)
    se[det] = sigma / np.sqrt(lmin[det])
    h, w = prob.shape[:2]
    fitted = texels(theta)[0].reshape(h, w, 3)
    und = ~det.reshape(h, w)
    warnings = list(result.warnings)
    if und.any():
        what = ("filled from their neighbours by the smoothness prior" if smoothness is not None else
                "those no view sees kept at their start, the weakly seen held near it")
        warnings.append(f"normal_map: {int(und.sum())} of {prob.T} texels are not determined by the views "
                        f"({what}; result.textures['normal_map']['undetermined_map'])")
    textures = dict(result.textures or {})
    textures["normal_map"] = {"shape": [h, w, 3], "wrap": start.wrap, "determined": int(det.sum()),
                              "undetermined": int(und.sum()), "undetermined_map": und, "threshold": DETERMINED,
                              "rounds": rounds}
    if smoothness is not None:
        textures["normal_map"].update(smoothness=smoothness, filled=int(und.sum()))
    errors = dict(result.standard_errors)
    errors["normal_map"] = se.reshape(h, w, 1)  # (radians: the angle of the normal)
    if with_albedo:  # a rho_d texel whose normal is not determined is not either (the same texel)
        info = dict(textures["rho_d"])
        more = und & ~info["undetermined_map"]
        if more.any():
            info["undetermined_map"] = info["undetermined_map"] | und
            info["undetermined"] = int(info["undetermined_map"].sum())
            info["determined"] = int((~info["undetermined_map"]).sum())
            textures["rho_d"] = info
            e = np.array(errors["rho_d"], np.float64)
            e[more] = np.inf
            errors["rho_d"] = e
            warnings.append(f"rho_d: {int(more.sum())} more texels are not determined: their normals are not "
                            "(the albedo and the tilt trade off there)")
    final = prob.scenes_at(theta, materials)
    preds = [v.evaluate(s, dtype, jacobian=False) for v, s in zip(views, final)]
    for v in views:  # (the result's model images keep the views: not their last outputs)
        v.last = None

    def model_fn(i):
        def image():
            v = views[i]
            out = np.full(v.used.shape + (3,), np.nan)
            out[v.used] = preds[i]
            return out

        return image

    return dataclasses.replace(
        result, converged=bool(converged and result.converged), reason=reason if result.converged else result.reason,
        iterations=rounds, fit_seconds=fit_seconds, compile_seconds=compile_seconds, rmse=math.sqrt(rss / n_values),
        history=history, standard_errors=errors, start=start_material, warnings=warnings, textures=textures, free=list(result.free) + ["normal_map"],
        normal_map=fitted, _model=[model_fn(i) for i in range(len(views))],
        _scene=final[0].replace(material=scenes[0].material), _scenes=[s.replace(material=m.material) for s, m in zip(final, scenes)],
    )


__all__ = ["fit_normal_map", "split_free"]
