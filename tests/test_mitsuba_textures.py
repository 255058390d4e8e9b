"""The Mitsuba bridge with textures: phongfit textures become gl_phong's `bitmap`
textures (rho_a through the ambient area emitter, rho_d, rho_s, shininess), the
mesh's uv go over with v flipped, and Mitsuba's bitmap textures read back.

With `pixel_centres=True` the bridge samples each pixel once at its centre, and
with delta lights a Mitsuba render has no noise: the closed forms below hold to
float32 rounding."""

import numpy as np
import pytest

import phongfit as pf
import phongfit.mitsuba as pfm
from phongfit._errors import SceneError
from phongfit._texture import bilinear

N = 8  # texels per side on the plane; the orthographic image has N x N pixels


def _plane_scene(width=N, *, material, lights=None, components=("ambient", "diffuse", "specular")):
    """The builtin plane (z = 0, [-1, 1]^2, uv = (x + 1) / 2, (y + 1) / 2) filling an
    orthographic view from +z: with width = N, pixel (row r, column c)'s centre
    falls on texel (r, c)'s centre."""
    lights = lights or [
        {"type": "directional", "direction": [0.3, -0.2, -1.0], "L_a": [0.2, 0.1, 0.3],
         "L_d": [0.7, 0.9, 0.5], "L_s": [0.6, 0.4, 0.8]}
    ]
    return pf.default_scene(
        mesh={"builtin": "plane", "size": 2.0},
        camera={"projection": "orthographic", "eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0],
                "height_world": 2.0, "near": 0.1, "far": 10.0, "width": width, "height": width},
        lights=lights,
        material=material,
        components=list(components),
    )


def _textures(rng, wrap="repeat"):
    rho_a = rng.uniform(0.1, 1.0, (N, N, 3))
    rho_d = rng.uniform(0.0, 1.5, (N, N, 3))  # > 1 too: raw bitmaps are not clamped
    rho_s = rng.uniform(0.0, 1.0, (N, N, 1))
    s = rng.uniform(1.0, 60.0, (N, N, 1))
    return {k: pf.Texture(v, wrap) for k, v in
            {"rho_a": rho_a, "rho_d": rho_d, "rho_s": rho_s, "shininess": s}.items()}


def _closed_form(scene, texels):
    """The contract's model on the plane seen orthographically: n = +z, e = -z, so
    -n.l = -l_z and -r.e = -l_z too (r = (l_x, l_y, -l_z))."""
    (light,) = scene.lights
    l = np.asarray(light.direction, np.float64)
    l = l / np.linalg.norm(l)
    cos = max(-l[2], 0.0)
    L_a, L_d, L_s = (np.asarray(x, np.float64) for x in (light.L_a, light.L_d, light.L_s))
    return (texels["rho_a"] * L_a + texels["rho_d"] * L_d * cos
            + texels["rho_s"] * L_s * cos ** texels["shininess"])


@pytest.mark.mitsuba
def test_plane_pixels_are_texels_times_shading(mitsuba_available):
    """Every pixel centre lies on a texel centre: pixel = texel x closed-form
    shading, for textured rho_a, rho_d, rho_s and shininess at once (each texel its
    own exponent), to float32 rounding; the image is not flipped or transposed."""
    tex = _textures(np.random.default_rng(0))
    scene = _plane_scene(material=tex)
    img = pfm.render_mitsuba(scene, pixel_centres=True)
    want = _closed_form(scene, {k: np.asarray(t.texels) for k, t in tex.items()})
    assert img.shape == (N, N, 4) and np.all(img[..., 3] == 1)
    np.testing.assert_allclose(img[..., :3], want, rtol=1e-5, atol=1e-6)
    # the same texels flipped top to bottom (v not flipped) are far off
    assert np.abs(img[..., :3] - want[::-1]).max() > 0.1
    # Each term on its own, and a light colour that differs between L_d and L_s
    # (folded into gl_phong's rho_d_scale / rho_s_scale, the texels untouched).
    for comps in (("ambient",), ("diffuse",), ("specular",)):
        one = pfm.render_mitsuba(scene, pixel_centres=True, components=comps)
        only = {k: (np.asarray(t.texels) if k == "shininess" or k.endswith(comps[0][0]) else 0 * np.asarray(t.texels))
                for k, t in tex.items()}
        np.testing.assert_allclose(one[..., :3], _closed_form(scene, only), rtol=1e-5, atol=1e-6)


