"""Textures in the scene model: texture coordinates on meshes (builtins, OBJ vt,
PLY u v), texture-valued material parameters and normal maps in scene files
(decoded exactly, linear, image order), their round trip through to_dict and
replace, and one clear line for every bad input."""

import copy
import json
import os
import subprocess
import sys

import equinox as eqx
import imagecodecs
import numpy as np
import pytest

import phongfit as pf
from phongfit._meshes import builtin_mesh, builtin_uv
from phongfit._scene_io import DEFAULT_SCENE
from phongfit._texture import Texture
from phongfit.io._mesh import load_mesh_file


def _colour():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def _srgb_decode(x):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(_colour().cctf_decoding(x, function="sRGB"), np.float64)


def _png(path, codes):
    path.write_bytes(imagecodecs.png_encode(np.ascontiguousarray(codes)))
    return str(path)


def _exr(path, planes: dict):
    import OpenEXR

    channels = {k: np.ascontiguousarray(v, np.float32) for k, v in planes.items()}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(str(path))
    return str(path)


def _scene_dict(mesh=None, material=None):
    d = copy.deepcopy(DEFAULT_SCENE)
    d["mesh"] = mesh or {"builtin": "plane"}
    d["camera"].update(width=16, height=12)
    d["material"].update(material or {})
    return d


def _load(tmp_path, d):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(d))
    return pf.load_scene(path)


# -- builtins ----------------------------------------------------------------------


def _uv_area(uv, faces):
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


@pytest.mark.parametrize(
    "name, params",
    [
        ("uv_sphere", {"rings": 6, "segments": 8, "radius": 1.0}),
        ("plane", {"size": 2.0, "subdivisions": 3}),
        ("torus", {"major_radius": 1.0, "minor_radius": 0.4, "major_segments": 7, "minor_segments": 5}),
    ],
)
def test_builtins_have_uvs_in_0_1_not_mirrored_and_covering_the_square(name, params):
    positions, faces, normals = builtin_mesh(name, params)
    uv = builtin_uv(name, params)
    assert uv.shape == (len(positions), 2)
    assert uv.min() == 0.0 and uv.max() == 1.0
    # counter-clockwise in 3D (outward) is counter-clockwise in uv: a texture seen
    # from outside is not mirrored; the triangles tile the unit square once (the
    # sphere's pole rows are one triangle per quad: half of each pole band)
    area = _uv_area(uv, faces)
    assert np.all(area > 0)
    covered = 1 - 1 / params["rings"] if name == "uv_sphere" else 1.0
    assert area.sum() == pytest.approx(covered, abs=1e-12)
    # scene.mesh.uv is the same
    mesh = pf.default_scene(mesh={"builtin": name, **params}).mesh
    np.testing.assert_array_equal(mesh.uv, uv)


def test_uv_sphere_layout():
    positions, _, _ = builtin_mesh("uv_sphere", {"rings": 4, "segments": 8, "radius": 1.0})
    uv = builtin_uv("uv_sphere", {"rings": 4, "segments": 8, "radius": 1.0})
    # v = 0 at the south pole (-y), 1 at the north pole (+y), up the sphere
    np.testing.assert_allclose(positions[uv[:, 1] == 1.0, 1], 1.0)
    np.testing.assert_allclose(positions[uv[:, 1] == 0.0, 1], -1.0)
    assert np.all(np.diff(positions[np.argsort(uv[:, 1], kind="stable"), 1]) >= -1e-12)
    # u = 0 and u = 1 on the seam facing +z (both copies), u = 1/4 towards +x
    eq = np.abs(positions[:, 1]) < 1e-12
    for u, direction in ((0.0, [0, 0, 1]), (1.0, [0, 0, 1]), (0.25, [1, 0, 0])):
        np.testing.assert_allclose(positions[eq & (uv[:, 0] == u)], [direction], atol=1e-12)


