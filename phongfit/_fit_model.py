r"""The fitting model: rasterize once, precompute, then shade only what the material changes.

For fixed geometry, camera and light positions, every scheme's image is, per pixel
$p$ and channel $c$,

$$I_{pc} = \text{bg}_c (1 - \text{cov}_p) + \rho_{a,c} \textstyle\sum_l L_{a,lc}\,\text{cov}_p
  + \sum_l \rho_{d,c} L_{d,lc}\, D_{lp} + \sum_l \rho_{s,c} L_{s,lc}\, S_{lp}(s)$$

where `cov` is the covered fraction of the pixel's samples, $D_{lp}$ the (interpolated,
box-filtered) diffuse factor $\max(-n\cdot l, 0)/\text{att}$ of light $l$, and

$$S_{lp}(s) = \textstyle\sum_m w_{pm}\, a_{lq}\, \exp(s \log x_{lq}),\quad q = q_{pm}$$

the specular factor at the shading points $q$ (pixel samples for Phong, vertices for
Gouraud, faces for flat), interpolated with the weights $w_{pm}$ (barycentrics and the
box filter). Everything but $\exp(s \log x)$ and the small sums is precomputed here,
once per fit: `prepare` rasterizes and evaluates `light_factors` at the shading points.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import face_normals
from ._raster import interpolate, rasterize
from ._render import to_jax, transform
from ._scene import Scene
from ._shading import light_factors
from ._misc import safe_normalize


class FitError(ValueError):
    """A fit cannot be set up (bad target, bad `free`, nothing to fit); one line."""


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
        return int(self.L_a.shape[0])


def specular_basis(sd: SceneData, s) -> jax.Array:
    """$S_{lp}(s)$, (L, N): the only part of the image that costs anything per iteration."""
    e = sd.sw * jnp.exp(s * sd.logx)  # (L, Q); logx <= 0, so no overflow
    if sd.idx is None:
        return e
    return jnp.sum(e[:, sd.idx] * sd.w, axis=-1)


def coefficients(sd: SceneData, rho_a, rho_d, rho_s, L_a, L_d, L_s) -> jax.Array:
    """The (1 + 2L, 3) coefficients of the basis rows [cov, D_l..., S_l...]."""
    dt = sd.y.dtype
    n = sd.num_lights
    ca = jnp.broadcast_to(rho_a, (3,)) * jnp.sum(L_a, 0) if sd.ambient else jnp.zeros(3, dt)
    cd = jnp.broadcast_to(rho_d, (3,)) * L_d if sd.diffuse else jnp.zeros((n, 3), dt)
    cs = jnp.broadcast_to(rho_s, (3,)) * L_s if sd.specular else jnp.zeros((n, 3), dt)
    return jnp.concatenate([ca[None], cd, cs], 0)


def model_residual(sd: SceneData, S, C) -> jax.Array:
    """Model minus target at the fitted pixels, (N, 3)."""
    n0 = sd.B0.shape[0]
    return sd.B0.T @ C[:n0] + S.T @ C[n0:] - sd.y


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


# -- preparation -----------------------------------------------------------------


@eqx.filter_jit
def _point_factors(scene: Scene, geom, frags, shading: str, components: tuple):
    """Light factors at the shading points and the per-sample (index, weight) entries.

    Returns `cosd, sw, logx` of shape (L, Q0) and `idx, w` of shape (h, w, K),
    bottom row first (raster order)."""
    faces = scene.mesh.faces
    eye = scene.camera.eye
    mask = frags.mask
    h, w = mask.shape
    dt = geom.pos_world.dtype
    if shading == "phong":
        p = interpolate(geom.pos_world, frags, faces, mode="smooth").reshape(-1, 3)
        n = safe_normalize(interpolate(geom.n_world, frags, faces, mode="smooth")).reshape(-1, 3)
        idx = jnp.arange(h * w, dtype=jnp.int32).reshape(h, w, 1)
        wts = mask.astype(dt)[..., None]
    elif shading == "gouraud":
        p, n = geom.pos_world, geom.n_world
        t = jnp.where(mask, frags.tri_id, 0)
        idx = faces[t]
        wts = jnp.where(mask[..., None], frags.bary, 0)
    else:
        k = 2 if scene.provoking_vertex == "last" else 0
        v = faces[:, k]
        p = geom.pos_world[v]
        n = geom.n_world[v] if shading == "flat" else face_normals(geom.pos_world, faces)
        idx = jnp.where(mask, frags.tri_id, 0)[..., None]
        wts = mask.astype(dt)[..., None]
    want_d = "diffuse" in components
    want_s = "specular" in components
    cosd, sw, logx = [], [], []
    for light in scene.lights:
        c, x, att = light_factors(
            p, n, eye, light, specular=True, diffuse=True, specular_gate=scene.specular_gate
        )
        a = jnp.ones_like(c) if att is None else att
        cosd.append(c * a if want_d else jnp.zeros_like(c))
        positive = x > 0
        sw.append(jnp.where(positive, a, 0) if want_s else jnp.zeros_like(c))
        logx.append(jnp.where(positive, jnp.log(jnp.where(positive, x, 1)), 0))
    return jnp.stack(cosd), jnp.stack(sw), jnp.stack(logx), idx, wts, mask


def bucket(n: int) -> int:
    """n rounded up to one of a few sizes (at most 12.5% more, at least 1024)."""
    if n <= 1024:
        return 1024
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def check_target(scene: Scene, target, what="target") -> np.ndarray:
    """The target as an (H, W, 3 or 4) float array, or a FitError naming the mismatch."""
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
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise FitError(f"{what}: expected numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def prepare(scene: Scene, target, *, mask=None, dtype=None, saturation=None, what="target"):
    """Rasterize once and precompute the fitting model of one scene and its target.

    **Returns:** `(SceneData, counts, used)`: counts of the pixels left out (and why),
    and the (H, W) boolean image of the fitted pixels (top row first).
    """
    tgt = check_target(scene, target, what)
    H, W = scene.camera.height, scene.camera.width
    k = scene.supersample
    sj = to_jax(scene, dtype)
    dt = sj.camera.eye.dtype
    geom = transform(sj)
    frags = rasterize(geom.pos_clip, sj.mesh.faces, (H * k, W * k))
    cosd, sw, logx, idx, wts, smask = _point_factors(sj, geom, frags, scene.shading, scene.components)
    # Top row first, then the k x k samples of each pixel side by side.
    kk = k * k
    K = idx.shape[-1]

    idx_px = np.asarray(idx)[::-1].reshape(H, k, W, k, K).swapaxes(1, 2).reshape(H, W, kk * K)
    w_px = np.asarray(wts)[::-1].reshape(H, k, W, k, K).swapaxes(1, 2).reshape(H, W, kk * K) / kk
    cov = np.asarray(smask)[::-1].reshape(H, k, W, k).mean(axis=(1, 3))

    # Which pixels are fitted.
    rgb = tgt[..., :3]
    finite = np.all(np.isfinite(tgt), axis=-1)
    counts = {"total": H * W}
    used = finite.copy()
    counts["nonfinite"] = int(np.sum(~finite))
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
    sel = np.flatnonzero(used.ravel())
    idx_u = idx_px.reshape(H * W, -1)[sel]
    w_u = w_px.reshape(H * W, -1)[sel]
    cov_u = cov.ravel()[sel]
    bg = np.asarray(scene.background, np.float64)
    y = rgb.reshape(H * W, 3)[sel] - bg * (1 - cov_u)[:, None]

    cosd, sw, logx = np.asarray(cosd), np.asarray(sw), np.asarray(logx)
    if scene.shading == "phong" and k == 1:
        q = idx_u[:, 0]
        sw_q, logx_q = sw[:, q], logx[:, q]
        D = cosd[:, q] * w_u[:, 0]
        sw_q = sw_q * w_u[:, 0]
        idx_j = w_j = None
    else:
        uq, inv = np.unique(idx_u, return_inverse=True)
        inv = inv.reshape(idx_u.shape)
        sw_q, logx_q = sw[:, uq], logx[:, uq]
        D = np.sum(cosd[:, uq][:, inv] * w_u, axis=-1)
        idx_j = jnp.asarray(inv, jnp.int32)
        w_j = jnp.asarray(w_u, dt)
    B0 = np.concatenate([cov_u[None], D], 0)
    # Zero-padded to a few sizes, so that fits of similar targets share a compiled program.
    n_pad = bucket(len(sel)) - len(sel)
    B0 = np.pad(B0, ((0, 0), (0, n_pad)))
    y = np.pad(y, ((0, n_pad), (0, 0)))
    M = np.concatenate([B0.T, y], 1)
    q_pad = bucket(sw_q.shape[1]) - sw_q.shape[1]
    sw_q = np.pad(sw_q, ((0, 0), (0, q_pad)))
    logx_q = np.pad(logx_q, ((0, 0), (0, q_pad)))
    if idx_j is not None:
        idx_j = jnp.asarray(np.pad(np.asarray(idx_j), ((0, n_pad), (0, 0))), jnp.int32)
        w_j = jnp.asarray(np.pad(np.asarray(w_j), ((0, n_pad), (0, 0))), dt)
    lights = scene.lights
    sd = SceneData(
        y=jnp.asarray(y, dt),
        B0=jnp.asarray(B0, dt),
        M=jnp.asarray(M, dt),
        G0=jnp.asarray(B0 @ M, dt),
        sw=jnp.asarray(sw_q, dt),
        logx=jnp.asarray(logx_q, dt),
        idx=idx_j,
        w=w_j,
        L_a=jnp.asarray(np.stack([np.asarray(l.L_a) for l in lights]), dt),
        L_d=jnp.asarray(np.stack([np.asarray(l.L_d) for l in lights]), dt),
        L_s=jnp.asarray(np.stack([np.asarray(l.L_s) for l in lights]), dt),
        count=jnp.asarray(3 * len(sel), dt),
        ambient="ambient" in scene.components,
        diffuse="diffuse" in scene.components,
        specular="specular" in scene.components,
    )
    return sd, counts, used


def model_image(sd: SceneData, used, background, rho_a, rho_d, rho_s, s, L_a=None, L_d=None, L_s=None):
    """The fitted model as an (H, W, 3) numpy image (NaN where not fitted)."""
    L_a = sd.L_a if L_a is None else L_a
    L_d = sd.L_d if L_d is None else L_d
    L_s = sd.L_s if L_s is None else L_s
    dt = sd.y.dtype
    C = coefficients(sd, *(jnp.asarray(v, dt) for v in (rho_a, rho_d, rho_s, L_a, L_d, L_s)))
    S = specular_basis(sd, jnp.asarray(s, dt))
    n = int(np.sum(used))
    r = np.asarray(model_residual(sd, S, C) + sd.y, np.float64)[:n]
    cov = np.asarray(sd.B0[0], np.float64)[:n]
    r = r + np.asarray(background, np.float64) * (1 - cov)[:, None]
    out = np.full(used.shape + (3,), np.nan)
    out[used] = r
    return out
