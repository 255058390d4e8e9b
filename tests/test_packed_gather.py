"""`_raster.interpolate_packed` (a textured mesh's uv and tangent frame in
`Phong.points`) gives bit for bit what `barycentrics` + `interpolate_rows` give."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phongfit._raster import barycentrics, interpolate_packed, interpolate_rows


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_packed_equals_rows(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(3)
        v, f, h, w = 40, 60, 12, 16
        pos_clip = jnp.asarray(np.c_[rng.uniform(-1, 1, (v, 3)), rng.uniform(1, 2, (v, 1))], dtype)
        faces = jnp.asarray(rng.integers(0, v, (f, 3)), jnp.int32)
        tri_id = jnp.asarray(rng.integers(-1, f, (h, w)), jnp.int32)  # -1: uncovered
        attrs = (jnp.asarray(rng.normal(size=(v, 2)), dtype), jnp.asarray(rng.normal(size=(v, 4)), dtype))
        frags, rows = barycentrics(pos_clip, faces, tri_id, (h, w), attrs)
        covered = tri_id >= 0
        want = [interpolate_rows(frags.weights, r, covered) for r in rows]
        got = interpolate_packed(frags.weights, faces, tri_id, attrs, covered)
        assert [len(a) for a in got] == [2, 4]
        for a, b in zip(got, want):
            for x, y in zip(a, b):
                assert x.dtype == dtype and x.shape == (h, w)
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.all(np.asarray(got[1][0])[~np.asarray(covered)] == 0)
        assert np.any(np.asarray(got[1][0])[np.asarray(covered)] != 0)


def test_packed_is_differentiable():
    rng = np.random.default_rng(4)
    pos_clip = jnp.asarray(np.c_[rng.uniform(-1, 1, (10, 3)), np.ones((10, 1))], jnp.float32)
    faces = jnp.asarray(rng.integers(0, 10, (8, 3)), jnp.int32)
    tri_id = jnp.asarray(rng.integers(-1, 8, (4, 5)), jnp.int32)
    frags, _ = barycentrics(pos_clip, faces, tri_id, (4, 5))

    def loss(uv):
        (u, v_), = interpolate_packed(frags.weights, faces, tri_id, (uv,), tri_id >= 0)
        return jnp.sum(u * u + v_)

    g = jax.grad(loss)(jnp.asarray(rng.normal(size=(10, 2)), jnp.float32))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