def test_plane_and_torus_layout_and_the_torus_seams():
    positions, _, _ = builtin_mesh("plane", {"size": 2.0, "subdivisions": 2})
    uv = builtin_uv("plane", {"size": 2.0, "subdivisions": 2})
    np.testing.assert_allclose(uv, (positions[:, :2] + 1) / 2)  # v = 0 at y = -1 (the bottom)
    params = {"major_radius": 1.0, "minor_radius": 0.25, "major_segments": 6, "minor_segments": 4}
    positions, faces, normals = builtin_mesh("torus", params)
    uv = builtin_uv("torus", params)
    assert positions.shape == (7 * 5, 3) and faces.shape == (2 * 6 * 4, 3)
    grid = positions.reshape(7, 5, 3)
    # the seams' copies are exact copies (no crack where they meet)
    np.testing.assert_array_equal(grid[-1], grid[0])
    np.testing.assert_array_equal(grid[:, -1], grid[:, 0])
    np.testing.assert_array_equal(normals.reshape(7, 5, 3)[-1], normals.reshape(7, 5, 3)[0])
    # v = 0 on the outer equator, 0.25 on top; u = 1 at +x
    np.testing.assert_allclose(positions[(uv[:, 0] == 1.0) & (uv[:, 1] == 0.0)], [[1.25, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(positions[(uv[:, 0] == 1.0) & (uv[:, 1] == 0.25)], [[1.0, 0.25, 0]], atol=1e-12)


def test_icosphere_and_blob_have_no_uvs():
    assert pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 0}).mesh.uv is None
    assert builtin_uv("blob", {"subdivisions": 0, "seed": 0, "amplitude": 0.2, "octaves": 3}) is None


# -- mesh files ----------------------------------------------------------------------

QUAD_VT = """\
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 0.5 0.5 0
vn 0 0 1
f 1/1/1 2/2/1 3/3/1
f 1/5/1 3/3/1 4/4/1
"""


def test_obj_vt_one_vertex_per_distinct_triple(tmp_path):
    path = tmp_path / "q.obj"
    path.write_text(QUAD_VT)
    positions, faces, normals, uv = load_mesh_file(str(path), uv=True)
    # position 1 is met with vt 1 and with vt 5: two vertices; the first keeps index 0
    assert positions.shape == (5, 3)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [4, 2, 3]])
    np.testing.assert_array_equal(positions[4], positions[0])
    np.testing.assert_array_equal(uv, [[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]])
    np.testing.assert_array_equal(normals, np.tile([0, 0, 1.0], (5, 1)))
    # without uv=True: the (v, vn) pairs as before
    positions, faces, normals = load_mesh_file(str(path))
    assert positions.shape == (4, 3)


def test_obj_vt_forms_without_normals_and_mixed(tmp_path):
    # v/vt only, a "vt u" line (v = 0), and a corner without vt in a file that has some
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0.25\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 2 4 3\n"
    path = tmp_path / "m.obj"
    path.write_text(text)
    positions, faces, normals, uv = load_mesh_file(str(path), uv=True)
    assert positions.shape == (6, 3)  # 2 and 3 are met with and without vt
    np.testing.assert_array_equal(uv[:3], [[0.25, 0], [1, 0], [0, 1]])
    np.testing.assert_array_equal(uv[faces[1]], np.zeros((3, 2)))  # no vt: (0, 0)
    # the copies of a position share its area-weighted normal (no crease at a seam)
    np.testing.assert_allclose(normals, np.tile([0, 0, 1.0], (6, 1)))
    # v//vn corners have no vt
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")
    assert load_mesh_file(str(path), uv=True)[3] is None


def test_obj_bad_texture_coordinates_one_line(tmp_path):
    path = tmp_path / "b.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n")
    with pytest.raises(pf.io.MeshFileError, match=r"b.obj: line 5: texture coordinate index 2 is out of range \(1 defined\)$"):
        load_mesh_file(str(path), uv=True)
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 zero\nf 1/1 2/1 3/1\n")
    with pytest.raises(pf.io.MeshFileError, match=r"b.obj: line 4: "):
        load_mesh_file(str(path), uv=True)
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 nan\nf 1/1 2/1 3/1\n")
    with pytest.raises(pf.io.MeshFileError, match=r"b.obj: a texture coordinate is not finite$"):
        load_mesh_file(str(path), uv=True)


