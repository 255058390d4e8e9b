"""Pixel parity of `phongfit.render` (float32) with the GLSL shaders (phongfit.gl).

Seven scenes (phongfit/gl/_parity.py, one with an orthographic camera) x the three schemes x each term alone and the
sum; three textured scenes (reflectance and shininess textures, normal maps) the same way,
with the same thresholds. Pass: coverage (alpha > 0.5) differs on at most 0.1% of all pixels; on the
common coverage eroded by one pixel (8-neighbourhood), the 99.9th percentile of
max_rgb |JAX - GLSL| is at most 1e-3 for Gouraud and Phong, and for flat shading
at most 1% of those pixels differ by more than 1e-3 (a pixel on a shared edge can
go to either triangle, and flat colours jump there). Plus closed forms the GLSL
renderer must meet on its own.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf
from phongfit.gl._parity import (
    COMPONENT_SETS,
    compare,
    describe,
    normal_map_parity_scenes,
    parity_scenes,
    passes,
    textured_parity_scenes,
)

pytestmark = pytest.mark.gl

SCHEMES = ("gouraud", "phong", "flat")
SCENE_NAMES = (
    "blob_rgb",
    "icosphere_nonuniform",
    "torus_two_lights",
    "plane_near_clip",
    "obj_two_spheres",
    "uv_sphere_first_ss2",
    "icosphere_ortho",
)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory, gl_available):
    return parity_scenes(str(tmp_path_factory.mktemp("gl_parity")))


def _label(components):
    return "+".join(components)


@pytest.mark.parametrize("components", COMPONENT_SETS, ids=_label)
@pytest.mark.parametrize("shading", SCHEMES)
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_parity(scenes, name, shading, components):
    from phongfit.gl import render_glsl

    scene, what = scenes[name]
    img_jax = np.asarray(pf.render(scene, shading=shading, components=components, dtype=jnp.float32))
    img_gl = render_glsl(scene, shading=shading, components=components)
    assert img_jax.shape == img_gl.shape == (scene.camera.height, scene.camera.width, 4)
    assert img_gl.dtype == np.float32
    stats = compare(img_jax, img_gl)
    assert stats["eroded"] > 0.2 * stats["covered_jax"], f"{name}: too little interior to compare ({describe(stats)})"
    assert passes(stats, shading), f"{name} ({what}), {shading}, {_label(components)}: {describe(stats)}"


TEXTURED_NAMES = ("uv_sphere_textured", "torus_normal_map", "plane_textured_ortho")


@pytest.fixture(scope="module")
def textured_scenes(tmp_path_factory, gl_available):
    return textured_parity_scenes(str(tmp_path_factory.mktemp("gl_parity_textured")))


@pytest.mark.parametrize("components", COMPONENT_SETS, ids=_label)
@pytest.mark.parametrize("shading", (*SCHEMES, "flat_face"))
@pytest.mark.parametrize("name", TEXTURED_NAMES)
def test_parity_textured(textured_scenes, name, shading, components):
    """Textured materials and normal maps: the same thresholds as untextured scenes
    (flat_face takes no normal map: those scenes are refused, test_glsl_errors)."""
    from phongfit.gl import render_glsl

    scene, what = textured_scenes[name]
    if shading == "flat_face" and scene.mesh.normal_map is not None:
        pytest.skip("flat_face refuses a normal map (no tangent frame for the face normal)")
    img_jax = np.asarray(pf.render(scene, shading=shading, components=components, dtype=jnp.float32))
    img_gl = render_glsl(scene, shading=shading, components=components)
    stats = compare(img_jax, img_gl)
    assert stats["eroded"] > 0.2 * stats["covered_jax"], f"{name}: too little interior to compare ({describe(stats)})"
    assert passes(stats, shading), f"{name} ({what}), {shading}, {_label(components)}: {describe(stats)}"


NORMAL_MAP_NAMES = ("normal_map_rgb_map", "normal_map_grey_oblique", "normal_map_lobe_maps", "normal_map_uniform")


@pytest.fixture(scope="module")
def normal_map_scenes(tmp_path_factory, gl_available):
    return normal_map_parity_scenes(str(tmp_path_factory.mktemp("gl_parity_normal_map")))


@pytest.mark.parametrize("components", COMPONENT_SETS, ids=_label)
@pytest.mark.parametrize("name", NORMAL_MAP_NAMES)
def test_parity_normal_map(normal_map_scenes, name, components):
    """Normal-map geometry (fragment_normal_map.glsl), with an RGB and a grey rho_d
    map, with rho_d, rho_s and shininess maps, and without: the Phong scheme's
    thresholds (the only scheme it takes; rho_a is a value on this geometry, as in
    `pf.render`)."""
    from phongfit.gl import render_glsl

    scene, what = normal_map_scenes[name]
    img_jax = np.asarray(pf.render(scene, components=components, dtype=jnp.float32))
    img_gl = render_glsl(scene, components=components)
    assert img_gl.shape == img_jax.shape and img_gl.dtype == np.float32
    stats = compare(img_jax, img_gl)
    assert stats["coverage_mismatch"] == 0, describe(stats)  # the mask, on both sides
    assert stats["eroded"] > 0.5 * stats["covered_jax"], f"{name}: too little interior to compare ({describe(stats)})"
    assert passes(stats, "phong"), f"{name} ({what}), {_label(components)}: {describe(stats)}"


def _frontal_normal_map(rho_d, **changes):
    """A normal map facing the camera everywhere inside a disc, camera frame = world,
    one directional light straight along the view."""
    h, w = np.shape(rho_d)[:2]
    j, i = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    mask = (i - w / 2) ** 2 + (j - h / 2) ** 2 < (0.4 * min(h, w)) ** 2
    normals = np.where(mask[..., None], [0.0, 0.0, 1.0], 0.0)
    d = {
        "normal_map": {"normals": normals.tolist(), "mask": mask.tolist()},
        "camera": {"projection": "orthographic", "eye": [0, 0, 1], "target": [0, 0, 0], "up": [0, 1, 0],
                   "height_world": 2.0, "near": 0.1, "far": 10.0, "width": w, "height": h},
        "lights": [{"type": "directional", "direction": [0, 0, -1], "L_a": [0.25, 0.5, 0.125],
                    "L_d": [0.5, 0.75, 2.0], "L_s": [0, 0, 0]}],
        "material": {"rho_a": [0.5, 0.75, 1.5], "rho_d": np.asarray(rho_d).tolist(), "rho_s": 0.0, "shininess": 10.0},
        "shading": "phong",
        "background": [0.3, 0.2, 0.1],
    }
    d.update(changes)
    return pf.Scene.from_dict(d), mask


def test_glsl_normal_map_closed_form(gl_available):
    """Facing the light: diffuse is rho_d's texel times L_d, bit for bit, at every
    pixel of the mask (the map read one texel per pixel, rows top first); ambient
    is rho_a L_a; outside the mask the background with alpha 0."""
    from phongfit.gl import render_glsl

    rng = np.random.default_rng(5)
    rho_d = rng.uniform(0.05, 1.0, (18, 26, 3)).astype(np.float32).astype(np.float64)
    scene, mask = _frontal_normal_map(rho_d)
    img = render_glsl(scene, components=("diffuse",))
    assert np.array_equal(img[..., 3], mask.astype(np.float32))
    want = (rho_d.astype(np.float32) * np.float32([0.5, 0.75, 2.0]))[mask]
    np.testing.assert_array_equal(img[..., :3][mask], want)
    np.testing.assert_array_equal(img[..., :3][~mask], np.broadcast_to(np.float32([0.3, 0.2, 0.1]), (int((~mask).sum()), 3)))
    amb = render_glsl(scene, components=("ambient",))
    np.testing.assert_array_equal(amb[..., :3][mask], np.broadcast_to(np.float32([0.125, 0.375, 0.1875]), (int(mask.sum()), 3)))
    grey, _ = _frontal_normal_map(rho_d[..., 0])
    np.testing.assert_array_equal(render_glsl(grey, components=("diffuse",))[..., :3][mask],
                                  (rho_d[..., :1].astype(np.float32) * np.float32([0.5, 0.75, 2.0]))[mask])


def test_glsl_normal_map_refusals(gl_available):
    """What `pf.render` refuses on normal-map geometry, the GLSL renderer refuses
    with the same one line."""
    from phongfit.gl import render_glsl

    scene, _ = _frontal_normal_map(np.full((8, 10), 0.5))
    for shading in ("gouraud", "flat", "flat_face"):
        with pytest.raises(pf.SceneError, match=r"needs vertices; a normal-map geometry renders and fits with \"phong\" only") as info:
            render_glsl(scene, shading=shading)
        assert "\n" not in str(info.value)
        with pytest.raises(pf.SceneError, match="needs vertices"):
            pf.render(scene, shading=shading)


@pytest.mark.parametrize("components", [("diffuse",), ("ambient", "diffuse", "specular")], ids=_label)
def test_parity_flat_face(scenes, components):
    """The face-normal variant: geometry_flat_face.glsl against face_normals."""
    from phongfit.gl import render_glsl

    scene, _ = scenes["icosphere_nonuniform"]
    img_jax = np.asarray(pf.render(scene, shading="flat_face", components=components, dtype=jnp.float32))
    stats = compare(img_jax, render_glsl(scene, shading="flat_face", components=components))
    assert passes(stats, "flat_face"), describe(stats)


# -- the GLSL renderer alone, against closed forms -----------------------------


def _facing_quad(**changes):
    """A 2x2 square at z = 0 facing the camera on +z, filling the middle of the image."""
    d = {
        "mesh": {"builtin": "plane", "size": 2.0, "subdivisions": 2},
        "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 96, "height": 80},
        "lights": [{"type": "directional", "direction": [0, 0, -1], "L_a": [0.25, 0.5, 0.125], "L_d": [0.6, 0.7, 0.8], "L_s": [0, 0, 0]}],
        "material": {"rho_a": [0.5, 0.75, 1.5], "rho_d": [0.9, 0.5, 0.25], "rho_s": 0.0, "shininess": 10.0},
        "background": [0.3, 0.2, 0.1],
    }
    d.update(changes)
    return pf.Scene.from_dict(d)


@pytest.mark.parametrize("shading", ["phong", "flat", "flat_face"])
def test_glsl_ambient_closed_form(gl_available, shading):
    """Ambient alone is rho_a * L_a, bit for bit (one float32 product per channel),
    on every covered pixel; uncovered pixels are the background with alpha 0."""
    from phongfit.gl import render_glsl

    scene = _facing_quad()
    img = render_glsl(scene, shading=shading, components=("ambient",))
    cov = img[..., 3] == 1
    # 27.5 px per world unit (80 / (2 * 4 tan 20 deg)): the 2x2 quad covers about 55 x 55 px
    assert 53 * 53 < cov.sum() < 57 * 57
    expected = np.float32([0.5, 0.75, 1.5]) * np.float32([0.25, 0.5, 0.125])
    assert np.array_equal(img[cov][:, :3], np.broadcast_to(expected, (int(cov.sum()), 3)))
    assert np.all(img[~cov][:, 3] == 0)
    assert np.array_equal(img[~cov][:, :3], np.broadcast_to(np.float32([0.3, 0.2, 0.1]), (int((~cov).sum()), 3)))


@pytest.mark.parametrize("shading", ["gouraud", "phong", "flat"])
def test_glsl_diffuse_closed_form(gl_available, shading):
    """Light along -z onto a square facing +z: diffuse = rho_d * L_d * 1; with a
    point light, diffuse = rho_d L_d cos(theta) / (k_c + k_q d^2) at each vertex."""
    from phongfit.gl import render_glsl

    scene = _facing_quad()
    img = render_glsl(scene, shading=shading, components=("diffuse",))
    cov = img[..., 3] == 1
    np.testing.assert_allclose(img[cov][:, :3], np.broadcast_to([0.54, 0.35, 0.2], (int(cov.sum()), 3)), rtol=1e-6)
    # A point light on the axis at height h over the corner-free centre vertex (0, 0, 0):
    # the centre pixel (Phong) sees cos = 1 and d = h.
    h, k_c, k_q = 2.0, 0.5, 0.25
    scene = _facing_quad(
        lights=[{"type": "point", "position": [0, 0, h], "L_d": [1, 1, 1], "attenuation": [k_c, 0, k_q]}],
        camera={"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 96, "height": 96},
    )
    img = render_glsl(scene, shading="phong", components=("diffuse",))
    centre = img[47:49, 47:49, :3]  # pixel centres within 0.5 px of the axis
    expected = np.array([0.9, 0.5, 0.25]) / (k_c + k_q * h * h)
    np.testing.assert_allclose(centre, np.broadcast_to(expected, centre.shape), rtol=2e-4)


@pytest.mark.parametrize("shading", ["gouraud", "phong", "flat", "flat_face"])
def test_glsl_texture_closed_form(gl_available, shading):
    """Light along -z onto a square facing +z: every pixel is rho_d(u, v) L_d, with the
    texture uploaded so that v = 0 is the file's bottom row (texel row 0 at the top of
    the image) and filtered bilinearly (GL_LINEAR) in float32."""
    from phongfit._texture import bilinear
    from phongfit.gl import render_glsl

    texels = np.array([[[1.0, 0, 0], [0, 1.0, 0]], [[0, 0, 1.0], [1.0, 1.0, 1.0]]])  # top: red green; bottom: blue white
    cam = {"projection": "orthographic", "eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0],
           "height_world": 2.0, "near": 0.5, "far": 10.0, "width": 8, "height": 8}
    for wrap in ("clamp", "repeat"):
        scene = _facing_quad(camera=cam, material={"rho_a": 0.0, "rho_d": {"texels": texels.tolist(), "wrap": wrap}, "rho_s": 0.0, "shininess": 10.0})
        img = render_glsl(scene, shading=shading, components=("diffuse",))
        assert np.all(img[..., 3] == 1)
        c = (np.arange(8) + 0.5) / 8
        uv = np.stack(np.meshgrid(c, c[::-1], indexing="xy"), -1)
        np.testing.assert_allclose(img[..., :3], bilinear(texels, uv, wrap) * np.array([0.6, 0.7, 0.8]), atol=2e-6)


def test_glsl_supersample_box_filter(gl_available):
    """Supersample k = box filter of the k-times-larger render, exactly."""
    from phongfit.gl import render_glsl

    scene = pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 2},
        camera={"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 40, "height": 24},
    )
    big = render_glsl(scene.replace(camera={"width": 120, "height": 72}))
    small = render_glsl(scene.replace(supersample=3))
    np.testing.assert_allclose(small, big.reshape(24, 3, 40, 3, 4).mean(axis=(1, 3)), rtol=1e-6, atol=1e-7)
    assert np.any((small[..., 3] > 0) & (small[..., 3] < 1))  # partly covered silhouette pixels


def test_glsl_reuses_buffers_and_moves(gl_available):
    """A second frame of the same mesh re-uploads nothing, and the camera moves it."""
    from phongfit.gl import GLRenderer

    scene = pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 2},
        camera={"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 64, "height": 64},
    )
    with GLRenderer() as r:
        a = r.render(scene)
        buffers, vao = r._buffers, r._vaos["phong"]
        moved = scene.replace(camera={"eye": [0.3, 0, 4], "target": [0.3, 0, 0]})  # same mesh object
        assert moved.mesh is scene.mesh
        b = r.render(moved)
        assert r._buffers is buffers and r._vaos["phong"] is vao
        # the sphere moves left by 0.3 world units = 0.3 * 64 / (2 * 4 tan 20 deg) = 6.6 px
        cols_a = np.nonzero(a[..., 3].max(0))[0]
        cols_b = np.nonzero(b[..., 3].max(0))[0]
        assert abs((cols_a.mean() - cols_b.mean()) - 6.6) < 1.0
        r.render(scene.replace(mesh={"builtin": "icosphere", "subdivisions": 1}))
        assert r._buffers is not buffers


def test_glsl_errors(gl_available):
    from phongfit.gl import render_glsl

    scene = _facing_quad()
    with pytest.raises(pf.SceneError, match="shading"):
        render_glsl(scene, shading="toon")
    with pytest.raises(pf.SceneError, match="components"):
        render_glsl(scene, components=("glow",))
    mapped = scene.replace(mesh={"builtin": "plane", "size": 2.0, "normal_map": {"texels": [[[0.0, 0.0, 1.0]]]}})
    with pytest.raises(pf.SceneError, match=r'^mesh.normal_map: the "flat_face" scheme has no tangent frame'):
        render_glsl(mapped, shading="flat_face")
    many = scene.replace(lights=[{"type": "directional", "direction": [0, 0, -1]}] * 9)
    with pytest.raises(ValueError, match="at most 8 lights"):
        render_glsl(many)


def test_import_does_not_load_moderngl():
    import subprocess
    import sys

    code = "import sys, phongfit, phongfit.gl; assert 'moderngl' not in sys.modules, 'moderngl imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
