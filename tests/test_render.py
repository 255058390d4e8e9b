"""Closed-form colours of the Phong model under the three schemes, the image
conventions (top row first, background, alpha, dtype), and trace-time
specialisation (no recompilation for new values)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _aheads import record_aheads

import phongfit as pf
from phongfit._render import render_program

SIZE = 24


def plane_scene(**changes):
    """A 2 x 2 square in z = 0 facing +z, filling the middle of the image."""
    d = dict(
        mesh={"builtin": "plane", "size": 2.0, "subdivisions": 1},
        camera={"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40.0, "near": 0.1, "far": 100.0, "width": SIZE, "height": SIZE},
        lights=[{"type": "directional", "direction": [0, 0, -1], "L_a": [0.2, 0.3, 0.4], "L_d": [0.5, 0.6, 0.7], "L_s": [0.3, 0.2, 0.1]}],
        material={"rho_a": 0.5, "rho_d": [0.9, 0.5, 0.25], "rho_s": 0.8, "shininess": 7.0},
        background=[0.1, 0.2, 0.3],
    )
    if "camera" in changes:
        changes = {**changes, "camera": {**d["camera"], **changes["camera"]}}
    d.update(changes)
    return pf.default_scene(**d)


def pixel_points(scene):
    """World points of the plane z = 0 seen through each pixel centre (top row first)."""
    cam = scene.camera
    h, w = cam.height, cam.width
    vp = np.asarray(pf.perspective(cam.fov_y, w / h, cam.near, cam.far) @ pf.look_at(cam.eye, cam.target, cam.up))
    inv = np.linalg.inv(vp)
    j, i = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    ndc = np.stack([2 * i / w - 1, 2 * j / h - 1, np.zeros_like(i), np.ones_like(i)], -1)
    q = ndc @ inv.T
    q = q[..., :3] / q[..., 3:]
    eye = np.asarray(cam.eye)
    d = q - eye
    t = -eye[2] / d[..., 2]
    return np.flipud(eye + t[..., None] * d)


def ortho_pixel_points(scene):
    """World points of the plane z = 0 seen through each pixel centre of an
    orthographic camera (top row first): the pixel's ray starts at eye + x s + y u
    (s, u: gluLookAt's right and up; x, y spanning the view volume) and runs
    along the view direction f."""
    cam = scene.camera
    h, w = cam.height, cam.width
    eye, target, up = (np.asarray(v, float) for v in (cam.eye, cam.target, cam.up))
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    hw = float(cam.height_world)
    j, i = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    x = (2 * i / w - 1) * hw * w / h / 2
    y = (2 * j / h - 1) * hw / 2
    o = eye + x[..., None] * s + y[..., None] * u
    t = -o[..., 2] / f[2]
    return np.flipud(o + t[..., None] * f), f


def reference_colour(p, n, eye, lights, rho_a, rho_d, rho_s, s, gate=False, components=("ambient", "diffuse", "specular"),
                     view_dir=None):
    """The contract's formulas, in plain numpy float64 (`view_dir`: an
    orthographic camera's e, the same at every point)."""
    out = np.zeros(p.shape[:-1] + (3,))
    for L in lights:
        if "ambient" in components:
            out += rho_a * np.asarray(L["L_a"])
        if L["type"] == "point":
            dvec = p - np.asarray(L["position"], float)
            dist = np.linalg.norm(dvec, axis=-1, keepdims=True)
            l = dvec / dist
            kc, kl, kq = L.get("attenuation", [1, 0, 0])
            att = 1 / (kc + kl * dist + kq * dist**2)
        else:
            l = np.broadcast_to(np.asarray(L["direction"], float) / np.linalg.norm(L["direction"]), p.shape)
            att = 1.0
        ndotl = np.sum(n * l, -1, keepdims=True)
        r = l - 2 * ndotl * n
        e = (p - eye) / np.linalg.norm(p - eye, axis=-1, keepdims=True) if view_dir is None else view_dir
        if "diffuse" in components:
            out += att * rho_d * np.asarray(L["L_d"]) * np.maximum(-ndotl, 0)
        if "specular" in components:
            x = np.maximum(-np.sum(r * e, -1, keepdims=True), 0)
            spec = np.where(x > 0, x ** s, 0)
            if gate:
                spec = np.where(ndotl < 0, spec, 0)
            out += att * rho_s * np.asarray(L["L_s"]) * spec
    return out


def covered_interior(img):
    a = np.asarray(img[..., 3])
    m = a == 1
    inner = m.copy()
    inner[1:] &= m[:-1]
    inner[:-1] &= m[1:]
    inner[:, 1:] &= m[:, :-1]
    inner[:, :-1] &= m[:, 1:]
    return inner


def test_ambient_and_head_on_diffuse_are_exact():
    scene = plane_scene()
    amb = np.asarray(pf.render(scene, components=("ambient",)))
    dif = np.asarray(pf.render(scene, components=("diffuse",)))
    m = amb[..., 3] == 1
    assert m.sum() > 100 and (~m).sum() > 100
    np.testing.assert_allclose(amb[m, :3], np.broadcast_to(0.5 * np.array([0.2, 0.3, 0.4]), (m.sum(), 3)), rtol=1e-14)
    np.testing.assert_allclose(dif[m, :3], np.broadcast_to(np.array([0.9, 0.5, 0.25]) * np.array([0.5, 0.6, 0.7]), (m.sum(), 3)), rtol=1e-14)
    # Background where nothing is drawn, alpha 0 there.
    np.testing.assert_array_equal(amb[~m, :3], np.broadcast_to([0.1, 0.2, 0.3], amb[~m, :3].shape))
    assert np.all(amb[~m, 3] == 0)


@pytest.mark.parametrize("light", ["directional", "point"])
@pytest.mark.parametrize("components", [("ambient",), ("diffuse",), ("specular",), ("ambient", "diffuse", "specular")])
def test_phong_scheme_per_pixel_closed_form(light, components):
    lights = [{"type": "directional", "direction": [0.3, -0.2, -1], "L_a": [0.2, 0.3, 0.4], "L_d": [0.5, 0.6, 0.7], "L_s": [0.3, 0.2, 0.1]}]
    if light == "point":
        lights = [{"type": "point", "position": [0.5, 0.7, 1.5], "L_a": [0.2, 0.3, 0.4], "L_d": [0.5, 0.6, 0.7], "L_s": [0.9, 0.8, 0.7], "attenuation": [0.5, 0.3, 0.2]}]
    scene = plane_scene(lights=lights, camera={"eye": [0.4, -0.3, 3.0]})
    img = np.asarray(pf.render(scene, shading="phong", components=components))
    p = pixel_points(scene)
    ref = reference_colour(p, np.array([0, 0, 1.0]), np.asarray(scene.camera.eye), lights, 0.5, np.array([0.9, 0.5, 0.25]), 0.8, 7.0, components=components)
    m = img[..., 3] == 1
    assert m.sum() > 150
    np.testing.assert_allclose(img[m, :3], ref[m], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("light", ["directional", "point"])
def test_orthographic_closed_form(light):
    """glOrtho, height_world high and height_world * width / height wide around the
    view axis; e is the view direction at every pixel (section 8)."""
    lights = [{"type": "directional", "direction": [0.3, -0.2, -1], "L_a": [0.2, 0.3, 0.4], "L_d": [0.5, 0.6, 0.7], "L_s": [0.3, 0.2, 0.1]}]
    if light == "point":
        lights = [{"type": "point", "position": [0.5, 0.7, 1.5], "L_a": [0.2, 0.3, 0.4], "L_d": [0.5, 0.6, 0.7], "L_s": [0.9, 0.8, 0.7], "attenuation": [0.5, 0.3, 0.2]}]
    cam = {"projection": "orthographic", "eye": [0.4, -0.3, 3.0], "target": [0.1, 0, 0], "up": [0, 1, 0], "height_world": 2.5,
           "near": 0.1, "far": 100.0, "width": 32, "height": 20}
    scene = plane_scene(lights=lights).replace(camera=cam)
    img = np.asarray(pf.render(scene, shading="phong"))
    p, f = ortho_pixel_points(scene)
    ref = reference_colour(p, np.array([0, 0, 1.0]), None, lights, 0.5, np.array([0.9, 0.5, 0.25]), 0.8, 7.0, view_dir=f)
    inside = np.all(np.abs(p[..., :2]) < 1 - 1e-9, axis=-1)
    m = img[..., 3] == 1
    np.testing.assert_array_equal(m, inside)  # the square's silhouette: the projection
    assert m.sum() > 150 and (~m).sum() > 100
    np.testing.assert_allclose(img[m, :3], ref[m], rtol=1e-9, atol=1e-12)
    # the eye's position does not enter: only its direction
    far = scene.replace(camera={**cam, "eye": [0.1 + 4 * 0.3, -0.3 * 4, 3.0 * 4], "far": 500.0})
    np.testing.assert_allclose(np.asarray(pf.render(far)), img, rtol=1e-12, atol=1e-12)


def test_gouraud_interpolates_vertex_colours():
    """Eye on the axis: the four corners have the same colour, so Gouraud is that
    constant; Phong varies across the square (its highlight is in the middle)."""
    lights = [{"type": "point", "position": [0, 0, 2], "L_a": [0, 0, 0], "L_d": [0.5, 0.6, 0.7], "L_s": [1, 1, 1]}]
    scene = plane_scene(lights=lights)
    img = np.asarray(pf.render(scene, shading="gouraud"))
    corner = np.array([[1.0, 1.0, 0.0]])
    ref = reference_colour(corner, np.array([0, 0, 1.0]), np.array([0, 0, 4.0]), lights, 0.5, np.array([0.9, 0.5, 0.25]), 0.8, 7.0)
    m = img[..., 3] == 1
    np.testing.assert_allclose(img[m, :3], np.broadcast_to(ref[0], img[m, :3].shape), rtol=1e-12)
    phong = np.asarray(pf.render(scene, shading="phong"))
    assert np.ptp(phong[m, 0]) > 0.1


def test_gouraud_perspective_correct_closed_form():
    """Off-axis eye: Gouraud colour = sum_k b_k C(v_k) with b the world-space
    barycentrics of the pixel's ray-plane intersection."""
    lights = [{"type": "point", "position": [0.3, 0.5, 2], "L_a": [0.1, 0.1, 0.1], "L_d": [0.5, 0.6, 0.7], "L_s": [1, 1, 1]}]
    scene = plane_scene(lights=lights, camera={"eye": [1.5, 0.5, 2.5]})
    img = np.asarray(pf.render(scene, shading="gouraud"))
    verts = np.asarray(scene.mesh.positions)
    cols = reference_colour(verts, np.array([0, 0, 1.0]), np.asarray(scene.camera.eye), lights, 0.5, np.array([0.9, 0.5, 0.25]), 0.8, 7.0)
    p = pixel_points(scene)
    # Bilinear is not what we want: find each pixel's triangle and barycentrics.
    ref = np.zeros_like(p)
    for f in np.asarray(scene.mesh.faces):
        a, b, c = verts[f]
        m = np.array([b - a, c - a]).T[:2]
        uv = np.linalg.solve(m, (p[..., :2] - a[:2]).reshape(-1, 2).T).T.reshape(p.shape[:-1] + (2,))
        bary = np.concatenate([1 - uv.sum(-1, keepdims=True), uv], -1)
        inside = np.all(bary >= 0, -1)
        ref[inside] = (bary @ cols[f])[inside]
    inner = covered_interior(img)
    assert inner.sum() > 100
    # Coverage is decided on the 1/256-pixel snapped grid (as llvmpipe does): a
    # centre within 1/256 px of the diagonal may take the other triangle, whose
    # plane there differs from the exact value by ~1e-6.
    np.testing.assert_allclose(img[inner, :3], ref[inner], rtol=1e-9, atol=5e-6)
    assert np.mean(np.abs(img[inner, :3] - ref[inner]) < 1e-12) > 0.98


@pytest.mark.parametrize("provoking", ["last", "first"])
def test_flat_takes_the_provoking_vertex(provoking):
    lights = [{"type": "point", "position": [0.3, 0.5, 2], "L_a": [0.1, 0.1, 0.1], "L_d": [0.5, 0.6, 0.7], "L_s": [1, 1, 1]}]
    scene = plane_scene(lights=lights, camera={"eye": [1.5, 0.5, 2.5]}, provoking_vertex=provoking)
    img = np.asarray(pf.render(scene, shading="flat"))
    faces = np.asarray(scene.mesh.faces)
    verts = np.asarray(scene.mesh.positions)
    k = 2 if provoking == "last" else 0
    cols = reference_colour(verts[faces[:, k]], np.array([0, 0, 1.0]), np.asarray(scene.camera.eye), lights, 0.5, np.array([0.9, 0.5, 0.25]), 0.8, 7.0)
    m = img[..., 3] == 1
    got = {tuple(np.round(c, 12)) for c in img[m, :3]}
    assert got == {tuple(np.round(c, 12)) for c in cols}


def test_flat_face_uses_the_geometric_normal():
    """A mesh whose stored normals are tilted: "flat" follows them, "flat_face"
    the true face normal (here +z, so head-on diffuse = rho_d L_d)."""
    scene = plane_scene()
    tilted = np.tile([0.6, 0.0, 0.8], (scene.mesh.num_vertices, 1))
    scene = scene.replace(mesh=pf.Mesh(scene.mesh.positions, scene.mesh.faces, tilted))
    face = np.asarray(pf.render(scene, shading="flat_face", components=("diffuse",)))
    flat = np.asarray(pf.render(scene, shading="flat", components=("diffuse",)))
    m = face[..., 3] == 1
    rd_ld = np.array([0.9, 0.5, 0.25]) * np.array([0.5, 0.6, 0.7])
    np.testing.assert_allclose(face[m, :3], np.broadcast_to(rd_ld, face[m, :3].shape), rtol=1e-12)
    np.testing.assert_allclose(flat[m, :3], np.broadcast_to(0.8 * rd_ld, flat[m, :3].shape), rtol=1e-12)


def test_specular_gate():
    """Light from behind the surface, eye behind too: the seed's ungated specular
    term is lit, the gated one is zero."""
    lights = [{"type": "directional", "direction": [0.2, 0.1, 1.0], "L_a": [0, 0, 0], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}]
    ungated = plane_scene(lights=lights, camera={"eye": [0, 0, -4]})
    gated = ungated.replace(specular_gate=True)
    a = np.asarray(pf.render(ungated, components=("specular",)))
    b = np.asarray(pf.render(gated, components=("specular",)))
    m = a[..., 3] == 1
    assert a[m, :3].min() > 0.05
    assert np.all(b[m, :3] == 0)
    d = np.asarray(pf.render(ungated, components=("diffuse",)))
    assert np.all(d[m, :3] == 0)


def test_components_add_up_and_two_lights_add_up():
    lights = [
        {"type": "point", "position": [1, 1, 2], "L_a": [0.1, 0.1, 0.1], "L_d": [0.5, 0.4, 0.3], "L_s": [0.2, 0.2, 0.2], "attenuation": [1, 0.1, 0.05]},
        {"type": "directional", "direction": [-0.3, 0.2, -1], "L_a": [0.05, 0, 0], "L_d": [0.1, 0.3, 0.2], "L_s": [0.6, 0.6, 0.6]},
    ]
    scene = pf.default_scene(lights=lights, camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 32, "height": 32}, mesh={"builtin": "icosphere", "subdivisions": 2})
    for shading in ("gouraud", "phong", "flat"):
        total = np.asarray(pf.render(scene, shading=shading))
        parts = sum(np.asarray(pf.render(scene, shading=shading, components=(c,)))[..., :3] for c in ("ambient", "diffuse", "specular"))
        m = total[..., 3] == 1
        np.testing.assert_allclose(total[m, :3], parts[m], rtol=1e-12, atol=1e-15)
        one = np.asarray(pf.render(scene.replace(lights=lights[:1]), shading=shading))
        two = np.asarray(pf.render(scene.replace(lights=lights[1:]), shading=shading))
        np.testing.assert_allclose(total[m, :3], one[m, :3] + two[m, :3], rtol=1e-12, atol=1e-15)


def test_top_row_first():
    """The light is above the sphere: the top rows of the image are brighter."""
    scene = pf.default_scene(
        mesh={"builtin": "icosphere", "subdivisions": 3},
        lights=[{"type": "directional", "direction": [0, -1, 0], "L_d": [1, 1, 1]}],
        camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 32, "height": 32},
        components=["diffuse"],
    )
    img = np.asarray(pf.render(scene))
    assert img[:10, :, 0].sum() > 10 * img[-10:, :, 0].sum()