PLY_HEAD = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n{props}element face 1\nproperty list uchar int vertex_indices\nend_header\n"


@pytest.mark.parametrize("names", [("u", "v"), ("s", "t"), ("texture_u", "texture_v")])
def test_ply_texture_coordinates_by_any_of_their_names(tmp_path, names):
    props = "".join(f"property float {n}\n" for n in names)
    text = PLY_HEAD.format(props=props) + "0 0 0 0.1 0.2\n1 0 0 0.3 0.4\n0 1 0 0.5 0.6\n3 0 1 2\n"
    path = tmp_path / "t.ply"
    path.write_text(text)
    _, _, _, uv = load_mesh_file(str(path), uv=True)
    np.testing.assert_allclose(uv, [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], rtol=1e-6)
    d = _scene_dict(mesh={"path": "t.ply"})
    scene = _load(tmp_path, d)
    np.testing.assert_allclose(scene.mesh.uv, uv)


def test_binary_ply_texture_coordinates(tmp_path):
    import plyfile

    v = np.array([(0, 0, 0, 0.0, 1.0), (1, 0, 0, 1.0, 1.0), (0, 1, 0, 0.0, 0.0), (1, 1, 0, 1.0, 0.0)],
                 dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("s", "f4"), ("t", "f4")])
    f = np.array([([0, 1, 2],), ([1, 3, 2, 0],)], dtype=[("vertex_indices", "O")])
    path = str(tmp_path / "b.ply")
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(f, "face")]).write(path)
    _, faces, _, uv = load_mesh_file(path, uv=True)  # mixed face lengths: plyfile's reader
    assert len(faces) == 3
    np.testing.assert_array_equal(uv, [[0, 1], [1, 1], [0, 0], [1, 0]])
    f = np.array([([0, 1, 2],), ([1, 3, 2],)], dtype=[("vertex_indices", "O")])
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(f, "face")]).write(path)
    np.testing.assert_array_equal(load_mesh_file(path, uv=True)[3], uv)  # trimesh's reader


def test_mesh_uv_round_trip_and_validation(tmp_path):
    m = pf.Mesh(np.eye(3), [[0, 1, 2]], uv=[[0, 0], [1, 0], [0, 1]])
    d = m.to_dict()
    assert d["uv"] == [[0, 0], [1, 0], [0, 1]]
    scene = pf.default_scene(mesh=m)
    again = pf.Scene.from_dict(scene.to_dict())
    np.testing.assert_array_equal(again.mesh.uv, m.uv)
    with pytest.raises(pf.SceneError, match=r"^mesh.uv: expected shape \(3, 2\)"):
        pf.Mesh(np.eye(3), [[0, 1, 2]], uv=[[0, 0]])
    with pytest.raises(pf.SceneError, match=r"^mesh.uv: must be finite$"):
        pf.Mesh(np.eye(3), [[0, 1, 2]], uv=[[0, 0], [1, np.inf], [0, 1]])
    # a builtin keeps its builtin form; an edit of its uv goes inline
    scene = pf.default_scene(mesh={"builtin": "plane"})
    assert scene.to_dict()["mesh"] == {"builtin": "plane"}
    edited = pf.default_scene(mesh=pf.Mesh(scene.mesh.positions, scene.mesh.faces, scene.mesh.normals, uv=scene.mesh.uv * 2))
    assert edited.to_dict()["mesh"]["uv"] == (scene.mesh.uv * 2).tolist()


# -- textures in scene files -------------------------------------------------------------


