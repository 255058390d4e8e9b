r"""The fitting model: rasterize once, precompute, then shade only what the parameters change.

For fixed geometry, camera and light positions, every scheme's image is, per pixel
$p$ and channel $c$,

$$I_{pc} = \text{bg}_c (1 - \text{cov}_p) + \rho_{a,c} \textstyle\sum_l L_{a,lc}\,\text{cov}_p
  + \sum_l \rho_{d,c} L_{d,lc}\, D_{lp} + \sum_l \rho_{s,c} L_{s,lc}\, S_{lp}(s)$$

where `cov` is the covered fraction of the pixel's samples, $D_{lp}$ the (interpolated,
box-filtered) diffuse factor $\max(-n\cdot l, 0)/\text{att}$ of light $l$, and

$$S_{lp}(s) = \textstyle\sum_m w_{pm}\, a_{lq}\, \exp(s \log x_{lq}),\quad q = q_{pm}$$

the specular factor at the shading points $q$ (pixel samples for Phong, vertices for
Gouraud, faces for flat), carried to the pixels by the scheme's `pixel_map` (the
weights $w_{pm}$: barycentrics and the box filter). `prepare` evaluates the lights'
factors at the same shading points `render` shades (through `_schemes`), once per fit.
"""

import functools
import math
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _prepare
from .._prepare import Frame, FrameProgram, to_device
from .._scene import SceneError
from .._scene_io import LIMITS
from .._shading import group_order, light_terms
from .._texturing import FLAT_FACE_NORMAL_MAP, perturb
from .._typing import Leaf
from ._params import FitError, Params


class SceneData(eqx.Module):
    """One scene and its target, reduced to the pixels that are fitted (N of them).

    The model's operations (`specular_basis`, `coefficients`, `model_residual`,
    `gram`, `lobe_peak`, `shift_target`, `map_logx`) are methods of this type and of
    `SceneBatch`, B scenes of one shape: the functions of the same names below
    dispatch to them, so the solvers never ask which one they hold."""

    y: Leaf  # (N, 3) target minus the background's share
    B0: Leaf  # (1 + L, N): coverage, then the diffuse factor of each light
    M: Leaf  # (N, 1 + L + 3): B0's rows and the target side by side
    G0: Leaf  # (1 + L, 1 + L + 3): B0 M
    sw: Leaf  # (L, Q) specular weight at the shading points (0 where x_s = 0)
    logx: Leaf  # (L, Q) log x_s (0 where x_s = 0)
    idx: Leaf | None  # (N, M) shading point of each pixel entry, None: Q = pixels
    w: Leaf | None  # (N, M) interpolation and box-filter weights
    L_a: Leaf  # (L, 3) the scene's light colours
    L_d: Leaf
    L_s: Leaf
    count: Leaf  # the number of fitted values, 3 N (the arrays are zero-padded beyond N)
    ambient: bool = eqx.field(static=True)
    diffuse: bool = eqx.field(static=True)
    specular: bool = eqx.field(static=True)

    #: Its statistics' J^T J comes from the Gram matrix of its basis rows (`_report`).
    dense_statistics: ClassVar[bool] = False

    @property
    def num_lights(self) -> int:
        return int(self.sw.shape[0])

    @property
    def num_points(self) -> int:
        """Specular entries (lights x shading points), for `scan_batch_size`."""
        return int(np.prod(self.sw.shape))

    def specular_basis(self, s) -> jax.Array:
        """$S_{lp}(s)$, (L, N): the only part of the image that costs anything per iteration."""
        e = self.sw * lobe(self.logx, s)  # (L, Q)
        if self.idx is None:
            return e
        return jnp.sum(e[:, self.idx] * self.w, axis=-1)

    def coefficients(self, params: Params, own_lights: bool = True) -> jax.Array:
        """The (1 + 2L, 3) coefficients of the basis rows [cov, D_l..., S_l...]; the
        lights' colours are the scene's own (`own_lights`) or those of `params`."""
        dt = self.y.dtype
        n = self.num_lights
        if own_lights or not n:
            L = [self.L_a, self.L_d, self.L_s]
        else:
            L = [jnp.stack([getattr(l, k) for l in params.lights]) for k in ("L_a", "L_d", "L_s")]
        ca = jnp.broadcast_to(params.rho_a, (3,)) * jnp.sum(L[0], 0) if self.ambient else jnp.zeros(3, dt)
        cd = jnp.broadcast_to(params.rho_d, (3,)) * L[1] if self.diffuse else jnp.zeros((n, 3), dt)
        cs = jnp.broadcast_to(params.rho_s, (3,)) * L[2] if self.specular else jnp.zeros((n, 3), dt)
        return jnp.concatenate([ca[None], cd, cs], 0)

    def model_residual(self, S, C) -> jax.Array:
        """Model minus target at the fitted pixels, (N, 3)."""
        n0 = self.B0.shape[0]
        return self.B0.T @ C[:n0] + S.T @ C[n0:] - self.y

    def gram_operand(self):
        """What `gram` contracts with, made once by a caller that calls it in a loop:
        `M` transposed (the contraction over the pixels as the minor axis of both
        operands runs 4x faster on CPU: 7 against 29 us for a 128x128 fit)."""
        return self.M.T

    def gram(self, S, MT=None):
        """Gram matrix of the basis rows [B0; S], (nb, nb), and their products with the
        target, (nb, 3). The rows of B0 are fixed: their part is precomputed (`G0`).
        `MT`: `gram_operand()`, when made once."""
        n0 = self.B0.shape[0]
        # (L, n0 + 3): S against B0's rows and the target, in one pass
        P = S @ self.M if MT is None else jnp.einsum("ln,kn->lk", S, MT)
        GSS = S @ S.T
        GB = jnp.concatenate(
            [jnp.concatenate([self.G0[:, :n0], P[:, :n0].T], 1), jnp.concatenate([P[:, :n0], GSS], 1)], 0
        )
        By = jnp.concatenate([self.G0[:, n0:], P[:, n0:]], 0)
        return GB, By

    def lobe_peak(self, s) -> jax.Array:
        """The largest value of the specular lobe over the fitted shading points (of
        every scene, when the leaves have a leading batch axis)."""
        peak = jnp.where(self.sw > 0, lobe(self.logx, s), 0)
        return jnp.max(peak) if peak.size else jnp.zeros((), peak.dtype)

    def shift_target(self, C) -> "SceneData":
        """The same data with the target minus the fixed rows' part of the model
        (`y - B0^T C[:n0]`, C the (nb, 3) coefficients), and everything derived from
        the target (M, G0) made again."""
        n0 = self.B0.shape[0]
        y = self.y - self.B0.T @ C[:n0]
        M = jnp.concatenate([self.B0.T, y], 1)
        return eqx.tree_at(lambda t: (t.y, t.M, t.G0), self, (y, M, self.B0 @ M))

    def map_logx(self, f) -> "SceneData":
        """The same data with log x replaced by `f(sw, logx)`."""
        return eqx.tree_at(lambda t: t.logx, self, f(self.sw, self.logx))


