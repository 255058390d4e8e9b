"""The rasterizer against OpenGL's rules: coverage, the fill rule, clipping, depth,
perspective-correct barycentrics. Window row 0 is the bottom row here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf


def clip_from_window(xy, z=0.0, w=1.0, size=(64, 64)):
    """Clip-space positions whose window coordinates are `xy` (pixels), with NDC
    depth z and clip w (any w > 0 projects to the same window point)."""
    h, wd = size
    xy = np.asarray(xy, np.float64)
    z = np.broadcast_to(np.asarray(z, np.float64), (len(xy),))
    w = np.broadcast_to(np.asarray(w, np.float64), (len(xy),))
    x_ndc = 2 * xy[:, 0] / wd - 1
    y_ndc = 2 * xy[:, 1] / h - 1
    return np.stack([x_ndc * w, y_ndc * w, z * w, w], -1)


def coverage_counts(pos_clip, faces, size):
    """How many triangles cover each pixel (each triangle rasterized alone)."""
    counts = np.zeros(size, int)
    for f in faces:
        frags = pf.rasterize(jnp.asarray(pos_clip), jnp.asarray(f[None]), size)
        counts += np.asarray(frags.mask)
    return counts


def centres(size):
    h, w = size
    j, i = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    return i, j


def inside_convex(poly, size, margin):
    """Pixel centres inside a counter-clockwise convex polygon by more than
    `margin`, and those outside by more than `margin`."""
    x, y = centres(size)
    inner = np.ones(size, bool)
    outer = np.zeros(size, bool)
    n = len(poly)
    for k in range(n):
        a, b = np.asarray(poly[k]), np.asarray(poly[(k + 1) % n])
        d = b - a
        dist = (d[0] * (y - a[1]) - d[1] * (x - a[0])) / np.linalg.norm(d)
        inner &= dist > margin
        outer |= dist < -margin
    return inner, outer


@pytest.mark.parametrize("w_scale", [False, True])
def test_fan_covers_interior_exactly_once(w_scale):
    """A convex polygon cut into a fan of triangles at odd angles, with vertices on
    pixel centres so that edges pass exactly through many centres: every pixel is
    covered at most once, and exactly once inside."""
    size = (48, 56)
    poly = [(4.5, 3.5), (30.5, 6.5), (50.5, 20.5), (44.5, 41.5), (20.5, 44.5), (6.5, 30.5)]
    centre = (25.5, 23.5)
    xy = np.array(poly + [centre])
    c = len(poly)
    faces = np.array([(k, (k + 1) % c, c) for k in range(c)], np.int32)
    w = np.linspace(0.5, 3.0, len(xy)) if w_scale else 1.0
    pos = clip_from_window(xy, z=0.1, w=w, size=size)
    counts = coverage_counts(pos, faces, size)
    assert counts.max() == 1
    inner, outer = inside_convex(poly, size, 1e-6)
    assert np.all(counts[inner] == 1)
    assert np.all(counts[outer] == 0)
    # Reversed winding: the same pixels.
    counts_rev = coverage_counts(pos, faces[:, ::-1].copy(), size)
    np.testing.assert_array_equal(counts, counts_rev)


def test_quad_two_triangles_at_odd_angles():
    """A quad of two triangles sharing a diagonal: the union covers the interior
    exactly once, and the two triangles never share a pixel."""
    size = (40, 40)
    quad = [(3.5, 5.5), (33.5, 2.5), (36.5, 30.5), (8.5, 35.5)]
    pos = clip_from_window(quad, z=-0.2, size=size)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    counts = coverage_counts(pos, faces, size)
    assert counts.max() == 1
    inner, outer = inside_convex(quad, size, 1e-6)
    assert np.all(counts[inner] == 1) and np.all(counts[outer] == 0)


def test_top_left_rule():
    """Centres exactly on a shared edge: a horizontal edge gives the pixel to the
    triangle with the larger window y, any other edge to the triangle on its right."""
    size = (20, 20)
    # Horizontal shared edge at y = 10.5 (the centres of row 10).
    xy = [(2.5, 2.5), (17.5, 10.5), (2.5, 10.5), (2.5, 18.5)]
    pos = clip_from_window(xy, size=size)
    below, above = [0, 1, 2], [2, 1, 3]
    frags = pf.rasterize(jnp.asarray(pos), jnp.asarray([below, above], jnp.int32), size)
    tri = np.asarray(frags.tri_id)
    assert tri[10, 3] == 1 and tri[10, 8] == 1  # row 10 goes to the upper triangle
    assert tri[9, 3] == 0 and tri[11, 3] == 1
    # Vertical shared edge at x = 10.5 (the centres of column 10).
    xy = [(10.5, 1.5), (10.5, 18.5), (2.5, 10.0), (18.5, 10.0)]
    pos = clip_from_window(xy, size=size)
    left, right = [0, 1, 2], [1, 0, 3]
    frags = pf.rasterize(jnp.asarray(pos), jnp.asarray([left, right], jnp.int32), size)
    tri = np.asarray(frags.tri_id)
    assert tri[10, 10] == 1 and tri[5, 10] == 1  # column 10 goes to the right triangle
    assert tri[10, 9] == 0 and tri[10, 11] == 1
    # A lone triangle's own top/right edges are left out: pixel centres exactly on
    # the top horizontal edge (y = 10.5) are not covered.
    xy = [(2.5, 2.5), (17.5, 10.5), (2.5, 10.5)]
    frags = pf.rasterize(jnp.asarray(clip_from_window(xy, size=size)), jnp.asarray([[0, 1, 2]], jnp.int32), size)
    assert not np.asarray(frags.mask)[10].any()
    assert np.asarray(frags.mask)[9, 3]


def _reference_raster(pos, faces, size):
    """Brute force in float64 numpy, every pixel against every triangle: 2D
    homogeneous barycentrics, z in [-1, 1], depth LESS in draw order. Returns
    tri_id and a mask of pixels too close to some edge to be decided this way."""
    h, w = size
    x, y = centres(size)
    p = np.stack([x, y, np.ones_like(x)], -1)
    vh = np.stack([(pos[:, 0] + pos[:, 3]) * w / 2, (pos[:, 1] + pos[:, 3]) * h / 2, pos[:, 3]], -1)
    best = np.full(size, np.inf)
    tri = np.full(size, -1)
    ambiguous = np.zeros(size, bool)
    for t, f in enumerate(faces):
        m = vh[f].T  # columns are vertices
        det = np.linalg.det(m)
        if det == 0:
            continue
        q = p @ np.linalg.inv(m).T  # (H, W, 3): M^-1 p
        z_ndc = q @ pos[f, 2]
        inside = np.all(q > 0, -1) & (z_ndc >= -1) & (z_ndc <= 1)
        near_edge = np.any(np.abs(q) < 1e-9 * np.abs(q).sum(-1, keepdims=True), -1)
        depth = 0.5 * z_ndc + 0.5
        ambiguous |= near_edge & (np.all(q > -1e-9, -1))
        win = inside & (depth < best)
        best = np.where(win, depth, best)
        tri = np.where(win, t, tri)
    return tri, ambiguous


@pytest.mark.parametrize("seed", [0, 1])
def test_random_triangles_against_brute_force(seed):
    """Many random triangles, some crossing the near plane or the eye plane (w <= 0),
    some beyond far: the binned rasterizer equals the brute-force reference."""
    rng = np.random.default_rng(seed)
    size = (37, 45)
    n = 60
    centre = rng.uniform(-1.2, 1.2, (n, 1, 2))
    spread = rng.uniform(0.02, 0.8, (n, 1, 1))
    xy_ndc = centre + spread * rng.normal(size=(n, 3, 2))
    w = rng.uniform(0.3, 3.0, (n, 3))
    w[:5, 0] = -rng.uniform(0.1, 1.0, 5)  # a vertex behind the eye
    z_ndc = rng.uniform(-1.3, 1.3, (n, 3))
    pos = np.concatenate([xy_ndc * w[..., None], (z_ndc * w)[..., None], w[..., None]], -1).reshape(-1, 4)
    faces = np.arange(3 * n, dtype=np.int32).reshape(n, 3)
    frags = pf.rasterize(jnp.asarray(pos), jnp.asarray(faces), size)
    ref, ambiguous = _reference_raster(pos, faces, size)
    got = np.asarray(frags.tri_id)
    ok = ~ambiguous
    assert ok.mean() > 0.9
    mismatch = np.argwhere((got != ref) & ok)
    assert len(mismatch) == 0, f"{len(mismatch)} pixels differ, e.g. {mismatch[:5].tolist()}"
    assert (ref >= 0).sum() > 100  # the test sees real coverage


def test_depth_test_less_in_draw_order():
    size = (16, 16)
    xy = [(1.0, 1.0), (15.0, 1.0), (8.0, 15.0)]
    near = clip_from_window(xy, z=-0.5, size=size)
    far = clip_from_window(xy, z=0.5, size=size)
    pos = jnp.asarray(np.concatenate([far, near, near]))
    faces = jnp.asarray([[0, 1, 2], [3, 4, 5], [6, 7, 8]], jnp.int32)
    frags = pf.rasterize(pos, faces, size)
    tri = np.asarray(frags.tri_id)
    covered = tri >= 0
    # The nearer triangle wins; of the two equally near, the first drawn (LESS).
    assert covered.sum() > 50 and np.all(tri[covered] == 1)
    np.testing.assert_allclose(np.asarray(frags.depth)[covered], 0.25, atol=1e-12)
    assert np.all(np.asarray(frags.depth)[~covered] == 1)


def test_degenerate_behind_and_beyond_cover_nothing():
    size = (16, 16)
    pos = np.concatenate(
        [
            clip_from_window([(1.0, 1.0), (8.0, 8.0), (15.0, 15.0)], size=size),  # zero area
            clip_from_window([(1.0, 1.0), (15.0, 1.0), (8.0, 15.0)], size=size) * -1,  # behind the eye
            clip_from_window([(1.0, 1.0), (15.0, 1.0), (8.0, 15.0)], z=1.5, size=size),  # beyond far
            clip_from_window([(1.0, 1.0), (15.0, 1.0), (8.0, 15.0)], z=-1.5, size=size),  # before near
        ]
    )
    faces = np.arange(12, dtype=np.int32).reshape(4, 3)
    frags = pf.rasterize(jnp.asarray(pos), jnp.asarray(faces), size)
    assert not np.asarray(frags.mask).any()


def _camera_scene(mesh, eye, target, width, height, fov=60.0, near=0.1):
    return pf.default_scene(
        mesh=mesh,
        camera={"eye": eye, "target": target, "up": [0, 1, 0], "fov_y": fov, "near": near, "far": 50.0, "width": width, "height": height},
    )


def _pixel_rays(scene):
    """World-space rays through the pixel centres (bottom row first)."""
    cam = scene.camera
    h, w = cam.height, cam.width
    vp = np.asarray(pf.perspective(cam.fov_y, w / h, cam.near, cam.far) @ pf.look_at(cam.eye, cam.target, cam.up))
    inv = np.linalg.inv(vp)
    x, y = centres((h, w))
    ndc = np.stack([2 * x / w - 1, 2 * y / h - 1, np.full_like(x, -1.0), np.ones_like(x)], -1)
    far = ndc.copy()
    far[..., 2] = 1
    a = ndc @ inv.T
    b = far @ inv.T
    a = a[..., :3] / a[..., 3:]
    b = b[..., :3] / b[..., 3:]
    return a, b - a


def test_near_plane_crossing_plane_and_perspective_correct():
    """A large floor reaching behind the camera: coverage is what the ray-plane
    intersection says (within [near, far]), and the interpolated world position
    of every covered pixel is the exact intersection point (perspective-correct)."""
    scene = _camera_scene({"builtin": "plane", "size": 40.0, "subdivisions": 1}, [0, 1, 0.5], [0, 0.2, -3], 48, 36)
    scene = scene.replace(model=[[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])  # z=0 plane -> y=0 floor
    s = pf._render.to_jax(scene)
    geom = pf.transform(s)
    # The floor's triangles have vertices behind the eye (w < 0).
    assert np.any(np.asarray(geom.pos_clip)[:, 3] < 0)
    frags = pf.rasterize(geom.pos_clip, s.mesh.faces, (36, 48))
    origin, d = _pixel_rays(scene)
    t = -origin[..., 1] / d[..., 1]  # floor y = 0
    hit = (t > 0) & (t < 1) & (np.abs(origin[..., 0] + t * d[..., 0]) < 20)
    mask = np.asarray(frags.mask)
    assert mask.sum() > 300
    np.testing.assert_array_equal(mask, hit)
    p = np.asarray(pf.interpolate(geom.pos_world, frags, s.mesh.faces))
    expected = origin + t[..., None] * d
    np.testing.assert_allclose(p[mask], expected[mask], atol=1e-9)


def test_slanted_quad_linear_attribute():
    """Perspective-correct interpolation of an attribute linear in world space on a
    slanted quad equals its analytic value at the ray-plane intersection."""
    scene = _camera_scene({"builtin": "plane", "size": 2.0, "subdivisions": 3}, [0.3, 0.2, 3.0], [0, 0, 0], 40, 40, fov=40)
    tilt = np.deg2rad(55)
    rot = [[np.cos(tilt), 0, np.sin(tilt), 0], [0, 1, 0, 0], [-np.sin(tilt), 0, np.cos(tilt), 0], [0, 0, 0, 1]]
    scene = scene.replace(model=rot)
    s = pf._render.to_jax(scene)
    geom = pf.transform(s)
    frags = pf.rasterize(geom.pos_clip, s.mesh.faces, (40, 40))
    a = np.array([0.7, -1.3, 2.1])
    attr = geom.pos_world @ jnp.asarray(a) + 0.25
    got = np.asarray(pf.interpolate(attr[:, None], frags, s.mesh.faces))[..., 0]
    origin, d = _pixel_rays(scene)
    nrm = np.array(rot)[:3, :3] @ np.array([0, 0, 1.0])
    t = -(origin @ nrm) / (d @ nrm)
    expected = (origin + t[..., None] * d) @ a + 0.25
    mask = np.asarray(frags.mask)
    assert mask.sum() > 200
    np.testing.assert_allclose(got[mask], expected[mask], atol=1e-10)
    # Screen-linear (affine) interpolation would be off by far more than that.
    assert np.ptp(expected[mask]) > 1


def test_flat_interpolation_provoking_vertex():
    size = (16, 16)
    pos = jnp.asarray(clip_from_window([(1.0, 1.0), (15.0, 1.0), (8.0, 15.0)], size=size))
    faces = jnp.asarray([[0, 1, 2]], jnp.int32)
    frags = pf.rasterize(pos, faces, size)
    attr = jnp.asarray([[10.0], [20.0], [30.0]])
    m = np.asarray(frags.mask)
    last = np.asarray(pf.interpolate(attr, frags, faces, mode="flat"))[..., 0]
    first = np.asarray(pf.interpolate(attr, frags, faces, mode="flat", provoking_vertex="first"))[..., 0]
    assert np.all(last[m] == 30) and np.all(first[m] == 10)
    assert np.all(last[~m] == 0)


def test_traced_positions_rasterize_without_a_capacity():
    """Nothing is sized in advance: concrete and traced positions (float32 or float64,
    jitted or not) give the same pixels, whatever the fragment count."""
    size = (128, 128)
    pos = jnp.asarray(clip_from_window([(0.0, 0.0), (128.0, 0.0), (0.0, 128.0)], size=size))
    faces = jnp.asarray([[0, 1, 2]], jnp.int32)
    assert pf.fragment_count(pos, faces, size) == 128 * 128  # the bounding box is the whole viewport
    # The centres on the hypotenuse (x + y = 128) belong to the triangle on its
    # upper right: left out.
    ref = np.asarray(pf.rasterize(pos, faces, size).tri_id)
    assert int((ref >= 0).sum()) == 127 * 128 // 2
    for dtype in (jnp.float32, jnp.float64):
        tri = jax.jit(lambda p: pf.rasterize(p, faces, size).tri_id)(pos.astype(dtype))
        np.testing.assert_array_equal(np.asarray(tri), ref)


def test_barycentrics_float32():
    size = (24, 24)
    pos = jnp.asarray(clip_from_window([(1.0, 1.0), (23.0, 2.0), (9.0, 22.0)], w=[1.0, 2.0, 0.5], size=size), jnp.float32)
    frags = pf.rasterize(pos, jnp.asarray([[0, 1, 2]], jnp.int32), size)
    assert frags.bary.dtype == jnp.float32 and frags.depth.dtype == jnp.float32
    b = np.asarray(frags.bary)[np.asarray(frags.mask)]
    np.testing.assert_allclose(b.sum(-1), 1, atol=1e-6)
    assert np.all(b >= -1e-6)


def test_traced_float32_matches_concrete():
    """Inside a float32 trace without x64 (JAX's default) the visibility pass runs on
    the host in float64, so it decides exactly the pixels the concrete pass decides."""
    scene = pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 4},
        camera={"eye": [0.2, 0.3, 3.0], "target": [0, 0, 0], "up": [0, 1, 0], "width": 96, "height": 80},
    )
    s = pf.to_jax(scene, jnp.float32)
    geom = pf.transform(s)
    ref = np.asarray(pf.rasterize(geom.pos_clip, s.mesh.faces, (80, 96)).tri_id)
    with jax.enable_x64(False):
        pos = jnp.asarray(np.asarray(geom.pos_clip), jnp.float32)
        faces = jnp.asarray(np.asarray(s.mesh.faces), jnp.int32)
        tri = np.asarray(jax.jit(lambda p: pf.rasterize(p, faces, (80, 96)).tri_id)(pos))
    assert (ref >= 0).sum() > 2000
    np.testing.assert_array_equal(tri, ref)


def test_render_and_rasterize_share_the_visibility_program():
    """A render and `pf.rasterize` of the same mesh size and resolution run one
    float64 visibility program (compiled once, not once each), and cover the same
    pixels (from float64 positions)."""
    from phongfit import _raster

    scene = pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 2},
        camera={"eye": [0.2, 0.3, 3.0], "target": [0, 0, 0], "up": [0, 1, 0], "width": 40, "height": 32},
    )
    _raster._visibility_jit.clear_cache()
    image = np.asarray(pf.render(scene))
    assert _raster._visibility_jit._cache_size() == 1
    for dtype in (jnp.float32, jnp.float64):
        s = pf.to_jax(scene, dtype)
        frags = pf.rasterize(pf.transform(s).pos_clip, s.mesh.faces, (32, 40))
        assert _raster._visibility_jit._cache_size() == 1
        covered = np.asarray(frags.mask)[::-1]  # top row first, as the image
        assert covered.sum() > 300
        if dtype == jnp.float64:  # the same clip-space positions as the render's
            np.testing.assert_array_equal(covered, image[..., 3] > 0)