def test_rho_d_png_is_decoded_exactly_as_srgb_in_image_order(tmp_path):
    rng = np.random.default_rng(0)
    codes8 = rng.integers(0, 256, (4, 6, 3), dtype=np.uint8)
    codes8[0, 0] = [255, 0, 0]  # the top-left texel of the file is red
    _png(tmp_path / "albedo.png", codes8)
    scene = _load(tmp_path, _scene_dict(material={"rho_d": {"texture": "albedo.png"}}))
    tex = scene.material.rho_d
    assert isinstance(tex, Texture) and tex.wrap == "repeat"
    np.testing.assert_array_equal(tex.texels, _srgb_decode(codes8 / 255.0))
    np.testing.assert_array_equal(tex.texels[0, 0], [1, 0, 0])  # row 0 = the top row of the file
    # 16 bits, all kept; "linear" overrides
    codes16 = rng.integers(0, 65536, (3, 5, 3), dtype=np.uint16)
    _png(tmp_path / "a16.png", codes16)
    scene = _load(tmp_path, _scene_dict(material={"rho_a": {"texture": "a16.png"}, "rho_s": {"texture": "a16.png", "colorspace": "linear", "wrap": "clamp"}}))
    np.testing.assert_array_equal(scene.material.rho_a.texels, _srgb_decode(codes16 / 65535.0))
    np.testing.assert_array_equal(scene.material.rho_s.texels, codes16 / 65535.0)
    assert scene.material.rho_s.wrap == "clamp"
    # a grey file is a scalar texture (one channel)
    _png(tmp_path / "g.png", codes8[:, :, 0])
    assert _load(tmp_path, _scene_dict(material={"rho_s": {"texture": "g.png"}})).material.rho_s.shape == (4, 6, 1)


def test_exr_is_linear_and_shininess_takes_one_channel(tmp_path):
    rng = np.random.default_rng(1)
    rgb = rng.uniform(0, 2, (3, 4, 3)).astype(np.float32)
    _exr(tmp_path / "d.exr", {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]})
    gloss = rng.uniform(1, 200, (5, 2)).astype(np.float32)
    _exr(tmp_path / "gloss.exr", {"Y": gloss})
    m = _load(tmp_path, _scene_dict(material={"rho_d": {"texture": "d.exr"}, "shininess": {"texture": "gloss.exr"}})).material
    np.testing.assert_array_equal(m.rho_d.texels, rgb.astype(np.float64))
    np.testing.assert_array_equal(m.shininess.texels[..., 0], gloss.astype(np.float64))
    assert set(m.textures) == {"rho_d", "shininess"}


def test_normal_map_on_a_mesh_decodes_n(tmp_path):
    # (n + 1) / 2 in 16 bits; n = (0, 0, 1) is code (32768, 32768, 65535)
    codes = np.zeros((2, 3, 3), np.uint16)
    codes[...] = [32768, 32768, 65535]
    codes[0, 0] = [65535, 32768, 32768]  # +x (right) at the top-left
    _png(tmp_path / "normal.png", codes)
    scene = _load(tmp_path, _scene_dict(mesh={"builtin": "uv_sphere", "rings": 4, "segments": 6, "normal_map": {"texture": "normal.png"}}))
    n = scene.mesh.normal_map.texels
    np.testing.assert_array_equal(n, codes * (2 / 65535) - 1)
    np.testing.assert_allclose(n[1, 1], [1 / 65535, 1 / 65535, 1], atol=0)
    assert scene.to_dict()["mesh"]["normal_map"] == {"texture": str(tmp_path / "normal.png"), "wrap": "repeat"}