@pytest.mark.mitsuba
@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
def test_plane_bilinear_and_wrap(mitsuba_available, wrap):
    """4 x 4 pixels per texel: pixel centres between texel centres are the
    bilinear blend (phongfit's sampler, OpenGL's GL_LINEAR), and at the edges the
    texture's wrap decides (repeat blends with the opposite edge, clamp holds)."""
    rng = np.random.default_rng(1)
    rho_d = pf.Texture(rng.uniform(0.0, 1.0, (N, N, 3)), wrap)
    scene = _plane_scene(4 * N, material={"rho_a": 0.0, "rho_d": rho_d, "rho_s": 0.0},
                         components=("diffuse",))
    img = pfm.render_mitsuba(scene, pixel_centres=True)
    w = 4 * N
    centres = (np.arange(w) + 0.5) / w
    uv = np.stack(np.meshgrid(centres, centres[::-1]), axis=-1)  # row 0 = the top: v = 1 - ...
    (light,) = scene.lights
    l = np.asarray(light.direction) / np.linalg.norm(light.direction)
    shade = np.asarray(light.L_d) * -l[2]
    want = np.asarray(bilinear(rho_d.texels, uv, wrap)) * shade
    np.testing.assert_allclose(img[..., :3], want, rtol=1e-5, atol=1e-6)
    other = np.asarray(bilinear(rho_d.texels, uv, "clamp" if wrap == "repeat" else "repeat")) * shade
    edge = np.zeros((w, w), bool)
    edge[:2] = edge[-2:] = True
    edge[:, :2] = edge[:, -2:] = True
    assert np.abs(img[..., :3] - other)[edge].max() > 0.05
    assert np.abs(img[..., :3] - other)[~edge].max() < 1e-5


@pytest.mark.mitsuba
def test_diffuse_bsdf_takes_a_texture(mitsuba_available):
    """A physically based target with a bitmap texture: Mitsuba's `diffuse` with
    reflectance texture R renders as gl_phong with rho_d = R / pi (its BRDF is
    R / pi; gl_phong's has no 1 / pi), texel for texel."""
    rng = np.random.default_rng(6)
    R = rng.uniform(0.0, 1.0, (N, N, 3))
    scene = _plane_scene(material={"rho_a": 0.0, "rho_d": pf.Texture(R / np.pi), "rho_s": 0.0},
                         components=("diffuse", "specular"))
    a = pfm.render_mitsuba(scene, pixel_centres=True, bsdf={"type": "diffuse", "reflectance": pf.Texture(R)})
    b = pfm.render_mitsuba(scene, pixel_centres=True)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    (light,) = scene.lights
    l = np.asarray(light.direction) / np.linalg.norm(light.direction)
    np.testing.assert_allclose(a[..., :3], R / np.pi * np.asarray(light.L_d) * -l[2], rtol=1e-5, atol=1e-6)


def _sphere_scene(material, components=("diffuse",)):
    return pf.default_scene(
        mesh={"builtin": "uv_sphere", "rings": 12, "segments": 24},
        model=[[0.9, 0.0, 0.3, 0.0], [0.0, 1.0, 0.0, 0.0], [-0.3, 0.0, 0.9, 0.0], [0, 0, 0, 1]],
        camera={"eye": [0.3, 0.6, 4.0], "width": 40, "height": 32},
        lights=[{"type": "directional", "direction": [0.3, -0.4, -1.0], "L_a": [0.1, 0.1, 0.1],
                 "L_d": [0.8, 0.7, 0.6], "L_s": [0.5, 0.5, 0.5]}],
        material=material,
        components=list(components),
    )