def lobe(logx, s):
    r"""$x^s = \exp(s \log x)$, taken as 0 below $e^2 \sqrt{\text{tiny}}$ ($10^{-153}$ in
    float64, $8 \cdot 10^{-19}$ in float32: far below any value it is added to).

    Without the floor, a large $s$ sends many $x^s$, their squares and their
    products into the subnormal range, where CPU arithmetic is ~100x slower: a fit
    of the 48 DiLiGenT photographs spent most of its time there. The exponent is
    clipped before `exp`, so no subnormal is ever computed (`logx <= 0`: no overflow).
    """
    floor = 0.5 * math.log(float(jnp.finfo(logx.dtype).tiny)) + 2
    arg = s * logx
    return jnp.where(arg > floor, jnp.exp(jnp.maximum(arg, floor)), 0)


class SceneBatch(eqx.Module):
    """B scenes of one static shape stacked along a leading axis (`items`: a
    `SceneData` whose every leaf has it). It has `SceneData`'s methods, each with a
    leading B axis (`specular_basis`, `gram`, `model_residual`; `residual` is
    flattened over all of them; the solvers sum the products over that axis), so a
    fit of many photographs is one loop body, not one per photograph. Where the
    layout allows, a method is the scene's own, vmapped over the batch axis
    (`specular_basis`, `coefficients`, `shift_target`) or applied to the stacked
    leaves (`lobe_peak`, `map_logx`).

    Layout, for speed on CPU: `gram` contracts over the pixels with the pixels as
    the minor axis of both operands (`MT`), and `model_residual` is written as
    broadcast products in (B, 3, N) (vmapped matrix products of these shapes run 4x
    slower, a broadcast product summed over the pixels 40x slower in float32).
    Where the pixels are the shading points (`idx` None), each scene's pixels are
    reordered so that those with a specular weight come first (`order`: the batch
    position -> the scene's own pixel), and the specular arrays (`sw`, `logx`, `MT`)
    keep only the first Ns columns: the lobe is zero on the rest (for a light at
    infinity, half of a sphere's pixels), so the specular work halves."""

    items: SceneData
    MT: Leaf  # (B, n0 + 3, Ns): items.M transposed, pixels last, the specular columns
    yT: Leaf  # (B, 3, N): items.y transposed, pixels last
    order: Leaf | None  # (B, N) int32, or None when the pixels keep their order

    #: Its statistics' J^T J comes from the Jacobian itself (`_report`).
    dense_statistics: ClassVar[bool] = True

    @property
    def y(self) -> jax.Array:
        return self.items.y  # (B, N, 3)

    @property
    def B0(self) -> jax.Array:
        return self.items.B0  # (B, n0, N)

    @property
    def G0(self) -> jax.Array:
        return self.items.G0  # (B, n0, n0 + 3)

    @property
    def count(self) -> jax.Array:
        return jnp.sum(self.items.count)

    @property
    def size(self) -> int:
        return int(self.items.count.shape[0])

    @property
    def num_lights(self) -> int:
        return int(self.items.sw.shape[1])

    @property
    def num_points(self) -> int:
        return self.items.num_points

    def item(self, j: int) -> SceneData:
        """Scene j as its own `SceneData`, its pixels in their own order again."""
        one = jax.tree.map(lambda x: x[j], self.items)
        if self.order is None:
            return one
        n = one.y.shape[0]
        inv = jnp.argsort(self.order[j])
        full = lambda a: _pad_to(a, 1, n)[:, inv]  # noqa: E731
        return eqx.tree_at(
            lambda t: (t.y, t.B0, t.M, t.sw, t.logx),
            one,
            (one.y[inv], one.B0[:, inv], one.M[inv], full(one.sw), full(one.logx)),
        )

    def specular_basis(self, s) -> jax.Array:
        return jax.vmap(lambda one: one.specular_basis(s))(self.items)

    def coefficients(self, params: Params, own_lights: bool = True) -> jax.Array:
        return jax.vmap(lambda one: one.coefficients(params, own_lights))(self.items)

    def model_residual(self, S, C) -> jax.Array:
        """(B, 3, N), the pixels last (the solvers only sum over the residual, so its
        order is free; a minor axis of 3 would not vectorise). S covers the first Ns
        pixels (the rest have no specular term)."""
        B0 = self.items.B0
        n0, ns = B0.shape[1], S.shape[-1]
        r = -self.yT
        for k in range(n0):
            r = r + C[:, k, :, None] * B0[:, k, None, :]
        spec = sum(C[:, n0 + l, :, None] * S[:, l, None, :] for l in range(S.shape[1]))
        if S.shape[1] == 0:
            return r
        return r + spec if ns == r.shape[-1] else r.at[:, :, :ns].add(spec)

    def gram_operand(self):
        return None  # its own `MT`

    def gram(self, S, MT=None):
        G0 = self.items.G0
        n0 = G0.shape[1]
        P = jnp.einsum("bln,bkn->blk", S, self.MT)  # (B, L, n0 + 3)
        GSS = jnp.einsum("bln,bmn->blm", S, S)
        GB = jnp.concatenate(
            [jnp.concatenate([G0[:, :, :n0], jnp.swapaxes(P[:, :, :n0], 1, 2)], 2),
             jnp.concatenate([P[:, :, :n0], GSS], 2)], 1
        )
        return GB, jnp.concatenate([G0[:, :, n0:], P[:, :, n0:]], 1)

    def lobe_peak(self, s) -> jax.Array:
        return self.items.lobe_peak(s)  # the same maximum over every scene's points

    def shift_target(self, C) -> "SceneBatch":
        """(C: (B, nb, 3).) Each scene's own, and the batch's yT and MT made again."""
        items = jax.vmap(lambda one, c: one.shift_target(c))(self.items, C)
        MT = jnp.swapaxes(items.M, 1, 2)[:, :, : self.MT.shape[-1]]
        return SceneBatch(items, MT, jnp.swapaxes(items.y, 1, 2), self.order)

    def map_logx(self, f) -> "SceneBatch":
        return eqx.tree_at(lambda t: t.items, self, self.items.map_logx(f))