def test_inline_texels_and_texture_objects(tmp_path):
    texels = [[[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]]
    scene = pf.Scene.from_dict(_scene_dict(material={"rho_d": {"texels": texels, "wrap": "clamp"}}))
    assert scene.material.rho_d.to_dict() == {"texels": texels, "wrap": "clamp"}
    scene = scene.replace(material={"rho_s": Texture(np.full((2, 2), 0.5))})
    assert scene.material.rho_s.shape == (2, 2, 1)


def test_replace_writes_neither_the_mesh_nor_the_textures_out(monkeypatch):
    """`replace` merges its changes into the scene's dict without the geometry and
    with the texture objects (it passes both on): it does not turn a mesh's vertices
    or a texture's texels into lists (76 ms a call for a 2k-vertex uv sphere and a
    256² texture, 0.7 ms without), and the scene it makes is the one the whole
    dict round trip makes."""
    scene = pf.Scene.from_dict(_scene_dict(mesh={"builtin": "uv_sphere", "rings": 8, "segments": 16}))
    scene = scene.replace(material={"rho_d": Texture(np.full((4, 4, 3), 0.4)), "shininess": Texture(np.full((4, 4), 9.0))})
    via_dict = pf.Scene.from_dict({**scene.to_dict(), "material": {**scene.to_dict()["material"], "rho_s": 0.25}})
    wrote = []
    for cls in (type(scene.mesh), Texture):
        real = cls.to_dict
        monkeypatch.setattr(cls, "to_dict", lambda self, *a, real=real, **k: wrote.append(type(self).__name__) or real(self, *a, **k))
    changed = scene.replace(material={"rho_s": 0.25})
    assert wrote == []
    assert changed.mesh is scene.mesh and changed.material.rho_d is scene.material.rho_d
    monkeypatch.undo()
    assert changed.to_dict() == via_dict.to_dict()


def test_to_dict_and_replace_round_trip_a_textured_scene(tmp_path):
    _png(tmp_path / "albedo.png", np.full((2, 2, 3), 128, np.uint8))
    gloss = np.full((2, 2), 30.0, np.float32)
    _exr(tmp_path / "gloss.exr", {"Y": gloss})
    _png(tmp_path / "n.png", np.full((2, 2, 3), [128, 128, 255], np.uint8))
    d = _scene_dict(
        mesh={"builtin": "torus", "major_segments": 6, "minor_segments": 4, "normal_map": {"texture": "n.png"}},
        material={"rho_d": {"texture": "albedo.png", "wrap": "clamp"}, "shininess": {"texture": "gloss.exr"}},
    )
    scene = _load(tmp_path, d)
    out = scene.to_dict()
    assert out["material"]["rho_d"] == {"texture": str(tmp_path / "albedo.png"), "wrap": "clamp"}
    assert out["mesh"]["normal_map"]["texture"] == str(tmp_path / "n.png")
    again = pf.Scene.from_dict(json.loads(json.dumps(out)))
    assert again.to_dict() == out
    np.testing.assert_array_equal(again.material.rho_d.texels, scene.material.rho_d.texels)
    np.testing.assert_array_equal(again.mesh.normal_map.texels, scene.mesh.normal_map.texels)
    # replace passes the textures and the mesh on, reading no file again
    os.remove(tmp_path / "albedo.png")
    changed = scene.replace(material={"rho_s": 0.25}, camera={"eye": [0, 1, 4]})
    assert changed.material.rho_d is scene.material.rho_d
    assert changed.mesh.normal_map is scene.mesh.normal_map
    assert float(changed.material.rho_s) == 0.25
    # an edited texture is written inline, and comes back
    edited = eqx.tree_at(lambda s: s.material.rho_d.texels, scene, scene.material.rho_d.texels * 0.5)
    inline = edited.to_dict()["material"]["rho_d"]
    assert inline["wrap"] == "clamp" and "texels" in inline
    back = pf.Scene.from_dict(edited.to_dict())
    np.testing.assert_array_equal(back.material.rho_d.texels, scene.material.rho_d.texels * 0.5)


# -- refusals ----------------------------------------------------------------------------


def _refused(tmp_path, d, pattern):
    with pytest.raises(pf.SceneError, match=pattern) as info:
        _load(tmp_path, d)
    assert "\n" not in str(info.value)
    return str(info.value)


def test_a_texture_needs_uvs(tmp_path):
    _png(tmp_path / "a.png", np.zeros((2, 2, 3), np.uint8))
    _refused(tmp_path, _scene_dict(mesh={"builtin": "icosphere", "subdivisions": 0}, material={"rho_d": {"texture": "a.png"}}),
             r"^material.rho_d: a texture needs texture coordinates: the mesh has no uv")
    _refused(tmp_path, _scene_dict(mesh={"builtin": "blob", "subdivisions": 0, "normal_map": {"texture": "a.png"}}),
             r"^mesh.normal_map: a texture needs texture coordinates")
    path = tmp_path / "novt.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    _png(tmp_path / "g.png", np.ones((2, 2), np.uint8))
    _refused(tmp_path, _scene_dict(mesh={"path": "novt.obj"}, material={"shininess": {"texture": "g.png"}}),
             r"^material.shininess: a texture needs texture coordinates")
    with pytest.raises(pf.SceneError, match=r"^mesh.normal_map: a texture needs texture coordinates"):
        pf.Mesh(np.eye(3), [[0, 1, 2]], normal_map=Texture(np.ones((1, 1, 3))))
    scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 0})
    with pytest.raises(pf.SceneError, match=r"^material.rho_s: a texture needs texture coordinates"):
        scene.replace(material={"rho_s": Texture(np.ones((1, 1)))})
    # normal-map geometry has pixels, not texture coordinates
    d = _scene_dict(material={"rho_d": {"texels": [[[0.5]]]}})
    del d["mesh"]
    d["normal_map"] = {"normals": [[[0, 0, 1]]]}
    d["camera"] = {"projection": "orthographic", "eye": [0, 0, 1], "target": [0, 0, 0], "up": [0, 1, 0], "width": 1, "height": 1}
    with pytest.raises(pf.SceneError, match=r"^material.rho_d: a texture needs a mesh with texture coordinates, not normal-map geometry$"):
        pf.Scene.from_dict(d)


