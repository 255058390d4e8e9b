r"""A textured scene written for Blender and for phongfit: the textures as PNG and
EXR, a phongfit scene file that uses them, and an OBJ + MTL (docs/textures.md,
"Blender").

`save_textured(scene, folder)` writes, all together or none (`_atomic.together`):

| file | what |
| --- | --- |
| `NAME.png` per texture | 16-bit; `rho_a`, `rho_d`, `rho_s`: sRGB-encoded colour (colour-science's exact curve), clipped to [0, 1]; `shininess`: Blender's roughness $r = (2s + 1)^{-1/4}$, linear ("Non-Color"); `normal_map`: $(n + 1) / 2$, linear ("Non-Color") |
| `NAME.exr` per texture | linear float32, the texels themselves (`normal_map`: $(n + 1) / 2$, as the scene reader expects); R, G, B or one Y channel |
| `scene.json` | the scene, its mesh `{"path": "mesh.obj"}` and each texture `{"texture": "NAME.exr", "wrap": ...}` (or the PNGs with `textures="png"`; the shininess stays EXR: a PNG holds a roughness, not the exponent) |
| `mesh.obj`, `mesh.mtl` | `v` / `vt` / `vn` per vertex that a face uses (the mesh's own coordinates: `scene.json` keeps the model matrix), `f v/vt/vn`, `mtllib`, `usemtl`; MTL `Ka` `Kd` `Ks` `Ns` (`Ns` = s, the reflection-vector exponent), `Pr` (its roughness, below), `illum 2` and `map_Ka`, `map_Kd`, `map_Ks`, `map_Ns`, `map_Bump` / `norm` naming the PNGs |

The shininess PNG holds a roughness because Blender's OBJ importer links
`map_Ns` to the Principled BSDF's Roughness input (as data). The mapping is
the Blinn-Phong / Beckmann correspondence $\alpha = \sqrt{2 / (s_B + 2)}$ with the
half-vector exponent $s_B \approx 4s$ of phongfit's reflection-vector lobe
(docs/mitsuba.md) and Blender's $\alpha = r^2$: $r = (2s + 1)^{-1/4}$, an
approximation (`roughness_from_shininess`, `shininess_from_roughness`).
"""

import io
import json
import os

import numpy as np

from .._atomic import atomic_path, together
from .._errors import PhongfitError
from .._scene import MATERIAL_PARAMETERS, Mesh
from .._texture import Texture
from ._image import ImageError, _srgb_encode

__all__ = ["ExportError", "roughness_from_shininess", "save_textured", "shininess_from_roughness", "used_vertices", "write_exr"]

SCENE_FILE = "scene.json"
OBJ_FILE = "mesh.obj"
MTL_FILE = "mesh.mtl"
MATERIAL_NAME = "phongfit"
_MTL_MAPS = {"rho_a": "map_Ka", "rho_d": "map_Kd", "rho_s": "map_Ks", "shininess": "map_Ns"}
_MTL_VALUES = {"rho_a": "Ka", "rho_d": "Kd", "rho_s": "Ks"}


class ExportError(PhongfitError, ValueError):
    """A scene cannot be exported (one line); nothing was written."""


def roughness_from_shininess(s):
    r"""Blender's Principled roughness for phongfit's exponent s:
    $r = (2s + 1)^{-1/4}$ (approximate: module docstring)."""
    return (2.0 * np.asarray(s, np.float64) + 1.0) ** -0.25


def shininess_from_roughness(r):
    r"""The inverse of `roughness_from_shininess`: $s = (r^{-4} - 1) / 2$, for
    $0 < r < 1$."""
    r = np.asarray(r, np.float64)
    return (r**-4.0 - 1.0) / 2.0


def _png_codes(kind: str, texels: np.ndarray) -> np.ndarray:
    """The 16-bit codes of a texture's PNG (image order, 1 or 3 channels)."""
    if kind == "colour":
        x = _srgb_encode(np.clip(texels, 0.0, 1.0))
    elif kind == "scalar":
        x = roughness_from_shininess(texels)
    else:  # a tangent-space normal: (n + 1) / 2
        x = (texels + 1.0) / 2.0
    q = np.round(np.clip(x, 0.0, 1.0) * 65535.0).astype(np.uint16)
    return np.ascontiguousarray(q[:, :, 0] if q.shape[2] == 1 else q)