# The model's operations on a `SceneData` or a `SceneBatch` (each type's own method).


def specular_basis(sd: SceneData | SceneBatch, s) -> jax.Array:
    """$S_{lp}(s)$, (L, N) ((B, L, N) for a batch)."""
    return sd.specular_basis(s)


def coefficients(sd: SceneData | SceneBatch, params: Params, own_lights: bool = True) -> jax.Array:
    """The (1 + 2L, 3) coefficients of the basis rows [cov, D_l..., S_l...]."""
    return sd.coefficients(params, own_lights)


def model_residual(sd: SceneData | SceneBatch, S, C) -> jax.Array:
    """Model minus target at the fitted pixels, (N, 3) ((B, 3, N) for a batch)."""
    return sd.model_residual(S, C)


def residual(sd: SceneData | SceneBatch, params: Params, own_lights: bool = True) -> jax.Array:
    """Model minus target at the fitted pixels of one scene (or batch), flattened."""
    C = sd.coefficients(params, own_lights)
    return sd.model_residual(sd.specular_basis(params.shininess), C).ravel()


def gram(sd: SceneData | SceneBatch, S, MT=None):
    """Gram matrix of the basis rows [B0; S] and their products with the target."""
    return sd.gram(S, MT)


def lobe_peak(sd: SceneData | SceneBatch, s) -> jax.Array:
    """The largest value of the specular lobe over the fitted shading points."""
    return sd.lobe_peak(s)


