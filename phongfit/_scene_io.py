"""The scene and its files: `Scene` (the parts of `phongfit._scene` and the static
options), JSON <-> `Scene`, validated, with one-line errors that name the field.

`Scene` lives here, beside its reader, because `Scene.from_dict` and
`Scene.replace` validate through it: the parts (`phongfit._scene`) know nothing
of files, and nothing imports back up (no `_scene` <-> `_scene_io` circle).

`scene_from_dict` is the one place a scene's values and options are checked
against docs/conventions.md section 4 and against what the renderer can hold
(docs/scene_format.md lists the limits): a bad value raises `SceneError` whose
message starts with the field (`camera.fov_y: ...`, `lights[2].position[1]: ...`).
"""

import json
import math
import os
from typing import Any

import equinox as eqx
import numpy as np
from jaxtyping import Float

from ._files import InputFileError, check_input
from ._meshes import BUILTINS, builtin_face_count, builtin_mesh, builtin_uv
from ._scene import (
    COMPONENTS,
    MAX_SUPERSAMPLE,
    PROJECTIONS,
    PROVOKING,
    AbstractCamera,
    AbstractLight,
    DirectionalLight,
    Material,
    Mesh,
    NormalMap,
    OrthographicCamera,
    PerspectiveCamera,
    PointLight,
    SceneError,
    Texture,
    _show,
    _tolist,
    check_components,
    check_material_maps,
    check_material_textures,
    check_normal_map_scene,
    check_pixel_shading,
    check_shading,
    fail,
)
from ._typing import Leaf

#: What the renderer can hold (docs/scene_format.md).
LIMITS = {
    "max_abs": 1e15,  # any number: products of two stay finite in float32
    "max_side": 16384,  # camera.width, camera.height
    "max_samples": 1 << 24,  # (width * supersample) * (height * supersample)
    "max_faces": 1 << 24,
    "max_vertices": 1 << 24,
    "max_lights": 1024,
    "max_depth": 64,  # nesting of the scene dict
}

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
        {"type": "point", "position": [2, 2, 3], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9], "L_s": [0.6, 0.6, 0.9], "attenuation": [1, 0, 0]},
    ],
    "material": {"rho_a": 1.0, "rho_d": 1.0, "rho_s": 1.0, "shininess": 10.0},
    "shading": "phong",
    "components": ["ambient", "diffuse", "specular"],
    "background": [0, 0, 0],
}

TOP_KEYS = (
    "mesh",
    "normal_map",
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
)
_CAMERA_COMMON = ("projection", "eye", "target", "up", "near", "far", "width", "height")
_CAMERA_KEYS = {"perspective": _CAMERA_COMMON + ("fov_y",), "orthographic": _CAMERA_COMMON + ("height_world",)}
_CAMERA_DEFAULTS = {"fov_y": 40.0, "height_world": 2.0, "near": 0.1, "far": 100.0, "width": 256, "height": 256}
_MATERIAL_KEYS = ("rho_a", "rho_d", "rho_s", "shininess", "bsdf")
BSDF_TYPES = ("gl_phong", "diffuse", "roughplastic", "plastic", "conductor", "roughconductor")


# -- values -------------------------------------------------------------------------