@pytest.mark.mitsuba
def test_uv_sphere_texture_follows_the_uv(mitsuba_available):
    """On a uv_sphere (perspective, a model matrix, the u seam in view): the
    textured diffuse render = bilinear(texels, uv at the hit point) x the untextured
    one with rho_d = 1, where the uv are the ones Mitsuba interpolates (its `aov`
    integrator, (u, 1 - v) back to phongfit's v); and a constant texture renders as
    the constant, every term, to float32 rounding."""
    mi = pfm.require_mitsuba()
    rng = np.random.default_rng(2)
    rho_d = pf.Texture(rng.uniform(0.2, 1.0, (6, 10, 3)))
    scene = _sphere_scene({"rho_a": 0.0, "rho_d": rho_d, "rho_s": 0.0})
    img = pfm.render_mitsuba(scene, pixel_centres=True)
    unit = pfm.render_mitsuba(scene.replace(material={"rho_d": 1.0}), pixel_centres=True)
    d = pfm.to_mitsuba_dict(scene, spp=1, pixel_centres=True)
    d["integrator"] = {"type": "aov", "aovs": "uv:uv"}
    uv_m = np.asarray(mi.render(mi.load_dict(d)), np.float64)
    hit = img[..., 3] == 1
    assert hit.sum() > 300 and np.array_equal(hit, unit[..., 3] == 1)
    uv = np.stack([uv_m[..., 0], 1.0 - uv_m[..., 1]], axis=-1)
    want = np.asarray(bilinear(rho_d.texels, uv, "repeat")) * unit[..., :3]
    np.testing.assert_allclose(img[..., :3][hit], want[hit], rtol=1e-5, atol=1e-6)
    # the mesh's own uv, barycentric on the hit triangle, are phongfit's builtin ones:
    # u grows around +y, v from the south pole (0) to the north pole (1)
    assert uv[hit][:, 1].min() > 0.0 and uv[hit][:, 1].max() < 1.0
    top, bottom = uv[:8][hit[:8]], uv[-8:][hit[-8:]]
    assert top[:, 1].mean() > 0.7 > 0.3 > bottom[:, 1].mean()

    c = [0.3, 0.5, 0.7]
    full = ("ambient", "diffuse", "specular")
    const = {"rho_a": pf.Texture(np.full((3, 5, 3), c)), "rho_d": pf.Texture(np.full((3, 5, 3), c)),
             "rho_s": pf.Texture(np.full((3, 5, 1), 0.4)), "shininess": pf.Texture(np.full((3, 5, 1), 12.0))}
    a = pfm.render_mitsuba(_sphere_scene(const, full), pixel_centres=True)
    b = pfm.render_mitsuba(_sphere_scene({"rho_a": c, "rho_d": c, "rho_s": 0.4, "shininess": 12.0}, full),
                           pixel_centres=True)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.mitsuba
def test_pixel_centres_match_phongfit_exactly(mitsuba_available):
    """Pixel-centre sampling is phongfit's: an untextured Phong render agrees with
    pf.render to float32 rounding on every pixel both cover (no noise, coverage 0/1)."""
    scene = _sphere_scene({"rho_a": 0.3, "rho_d": [0.8, 0.5, 0.3], "rho_s": 0.6, "shininess": 20.0},
                          ("ambient", "diffuse", "specular"))
    a = pfm.render_mitsuba(scene, pixel_centres=True)
    r = np.asarray(pf.render(scene))
    assert set(np.unique(a[..., 3])) <= {0.0, 1.0}
    both = (a[..., 3] == 1) & (r[..., 3] == 1)
    assert both.sum() > 300 and (a[..., 3] != r[..., 3]).sum() <= 2
    # away from the terminator (Mitsuba traces shadow rays: conventions section 7)
    # and one pixel in from the silhouette (there the smooth normal can face away
    # from the eye, and Mitsuba's area emitter, the ambient term, emits from the
    # front of the shading frame only)
    lit = np.asarray(pf.render(scene, components=("diffuse",)))[..., 0] > 0.08
    inner = both.copy()
    inner[1:] &= both[:-1]
    inner[:-1] &= both[1:]
    inner[:, 1:] &= both[:, :-1]
    inner[:, :-1] &= both[:, 1:]
    m = inner & lit
    assert m.sum() > 200
    assert np.abs(a - r)[m][:, :3].max() < 1e-5


@pytest.mark.mitsuba
@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("channels", [1, 3])
def test_bridge_texture_reads_back(mitsuba_available, wrap, channels):
    """The bridge's own dict, loaded by Mitsuba, reads back as the texture it was
    given (texels to float32, the wrap)."""
    mi = pfm.require_mitsuba()
    rng = np.random.default_rng(3)
    rho_d = pf.Texture(rng.uniform(0.0, 2.0, (5, 7, channels)), wrap)
    scene = _sphere_scene({"rho_a": 0.0, "rho_d": rho_d})
    back = pfm.texture_from_mitsuba(mi.load_dict(pfm.to_mitsuba_dict(scene, spp=1)))
    assert back.wrap == wrap and back.shape == rho_d.shape
    np.testing.assert_allclose(back.texels, rho_d.texels, rtol=1e-7, atol=0)
    # key= picks any bitmap by its traverse name
    back = pfm.texture_from_mitsuba(mi.load_dict(pfm.to_mitsuba_dict(scene, spp=1)), key="mesh.bsdf.rho_d")
    assert back.wrap == wrap


