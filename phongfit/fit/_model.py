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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._render import RenderSpec, mesh_raster, scene_parts, to_device, to_jax, visibility_of
from .._scene_io import LIMITS
from .._schemes import SCHEMES
from .._shading import group_lights, group_order, light_terms
from ._params import FitError, Params


class SceneData(eqx.Module):
    """One scene and its target, reduced to the pixels that are fitted (N of them)."""

    y: jax.Array  # (N, 3) target minus the background's share
    B0: jax.Array  # (1 + L, N): coverage, then the diffuse factor of each light
    M: jax.Array  # (N, 1 + L + 3): B0's rows and the target side by side
    G0: jax.Array  # (1 + L, 1 + L + 3): B0 M
    sw: jax.Array  # (L, Q) specular weight at the shading points (0 where x_s = 0)
    logx: jax.Array  # (L, Q) log x_s (0 where x_s = 0)
    idx: jax.Array | None  # (N, M) shading point of each pixel entry, None: Q = pixels
    w: jax.Array | None  # (N, M) interpolation and box-filter weights
    L_a: jax.Array  # (L, 3) the scene's light colours
    L_d: jax.Array
    L_s: jax.Array
    count: jax.Array  # the number of fitted values, 3 N (the arrays are zero-padded beyond N)
    ambient: bool = eqx.field(static=True)
    diffuse: bool = eqx.field(static=True)
    specular: bool = eqx.field(static=True)

    @property
    def num_lights(self) -> int:
        return int(self.sw.shape[0])


def specular_basis(sd: SceneData, s) -> jax.Array:
    """$S_{lp}(s)$, (L, N): the only part of the image that costs anything per iteration."""
    e = sd.sw * jnp.exp(s * sd.logx)  # (L, Q); logx <= 0, so no overflow
    if sd.idx is None:
        return e
    return jnp.sum(e[:, sd.idx] * sd.w, axis=-1)


def coefficients(sd: SceneData, params: Params, own_lights: bool = True) -> jax.Array:
    """The (1 + 2L, 3) coefficients of the basis rows [cov, D_l..., S_l...]; the
    lights' colours are the scene's own (`own_lights`) or those of `params`."""
    dt = sd.y.dtype
    n = sd.num_lights
    if own_lights or not n:
        L = [sd.L_a, sd.L_d, sd.L_s]
    else:
        L = [jnp.stack([getattr(l, k) for l in params.lights]) for k in ("L_a", "L_d", "L_s")]
    ca = jnp.broadcast_to(params.rho_a, (3,)) * jnp.sum(L[0], 0) if sd.ambient else jnp.zeros(3, dt)
    cd = jnp.broadcast_to(params.rho_d, (3,)) * L[1] if sd.diffuse else jnp.zeros((n, 3), dt)
    cs = jnp.broadcast_to(params.rho_s, (3,)) * L[2] if sd.specular else jnp.zeros((n, 3), dt)
    return jnp.concatenate([ca[None], cd, cs], 0)


def model_residual(sd: SceneData, S, C) -> jax.Array:
    """Model minus target at the fitted pixels, (N, 3)."""
    n0 = sd.B0.shape[0]
    return sd.B0.T @ C[:n0] + S.T @ C[n0:] - sd.y


def residual(sd: SceneData, params: Params, own_lights: bool = True) -> jax.Array:
    """Model minus target at the fitted pixels of one scene, flattened."""
    C = coefficients(sd, params, own_lights)
    return model_residual(sd, specular_basis(sd, params.shininess), C).ravel()


def gram(sd: SceneData, S):
    """Gram matrix of the basis rows [B0; S], (nb, nb), and their products with the
    target, (nb, 3). The rows of B0 are fixed: their part is precomputed (`sd.G0`)."""
    n0 = sd.B0.shape[0]
    P = S @ sd.M  # (L, n0 + 3): S against B0's rows and the target, in one pass
    GSS = S @ S.T
    GB = jnp.concatenate(
        [jnp.concatenate([sd.G0[:, :n0], P[:, :n0].T], 1), jnp.concatenate([P[:, :n0], GSS], 1)], 0
    )
    By = jnp.concatenate([sd.G0[:, n0:], P[:, n0:]], 0)
    return GB, By