def _write_png16(path: str, codes: np.ndarray) -> None:
    import imagecodecs

    with open(path, "wb") as f:
        f.write(imagecodecs.png_encode(codes, level=6))


def _write_exr(path: str, values: np.ndarray) -> None:
    import OpenEXR

    a = np.asarray(values, np.float32)
    names = "RGB" if a.shape[2] == 3 else "Y"
    channels = {name: np.ascontiguousarray(a[:, :, i]) for i, name in enumerate(names)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(path)


def write_exr(path: str, values: np.ndarray) -> None:
    """A linear float32 EXR of `(H, W, 1 | 3)` values (R, G, B or one Y channel), as
    `save_textured` writes its textures."""
    _write_exr(path, values)


def _rows(a: np.ndarray, fmt: str) -> str:
    buf = io.StringIO()
    np.savetxt(buf, a, fmt=fmt)
    return buf.getvalue()


def used_vertices(mesh: Mesh):
    """The mesh as the OBJ holds it: `(positions, normals, uv or None, faces)`,
    float64 and int64, without the vertices no face uses (a builtin `uv_sphere`
    has two), in their order, the faces renumbered."""
    faces = np.asarray(mesh.faces, np.int64)
    used = np.zeros(mesh.num_vertices, bool)
    used[faces.ravel()] = True
    new = np.cumsum(used) - 1
    uv = None if mesh.uv is None else np.asarray(mesh.uv, np.float64)[used]
    return (np.asarray(mesh.positions, np.float64)[used], np.asarray(mesh.normals, np.float64)[used], uv, new[faces])


def _obj_text(mesh: Mesh) -> str:
    p, n, uv, f = used_vertices(mesh)
    f = f + 1
    parts = [
        "# phongfit: one vertex per v/vt/vn (same index), texture coordinates in OpenGL's convention (v = 0 at the bottom)\n",
        f"mtllib {MTL_FILE}\n",
        "o phongfit\n",
        _rows(p, "v %.17g %.17g %.17g"),
    ]
    if uv is not None:
        parts.append(_rows(uv, "vt %.17g %.17g"))
    parts.append(_rows(n, "vn %.17g %.17g %.17g"))
    parts.append(f"usemtl {MATERIAL_NAME}\n")
    if uv is not None:
        parts.append(_rows(np.repeat(f, 3, axis=1), "f %d/%d/%d %d/%d/%d %d/%d/%d"))
    else:
        parts.append(_rows(np.repeat(f, 2, axis=1), "f %d//%d %d//%d %d//%d"))
    return "".join(parts)


def _rgb_text(v) -> str:
    a = np.broadcast_to(np.asarray(v, np.float64), (3,))
    return " ".join(f"{x:.9g}" for x in a)


def _mtl_text(material, pngs: dict) -> str:
    lines = [
        "# phongfit material (docs/textures.md, Blender). Ns is the exponent s; Pr and map_Ns hold",
        "# Blender's Principled roughness r = (2 s + 1)^(-1/4) (map_Ns: not MTL's multiplier of Ns;",
        "# Blender links map_Ns to Roughness). PNGs: map_Ka/map_Kd/map_Ks sRGB 16-bit;",
        "# map_Ns and map_Bump/norm linear: set their Image Texture nodes to Non-Color.",
        f"newmtl {MATERIAL_NAME}",
    ]
    for k, key in _MTL_VALUES.items():
        v = getattr(material, k)
        lines.append(f"{key} {_rgb_text(1.0) if isinstance(v, Texture) else _rgb_text(v)}")
    s = material.shininess
    ns = float(np.mean(np.asarray(s.texels))) if isinstance(s, Texture) else float(np.asarray(s))
    lines.append(f"Ns {ns:.9g}")
    lines.append(f"Pr {float(roughness_from_shininess(ns)):.9g}")  # the PBR extension: Blender's Roughness
    lines.append("illum 2")
    for k, key in _MTL_MAPS.items():
        if k in pngs:
            lines.append(f"{key} {pngs[k]}")
    if "normal_map" in pngs:
        lines.append(f"map_Bump -bm 1 {pngs['normal_map']}")
        lines.append(f"norm {pngs['normal_map']}")
    return "\n".join(lines) + "\n"


def _textures(scene) -> dict:
    """`{name: (Texture, kind)}`: the material's textures and the mesh's normal map."""
    out = {}
    for k in MATERIAL_PARAMETERS:
        v = getattr(scene.material, k)
        if isinstance(v, Texture):
            out[k] = (v, "scalar" if k == "shininess" else "colour")
    if scene.mesh.normal_map is not None:
        out["normal_map"] = (scene.mesh.normal_map, "normal")
    for name, (tex, _) in out.items():
        if not isinstance(tex.texels, np.ndarray):
            try:
                np.asarray(tex.texels)
            except Exception:  # noqa: BLE001 -- a tracer
                raise ExportError(f"{name}: a texture is not concrete; export it outside jit/grad") from None
    return out


def _scene_dict(scene) -> dict:
    """`scene.to_dict()` without the mesh's arrays and the textures' texels as
    lists (they are replaced by file names): the same keys, from a copy whose
    mesh is one triangle and whose textures are zeros."""
    import equinox as eqx

    small = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    material = scene.material
    for k in MATERIAL_PARAMETERS:
        if isinstance(getattr(material, k), Texture):
            material = eqx.tree_at(lambda m, k=k: getattr(m, k), material, np.array(1.0))
    return eqx.tree_at(lambda s: (s.mesh, s.material), scene, (small, material)).to_dict()


def save_textured(scene, folder, *, textures: str = "exr") -> dict:
    """Write a scene's textures, a scene file that uses them and an OBJ + MTL that
    Blender imports with the textures attached (module docstring), whole or not
    at all.

    **Arguments:**

    - `scene`: a `phongfit.Scene` on a mesh (its material may hold textures, its
      mesh a normal map; a scene without textures writes the scene file and the
      OBJ + MTL only).
    - `folder`: where to write (created when missing, its parent must exist);
      files of the same names are replaced.
    - `textures`: which files `scene.json` names, `"exr"` (the texels to float32
      rounding) or `"png"` (16-bit: to quantisation, values above 1 clipped; the
      shininess stays EXR).

    **Returns:** `{"scene": path, "obj": path, "mtl": path, "textures": {name:
    {"png": path, "exr": path}}}`.

    Raises `ExportError` (one line; nothing written) for normal-map geometry, a
    traced texture, a bad `textures` value, or a folder that cannot be written.
    """
    if not (hasattr(scene, "mesh") and hasattr(scene, "material") and hasattr(scene, "to_dict")):
        raise ExportError(f"save_textured: expected a phongfit Scene, got {type(scene).__name__}")
    if textures not in ("exr", "png"):
        raise ExportError(f"textures: expected 'exr' or 'png', got {textures!r}")
    if not isinstance(scene.mesh, Mesh):
        raise ExportError("save_textured: the scene has normal-map geometry; an OBJ needs a mesh")
    folder = os.path.abspath(os.fspath(folder))
    maps = _textures(scene)
    parent = os.path.dirname(folder)
    if not os.path.isdir(parent):
        raise ExportError(f"{folder}: cannot write in {parent} (no such folder)")
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise ExportError(f"{folder}: not a folder")
    made = not os.path.exists(folder)
    try:
        if made:
            os.mkdir(folder)
        written = _write_all(scene, folder, maps, textures)
    except BaseException as err:
        if made:
            try:
                os.rmdir(folder)
            except OSError:
                pass
        if isinstance(err, (ExportError, ImageError)) or not isinstance(err, Exception):
            raise
        msg = getattr(err, "strerror", None) or (str(err).splitlines() or [type(err).__name__])[0]
        raise ExportError(f"{folder}: cannot write the export ({msg})") from None
    return written


def _same_mesh(a: Mesh, b: Mesh) -> bool:
    import jax

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y))
                                      for x, y in zip(la, lb))


