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


def _setup(pos_clip, faces, width, height):
    """Per-triangle edge functions, depth plane and pixel bounding box (no gradient)."""
    pos_clip = jax.lax.stop_gradient(pos_clip)
    vh, z = _window_homogeneous(pos_clip, width, height)
    v = vh[faces]  # (F, 3, 3): vertex k of each face, (X', Y', W')
    zf = z[faces]  # (F, 3)
    edges = []
    for k in range(3):
        a, b = v[:, (k + 1) % 3], v[:, (k + 2) % 3]  # edge opposite vertex k
        # Canonical orientation: the same numbers for both triangles sharing this
        # edge, so that their edge functions are exact negatives of each other.
        ab = _before(a, b)[:, None]
        lo, hi = jnp.where(ab, a, b), jnp.where(ab, b, a)
        e = jnp.cross(lo, hi)
        edges.append((e, jnp.where(ab[:, 0], 1.0, -1.0).astype(e.dtype)))
    det = jnp.sum(v[:, 0] * edges[0][0], -1) * edges[0][1]  # det [V0 V1 V2]
    s = jnp.sign(det)
    f = jnp.stack([(sign * s)[:, None] * e for e, sign in edges], 1)  # (F, 3 edges, 3)
    # z_ndc = (sum_k e_k Z_k) . p / det  (linear in the pixel centre p)
    e_raw = jnp.stack([e * sign[:, None] for e, sign in edges], 1)
    zplane = jnp.einsum("fk,fkc->fc", zf, e_raw) / jnp.where(det == 0, 1, det)[:, None]

    # Pixel bounding boxes. A triangle with a vertex at or behind the eye plane
    # projects without bound: give it the whole viewport.
    w = v[..., 2]
    front = jnp.all(w > 0, axis=1)
    safe_w = jnp.where(w > 0, w, 1)
    xs, ys = v[..., 0] / safe_w, v[..., 1] / safe_w
    eps = 1.0 / 512
    i0 = jnp.where(front, jnp.ceil(jnp.min(xs, 1) - 0.5 - eps), 0)
    i1 = jnp.where(front, jnp.floor(jnp.max(xs, 1) - 0.5 + eps), width - 1)
    j0 = jnp.where(front, jnp.ceil(jnp.min(ys, 1) - 0.5 - eps), 0)
    j1 = jnp.where(front, jnp.floor(jnp.max(ys, 1) - 0.5 + eps), height - 1)
    i0 = jnp.clip(i0, 0, width).astype(jnp.int32)
    j0 = jnp.clip(j0, 0, height).astype(jnp.int32)
    i1 = jnp.clip(i1, -1, width - 1).astype(jnp.int32)
    j1 = jnp.clip(j1, -1, height - 1).astype(jnp.int32)
    # Frustum culling: all three vertices outside the same clip plane.
    x, y, zc = pos_clip[faces, 0], pos_clip[faces, 1], pos_clip[faces, 2]
    wc = pos_clip[faces, 3]
    outside = (
        jnp.all(x > wc, 1)
        | jnp.all(x < -wc, 1)
        | jnp.all(y > wc, 1)
        | jnp.all(y < -wc, 1)
        | jnp.all(zc > wc, 1)
        | jnp.all(zc < -wc, 1)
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
    return int(_fragment_count(pos_clip, jnp.asarray(faces), width, height))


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
        cx = px.astype(dtype) + 0.5
        cy = py.astype(dtype) + 0.5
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
    overflow = total > capacity
    return tri_id, overflow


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
    - `capacity`: the number of candidate fragments to compile for. `None` counts
      them first (this needs concrete, untraced positions); pass a value (see
      `fragment_count` and `capacity_for`) to rasterize traced positions. A
      scene that needs more raises an error rather than dropping fragments.

    **Returns:** `Fragments` (bottom row first).
    """
    height, width = resolution
    faces = jnp.asarray(faces, jnp.int32)
    if capacity is None:
        if isinstance(pos_clip, jax.core.Tracer):
            raise ValueError(
                "rasterize: positions are traced, so the fragment count cannot be taken "
                "here; pass capacity=capacity_for(fragment_count(...)) computed outside the trace"
            )
        capacity = capacity_for(fragment_count(pos_clip, faces, resolution))
    return _rasterize(pos_clip, faces, width, height, capacity_for(capacity))


@eqx.filter_jit
def _rasterize(pos_clip, faces, width: int, height: int, capacity: int):
    return _rasterize_traced(pos_clip, faces, width, height, capacity)


def _rasterize_traced(pos_clip, faces, width, height, capacity):
    tri_id, overflow = _visibility(pos_clip, faces, width, height, capacity)
    tri_id = eqx.error_if(
        tri_id,
        overflow,
        "rasterize: more candidate fragments than the capacity compiled for; "
        "pass a larger capacity (see phongfit.fragment_count)",
    )
    bary, depth = barycentrics(pos_clip, faces, tri_id, width, height)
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


__all__ = ["Fragments", "rasterize", "interpolate", "gather_faces", "fragment_count", "capacity_for"]