def shift_target(sd, C):
    """The same data with the target minus the fixed rows' part of the model."""
    return sd.shift_target(C)


def map_logx(sd, f):
    """The same data with log x replaced by `f(sw, logx)` (a batch: every scene's)."""
    return sd.map_logx(f)


def scan_batch_size(data, values: int) -> int:
    """How many of the `values` shininess values of a coarse scan to evaluate at
    once: as many as keep their specular arrays together within 2^21 entries (all
    of them, 16, 4 or 1). Beyond that they no longer stay in cache: a 512x512 fit's
    scan (133k points) runs in 30 ms four at a time, 37 ms sixteen at a time and
    48 ms one at a time; 48 DiLiGenT photographs (24x the bound) run 2-3x faster
    one at a time than sixteen. A 128x128 fit's 48 values (9k points) take 1.06 ms
    all at once and 1.19 ms sixteen at a time."""
    points = sum(sd.num_points for sd in data)
    room = (1 << 21) // max(points, 1)
    return values if room >= values else 16 if room >= 16 else 4 if room >= 4 else 1


def _batch_key(sd: SceneData) -> tuple:
    return (sd.ambient, sd.diffuse, sd.specular, sd.num_lights, sd.idx is None,
            None if sd.idx is None else sd.idx.shape[1], str(sd.y.dtype))


def _pad_to(x, axis: int, n: int):
    if x is None or x.shape[axis] == n:
        return x
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, n - x.shape[axis])
    return jnp.pad(x, pad)


def stack_scenes(data, min_batch: int = 2):
    """The scenes' `SceneData` with those of one static shape (components, number of
    lights, scheme's layout) stacked into `SceneBatch`es: each is zero-padded to the
    batch's largest pixel and point counts (zero rows add nothing to any product),
    and where the pixels are the shading points, reordered so that the pixels with
    a specular weight come first (see `SceneBatch`).

    **Returns:** `(data, where)`: a tuple of `SceneData` and `SceneBatch`, and for
    each input scene `(position in data, index in its batch or None)`.
    """
    groups: dict = {}
    for i, sd in enumerate(data):
        groups.setdefault(_batch_key(sd), []).append(i)
    out, where = [], [None] * len(data)
    for members in groups.values():
        if len(members) < min_batch:
            for i in members:
                where[i] = (len(out), None)
                out.append(data[i])
            continue
        ds = [data[i] for i in members]
        n = max(sd.y.shape[0] for sd in ds)
        if ds[0].idx is None:
            batch = _stack_reordered(ds, n)
        else:
            q = max(sd.sw.shape[1] for sd in ds)
            padded = [
                eqx.tree_at(
                    lambda t: (t.y, t.B0, t.M, t.sw, t.logx, t.idx, t.w),
                    sd,
                    (_pad_to(sd.y, 0, n), _pad_to(sd.B0, 1, n), _pad_to(sd.M, 0, n), _pad_to(sd.sw, 1, q),
                     _pad_to(sd.logx, 1, q), _pad_to(sd.idx, 0, n), _pad_to(sd.w, 0, n)),
                )
                for sd in ds
            ]
            items = jax.tree.map(lambda *xs: jnp.stack(xs), *padded)
            batch = SceneBatch(items, jnp.swapaxes(items.M, 1, 2), jnp.swapaxes(items.y, 1, 2), None)
        for j, i in enumerate(members):
            where[i] = (len(out), j)
        out.append(batch)
    return tuple(out), where


def _stack_reordered(ds, n: int) -> SceneBatch:
    """Scenes whose shading points are their pixels, each reordered so that the
    pixels with a specular weight come first, stacked (host side)."""
    host = [jax.tree.map(np.asarray, sd) for sd in ds]
    active = [np.any(h.sw > 0, axis=0) for h in host]  # (N_i,)
    ns = min(bucket(max(int(a.sum()) for a in active)), n)
    orders, parts = [], []
    for h, a in zip(host, active):
        order = np.argsort(~np.pad(a, (0, n - len(a))), kind="stable").astype(np.int32)
        orders.append(order)
        pad = lambda x, axis: np.pad(x, [(0, n - x.shape[axis]) if i == axis else (0, 0) for i in range(x.ndim)])  # noqa: E731
        parts.append((pad(h.y, 0)[order], pad(h.B0, 1)[:, order], pad(h.M, 0)[order],
                      pad(h.sw, 1)[:, order][:, :ns], pad(h.logx, 1)[:, order][:, :ns]))
    y, B0, M, sw, logx = (jnp.asarray(np.stack([p[k] for p in parts]), ds[0].y.dtype) for k in range(5))
    dt = ds[0].y.dtype
    stack = lambda key: jnp.asarray(np.stack([getattr(h, key) for h in host]), dt)  # noqa: E731
    first = ds[0]
    items = SceneData(
        y=y, B0=B0, M=M, G0=stack("G0"), sw=sw, logx=logx, idx=None, w=None,
        L_a=stack("L_a"), L_d=stack("L_d"), L_s=stack("L_s"), count=stack("count"),
        ambient=first.ambient, diffuse=first.diffuse, specular=first.specular,
    )
    MT = jnp.asarray(np.swapaxes(M, 1, 2)[:, :, :ns], dt)
    return SceneBatch(items, MT, jnp.asarray(np.swapaxes(y, 1, 2), dt), jnp.asarray(np.stack(orders)))