def test_dtype_follows_jax_and_argument():
    scene = plane_scene()
    assert pf.render(scene).dtype == jnp.float64  # the tests run with x64 on
    img32 = pf.render(scene, dtype=jnp.float32)
    assert img32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(img32), np.asarray(pf.render(scene)), atol=2e-6)


def test_supersample_box_filter():
    scene = plane_scene()
    one = np.asarray(pf.render(scene, components=("ambient",)))
    ss = np.asarray(pf.render(scene.replace(supersample=3), components=("ambient",)))
    a = ss[..., 3]
    assert np.any((a > 0) & (a < 1))  # silhouette pixels partly covered
    inner = covered_interior(one)
    np.testing.assert_allclose(ss[inner], one[inner], rtol=1e-12)
    # Mean coverage approaches the square's projected area in pixels.
    side = SIZE / (4 * np.tan(np.deg2rad(20.0)))  # the 2 x 2 square at distance 4, fov 40
    assert abs(a.sum() - side**2) < 0.03 * side**2


def test_new_values_do_not_recompile():
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 1}, camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 20, "height": 20})
    render_program.clear_cache()  # what other tests in this process compiled does not count
    pf.render(scene)
    n = render_program._cache_size()
    pf.render(scene.replace(camera={"eye": [0.1, 0.2, 3.5]}, material={"rho_s": 0.3, "shininess": 3.0}))
    pf.render(scene.replace(lights=[{"type": "point", "position": [-1, 2, 3], "L_d": [1, 0, 0]}]))
    assert render_program._cache_size() == n
    # A different set of components is a different program.
    pf.render(scene, components=("diffuse",))
    assert render_program._cache_size() == n + 1


