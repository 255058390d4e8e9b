"""The scene: mesh, model matrix, camera, lights, material and options, validated.

A `Scene` is an immutable equinox Module (a pytree): its float arrays are leaves, so
`jax.grad` can flow into the camera, lights and material; its options (shading,
components, ...) are static. `load_scene` / `Scene.from_dict` validate a scene
file (docs/conventions.md section 4) and raise `SceneError` with one line that
names the field.
"""

import copy
import json
import math
import os
from typing import Any

import equinox as eqx
import numpy as np

from ._geometry import Camera, vertex_normals_np
from ._material import DirectionalLight, Material, PointLight
from ._meshes import BUILTINS, builtin_mesh

SHADINGS = ("gouraud", "phong", "flat", "flat_face")
COMPONENTS = ("ambient", "diffuse", "specular")
PROVOKING = ("last", "first")

DEFAULT_SCENE: dict[str, Any] = {
    "mesh": {"builtin": "blob", "subdivisions": 4, "seed": 0},
    "model": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "camera": {
        "eye": [0, 0, 4],
        "target": [0, 0, 0],
        "up": [0, 1, 0],
        "fov_y": 40.0,
        "near": 0.1,
        "far": 100.0,
        "width": 256,
        "height": 256,
    },
    "lights": [
        {
            "type": "point",
            "position": [2, 2, 3],
            "L_a": [0.2, 0.2, 0.3],
            "L_d": [0.6, 0.6, 0.9],
            "L_s": [0.6, 0.6, 0.9],
            "attenuation": [1, 0, 0],
        }
    ],
    "material": {"rho_a": 1.0, "rho_d": 1.0, "rho_s": 1.0, "shininess": 10.0},
    "shading": "phong",
    "components": ["ambient", "diffuse", "specular"],
    "background": [0, 0, 0],
}

_TOP_KEYS = {
    "mesh",
    "model",
    "camera",
    "lights",
    "material",
    "shading",
    "components",
    "background",
    "specular_gate",
    "provoking_vertex",
    "supersample",
}
_CAMERA_KEYS = ("eye", "target", "up", "fov_y", "near", "far", "width", "height")
_MATERIAL_KEYS = ("rho_a", "rho_d", "rho_s", "shininess")


class SceneError(ValueError):
    """A scene (file, dict or option) is invalid; the message names the field."""