def _number(v, field, *, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        fail(field, f"expected a number, got {_show(v)}")
    try:
        x = float(v)
    except OverflowError:
        fail(field, f"must be finite, got an integer of {len(str(int(v)))} digits")
    if not math.isfinite(x):
        fail(field, f"must be finite, got {x}")
    if abs(x) > LIMITS["max_abs"]:
        fail(field, f"must be at most {LIMITS['max_abs']:g} in magnitude (float32 arithmetic), got {x:g}")
    if positive and x <= 0:
        fail(field, f"must be > 0, got {x:g}")
    if nonneg and x < 0:
        fail(field, f"must be >= 0, got {x:g}")
    return x


def _vector(v, field, n=3, *, nonneg=False, nonzero=False):
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or len(v) != n:
        fail(field, f"expected a list of {n} numbers, got {_show(v)}")
    out = np.array([_number(x, f"{field}[{i}]", nonneg=nonneg) for i, x in enumerate(v)])
    if nonzero and not np.any(out != 0):
        fail(field, "must not be the zero vector")
    return out


def _coefficient(v, field):
    """rho: a non-negative scalar or RGB triple; keeps its shape."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return _vector(v, field, 3, nonneg=True)
    return np.array(_number(v, field, nonneg=True))


def _show_int(v: int) -> str:
    """An integer for a one-line message: as it is up to 15 digits, else its sign
    and length (a 401-digit integer converts to no float, and fills no line)."""
    if abs(v) < 10**15:
        return str(v)
    return f"{'-' if v < 0 else ''}an integer of {len(str(abs(v)))} digits"


def _integer(v, field, lo=None, hi=None):
    """Every integer field of a scene file is read here: Python ints of any size
    (JSON allows 4,300 digits) are compared as ints, never converted to float."""
    integral = isinstance(v, (int, np.integer)) or (isinstance(v, float) and math.isfinite(v) and v.is_integer())
    if isinstance(v, bool) or not integral:
        fail(field, f"expected an integer, got {_show(v)}")
    v = int(v)
    if lo is not None and v < lo:
        fail(field, f"must be >= {lo}, got {_show_int(v)}")
    if hi is not None and v > hi:
        fail(field, f"must be <= {hi}, got {_show_int(v)}")
    return v


def _keys(d, field, allowed, required=()):
    if not isinstance(d, dict):
        fail(field or "scene", f"expected an object, got {_show(d)}")
    for k in d:
        if k not in allowed:
            name = str(k) if k != "" else '""'
            fail(f"{field}.{name}" if field else name, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in d:
            fail(f"{field}.{k}" if field else k, "missing")


def _enum(v, field, allowed):
    if not isinstance(v, str) or v not in allowed:
        fail(field, f"unknown value {_show(v)} (expected one of: {', '.join(allowed)})")
    return v


def plain(x, field="scene", depth=0, seen=None):
    """`x` as plain JSON data (numpy arrays and scalars converted, phongfit objects
    through their `to_dict`), refusing cycles and nesting beyond the limit."""
    if depth > LIMITS["max_depth"]:
        fail(field, f"nested more than {LIMITS['max_depth']} levels deep")
    if isinstance(x, Texture):
        return x  # taken as it is (Scene.replace does not read its file again)
    if hasattr(x, "to_dict") and not isinstance(x, dict):
        x = x.to_dict()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, (dict, list, tuple)):
        seen = set() if seen is None else seen
        if id(x) in seen:
            fail(field, "refers to itself")
        seen = seen | {id(x)}
        if isinstance(x, dict):
            return {k: plain(v, f"{field}.{k}" if field != "scene" else str(k), depth + 1, seen) for k, v in x.items()}
        return [plain(v, f"{field}[{i}]", depth + 1, seen) for i, v in enumerate(x)]
    return x


# -- parts --------------------------------------------------------------------------


def _load_mesh(d, base_dir) -> Mesh:
    if not isinstance(d, dict):
        fail("mesh", 'expected an object: {"builtin": ...}, {"path": ...} or {"positions": ..., "faces": ...}')
    forms = [k for k in ("builtin", "path", "positions") if k in d]
    if len(forms) != 1:
        fail("mesh", 'give exactly one of "builtin", "path" and "positions"')
    normal_map = d.get("normal_map")
    d = {k: v for k, v in d.items() if k != "normal_map"}
    uv = None
    if "path" in d:
        _keys(d, "mesh", {"path", "normal_map"})
        path = d["path"]
        if not isinstance(path, str) or not path:
            fail("mesh.path", "expected a file name")
        full = path if os.path.isabs(path) else os.path.join(base_dir or ".", path)
        from .io._mesh import MeshFileError, load_mesh_file

        try:
            check_input(full, "mesh")
            positions, faces, normals, uv = load_mesh_file(full, uv=True)
        except MeshFileError as err:
            fail("mesh.path", f"{path}: {err.reason}")
        except InputFileError as err:
            fail("mesh.path", f"{path}: {str(err).removeprefix(full + ': ')}")
        origin = {"path": os.path.abspath(full)}
    elif "builtin" in d:
        name = _enum(d["builtin"], "mesh.builtin", tuple(BUILTINS))
        _, spec = BUILTINS[name]
        _keys(d, "mesh", {"builtin", "normal_map", *spec})
        params = {}
        for k, (typ, default, lo, hi) in spec.items():
            v = d.get(k, default)
            field = f"mesh.{k}"
            params[k] = _integer(v, field, lo=lo, hi=hi) if typ is int else _number(v, field, positive=lo == 0.0)
        count = builtin_face_count(name, params)
        if count > LIMITS["max_faces"]:
            fail("mesh", f"{name} with these parameters has {count} triangles, more than {LIMITS['max_faces']}")
        positions, faces, normals = builtin_mesh(name, params)
        uv = builtin_uv(name, params)
        origin = dict(d)
    else:
        _keys(d, "mesh", {"positions", "faces", "normals", "uv", "normal_map"}, ("faces",))
        positions = _array(d["positions"], "mesh.positions", float)
        faces = _array(d["faces"], "mesh.faces", int)
        normals = None if d.get("normals") is None else _array(d["normals"], "mesh.normals", float)
        uv = None if d.get("uv") is None else _array(d["uv"], "mesh.uv", float, 2)
        origin = None
    if len(positions) > LIMITS["max_vertices"]:
        fail("mesh", f"{len(positions)} vertices, more than {LIMITS['max_vertices']}")
    if len(faces) > LIMITS["max_faces"]:
        fail("mesh", f"{len(faces)} triangles, more than {LIMITS['max_faces']}")
    if normal_map is not None:
        if uv is None:
            fail("mesh.normal_map", "a texture needs texture coordinates: the mesh has no uv (OBJ vt, PLY u v, or a builtin uv_sphere, plane, torus)")
        normal_map = load_texture(normal_map, "mesh.normal_map", base_dir, "normal")
    return Mesh(positions, faces, normals, uv=uv, normal_map=normal_map, origin=origin)


def _load_normal_map(d, base_dir) -> NormalMap:
    """`normal_map`: {"path": FILE, "mask": FILE, "variable": NAME} (files relative
    to the scene file; mask optional: default, where the normal is non-zero;
    variable: for .mat files) or {"normals": [...], "mask": [...]} inline."""
    if not isinstance(d, dict):
        fail("normal_map", 'expected an object: {"path": ..., "mask": ...} or {"normals": ..., "mask": ...}')
    if ("path" in d) == ("normals" in d):
        fail("normal_map", 'give exactly one of "path" and "normals"')
    if "normals" in d:
        _keys(d, "normal_map", {"normals", "mask"})
        try:
            normals = np.asarray(d["normals"], np.float64)
            mask = None if d.get("mask") is None else np.asarray(d["mask"], np.float64)
        except (ValueError, TypeError, OverflowError):
            fail("normal_map", "normals and mask must be nested lists of numbers")
        return NormalMap(normals, mask)
    _keys(d, "normal_map", {"path", "mask", "variable"})
    from ._optional import MissingExtra
    from .io._image import ImageError, load_mask, load_normal_map

    def full(key):
        v = d[key]
        if not isinstance(v, str) or not v:
            fail(f"normal_map.{key}", "expected a file name")
        return v if os.path.isabs(v) else os.path.join(base_dir or ".", v)

    variable = d.get("variable")
    if variable is not None and not isinstance(variable, str):
        fail("normal_map.variable", f"expected a variable name, got {_show(variable)}")
    origin = {"path": os.path.abspath(full("path"))}
    try:
        normals = load_normal_map(full("path"), variable=variable)
    except ImageError as err:
        fail("normal_map.path", str(err))
    except MissingExtra as err:
        fail("normal_map.path", str(err))
    if variable is not None:
        origin["variable"] = variable
    mask = None
    if d.get("mask") is not None:
        origin["mask"] = os.path.abspath(full("mask"))
        try:
            mask = load_mask(full("mask"))
        except ImageError as err:
            fail("normal_map.mask", str(err))
        if mask.shape != normals.shape[:2]:
            fail("normal_map.mask", f"a {mask.shape[1]} x {mask.shape[0]} mask for a {normals.shape[1]} x {normals.shape[0]} normal map")
    return NormalMap(normals, mask, origin=origin)


def _array(v, field, kind, width=3):
    try:
        a = np.asarray(v, np.float64 if kind is float else np.int64)
    except (ValueError, TypeError, OverflowError):
        fail(field, f"expected a list of rows of {width} numbers")
    if a.ndim != 2 or a.shape[1] != width:
        fail(field, f"expected a list of rows of {width} numbers, got shape {a.shape}")
    if kind is float and not np.all(np.isfinite(a)):
        fail(field, "must be finite")
    if kind is float and a.size and np.max(np.abs(a)) > LIMITS["max_abs"]:
        fail(field, f"must be at most {LIMITS['max_abs']:g} in magnitude")
    return a


def _load_light(d, i):
    field = f"lights[{i}]"
    if not isinstance(d, dict):
        fail(field, "expected an object")
    if "type" not in d:
        fail(f"{field}.type", 'missing ("point" or "directional")')
    kind = _enum(d["type"], f"{field}.type", ("point", "directional"))
    if kind == "point":
        _keys(d, field, {"type", "position", "L_a", "L_d", "L_s", "attenuation"}, ("position",))
    else:
        _keys(d, field, {"type", "direction", "L_a", "L_d", "L_s"}, ("direction",))
    colours = {k: _vector(d.get(k, [0, 0, 0]), f"{field}.{k}", nonneg=True) for k in ("L_a", "L_d", "L_s")}
    if kind == "point":
        att = _vector(d.get("attenuation", [1, 0, 0]), f"{field}.attenuation", nonneg=True)
        if att[0] <= 0 and not np.any(att[1:] > 0):
            fail(f"{field}.attenuation", "k_c + k_l d + k_q d^2 must be positive: give k_c > 0 or k_l, k_q > 0")
        return PointLight(
            position=_vector(d["position"], f"{field}.position"),
            attenuation=att,
            attenuated=bool(np.any(att != np.array([1.0, 0.0, 0.0]))),
            **colours,
        )
    return DirectionalLight(direction=_vector(d["direction"], f"{field}.direction", nonzero=True), **colours)


def _load_camera(d):
    if not isinstance(d, dict):
        fail("camera", f"expected an object, got {_show(d)}")
    projection = _enum(d.get("projection", "perspective"), "camera.projection", PROJECTIONS)
    _keys(d, "camera", set(_CAMERA_KEYS[projection]), ("eye", "target", "up"))
    d = {**_CAMERA_DEFAULTS, **d}
    eye = _vector(d["eye"], "camera.eye")
    target = _vector(d["target"], "camera.target")
    up = _vector(d["up"], "camera.up", nonzero=True)
    if not np.any(eye != target):
        fail("camera.target", "must differ from camera.eye")
    f = target - eye
    if np.linalg.norm(np.cross(f, up)) <= 1e-12 * np.linalg.norm(f) * np.linalg.norm(up):
        fail("camera.up", "must not be parallel to the viewing direction")
    near = _number(d["near"], "camera.near", positive=True)
    far = _number(d["far"], "camera.far", positive=True)
    if far <= near:
        fail("camera.far", f"must be > camera.near ({near:g}), got {far:g}")
    width = _integer(d["width"], "camera.width", lo=1, hi=LIMITS["max_side"])
    height = _integer(d["height"], "camera.height", lo=1, hi=LIMITS["max_side"])
    if projection == "orthographic":
        h = _number(d["height_world"], "camera.height_world", positive=True)
        return OrthographicCamera(eye=eye, target=target, up=up, near=np.array(near), far=np.array(far), width=width,
                                  height=height, height_world=np.array(h))
    fov = _number(d["fov_y"], "camera.fov_y", positive=True)
    if fov >= 180:
        fail("camera.fov_y", f"must be < 180 degrees, got {fov:g}")
    return PerspectiveCamera(eye=eye, target=target, up=up, near=np.array(near), far=np.array(far), width=width,
                             height=height, fov_y=np.array(fov))


def check_bsdf(d, field="material.bsdf") -> dict:
    """material.bsdf: an optional Mitsuba BSDF for physically based targets (the
    Mitsuba backend only; the JAX and GLSL backends use the Phong material)."""
    if isinstance(d, str):
        d = {"type": d}
    if not isinstance(d, dict):
        fail(field, f'expected an object {{"type": ...}} or a type name, got {_show(d)}')
    _keys(d, field, set(d) | {"type"}, ("type",))
    _enum(d["type"], f"{field}.type", BSDF_TYPES)
    for k, v in d.items():
        if k == "type" or isinstance(v, str):
            continue
        if isinstance(v, (list, tuple)):
            _vector(v, f"{field}.{k}")
        else:
            _number(v, f"{field}.{k}")
    return d


def _map(v, field, base_dir):
    """A per-pixel map: {"path": FILE} (relative to the scene file; EXR linear, PNG
    sRGB-decoded, NPY as stored; RGB or one channel) or nested lists, as a
    non-negative finite (H, W) or (H, W, 3) array, top row first."""
    if isinstance(v, dict):
        _keys(v, field, {"path"}, ("path",))
        path = v["path"]
        if not isinstance(path, str) or not path:
            fail(f"{field}.path", "expected a file name")
        from .io._image import ImageError, load_image

        full = path if os.path.isabs(path) else os.path.join(base_dir or ".", path)
        try:
            a = load_image(full)
        except ImageError as err:
            fail(f"{field}.path", str(err))
        a = a[..., :3] if a.shape[2] >= 3 else a[..., 0]
    else:
        try:
            a = np.asarray(v, np.float64)
        except (ValueError, TypeError, OverflowError):
            fail(field, "expected a number, a list of 3 numbers, a map {\"path\": FILE} or nested lists")
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
            fail(field, f"expected a map of shape (H, W) or (H, W, 3), got {a.shape}")
    a = np.asarray(a, np.float64)
    if not np.all(np.isfinite(a)):
        fail(field, "a map value is not finite")
    if np.any(a < 0):
        fail(field, "a map value is negative")
    return a


def _load_material(d, base_dir=None):
    _keys(d, "material", set(_MATERIAL_KEYS))
    bsdf = check_bsdf(d["bsdf"]) if "bsdf" in d else None
    d = {**DEFAULT_SCENE["material"], **d}

    def rho(k):
        v, field = d[k], f"material.{k}"
        if _is_texture(v):
            return load_texture(v, field, base_dir, "colour")
        if k in ("rho_d", "rho_s") and _is_map(v):
            return _map(v, field, base_dir)
        return _coefficient(v, field)

    def shininess(s):
        if _is_texture(s):
            return load_texture(s, "material.shininess", base_dir, "scalar")
        if _is_map(s):
            a = _map(s, "material.shininess", base_dir)
            if a.ndim == 3 and np.all(a == a[..., :1]):  # a one-channel (Y) EXR reads as three equal planes
                a = a[..., 0]
            if a.ndim != 2:
                fail("material.shininess", f"expected a map of shape (H, W) (one channel), got {a.shape}")
            if not np.all(a > 0):
                fail("material.shininess", "a map value is not > 0")
            return a
        return np.array(_number(s, "material.shininess", positive=True))

    return Material(
        rho_a=rho("rho_a"),
        rho_d=rho("rho_d"),
        rho_s=rho("rho_s"),
        shininess=shininess(d["shininess"]),
        bsdf_json=None if bsdf is None else json.dumps(bsdf, sort_keys=True),
    )


# -- textures -----------------------------------------------------------------------

_TEXTURE_KINDS = {
    # kind: (channels allowed, default colorspace of 8/16-bit files, what the values are)
    "colour": ((1, 3), "srgb", "a reflectance"),
    "scalar": ((1,), "linear", "the exponent s"),
    "normal": ((3,), "linear", "a tangent-space normal"),
}


def _is_map(v) -> bool:
    """A per-pixel map of normal-map geometry: {"path": FILE} or nested lists of ndim >= 2."""
    return (isinstance(v, dict) and "path" in v) or (isinstance(v, (list, tuple, np.ndarray)) and np.ndim(v) >= 2)


def _is_texture(v) -> bool:
    return isinstance(v, Texture) or (isinstance(v, dict) and ("texture" in v or "texels" in v))


def load_texture(d, field: str, base_dir, kind: str) -> Texture:
    """A texture-valued parameter: `{"texture": FILE, "colorspace": ..., "wrap": ...}`
    (FILE relative to the scene file), `{"texels": [...], "wrap": ...}` inline
    (linear values, image order), or a `Texture`. `kind` says what it holds:
    `"colour"` (rho: 1 or 3 channels, >= 0; 8/16-bit files sRGB unless said),
    `"scalar"` (shininess: 1 channel, > 0; files linear unless said) or `"normal"`
    (3 channels; a file holds (n + 1) / 2, linear unless said; the texels hold n)."""
    channels, default_cs, what = _TEXTURE_KINDS[kind]
    if isinstance(d, Texture):
        tex = d
    elif not isinstance(d, dict):
        fail(field, f'expected {{"texture": FILE}} or {{"texels": [...]}}, got {_show(d)}')
    elif ("texture" in d) == ("texels" in d):
        fail(field, 'give exactly one of "texture" (a file) and "texels" (the values inline)')
    else:
        wrap = _enum(d.get("wrap", "repeat"), f"{field}.wrap", ("repeat", "clamp"))
        if "texels" in d:
            _keys(d, field, {"texels", "wrap"})
            tex = Texture(d["texels"], wrap, field=f"{field}.texels")
            if np.max(np.abs(tex.texels)) > LIMITS["max_abs"]:
                fail(f"{field}.texels", f"must be at most {LIMITS['max_abs']:g} in magnitude")
        else:
            _keys(d, field, {"texture", "colorspace", "wrap"})
            tex = _read_texture(d, field, base_dir, kind, wrap, default_cs)
    if not isinstance(tex.texels, np.ndarray):
        return tex  # on the device or traced: checked where it was made
    a = tex.texels
    if a.shape[2] not in channels:
        want = " or ".join(str(c) for c in channels)
        fail(field, f"a texture of {what} has {want} channel{'s' if channels != (1,) else ''}, this one has {a.shape[2]}")
    if kind == "colour" and np.any(a < 0):
        r, c, _ = np.argwhere(a < 0)[0]
        fail(field, f"a reflectance must be >= 0: {int((a < 0).any(axis=2).sum())} texels are negative (first at row {r}, column {c})")
    if kind == "scalar" and np.any(a <= 0):
        r, c, _ = np.argwhere(a <= 0)[0]
        fail(field, f"the shininess must be > 0: {int((a <= 0).any(axis=2).sum())} texels are not (first at row {r}, column {c})")
    if kind == "normal":
        zero = ~np.any(a != 0, axis=2)
        if zero.any():
            r, c = np.argwhere(zero)[0]
            fail(field, f"{int(zero.sum())} texels of the normal map are the zero vector (first at row {r}, column {c})")
    return tex


def _read_texture(d, field, base_dir, kind, wrap, default_cs) -> Texture:
    path = d["texture"]
    if not isinstance(path, str) or not path:
        fail(f"{field}.texture", f"expected a file name, got {_show(path)}")
    colorspace = _enum(d.get("colorspace", default_cs), f"{field}.colorspace", ("srgb", "linear"))
    full = path if os.path.isabs(path) else os.path.join(base_dir or ".", path)
    from .io._image import ImageError
    from .io._texture import load_texture_file

    if os.path.splitext(full)[1].lower() in (".exr", ".npy") and "colorspace" not in d:
        colorspace = "linear"
    try:
        texels = load_texture_file(full, colorspace)
    except ImageError as err:
        fail(f"{field}.texture", str(err))
    if kind == "normal":
        texels = 2 * texels - 1  # stored (n + 1) / 2
    origin = {"texture": os.path.abspath(full), "wrap": wrap}
    if "colorspace" in d:
        origin["colorspace"] = colorspace
    return Texture(texels, wrap, origin=origin, field=f"{field}.texture")


def _load_model(v):
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or len(v) != 4:
        fail("model", "expected a 4x4 matrix (a list of 4 rows of 4 numbers)")
    m = np.stack([_vector(row, f"model[{i}]", 4) for i, row in enumerate(v)])
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        fail("model", "its 3x3 part is singular: normals cannot be transformed")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        fail("model[3]", "the last row must be [0, 0, 0, 1] (an affine transform)")
    return m


def _options(d) -> dict:
    try:
        components = check_components(d.get("components", list(COMPONENTS)))
    except SceneError as err:
        raise err from None
    gate = d.get("specular_gate", False)
    if not isinstance(gate, bool):
        fail("specular_gate", f"expected true or false, got {_show(gate)}")
    return {
        "shading": check_shading(d.get("shading", "phong")),
        "components": components,
        "specular_gate": gate,
        "provoking_vertex": _enum(d.get("provoking_vertex", "last"), "provoking_vertex", PROVOKING),
        "supersample": _integer(d.get("supersample", 1), "supersample", lo=1, hi=MAX_SUPERSAMPLE),
    }


# -- scenes -------------------------------------------------------------------------


class Scene(eqx.Module):
    """A validated scene. Build one with `load_scene`, `Scene.from_dict`,
    `default_scene` or directly from its parts; change one with `replace(...)` or
    `eqx.tree_at`. The static options are checked when it is built.

    `mesh` holds the geometry: a `Mesh`, or a `NormalMap` (per-pixel normals seen
    by an orthographic camera; the scene file's `normal_map`); `geometry` is the
    same object under its general name."""

    mesh: Mesh | NormalMap
    model: Float[Leaf, "4 4"]
    camera: AbstractCamera
    lights: tuple
    material: Material
    background: Float[Leaf, "3"]
    shading: str = eqx.field(static=True, default="phong")
    components: tuple = eqx.field(static=True, default=COMPONENTS)
    specular_gate: bool = eqx.field(static=True, default=False)
    provoking_vertex: str = eqx.field(static=True, default="last")
    supersample: int = eqx.field(static=True, default=1)
    base_dir: str = eqx.field(static=True, default=".")

    def __check_init__(self):
        check_shading(self.shading)
        if check_components(self.components) != tuple(self.components):
            fail("components", f"expected canonical order ambient, diffuse, specular, got {self.components}")
        if not isinstance(self.specular_gate, bool):
            fail("specular_gate", f"expected true or false, got {_show(self.specular_gate)}")
        if self.provoking_vertex not in PROVOKING:
            fail("provoking_vertex", f"unknown value {_show(self.provoking_vertex)} (expected one of: last, first)")
        if not isinstance(self.supersample, int) or not 1 <= self.supersample <= MAX_SUPERSAMPLE:
            fail("supersample", f"expected an integer in 1..{MAX_SUPERSAMPLE}, got {_show(self.supersample)}")
        if not isinstance(self.lights, tuple) or not all(isinstance(x, AbstractLight) for x in self.lights):
            fail("lights", "expected a tuple of lights")
        if not isinstance(self.mesh, (Mesh, NormalMap)):
            fail("mesh", f"expected a Mesh or a NormalMap, got {type(self.mesh).__name__}")
        if isinstance(self.mesh, NormalMap):
            check_normal_map_scene(self.mesh, self.camera, self.shading, self.supersample)
        check_material_textures(self.material, self.mesh)
        check_material_maps(self.material, self.mesh)

    @property
    def geometry(self) -> "Mesh | NormalMap":
        """The scene's geometry (the `mesh` field): a `Mesh` or a `NormalMap`."""
        return self.mesh

    @property
    def bsdf(self) -> dict | None:
        """material.bsdf, the Mitsuba BSDF for physically based targets, or None."""
        return self.material.bsdf

    @classmethod
    def from_dict(cls, d: dict, base_dir: str | None = None, *, mesh: Mesh | None = None) -> "Scene":
        """Validate a scene dict (the scene file's content). Relative mesh paths are
        taken relative to `base_dir` (default: the current directory); `mesh`, when
        given, is used instead of loading `d["mesh"]`."""
        return scene_from_dict(d, base_dir, mesh=mesh)

    def to_dict(self) -> dict:
        """The scene file's dict, derived from the leaves (`eqx.tree_at` edits included)."""
        return {self.mesh.scene_key: self.mesh.to_dict(), **self._fields_dict()}

    def _fields_dict(self, texture_objects: bool = False) -> dict:
        """`to_dict` without the geometry (and with `texture_objects`, the material's
        textures as their objects): what `replace` merges its changes into, so that
        it does not write a mesh's vertices or a texture's texels out as lists only
        to pass the objects on (26 ms a call for a 2k-vertex mesh)."""
        return {
            "model": _tolist(self.model),
            "camera": self.camera.to_dict(),
            "lights": [light.to_dict() for light in self.lights],
            "material": self.material.to_dict(texture_objects=texture_objects),
            "shading": self.shading,
            "components": list(self.components),
            "background": _tolist(self.background),
            "specular_gate": self.specular_gate,
            "provoking_vertex": self.provoking_vertex,
            "supersample": self.supersample,
        }

    def replace(self, **changes) -> "Scene":
        """A new scene with some of the scene file's keys changed, partially for
        `camera` and `material` (dicts are merged one level deep). `mesh` may be a
        `Mesh`; lights and materials may be given as objects. The mesh is not
        reloaded unless `mesh` changes. The old scene is unchanged."""
        return replace_scene(self, changes)




def scene_from_dict(d, base_dir: str | None = None, *, mesh: Mesh | NormalMap | None = None) -> Scene:
    """Validate a scene dict; see `Scene.from_dict`."""
    if isinstance(d, dict) and isinstance(d.get("lights"), list) and len(d["lights"]) > LIMITS["max_lights"]:
        fail("lights", f"{len(d['lights'])} lights, more than {LIMITS['max_lights']}")  # before reading them
    d = plain(d)
    _keys(d, "", set(TOP_KEYS), ("camera", "lights", "material"))
    if mesh is None and ("mesh" in d) == ("normal_map" in d):
        fail("mesh", 'give exactly one of "mesh" and "normal_map"' if "mesh" in d else "missing")
    options = _options(d)
    camera = _load_camera(d["camera"])
    k = options["supersample"]
    samples = camera.width * k * camera.height * k
    if samples > LIMITS["max_samples"]:
        fail(
            "supersample" if k > 1 else "camera.width",
            f"{camera.width}x{camera.height} at {k}x{k} samples is {samples} samples, more than "
            f"{LIMITS['max_samples']} (4096 x 4096) the renderer holds",
        )
    if not isinstance(d["lights"], list):
        fail("lights", "expected a list of lights")
    if len(d["lights"]) > LIMITS["max_lights"]:
        fail("lights", f"{len(d['lights'])} lights, more than {LIMITS['max_lights']}")
    lights = tuple(_load_light(x, i) for i, x in enumerate(d["lights"]))
    material = _load_material(d["material"], base_dir)
    background = _vector(d.get("background", [0, 0, 0]), "background")
    model = _load_model(d.get("model", DEFAULT_SCENE["model"]))
    if mesh is None and "normal_map" in d:
        # Checked before the files are read: the cheap mistakes first.
        if camera.projection != "orthographic":
            fail("camera.projection", 'a normal-map geometry needs an orthographic camera ("projection": "orthographic")')
        check_pixel_shading(options["shading"])
        mesh = _load_normal_map(d["normal_map"], base_dir)
    elif mesh is None:
        mesh = _load_mesh(d["mesh"], base_dir)
    if isinstance(mesh, NormalMap) and not np.array_equal(model, np.eye(4)):
        fail("model", "a normal map is given in camera coordinates: the model matrix must be the identity")
    return Scene(
        mesh=mesh,
        model=model,
        camera=camera,
        lights=lights,
        material=material,
        background=background,
        base_dir=os.path.abspath(base_dir or "."),
        **options,
    )


def replace_scene(scene: Scene, changes: dict) -> Scene:
    """`Scene.replace`: merge the changes into the scene's dict (`to_dict`'s, less the
    geometry and with the texture objects: `Scene._fields_dict`) and validate. The
    geometry object is passed on unless `mesh` or `normal_map` changes (a `Mesh` or
    `NormalMap` object is taken as it is; a dict is loaded)."""
    geometry = scene.mesh
    # the geometry is not loaded again (the object is passed on), nor are the textures
    d = scene._fields_dict(texture_objects=True)
    for key in ("mesh", "normal_map"):
        if key in changes:
            v = changes[key]
            geometry = v if isinstance(v, (Mesh, NormalMap)) else None
    for key, v in changes.items():
        if key not in TOP_KEYS:
            fail(key, f"unknown key (allowed: {', '.join(sorted(TOP_KEYS))})")
        if key in ("mesh", "normal_map") and geometry is not None:
            continue
        v = plain(v, key)
        if key in ("camera", "material") and isinstance(v, dict):
            merged = {**d[key], **v}
            if key == "camera" and v.get("projection", merged.get("projection")) != d[key].get("projection"):
                merged = v  # a new projection takes no keys of the old one
            d[key] = merged
        else:
            d[key] = v
    return scene_from_dict(d, scene.base_dir, mesh=geometry)


def load_scene(path) -> Scene:
    """Read and validate a JSON scene file; raises `SceneError` naming the field.

    **Arguments:** `path`: the scene file (a regular file of at most 64 MiB);
    relative mesh paths in it are taken relative to its folder.

    **Returns:** the `Scene`.
    """
    from ._jsonio import load_json

    path = os.fspath(path)
    try:
        d = load_json(path, "scene")
    except InputFileError as err:
        raise SceneError(str(err)) from None
    if not isinstance(d, dict):
        raise SceneError(f"{path}: the scene file must hold a JSON object")
    return scene_from_dict(d, os.path.dirname(os.path.abspath(path)))


def default_scene(**changes) -> Scene:
    """The built-in default scene (the seed's blob under a bluish point light),
    with `changes` applied as `Scene.replace` takes them."""
    scene = scene_from_dict(DEFAULT_SCENE)
    return scene.replace(**changes) if changes else scene