@pytest.mark.mitsuba
@pytest.mark.slow
def test_mitsuba_file_texture_reads_back(mitsuba_available, tmp_path):
    """A Mitsuba scene file whose diffuse BSDF has a bitmap from a PNG (8- and
    16-bit sRGB) reads back as phongfit reads the same PNG (Mitsuba decodes
    16-bit files to half floats, 8-bit ones at each lookup), v = 0 the bottom row."""
    import imagecodecs

    from phongfit.io._image import _srgb_encode
    from phongfit.io._texture import load_texture_file

    rng = np.random.default_rng(4)
    tex = rng.uniform(0.0, 1.0, (6, 9, 3))
    for bits, dtype, tol in ((8, np.uint8, 0.0), (16, np.uint16, 5e-4)):
        png = tmp_path / f"albedo{bits}.png"
        png.write_bytes(imagecodecs.png_encode(np.round(_srgb_encode(tex) * (2**bits - 1)).astype(dtype)))
        xml = tmp_path / f"scene{bits}.xml"
        xml.write_text(
            '<scene version="3.0.0"><shape type="sphere" id="ball"><bsdf type="diffuse">'
            f'<texture type="bitmap" name="reflectance"><string name="filename" value="{png}"/>'
            '<string name="wrap_mode" value="clamp"/></texture></bsdf></shape></scene>'
        )
        back = pfm.texture_from_mitsuba(str(xml))
        assert back.wrap == "clamp" and back.shape == (6, 9, 3)
        np.testing.assert_allclose(back.texels, load_texture_file(png, "srgb"), rtol=0, atol=max(tol, 1e-12))


@pytest.mark.mitsuba
def test_texture_from_mitsuba_refuses(mitsuba_available, tmp_path):
    mi = pfm.require_mitsuba()
    a = np.random.default_rng(5).uniform(0, 1, (4, 5, 3)).astype(np.float32)

    def bitmap(**kw):
        return {"type": "bitmap", "bitmap": mi.Bitmap(a), "raw": True, **kw}

    for kw in ({"filter_type": "nearest"}, {"wrap_mode": "mirror"}):
        s = mi.load_dict({"type": "scene", "m": {"type": "sphere", "bsdf": {"type": "diffuse", "reflectance": bitmap(**kw)}}})
        with pytest.raises(SceneError, match="no phongfit counterpart"):
            pfm.texture_from_mitsuba(s)
    plain = mi.load_dict({"type": "scene", "m": {"type": "sphere", "bsdf": {"type": "diffuse"}}})
    with pytest.raises(SceneError, match="no bitmap-textured diffuse reflectance"):
        pfm.texture_from_mitsuba(plain)
    two = mi.load_dict({"type": "scene",
                        "m": {"type": "sphere", "bsdf": {"type": "diffuse", "reflectance": bitmap()}},
                        "n": {"type": "sphere", "bsdf": {"type": "diffuse", "reflectance": bitmap()}}})
    with pytest.raises(SceneError, match="several: m.bsdf.reflectance, n.bsdf.reflectance"):
        pfm.texture_from_mitsuba(two)
    assert pfm.texture_from_mitsuba(two, key="n.bsdf.reflectance").shape == (4, 5, 3)
    with pytest.raises(SceneError, match="no bitmap texture 'x'"):
        pfm.texture_from_mitsuba(two, key="x")
    with pytest.raises(SceneError, match="no such Mitsuba scene file"):
        pfm.texture_from_mitsuba(str(tmp_path / "missing.xml"))
    (tmp_path / "bad.xml").write_text("<scene version='3.0.0'><shape type='nosuch'/></scene>")
    with pytest.raises(SceneError, match="Mitsuba cannot load it"):
        pfm.texture_from_mitsuba(str(tmp_path / "bad.xml"))


