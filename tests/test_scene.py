"""Scene files: every refusal of docs/conventions.md section 4 names its field,
`replace` is pure, and the values that are kept are the ones given."""

import copy
import json

import numpy as np
import pytest

import phongfit as pf
from phongfit._scene_io import DEFAULT_SCENE


def _base():
    d = copy.deepcopy(DEFAULT_SCENE)
    d["mesh"] = {"builtin": "icosphere", "subdivisions": 0}
    d["camera"].update(width=16, height=12)
    return d


def _load_text(tmp_path, text):
    path = tmp_path / "scene.json"
    path.write_text(text)
    return pf.load_scene(path)


def _load(tmp_path, d):
    return _load_text(tmp_path, json.dumps(d))


def _set(d, dotted, value):
    keys = dotted.split(".")
    node = d
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


def test_the_base_scene_loads(tmp_path):
    scene = _load(tmp_path, _base())
    assert (scene.camera.width, scene.camera.height) == (16, 12)
    assert scene.mesh.num_faces == 20  # an icosahedron


BAD = [
    # (dotted path, value, field the message starts with, words it contains)
    ("colour", [1, 0, 0], "colour", "unknown key"),
    ("camera.zoom", 2.0, "camera.zoom", "unknown key"),
    ("lights.0.colour", [1, 1, 1], "lights[0].colour", "unknown key"),
    ("material.roughness", 0.5, "material.roughness", "unknown key"),
    ("mesh.radius2", 1.0, "mesh.radius2", "unknown key"),
    ("shading", "toon", "shading", "unknown value"),
    ("lights.0.type", "spot", "lights[0].type", "unknown value"),
    ("components", ["ambient", "glow"], "components[1]", "unknown value"),
    ("provoking_vertex", "middle", "provoking_vertex", "unknown value"),
    ("mesh.builtin", "teapot", "mesh.builtin", "unknown value"),
    ("material.bsdf", {"type": "velvet"}, "material.bsdf.type", "unknown value"),
    ("material.bsdf", 5, "material.bsdf", "expected an object"),
    ("camera.eye", [0, 4], "camera.eye", "3 numbers"),
    ("lights.0.L_d", [[1, 1, 1]], "lights[0].L_d", "3 numbers"),
    ("material.rho_d", [0.5, 0.5], "material.rho_d", "3 numbers"),
    ("background", 0.0, "background", "3 numbers"),
    ("model", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "model", "4x4"),
    ("lights", {"type": "point"}, "lights", "list"),
    ("camera.fov_y", "wide", "camera.fov_y", "expected a number"),
    ("specular_gate", 1, "specular_gate", "true or false"),
    ("material.rho_a", -0.1, "material.rho_a", ">= 0"),
    ("material.rho_s", [0.5, -1, 0.5], "material.rho_s[1]", ">= 0"),
    ("lights.0.L_s", [0.5, -1, 0.5], "lights[0].L_s[1]", ">= 0"),
    ("material.shininess", 0, "material.shininess", "> 0"),
    ("material.shininess", -3.0, "material.shininess", "> 0"),
    ("camera.width", 0, "camera.width", ">= 1"),
    ("camera.height", 0, "camera.height", ">= 1"),
    ("camera.width", 12.5, "camera.width", "integer"),
    ("camera.near", 0, "camera.near", "> 0"),
    ("camera.far", 0.05, "camera.far", "camera.near"),
    ("camera.target", [0, 0, 4], "camera.target", "differ"),
    ("camera.up", [0, 0, 1], "camera.up", "parallel"),
    ("lights.0.attenuation", [0, 0, 0], "lights[0].attenuation", "positive"),
    ("supersample", 0, "supersample", ">= 1"),
    ("mesh", {"path": "nowhere.obj"}, "mesh.path", "no such file"),
    ("mesh", {"builtin": "icosphere", "path": "x.obj"}, "mesh", "exactly one"),
]


