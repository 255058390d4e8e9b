r"""Rasterization with OpenGL's rules, and attribute interpolation.

`rasterize` works in two stages, as nvdiffrast does:

1. *Visibility* (not differentiable: coverage and the depth test are piecewise
   constant). Each triangle's pixel bounding box is expanded into candidate
   fragments, so the cost grows with pixels plus fragments, never pixels times
   triangles. Every candidate is tested with homogeneous (2D-projective) edge
   functions (Olano & Greer 1997), which makes clipping exact and implicit: a
   pixel is covered by the part of the triangle with $w > 0$ and
   $-w \le z \le w$, exactly what OpenGL's clipper keeps. Centres exactly on an
   edge are settled by a tie rule that is a function of the edge alone, evaluated
   on the same floating-point numbers for both triangles sharing it, so two
   neighbours never both cover, nor both miss, a pixel. The depth test (LESS, in
   draw order) is a scatter-min of depth, then of the triangle id.
2. *Barycentrics* (differentiable): for the winning triangle of every pixel, the
   perspective-correct barycentrics are recomputed from the clip-space positions,
   so gradients flow to the camera, the model matrix and the vertices.

Window coordinates: row 0 is the bottom row (OpenGL); pixel (i, j) has its centre
at (i + 0.5, j + 0.5). Flip to top-row-first only at the API boundary.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._misc import safe_div

_MIN_CAPACITY = 1 << 12
_CHUNK = 1 << 21


class Fragments(eqx.Module):
    """What `rasterize` returns, per pixel, bottom row first.

    - `tri_id`: the index of the visible triangle, `-1` where none covers.
    - `bary`: perspective-correct barycentrics of the pixel centre in that
      triangle (0 where uncovered).
    - `depth`: window depth in [0, 1] (1 where uncovered, the clear value).
    """

    tri_id: Int[Array, "H W"]
    bary: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]

    @property
    def mask(self) -> jax.Array:
        return self.tri_id >= 0


def _window_homogeneous(pos_clip, width, height):
    """(X, Y, W) -> ((X + W) width / 2, (Y + W) height / 2, W): window coordinates
    times w, so that a pixel centre is the projective point (i + 0.5, j + 0.5, 1)."""
    x, y, z, w = pos_clip[..., 0], pos_clip[..., 1], pos_clip[..., 2], pos_clip[..., 3]
    return jnp.stack([(x + w) * (0.5 * width), (y + w) * (0.5 * height), w], -1), z


def _before(a, b):
    """Lexicographic a < b on the last axis (3 components)."""
    ax, ay, aw = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bw = b[..., 0], b[..., 1], b[..., 2]
    return (ax < bx) | ((ax == bx) & ((ay < by) | ((ay == by) & (aw < bw))))


_SUBPIXEL = 256.0  # llvmpipe's 8 sub-pixel bits
_SNAP_LIMIT = 32768.0  # window coordinates beyond this take the homogeneous path


def _vis_dtype():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def _setup(pos_clip, faces, width, height):
    """Per-triangle edge functions, depth plane and pixel bounding box (no gradient).

    Everything is in sub-pixel units (1/256 pixel), where a pixel centre is the
    projective point p = (256 i + 128, 256 j + 128, 1). A triangle that needs no
    clipping (w > 0 and -w <= z <= w at its three vertices) has its window
    positions snapped to the 1/256 grid, as llvmpipe does, and its edge functions
    are then exact integers in float64, so that ties (centres on edges and on
    vertices) are decided exactly by the fill rule. A triangle that needs clipping
    keeps its homogeneous coordinates (Olano & Greer): its clipping is implicit in
    the test and exact up to rounding.
    """
    dtype = _vis_dtype()
    pos_clip = jax.lax.stop_gradient(pos_clip).astype(dtype)
    x, y, z, w = (pos_clip[faces, c] for c in range(4))  # (F, 3) each
    front = jnp.all(w > 0, 1)
    safe_w = jnp.where(w > 0, w, 1)
    xw = (x / safe_w + 1) * (0.5 * width)  # window coordinates (valid where w > 0)
    yw = (y / safe_w + 1) * (0.5 * height)
    snap = front & jnp.all(jnp.abs(z) <= w, 1)
    snap &= jnp.all((jnp.abs(xw) < _SNAP_LIMIT) & (jnp.abs(yw) < _SNAP_LIMIT), 1)
    snap = snap[:, None]
    one = jnp.ones_like(x)
    pts = jnp.where(
        snap[..., None],
        jnp.stack([jnp.round(xw * _SUBPIXEL), jnp.round(yw * _SUBPIXEL), one], -1),
        jnp.stack([(x + w) * (0.5 * width * _SUBPIXEL), (y + w) * (0.5 * height * _SUBPIXEL), w], -1),
    )  # (F, 3 vertices, 3)
    zval = jnp.where(snap, z / safe_w, z)
    edges = []
    for k in range(3):
        a, b = pts[:, (k + 1) % 3], pts[:, (k + 2) % 3]  # edge opposite vertex k
        # Canonical orientation: the same numbers for both triangles sharing this
        # edge, so that their edge functions are exact negatives of each other.
        ab = _before(a, b)[:, None]
        lo, hi = jnp.where(ab, a, b), jnp.where(ab, b, a)
        edges.append(jnp.where(ab, 1, -1).astype(dtype) * jnp.cross(lo, hi))
    e = jnp.stack(edges, 1)  # (F, 3 edges, 3): e_k = P_{k+1} x P_{k+2}
    det = jnp.sum(pts[:, 0] * e[:, 0], -1)  # det [P0 P1 P2]
    f = jnp.sign(det)[:, None, None] * e  # inside: f_k . p > 0 (exact sign flip)
    # z_ndc = (sum_k zval_k e_k) . p / det, affine in the pixel centre
    zplane = jnp.einsum("fk,fkc->fc", zval, e) / jnp.where(det == 0, 1, det)[:, None]

    # Pixel bounding boxes. A triangle with a vertex at or behind the eye plane
    # projects without bound: give it the whole viewport.
    px = jnp.where(snap, pts[..., 0] / _SUBPIXEL, xw)
    py = jnp.where(snap, pts[..., 1] / _SUBPIXEL, yw)
    eps = 1.0 / 512
    i0 = jnp.where(front, jnp.ceil(jnp.min(px, 1) - 0.5 - eps), 0)
    i1 = jnp.where(front, jnp.floor(jnp.max(px, 1) - 0.5 + eps), width - 1)
    j0 = jnp.where(front, jnp.ceil(jnp.min(py, 1) - 0.5 - eps), 0)
    j1 = jnp.where(front, jnp.floor(jnp.max(py, 1) - 0.5 + eps), height - 1)
    i0 = jnp.clip(i0, 0, width).astype(jnp.int32)
    j0 = jnp.clip(j0, 0, height).astype(jnp.int32)
    i1 = jnp.clip(i1, -1, width - 1).astype(jnp.int32)
    j1 = jnp.clip(j1, -1, height - 1).astype(jnp.int32)
    # Frustum culling: all three vertices outside the same clip plane.
    outside = (
        jnp.all(x > w, 1)
        | jnp.all(x < -w, 1)
        | jnp.all(y > w, 1)
        | jnp.all(y < -w, 1)
        | jnp.all(z > w, 1)
        | jnp.all(z < -w, 1)
    )
    ok = (det != 0) & ~outside & jnp.all(jnp.isfinite(f.reshape(-1, 9)), 1)
    bw = jnp.where(ok, jnp.maximum(i1 - i0 + 1, 0), 0)
    bh = jnp.where(ok, jnp.maximum(j1 - j0 + 1, 0), 0)
    return f, zplane, i0, j0, bw, bw * bh


@eqx.filter_jit
def _fragment_count(pos_clip, faces, width: int, height: int):
    *_, count = _setup(pos_clip, faces, width, height)
    return jnp.sum(count.astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32))


def fragment_count(pos_clip, faces, resolution: tuple[int, int]) -> int:
    """The number of candidate fragments (bounding-box pixels) `rasterize` tests."""
    height, width = resolution
    with jax.enable_x64(True):
        return int(_fragment_count(pos_clip, jnp.asarray(faces, jnp.int32), width, height))


def capacity_for(count: int) -> int:
    """The fragment capacity (a power of two) that `rasterize` compiles for."""
    return max(_MIN_CAPACITY, 1 << max(0, math.ceil(math.log2(max(count, 1)))))


def _visibility(pos_clip, faces, width, height, capacity):
    f, zplane, i0, j0, bw, count = _setup(pos_clip, faces, width, height)
    num_faces = faces.shape[0]
    dtype = f.dtype
    starts = jnp.cumsum(count) - count
    total = starts[-1] + count[-1]
    marks = jnp.zeros(capacity, jnp.int32).at[starts].add(1, mode="drop")
    tri_of_slot = jnp.cumsum(marks) - 1
    npix = width * height
    chunk = min(capacity, _CHUNK)
    num_chunks = capacity // chunk

    def fragments(c):
        k = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
        t = jnp.clip(jax.lax.dynamic_slice(tri_of_slot, (c * chunk,), (chunk,)), 0, num_faces - 1)
        local = k - starts[t]
        width_t = jnp.maximum(bw[t], 1)
        px = i0[t] + local % width_t
        py = j0[t] + local // width_t
        cx = px.astype(dtype) * _SUBPIXEL + _SUBPIXEL / 2
        cy = py.astype(dtype) * _SUBPIXEL + _SUBPIXEL / 2
        ft = f[t]  # (chunk, 3, 3)
        e = ft[..., 0] * cx[:, None] + ft[..., 1] * cy[:, None] + ft[..., 2]
        tie = (ft[..., 0] > 0) | ((ft[..., 0] == 0) & (ft[..., 1] > 0))
        inside = jnp.all((e > 0) | ((e == 0) & tie), axis=1)
        zp = zplane[t]
        z_ndc = zp[:, 0] * cx + zp[:, 1] * cy + zp[:, 2]
        inside = inside & (z_ndc >= -1) & (z_ndc <= 1) & (k < total)
        depth = 0.5 * z_ndc + 0.5
        pix = jnp.where(inside, py * width + px, npix)
        return t, pix, depth

    def depth_pass(c, zbuf):
        _, pix, depth = fragments(c)
        return zbuf.at[pix].min(depth, mode="drop")

    zbuf = jax.lax.fori_loop(0, num_chunks, depth_pass, jnp.full(npix, jnp.inf, dtype))

    def id_pass(c, ids):
        t, pix, depth = fragments(c)
        win = depth == zbuf.at[pix].get(mode="fill", fill_value=-jnp.inf)
        return ids.at[jnp.where(win, pix, npix)].min(t, mode="drop")

    ids = jax.lax.fori_loop(0, num_chunks, id_pass, jnp.full(npix, num_faces, jnp.int32))
    tri_id = jnp.where(ids < num_faces, ids, -1).reshape(height, width)
    return tri_id, total


def barycentrics(pos_clip, faces, tri_id, width: int, height: int):
    """Perspective-correct barycentrics and window depth of every pixel centre in
    its triangle `tri_id` (differentiable in `pos_clip`)."""
    vh, z = _window_homogeneous(pos_clip, width, height)
    covered = tri_id >= 0
    t = jnp.where(covered, tri_id, 0)
    v = vh[faces[t]]  # (H, W, 3, 3)
    zf = z[faces[t]]  # (H, W, 3)
    dtype = vh.dtype
    cy, cx = jnp.meshgrid(
        jnp.arange(height, dtype=dtype) + 0.5, jnp.arange(width, dtype=dtype) + 0.5, indexing="ij"
    )
    p = jnp.stack([cx, cy, jnp.ones_like(cx)], -1)[..., None, :]
    e = jnp.cross(v[..., [1, 2, 0], :], v[..., [2, 0, 1], :])  # e_k = V_{k+1} x V_{k+2}
    q = jnp.sum(e * p, -1)  # (H, W, 3), proportional to the barycentrics
    qsum = jnp.sum(q, -1, keepdims=True)
    qsum = jnp.where(covered[..., None], qsum, 1)
    bary = jnp.where(covered[..., None], safe_div(q, qsum), 0)
    # z_ndc = (sum_k b_k Z_k) / (sum_k b_k W_k)
    num = jnp.sum(bary * zf, -1)
    den = jnp.sum(bary * v[..., 2], -1)
    z_ndc = safe_div(num, jnp.where(covered, den, 1))
    depth = jnp.where(covered, 0.5 * z_ndc + 0.5, 1)
    return bary, depth


_visibility_jit = eqx.filter_jit(_visibility)
_capacity_cache: dict = {}


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def visibility(pos_clip, faces, resolution: tuple[int, int], *, capacity: int | None = None):
    """The visible triangle of every pixel (`-1` for none), bottom row first.

    Not differentiable (coverage is piecewise constant). With concrete positions
    it runs in float64 (exact edge arithmetic on the snapped grid) whatever JAX's
    default dtype, and sizes its fragment capacity itself: the capacity last used
    for this mesh size and resolution, grown (one recompile) when a frame needs
    more. With traced positions pass `capacity`; it then runs in JAX's dtype.
    """
    height, width = resolution
    faces = jnp.asarray(faces, jnp.int32)
    if _is_traced(pos_clip) or _is_traced(faces):
        if capacity is None:
            raise ValueError(
                "rasterize: positions are traced, so the fragment count cannot be taken "
                "here; pass capacity=phongfit.capacity_for(phongfit.fragment_count(...)) "
                "computed outside the trace"
            )
        return _checked_visibility(pos_clip, faces, width, height, capacity_for(capacity))
    key = (int(faces.shape[0]), height, width)
    cap = capacity_for(capacity) if capacity is not None else _capacity_cache.get(key, _MIN_CAPACITY)
    with jax.enable_x64(True):
        tri_id, total = _visibility_jit(pos_clip, faces, width, height, cap)
        total = int(total)
        if total > cap:
            if capacity is not None:
                raise ValueError(
                    f"rasterize: {total} candidate fragments, more than capacity={capacity}"
                )
            cap = capacity_for(total)
            tri_id, _ = _visibility_jit(pos_clip, faces, width, height, cap)
    if capacity is None:
        _capacity_cache[key] = cap if capacity_for(total) * 4 > cap else capacity_for(total)
    return tri_id


def _checked_visibility(pos_clip, faces, width, height, capacity):
    tri_id, total = _visibility(pos_clip, faces, width, height, capacity)
    return eqx.error_if(
        tri_id,
        total > capacity,
        "rasterize: more candidate fragments than the capacity compiled for; "
        "pass a larger capacity (see phongfit.fragment_count)",
    )


@eqx.filter_jit
def _barycentrics_jit(pos_clip, faces, tri_id, width: int, height: int):
    return barycentrics(pos_clip, faces, tri_id, width, height)


def rasterize(
    pos_clip: Float[Array, "V 4"],
    faces: Int[Array, "F 3"],
    resolution: tuple[int, int],
    *,
    capacity: int | None = None,
) -> Fragments:
    """Rasterize triangles given in clip space, with OpenGL's pixel rules.

    **Arguments:**

    - `pos_clip`: clip-space vertex positions `(x, y, z, w)`.
    - `faces`: vertex indices, counter-clockwise or not (no culling).
    - `resolution`: `(height, width)` in pixels.
    - `capacity`: the number of candidate fragments to compile for. `None` sizes
      it automatically (this needs concrete, untraced positions); pass a value
      (see `fragment_count` and `capacity_for`) to rasterize traced positions. A
      scene that needs more raises an error rather than dropping fragments.

    **Returns:** `Fragments` (bottom row first); `bary` and `depth` are
    differentiable in `pos_clip`.
    """
    height, width = resolution
    faces = jnp.asarray(faces, jnp.int32)
    tri_id = visibility(pos_clip, faces, resolution, capacity=capacity)
    if _is_traced(pos_clip):
        bary, depth = barycentrics(pos_clip, faces, tri_id, width, height)
    else:
        bary, depth = _barycentrics_jit(pos_clip, faces, tri_id, width, height)
    return Fragments(tri_id, bary, depth)


def interpolate(
    attr: Float[Array, "V C"],
    frags: Fragments,
    faces: Int[Array, "F 3"],
    mode: str = "smooth",
    provoking_vertex: str = "last",
) -> Float[Array, "H W C"]:
    """Interpolate a vertex attribute over the pixels.

    `mode="smooth"`: perspective-correct (GLSL's default); `mode="flat"`: every
    pixel takes the provoking vertex's value (GLSL `flat`), the last vertex of the
    triangle by default (`GL_LAST_VERTEX_CONVENTION`) or the first. Uncovered
    pixels get 0.
    """
    t = jnp.where(frags.mask, frags.tri_id, 0)
    tri = jnp.asarray(faces)[t]  # (H, W, 3)
    if mode == "smooth":
        out = jnp.einsum("hwk,hwkc->hwc", frags.bary, attr[tri])
    elif mode == "flat":
        k = 2 if provoking_vertex == "last" else 0
        out = attr[tri[..., k]]
    else:
        raise ValueError(f"interpolate: unknown mode {mode!r} (expected 'smooth' or 'flat')")
    return jnp.where(frags.mask[..., None], out, 0)


def gather_faces(face_attr: Float[Array, "F C"], frags: Fragments) -> Float[Array, "H W C"]:
    """Per-face values spread over the pixels each face covers (0 elsewhere)."""
    t = jnp.where(frags.mask, frags.tri_id, 0)
    return jnp.where(frags.mask[..., None], face_attr[t], 0)


__all__ = ["Fragments", "rasterize", "visibility", "barycentrics", "interpolate", "gather_faces", "fragment_count", "capacity_for"]
