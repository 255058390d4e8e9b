r"""The parts of a scene as pure pytrees: mesh, camera, lights, material, and the
checks of the static options. `Scene`, which holds them, is defined beside its
reader in `phongfit._scene_io` (its `from_dict` and `replace` validate through
it); nothing here imports that module.

Every float array is a leaf, so `jax.grad` flows into the camera, the lights, the
material, the model matrix and the vertices; the options that decide what is
computed (shading, components, light types, attenuation on or off, the camera's
projection, supersampling) are static. Nothing here remembers the file a scene
came from: `Scene.to_dict()` is derived from the leaves, so an `eqx.tree_at` edit
survives `to_dict()` and `replace()`.

For one light, at a surface point $p$ with unit normal $n$, seen from the eye $c$:

$$l = \frac{p - p_\text{light}}{|p - p_\text{light}|}\ \text{(point)},\quad
  l = \frac{d}{|d|}\ \text{(directional)},\quad r = l - 2\langle n, l\rangle n,\quad
  e = \frac{p - c}{|p - c|}$$

$$L_f = \rho_a L_a + \frac{\rho_d L_d \max(-n\cdot l, 0)
       + \rho_s L_s \max(-r\cdot e, 0)^{s}}{k_c + k_l d + k_q d^2}$$

$l$ points from the light to $p$, $e$ from the eye to $p$ (the seed's minus signs
only hold that way, see docs/conventions.md). Several lights add up.

Lights and cameras answer for themselves what the model needs: a light gives its
direction and attenuation at a point (`incident`), a camera its matrices and the
eye direction at a point, so the renderer never asks what type they are. They
carry no backend method: the GLSL reference (`phongfit/gl/_uniforms.py`) and the
Mitsuba bridge (`phongfit/mitsuba/_translate.py`) translate them with functions
of their own, dispatched on the type, so a new backend edits nothing here.
"""

import dataclasses
import hashlib
import json
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Int

from ._errors import SceneError as SceneError
from ._geometry import unit_rows_np, vertex_normals_np
from ._numerics import Vec3, normalize, sqrt_of_square, sub, unstack
from ._texture import Texture
from ._typing import Coefficient, Leaf, MapCoefficient

SHADINGS = ("gouraud", "phong", "flat", "flat_face")
COMPONENTS = ("ambient", "diffuse", "specular")
PROVOKING = ("last", "first")
PROJECTIONS = ("perspective", "orthographic")
MAX_SUPERSAMPLE = 16


def fail(field: str, msg: str):
    """Raise `SceneError` with the one-line message `field: msg`."""
    raise SceneError(f"{field}: {msg}" if field else msg)


def _tolist(x):
    """A leaf as plain JSON data (refusing tracers: a traced scene has no file form)."""
    try:
        a = np.asarray(x, np.float64)
    except SceneError:
        raise  # a texture where a value goes
    except Exception as err:  # noqa: BLE001 -- jax raises a TracerArrayConversionError
        raise SceneError(f"to_dict: a leaf is not concrete ({type(err).__name__}); call it outside jit/grad") from None
    return a.tolist()


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


# -- options ----------------------------------------------------------------------


def check_shading(shading, field: str = "shading") -> str:
    if not isinstance(shading, str) or shading not in SHADINGS:
        fail(field, f"unknown value {_show(shading)} (expected one of: {', '.join(SHADINGS)})")
    return shading


def check_components(components, field: str = "components") -> tuple:
    """The components in canonical order (ambient, diffuse, specular); a string is one."""
    if isinstance(components, str):
        components = (components,)
    if not isinstance(components, (list, tuple)) or not components:
        fail(field, "expected a non-empty list of: " + ", ".join(COMPONENTS))
    for i, c in enumerate(components):
        if not isinstance(c, str) or c not in COMPONENTS:
            fail(f"{field}[{i}]", f"unknown value {_show(c)} (expected one of: {', '.join(COMPONENTS)})")
    return tuple(c for c in COMPONENTS if c in components)


