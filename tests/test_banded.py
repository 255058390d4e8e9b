"""A normal-mapped Phong frame shaded in bands of rows (`_texturing.shade`), and the
normal map read through its quad table (`_texture.quad_table`, `sample_quads`): both
give bit for bit what the whole-image path and the tap-by-tap lookup give
(docs/performance.md, "Textured frames")."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf
import phongfit._sources as sources
import phongfit._texturing as texturing
from phongfit import _cache
from phongfit._cache import compile_lowered
from phongfit._prepare import prepare
from phongfit._raster import barycentrics
from phongfit._render import image, render_program
from phongfit._texture import Texture, quad_table, sample_at, sample_quads

DTYPES = (jnp.float32, jnp.float64)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
@pytest.mark.parametrize("wrap", ("repeat", "clamp"))
def test_quads_are_the_taps_bit_for_bit(wrap, dtype):
    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(1)
        tex = Texture(jnp.asarray(rng.uniform(-1, 1, (5, 7, 3)), dtype), wrap)
        # inside, on the edges, on texel centres and outside [0, 1]
        u = jnp.asarray(np.r_[rng.uniform(-1.5, 2.5, 200), 0, 1, 0.5 / 7, -0.5 / 7, 1 + 0.5 / 7], dtype)
        v = jnp.asarray(np.r_[rng.uniform(-1.5, 2.5, 200), 0, 1, 0.5 / 5, 1 - 0.5 / 5, -2.0], dtype)
        want = np.asarray(sample_at(tex, u, v))
        got = np.asarray(sample_quads(tex, u, v))
        assert got.dtype == dtype and got.shape == (205, 3)
        np.testing.assert_array_equal(got, want)
        assert quad_table(tex).shape == ((5 * 7, 12) if wrap == "repeat" else (6 * 8, 12))


def test_quads_are_differentiable_in_the_texels():
    rng = np.random.default_rng(2)
    u, v = (jnp.asarray(rng.uniform(0, 1, 30), jnp.float32) for _ in range(2))
    texels = jnp.asarray(rng.uniform(-1, 1, (4, 4, 3)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(30, 3)), jnp.float32)
    want = jax.grad(lambda t: jnp.sum(w * sample_at(Texture(t), u, v)))(texels)
    got = jax.grad(lambda t: jnp.sum(w * sample_quads(Texture(t), u, v)))(texels)
    assert np.all(np.isfinite(np.asarray(got))) and np.any(np.asarray(got) != 0)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
def test_a_band_of_rows_has_the_whole_images_barycentrics(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(3)
        v, f, h, w = 30, 40, 13, 9
        pos_clip = jnp.asarray(np.c_[rng.uniform(-1, 1, (v, 3)), rng.uniform(1, 2, (v, 1))], dtype)
        faces = jnp.asarray(rng.integers(0, v, (f, 3)), jnp.int32)
        tri_id = jnp.asarray(rng.integers(-1, f, (h, w)), jnp.int32)
        attrs = (jnp.asarray(rng.normal(size=(v, 3)), dtype),)
        whole, (rows,) = barycentrics(pos_clip, faces, tri_id, (h, w), attrs)
        band, (band_rows,) = barycentrics(pos_clip, faces, tri_id[5:9], (h, w), attrs, jnp.int32(5))
        for a, b in zip(band.weights, whole.weights):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[5:9])
        np.testing.assert_array_equal(np.asarray(band_rows[2][1]), np.asarray(rows[2][1])[5:9])


def _mapped_sphere(size=(37, 29)):
    rng = np.random.default_rng(4)
    scene = pf.Scene.from_dict({
        "mesh": {"builtin": "uv_sphere", "rings": 10, "segments": 20},
        "camera": {"eye": [0.3, 0.6, 3.0], "target": [0, 0, 0], "up": [0, 1, 0], "width": size[1], "height": size[0]},
        "lights": [{"type": "point", "position": [2, 2, 3], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9],
                    "L_s": [0.6, 0.5, 0.9], "attenuation": [1, 0.1, 0.02]}],
        "material": {"rho_a": 0.3, "rho_d": [0.5, 0.6, 0.7], "rho_s": 0.8, "shininess": 12.0},
    })
    bumps = np.concatenate([rng.uniform(-0.4, 0.4, (16, 12, 2)), np.ones((16, 12, 1))], -1)
    bumps /= np.linalg.norm(bumps, axis=-1, keepdims=True)
    m = scene.mesh
    mesh = pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=Texture(bumps))
    return scene.replace(mesh=mesh, material={"rho_d": Texture(rng.uniform(0.1, 0.9, (8, 8, 3)))})


def _render(scene, dtype):
    """The image program traced afresh (a new function each call), so that the
    monkeypatched band height is the one it is traced with."""
    frame = prepare(scene, dtype=dtype)
    program = jax.jit(lambda f: image(f)).lower(frame)
    # As pf.render's first calls compile it: in tiers, its quick code (`_cache._Tiered`).
    first = render_program._program.xla_defaults and not _cache._tiers_on()
    return np.asarray(compile_lowered(program, xla_defaults=first)(frame))


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
def test_bands_and_quads_render_bit_for_bit_what_the_whole_image_does(monkeypatch, dtype):
    """37 rows in bands of 8 (the last one padded), with and without the quad table,
    against one band of the whole image read tap by tap."""
    scene = _mapped_sphere()
    monkeypatch.setattr(texturing, "BAND_ROWS", 1000)
    monkeypatch.setattr(sources, "QUAD_TEXELS", 0)
    whole = _render(scene, dtype)
    assert np.all(np.isfinite(whole)) and whole[..., 3].mean() > 0.3
    np.testing.assert_array_equal(np.asarray(pf.render(_mapped_sphere(), dtype=dtype)), whole)
    for quads in (0, 10**6):
        monkeypatch.setattr(sources, "QUAD_TEXELS", quads)
        for rows in (8, 1000):
            monkeypatch.setattr(texturing, "BAND_ROWS", rows)
            sc = _mapped_sphere()  # a new mesh object: a new source (its quad table or none)
            assert (prepare(sc, dtype=dtype).source.normal_quads is None) == (quads == 0)
            np.testing.assert_array_equal(_render(sc, dtype), whole)
    # and the normal map does change the image (the test can fail)
    plain = scene.replace(mesh=pf.Mesh(scene.mesh.positions, scene.mesh.faces, scene.mesh.normals, uv=scene.mesh.uv))
    assert np.abs(np.asarray(pf.render(plain, dtype=dtype)) - whole).max() > 1e-2


def test_a_source_keeps_a_quad_table_up_to_its_limit(monkeypatch):
    scene = _mapped_sphere()
    src = sources.source_of(scene.mesh, jnp.float32, textured=True)
    assert src.normal_quads is not None and src.normal_quads.shape == (16 * 12, 12)
    monkeypatch.setattr(sources, "QUAD_TEXELS", 16 * 12 - 1)
    assert sources.source_of(_mapped_sphere().mesh, jnp.float32, textured=True).normal_quads is None


def test_banded_gradients_in_the_normal_maps_texels_are_the_whole_images(monkeypatch):
    """Forward and reverse mode through the bands (a `lax.map`), traced texels (the
    quad table made inside the trace), against the whole image's."""
    scene = _mapped_sphere((19, 15))
    texels = jnp.asarray(scene.mesh.normal_map.texels, jnp.float64)
    m = scene.mesh
    w = jnp.asarray(np.random.default_rng(5).normal(size=(19, 15, 3)))

    def loss(t):
        mesh = pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=Texture(t))
        return jnp.sum(w * pf.render(scene.replace(mesh=mesh), dtype=jnp.float64)[..., :3])

    direction = jnp.asarray(np.random.default_rng(6).normal(size=texels.shape))
    monkeypatch.setattr(texturing, "BAND_ROWS", 1000)
    want = np.asarray(jax.grad(loss)(texels))
    monkeypatch.setattr(texturing, "BAND_ROWS", 4)
    rev = np.asarray(jax.grad(loss)(texels))
    _, fwd = jax.jvp(loss, (texels,), (direction,))  # forward mode, one direction
    assert np.all(np.isfinite(rev)) and np.abs(rev).max() > 0
    np.testing.assert_allclose(rev, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(float(fwd), float(np.sum(want * np.asarray(direction))), rtol=1e-10)