def scene_item(data, loc) -> SceneData:
    """One scene's `SceneData` from `stack_scenes`' output and its `where` entry."""
    d, j = loc
    return data[d] if j is None else data[d].item(j)


# -- preparation -----------------------------------------------------------------


def factors_at_points(frame: Frame, sel=None):
    """The lights' factors at the frame's shading points and the scheme's pixel map.

    Returns `cosd, sw, logx` of shape (L, Q) (diffuse factor times attenuation,
    specular weight, log x_s), `idx, w` of shape (h, w, K) and the coverage, bottom
    row first (raster order). `sel`, for a scheme whose points are the samples
    (`pixel_map` the identity): only those points (raster-order indices), Q = len(sel)."""
    spec = frame.spec
    at = frame.points()
    pts = at.points
    if sel is not None:
        pts = jax.tree.map(lambda a: jnp.broadcast_to(a, at.raster.resolution).reshape(-1)[sel], pts)
    e = frame.camera.eye_direction(pts.p)
    shape = pts.shape
    want_d = "diffuse" in spec.components
    want_s = "specular" in spec.components
    raster = at.raster
    if getattr(raster, "normal_map", None) is not None and (want_d or want_s):
        # a normal-mapped mesh: its normals at the points, as the renderer takes them
        if spec.shading == "flat_face":
            raise SceneError(FLAT_FACE_NORMAL_MAP)
        n = perturb(pts.n, pts.tangent, pts.uv, raster.normal_map, getattr(raster, "normal_quads", None))
        pts = eqx.tree_at(lambda q: q.n, pts, n)

    def factors(light):
        cos_d, (log_x, visible), att = light_terms(pts.p, pts.n, e, light, specular_gate=spec.specular_gate)
        a = jnp.ones(shape, cos_d.dtype) if att is None else jnp.broadcast_to(att, shape)
        cosd = jnp.broadcast_to(cos_d, shape) * a if want_d else jnp.zeros(shape, cos_d.dtype)
        sw = jnp.where(visible, a, 0) if want_s else jnp.zeros(shape, cos_d.dtype)
        return cosd.reshape(-1), sw.reshape(-1), jnp.broadcast_to(log_x, shape).reshape(-1)

    out = [jax.vmap(factors)(group) for group in frame.light_groups]
    if out:  # in group_lights' order
        cosd, sw, logx = (jnp.concatenate([o[i] for o in out]) for i in range(3))
    else:
        cosd = sw = logx = jnp.zeros((0, int(np.prod(shape))), jnp.result_type(pts.p[0]))
    idx, wts = at.pixel_map()
    return cosd, sw, logx, idx, wts, at.covered


_point_factors = FrameProgram(factors_at_points)