def lobe_peak(sd: SceneData, s) -> jax.Array:
    """The largest value of the specular lobe over the fitted shading points."""
    lobe = jnp.where(sd.sw > 0, jnp.exp(s * sd.logx), 0)
    return jnp.max(lobe) if lobe.size else jnp.zeros((), lobe.dtype)


# -- preparation -----------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("spec",))
def _point_factors(parts, tri_id, spec: RenderSpec):
    """The lights' factors at the scheme's shading points and the scheme's pixel map.

    Returns `cosd, sw, logx` of shape (L, Q) (diffuse factor times attenuation,
    specular weight, log x_s), `idx, w` of shape (h, w, K) and the coverage, bottom
    row first (raster order)."""
    raster = mesh_raster(parts, spec, tri_id)
    recipe = SCHEMES[spec.shading]
    pts = recipe.points(raster)
    e = parts.camera.eye_direction(pts.p)
    shape = pts.shape
    want_d = "diffuse" in spec.components
    want_s = "specular" in spec.components

    def factors(light):
        cos_d, (log_x, visible), att = light_terms(pts.p, pts.n, e, light, specular_gate=spec.specular_gate)
        a = jnp.ones(shape, cos_d.dtype) if att is None else jnp.broadcast_to(att, shape)
        cosd = jnp.broadcast_to(cos_d, shape) * a if want_d else jnp.zeros(shape, cos_d.dtype)
        sw = jnp.where(visible, a, 0) if want_s else jnp.zeros(shape, cos_d.dtype)
        return cosd.reshape(-1), sw.reshape(-1), jnp.broadcast_to(log_x, shape).reshape(-1)

    out = [jax.vmap(factors)(group) for group in parts.light_groups]
    if out:  # in group_lights' order
        cosd, sw, logx = (jnp.concatenate([o[i] for o in out]) for i in range(3))
    else:
        cosd = sw = logx = jnp.zeros((0, int(np.prod(shape))), jnp.result_type(pts.p[0]))
    idx, wts = recipe.pixel_map(raster)
    return cosd, sw, logx, idx, wts, raster.covered


def bucket(n: int) -> int:
    """n rounded up to one of a few sizes (at most 12.5% more, at least 1024)."""
    if n <= 1024:
        return 1024
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def check_target(scene, target, what="target") -> np.ndarray:
    """The target as an (H, W, 3 or 4) float64 array, or a FitError naming the mismatch."""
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
    arr = arr.astype(np.float64)
    big = np.max(np.abs(np.where(np.isfinite(arr), arr, 0)), initial=0)
    if big > LIMITS["max_abs"]:
        raise FitError(f"{what}: values must be at most {LIMITS['max_abs']:g} in magnitude (float32 arithmetic), got {big:g}")
    return arr


def _used_pixels(tgt, cov, mask, saturation, H, W):
    """Which pixels are fitted, and the counts of those left out (and why)."""
    rgb = tgt[..., :3]
    finite = np.all(np.isfinite(tgt), axis=-1)
    counts = {"total": H * W, "nonfinite": int(np.sum(~finite))}
    used = finite.copy()
    if tgt.shape[2] == 4:
        opaque = np.where(finite, tgt[..., 3], 0) >= 1
        counts["alpha_below_1"] = int(np.sum(~opaque))
        used &= opaque
    if saturation is not None:
        sat = np.any(np.where(np.isfinite(rgb), rgb, 0) >= saturation, axis=-1)
        counts["saturated"] = int(np.sum(sat))
        used &= ~sat
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (H, W):
            raise FitError(f"mask: expected {H}x{W} (the camera's size), got shape {tuple(m.shape)}")
        m = m.astype(bool)
        counts["masked_out"] = int(np.sum(~m))
        used &= m
    covered = cov > 0
    counts["not_covered"] = int(np.sum(~covered))
    used &= covered
    counts["used"] = int(np.sum(used))
    return used, counts


def point_factors(scene, dtype, lights=None):
    """`_point_factors` of a concrete scene as numpy arrays, the lights in their order:
    the scene's own, or `lights` (any lights, at the scene's shading points).

    **Returns:** `(cosd, sw, logx, idx, w, covered)`, as `_point_factors` does.
    """
    dt = np.dtype(dtype)
    lights = scene.lights if lights is None else tuple(lights)
    parts = scene_parts(scene, dt)
    if lights is not scene.lights:
        parts = eqx.tree_at(lambda p: p.light_groups, parts, to_jax(group_lights(lights, np), dt))
    out = _point_factors(parts, visibility_of(scene, dt), RenderSpec.of(scene))
    cosd, sw, logx, idx, wts, smask = (np.asarray(a) for a in out)
    if len(lights):  # back to the given order of lights
        back = np.argsort(np.asarray(group_order(lights)))
        cosd, sw, logx = cosd[back], sw[back], logx[back]
    return cosd, sw, logx, idx, wts, smask