def save_views(first, others, folder, *, textures: str = "exr") -> list:
    """Scene files `scene_1.json`, `scene_2.json`, ... for the other views of a fit
    beside `save_textured(first, folder)`'s `scene.json` (call it first, in the same
    `together()` block): each its own camera, lights and settings, the first's
    material entries (the same texture files: `textures` as there); a view on the first's mesh names
    `mesh.obj`, one on another mesh gets `mesh_I.obj` (and its normal map
    `normal_map_I.exr`). **Returns:** the paths written."""
    d0 = _file_dict(first, _entries(_textures(first), textures))
    paths = []
    for i, view in enumerate(others, 1):
        if not isinstance(view.mesh, Mesh):
            raise ExportError(f"view {i}: the scene has normal-map geometry; an OBJ needs a mesh")
        d = _scene_dict(view)
        d["material"] = d0["material"]
        if _same_mesh(view.mesh, first.mesh):
            d["mesh"] = d0["mesh"]
        else:
            obj = f"mesh_{i}.obj"
            with atomic_path(os.path.join(folder, obj), ".obj") as tmp:
                with open(tmp, "w", encoding="utf-8") as f:
                    f.write(_obj_text(view.mesh))
            d["mesh"] = {"path": obj}
            nm = view.mesh.normal_map
            if nm is not None:
                exr = f"normal_map_{i}.exr"
                with atomic_path(os.path.join(folder, exr), ".exr") as tmp:
                    _write_exr(tmp, (np.asarray(nm.texels, np.float64) + 1.0) / 2.0)
                d["mesh"]["normal_map"] = {"texture": exr, "wrap": nm.wrap}
        path = os.path.join(folder, f"scene_{i}.json")
        with atomic_path(path, ".json") as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(json.dumps(d, indent=2, allow_nan=False) + "\n")
        paths.append(path)
    return paths