@pytest.mark.parametrize("dotted, value, field, words", BAD, ids=[f"{b[0]}={json.dumps(b[1])}" for b in BAD])
def test_bad_scene_names_the_field(tmp_path, dotted, value, field, words):
    d = _set(_base(), dotted, value)
    with pytest.raises(pf.SceneError) as info:
        _load(tmp_path, d)
    msg = str(info.value)
    assert msg.startswith(field + ":"), msg
    assert words in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    "key, literal, field",
    [
        ("rho_d", "NaN", "material.rho_d"),
        ("shininess", "Infinity", "material.shininess"),
        ("rho_s", "[0.5, NaN, 0.5]", "material.rho_s[1]"),
    ],
)
def test_nan_and_infinity_are_refused(tmp_path, key, literal, field):
    text = json.dumps(_base()).replace(f'"{key}": 1.0' if key != "shininess" else '"shininess": 10.0', f'"{key}": {literal}')
    assert literal in text
    with pytest.raises(pf.SceneError) as info:
        _load_text(tmp_path, text)
    assert str(info.value).startswith(f"{field}: must be finite")


def test_nan_in_a_light_position(tmp_path):
    text = json.dumps(_base()).replace('"position": [2, 2, 3]', '"position": [2, NaN, 3]')
    with pytest.raises(pf.SceneError, match=r"^lights\[0\]\.position\[1\]: must be finite"):
        _load_text(tmp_path, text)


def test_missing_required_keys(tmp_path):
    for key, field in (("mesh", "mesh"), ("lights", "lights"), ("camera", "camera")):
        d = _base()
        del d[key]
        with pytest.raises(pf.SceneError, match=rf"^{field}: missing"):
            _load(tmp_path, d)
    d = _base()
    del d["lights"][0]["position"]
    with pytest.raises(pf.SceneError, match=r"^lights\[0\]\.position: missing"):
        _load(tmp_path, d)


def test_directional_light_refuses_attenuation(tmp_path):
    d = _base()
    d["lights"] = [{"type": "directional", "direction": [0, 0, -1], "attenuation": [1, 0, 1]}]
    with pytest.raises(pf.SceneError, match=r"^lights\[0\]\.attenuation: unknown key"):
        _load(tmp_path, d)
    d["lights"] = [{"type": "directional", "direction": [0, 0, 0]}]
    with pytest.raises(pf.SceneError, match=r"^lights\[0\]\.direction: must not be the zero vector"):
        _load(tmp_path, d)


@pytest.mark.parametrize(
    "text, words",
    [
        ('{"mesh": ', "not valid JSON (line 1"),
        ("[1, 2, 3]", "must hold a JSON object"),
        ("", "not valid JSON"),
    ],
)
def test_unreadable_json(tmp_path, text, words):
    with pytest.raises(pf.SceneError) as info:
        _load_text(tmp_path, text)
    assert str(info.value).startswith(str(tmp_path / "scene.json") + ":")
    assert words in str(info.value)


def test_unreadable_scene_files(tmp_path):
    with pytest.raises(pf.SceneError, match="cannot read the scene file"):
        pf.load_scene(tmp_path / "missing.json")
    with pytest.raises(pf.SceneError, match="is a folder, not a scene file"):
        pf.load_scene(tmp_path)
    (tmp_path / "latin.json").write_bytes(b'{"mesh": "\xe9"}')
    with pytest.raises(pf.SceneError, match="not UTF-8"):
        pf.load_scene(tmp_path / "latin.json")


