"""Normal-map geometry (docs/conventions.md section 8): closed forms, the mesh path
on a sphere (what tessellation explains), the fitter through the same recipe, the
scene file's forms, and the refusals."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf
from phongfit._scene import SceneError

W, H = 48, 40
HW = 2.4  # height_world: the view volume is 2.4 high, 2.88 wide

LIGHTS = [
    {"type": "directional", "direction": [-0.3, -0.4, -1.0], "L_a": [0.1, 0.05, 0.0], "L_d": [0.7, 0.6, 0.5], "L_s": [0.5, 0.5, 0.6]},
    {"type": "directional", "direction": [0.6, 0.1, -0.8], "L_a": [0.0, 0.0, 0.0], "L_d": [0.2, 0.3, 0.4], "L_s": [0.3, 0.2, 0.1]},
]
MATERIAL = {"rho_a": 0.5, "rho_d": [0.8, 0.6, 0.4], "rho_s": [0.5, 0.4, 0.3], "shininess": 20.0}


def ortho(eye=(0, 0, 4), target=(0, 0, 0), up=(0, 1, 0), w=W, h=H, **kw):
    return {"projection": "orthographic", "eye": list(eye), "target": list(target), "up": list(up),
            "height_world": HW, "near": 0.5, "far": 20.0, "width": w, "height": h, **kw}


def frame(cam):
    """gluLookAt's right s, up u and view direction f."""
    eye, target, up = (np.asarray(cam[k], float) for k in ("eye", "target", "up"))
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    return s, np.cross(s, f), f


def pixel_xy(w=W, h=H, hw=HW):
    """The view-plane coordinates of each pixel centre, top row first."""
    j, i = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    return (2 * i / w - 1) * hw * w / h / 2, -(2 * j / h - 1) * hw / 2


def sphere_map(w=W, h=H):
    """The analytic normal map of a unit sphere at the origin, camera on +z."""
    x, y = pixel_xy(w, h)
    mask = x * x + y * y < 1
    n = np.stack([x, y, np.sqrt(np.maximum(1 - x * x - y * y, 0))], -1) * mask[..., None]
    return n, mask


def nm_scene(normals, mask, camera=None, **changes):
    d = {"normal_map": {"normals": np.asarray(normals).tolist(), "mask": np.asarray(mask).astype(int).tolist()},
         "camera": camera or ortho(), "lights": LIGHTS, "material": MATERIAL}
    d.update(changes)
    return pf.Scene.from_dict(d)


def closed_form(p, n, f, lights, mat, components=("ambient", "diffuse", "specular")):
    """The contract's formulas in float64 numpy, e = f everywhere (orthographic)."""
    out = np.zeros(n.shape[:-1] + (3,))
    rho = {k: np.broadcast_to(np.asarray(mat[k], float), (3,)) for k in ("rho_a", "rho_d", "rho_s")}
    for L in lights:
        if "ambient" in components:
            out += rho["rho_a"] * np.asarray(L["L_a"])
        if L["type"] == "point":
            d = p - np.asarray(L["position"], float)
            dist = np.linalg.norm(d, axis=-1, keepdims=True)
            l = d / dist
            kc, kl, kq = L.get("attenuation", [1, 0, 0])
            att = 1 / (kc + kl * dist + kq * dist**2)
        else:
            l = np.broadcast_to(np.asarray(L["direction"], float) / np.linalg.norm(L["direction"]), n.shape)
            att = 1.0
        ndotl = np.sum(n * l, -1, keepdims=True)
        r = l - 2 * ndotl * n
        x = np.maximum(-np.sum(r * f, -1, keepdims=True), 0)
        if "diffuse" in components:
            out += att * rho["rho_d"] * np.asarray(L["L_d"]) * np.maximum(-ndotl, 0)
        if "specular" in components:
            out += att * rho["rho_s"] * np.asarray(L["L_s"]) * np.where(x > 0, x ** mat["shininess"], 0)
    return out


# -- closed forms ----------------------------------------------------------------------