def test_bad_texture_files_are_refused_in_one_line_naming_the_field(tmp_path):
    rgb = np.zeros((2, 2, 3), np.uint8)
    _png(tmp_path / "rgb.png", rgb)
    _png(tmp_path / "grey.png", rgb[..., 0])
    _png(tmp_path / "ga.png", np.zeros((2, 2, 2), np.uint8))
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    _png(tmp_path / "wide.png", np.zeros((1, 8193), np.uint8))
    _exr(tmp_path / "nan.exr", {"R": np.array([[0, np.nan]]), "G": np.zeros((1, 2)), "B": np.zeros((1, 2))})
    _exr(tmp_path / "neg.exr", {"R": np.array([[0, -0.5]]), "G": np.zeros((1, 2)), "B": np.zeros((1, 2))})
    _exr(tmp_path / "zero.exr", {"Y": np.array([[1.0, 0.0]])})
    cases = [
        ({"rho_d": {"texture": "missing.png"}}, r"^material.rho_d.texture: .*missing.png: no such file$"),
        ({"rho_d": {"texture": "bad.png"}}, r"^material.rho_d.texture: .*bad.png: cannot read the image"),
        ({"rho_d": {"texture": "wide.png"}}, r"^material.rho_d.texture: .*wide.png: a 8193 x 1 texture, larger than the limit of 8192 x 8192 texels$"),
        ({"rho_d": {"texture": "nan.exr"}}, r"^material.rho_d.texture: .*nan.exr: a texel is not finite \(first at row 0, column 1\)$"),
        ({"rho_d": {"texture": "neg.exr"}}, r"^material.rho_d: a reflectance must be >= 0: 1 texels are negative \(first at row 0, column 1\)$"),
        ({"rho_a": {"texture": "ga.png"}}, r"^material.rho_a.texture: .*ga.png: the alpha channel is not opaque"),
        ({"shininess": {"texture": "rgb.png"}}, r"^material.shininess: a texture of the exponent s has 1 channel, this one has 3$"),
        ({"shininess": {"texture": "zero.exr"}}, r"^material.shininess: the shininess must be > 0: 1 texels are not"),
        ({"rho_d": {"texture": "nan.exr", "colorspace": "srgb"}}, r"^material.rho_d.texture: .*EXR files hold linear values"),
        ({"rho_d": {"texture": "rgb.png", "colorspace": "rec709"}}, r'^material.rho_d.colorspace: unknown value "rec709"'),
        ({"rho_d": {"texture": "rgb.png", "wrap": "mirror"}}, r'^material.rho_d.wrap: unknown value "mirror" \(expected one of: repeat, clamp\)$'),
        ({"rho_d": {"texture": "rgb.png", "filter": "nearest"}}, r"^material.rho_d.filter: unknown key"),
        ({"rho_d": {"texture": "rgb.png", "texels": []}}, r'^material.rho_d: give exactly one of "texture"'),
        ({"rho_d": {"texture": 3}}, r"^material.rho_d.texture: expected a file name, got 3$"),
        ({"rho_d": {"texture": "notes.txt"}}, r"^material.rho_d.texture: .*cannot read textures with extension '.txt'"),
        ({"rho_d": {"texels": [[[0.1, float("nan"), 0]]]}}, r"^material.rho_d.texels: 1 texels are not finite"),
        ({"rho_d": {"texels": [[[0.1, 0.2]]]}}, r"^material.rho_d: a texture of a reflectance has 1 or 3 channels, this one has 2$"),
        ({"rho_d": {"texels": [1, 2]}}, r"^material.rho_d.texels: expected \(H, W, C\) texels"),
    ]
    for material, pattern in cases:
        _refused(tmp_path, _scene_dict(material=material), pattern)
    mesh = {"builtin": "plane", "normal_map": {"texture": "grey.png"}}
    _refused(tmp_path, _scene_dict(mesh=mesh), r"^mesh.normal_map: a texture of a tangent-space normal has 3 channels, this one has 1$")
    mesh = {"builtin": "plane", "normal_map": {"texels": [[[0.0, 0.0, 0.0]]]}}
    _refused(tmp_path, _scene_dict(mesh=mesh), r"^mesh.normal_map: 1 texels of the normal map are the zero vector")


