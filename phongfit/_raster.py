r"""Rasterization with OpenGL's rules, and attribute interpolation.

`rasterize` works in two stages, as nvdiffrast does:

1. *Visibility* (not differentiable: coverage and the depth test are piecewise
   constant). Each triangle's pixel bounding box (for a small mesh, each of
   the bands of rows it is cut into, as narrow as the triangle is on their rows:
   `_bands`) is cut into small tiles, and every candidate pixel of a tile is
   tested with homogeneous (2D-projective) edge functions (Olano & Greer 1997), which makes clipping exact and implicit:
   a pixel is covered by the part of the triangle with $w > 0$ and
   $-w \le z \le w$, exactly what OpenGL's clipper keeps. Centres exactly on an
   edge are settled by a tie rule that is a function of the edge alone, evaluated
   on the same floating-point numbers for both triangles sharing it, so two
   neighbours never both cover, nor both miss, a pixel. The depth test (LESS, in
   draw order) is one scatter-min of a 64-bit key (depth quantized to
   2^-(62 - id bits), then the triangle id). The tiles are processed in chunks,
   only as many as there are (a while loop), so nothing is sized in advance: no
   capacity, no recompilation when the camera moves.

   The pass always runs in float64 with 64-bit integers, whatever dtype the
   image is rendered in, so a scene decides the same pixels in float32 and
   float64, traced or not: concrete inputs run it under `jax.enable_x64`; inside
   a trace with x64 on it runs inline; inside a trace without x64 it runs on the
   host through `jax.pure_callback` (the one case that keeps a program out of
   the persistent compilation cache).
2. *Barycentrics* (differentiable): for the winning triangle of every pixel, the
   perspective-correct barycentrics are recomputed from the clip-space positions
   in the image's dtype, so gradients flow to the camera, the model matrix and
   the vertices.

Window coordinates: row 0 is the bottom row (OpenGL); pixel (i, j) has its centre
at (i + 0.5, j + 0.5). Flip to top-row-first only at the API boundary.

Per-pixel values are held as separate (H, W) arrays, one per channel (see
`_numerics.Vec3`); `Fragments.bary` and `interpolate` give the `(H, W, C)` form.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._cache import program
from ._errors import SceneError
from ._numerics import Vec3, safe_div, stack
from ._typing import Leaf


class Fragments(eqx.Module):
    """What `rasterize` returns, per pixel, bottom row first.

    - `tri_id`: the index of the visible triangle, `-1` where none covers.
    - `weights`: perspective-correct barycentrics of the pixel centre in that
      triangle, three (H, W) arrays (0 where uncovered); `bary` stacks them.
    - `depth`: window depth in [0, 1] (1 where uncovered, the clear value).
    """

    tri_id: Int[Array, "H W"]
    weights: tuple
    depth: Float[Array, "H W"]

    @property
    def mask(self) -> Array:
        return self.tri_id >= 0

    @property
    def bary(self) -> Float[Array, "H W 3"]:
        return stack(self.weights)


def _before(a, b):
    """Lexicographic a < b on the last axis (3 components)."""
    ax, ay, aw = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bw = b[..., 0], b[..., 1], b[..., 2]
    return (ax < bx) | ((ax == bx) & ((ay < by) | ((ay == by) & (aw < bw))))


_SUBPIXEL = 256.0  # llvmpipe's 8 sub-pixel bits
_SNAP_LIMIT = 32768.0  # window coordinates beyond this take the homogeneous path


def _setup(pos_clip, faces, width, height, corners=False):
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
    dtype = jnp.float64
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
    if corners:  # and what `_bands` needs: the window corners (pixels), snapped or not
        return f, zplane, i0, j0, bw, bw * bh, px, py, snap[:, 0]
    return f, zplane, i0, j0, bw, bw * bh


def _bands(px, py, snapped, i0, j0, bw, bh, k: int, ty: int):
    """Each triangle's bounding box cut into `k` bands of rows (whole tile rows,
    `ty` each), each band as narrow as the triangle is on its rows: `(i0, j0, bw, bh)`
    of the `k` bands, `(F, k)` each, triangle-major.

    Conservative: a pixel whose centre is in the closed triangle is in the band
    of its row. The part of the triangle between two rows' centres (y = ya and
    y = yb) is convex, so its x-extent is reached at its corners: the triangle's
    vertices with ya <= y <= yb and the points where an edge crosses y = ya or
    y = yb, all computed from the snapped window positions (multiples of 1/256
    pixel); the rounding of an edge's crossing (a few ulps of a coordinate below
    2^15) is far below the 1/512 pixel the bounding box already adds. A triangle
    that is not snapped (clipped, or beyond the snap limit) keeps its whole box
    in the first band. Every band of a triangle tests its own rows only, so the
    candidates that are inside, and the keys they carry, are the one-band
    pass's: the same depth test, the same pixels.
    """
    eps = 1.0 / 512
    i1 = i0 + bw - 1
    rows = (bh + ty - 1) // ty
    per = jnp.maximum((rows + k - 1) // k, 1) * ty  # rows per band, whole tiles
    xs, ys = (px[:, m] for m in range(3)), (py[:, m] for m in range(3))
    xs, ys = list(xs), list(ys)
    out = ([], [], [], [])
    for b in range(k):
        ja = j0 + b * per
        jb = jnp.minimum(ja + per - 1, j0 + bh - 1)
        ya, yb = (ja.astype(px.dtype) + 0.5)[:, None], (jb.astype(px.dtype) + 0.5)[:, None]
        big = jnp.asarray(np.inf, px.dtype)
        lo, hi = jnp.full_like(px[:, 0], big), jnp.full_like(px[:, 0], -big)
        for m in range(3):
            inside = (ys[m] >= ya[:, 0]) & (ys[m] <= yb[:, 0])
            lo = jnp.where(inside, jnp.minimum(lo, xs[m]), lo)
            hi = jnp.where(inside, jnp.maximum(hi, xs[m]), hi)
            n = (m + 1) % 3
            x1, y1, x2, y2 = xs[m], ys[m], xs[n], ys[n]
            dy = jnp.where(y1 == y2, 1, y2 - y1)
            for yl in (ya[:, 0], yb[:, 0]):
                cross = (jnp.minimum(y1, y2) <= yl) & (yl <= jnp.maximum(y1, y2)) & (y1 != y2)
                x = x1 + (yl - y1) * ((x2 - x1) / dy)
                lo = jnp.where(cross, jnp.minimum(lo, x), lo)
                hi = jnp.where(cross, jnp.maximum(hi, x), hi)
        ia = jnp.maximum(i0, jnp.ceil(jnp.clip(lo, -1.0, 1.0 * 2**24) - 0.5 - eps).astype(jnp.int32))
        ib = jnp.minimum(i1, jnp.floor(jnp.clip(hi, -1.0, 1.0 * 2**24) - 0.5 + eps).astype(jnp.int32))
        whole = ~snapped
        ia = jnp.where(whole, i0, ia)
        ib = jnp.where(whole, i1, ib)
        live = jnp.where(whole, (b == 0) & (bw > 0), (ja <= jb) & (ib >= ia) & (bw > 0))
        out[0].append(ia)
        out[1].append(jnp.where(live, ja, j0))
        out[2].append(jnp.where(live, ib - ia + 1, 0))
        out[3].append(jnp.where(live, jnp.where(whole, bh, jb - ja + 1), 0))
    return tuple(jnp.stack(o, 1) for o in out)




_TILE = (4, 2)  # (columns, rows) of the pixel tiles candidates are tested in
_TILE_CHUNK = 1 << 14  # tiles per step of the fragment loop
#: Bands of rows per triangle (`_bands`) for meshes of at most `_BANDS_UP_TO`
#: triangles; larger meshes: 1 (whole boxes). 2 bands up to 8,192 triangles gave
#: 0.80x the visibility time at 5,120 but compiled 6.7 s against 4.0 s with whole
#: boxes, and the README's job (5,120 triangles) would pay it on its first run
#: (issue 23's cold-start bar), so meshes above 4,096 keep whole boxes.
_BANDS = 4
_BANDS_UP_TO = 4096


def bands_for(num_faces: int) -> int:
    """How many bands of rows `visibility64` cuts each triangle's box into, by mesh
    size (static): small meshes have big triangles, whose boxes are half empty;
    a band per tile row of a small triangle only adds set-up work."""
    return _BANDS if num_faces <= _BANDS_UP_TO else 1


def visibility64(pos_clip, faces, width: int, height: int, bands: int | None = None):
    """The visible triangle of every pixel (float64 and int64: call under x64).

    Returns `(tri_id (H, W) int32, candidates, tiles)`. Tile sizes: 4 x 2 was the
    fastest of 2x2 ... 16x8 for icospheres of 1280 to 81920 triangles at 512x512
    (mean bounding box 400 to 6 pixels); bigger tiles test more empty candidates
    than they save in per-tile reads. `bands` (default `bands_for(F)`): each
    triangle's box is cut into that many bands of rows (`_bands`); the pixels are
    the same for every value (1: the whole bounding box).
    """
    num_faces = faces.shape[0]
    nb = bands_for(num_faces) if bands is None else int(bands)
    tx, ty = _TILE
    f, zplane, i0, j0, bw, count, cpx, cpy, snapped = _setup(pos_clip, faces, width, height, corners=True)
    bh = jnp.where(bw > 0, count // jnp.maximum(bw, 1), 0)
    if nb > 1:  # items: (triangle, band), triangle-major, so draw order is kept
        i0, j0, bw, bh = (a.reshape(-1) for a in _bands(cpx, cpy, snapped, i0, j0, bw, bh, nb, ty))
    num_items = num_faces * nb
    dtype = f.dtype
    chunk = _TILE_CHUNK
    ntx = (bw + tx - 1) // tx
    ntiles = (ntx * ((bh + ty - 1) // ty)).astype(jnp.int64)
    starts = jnp.cumsum(ntiles) - ntiles
    num_tiles = jnp.sum(ntiles)
    # The items that have tiles, in draw order, and their first tile: the
    # tiles of a chunk belong to a contiguous run of at most chunk + 1 of them.
    has = ntiles > 0
    size = num_items + chunk + 1
    slot = jnp.where(has, jnp.cumsum(has.astype(jnp.int32)) - 1, size)  # out of bounds: dropped
    sentinel = jnp.iinfo(jnp.int64).max
    c_tri = jnp.zeros(size, jnp.int32).at[slot].set(jnp.arange(num_items, dtype=jnp.int32), mode="drop")
    c_start = jnp.full(size, sentinel, jnp.int64).at[slot].set(starts, mode="drop")
    num_chunks = (num_tiles + chunk - 1) // chunk
    # Per-item numbers, gathered once per tile: edge functions and depth
    # plane (float), bounding box and tile layout (int), and the triangle's id.
    ftab = jnp.concatenate([f.reshape(num_faces, 9), zplane], 1)  # (F, 12)
    tie = (f[..., 0] > 0) | ((f[..., 0] == 0) & (f[..., 1] > 0))  # (F, 3)
    cols = [i0, j0, i0 + bw - 1, j0 + bh - 1, ntx, tie[:, 0], tie[:, 1], tie[:, 2]]
    if nb > 1:  # per band: the triangle's numbers, and its id (the item's is not)
        ftab = jnp.repeat(ftab, nb, axis=0)
        cols[5:] = [jnp.repeat(tie[:, m], nb) for m in range(3)] + [jnp.repeat(jnp.arange(num_faces), nb)]
    itab = jnp.stack(cols, 1, dtype=jnp.int32)  # (items, 8 or 9)
    npix = width * height
    u = jnp.arange(tx, dtype=jnp.int32)
    v = jnp.arange(ty, dtype=jnp.int32)
    lane = jnp.arange(chunk, dtype=jnp.int64)
    id_bits = max(1, int(num_faces).bit_length())
    depth_bits = 62 - id_bits
    empty = jnp.iinfo(jnp.int64).max

    def tiles_of(c):
        """The triangle of each tile of chunk c."""
        first = c.astype(jnp.int64) * chunk
        base = jnp.searchsorted(c_start, first, side="right").astype(jnp.int64) - 1
        run = jax.lax.dynamic_slice(c_start, (base + 1,), (chunk,)) - first  # later starts, local
        marks = jnp.zeros(chunk, jnp.int32).at[jnp.where(run < chunk, run, chunk)].add(1, mode="drop")
        run_of = base + jnp.cumsum(marks).astype(jnp.int64)
        return c_tri[jnp.clip(run_of, 0, num_items - 1)], first + lane

    def key_pass(c, zkey):
        t, g = tiles_of(c)
        it = itab[t]  # (chunk, 8 or 9)
        ft = ftab[t]  # (chunk, 12)
        local = (g - starts[t]).astype(jnp.int32)
        row = jax.lax.div(local, jnp.maximum(it[:, 4], 1))  # both >= 0: floor division
        col = local - row * it[:, 4]
        px = (it[:, 0] + col * tx)[:, None, None] + u[None, None, :]  # (chunk, ty, tx)
        py = (it[:, 1] + row * ty)[:, None, None] + v[None, :, None]
        ok = (px <= it[:, 2, None, None]) & (py <= it[:, 3, None, None]) & (g < num_tiles)[:, None, None]
        cx = px.astype(dtype) * _SUBPIXEL + _SUBPIXEL / 2
        cy = py.astype(dtype) * _SUBPIXEL + _SUBPIXEL / 2
        inside = ok
        for k in range(3):
            a, b, d = (ft[:, 3 * k + m, None, None] for m in range(3))
            e = a * cx + b * cy + d
            inside = inside & ((e > 0) | ((e == 0) & (it[:, 5 + k, None, None] != 0)))
        z_ndc = ft[:, 9, None, None] * cx + ft[:, 10, None, None] * cy + ft[:, 11, None, None]
        inside = inside & (z_ndc >= -1) & (z_ndc <= 1)
        depth = 0.5 * z_ndc + 0.5
        # A candidate outside the triangle carries the empty key (a no-op for the
        # min), so its index needs no test: the edge functions are evaluated in
        # one fused pass (the key's), not again in the index's. (Clipped: the
        # lanes past the last tile may compute any row.)
        pix = jnp.clip(py * width + px, 0, npix - 1).reshape(-1)
        # The least key wins: the depth in the high bits, quantized down to a
        # multiple of 2^-depth_bits (2^-45 for 2^17 triangles, far finer than a GL
        # depth buffer), the triangle id in the low bits (draw order breaks ties).
        q = jnp.floor(depth * float(2**depth_bits)).astype(jnp.int64).reshape(-1)
        tid = it[:, 8] if nb > 1 else t
        key = (q << id_bits) | jnp.broadcast_to(tid[:, None], (chunk, tx * ty)).reshape(-1).astype(jnp.int64)
        key = jnp.where(inside.reshape(-1), key, empty)
        return zkey.at[pix].min(key, mode="drop")

    zkey = jax.lax.fori_loop(0, num_chunks.astype(jnp.int32), key_pass, jnp.full(npix, empty, jnp.int64))
    ids = jnp.where(zkey < empty, zkey & ((1 << id_bits) - 1), -1).astype(jnp.int32)
    return ids.reshape(height, width), jnp.sum(count.astype(jnp.int64)), num_tiles


@program(static_argnames=("resolution",), xla_defaults=True)  # (its code runs 10-40% faster with XLA's default emitters)
def _visibility_jit(pos_clip, faces, *, resolution):
    h, w = resolution
    return visibility64(pos_clip.astype(jnp.float64), faces, w, h)[0]


def _is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def in_x64(fn, out: jax.ShapeDtypeStruct, *args):
    """`fn(*args)` evaluated with float64 and int64 available, whatever the mode.

    `fn` is a jitted function of arrays (or pytrees of them) whose result does not
    depend on gradients. Concrete arguments: run under `jax.enable_x64`. Traced,
    with x64 on: traced inline. Traced without x64 (JAX's float32 default): on the
    host through `jax.pure_callback`, which runs the same compiled function on the
    same values, so the answer is the one an untraced call gives.
    """
    if not _is_traced(args):
        with jax.enable_x64(True):
            return fn(*args)
    args = jax.lax.stop_gradient(args)
    if jax.config.jax_enable_x64:
        return fn(*args)

    def host(*a):
        with jax.enable_x64(True):
            return np.asarray(fn(*a), out.dtype)

    return jax.pure_callback(host, out, *args, vmap_method="sequential")


def visibility(pos_clip: Float[Array, "V 4"], faces: Int[Leaf, "F 3"], resolution: tuple[int, int]) -> Int[Array, "H W"]:
    """The visible triangle of every pixel (`-1` for none), bottom row first.

    Not differentiable (coverage is piecewise constant); always float64 (see the
    module docstring), so traced and untraced calls, float32 and float64 alike,
    decide the same pixels from the same positions.
    """
    resolution = (int(resolution[0]), int(resolution[1]))
    faces = jnp.asarray(faces, jnp.int32)
    if not _is_traced((pos_clip, faces)):
        # Cast on the host (exact): the program is then the one a render of the same
        # mesh size and resolution runs (`visibility_of_clip`), compiled once for both.
        pos64 = np.asarray(pos_clip, np.float64)
        with jax.enable_x64(True):
            return visibility_of_clip(jax.device_put(pos64), faces, resolution)
    fn = functools.partial(_visibility_jit, resolution=resolution)
    return in_x64(fn, jax.ShapeDtypeStruct(resolution, jnp.int32), pos_clip, faces)


def visibility_of_clip(pos_clip: Float[Array, "V 4"], faces: Int[Array, "F 3"], resolution: tuple[int, int]) -> Int[Array, "H W"]:
    """`visibility` of float64 clip-space positions (call with x64 on, or inside a
    trace): one program per mesh size and resolution, shared by `rasterize` and the
    render's preparation (`_sources`)."""
    return _visibility_jit(pos_clip, faces, resolution=resolution)


def fragment_count(pos_clip: Float[Leaf, "V 4"], faces: Int[Leaf, "F 3"], resolution: tuple[int, int]) -> int:
    """The number of pixels in the triangles' bounding boxes (`rasterize` tests
    those of them in each triangle's bands: `candidate_count`)."""
    height, width = resolution
    with jax.enable_x64(True):
        *_, count = _setup(jnp.asarray(pos_clip, jnp.float64), jnp.asarray(faces, jnp.int32), width, height)
        return int(jnp.sum(count))


@functools.partial(jax.jit, static_argnames=("width", "height", "bands"))
def _candidates(pos, faces, *, width, height, bands):
    _, _, i0, j0, bw, count, px, py, snapped = _setup(pos, faces, width, height, corners=True)
    if bands > 1:
        bh = jnp.where(bw > 0, count // jnp.maximum(bw, 1), 0)
        _, _, bw, bh = _bands(px, py, snapped, i0, j0, bw, bh, bands, _TILE[1])
        count = bw * bh
    return jnp.sum(count.astype(jnp.int64))


def candidate_count(pos_clip, faces, resolution: tuple[int, int], bands: int | None = None) -> int:
    """The number of candidate pixels the visibility pass tests: those of the
    triangles' bands (`_bands`, `bands_for(F)` of them by default), before they are
    rounded up to whole tiles."""
    height, width = resolution
    faces = np.asarray(faces, np.int32)
    k = bands_for(faces.shape[0]) if bands is None else int(bands)
    with jax.enable_x64(True):
        pos = jnp.asarray(np.asarray(pos_clip, np.float64))
        return int(_candidates(pos, jnp.asarray(faces), width=int(width), height=int(height), bands=k))


# -- barycentrics and attributes ----------------------------------------------------


def face_table(faces, *attrs):
    """Per-face vertex values, one row per (vertex, channel): `(3 sum C, F)`.

    Every pixel then reads each row at its triangle: (H, W) arrays with no minor
    axis, which XLA on CPU compiles into few vectorised passes (a gathered
    (H, W, C) array would be read with a stride of C by every consumer)."""
    num_faces = faces.shape[0]
    cols = [a[faces].reshape(num_faces, 3 * a.shape[-1]) for a in attrs]
    return jnp.concatenate(cols, 1).T


def barycentrics(pos_clip, faces, tri_id, resolution: tuple[int, int], attrs=(), row0=0):
    """Perspective-correct barycentrics of every pixel centre in its triangle
    `tri_id` (differentiable in `pos_clip`), and vertex attributes gathered with them.

    **Arguments:** `attrs`: vertex attributes, `(V, C)` each. `tri_id` may be a band
    of the image's rows: `row0` (an int, or a traced integer scalar) is the window
    row of its first row, `resolution` the whole image's (the window transform).

    **Returns:** `(Fragments, rows)`: `rows[a][k][c]` is channel `c` of attribute
    `a` at vertex `k` of each pixel's triangle, (H, W), read from the same
    per-face table as the clip-space positions.
    """
    height, width = resolution
    x, y, z, w = (pos_clip[:, c] for c in range(4))
    vh = jnp.stack([(x + w) * (0.5 * width), (y + w) * (0.5 * height), w, z], -1)
    covered = tri_id >= 0
    t = jnp.where(covered, tri_id, 0)
    table = face_table(faces, vh, *attrs)
    rows = [table[j][t] for j in range(table.shape[0])]  # (H, W) each
    X, Y, Wc, Z = ([rows[4 * k + c] for k in range(3)] for c in range(4))
    dtype = vh.dtype
    if isinstance(row0, int) and row0 == 0:
        rows_y = jnp.arange(tri_id.shape[0], dtype=dtype)
    else:  # a band of rows: the same integer row numbers, then the same float
        rows_y = (jnp.arange(tri_id.shape[0], dtype=jnp.int32) + row0).astype(dtype)
    cy, cx = jnp.meshgrid(rows_y + 0.5, jnp.arange(tri_id.shape[1], dtype=dtype) + 0.5, indexing="ij")
    # q_k = det[V_i; V_j; p] with p = (cx, cy, 1), proportional to the barycentric
    # b_k. Subtracting W_i p and W_j p from the first two rows leaves the
    # determinant unchanged and makes it a 2D cross product of vectors relative to
    # the pixel centre: no cancellation of large window-coordinate products, which
    # matters in float32 for small triangles.
    ax = [X[k] - Wc[k] * cx for k in range(3)]
    ay = [Y[k] - Wc[k] * cy for k in range(3)]
    q = [ax[(k + 1) % 3] * ay[(k + 2) % 3] - ay[(k + 1) % 3] * ax[(k + 2) % 3] for k in range(3)]
    # One guard on the sum (a covered pixel of a triangle whose q's cancel in
    # rounding divides by 1, finite): a safe_div per barycentric makes XLA on CPU
    # recompute the cross products in every consumer (docs/performance.md).
    s = q[0] + q[1] + q[2]
    qsum = jnp.where(covered & (s != 0), s, 1)
    bary = tuple(jnp.where(covered, qk / qsum, 0) for qk in q)
    # z_ndc = (sum_k b_k Z_k) / (sum_k b_k W_k)
    num = bary[0] * Z[0] + bary[1] * Z[1] + bary[2] * Z[2]
    den = bary[0] * Wc[0] + bary[1] * Wc[1] + bary[2] * Wc[2]
    depth = jnp.where(covered, 0.5 * safe_div(num, jnp.where(covered, den, 1)) + 0.5, 1)
    out, off = [], 12
    for a in attrs:
        ch = a.shape[-1]
        out.append([[rows[off + k * ch + c] for c in range(ch)] for k in range(3)])
        off += 3 * ch
    return Fragments(tri_id, bary, depth), out


def interpolate_rows(weights: Vec3, rows, covered) -> tuple:
    """Perspective-correct interpolation of one attribute's gathered rows (see
    `barycentrics`): a tuple of (H, W) arrays, one per channel, 0 where not covered."""
    return tuple(
        jnp.where(covered, weights[0] * rows[0][c] + weights[1] * rows[1][c] + weights[2] * rows[2][c], 0)
        for c in range(len(rows[0]))
    )


def interpolate_packed(weights: Vec3, faces, tri_id, attrs, covered) -> list:
    """Perspective-correct interpolation of vertex attributes `(V, C)` each, read
    from a packed `(F, 3 sum C)` face table with two `(H, W, C')` gathers per
    pixel (not one `(H, W)` gather per row): a list of channel tuples, one per
    attribute, 0 where not covered. The same products summed in the same order as
    `barycentrics` + `interpolate_rows`, so the same values; cheaper for a textured
    mesh's uv and tangent frame (docs/performance.md)."""
    num_faces = faces.shape[0]
    table = jnp.concatenate([a[faces].reshape(num_faces, 3 * a.shape[-1]) for a in attrs], 1)
    # Two gathers of one table: with a single consumer XLA fuses the table's
    # construction into the per-pixel gather and recomputes it for every channel.
    t = jnp.where(covered, tri_id, 0)
    half = table.shape[1] // 2
    g = jnp.concatenate([table[:, :half][t], table[:, half:][t]], -1)
    out, off = [], 0
    for a in attrs:
        ch = a.shape[-1]
        rows = [[g[..., off + k * ch + c] for c in range(ch)] for k in range(3)]
        out.append(interpolate_rows(weights, rows, covered))
        off += 3 * ch
    return out


def gather_face_values(values: tuple, tri_id) -> tuple:
    """Per-face channels (F,) each, spread over the pixels each face covers (0 elsewhere)."""
    covered = tri_id >= 0
    t = jnp.where(covered, tri_id, 0)
    return tuple(jnp.where(covered, jnp.asarray(v)[t], 0) for v in values)


# -- the public stages ----------------------------------------------------------------


@program(static_argnames=("resolution",))
def _barycentrics_jit(pos_clip, faces, tri_id, *, resolution):
    return barycentrics(pos_clip, faces, tri_id, resolution)[0]


def rasterize(
    pos_clip: Float[Leaf, "V 4"],
    faces: Int[Leaf, "F 3"],
    resolution: tuple[int, int],
) -> Fragments:
    """Rasterize triangles given in clip space, with OpenGL's pixel rules.

    **Arguments:**

    - `pos_clip`: clip-space vertex positions `(x, y, z, w)`.
    - `faces`: vertex indices, counter-clockwise or not (no culling).
    - `resolution`: `(height, width)` in pixels.

    **Returns:** `Fragments` (bottom row first); `weights` and `depth` are
    differentiable in `pos_clip`.
    """
    resolution = (int(resolution[0]), int(resolution[1]))
    pos_clip = jnp.asarray(pos_clip)
    faces = jnp.asarray(faces, jnp.int32)
    tri_id = visibility(pos_clip, faces, resolution)
    if _is_traced(pos_clip):
        return barycentrics(pos_clip, faces, tri_id, resolution)[0]
    return _barycentrics_jit(pos_clip, faces, tri_id, resolution=resolution)


def interpolate(
    attr: Float[Leaf, "V C"],
    frags: Fragments,
    faces: Int[Leaf, "F 3"],
    mode: str = "smooth",
    provoking_vertex: str = "last",
) -> Float[Array, "H W C"]:
    """Interpolate a vertex attribute over the pixels.

    `mode="smooth"`: perspective-correct (GLSL's default); `mode="flat"`: every
    pixel takes the provoking vertex's value (GLSL `flat`), the last vertex of the
    triangle by default (`GL_LAST_VERTEX_CONVENTION`) or the first. Uncovered
    pixels get 0.
    """
    attr = jnp.asarray(attr)
    faces = jnp.asarray(faces, jnp.int32)
    if mode == "smooth":
        covered = frags.mask
        t = jnp.where(covered, frags.tri_id, 0)
        table = face_table(faces, attr)
        ch = attr.shape[-1]
        rows = [[table[k * ch + c][t] for c in range(ch)] for k in range(3)]
        return stack(interpolate_rows(frags.weights, rows, covered))
    if mode == "flat":
        v = faces[:, 2 if provoking_vertex == "last" else 0]
        return gather_faces(attr[v], frags)
    raise SceneError(f"interpolate: unknown mode {mode!r} (expected 'smooth' or 'flat')")


def gather_faces(face_attr: Float[Leaf, "F C"], frags: Fragments) -> Float[Array, "H W C"]:
    """Per-face values spread over the pixels each face covers (0 elsewhere)."""
    face_attr = jnp.asarray(face_attr)
    return stack(gather_face_values(tuple(face_attr[:, c] for c in range(face_attr.shape[-1])), frags.tri_id))


__all__ = ["Fragments", "rasterize", "visibility", "visibility_of_clip", "barycentrics", "interpolate", "gather_faces", "fragment_count"]