def test_occlusion_nearest_surface_wins():
    """Two spheres, one in front of the other: the front one's colour shows."""
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 2}, camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 32, "height": 32})
    m = scene.mesh
    front = np.concatenate([m.positions * 0.5 + [0, 0, 1.5], m.positions])
    mesh = pf.Mesh(front, np.concatenate([m.faces, m.faces + m.num_vertices]), np.concatenate([m.normals, m.normals]))
    scene = scene.replace(mesh=mesh)
    s = pf._render.to_jax(scene)
    geom = pf.transform(s)
    frags = pf.rasterize(geom.pos_clip, s.mesh.faces, (32, 32))
    tri = np.asarray(frags.tri_id)
    centre = tri[14:18, 14:18]
    assert np.all((centre >= 0) & (centre < m.num_faces))  # the small, near sphere
    assert np.any(tri >= m.num_faces)  # the big one shows around it


def test_programs_compile_with_phongfits_xla_options_and_render_the_same_image(monkeypatch):
    """XLA's classic emitters (`CPU_COMPILER_OPTIONS`, half the compile time) and its
    defaults (`PHONGFIT_XLA_DEFAULTS=1`) compile the same image to float rounding."""
    from phongfit._cache import compile_lowered, compiler_options
    from phongfit._prepare import prepare
    from phongfit._render import image

    monkeypatch.delenv("PHONGFIT_XLA_DEFAULTS", raising=False)
    assert compiler_options() == {"xla_cpu_use_fusion_emitters": False}
    scene = pf.default_scene(camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 24, "height": 24})
    frame = prepare(scene, dtype=np.float32)
    ours = np.asarray(compile_lowered(jax.jit(lambda f: image(f)).lower(frame))(frame))
    monkeypatch.setenv("PHONGFIT_XLA_DEFAULTS", "1")
    assert compiler_options() is None
    xla = np.asarray(compile_lowered(jax.jit(lambda f: image(f)).lower(frame))(frame))
    assert ours[..., 3].mean() > 0.2
    np.testing.assert_allclose(ours, xla, rtol=0, atol=2e-6)


