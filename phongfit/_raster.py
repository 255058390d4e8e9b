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
   neighbours never both cover, nor both miss, a pixel. Bounding boxes are cut
   into small pixel tiles, so the per-triangle numbers are read once per tile.
   The depth test (LESS, in draw order) is one scatter-min of a 64-bit key
   (depth quantized to 2^-(62 - id bits), then triangle id) under float64, else a
   scatter-min of depth, then of the triangle id.
2. *Barycentrics* (differentiable): for the winning triangle of every pixel, the
   perspective-correct barycentrics are recomputed from the clip-space positions,
   so gradients flow to the camera, the model matrix and the vertices.

Window coordinates: row 0 is the bottom row (OpenGL); pixel (i, j) has its centre
at (i + 0.5, j + 0.5). Flip to top-row-first only at the API boundary.
"""

import math

import numpy as np

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._misc import safe_div

_MIN_CAPACITY = 1 << 12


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
    zplane = jnp.sum(zval[:, :, None] * e, 1) / jnp.where(det == 0, 1, det)[:, None]  # no batched dot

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


_TILE_CHUNK = 1 << 14  # tiles per step of the fragment loop


def _tile_shape(capacity: int, num_faces: int) -> tuple[int, int]:
    """(columns, rows) of the pixel tiles that candidate fragments are tested in.

    Measured (experiments/bench_render.py scenes, 512x512, 2 cores): 4 x 2 was the
    fastest of 2x2 ... 16x8 for icospheres of 1280 to 81920 triangles (mean
    bounding box 400 to 6 pixels); bigger tiles test more empty candidates than
    they save in per-tile reads.
    """
    return 4, 2


def _tiles(count, bw, tx, ty):
    bh = jnp.where(bw > 0, count // jnp.maximum(bw, 1), 0)
    ntx = (bw + tx - 1) // tx
    ntiles = ntx * ((bh + ty - 1) // ty)
    return bh, ntx, ntiles


@eqx.filter_jit
def _counts_jit(pos_clip, faces, width: int, height: int):
    """Bounding-box pixels and widths per triangle (to size the capacities)."""
    _, _, _, _, bw, count = _setup(pos_clip, faces, width, height)
    return count, bw


def _visibility(pos_clip, faces, width, height, capacity, tile_capacity=None, tile=None, packed=None):
    """The visible triangle of every pixel; the candidate fragments and tiles used.

    Each triangle's pixel bounding box is cut into tiles of `tile` = (tx, ty)
    pixels, so that the per-triangle numbers are gathered once per tile and the
    candidates of a tile are tested together. The tiles are processed in chunks,
    only as many as there are (a while loop), so the static `tile_capacity` (any
    bound on the number of tiles; `capacity`, the number of bounding-box pixels,
    is one) costs memory, not time. Depth test LESS in draw order: with x64, one
    scatter-min of (depth, triangle id) packed in an int64 key; else the least
    depth of every pixel, then the least id among the fragments at it (this keeps
    every candidate's depth: memory grows with `tile_capacity`).
    """
    f, zplane, i0, j0, bw, count = _setup(pos_clip, faces, width, height)
    num_faces = faces.shape[0]
    dtype = f.dtype
    tx, ty = tile if tile is not None else _tile_shape(capacity, num_faces)
    tile_capacity = capacity if tile_capacity is None else tile_capacity
    total = jnp.sum(count.astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32))
    bh, ntx, ntiles = _tiles(count, bw, tx, ty)
    starts = jnp.cumsum(ntiles) - ntiles
    num_tiles = starts[-1] + ntiles[-1]
    chunk = min(_TILE_CHUNK, tile_capacity)
    length = -(-tile_capacity // chunk) * chunk
    marks = jnp.zeros(length, jnp.int32).at[starts].add(1, mode="drop")
    tri_of_tile = jnp.clip(jnp.cumsum(marks) - 1, 0, num_faces - 1)
    num_chunks = jnp.minimum((num_tiles + chunk - 1) // chunk, length // chunk).astype(jnp.int32)
    # Per-triangle numbers, gathered once per tile: edge functions and depth
    # plane (float), bounding box and tile layout (int).
    ftab = jnp.concatenate([f.reshape(num_faces, 9), zplane], 1)  # (F, 12)
    tie = (f[..., 0] > 0) | ((f[..., 0] == 0) & (f[..., 1] > 0))  # (F, 3)
    itab = jnp.stack(
        [i0, j0, i0 + bw - 1, j0 + bh - 1, starts.astype(jnp.int32), ntx, tie[:, 0], tie[:, 1], tie[:, 2]], 1
    ).astype(jnp.int32)  # (F, 9)
    npix = width * height
    u = jnp.arange(tx, dtype=jnp.int32)
    v = jnp.arange(ty, dtype=jnp.int32)

    def fragments(c):
        g = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
        t = jax.lax.dynamic_slice(tri_of_tile, (c * chunk,), (chunk,))
        it = itab[t]  # (chunk, 9)
        ft = ftab[t]  # (chunk, 12)
        local = g - it[:, 4]
        row = local // jnp.maximum(it[:, 5], 1)
        col = local - row * it[:, 5]
        px = (it[:, 0] + col * tx)[:, None, None] + u[None, None, :]  # (chunk, ty, tx)
        py = (it[:, 1] + row * ty)[:, None, None] + v[None, :, None]
        ok = (px <= it[:, 2, None, None]) & (py <= it[:, 3, None, None]) & (g < num_tiles)[:, None, None]
        cx = px.astype(dtype) * _SUBPIXEL + _SUBPIXEL / 2
        cy = py.astype(dtype) * _SUBPIXEL + _SUBPIXEL / 2
        inside = ok
        for k in range(3):
            a, b, d = (ft[:, 3 * k + m, None, None] for m in range(3))
            e = a * cx + b * cy + d
            inside = inside & ((e > 0) | ((e == 0) & (it[:, 6 + k, None, None] != 0)))
        z_ndc = ft[:, 9, None, None] * cx + ft[:, 10, None, None] * cy + ft[:, 11, None, None]
        inside = inside & (z_ndc >= -1) & (z_ndc <= 1)
        depth = 0.5 * z_ndc + 0.5
        pix = jnp.where(inside, py * width + px, npix)
        # Materialized, so that both passes of the two-pass test below compute
        # bit-identical depths (the same fusion, not each fused into its consumer).
        pix, depth = jax.lax.optimization_barrier((pix.reshape(-1), depth.reshape(-1)))
        return t, pix, depth

    if jax.config.jax_enable_x64 if packed is None else packed:
        # One pass: the least key (depth, then triangle id) wins. The depth takes
        # the high bits, quantized down to a multiple of 2^-depth_bits (2^-45 for
        # 2^17 triangles, far finer than a GL depth buffer), the id the low bits.
        id_bits = max(1, int(num_faces).bit_length())
        depth_bits = 62 - id_bits
        empty = jnp.iinfo(jnp.int64).max

        def key_pass(c, zkey):
            t, pix, depth = fragments(c)
            q = jnp.floor(depth * float(2**depth_bits)).astype(jnp.int64)
            key = (q << id_bits) | jnp.broadcast_to(t[:, None], (chunk, tx * ty)).reshape(-1).astype(jnp.int64)
            return zkey.at[pix].min(key, mode="drop")

        zkey = jax.lax.fori_loop(0, num_chunks, key_pass, jnp.full(npix, empty, jnp.int64))
        ids = jnp.where(zkey < empty, zkey & ((1 << id_bits) - 1), num_faces).astype(jnp.int32)
    else:
        # 32-bit keys are too short: the least depth, then the least id at it.
        # The depths of the first pass are kept for the second, which compares
        # them with the depth buffer: recomputed, they could differ in the last
        # bit (the compiler may contract a * b + c differently in each loop).
        per = chunk * tx * ty

        def depth_pass(c, carry):
            zbuf, pix_all, depth_all = carry
            _, pix, depth = fragments(c)
            pix_all = jax.lax.dynamic_update_slice(pix_all, pix, (c * per,))
            depth_all = jax.lax.dynamic_update_slice(depth_all, depth, (c * per,))
            return zbuf.at[pix].min(depth, mode="drop"), pix_all, depth_all

        zbuf, pix_all, depth_all = jax.lax.fori_loop(
            0,
            num_chunks,
            depth_pass,
            (jnp.full(npix, jnp.inf, dtype), jnp.full(length * tx * ty, npix, jnp.int32), jnp.zeros(length * tx * ty, dtype)),
        )
        win = depth_all == zbuf.at[pix_all].get(mode="fill", fill_value=-jnp.inf)
        t_all = jnp.broadcast_to(tri_of_tile[:, None], (length, tx * ty)).reshape(-1)
        ids = jnp.full(npix, num_faces, jnp.int32).at[jnp.where(win, pix_all, npix)].min(t_all, mode="drop")
    tri_id = jnp.where(ids < num_faces, ids, -1).reshape(height, width)
    return tri_id, total, num_tiles


def barycentrics(pos_clip, faces, tri_id, width: int, height: int):
    """Perspective-correct barycentrics and window depth of every pixel centre in
    its triangle `tri_id` (differentiable in `pos_clip`)."""
    bary, depth, _ = barycentrics3(pos_clip, faces, tri_id, width, height)
    return jnp.stack(bary, -1), depth


def barycentrics3(pos_clip, faces, tri_id, width: int, height: int, attrs=()):
    """`barycentrics` as three (H, W) arrays, and vertex attributes gathered with them.

    **Arguments:** as `barycentrics`; `attrs`: vertex attributes, `(V, C)` each.

    **Returns:** `(bary, depth, rows)`: `bary` a 3-tuple of (H, W) arrays; `rows`,
    per attribute, `rows[k][c]` the value of channel `c` at vertex `k` of each
    pixel's triangle, (H, W), read from the same per-face table as the clip-space
    positions.
    """
    vh, z = _window_homogeneous(pos_clip, width, height)
    covered = tri_id >= 0
    t = jnp.where(covered, tri_id, 0)
    num_faces = faces.shape[0]
    # A channel-first table, one column per face: its three vertices' X', Y', W'
    # and Z, then the attributes. Every pixel reads each of its rows at its
    # triangle: (H, W) arrays (no minor axis), which XLA on CPU compiles into
    # few, vectorised passes (a gathered (H, W, C) array is read with a stride
    # of C by every consumer).
    cols = [vh[faces].reshape(num_faces, 9), z[faces]]
    cols += [a[faces].reshape(num_faces, 3 * a.shape[-1]) for a in attrs]
    table = jnp.concatenate(cols, 1).T  # (12 + 3 sum C, F)
    rows = [table[j][t] for j in range(table.shape[0])]  # (H, W) each
    X, Y, Wc = ([rows[3 * k + c] for k in range(3)] for c in (0, 1, 2))
    Z = [rows[9 + k] for k in range(3)]
    dtype = vh.dtype
    cy, cx = jnp.meshgrid(
        jnp.arange(height, dtype=dtype) + 0.5, jnp.arange(width, dtype=dtype) + 0.5, indexing="ij"
    )
    # q_k = det[V_i; V_j; p] with p = (cx, cy, 1), proportional to the barycentric
    # b_k. Subtracting W_i p and W_j p from the first two rows leaves the
    # determinant unchanged and makes it a 2D cross product of vectors relative to
    # the pixel centre: no cancellation of large window-coordinate products, which
    # matters in float32 for small triangles.
    ax = [X[k] - Wc[k] * cx for k in range(3)]
    ay = [Y[k] - Wc[k] * cy for k in range(3)]
    q = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        q.append(ax[i] * ay[j] - ay[i] * ax[j])
    qsum = jnp.where(covered, q[0] + q[1] + q[2], 1)
    bary = tuple(jnp.where(covered, safe_div(qk, qsum), 0) for qk in q)
    # z_ndc = (sum_k b_k Z_k) / (sum_k b_k W_k)
    num = bary[0] * Z[0] + bary[1] * Z[1] + bary[2] * Z[2]
    den = bary[0] * Wc[0] + bary[1] * Wc[1] + bary[2] * Wc[2]
    z_ndc = safe_div(num, jnp.where(covered, den, 1))
    depth = jnp.where(covered, 0.5 * z_ndc + 0.5, 1)
    out, off = [], 12
    for a in attrs:
        ch = a.shape[-1]
        out.append([[rows[off + k * ch + c] for c in range(ch)] for k in range(3)])
        off += 3 * ch
    return bary, depth, out


def interpolate3(bary, rows, covered):
    """Perspective-correct interpolation of `barycentrics3`'s gathered rows of one
    attribute: a tuple of (H, W) arrays, one per channel, 0 where not `covered`."""
    return tuple(
        jnp.where(covered, bary[0] * rows[0][c] + bary[1] * rows[1][c] + bary[2] * rows[2][c], 0)
        for c in range(len(rows[0]))
    )


_visibility_jit = eqx.filter_jit(_visibility)
_capacity_cache: dict = {}
_tile_cache: dict = {}  # (faces, height, width, capacity) -> tile capacity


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
    with jax.enable_x64(True):
        if capacity is None and key not in _capacity_cache:
            # First frame at this size: count exactly (a cheap pass) rather
            # than compile the rasterizer twice.
            count, bw = (np.asarray(a) for a in _counts_jit(pos_clip, faces, width, height))
            _capacity_cache[key] = capacity_for(int(count.sum()))
            tx, ty = _tile_shape(_capacity_cache[key], key[0])
            bh = np.where(bw > 0, count // np.maximum(bw, 1), 0)
            ntiles = ((bw + tx - 1) // tx) * ((bh + ty - 1) // ty)
            _tile_cache[key + (_capacity_cache[key],)] = capacity_for(int(ntiles.sum()))
        cap = capacity_for(capacity) if capacity is not None else _capacity_cache[key]
        tcap = min(_tile_cache.get(key + (cap,), cap), cap)
        tri_id, total, tiles = _visibility_jit(pos_clip, faces, width, height, cap, tcap)
        total, tiles = (int(x) for x in jax.device_get((total, tiles)))  # one wait
        if total > cap or tiles > tcap:
            if total > cap and capacity is not None:
                raise ValueError(
                    f"rasterize: {total} candidate fragments, more than capacity={capacity}"
                )
            cap = max(cap, capacity_for(total))
            tcap = min(capacity_for(tiles), cap)
            tri_id, _, _ = _visibility_jit(pos_clip, faces, width, height, cap, tcap)
    if capacity is None:
        _capacity_cache[key] = cap if capacity_for(total) * 4 > cap else capacity_for(total)
    # The tile capacity, like the fragment capacity, shrinks only when 4x too big.
    _tile_cache[key + (cap,)] = tcap if capacity_for(tiles) * 4 > tcap else capacity_for(tiles)
    return tri_id


def _checked_visibility(pos_clip, faces, width, height, capacity):
    tri_id, total, _ = _visibility(pos_clip, faces, width, height, capacity)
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
    faces = jnp.asarray(faces)
    if mode == "smooth":
        # The face's three vertex values in one row, gathered once per pixel.
        num_faces, channels = faces.shape[0], attr.shape[-1]
        table = jax.lax.optimization_barrier(attr[faces].reshape(num_faces, 3 * channels))
        rows = table[t]  # (H, W, 3 C)
        b = frags.bary
        out = (
            b[..., 0:1] * rows[..., :channels]
            + b[..., 1:2] * rows[..., channels : 2 * channels]
            + b[..., 2:3] * rows[..., 2 * channels :]
        )
    elif mode == "flat":
        k = 2 if provoking_vertex == "last" else 0
        out = attr[faces[:, k]][t]
    else:
        raise ValueError(f"interpolate: unknown mode {mode!r} (expected 'smooth' or 'flat')")
    return jnp.where(frags.mask[..., None], out, 0)


def gather_faces(face_attr: Float[Array, "F C"], frags: Fragments) -> Float[Array, "H W C"]:
    """Per-face values spread over the pixels each face covers (0 elsewhere)."""
    t = jnp.where(frags.mask, frags.tri_id, 0)
    return jnp.where(frags.mask[..., None], face_attr[t], 0)


__all__ = ["Fragments", "rasterize", "visibility", "barycentrics", "interpolate", "gather_faces", "fragment_count", "capacity_for"]