def _entries(maps: dict, textures: str) -> dict:
    """The scene file's entry of each texture `_write_all` writes."""
    entries = {}
    for name, (tex, kind) in maps.items():
        use_png = textures == "png" and kind != "scalar"
        entry = {"texture": f"{name}.png" if use_png else f"{name}.exr", "wrap": tex.wrap}
        if use_png:
            entry["colorspace"] = "srgb" if kind == "colour" else "linear"
        entries[name] = entry
    return entries


def _file_dict(scene, entries: dict) -> dict:
    """The scene file of `scene` whose mesh is `mesh.obj` and whose textures are `entries`."""
    d = _scene_dict(scene)
    mesh = {"path": OBJ_FILE}
    if "normal_map" in entries:
        mesh["normal_map"] = entries["normal_map"]
    d["mesh"] = mesh
    for k in MATERIAL_PARAMETERS:
        if k in entries:
            d["material"][k] = entries[k]
    return d


def _write_all(scene, folder: str, maps: dict, textures: str) -> dict:
    pngs, files = {}, {}
    entries = _entries(maps, textures)
    with together():
        for name, (tex, kind) in maps.items():
            texels = np.asarray(tex.texels, np.float64)
            png, exr = f"{name}.png", f"{name}.exr"
            with atomic_path(os.path.join(folder, png), ".png") as tmp:
                _write_png16(tmp, _png_codes(kind, texels))
            stored = (texels + 1.0) / 2.0 if kind == "normal" else texels
            with atomic_path(os.path.join(folder, exr), ".exr") as tmp:
                _write_exr(tmp, stored)
            pngs[name] = png
            files[name] = {"png": os.path.join(folder, png), "exr": os.path.join(folder, exr)}
        d = _file_dict(scene, entries)
        with atomic_path(os.path.join(folder, OBJ_FILE), ".obj") as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(_obj_text(scene.mesh))
        with atomic_path(os.path.join(folder, MTL_FILE), ".mtl") as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(_mtl_text(scene.material, pngs))
        with atomic_path(os.path.join(folder, SCENE_FILE), ".json") as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(json.dumps(d, indent=2, allow_nan=False) + "\n")
    return {
        "scene": os.path.join(folder, SCENE_FILE),
        "obj": os.path.join(folder, OBJ_FILE),
        "mtl": os.path.join(folder, MTL_FILE),
        "textures": files,
    }