def _show(v) -> str:
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        text = type(v).__name__
    return text if len(text) <= 60 else text[:57] + "..."


# -- geometry -----------------------------------------------------------------------


def _fingerprint(*arrays) -> str:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _check_normal_map(normal_map, uv) -> None:
    if normal_map is None:
        return
    if not isinstance(normal_map, Texture):
        fail("mesh.normal_map", f"expected a Texture, got {type(normal_map).__name__}")
    if uv is None:
        fail("mesh.normal_map", "a texture needs texture coordinates: the mesh has no uv (OBJ vt, PLY u v)")
    if normal_map.channels != 3:
        fail("mesh.normal_map", f"a normal map has 3 channels (x, y, z), this texture has {normal_map.channels}")


class Mesh(eqx.Module):
    """Triangles: vertex positions, faces and unit vertex normals, and optionally
    texture coordinates and a tangent-space normal map.

    `Mesh(positions, faces, normals=None, *, uv=None, normal_map=None)`: without
    normals, each vertex gets the normalised sum of the area-weighted normals of its
    faces; given normals are made unit. `uv` is `(V, 2)`, one `(u, v)` per vertex in
    OpenGL's convention (`v = 0` at the bottom row of a texture image; see
    docs/textures.md); `normal_map` a 3-channel `Texture` of tangent-space unit
    normals (OpenGL's +Y up), which needs `uv`. `origin` (static) is the scene
    file's description of the mesh (`{"builtin": ...}` or `{"path": ...}`), kept
    only while the arrays are unchanged: `to_dict()` falls back to the arrays
    themselves after an edit.
    """

    positions: Float[Leaf, "V 3"]
    faces: Int[Leaf, "F 3"]
    normals: Float[Leaf, "V 3"]
    uv: Float[Leaf, "V 2"] | None = None
    normal_map: Texture | None = None
    origin: str | None = eqx.field(static=True, default=None)
    fingerprint: str | None = eqx.field(static=True, default=None)
    scene_key: ClassVar[str] = "mesh"

    def __init__(self, positions, faces, normals=None, *, uv=None, normal_map=None, origin: dict | None = None):
        positions = np.asarray(positions, np.float64)
        faces = np.asarray(faces)
        if positions.ndim != 2 or positions.shape[1] != 3:
            fail("mesh.positions", f"expected a (V, 3) array, got shape {positions.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            fail("mesh.faces", f"expected a (F, 3) integer array, got shape {faces.shape} {faces.dtype}")
        if len(faces) == 0:
            fail("mesh", "has no triangles")
        if faces.min() < 0 or faces.max() >= len(positions):
            fail("mesh.faces", f"vertex index out of range (the mesh has {len(positions)} vertices)")
        faces = faces.astype(np.int32)
        if normals is None:
            normals = vertex_normals_np(positions, faces)
        else:
            normals = np.asarray(normals, np.float64)
            if normals.shape != positions.shape:
                fail("mesh.normals", f"expected shape {positions.shape} (one per vertex), got {normals.shape}")
            normals = unit_rows_np(normals)
        if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(normals))):
            fail("mesh.positions", "must be finite")
        if uv is not None:
            try:
                uv = np.asarray(uv, np.float64)
            except (TypeError, ValueError, OverflowError):
                fail("mesh.uv", "expected a (V, 2) array of numbers")
            if uv.shape != (len(positions), 2):
                fail("mesh.uv", f"expected shape ({len(positions)}, 2) (one (u, v) per vertex), got {uv.shape}")
            if not np.all(np.isfinite(uv)):
                fail("mesh.uv", "must be finite")
            uv = _readonly(uv)
        _check_normal_map(normal_map, uv)
        self.positions = _readonly(positions)
        self.faces = _readonly(faces)
        self.normals = _readonly(normals)
        self.uv = uv
        self.normal_map = normal_map
        self.origin = None if origin is None else json.dumps(origin, sort_keys=True)
        self.fingerprint = None if origin is None else _fingerprint(*self._arrays())

    def with_normal_map(self, normal_map: "Texture | None") -> "Mesh":
        """This mesh with another normal map (or none), sharing its arrays: renders and
        fits of both share their device arrays, tangent frames and visibility passes
        (a fit that changes only the map rasterizes each view once). The arrays are
        not checked again; the map is, as `Mesh(...)` checks it."""
        _check_normal_map(normal_map, self.uv)
        mesh = object.__new__(type(self))
        for field in dataclasses.fields(self):
            object.__setattr__(mesh, field.name, getattr(self, field.name))
        object.__setattr__(mesh, "normal_map", normal_map)
        return mesh

    def _arrays(self) -> tuple:
        arrays = (self.positions, self.faces, self.normals)
        return arrays if self.uv is None else (*arrays, self.uv)

    @property
    def num_vertices(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def to_dict(self) -> dict:
        """The scene file's `mesh`: its origin while the arrays are the ones loaded
        from it, else the arrays inline (`positions`, `faces`, `normals`, `uv`);
        with `normal_map` when it has one."""
        d = None
        if self.origin is not None and isinstance(self.positions, np.ndarray) and isinstance(self.uv, (np.ndarray, type(None))):
            if _fingerprint(*self._arrays()) == self.fingerprint:
                d = json.loads(self.origin)
        if d is None:
            d = {
                "positions": _tolist(self.positions),
                "faces": np.asarray(self.faces).tolist(),
                "normals": _tolist(self.normals),
            }
            if self.uv is not None:
                d["uv"] = _tolist(self.uv)
        if self.normal_map is not None:
            d["normal_map"] = self.normal_map.to_dict()
        return d


class NormalMap(eqx.Module):
    """Per-pixel geometry: unit normals in camera coordinates and the object's mask.

    `NormalMap(normals, mask=None)`: `normals` is `(H, W, 3)`, camera coordinates
    (x right, y up, z towards the viewer), row 0 the top of the image, one per pixel
    of the camera's width x height; `mask` `(H, W)` marks the pixels the object
    covers (default: where the normal is non-zero). Normals inside the mask are
    made unit (a zero one there is refused); outside they are zero. The scene's
    camera must be orthographic and takes the normals to world coordinates
    (section 8 of docs/conventions.md). `origin` (static) is the scene file's
    `normal_map` object, kept only while the arrays are unchanged.
    """

    normals: Float[Leaf, "H W 3"]
    mask: Bool[Leaf, "H W"]
    origin: str | None = eqx.field(static=True, default=None)
    fingerprint: str | None = eqx.field(static=True, default=None)
    scene_key: ClassVar[str] = "normal_map"

    def __init__(self, normals, mask=None, *, origin: dict | None = None):
        normals = np.asarray(normals, np.float64)
        if normals.ndim != 3 or normals.shape[2] != 3 or 0 in normals.shape:
            fail("normal_map.normals", f"expected an (H, W, 3) array, got shape {normals.shape}")
        if not np.all(np.isfinite(normals)):
            fail("normal_map.normals", "must be finite")
        length = np.linalg.norm(normals, axis=2)
        if mask is None:
            mask = length > 0
        mask = np.asarray(mask)
        if mask.shape != normals.shape[:2]:
            fail("normal_map.mask", f"expected shape {normals.shape[:2]} (one per normal), got {mask.shape}")
        if not (mask.dtype == np.bool_ or np.issubdtype(mask.dtype, np.number)):
            fail("normal_map.mask", f"expected booleans, got dtype {mask.dtype}")
        mask = mask.astype(bool)
        if not mask.any():
            fail("normal_map.mask", "covers no pixel")
        zero = mask & ~(length > 0)
        if zero.any():
            r, c = np.argwhere(zero)[0]
            fail("normal_map.normals", f"{int(zero.sum())} pixels inside the mask have a zero normal (first at row {r}, column {c})")
        # Unit vectors are kept as they are (dividing by a length of 1 - eps would
        # move them by an ulp, and a scene would not survive to_dict exactly).
        scale = np.where(np.abs(length - 1) > 4 * np.finfo(np.float64).eps, length, 1.0)
        unit = np.where(mask[..., None], normals / np.where(length > 0, scale, 1)[..., None], 0.0)
        self.normals = _readonly(unit)
        self.mask = _readonly(mask)
        self.origin = None if origin is None else json.dumps(origin, sort_keys=True)
        self.fingerprint = None if origin is None else _fingerprint(unit, mask)

    @property
    def resolution(self) -> tuple[int, int]:
        """(height, width)."""
        return tuple(int(x) for x in self.mask.shape)

    def to_dict(self) -> dict:
        """The scene file's `normal_map`: its origin while the arrays are the ones
        loaded from it, else the arrays inline (`normals`, `mask`)."""
        if self.origin is not None and isinstance(self.normals, np.ndarray):
            if _fingerprint(self.normals, np.asarray(self.mask)) == self.fingerprint:
                return json.loads(self.origin)
        return {"normals": _tolist(self.normals), "mask": np.asarray(self.mask).astype(int).tolist()}


# -- cameras ------------------------------------------------------------------------


class AbstractCamera(eqx.Module):
    """gluLookAt(eye, target, up) and a projection onto a `width` x `height` image,
    with the depth range [near, far]; subclasses add the projection's own size."""

    eye: Float[Leaf, "3"]
    target: Float[Leaf, "3"]
    up: Float[Leaf, "3"]
    near: Float[Leaf, ""]
    far: Float[Leaf, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    projection: ClassVar[str]

    def view_matrix(self, xp=jnp) -> Float[Leaf, "4 4"]:
        """gluLookAt(eye, target, up); `xp=numpy` computes it on the host."""
        return look_at(self.eye, self.target, self.up, xp)

    def projection_matrix(self, xp=jnp) -> Float[Leaf, "4 4"]:
        raise NotImplementedError

    def view_projection(self, xp=jnp) -> Float[Leaf, "4 4"]:
        return self.projection_matrix(xp) @ self.view_matrix(xp)

    def view_direction(self) -> Vec3:
        """The unit direction the camera looks along (from eye to target)."""
        return normalize(unstack(jnp.asarray(self.target) - jnp.asarray(self.eye)))[0]

    def eye_direction(self, p: Vec3) -> Vec3:
        """e at world points `p`: the unit direction from the eye to each point."""
        raise NotImplementedError

    def _common_dict(self) -> dict:
        return {
            "eye": _tolist(self.eye),
            "target": _tolist(self.target),
            "up": _tolist(self.up),
            "near": float(_tolist(self.near)),
            "far": float(_tolist(self.far)),
            "width": int(self.width),
            "height": int(self.height),
        }


class PerspectiveCamera(AbstractCamera):
    """gluPerspective(fov_y in degrees, width / height, near, far)."""

    fov_y: Float[Leaf, ""]
    projection: ClassVar[str] = "perspective"

    def projection_matrix(self, xp=jnp) -> Float[Leaf, "4 4"]:
        return perspective(self.fov_y, self.width / self.height, self.near, self.far, xp)

    def eye_direction(self, p: Vec3) -> Vec3:
        return normalize(sub(p, unstack(jnp.asarray(self.eye))))[0]

    def to_dict(self) -> dict:
        d = self._common_dict()
        d["fov_y"] = float(_tolist(self.fov_y))
        return d


class OrthographicCamera(AbstractCamera):
    """glOrtho with a view volume `height_world` high and `height_world * width /
    height` wide, centred on the view axis; e is the view direction everywhere."""

    height_world: Float[Leaf, ""]
    projection: ClassVar[str] = "orthographic"

    def projection_matrix(self, xp=jnp) -> Float[Leaf, "4 4"]:
        return orthographic(self.height_world, self.width / self.height, self.near, self.far, xp)

    def eye_direction(self, p: Vec3) -> Vec3:
        return self.view_direction()

    def to_dict(self) -> dict:
        d = self._common_dict()
        d["projection"] = "orthographic"
        d["height_world"] = float(_tolist(self.height_world))
        return d


# The matrices, written once for JAX (differentiable) and numpy (the host side of
# the GLSL reference and the Mitsuba bridge): `xp` is `jax.numpy` or `numpy`.


def _unit(v, xp):
    sq = xp.sum(v * v)
    return xp.where(sq > 0, v / xp.sqrt(xp.where(sq > 0, sq, 1)), 0)


def look_at(
    eye: Float[ArrayLike, "3"], target: Float[ArrayLike, "3"], up: Float[ArrayLike, "3"], xp=jnp
) -> Float[Leaf, "4 4"]:
    """The view matrix of gluLookAt."""
    eye, target, up = (xp.asarray(x) for x in (eye, target, up))
    f = _unit(target - eye, xp)
    s = _unit(xp.cross(f, up), xp)
    u = xp.cross(s, f)
    rot = xp.stack([s, u, -f])
    top = xp.concatenate([rot, (-rot @ eye)[:, None]], axis=1)
    return xp.concatenate([top, xp.asarray([[0, 0, 0, 1]], rot.dtype)], axis=0)


def perspective(
    fov_y: Float[ArrayLike, ""], aspect: Float[ArrayLike, ""], near: Float[ArrayLike, ""], far: Float[ArrayLike, ""], xp=jnp
) -> Float[Leaf, "4 4"]:
    """The projection matrix of gluPerspective (fov_y in degrees)."""
    f = 1 / xp.tan(xp.deg2rad(xp.asarray(fov_y)) / 2)
    z = xp.zeros_like(f)
    one = xp.ones_like(f)
    return xp.stack(
        [
            xp.stack([f / aspect, z, z, z]),
            xp.stack([z, f, z, z]),
            xp.stack([z, z, (far + near) / (near - far) * one, 2 * far * near / (near - far) * one]),
            xp.stack([z, z, -one, z]),
        ]
    )


def orthographic(
    height_world: Float[ArrayLike, ""],
    aspect: Float[ArrayLike, ""],
    near: Float[ArrayLike, ""],
    far: Float[ArrayLike, ""],
    xp=jnp,
) -> Float[Leaf, "4 4"]:
    """glOrtho(-w/2, w/2, -h/2, h/2, near, far) with h = height_world, w = h * aspect."""
    h = xp.asarray(height_world)
    z = xp.zeros_like(h)
    one = xp.ones_like(h)
    return xp.stack(
        [
            xp.stack([2 / (h * aspect), z, z, z]),
            xp.stack([z, 2 / h, z, z]),
            xp.stack([z, z, -2 / (far - near) * one, -(far + near) / (far - near) * one]),
            xp.stack([z, z, z, one]),
        ]
    )


# -- lights -------------------------------------------------------------------------


class AbstractLight(eqx.Module):
    """A light with ambient, diffuse and specular RGB colours.

    Subclasses say where light comes from (`incident`) and how the scene file
    spells them (`to_dict`); the backends translate them with their own
    functions (`phongfit.gl`, `phongfit.mitsuba`). `group_key` (static) tells
    which lights can be stacked and shaded in one loop.
    """

    L_a: eqx.AbstractVar[Float[Leaf, "3"]]
    L_d: eqx.AbstractVar[Float[Leaf, "3"]]
    L_s: eqx.AbstractVar[Float[Leaf, "3"]]
    kind: ClassVar[str]

    def incident(self, p: Vec3):
        """`(l, inv_att)` at world points `p`: the unit direction from the light to
        each point, and the inverse attenuation (None where there is none)."""
        raise NotImplementedError

    @property
    def group_key(self) -> tuple:
        return (type(self),)

    def _colours(self) -> dict:
        return {k: _tolist(getattr(self, k)) for k in ("L_a", "L_d", "L_s")}


class PointLight(AbstractLight):
    """A point light at `position`; `attenuation = (k_c, k_l, k_q)` divides the
    diffuse and specular terms by `k_c + k_l d + k_q d^2`. `attenuated` is static:
    when False the division is not computed at all (the default (1, 0, 0))."""

    position: Float[Leaf, "3"]
    L_a: Float[Leaf, "3"]
    L_d: Float[Leaf, "3"]
    L_s: Float[Leaf, "3"]
    attenuation: Float[Leaf, "3"]
    attenuated: bool = eqx.field(static=True, default=True)
    kind: ClassVar[str] = "point"

    def incident(self, p: Vec3):
        l, sq = normalize(sub(p, unstack(jnp.asarray(self.position))))
        if not self.attenuated:
            return l, None
        d = sqrt_of_square(sq)
        k = jnp.asarray(self.attenuation)
        denom = k[0] + k[1] * d + k[2] * d * d
        # A light exactly on the surface with k_c = 0: no direction, and neither
        # term; 0 rather than 0 * inf.
        ok = denom > 0
        return l, jnp.where(ok, 1 / jnp.where(ok, denom, 1), 0)

    @property
    def group_key(self) -> tuple:
        return (type(self), self.attenuated)

    def to_dict(self) -> dict:
        return {"type": "point", "position": _tolist(self.position), **self._colours(),
                "attenuation": _tolist(self.attenuation)}


class DirectionalLight(AbstractLight):
    """A light at infinity; `direction` is the way the light travels."""

    direction: Float[Leaf, "3"]
    L_a: Float[Leaf, "3"]
    L_d: Float[Leaf, "3"]
    L_s: Float[Leaf, "3"]
    kind: ClassVar[str] = "directional"

    def incident(self, p: Vec3):
        # The same direction at every point: three scalars, no per-point vector.
        return normalize(unstack(jnp.asarray(self.direction)))[0], None

    def to_dict(self) -> dict:
        return {"type": "directional", "direction": _tolist(self.direction), **self._colours()}


# -- material ----------------------------------------------------------------------


class Material(eqx.Module):
    """Phong material. Each `rho` is a scalar or an RGB triple (shape `()` or `(3,)`),
    `shininess` a scalar; any of the four may instead be a `Texture` (1 or 3
    channels for a `rho`, 1 for `shininess`), looked up at the mesh's texture
    coordinates (docs/textures.md: `pf.render` samples them, `pf.fit` refuses them for now). On
    normal-map geometry `rho_d` and `rho_s` may also be maps, `(H, W)` or `(H, W, 3)`,
    and `shininess` an `(H, W)` map (top row first, one value per pixel of the
    normal map).

    `bsdf` (static, optional) names a Mitsuba BSDF for physically based targets:
    only the Mitsuba backend reads it."""

    rho_a: Coefficient | Texture
    rho_d: MapCoefficient | Texture
    # Maps' sizes named apart, so that a mismatch reaches check_material_maps's one line.
    rho_s: Coefficient | Float[Leaf, "Hs Ws"] | Float[Leaf, "Hs Ws 3"] | Texture
    shininess: Float[Leaf, ""] | Float[Leaf, "Hn Wn"] | Texture
    bsdf_json: str | None = eqx.field(static=True, default=None)

    @property
    def bsdf(self) -> dict | None:
        return None if self.bsdf_json is None else json.loads(self.bsdf_json)

    @property
    def textures(self) -> dict:
        """The parameters that are textures: `{name: Texture}` (empty when none)."""
        return {k: v for k in MATERIAL_PARAMETERS if isinstance(v := getattr(self, k), Texture)}

    def to_dict(self, *, texture_objects: bool = False) -> dict:
        """The scene file's `material` dict; with `texture_objects`, a texture stays
        the `Texture` object (which `Scene.replace` passes on instead of its texels)."""
        d = {}
        for k in MATERIAL_PARAMETERS:
            v = getattr(self, k)
            d[k] = (v if texture_objects else v.to_dict()) if isinstance(v, Texture) else _tolist(v)
        if self.bsdf_json is not None:
            d["bsdf"] = json.loads(self.bsdf_json)
        return d


MATERIAL_PARAMETERS = ("rho_a", "rho_d", "rho_s", "shininess")


def check_material_textures(material: Material, geometry) -> None:
    """A textured material needs a mesh with texture coordinates."""
    textures = material.textures
    if not textures:
        return
    name = next(iter(textures))
    if not isinstance(geometry, Mesh):
        fail(f"material.{name}", "a texture needs a mesh with texture coordinates, not normal-map geometry")
    if geometry.uv is None:
        fail(f"material.{name}", "a texture needs texture coordinates: the mesh has no uv (OBJ vt, PLY u v, or a builtin uv_sphere, plane, torus)")


# -- what a scene of these parts needs ----------------------------------------------


def check_pixel_shading(shading, field: str = "shading") -> str:
    """The schemes a per-pixel geometry (a normal map) can take: "phong" only."""
    if check_shading(shading, field) != "phong":
        fail(field, f"{_show(shading)} needs vertices; a normal-map geometry renders and fits with \"phong\" only")
    return shading


def check_normal_map_scene(geometry: NormalMap, camera, shading: str, supersample: int) -> None:
    """What a normal-map scene needs: an orthographic camera of the map's size,
    per-pixel shading and one sample per pixel."""
    if not isinstance(camera, OrthographicCamera):
        fail("camera.projection", 'a normal-map geometry needs an orthographic camera ("projection": "orthographic")')
    if geometry.resolution != (camera.height, camera.width):
        h, w = geometry.resolution
        fail("normal_map", f"a {w} x {h} normal map for a {camera.width} x {camera.height} camera (one normal per pixel)")
    check_pixel_shading(shading)
    if supersample != 1:
        fail("supersample", "a normal map has one normal per pixel: supersample must be 1")


def check_material_maps(material, geometry) -> None:
    """A map-valued `rho_d` or `rho_s` (ndim >= 2: `(H, W)` or `(H, W, 3)`) or
    `shininess` (`(H, W)`, every value > 0) needs normal-map geometry of its size."""
    for name in ("rho_d", "rho_s", "shininess"):
        value = getattr(material, name)
        if isinstance(value, Texture):
            continue  # a UV texture: check_material_textures
        shape = np.shape(value)
        if len(shape) < 2:
            continue
        if not isinstance(geometry, NormalMap):
            fail(f"material.{name}", "a map (one value per pixel) needs normal-map geometry")
        h, w = geometry.resolution
        if name == "shininess":
            if shape != (h, w):
                fail("material.shininess", f"a map of shape {shape} for a {w} x {h} normal map (expected ({h}, {w}))")
            if isinstance(value, np.ndarray) and not np.all(value > 0):
                fail("material.shininess", "a map value is not > 0")
        elif shape[:2] != (h, w) or len(shape) > 3 or (len(shape) == 3 and shape[2] != 3):
            fail(f"material.{name}", f"a map of shape {shape} for a {w} x {h} normal map (expected ({h}, {w}) or ({h}, {w}, 3))")


__all__ = [
    "Mesh",
    "NormalMap",
    "Material",
    "Texture",
    "AbstractLight",
    "PointLight",
    "DirectionalLight",
    "AbstractCamera",
    "PerspectiveCamera",
    "OrthographicCamera",
    "SceneError",
]
