"""phongfit.io.save_textured: a textured scene as PNG + EXR textures, a scene file
that uses them, and an OBJ + MTL for Blender, written whole or not at all."""

import os

import imagecodecs
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf
import phongfit.io as pio
from phongfit.io import _export
from phongfit.io._export import used_vertices
from phongfit.io._image import _srgb_decode
from phongfit.io._mesh import load_mesh_file


def _f32(a):
    return np.asarray(a, np.float32).astype(np.float64)


def _unit_normals(rng, shape):
    n = rng.normal(size=(*shape, 3))
    n[..., 2] = np.abs(n[..., 2]) + 1.0
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _scene(rng=None, **material):
    rng = rng or np.random.default_rng(0)
    textures = {
        "rho_a": pf.Texture(_f32(rng.uniform(0, 1, (4, 6, 3)))),
        "rho_d": pf.Texture(_f32(rng.uniform(0, 1, (5, 7, 3))), "clamp"),
        "rho_s": pf.Texture(_f32(rng.uniform(0, 1, (3, 4, 1)))),
        "shininess": pf.Texture(_f32(rng.uniform(1, 200, (3, 4, 1)))),
    }
    textures.update(material)
    return pf.default_scene(
        mesh={"builtin": "uv_sphere", "rings": 6, "segments": 10,
              "normal_map": pf.Texture(_unit_normals(rng, (4, 6)))},
        model=[[0.9, 0.0, 0.2, 0.1], [0.0, 1.1, 0.0, -0.05], [-0.2, 0.0, 0.9, 0.0], [0, 0, 0, 1]],
        material=textures,
    )


NAMES = ("rho_a", "rho_d", "rho_s", "shininess", "normal_map")


def _texture(scene, name):
    return scene.mesh.normal_map if name == "normal_map" else getattr(scene.material, name)


