"""The visibility pass with each triangle's box cut into bands of rows
(`_raster._bands`) decides every pixel as the whole-box pass does (`bands=1`, the
pass of 0.3 before the bands): the same visible triangle, pixel for pixel, on the
adversarial cases of test_raster.py (centres on edges and vertices, shared edges,
clipping, depth ties in draw order) and on random triangles (hypothesis). Window
row 0 is the bottom row here."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import phongfit as pf
from phongfit import _raster

BANDS = (2, 3, 4, 8)


@functools.cache
def _pass(size, bands):
    h, w = size
    return jax.jit(lambda p, f: _raster.visibility64(p, f, w, h, bands=bands)[0])


def ids(pos_clip, faces, size, bands):
    with jax.enable_x64(True):
        p = jnp.asarray(np.asarray(pos_clip, np.float64))
        f = jnp.asarray(np.asarray(faces, np.int32))
        return np.asarray(_pass(tuple(size), bands)(p, f))


def assert_same_pixels(pos_clip, faces, size, bands=BANDS, counts=True):
    """Every band count gives the whole-box pass's pixels (and tests no more
    candidates); returns those."""
    ref = ids(pos_clip, faces, size, 1)
    for k in bands:
        got = ids(pos_clip, faces, size, k)
        np.testing.assert_array_equal(got, ref, err_msg=f"bands={k}: {int((got != ref).sum())} pixels differ")
        if counts:
            assert _raster.candidate_count(pos_clip, faces, size, bands=k) <= _raster.candidate_count(
                pos_clip, faces, size, bands=1
            )
    return ref


def clip_from_window(xy, z=0.0, w=1.0, size=(64, 64)):
    h, wd = size
    xy = np.asarray(xy, np.float64)
    z = np.broadcast_to(np.asarray(z, np.float64), (len(xy),))
    w = np.broadcast_to(np.asarray(w, np.float64), (len(xy),))
    return np.stack([(2 * xy[:, 0] / wd - 1) * w, (2 * xy[:, 1] / h - 1) * w, z * w, w], -1)


@pytest.mark.parametrize("w_scale", [False, True])
def test_fan_with_edges_through_centres(w_scale):
    """A fan whose vertices are pixel centres: many centres exactly on shared
    edges and on vertices, and horizontal edges on the rows where bands meet."""
    size = (48, 56)
    ring = [(4.5, 4.5), (30.5, 2.5), (51.5, 10.5), (52.5, 30.5), (40.5, 44.5), (12.5, 44.5), (2.5, 24.5), (2.5, 12.5)]
    xy = np.asarray([(27.5, 23.5)] + ring)
    w = np.linspace(0.5, 2.0, len(xy)) if w_scale else 1.0
    faces = [[0, 1 + k, 1 + (k + 1) % len(ring)] for k in range(len(ring))]
    ref = assert_same_pixels(clip_from_window(xy, z=0.1, w=w, size=size), faces, size)
    assert (ref >= 0).sum() > 1000  # the fan covers most of the image


def test_grid_of_shared_edges_with_ties():
    """A grid of quads (two triangles each, both diagonals) with vertices on pixel
    centres and half-way between, jittered by multiples of 1/256 pixel: every kind
    of tie, and band boundaries on the vertices' rows."""
    size = (40, 44)
    rng = np.random.default_rng(3)
    n = 7
    g = np.stack(np.meshgrid(np.linspace(-1.5, 45.5, n + 1), np.linspace(-0.5, 41.5, n + 1), indexing="xy"), -1)
    g = g + rng.integers(-64, 65, g.shape) / 256.0
    g[..., 1][:, :] = np.round(g[..., 1] * 2) / 2  # rows of vertices at centres or between
    xy = g.reshape(-1, 2)
    faces = []
    for r in range(n):
        for c in range(n):
            a, b, d, e = r * (n + 1) + c, r * (n + 1) + c + 1, (r + 1) * (n + 1) + c, (r + 1) * (n + 1) + c + 1
            faces += [[a, b, e], [a, e, d]] if (r + c) % 2 else [[a, b, d], [b, e, d]]
    ref = assert_same_pixels(clip_from_window(xy, z=0.3, size=size), faces, size)
    assert np.all(ref >= 0)  # the grid covers every pixel once (shared edges, no gaps)