def test_bad_mesh_file_is_a_scene_error_naming_mesh_path(tmp_path):
    (tmp_path / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    d = _set(_base(), "mesh", {"path": "broken.obj"})
    with pytest.raises(pf.SceneError, match=r"^mesh\.path: broken\.obj: line 2: vertex index 2 is out of range"):
        _load(tmp_path, d)


def test_mesh_path_is_relative_to_the_scene_file(tmp_path):
    sub = tmp_path / "meshes"
    sub.mkdir()
    (sub / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    d = _set(_base(), "mesh", {"path": "meshes/tri.obj"})
    scene = _load(tmp_path, d)
    assert scene.mesh.num_vertices == 3
    np.testing.assert_allclose(scene.mesh.normals, np.tile([0, 0, 1], (3, 1)))  # area-weighted, unit


def test_replace_leaves_the_old_scene_unchanged(tmp_path):
    scene = _load(tmp_path, _base())
    before = scene.to_dict()
    eye = scene.camera.eye.copy()
    new = scene.replace(camera={"eye": [0, 1, 4]}, material={"rho_s": 0.5}, shading="flat")
    assert scene.to_dict() == before
    np.testing.assert_array_equal(scene.camera.eye, eye)
    assert scene.shading == "phong" and float(scene.material.rho_s) == 1.0
    np.testing.assert_array_equal(new.camera.eye, [0, 1, 4])
    assert float(new.material.rho_s) == 0.5 and new.shading == "flat"
    assert new.camera.width == 16 and float(new.material.rho_d) == 1.0  # partial: the rest is kept
    assert new.mesh is scene.mesh  # not reloaded
    with pytest.raises(pf.SceneError, match="^material.shininess: must be > 0"):
        scene.replace(material={"shininess": 0})
    with pytest.raises(pf.SceneError, match="^colour: unknown key"):
        scene.replace(colour=[1, 0, 0])
    assert scene.to_dict() == before


def test_rho_keeps_its_shape(tmp_path):
    d = _base()
    d["material"] = {"rho_a": 0.3, "rho_d": [0.2, 0.4, 0.6], "rho_s": 1, "shininess": 5}
    m = _load(tmp_path, d).material
    assert np.shape(m.rho_a) == () and np.shape(m.rho_d) == (3,) and np.shape(m.rho_s) == ()
    np.testing.assert_array_equal(m.rho_d, [0.2, 0.4, 0.6])
    assert m.rho_a.dtype == np.float64 and float(m.shininess) == 5.0
    m2 = pf.default_scene(material={"rho_a": [0.1, 0.2, 0.3]}).material
    assert np.shape(m2.rho_a) == (3,) and np.shape(m2.rho_d) == ()


def test_components_are_canonical_order_and_shading_values(tmp_path):
    d = _base()
    d["components"] = ["specular", "ambient"]
    assert _load(tmp_path, d).components == ("ambient", "specular")
    for shading in ("gouraud", "phong", "flat", "flat_face"):
        assert _load(tmp_path, {**d, "shading": shading}).shading == shading


def test_bsdf_is_kept(tmp_path):
    d = _set(_base(), "material.bsdf", {"type": "roughplastic", "alpha": 0.2, "diffuse_reflectance": [0.5, 0.2, 0.1]})
    scene = _load(tmp_path, d)
    assert scene.bsdf == {"type": "roughplastic", "alpha": 0.2, "diffuse_reflectance": [0.5, 0.2, 0.1]}
    assert _load(tmp_path, _base()).bsdf is None


def test_default_scene_fields():
    s = pf.default_scene()
    assert (s.camera.width, s.camera.height) == (256, 256)
    np.testing.assert_array_equal(s.camera.eye, [0, 0, 4])
    np.testing.assert_array_equal(s.camera.target, [0, 0, 0])
    np.testing.assert_array_equal(s.camera.up, [0, 1, 0])
    assert float(s.camera.fov_y) == 40.0 and float(s.camera.near) == 0.1 and float(s.camera.far) == 100.0
    np.testing.assert_array_equal(s.model, np.eye(4))
    assert len(s.lights) == 1 and isinstance(s.lights[0], pf.PointLight)
    np.testing.assert_array_equal(s.lights[0].position, [2, 2, 3])
    np.testing.assert_array_equal(s.lights[0].L_a, [0.2, 0.2, 0.3])
    np.testing.assert_array_equal(s.lights[0].L_d, [0.6, 0.6, 0.9])
    assert not s.lights[0].attenuated
    assert [float(x) for x in (s.material.rho_a, s.material.rho_d, s.material.rho_s, s.material.shininess)] == [1, 1, 1, 10]
    assert s.shading == "phong" and s.components == ("ambient", "diffuse", "specular")
    assert s.specular_gate is False and s.provoking_vertex == "last" and s.supersample == 1
    np.testing.assert_array_equal(s.background, [0, 0, 0])
    assert s.to_dict()["mesh"] == {"builtin": "blob", "subdivisions": 4, "seed": 0}
    assert pf.default_scene(camera={"width": 32}).camera.width == 32


# -- huge integers -------------------------------------------------------------------

# (builtin or None, dotted path) for every integer field of a scene file: the mesh
# builtins' integer parameters from BUILTINS, then the camera's and the options'.
def _integer_fields():
    from phongfit._meshes import BUILTINS

    fields = [(name, f"mesh.{k}") for name, (_, spec) in BUILTINS.items() for k, (typ, *_) in spec.items() if typ is int]
    for projection in ("perspective", "orthographic"):
        fields += [(projection, "camera.width"), (projection, "camera.height")]
    return fields + [(None, "supersample")]


INTEGER_FIELDS = _integer_fields()


def _with_integer(where, dotted, value):
    d = _base()
    if dotted.startswith("mesh."):
        d["mesh"] = {"builtin": where}
    if where == "orthographic":
        d["camera"].update(projection="orthographic", height_world=2.0)
        del d["camera"]["fov_y"]
    return _set(d, dotted, value)


def test_the_integer_fields_are_all_enumerated(monkeypatch):
    """Every field the reader takes through `_integer` is in INTEGER_FIELDS (a new
    integer field that the list forgets fails here)."""
    from phongfit import _scene_io

    seen = set()
    real = _scene_io._integer

    def spy(v, field, *args, **kwargs):
        seen.add(field)
        return real(v, field, *args, **kwargs)

    monkeypatch.setattr(_scene_io, "_integer", spy)
    for where, dotted in INTEGER_FIELDS:
        pf.Scene.from_dict(_with_integer(where, dotted, 3))
    assert seen == {dotted for _, dotted in INTEGER_FIELDS}


@pytest.mark.parametrize("sign", [1, -1], ids=["positive", "negative"])
@pytest.mark.parametrize("where, dotted", INTEGER_FIELDS, ids=[f"{w}:{f}" for w, f in INTEGER_FIELDS])
def test_a_401_digit_integer_is_refused_naming_the_field(tmp_path, capsys, where, dotted, sign):
    """0.2 crashed with OverflowError (the message formatted the integer as a float)."""
    from phongfit import _cli

    big = sign * 10**400
    text = json.dumps(_with_integer(where, dotted, big))
    assert str(10**400) in text  # a 401-digit literal in the file
    with pytest.raises(pf.SceneError) as info:
        _load_text(tmp_path, text)
    msg = str(info.value)
    assert msg.startswith(f"{dotted}: must be {'<=' if sign > 0 else '>='} "), msg
    assert msg.endswith("an integer of 401 digits") and "\n" not in msg and len(msg) < 100, msg

    out = tmp_path / "out.png"
    code = _cli.main(["render", str(tmp_path / "scene.json"), "--out", str(out)])
    stdout, err = capsys.readouterr()
    assert code == 2 and stdout == "" and not out.exists()
    assert err == f"phongfit: error: {msg}\n"


# -- phongfit 0.1's shims are gone -----------------------------------------------------


def test_the_0_1_camera_alias_is_gone():
    assert not hasattr(pf, "Camera") and "Camera" not in pf.__all__
    assert pf.default_scene().camera.__class__ is pf.PerspectiveCamera


def test_mesh_takes_positions_faces_normals_and_refuses_0_1s_order():
    m = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 0}).mesh
    again = pf.Mesh(m.positions, m.faces, m.normals)
    np.testing.assert_array_equal(again.faces, m.faces)
    with pytest.raises(pf.SceneError, match=r"^mesh\.faces: expected a \(F, 3\) integer array"):
        pf.Mesh(m.positions, m.normals, m.faces)  # phongfit 0.1's order, no longer sniffed