def test_a_frames_tuned_tier_sees_the_same_triangles_and_renders_the_image_to_rounding(monkeypatch):
    """`pf.render` in tiers (`_cache._Tiered`): the first frames run code compiled with
    phongfit's options, later ones XLA's defaults. The visible triangle of every
    pixel is the same, and the image the same to float rounding."""
    from phongfit import _cache, _raster

    monkeypatch.delenv("PHONGFIT_TIERS", raising=False)
    monkeypatch.delenv("PHONGFIT_XLA_DEFAULTS", raising=False)
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 3},
                             camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 61, "height": 47})
    mesh = scene.mesh
    pf.clear_caches()
    geom = pf.transform(pf.to_jax(scene))
    vis = lambda: np.asarray(_raster.visibility(geom.pos_clip, mesh.faces, (47, 61)))  # noqa: E731
    first, first_ids = np.asarray(pf.render(scene)), vis()
    for _ in range(_cache.TUNE_AT_CALL):
        pf.render(scene), vis()
    _cache.settle()
    pf.render(scene), vis()  # (swapped in)
    tiered = [getattr(e, "_compiled", e) for e in _raster._visibility_jit._items._items.values()]  # (stored or not)
    assert tiered and all(isinstance(t, _cache._Tiered) and t._code is t._tuned for t in tiered)
    np.testing.assert_array_equal(vis(), first_ids)
    assert np.mean(first_ids >= 0) > 0.2
    np.testing.assert_allclose(np.asarray(pf.render(scene)), first, rtol=0, atol=2e-6)