def test_files_and_exr_round_trip(tmp_path):
    """Every texture as PNG and EXR, and scene.json (EXR) reloads the same texels:
    exactly for float32 values (EXR is float32), the normal map to float32
    rounding of (n + 1) / 2; the same wraps, mesh, model, lights and camera."""
    scene = _scene()
    out = pio.save_textured(scene, tmp_path / "export")
    folder = tmp_path / "export"
    want = {"scene.json", "mesh.obj", "mesh.mtl"} | {f"{n}.{e}" for n in NAMES for e in ("png", "exr")}
    assert set(os.listdir(folder)) == want
    assert out["scene"] == str(folder / "scene.json") and set(out["textures"]) == set(NAMES)
    back = pf.load_scene(out["scene"])
    for name in NAMES:
        a, b = _texture(scene, name), _texture(back, name)
        assert a.wrap == b.wrap and a.shape == b.shape
        if name == "normal_map":
            np.testing.assert_allclose(b.texels, a.texels, rtol=0, atol=2.5e-7)
        else:
            np.testing.assert_array_equal(b.texels, a.texels)
    p, n, uv, f = used_vertices(scene.mesh)
    np.testing.assert_array_equal(back.mesh.positions, p)
    np.testing.assert_array_equal(back.mesh.uv, uv)
    np.testing.assert_allclose(back.mesh.normals, n, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(back.mesh.faces, f)
    assert back.to_dict()["model"] == scene.to_dict()["model"]
    assert back.to_dict()["lights"] == scene.to_dict()["lights"]
    assert back.to_dict()["camera"] == scene.to_dict()["camera"]
    # what the scene file says
    import json

    d = json.loads((folder / "scene.json").read_text())
    assert d["mesh"]["path"] == "mesh.obj"
    assert d["mesh"]["normal_map"] == {"texture": "normal_map.exr", "wrap": "repeat"}
    assert d["material"]["rho_d"] == {"texture": "rho_d.exr", "wrap": "clamp"}


def test_png_round_trip_within_quantisation(tmp_path):
    """textures="png": the colour textures are 16-bit sRGB (decoded exactly, so
    the error is at most half a code through the curve's slope), the normal map
    16-bit (n + 1) / 2; the shininess stays EXR (exact). The shininess PNG holds
    Blender's roughness (2s + 1)^(-1/4), 16-bit linear."""
    scene = _scene()
    out = pio.save_textured(scene, tmp_path / "png", textures="png")
    back = pf.load_scene(out["scene"])
    for name in ("rho_a", "rho_d", "rho_s"):
        a, b = _texture(scene, name), _texture(back, name)
        assert a.wrap == b.wrap
        err = np.abs(b.texels - a.texels)
        assert 0 < err.max() < 2e-5  # sRGB's slope is at most 12.92 near 0 and ~2.3 near 1: 0.5 / 65535 x 2.3
        assert err.max() > 1e-9  # it did go through the PNG
    np.testing.assert_allclose(back.mesh.normal_map.texels, scene.mesh.normal_map.texels, rtol=0, atol=1.6e-5)
    np.testing.assert_array_equal(back.material.shininess.texels, scene.material.shininess.texels)
    # the PNGs: 16 bits, channels as the textures
    for name, channels in (("rho_a", 3), ("rho_d", 3), ("rho_s", 1), ("shininess", 1), ("normal_map", 3)):
        codes = imagecodecs.png_decode((tmp_path / "png" / f"{name}.png").read_bytes())
        assert codes.dtype == np.uint16
        assert (codes.shape[2] if codes.ndim == 3 else 1) == channels
    codes = imagecodecs.png_decode((tmp_path / "png" / "shininess.png").read_bytes())
    s = pio.shininess_from_roughness(codes.astype(np.float64) / 65535)
    np.testing.assert_allclose(s, scene.material.shininess.texels[:, :, 0], rtol=2e-3)
    codes = imagecodecs.png_decode((tmp_path / "png" / "rho_d.png").read_bytes())
    np.testing.assert_allclose(_srgb_decode(codes / 65535.0), scene.material.rho_d.texels, atol=2e-5)


def test_roughness_mapping():
    s = np.array([1e-3, 0.5, 1.0, 10.0, 100.0, 1e5])
    r = pio.roughness_from_shininess(s)
    assert np.all((r > 0) & (r < 1)) and np.all(np.diff(r) < 0)
    np.testing.assert_allclose(pio.shininess_from_roughness(r), s, rtol=1e-9)
    # Beckmann alpha = sqrt(2 / (4 s + 2)) (Blinn exponent 4 s), Blender alpha = r^2
    np.testing.assert_allclose(r**2, np.sqrt(2 / (4 * s + 2)), rtol=1e-12)


def test_obj_reads_back_with_phongfit_and_trimesh(tmp_path):
    """The OBJ: phongfit's own loader gives the same positions, uv, normals and
    faces; trimesh too, and it follows mtllib / usemtl to the MTL and loads
    map_Kd's image; the MTL names every PNG."""
    trimesh = pytest.importorskip("trimesh")
    scene = _scene()
    out = pio.save_textured(scene, tmp_path)
    p, n, uv, f = used_vertices(scene.mesh)
    assert len(p) < scene.mesh.num_vertices  # the uv_sphere's two unused pole copies are left out
    q, g, m, t = load_mesh_file(out["obj"], uv=True)
    np.testing.assert_array_equal(q, p)
    np.testing.assert_array_equal(t, uv)
    np.testing.assert_array_equal(m, n)
    np.testing.assert_array_equal(g, f)
    tm = trimesh.load(out["obj"], process=False, maintain_order=True)
    np.testing.assert_allclose(tm.vertices, p, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(tm.faces, f)
    np.testing.assert_allclose(tm.visual.uv, uv, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tm.vertex_normals, n, rtol=0, atol=1e-7)
    image = tm.visual.material.image
    assert image is not None and image.size == (7, 5)  # rho_d.png: W x H
    mtl = (tmp_path / "mesh.mtl").read_text().splitlines()
    for line in ("newmtl phongfit", "map_Ka rho_a.png", "map_Kd rho_d.png", "map_Ks rho_s.png",
                 "map_Ns shininess.png", "map_Bump -bm 1 normal_map.png", "norm normal_map.png",
                 "Kd 1 1 1", "illum 2"):
        assert line in mtl, line
    obj = (tmp_path / "mesh.obj").read_text().splitlines()
    assert "mtllib mesh.mtl" in obj and "usemtl phongfit" in obj
    assert sum(line.startswith("f ") for line in obj) == len(f)


def test_untextured_scene_and_device_textures(tmp_path):
    """No textures: the scene file, OBJ and MTL (Kd etc. the values); a texture
    held as a float32 JAX array exports as its values."""
    scene = pf.default_scene(mesh={"builtin": "plane", "subdivisions": 2},
                             material={"rho_a": 0.1, "rho_d": [0.2, 0.4, 0.6], "rho_s": 0.5, "shininess": 30.0})
    out = pio.save_textured(scene, tmp_path / "plain")
    assert set(os.listdir(tmp_path / "plain")) == {"scene.json", "mesh.obj", "mesh.mtl"}
    mtl = (tmp_path / "plain" / "mesh.mtl").read_text().splitlines()
    assert "Kd 0.2 0.4 0.6" in mtl and "Ns 30" in mtl and not any(x.startswith("map_") for x in mtl)
    assert f"Pr {61 ** -0.25:.9g}" in mtl  # Blender's roughness (2 s + 1)^(-1/4)
    back = pf.load_scene(out["scene"])
    assert back.material.to_dict() == scene.material.to_dict()
    x = np.random.default_rng(1).uniform(0, 1, (3, 5, 3)).astype(np.float32)
    dev = scene.replace(material={"rho_d": pf.Texture(jnp.asarray(x))})
    back = pf.load_scene(pio.save_textured(dev, tmp_path / "dev")["scene"])
    np.testing.assert_array_equal(back.material.rho_d.texels, x.astype(np.float64))


def test_failed_export_writes_nothing(tmp_path, monkeypatch):
    """An error in the middle (the third EXR) leaves no file: a new folder is
    removed again, an existing one keeps its old files and gets no temporaries."""
    scene = _scene()
    calls = {"n": 0}
    real = _export._write_exr

    def failing(path, values):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(28, "No space left on device")
        real(path, values)

    monkeypatch.setattr(_export, "_write_exr", failing)
    with pytest.raises(pio.ExportError, match="cannot write the export .No space left on device"):
        pio.save_textured(scene, tmp_path / "new")
    assert not (tmp_path / "new").exists()
    old = tmp_path / "old"
    old.mkdir()
    (old / "scene.json").write_text("old")
    calls["n"] = 0
    with pytest.raises(pio.ExportError):
        pio.save_textured(scene, old)
    assert os.listdir(old) == ["scene.json"] and (old / "scene.json").read_text() == "old"


def test_bad_input_is_one_line(tmp_path):
    scene = _scene()
    with pytest.raises(pio.ExportError, match="expected a phongfit Scene, got Material"):
        pio.save_textured(scene.material, tmp_path / "x")
    with pytest.raises(pio.ExportError, match="textures: expected 'exr' or 'png'"):
        pio.save_textured(scene, tmp_path / "x", textures="tiff")
    with pytest.raises(pio.ExportError, match="no such folder"):
        pio.save_textured(scene, tmp_path / "missing" / "x")
    (tmp_path / "file").write_text("")
    with pytest.raises(pio.ExportError, match="not a folder"):
        pio.save_textured(scene, tmp_path / "file")
    normals = np.zeros((4, 4, 3))
    normals[..., 2] = 1
    nm = pf.default_scene(normal_map={"normals": normals.tolist()},
                          camera={"projection": "orthographic", "eye": [0, 0, 1], "target": [0, 0, 0],
                                  "up": [0, 1, 0], "height_world": 2.0, "near": 0.1, "far": 10.0,
                                  "width": 4, "height": 4})
    with pytest.raises(pio.ExportError, match="normal-map geometry"):
        pio.save_textured(nm, tmp_path / "nm")
    assert sorted(os.listdir(tmp_path)) == ["file"]
