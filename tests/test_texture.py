"""The texture sampler: OpenGL's GL_LINEAR lookup without mipmaps, v = 0 at the
bottom row of the image, texel centres at ((i + 1/2) / W, (j + 1/2) / H), repeat
and clamp-to-edge wrapping; checked on closed forms, against an independent
numpy implementation, and for gradients (finite everywhere, right where smooth)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import phongfit as pf
from phongfit._texture import MAX_TEXTURE_SIDE, Texture, bilinear, sample

# Image order: row 0 is the TOP row of the file. Bottom row (v near 0): 3, 4.
T22 = np.array([[[1.0], [2.0]], [[3.0], [4.0]]])
DTYPES = (np.float32, np.float64)


def _at(texels, uv, wrap="repeat", dtype=np.float64):
    return np.asarray(bilinear(jnp.asarray(texels, dtype), jnp.asarray(uv, dtype), wrap))


@pytest.mark.parametrize("dtype", DTYPES)
def test_texel_centres_return_the_texels_exactly(dtype):
    # centre of column i, row j from the bottom: ((i + 1/2) / W, (j + 1/2) / H)
    rng = np.random.default_rng(0)
    h, w = 5, 7
    texels = rng.uniform(0, 1, (h, w, 3)).astype(dtype)
    i, j = np.meshgrid(np.arange(w), np.arange(h), indexing="xy")
    uv = np.stack([(i + 0.5) / w, (j + 0.5) / h], -1)
    for wrap in ("repeat", "clamp"):
        got = _at(texels, uv, wrap, dtype)
        # row j from the bottom is image row h - 1 - j
        np.testing.assert_array_equal(got, texels[::-1])
        assert got.dtype == dtype


def test_v_zero_is_the_bottom_row_of_the_image():
    # a 1 x 2 texture split top / bottom: clamp, so that nothing wraps
    texels = np.array([[[10.0]], [[20.0]]])  # row 0 (top) = 10, row 1 (bottom) = 20
    assert _at(texels, [0.5, 0.0], "clamp")[0] == 20.0
    assert _at(texels, [0.5, 1.0], "clamp")[0] == 10.0
    assert _at(texels, [0.5, 0.25], "clamp")[0] == 20.0  # the bottom texel's centre
    assert _at(texels, [0.5, 0.75], "clamp")[0] == 10.0


def test_closed_forms_on_a_2x2_texture():
    # centres: (0.25, 0.25) -> bottom-left 3, (0.75, 0.25) -> 4, (0.25, 0.75) -> 1, (0.75, 0.75) -> 2
    got = _at(T22, [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])[:, 0]
    np.testing.assert_array_equal(got, [3, 4, 1, 2])
    # midpoints average: between two texels, and the centre of all four
    np.testing.assert_array_equal(_at(T22, [[0.5, 0.25], [0.25, 0.5], [0.5, 0.5]])[:, 0], [3.5, 2.0, 2.5])
    # a quarter of the way from the bottom-left centre to the right: 3 + 0.25 * (4 - 3)
    np.testing.assert_allclose(_at(T22, [0.375, 0.25])[0], 3.25, rtol=0, atol=1e-15)


def test_repeat_wraps_across_the_edge_and_clamp_holds():
    # u = 0 lies halfway between the last column's centre (wrapped) and the first's
    assert _at(T22, [0.0, 0.25], "repeat")[0] == 3.5  # (4 + 3) / 2
    assert _at(T22, [1.0, 0.25], "repeat")[0] == 3.5
    assert _at(T22, [0.25, 0.0], "repeat")[0] == 2.0  # bottom 3 with top 1
    assert _at(T22, [0.0, 0.0], "repeat")[0] == 2.5  # all four
    # clamp to edge: beyond the outermost centres, the edge texel
    assert _at(T22, [0.0, 0.25], "clamp")[0] == 3.0
    assert _at(T22, [1.0, 0.25], "clamp")[0] == 4.0
    assert _at(T22, [-5.0, 0.25], "clamp")[0] == 3.0
    assert _at(T22, [0.75, 7.0], "clamp")[0] == 2.0
    # repeat is periodic with period 1 in u and v
    uv = np.array([[0.1, 0.3], [0.9, 0.55], [0.5, 0.0]])
    for shift in ([1, 0], [0, -1], [3, 2], [-7, 5]):
        np.testing.assert_allclose(_at(T22, uv + shift), _at(T22, uv), rtol=0, atol=1e-12)


def _numpy_bilinear(texels, uv, wrap):
    """An independent implementation: per point, loops, with OpenGL's formulas
    written as in the GL 3.3 specification (section 3.8.11): i0 = floor(u W - 1/2),
    alpha = frac(u W - 1/2), j counted from the bottom of the image."""
    h, w, c = texels.shape
    bottom_up = texels[::-1]  # row j = 0 is the bottom row
    out = np.zeros((len(uv), c))
    for k, (u, v) in enumerate(uv):
        x, y = u * w - 0.5, v * h - 0.5
        i0, j0 = int(np.floor(x)), int(np.floor(y))
        a, b = x - np.floor(x), y - np.floor(y)

        def texel(i, j):
            if wrap == "repeat":
                i, j = i % w, j % h
            else:
                i, j = min(max(i, 0), w - 1), min(max(j, 0), h - 1)
            return bottom_up[j, i]

        out[k] = ((1 - a) * (1 - b) * texel(i0, j0) + a * (1 - b) * texel(i0 + 1, j0)
                  + (1 - a) * b * texel(i0, j0 + 1) + a * b * texel(i0 + 1, j0 + 1))
    return out


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_matches_an_independent_numpy_implementation(wrap, dtype):
    rng = np.random.default_rng(1)
    texels = rng.uniform(0, 1, (6, 9, 3))
    uv = rng.uniform(-1.5, 2.5, (500, 2))
    uv[:20] = rng.integers(-2, 3, (20, 2)) / 2  # edges, corners and seams
    ref = _numpy_bilinear(texels, uv, wrap)
    got = _at(texels.astype(dtype), uv.astype(dtype), wrap, dtype)
    tol = 1e-12 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(got, ref, rtol=0, atol=tol)


def test_batch_shapes_and_one_channel():
    tex = Texture(np.arange(12.0).reshape(3, 4))
    assert tex.shape == (3, 4, 1)
    assert sample(tex, np.zeros((5, 6, 2))).shape == (5, 6, 1)
    assert sample(tex, np.zeros(2)).shape == (1,)


def test_sample_is_jittable_and_takes_the_textures_wrap():
    tex = Texture(T22, wrap="clamp")
    f = jax.jit(sample)
    assert f(tex, jnp.array([0.0, 0.25]))[0] == 3.0
    assert f(Texture(T22), jnp.array([0.0, 0.25]))[0] == 3.5


# -- gradients ------------------------------------------------------------------


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
def test_gradients_in_texels_and_uv(wrap):
    """check_grads (forward and reverse, float64) at points off the texel grid,
    inside, outside [0, 1] and across the wrap."""
    rng = np.random.default_rng(2)
    texels = jnp.asarray(rng.uniform(0, 1, (4, 5, 3)))
    uv = jnp.asarray([[0.13, 0.41], [0.77, 0.93], [-0.31, 1.27], [0.02, 0.04], [0.98, 0.61]])

    def f(t, p):
        return jnp.sum(bilinear(t, p, wrap) ** 2)

    check_grads(f, (texels, uv), order=1, modes=("fwd", "rev"), eps=1e-6)
    check_grads(lambda t: bilinear(t, uv, wrap), (texels,), order=2, modes=("fwd", "rev"))
    # the value is linear in the texels: its derivative in them is the weights
    weights = jax.jacrev(lambda t: bilinear(t, uv[:1], wrap)[0, 0])(texels)
    assert float(jnp.sum(weights)) == pytest.approx(1.0, abs=1e-14)
    assert float(jnp.min(weights)) >= 0


def test_gradient_in_uv_is_the_finite_difference_of_the_texels():
    # inside the cell of the four centres: d/du = W * (4 - 3) = W * (2 - 1) = 2, and
    # d/dv = H * (top - bottom) = 2 * ((1 + 0.3) - (3 + 0.3)) = -4 at u = 0.4
    g = jax.grad(lambda p: bilinear(jnp.asarray(T22), p, "repeat")[0])(jnp.array([0.4, 0.3]))
    np.testing.assert_allclose(g, [2.0, -4.0], atol=1e-12)
    # on a centre (v = 0.25) the gradient is the one-sided one of the cell above
    g = jax.grad(lambda p: bilinear(jnp.asarray(T22), p, "repeat")[0])(jnp.array([0.4, 0.25]))
    np.testing.assert_allclose(g, [2.0, -4.0], atol=1e-12)
    # clamp, outside the edge centres: constant, zero gradient
    g = jax.grad(lambda p: bilinear(jnp.asarray(T22), p, "clamp")[0])(jnp.array([-0.4, 0.1]))
    np.testing.assert_array_equal(g, [0.0, 0.0])


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_gradients_are_finite_on_centres_edges_and_outside(wrap, dtype):
    rng = np.random.default_rng(3)
    texels = jnp.asarray(rng.uniform(0, 1, (4, 4, 3)), dtype)
    special = [0.0, 0.125, 0.25, 0.5, 0.875, 1.0, -1.0, 2.0, -1e6, 1e6, 1 - 1e-7, 1e-30]
    uv = jnp.asarray([[a, b] for a in special for b in special], dtype)

    def f(t, p):
        return jnp.sum(bilinear(t, p, wrap))

    gt, gp = jax.grad(f, argnums=(0, 1))(texels, uv)
    jt, jp = jax.jacfwd(f, argnums=(0, 1))(texels, uv)
    for g in (gt, gp, jt, jp):
        assert g.dtype == dtype
        assert bool(jnp.all(jnp.isfinite(g)))
    assert bool(jnp.all(jnp.isfinite(bilinear(texels, uv, wrap))))


# -- the Texture module -------------------------------------------------------------


def test_texture_refuses_bad_texels_in_one_line():
    with pytest.raises(pf.SceneError, match=r"^texture: 1 texels are not finite \(first at row 1, column 0\)$"):
        Texture(np.array([[[0.0], [1.0]], [[np.nan], [1.0]]]))
    with pytest.raises(pf.SceneError, match=r"^texture: expected \(H, W, C\) texels, got shape \(3,\)$"):
        Texture(np.zeros(3))
    with pytest.raises(pf.SceneError, match=r"^texture.wrap: unknown value 'mirror'"):
        Texture(T22, "mirror")
    with pytest.raises(pf.SceneError, match=f"larger than the limit of {MAX_TEXTURE_SIDE} x {MAX_TEXTURE_SIDE}"):
        Texture(np.zeros((1, MAX_TEXTURE_SIDE + 1)))


def test_a_texture_is_not_a_value():
    """Arithmetic on a texture (a value expected) says so in one line."""
    tex = Texture(T22)
    for op in (lambda t: t * 2.0, lambda t: 2.0 * t, lambda t: t + 1, lambda t: jnp.asarray(t), lambda t: np.asarray(t, float)):
        with pytest.raises(pf.SceneError, match="a texture is not a value"):
            op(tex)


def test_texture_is_a_pytree_with_static_wrap():
    tex = Texture(T22, "clamp", origin={"texture": "/x.png"})
    leaves = jax.tree_util.tree_leaves(tex)
    assert len(leaves) == 1 and leaves[0].shape == (2, 2, 1)
    assert tex.to_dict() == {"texture": "/x.png"}
    edited = jax.tree_util.tree_map(lambda a: a * 2, tex)
    assert edited.wrap == "clamp"
    assert edited.to_dict() == {"texels": (T22 * 2).tolist(), "wrap": "clamp"}
    # a traced texture samples like a concrete one
    g = jax.grad(lambda t: sample(t, jnp.array([0.25, 0.25]))[0])(Texture(jnp.asarray(T22)))
    assert float(g.texels[1, 0, 0]) == 1.0  # the bottom-left texel, image row 1