def _bumpy(h, w, amp=0.4):
    """A tangent-space normal map of tilted normals (unit, +z up)."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    gx = amp * np.cos(2 * np.pi * 4 * x) * np.sin(2 * np.pi * 3 * y)
    gy = amp * np.sin(2 * np.pi * 2 * x) * np.cos(2 * np.pi * 3 * y)
    n = np.stack([gx, gy, np.ones_like(gx)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _mapped_sphere(normal_map, bsdf=None):
    scene = _sphere_scene({"rho_a": 0.3, "rho_d": [0.8, 0.5, 0.3], "rho_s": 0.6, "shininess": 20.0},
                          ("ambient", "diffuse", "specular"))
    d = scene.to_dict()
    d["mesh"] = {"builtin": "uv_sphere", "rings": 12, "segments": 24, "normal_map": normal_map}
    if bsdf is not None:
        d["material"]["bsdf"] = bsdf
    return pf.Scene.from_dict(d)


def _inner_lit(a, r, scene):
    """The pixels both cover, one pixel in from the silhouette, lit (as
    `test_pixel_centres_match_phongfit_exactly`)."""
    both = (a[..., 3] == 1) & (r[..., 3] == 1)
    inner = both.copy()
    inner[1:] &= both[:-1]
    inner[:-1] &= both[1:]
    inner[:, 1:] &= both[:, :-1]
    inner[:, :-1] &= both[:, 1:]
    return inner & (np.asarray(pf.render(scene, components=("diffuse",)))[..., 0] > 0.08)


@pytest.mark.mitsuba
def test_a_normal_map_renders_in_mitsuba_as_phongfit_renders_it(mitsuba_available):
    """gl_phong perturbs the normal with phongfit's tangent frames (the mesh's
    `vertex_tangent` / `vertex_handedness` attributes) and the map's texels: a
    normal-mapped uv sphere (a model matrix, perspective) agrees with pf.render to
    float32 rounding where both shade alike; the map itself changes the image by
    far more."""
    scene = _mapped_sphere(pf.Texture(_bumpy(32, 64)))
    a = pfm.render_mitsuba(scene, pixel_centres=True)
    r = np.asarray(pf.render(scene))
    m = _inner_lit(a, r, scene)
    assert m.sum() > 250
    assert np.abs(a - r)[m][:, :3].max() < 1e-5
    plain = pfm.render_mitsuba(_mapped_sphere(None), pixel_centres=True)
    assert np.abs(plain - a)[m][:, :3].max() > 0.1


@pytest.mark.mitsuba
def test_a_physically_based_bsdf_takes_mitsubas_normalmap(mitsuba_available):
    """With a physically based BSDF the normal map goes through Mitsuba's own
    `normalmap` BSDF (texels (n + 1) / 2): a flat map renders as no map, a bumpy one
    changes the image."""
    bsdf = {"type": "roughplastic", "alpha": 0.2}
    flat = pf.Texture(np.tile([0.0, 0.0, 1.0], (4, 8, 1)))
    none = pfm.render_mitsuba(_mapped_sphere(None, bsdf), pixel_centres=True)
    a = pfm.render_mitsuba(_mapped_sphere(flat, bsdf), pixel_centres=True)
    b = pfm.render_mitsuba(_mapped_sphere(pf.Texture(_bumpy(32, 64)), bsdf), pixel_centres=True)
    hit = none[..., 3] == 1
    assert hit.sum() > 300
    np.testing.assert_allclose(a, none, rtol=1e-4, atol=1e-5)
    assert np.abs(b - none)[hit][:, :3].max() > 0.05


@pytest.mark.mitsuba
@pytest.mark.slow
def test_experiment_quick(mitsuba_available, tmp_path):
    """experiments/mitsuba_textures.py --quick runs and its facts hold: the
    pixel-centre render of the textured plane is the closed form to float32
    rounding, and the exported rho_d reads back exactly (float32)."""
    import importlib.util
    import json
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "experiments", "mitsuba_textures.py")
    spec = importlib.util.spec_from_file_location("mitsuba_textures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    results = module.main(["--quick", "--out", str(tmp_path)])
    assert results["accuracy"]["max_abs_error"] < 1e-4
    assert results["render"]["textured_s"] > 0 and results["render"]["untextured_s"] > 0
    assert results["export"]["rho_d_exr_exact_to_float32"] and results["export"]["files"] == 13
    assert json.loads((tmp_path / "results.json").read_text()) == results