def test_clipped_and_overlapping_triangles():
    """Triangles crossing the near plane, behind the eye and beyond the far plane
    (the homogeneous path: one band), next to snapped ones that overlap at equal
    depth (draw order decides) and at crossing depths."""
    size = (32, 36)
    tris = [
        clip_from_window([(2.0, 2.0), (30.0, 4.0), (10.0, 29.0)], z=0.2, size=size),
        clip_from_window([(2.0, 2.0), (30.0, 4.0), (10.0, 29.0)], z=0.2, size=size),  # same depth: first wins
        clip_from_window([(5.5, 30.5), (34.5, 1.5), (33.5, 30.5)], z=[-0.9, 0.9, 0.0], size=size),
        np.asarray([[-0.5, -0.5, -0.3, 1.0], [0.6, -0.2, -1.5, -0.4], [0.1, 0.7, 0.5, 1.2]]),  # w < 0 at a vertex
        np.asarray([[-0.8, 0.6, 0.95, 1.0], [0.7, 0.5, 1.2, 1.0], [0.0, -0.9, 0.99, 1.0]]),  # beyond far in part
        clip_from_window([(-20.0, -10.0), (60.0, 5.0), (17.0, 70.0)], z=0.5, size=size),  # larger than the image
    ]
    pos = np.concatenate(tris)
    faces = np.arange(len(pos)).reshape(-1, 3)
    ref = assert_same_pixels(pos, faces, size)
    assert set(np.unique(ref)) >= {0, 2, 3, 5} and 1 not in set(np.unique(ref))


@pytest.mark.parametrize("eye", [(0.0, 0.0, 4.0), (0.3, 0.9, 1.15), (0.1, 0.05, 0.2)])
def test_sphere_from_outside_near_and_inside(eye):
    """The benchmark's icosphere (1280 triangles, 4 bands by default), seen from
    outside, from just beyond its surface (triangles at the near plane) and from
    inside (every triangle clipped or behind)."""
    scene = pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 3},
        camera={"eye": list(eye), "target": [0, 0, 0], "up": [0, 1, 0], "near": 0.1, "width": 72, "height": 64},
    )
    s = pf.to_jax(scene, jnp.float64)
    pos = np.asarray(pf.transform(s).pos_clip, np.float64)
    faces = np.asarray(s.mesh.faces)
    assert _raster.bands_for(len(faces)) == 4
    ref = assert_same_pixels(pos, faces, (64, 72), bands=(2, 4))
    assert (ref >= 0).any()
    np.testing.assert_array_equal(np.asarray(pf.rasterize(pos, faces, (64, 72)).tri_id), ref)


def test_bands_cut_the_candidates_of_big_triangles():
    """What the bands are for: a big triangle's box is half empty, its bands much
    less (and a snapped triangle's bands stay inside its box)."""
    size = (64, 64)
    pos = clip_from_window([(1.0, 1.0), (63.0, 2.0), (3.0, 62.0)], size=size)
    faces = np.asarray([[0, 1, 2]], np.int32)
    whole = _raster.candidate_count(pos, faces, size, bands=1)
    assert whole == pf.fragment_count(pos, faces, size)
    four = _raster.candidate_count(pos, faces, size, bands=4)
    assert four < 0.7 * whole
    assert four > (ids(pos, faces, size, 1) >= 0).sum()


_coord = st.integers(-16, 2 * 40 + 16).map(lambda v: v / 2.0)  # half pixels: centres and corners
_jit = st.sampled_from([0.0, 0.0, 1 / 256, -1 / 256, 0.25])


@st.composite
def triangle_soups(draw, n=10):
    xy = np.asarray([[draw(_coord) + draw(_jit), draw(_coord) + draw(_jit)] for _ in range(3 * n)])
    z = np.asarray([draw(st.sampled_from([-1.2, -0.5, 0.0, 0.0, 0.5, 0.999, 1.3])) for _ in range(3 * n)])
    w = np.asarray([draw(st.sampled_from([1.0, 1.0, 0.5, 2.0, 1e-3, -0.5])) for _ in range(3 * n)])
    return xy, z, w


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(triangle_soups())
def test_random_triangles_decide_as_the_whole_box_pass(soup):
    """Random triangles with vertices on half pixels (ties everywhere), some
    clipped (w < 0, w tiny, z beyond the planes), overlapping at equal depths."""
    xy, z, w = soup
    size = (40, 40)
    pos = clip_from_window(xy, z=z, w=w, size=size)
    pos[w < 0] *= -1  # a vertex behind the eye: the same line of sight, w < 0
    assert_same_pixels(pos, np.arange(len(pos)).reshape(-1, 3), size, bands=(2, 4), counts=False)