def test_the_command_line_exits_2_writing_nothing(tmp_path):
    d = _scene_dict(material={"rho_d": {"texture": "missing.png"}})
    (tmp_path / "scene.json").write_text(json.dumps(d))
    out = tmp_path / "out.png"
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(pf.__file__)))}
    proc = subprocess.run([sys.executable, "-m", "phongfit", "render", str(tmp_path / "scene.json"), "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "material.rho_d.texture: " in proc.stderr and "missing.png: no such file" in proc.stderr
    assert not out.exists()


def test_fit_refuses_a_textured_material_in_one_line(tmp_path):
    """pf.fit fits rho_s and shininess textures beside a rho_d texture only
    (docs/textures.md, "Fitting textures"): alone they are one line, no crash;
    render samples them (tests/test_textured_render.py)."""
    scene = pf.Scene.from_dict(_scene_dict(material={"rho_s": {"texels": [[[0.5, 0.5, 0.5]]]}}))
    assert np.all(np.isfinite(np.asarray(pf.render(scene))))
    target = np.zeros((scene.camera.height, scene.camera.width, 3))
    with pytest.raises(pf.FitError, match=r"^material.rho_s: a rho_s texture is fitted beside a rho_d texture: give rho_d as a texture too"):
        pf.fit(scene, target)


# -- tangent frames ------------------------------------------------------------------


def test_tangents_on_a_plane_follow_u_and_flip_with_mirrored_uvs():
    from phongfit._tangents import tangents

    mesh = pf.default_scene(mesh={"builtin": "plane", "subdivisions": 3}).mesh
    t = tangents(mesh)
    np.testing.assert_allclose(t, np.tile([1.0, 0, 0, 1], (mesh.num_vertices, 1)), atol=1e-15)
    # b = w (n x t) = +y: the direction in which v grows
    np.testing.assert_allclose(t[:, 3:] * np.cross(mesh.normals, t[:, :3]), np.tile([0, 1.0, 0], (mesh.num_vertices, 1)), atol=1e-15)
    # u mirrored: t = -x and a left-handed frame (w = -1), b still +y
    flipped = pf.Mesh(mesh.positions, mesh.faces, mesh.normals, uv=np.c_[1 - mesh.uv[:, 0], mesh.uv[:, 1]])
    t = tangents(flipped)
    np.testing.assert_allclose(t, np.tile([-1.0, 0, 0, -1], (mesh.num_vertices, 1)), atol=1e-15)
    np.testing.assert_allclose(t[:, 3:] * np.cross(mesh.normals, t[:, :3]), np.tile([0, 1.0, 0], (mesh.num_vertices, 1)), atol=1e-15)
    with pytest.raises(pf.SceneError, match=r"^mesh.uv: tangents need texture coordinates"):
        tangents(pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 0}).mesh)