def test_sphere_map_is_the_closed_form():
    """Every term of every light, per pixel, with the map's normals and e = the view
    direction; alpha is the mask, the background shows elsewhere."""
    n, mask = sphere_map()
    scene = nm_scene(n, mask, background=[0.1, 0.2, 0.3])
    img = np.asarray(pf.render(scene))
    assert img.shape == (H, W, 4) and img.dtype == np.float64
    np.testing.assert_array_equal(img[..., 3], mask.astype(float))
    ref = closed_form(None, n, np.array([0, 0, -1.0]), LIGHTS, MATERIAL)
    np.testing.assert_allclose(img[mask, :3], ref[mask], rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(img[~mask, :3], np.broadcast_to([0.1, 0.2, 0.3], (int((~mask).sum()), 3)))
    # float32 on request
    img32 = np.asarray(pf.render(scene, dtype=jnp.float32))
    assert img32.dtype == np.float32
    np.testing.assert_allclose(img32[mask, :3], ref[mask], rtol=2e-5, atol=1e-6)


def test_oblique_camera_frame_and_point_light_on_the_plane():
    """A camera off the z axis: its frame (s, u, -f) takes the map's normals to world
    coordinates, and each pixel's point is where its ray meets the plane through the
    target perpendicular to f (it matters for a point light)."""
    cam = ortho(eye=(1.5, 1.0, 3.0), target=(0.2, -0.1, 0.3), up=(0.1, 1, 0))
    s, u, f = frame(cam)
    rng = np.random.default_rng(0)
    n_cam = rng.normal(size=(H, W, 3))
    n_cam[..., 2] = np.abs(n_cam[..., 2]) + 0.5
    n_cam /= np.linalg.norm(n_cam, axis=-1, keepdims=True)
    mask = rng.random((H, W)) < 0.8
    n_cam *= mask[..., None]
    light = {"type": "point", "position": [0.5, 1.5, 2.0], "L_a": [0.1, 0.1, 0.1], "L_d": [0.9, 0.8, 0.7],
             "L_s": [0.6, 0.7, 0.8], "attenuation": [0.5, 0.3, 0.2]}
    scene = nm_scene(n_cam, mask, cam, lights=[light, LIGHTS[0]])
    img = np.asarray(pf.render(scene))
    x, y = pixel_xy()
    p = np.asarray(cam["target"]) + x[..., None] * s + y[..., None] * u
    n_world = n_cam[..., :1] * s + n_cam[..., 1:2] * u - n_cam[..., 2:] * f
    ref = closed_form(p, n_world, f, [light, LIGHTS[0]], MATERIAL)
    np.testing.assert_allclose(img[mask, :3], ref[mask], rtol=1e-11, atol=1e-13)
    # the plane's point matters: moving the target along f moves it and changes the point light's terms
    moved = scene.replace(camera={"target": list(np.asarray(cam["target"]) + 0.5 * f), "eye": list(np.asarray(cam["eye"]) + 0.5 * f)})
    assert np.max(np.abs(np.asarray(pf.render(moved))[mask, :3] - img[mask, :3])) > 1e-2


# -- against the mesh path ---------------------------------------------------------------------


def test_sphere_map_against_tessellated_spheres():
    """The analytic map against icospheres of 1280, 5120 and 20480 triangles (Phong
    shading, the same camera and lights). What differs is tessellation: the mesh's
    interpolated normal is off by O(h^2) for edge length h, and each subdivision
    halves h, so the median difference falls 4x per level (measured: 4.08, 4.03).
    Fitting m(h) = C h^2 + b through the three levels leaves a residue b (what
    tessellation does not explain) under 10% of the finest level's difference
    (measured: 2%). At 20480 triangles: median 7.5e-5, 99th percentile 6.5e-4, of
    values up to ~1.1; silhouettes identical at this size."""
    n, mask = sphere_map()
    nm = np.asarray(pf.render(nm_scene(n, mask)))
    stats = []
    for sub in (3, 4, 5):
        mesh_scene = pf.Scene.from_dict({"mesh": {"builtin": "icosphere", "subdivisions": sub}, "camera": ortho(),
                                         "lights": LIGHTS, "material": MATERIAL})
        img = np.asarray(pf.render(mesh_scene))
        both = (img[..., 3] == 1) & mask
        d = np.abs(img - nm)[both][:, :3].max(-1)
        stats.append((int((img[..., 3] != nm[..., 3]).sum()), np.median(d), np.quantile(d, 0.99)))
    (c3, m3, q3), (c4, m4, q4), (c5, m5, q5) = stats
    assert 3.5 < m3 / m4 < 4.6 and 3.5 < m4 / m5 < 4.6, stats
    assert q3 / q4 > 3 and q4 / q5 > 3, stats
    residue = (m3 * m5 - m4 * m4) / (m3 + m5 - 2 * m4)
    assert abs(residue) < 0.1 * m5, (residue, stats)
    assert max(c3, c4, c5) <= 2, stats
    assert q5 < 1e-3 and m5 < 1e-4, stats


# -- the fitter through the same recipe --------------------------------------------------------


def test_fit_model_equals_render_and_recovers_the_material():
    n, mask = sphere_map()
    truth = nm_scene(n, mask, components=["diffuse", "specular"],
                     material={"rho_a": 0.0, "rho_d": [0.6, 0.5, 0.4], "rho_s": [0.3, 0.35, 0.4], "shininess": 35.0})
    target = np.asarray(pf.render(truth))
    start = truth.replace(material={"rho_d": [0.3, 0.3, 0.3], "rho_s": [0.1, 0.1, 0.1], "shininess": 8.0})
    res = pf.fit(start, target, free=("rho_d", "rho_s", "shininess"))
    assert res.converged, res.reason
    np.testing.assert_allclose(res.material["rho_d"], [0.6, 0.5, 0.4], rtol=1e-7)
    np.testing.assert_allclose(res.material["rho_s"], [0.3, 0.35, 0.4], rtol=1e-7)
    np.testing.assert_allclose(res.material["shininess"], 35.0, rtol=1e-7)
    model = res.model_images()[0]
    np.testing.assert_array_equal(np.isfinite(model[..., 0]), mask)
    np.testing.assert_allclose(model[mask], target[mask, :3], rtol=1e-9, atol=1e-12)
    assert res.pixels[0]["used"] == int(mask.sum())


def test_gradients_flow_through_the_normal_map():
    """d(image)/d(light direction, shininess) against central differences."""
    import equinox as eqx

    n, mask = sphere_map(12, 10)
    scene = nm_scene(n, mask, ortho(w=12, h=10))

    def f(d, s):
        sc = eqx.tree_at(lambda q: (q.lights[0].direction, q.material.shininess), scene, (d, s))
        return jnp.sum(pf.render(sc)[..., :3] ** 2)

    d0, s0 = jnp.asarray([-0.3, -0.4, -1.0]), jnp.asarray(20.0)
    g_d, g_s = jax.grad(f, argnums=(0, 1))(d0, s0)
    eps = 1e-6
    fd_s = (f(d0, s0 + eps) - f(d0, s0 - eps)) / (2 * eps)
    fd_d = [(f(d0.at[i].add(eps), s0) - f(d0.at[i].add(-eps), s0)) / (2 * eps) for i in range(3)]
    assert abs(float(g_s)) > 1e-3 and np.max(np.abs(g_d)) > 1e-2
    np.testing.assert_allclose(g_s, fd_s, rtol=1e-6)
    np.testing.assert_allclose(g_d, fd_d, rtol=1e-6, atol=1e-9)


# -- the scene file ------------------------------------------------------------------------------


def test_scene_file_forms_npy_png_exr_mat(tmp_path):
    """`normal_map: {"path", "mask"}` from .npy, .exr, .mat and an 8-bit .png holding
    (n + 1) / 2: the same image as the inline arrays (the PNG within its quantisation)."""
    import imagecodecs
    import scipy.io

    n, mask = sphere_map()
    np.save(tmp_path / "n.npy", n)
    pf.save_image(str(tmp_path / "n.exr"), n.astype(np.float32))
    scipy.io.savemat(tmp_path / "n.mat", {"mask": mask.astype(float), "Normal_gt": n})
    (tmp_path / "n.png").write_bytes(imagecodecs.png_encode(np.round((n + 1) / 2 * 255).astype(np.uint8)))
    (tmp_path / "mask.png").write_bytes(imagecodecs.png_encode((mask * 255).astype(np.uint8)))
    ref = np.asarray(pf.render(nm_scene(n, mask)))
    for name, tol in (("n.npy", 1e-12), ("n.exr", 1e-6), ("n.mat", 1e-12), ("n.png", 2e-2)):
        d = {"normal_map": {"path": name, "mask": "mask.png"}, "camera": ortho(), "lights": LIGHTS, "material": MATERIAL}
        (tmp_path / "scene.json").write_text(json.dumps(d))
        scene = pf.load_scene(tmp_path / "scene.json")
        assert isinstance(scene.geometry, pf.NormalMap) and scene.geometry is scene.mesh
        img = np.asarray(pf.render(scene))
        np.testing.assert_array_equal(img[..., 3], ref[..., 3])
        np.testing.assert_allclose(img, ref, atol=tol, err_msg=name)
        # the file form survives to_dict and replace (the map is not reloaded)
        back = scene.to_dict()["normal_map"]
        assert back == {"path": str(tmp_path / name), "mask": str(tmp_path / "mask.png")}
        assert "mesh" not in scene.to_dict()
        moved = scene.replace(material={"rho_s": 0.1})
        assert moved.mesh is scene.mesh
    # the mask is optional: default, where the normal is non-zero
    d = {"normal_map": {"path": "n.npy"}, "camera": ortho(), "lights": LIGHTS, "material": MATERIAL}
    np.testing.assert_array_equal(pf.Scene.from_dict(d, str(tmp_path)).mesh.mask, mask)
    # a named .mat variable
    scipy.io.savemat(tmp_path / "two.mat", {"first": -n, "Normal_gt": n})
    d = {"normal_map": {"path": "two.mat", "variable": "Normal_gt", "mask": "mask.png"}, "camera": ortho(), "lights": LIGHTS, "material": MATERIAL}
    np.testing.assert_allclose(pf.Scene.from_dict(d, str(tmp_path)).mesh.normals, n, atol=1e-15)
    # inline arrays round-trip through to_dict
    inline = nm_scene(n, mask)
    again = pf.Scene.from_dict(inline.to_dict())
    np.testing.assert_array_equal(again.mesh.normals, inline.mesh.normals)


def test_normal_map_scenes_of_one_shape_share_a_program():
    from phongfit._render import render_program

    n, mask = sphere_map()
    scene = nm_scene(n, mask)
    pf.render(scene)
    count = render_program._cache_size()
    other = nm_scene(n * [1, -1, 1], mask)
    pf.render(other.replace(lights=[LIGHTS[1], LIGHTS[0]], material={"shininess": 3.0}))
    assert render_program._cache_size() == count


@pytest.mark.parametrize(
    "change, words",
    [
        ({"shading": "gouraud"}, 'shading: "gouraud" needs vertices'),
        ({"shading": "flat"}, 'shading: "flat" needs vertices'),
        ({"shading": "flat_face"}, 'shading: "flat_face" needs vertices'),
        ({"camera": {k: v for k, v in ortho().items() if k not in ("projection", "height_world")}},
         "camera.projection: a normal-map geometry needs an orthographic camera"),
        ({"camera": ortho(w=W + 1)}, f"normal_map: a {W} x {H} normal map for a {W + 1} x {H} camera"),
        ({"supersample": 2}, "supersample: a normal map has one normal per pixel"),
        ({"model": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "model: a normal map is given in camera coordinates"),
    ],
)
def test_refusals_name_the_field(change, words):
    n, mask = sphere_map()
    d = {"normal_map": {"normals": n.tolist(), "mask": mask.astype(int).tolist()}, "camera": ortho(),
         "lights": LIGHTS, "material": MATERIAL, **change}
    with pytest.raises(SceneError) as info:
        pf.Scene.from_dict(d)
    assert str(info.value).startswith(words) and "\n" not in str(info.value), str(info.value)


def test_refusals_at_render_and_in_the_arrays():
    n, mask = sphere_map()
    scene = nm_scene(n, mask)
    for shading in ("gouraud", "flat", "flat_face"):
        with pytest.raises(SceneError, match=f'shading: "{shading}" needs vertices'):
            pf.render(scene, shading=shading)
    with pytest.raises(SceneError, match="2 pixels inside the mask have a zero normal"):
        bad = n.copy()
        bad[H // 2, W // 2 : W // 2 + 2] = 0
        pf.NormalMap(bad, mask)
    with pytest.raises(SceneError, match="normal_map.mask: expected shape"):
        pf.NormalMap(n, mask[:-1])
    with pytest.raises(SceneError, match="normal_map.normals: must be finite"):
        pf.NormalMap(np.where(mask[..., None], np.nan, n), mask)
    with pytest.raises(SceneError, match='give exactly one of "mesh" and "normal_map"'):
        pf.Scene.from_dict({**scene.to_dict(), "mesh": {"builtin": "icosphere"}})
    # The GLSL renderer draws normal maps (tests/test_gl_parity.py: parity, and the
    # same refusals); Mitsuba does not.
    import phongfit.mitsuba as pfm

    with pytest.raises(SceneError, match="normal_map: Mitsuba traces rays against triangles"):
        pfm.render_mitsuba(scene)


def test_missing_files_name_the_field(tmp_path):
    d = {"normal_map": {"path": "nope.npy"}, "camera": ortho(), "lights": LIGHTS, "material": MATERIAL}
    with pytest.raises(SceneError, match=r"^normal_map.path: .*nope.npy"):
        pf.Scene.from_dict(d, str(tmp_path))
    n, mask = sphere_map()
    np.save(tmp_path / "n.npy", n)
    d["normal_map"] = {"path": "n.npy", "mask": "nomask.png"}
    with pytest.raises(SceneError, match=r"^normal_map.mask: .*nomask.png"):
        pf.Scene.from_dict(d, str(tmp_path))
    d["normal_map"] = {"path": "n.npy", "variable": "x"}
    with pytest.raises(SceneError, match=r"^normal_map.path: .*variable="):
        pf.Scene.from_dict(d, str(tmp_path))