def prepare(scene, target, *, mask=None, dtype=np.float64, saturation=None, what="target", factors=None, host=False):
    """Rasterize once and precompute the fitting model of one scene and its target
    (`factors`: the scene's `point_factors`, when already known; `host=True` keeps
    the arrays in numpy, for callers that stack many before one transfer).

    **Returns:** `(SceneData, counts, used)`: counts of the pixels left out (and why),
    and the (H, W) boolean image of the fitted pixels (top row first).
    """
    tgt = check_target(scene, target, what)
    H, W = scene.camera.height, scene.camera.width
    k = scene.supersample
    dt = np.dtype(dtype)
    put = _on_host if host else to_device
    cosd, sw, logx, idx, wts, smask = point_factors(scene, dt) if factors is None else factors
    # Top row first, then the k x k samples of each pixel side by side.
    kk = k * k
    K = idx.shape[-1]
    idx_px = idx[::-1].reshape(H, k, W, k, K).swapaxes(1, 2).reshape(H, W, kk * K)
    w_px = wts[::-1].reshape(H, k, W, k, K).swapaxes(1, 2).reshape(H, W, kk * K) / kk
    cov = smask[::-1].reshape(H, k, W, k).mean(axis=(1, 3))
    used, counts = _used_pixels(tgt, cov, mask, saturation, H, W)
    sel = np.flatnonzero(used.ravel())
    idx_u = idx_px.reshape(H * W, -1)[sel]
    w_u = w_px.reshape(H * W, -1)[sel].astype(np.float64)
    cov_u = cov.ravel()[sel]
    bg = np.asarray(scene.background, np.float64)
    y = tgt[..., :3].reshape(H * W, 3)[sel] - bg * (1 - cov_u)[:, None]
    if scene.shading == "phong" and k == 1:
        q = idx_u[:, 0]
        sw_q, logx_q = sw[:, q] * w_u[:, 0], logx[:, q]
        D = cosd[:, q] * w_u[:, 0]
        idx_j = w_j = None
    else:
        uq, inv = np.unique(idx_u, return_inverse=True)
        inv = inv.reshape(idx_u.shape)
        sw_q, logx_q = sw[:, uq], logx[:, uq]
        D = np.sum(cosd[:, uq][:, inv] * w_u, axis=-1)
        idx_j, w_j = inv, w_u
    B0 = np.concatenate([cov_u[None], D.reshape(len(scene.lights), -1)], 0)
    # Zero-padded to a few sizes, so that fits of similar targets share a compiled program.
    n_pad = bucket(len(sel)) - len(sel)
    B0 = np.pad(B0, ((0, 0), (0, n_pad)))
    y = np.pad(y, ((0, n_pad), (0, 0)))
    M = np.concatenate([B0.T, y], 1)
    q_pad = bucket(sw_q.shape[1]) - sw_q.shape[1]
    sw_q = np.pad(sw_q, ((0, 0), (0, q_pad)))
    logx_q = np.pad(logx_q, ((0, 0), (0, q_pad)))
    if idx_j is not None:
        idx_j = put(np.pad(idx_j, ((0, n_pad), (0, 0))), dt)
        w_j = put(np.pad(w_j, ((0, n_pad), (0, 0))), dt)
    sd = SceneData(
        y=put(y, dt),
        B0=put(B0, dt),
        M=put(M, dt),
        G0=put(B0 @ M, dt),
        sw=put(sw_q, dt),
        logx=put(logx_q, dt),
        idx=idx_j,
        w=w_j,
        L_a=_colours(scene, "L_a", dt, put),
        L_d=_colours(scene, "L_d", dt, put),
        L_s=_colours(scene, "L_s", dt, put),
        count=put(float(3 * len(sel)), dt),
        ambient="ambient" in scene.components,
        diffuse="diffuse" in scene.components,
        specular="specular" in scene.components,
    )
    return sd, counts, used


def _on_host(x, dtype):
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