def test_tangents_on_a_sphere_and_a_torus_are_the_analytic_ones():
    from phongfit._tangents import tangents

    mesh = pf.default_scene(mesh={"builtin": "uv_sphere", "rings": 24, "segments": 48}).mesh
    t = tangents(mesh)
    x, y, z = mesh.positions.T
    # off the poles and the seam (whose copies see the faces of one side only, as
    # in MikkTSpace, which does not weld vertices whose uv differ), d p / d phi is
    # (cos phi, 0, -sin phi) = (z, 0, -x) / r_xz
    inside = (np.abs(y) < 0.999) & (mesh.uv[:, 0] > 0) & (mesh.uv[:, 0] < 1)
    r = np.hypot(x, z)
    want = np.stack([z, np.zeros_like(z), -x], 1)[inside] / r[inside, None]
    np.testing.assert_allclose(t[inside, :3], want, atol=1e-12)
    assert np.all(t[:, 3] == 1.0)  # the builtin's layout is not mirrored
    np.testing.assert_allclose(np.sum(t[:, :3] * mesh.normals, axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t[:, :3], axis=1), 1, atol=1e-12)
    # on the seam: close to it still (the one-sided fan leans towards its faces)
    seam = (np.abs(y) < 0.999) & ~inside
    np.testing.assert_allclose(t[seam, :3], np.stack([z, 0 * z, -x], 1)[seam] / r[seam, None], atol=0.07)
    # the torus: u = 1 - a / (2 pi), so t = -d(centre)/da = (sin a, 0, -cos a)
    torus = pf.default_scene(mesh={"builtin": "torus", "major_segments": 32, "minor_segments": 16}).mesh
    t = tangents(torus)
    a = np.arctan2(torus.positions[:, 2], torus.positions[:, 0])
    inside = np.all((torus.uv > 0) & (torus.uv < 1), axis=1)  # off both seams
    np.testing.assert_allclose(t[inside, :3], np.stack([np.sin(a), 0 * a, -np.cos(a)], 1)[inside], atol=1e-12)
    np.testing.assert_allclose(t[~inside, :3], np.stack([np.sin(a), 0 * a, -np.cos(a)], 1)[~inside], atol=0.1)
    assert np.all(t[:, 3] == 1.0)


def test_mesh_normal_map_must_be_a_three_channel_texture():
    uv = [[0, 0], [1, 0], [0, 1]]
    with pytest.raises(pf.SceneError, match=r"^mesh.normal_map: a normal map has 3 channels \(x, y, z\), this texture has 1$"):
        pf.Mesh(np.eye(3), [[0, 1, 2]], uv=uv, normal_map=Texture(np.ones((1, 1))))
    with pytest.raises(pf.SceneError, match=r"^mesh.normal_map: expected a Texture, got ndarray$"):
        pf.Mesh(np.eye(3), [[0, 1, 2]], uv=uv, normal_map=np.ones((1, 1, 3)))
    m = pf.Mesh(np.eye(3), [[0, 1, 2]], uv=uv, normal_map=Texture(np.tile([0.0, 0, 1], (2, 2, 1))))
    assert m.to_dict()["normal_map"] == {"texels": np.tile([0.0, 0, 1], (2, 2, 1)).tolist(), "wrap": "repeat"}
    again = pf.Scene.from_dict(pf.default_scene(mesh=m).to_dict()).mesh
    np.testing.assert_array_equal(again.normal_map.texels, m.normal_map.texels)