def test_a_frame_asks_ahead_again_for_textures_of_another_size(monkeypatch):
    """`FrameProgram.ahead` asks once per source and static shape, the textures'
    shapes included: the same mesh with a larger texture is another program."""
    from phongfit import _prepare
    from phongfit._render import image
    from phongfit._texture import Texture

    base = pf.default_scene(mesh={"builtin": "uv_sphere", "rings": 6, "segments": 12},
                            camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 9, "height": 7})
    frames = [_prepare.prepare(base.replace(material={"rho_d": Texture(np.full((n, n, 3), 0.5))}))
              for n in (4, 4, 8)]
    assert frames[0].source is frames[2].source  # one mesh, one source
    fp = _prepare.FrameProgram(image)
    asked = []
    monkeypatch.setattr(fp._program, "ahead", lambda *a, **k: asked.append(a))
    for f in frames:
        fp.ahead(f)
    assert len(asked) == 2  # 4 x 4 once, then 8 x 8


def test_a_first_frame_compiles_its_image_program_ahead_of_its_visibility_pass(monkeypatch):
    """A frame whose visibility pass has to run starts its image program compiling
    first (`prepare(..., ahead=render_program)`), on `ShapeDtypeStruct`s of the
    pass's result; the image is the one of a frame compiled on the call, and a
    frame whose visibility is kept starts nothing."""
    from phongfit import _prepare
    from phongfit._render import image, render_program

    events = record_aheads(monkeypatch)
    # a resolution no other test renders
    scene = pf.default_scene(camera={**pf._scene_io.DEFAULT_SCENE["camera"], "width": 31, "height": 19})
    img = np.asarray(pf.render(scene))
    assert [e[:3] for e in events] == [("ahead", "ShapeDtypeStruct", (19, 31)), ("visibility",)]
    assert events[0][3] is render_program
    frame = _prepare.prepare(scene)
    assert len(events) == 2  # the same view again: its visibility is kept, nothing ahead
    np.testing.assert_array_equal(img, np.asarray(render_program(frame)))
    np.testing.assert_allclose(img, np.asarray(jax.jit(image)(frame)), rtol=0, atol=2e-6)
    assert img[..., 3].mean() > 0.2