class Mesh(eqx.Module):
    """Triangles as the file gives them: positions, unit vertex normals, faces."""

    positions: np.ndarray  # (V, 3) float64
    normals: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int32

    @property
    def num_vertices(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


# -- validation helpers --------------------------------------------------------


def _fail(field: str, msg: str):
    raise SceneError(f"{field}: {msg}")


def _number(v, field, *, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(field, f"expected a number, got {_show(v)}")
    v = float(v)
    if not math.isfinite(v):
        _fail(field, f"must be finite, got {v}")
    if positive and v <= 0:
        _fail(field, f"must be > 0, got {v:g}")
    if nonneg and v < 0:
        _fail(field, f"must be >= 0, got {v:g}")
    return v


def _show(v):
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        text = type(v).__name__
    return text if len(text) <= 60 else text[:57] + "..."


def _vector(v, field, n=3, *, nonneg=False, nonzero=False):
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or len(v) != n:
        _fail(field, f"expected a list of {n} numbers, got {_show(v)}")
    out = np.array([_number(x, f"{field}[{i}]", nonneg=nonneg) for i, x in enumerate(v)])
    if nonzero and not np.any(out != 0):
        _fail(field, "must not be the zero vector")
    return out


def _coefficient(v, field):
    """rho: a non-negative scalar or RGB triple; keeps its shape."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return _vector(v, field, 3, nonneg=True)
    return np.array(_number(v, field, nonneg=True))


def _integer(v, field, lo=None, hi=None):
    if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
        _fail(field, f"expected an integer, got {_show(v)}")
    v = int(v)
    if lo is not None and v < lo:
        _fail(field, f"must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        _fail(field, f"must be <= {hi}, got {v}")
    return v


def _keys(d, field, allowed, required=()):
    if not isinstance(d, dict):
        _fail(field, f"expected an object, got {_show(d)}")
    for k in d:
        if k not in allowed:
            name = f"{field}.{k}" if field else k
            _fail(name, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in d:
            _fail(f"{field}.{k}" if field else k, "missing")


def _enum(v, field, allowed):
    if v not in allowed:
        _fail(field, f"unknown value {_show(v)} (expected one of: {', '.join(allowed)})")
    return v


# -- parts ---------------------------------------------------------------------


def _load_mesh(d, base_dir) -> Mesh:
    if not isinstance(d, dict):
        _fail("mesh", 'expected an object: {"builtin": ...} or {"path": ...}')
    if ("builtin" in d) == ("path" in d):
        _fail("mesh", 'give exactly one of "builtin" and "path"')
    if "path" in d:
        _keys(d, "mesh", {"path"})
        path = d["path"]
        if not isinstance(path, str) or not path:
            _fail("mesh.path", "expected a file name")
        full = path if os.path.isabs(path) else os.path.join(base_dir or ".", path)
        from .io._mesh import MeshFileError, load_mesh_file

        try:
            positions, faces, normals = load_mesh_file(full)
        except MeshFileError as err:
            _fail("mesh.path", f"{path}: {err}")
    else:
        name = _enum(d["builtin"], "mesh.builtin", tuple(BUILTINS))
        _, spec = BUILTINS[name]
        _keys(d, "mesh", {"builtin", *spec})
        params = {}
        for k, (typ, default, lo) in spec.items():
            v = d.get(k, default)
            field = f"mesh.{k}"
            if typ is int:
                params[k] = _integer(v, field, lo=lo)
            else:
                params[k] = _number(v, field, positive=lo == 0.0)
        try:
            positions, faces, normals = builtin_mesh(name, params)
        except ValueError as err:
            _fail("mesh", str(err))
    positions = np.asarray(positions, np.float64)
    faces = np.asarray(faces, np.int32)
    if len(faces) == 0:
        _fail("mesh", "has no triangles")
    if normals is None:
        normals = vertex_normals_np(positions, faces)
    else:
        normals = np.asarray(normals, np.float64)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(norm > 0, normals / np.where(norm > 0, norm, 1), 0.0)
    return Mesh(positions, normals, faces)


def _load_light(d, i):
    field = f"lights[{i}]"
    if not isinstance(d, dict):
        _fail(field, "expected an object")
    if "type" not in d:
        _fail(f"{field}.type", 'missing ("point" or "directional")')
    kind = _enum(d["type"], f"{field}.type", ("point", "directional"))
    colours = {k: _vector(d.get(k, [0, 0, 0]), f"{field}.{k}", nonneg=True) for k in ("L_a", "L_d", "L_s")}
    if kind == "point":
        _keys(d, field, {"type", "position", "L_a", "L_d", "L_s", "attenuation"}, ("position",))
        att = _vector(d.get("attenuation", [1, 0, 0]), f"{field}.attenuation", nonneg=True)
        if att[0] <= 0 and not np.any(att[1:] > 0):
            _fail(f"{field}.attenuation", "k_c + k_l d + k_q d^2 must be positive: give k_c > 0 or k_l, k_q > 0")
        return PointLight(
            position=_vector(d["position"], f"{field}.position"),
            attenuation=att,
            attenuated=bool(np.any(att != np.array([1.0, 0.0, 0.0]))),
            **colours,
        )
    _keys(d, field, {"type", "direction", "L_a", "L_d", "L_s"}, ("direction",))
    return DirectionalLight(direction=_vector(d["direction"], f"{field}.direction", nonzero=True), **colours)


def _load_camera(d):
    _keys(d, "camera", set(_CAMERA_KEYS), _CAMERA_KEYS[:3])
    d = {**DEFAULT_SCENE["camera"], **d}
    eye = _vector(d["eye"], "camera.eye")
    target = _vector(d["target"], "camera.target")
    up = _vector(d["up"], "camera.up", nonzero=True)
    if not np.any(eye != target):
        _fail("camera.target", "must differ from camera.eye")
    f = target - eye
    if np.linalg.norm(np.cross(f, up)) <= 1e-12 * np.linalg.norm(f) * np.linalg.norm(up):
        _fail("camera.up", "must not be parallel to the viewing direction")
    fov = _number(d["fov_y"], "camera.fov_y", positive=True)
    if fov >= 180:
        _fail("camera.fov_y", f"must be < 180 degrees, got {fov:g}")
    near = _number(d["near"], "camera.near", positive=True)
    far = _number(d["far"], "camera.far", positive=True)
    if far <= near:
        _fail("camera.far", f"must be > camera.near ({near:g}), got {far:g}")
    width = _integer(d["width"], "camera.width", lo=1, hi=16384)
    height = _integer(d["height"], "camera.height", lo=1, hi=16384)
    return Camera(eye, target, up, np.array(fov), np.array(near), np.array(far), width, height)


BSDF_TYPES = ("gl_phong", "diffuse", "roughplastic", "plastic", "conductor", "roughconductor")


def _check_bsdf(d):
    """material.bsdf: an optional Mitsuba BSDF for physically based targets (the
    Mitsuba backend only; the JAX and GLSL backends use the Phong material)."""
    if isinstance(d, str):
        d = {"type": d}
    if not isinstance(d, dict):
        _fail("material.bsdf", f'expected an object {{"type": ...}} or a type name, got {_show(d)}')
    _keys(d, "material.bsdf", set(d) | {"type"}, ("type",))
    _enum(d["type"], "material.bsdf.type", BSDF_TYPES)
    for k, v in d.items():
        if k == "type" or isinstance(v, str):
            continue
        if isinstance(v, (list, tuple)):
            _vector(v, f"material.bsdf.{k}")
        else:
            _number(v, f"material.bsdf.{k}")
    return d


def _load_material(d):
    _keys(d, "material", set(_MATERIAL_KEYS) | {"bsdf"})
    if "bsdf" in d:
        _check_bsdf(d["bsdf"])
    d = {**DEFAULT_SCENE["material"], **d}
    return Material(
        rho_a=_coefficient(d["rho_a"], "material.rho_a"),
        rho_d=_coefficient(d["rho_d"], "material.rho_d"),
        rho_s=_coefficient(d["rho_s"], "material.rho_s"),
        shininess=np.array(_number(d["shininess"], "material.shininess", positive=True)),
    )


def _load_model(v):
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or len(v) != 4:
        _fail("model", "expected a 4x4 matrix (a list of 4 rows of 4 numbers)")
    m = np.stack([_vector(row, f"model[{i}]", 4) for i, row in enumerate(v)])
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        _fail("model", "its 3x3 part is singular: normals cannot be transformed")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        _fail("model[3]", "the last row must be [0, 0, 0, 1] (an affine transform)")
    return m


def _jsonify(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _jsonify(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonify(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


class Scene(eqx.Module):
    """A validated scene. Build one with `load_scene`, `Scene.from_dict` or
    `default_scene`; change one with `scene.replace(...)`."""

    mesh: Mesh
    model: np.ndarray
    camera: Camera
    lights: tuple
    material: Material
    background: np.ndarray
    shading: str = eqx.field(static=True)
    components: tuple = eqx.field(static=True)
    specular_gate: bool = eqx.field(static=True)
    provoking_vertex: str = eqx.field(static=True)
    supersample: int = eqx.field(static=True)
    source: str = eqx.field(static=True)  # the scene dict, as JSON
    base_dir: str = eqx.field(static=True)

    @classmethod
    def from_dict(cls, d: dict, base_dir: str | None = None, *, _mesh: Mesh | None = None) -> "Scene":
        """Validate a scene dict (the scene file's content). Relative mesh paths are
        taken relative to `base_dir` (default: the current directory)."""
        _keys(d, "", _TOP_KEYS, ("mesh", "camera", "lights", "material"))
        d = _jsonify(copy.deepcopy(d))
        mesh = _mesh if _mesh is not None else _load_mesh(d["mesh"], base_dir)
        model = _load_model(d.get("model", DEFAULT_SCENE["model"]))
        camera = _load_camera(d["camera"])
        if not isinstance(d["lights"], list):
            _fail("lights", "expected a list of lights")
        lights = tuple(_load_light(x, i) for i, x in enumerate(d["lights"]))
        material = _load_material(d["material"])
        shading = _enum(d.get("shading", "phong"), "shading", SHADINGS)
        comps = d.get("components", list(COMPONENTS))
        if isinstance(comps, str):
            comps = [comps]
        if not isinstance(comps, list) or not comps:
            _fail("components", "expected a non-empty list of: " + ", ".join(COMPONENTS))
        for i, c in enumerate(comps):
            _enum(c, f"components[{i}]", COMPONENTS)
        components = tuple(c for c in COMPONENTS if c in comps)
        background = _vector(d.get("background", [0, 0, 0]), "background")
        gate = d.get("specular_gate", False)
        if not isinstance(gate, bool):
            _fail("specular_gate", f"expected true or false, got {json.dumps(gate)}")
        provoking = _enum(d.get("provoking_vertex", "last"), "provoking_vertex", PROVOKING)
        supersample = _integer(d.get("supersample", 1), "supersample", lo=1, hi=16)
        return cls(
            mesh=mesh,
            model=model,
            camera=camera,
            lights=lights,
            material=material,
            background=background,
            shading=shading,
            components=components,
            specular_gate=gate,
            provoking_vertex=provoking,
            supersample=supersample,
            source=json.dumps(d, sort_keys=True),
            base_dir=os.path.abspath(base_dir or "."),
        )

    @property
    def bsdf(self) -> dict | None:
        """material.bsdf, the Mitsuba BSDF for physically based targets, or None."""
        b = self.to_dict()["material"].get("bsdf")
        return {"type": b} if isinstance(b, str) else b

    def to_dict(self) -> dict:
        """The scene dict this scene was validated from."""
        return json.loads(self.source)

    def replace(self, **changes) -> "Scene":
        """A new scene with some of the scene file's keys changed, partially for
        `camera` and `material` (dicts are merged one level deep); the mesh is not
        reloaded unless `mesh` changes."""
        d = self.to_dict()
        for k, v in changes.items():
            if k not in _TOP_KEYS:
                _fail(k, f"unknown key (allowed: {', '.join(sorted(_TOP_KEYS))})")
            v = _jsonify(v)
            if k in ("camera", "material") and isinstance(v, dict) and isinstance(d.get(k), dict):
                d[k] = {**d[k], **v}
            else:
                d[k] = v
        keep_mesh = "mesh" not in changes
        return Scene.from_dict(d, self.base_dir, _mesh=self.mesh if keep_mesh else None)


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a JSON scene file; raises `SceneError` naming the field."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as err:
        raise SceneError(f"{path}: cannot read the scene file ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not valid JSON (the file is not UTF-8 text)") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as err:
        raise SceneError(f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from None
    if not isinstance(d, dict):
        raise SceneError(f"{path}: the scene file must hold a JSON object")
    return Scene.from_dict(d, os.path.dirname(os.path.abspath(path)))


def default_scene(**changes) -> Scene:
    """The built-in default scene (the seed's blob under a bluish point light)."""
    scene = Scene.from_dict(DEFAULT_SCENE)
    return scene.replace(**changes) if changes else scene