def bucket(n: int) -> int:
    """n rounded up to one of a few sizes (at most 12.5% more, at least 1024)."""
    if n <= 1024:
        return 1024
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def check_target(scene, target, what="target") -> np.ndarray:
    """The target as an (H, W, 3 or 4) array of floats (float32 or float64 as given,
    integers as float64: the fitted pixels are taken to float64 as they are
    gathered, not the whole image), or a FitError naming the mismatch."""
    h, w = scene.camera.height, scene.camera.width
    try:
        arr = np.asarray(target)
    except Exception as err:  # noqa: BLE001
        raise FitError(f"{what}: not an image array ({err})") from None
    if arr.ndim != 3 or arr.shape[:2] != (h, w) or arr.shape[2] not in (3, 4):
        raise FitError(
            f"{what}: expected {h}x{w} pixels with 3 (RGB) or 4 (RGBA) channels, the camera's "
            f"size, got an array of shape {tuple(arr.shape)}"
        )
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)) or arr.dtype == bool:
        raise FitError(f"{what}: expected numbers, got dtype {arr.dtype}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    finite = arr if np.isfinite(arr).all() else np.where(np.isfinite(arr), arr, 0)
    big = max(float(np.max(finite, initial=0)), -float(np.min(finite, initial=0)))
    if big > LIMITS["max_abs"]:
        raise FitError(f"{what}: values must be at most {LIMITS['max_abs']:g} in magnitude (float32 arithmetic), got {big:g}")
    return arr


def used_pixels(tgt, cov, mask, saturation, H, W):
    """Which pixels are fitted, and the counts of those left out (and why).

    (Channel by channel: numpy reduces over a last axis of 3 or 4 ten times slower.)"""
    chans = [tgt[..., c] for c in range(tgt.shape[2])]
    if np.isfinite(tgt).all():
        finite = np.ones((H, W), bool)
    else:
        finite = np.logical_and.reduce([np.isfinite(ch) for ch in chans])
    counts = {"total": H * W, "nonfinite": H * W - int(np.count_nonzero(finite))}
    used = finite
    if len(chans) == 4:
        opaque = finite & (chans[3] >= 1)
        counts["alpha_below_1"] = H * W - int(np.count_nonzero(opaque))
        used = used & opaque
    if saturation is not None:
        # A channel at or above `saturation` (and finite) saturates its pixel (compared
        # in float64, whatever the target's type).
        level = np.float64(saturation)
        sat = np.logical_or.reduce([(ch >= level) & (ch < np.inf) for ch in chans[:3]])
        counts["saturated"] = int(np.count_nonzero(sat))
        used = used & ~sat
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (H, W):
            raise FitError(f"mask: expected {H}x{W} (the camera's size), got shape {tuple(m.shape)}")
        m = m.astype(bool)
        counts["masked_out"] = H * W - int(np.count_nonzero(m))
        used = used & m
    covered = cov > 0
    counts["not_covered"] = H * W - int(np.count_nonzero(covered))
    used = used & covered
    counts["used"] = int(np.count_nonzero(used))
    return used, counts


def point_factors(scene, dtype, lights=None, frame=None):
    """`_point_factors` of a concrete scene as numpy arrays, the lights in their order:
    the scene's own, or `lights` (any lights, at the scene's shading points);
    `frame`: the scene's `Frame`, when already prepared (its lights are replaced).

    **Returns:** `(cosd, sw, logx, idx, w, covered)`, as `_point_factors` does.
    """
    return dispatch_point_factors(scene, dtype, lights, frame)()


def dispatch_point_factors(scene, dtype, lights=None, frame=None):
    """`point_factors`, dispatched (JAX runs it asynchronously): returns the function
    that waits for it and returns its arrays."""
    lights = scene.lights if lights is None else tuple(lights)
    if frame is None:
        frame = _prepare.prepare(scene, dtype=dtype, lights=lights)
    elif lights is not scene.lights:
        frame = frame.with_lights(lights)
    out = _point_factors(frame)

    def fetch():
        cosd, sw, logx, idx, wts, smask = (np.asarray(a) for a in out)
        if len(lights):  # back to the given order of lights
            back = np.argsort(np.asarray(group_order(lights)))
            cosd, sw, logx = cosd[back], sw[back], logx[back]
        return cosd, sw, logx, idx, wts, smask

    return fetch


def prepare(scene, target, *, mask=None, dtype=np.float64, saturation=None, what="target", factors=None, host=False):
    """Rasterize once and precompute the fitting model of one scene and its target
    (`factors`: the scene's `point_factors`, when already known; `host=True` keeps
    the arrays in numpy, for callers that stack many before one transfer).

    **Returns:** `(SceneData, counts, used)`: counts of the pixels left out (and why),
    and the (H, W) boolean image of the fitted pixels (top row first).
    """
    if factors is None:
        return prepare_many([scene], [target], [mask], dtype=dtype, saturation=saturation, whats=[what])[0]
    tgt = check_target(scene, target, what)
    return _scene_data(scene, tgt, (*factors, None), mask, np.dtype(dtype), saturation, host)


def prepare_many(scenes, targets, masks=None, *, dtype=np.float64, saturation=None, whats=None, ahead=None):
    """`prepare` for many scenes: those that share their geometry, camera and options
    (photographs of one object under different lights) are rasterized once
    (`_prepare.prepare_shared`), and the factors of all their lights are evaluated
    in one program, at the covered samples only where the scheme's points are the
    samples.

    `ahead(i, n)`: called, for a scene `i` rasterized alone whose pixels are its
    shading points, with its number of fitted pixels once the coverage is known and
    before its factors are computed (`direct_data_spec` then gives its data's shapes).

    **Returns:** one `(SceneData, counts, used)` per scene, in order.
    """
    n = len(scenes)
    masks = [None] * n if masks is None else list(masks)
    whats = [f"target[{i}]" for i in range(n)] if whats is None else list(whats)
    tgts = [check_target(sc, tg, w) for sc, tg, w in zip(scenes, targets, whats)]
    dt = np.dtype(dtype)
    out = [None] * n
    for members, frame in _prepare.prepare_shared(scenes, dt):
        told = None
        if ahead is not None and len(members) == 1:
            i = members[0]

            def told(covered, i=i):
                H, W = covered.shape
                _, counts = used_pixels(tgts[i], covered[::-1], masks[i], saturation, H, W)
                if counts["used"]:
                    ahead(i, counts["used"])

        for i, f in zip(members, _group_factors(frame, [scenes[i] for i in members], dt, told)):
            out[i] = _scene_data(scenes[i], tgts[i], f, masks[i], dt, saturation)
    return out


def _group_factors(frame: Frame, scenes, dt, told=None) -> list:
    """The point factors of scenes that share their shading points (`frame`: under
    the lights of all of them, in order), in one call. Returns, per scene, `(cosd,
    sw, logx, idx, wts, covered, sel)` (`sel`: the raster-order samples the factors'
    columns stand for, or None when they are the scheme's points). `told(covered)`:
    called with the coverage (raster order) before the factors, where the scheme's
    points are the samples."""
    lights = tuple(light for sc in scenes for light in sc.lights)
    sel = sel_pad = None
    if frame.spec.shading == "phong" and frame.spec.supersample == 1:
        covered = frame.source.covered(np.asarray(frame.vis))
        if told is not None:
            told(covered)
        sel = np.flatnonzero(covered.ravel()).astype(np.int32)
        sel_pad = to_device(np.pad(sel, (0, bucket(len(sel)) - len(sel))), dt)
    cosd, sw, logx, idx, wts, smask = (np.asarray(a) for a in _point_factors(frame, sel_pad))
    if lights:  # back to the scenes' order of lights
        back = np.argsort(np.asarray(group_order(lights)))
        cosd, sw, logx = cosd[back], sw[back], logx[back]
    out, off = [], 0
    for sc in scenes:
        rows = slice(off, off + len(sc.lights))
        off += len(sc.lights)
        out.append((cosd[rows], sw[rows], logx[rows], idx, wts, smask, sel))
    return out


class _Layout(NamedTuple):
    """Where each pixel's model comes from, whatever its target: the pixels top row
    first, each as `kk * K` entries (its k x k samples side by side)."""

    idx: np.ndarray  # (H W, kk K) shading point of each entry
    w: np.ndarray  # (H W, kk K) its weight (float64, the box filter included)
    cov: np.ndarray  # (H W,) covered fraction of the pixel's samples
    column: np.ndarray | None  # (H W,) the factors' column of a pixel that is one shading point


def _layout(idx, wts, smask, sel, H, W, k, per_pixel) -> _Layout:
    """The `_Layout` of a scheme's pixel map (`idx`, `wts`, coverage `smask`, bottom
    row first; `sel`: the raster-order samples the factors' columns stand for)."""
    kk = k * k
    K = idx.shape[-1]
    flat = lambda a: a[::-1].reshape(H, k, W, k, K).swapaxes(1, 2).reshape(H * W, kk * K)  # noqa: E731
    idx_px = flat(idx)
    w_px = (flat(wts) / kk).astype(np.float64)
    cov = smask[::-1].reshape(H, k, W, k).mean(axis=(1, 3)).ravel()
    column = None
    if sel is not None or (K == 1 and kk == 1 and per_pixel):
        # Each pixel is one shading point (the per-pixel scheme). The factors'
        # columns are the covered samples `sel` (sorted; a fitted pixel is covered,
        # so it is among them), or every sample (`sel` None: `point_factors`).
        column = idx_px[:, 0] if sel is None else np.searchsorted(sel, idx_px[:, 0])
    return _Layout(idx_px, w_px, cov, column)


def _scene_data(scene, tgt, factors, mask, dt, saturation, host=False):
    cosd, sw, logx, idx, wts, smask, sel = factors
    H, W = scene.camera.height, scene.camera.width
    put = on_host if host else to_device
    lay = _layout(idx, wts, smask, sel, H, W, scene.supersample, scene.shading == "phong")
    used, counts = used_pixels(tgt, lay.cov.reshape(H, W), mask, saturation, H, W)
    sel_used = np.flatnonzero(used.ravel())
    n = len(sel_used)
    L = len(scene.lights)
    n_pad = bucket(n) - n  # zero-padded to a few sizes, so that fits of similar targets share a program
    # (The gathers by `take`: 3x faster than numpy's fancy indexing.)
    cov_u = lay.cov.take(sel_used)
    # [B0^T | y], (n + n_pad, 1 + L + 3): coverage, the diffuse factors, the target
    # minus the background's share.
    M = np.zeros((n + n_pad, 1 + L + 3))
    M[:n, 0] = cov_u
    bg = np.asarray(scene.background, np.float64)
    rows = tgt.reshape(H * W, tgt.shape[2]).take(sel_used, axis=0)
    for c in range(3):
        M[:n, 1 + L + c] = rows[:, c] - bg[c] * (1 - cov_u)
    if lay.column is not None:
        q = lay.column.take(sel_used)
        w0 = lay.w[:, 0].take(sel_used)
        M[:n, 1 : 1 + L] = (cosd.take(q, axis=1) * w0).T
        Q = n
        sw_q, logx_q = sw.take(q, axis=1) * w0, logx.take(q, axis=1)
        idx_j = w_j = None
    else:
        idx_u, w_u = lay.idx[sel_used], lay.w[sel_used]
        uq, inv = np.unique(idx_u, return_inverse=True)
        inv = inv.reshape(idx_u.shape)
        Q = len(uq)
        sw_q, logx_q = sw[:, uq], logx[:, uq]
        M[:n, 1 : 1 + L] = np.sum(cosd[:, uq][:, inv] * w_u, axis=-1).T
        idx_j = put(np.pad(inv, ((0, n_pad), (0, 0))), dt)
        w_j = put(np.pad(w_u, ((0, n_pad), (0, 0))), dt)
    Qp = bucket(Q)
    sw_p, logx_p = np.zeros((L, Qp), dt), np.zeros((L, Qp), dt)
    sw_p[:, :Q], logx_p[:, :Q] = sw_q, logx_q
    M_dt = on_host(M, dt)  # on the host, y and B0 are views of it
    leaves = [
        put(M_dt[:, 1 + L :], dt),  # y
        put(M_dt[:, : 1 + L].T, dt),  # B0
        put(M_dt, dt),
        put(M[:, : 1 + L].T @ M, dt),  # G0, from the float64 values
        put(sw_p, dt),
        put(logx_p, dt),
        idx_j,
        w_j,
        _colours(scene, "L_a", dt, put),
        _colours(scene, "L_d", dt, put),
        _colours(scene, "L_s", dt, put),
        put(float(3 * n), dt),  # count
    ]
    treedef = _scene_data_def(*(c in scene.components for c in COMPONENTS), idx_j is None)
    sd = jax.tree_util.tree_unflatten(treedef, [x for x in leaves if x is not None])  # None: no leaf
    return sd, counts, used


def direct_data_spec(scene, n: int, dt) -> "SceneData":
    """The shapes (`jax.ShapeDtypeStruct`s) of the `SceneData` that `_scene_data`
    builds for a scene whose pixels are its shading points (the per-pixel scheme at
    one sample a pixel) with `n` fitted pixels: known once the coverage is, before
    the factors are computed, so that the solve can compile meanwhile
    (`fit._fit.setup`). `tests/test_fit.py` checks it against `_scene_data`."""
    L = len(scene.lights)
    N = bucket(n)  # the pixels, zero-padded; the shading points are the pixels
    dt = np.dtype(dt)
    s = lambda *shape: jax.ShapeDtypeStruct(shape, dt)  # noqa: E731
    leaves = [s(N, 3), s(1 + L, N), s(N, 1 + L + 3), s(1 + L, 1 + L + 3), s(L, N), s(L, N),
              s(L, 3), s(L, 3), s(L, 3), s()]
    treedef = _scene_data_def(*(c in scene.components for c in COMPONENTS), True)
    return jax.tree_util.tree_unflatten(treedef, leaves)


COMPONENTS = ("ambient", "diffuse", "specular")


@functools.lru_cache(maxsize=16)
def _scene_data_def(ambient: bool, diffuse: bool, specular: bool, direct: bool):
    """The tree structure of a `SceneData` (its leaves in field order; `direct`: no
    `idx` and `w`), so that `_scene_data` builds one from its leaves without
    equinox's checks (35 us of a 1 ms set-up)."""
    z = np.zeros(0)
    sd = SceneData(*([z] * 6), None if direct else z, None if direct else z, *([z] * 4), ambient, diffuse, specular)
    return jax.tree_util.tree_structure(sd)


def on_host(x, dtype):
    """`to_device`'s cast (floats to `dtype`, ints to int32), kept in numpy."""
    a = np.asarray(x)
    return a.astype(np.int32 if np.issubdtype(a.dtype, np.integer) else dtype, copy=False)


def _colours(scene, key, dt, put=to_device):
    return put(np.reshape([np.asarray(getattr(l, key), np.float64) for l in scene.lights], (-1, 3)), dt)


def model_image(sd: SceneData, used, background, params: Params, own_lights: bool = True) -> np.ndarray:
    """The fitted model as an (H, W, 3) numpy image (NaN where not fitted)."""
    r = residual(sd, params, own_lights).reshape(-1, 3) + sd.y
    n = int(np.sum(used))
    r = np.asarray(r, np.float64)[:n]
    cov = np.asarray(sd.B0[0], np.float64)[:n]
    r = r + np.asarray(background, np.float64) * (1 - cov)[:, None]
    out = np.full(used.shape + (3,), np.nan)
    out[used] = r
    return out
