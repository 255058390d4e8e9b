"""`render`: shading points -> shade -> to pixels -> image.

    source.visibility -> source.raster -> scheme.points -> shade_points -> scheme.to_pixels -> compose

The geometry is a source (`_sources`: a mesh, rasterized, or a normal map, one
point per pixel); its raster says which scheme's recipe (`_schemes`) applies.

The scene's structure (shading, components, light types, attenuation on or off,
the camera's projection, supersampling, the mesh and image sizes) is static: a
term nobody asked for is not traced at all; values (camera, lights, material,
model matrix, vertices) are traced, so new values never recompile.

A call on a concrete scene is one compiled program (visibility, shading and the
image, compiled under `jax.enable_x64` so that the visibility pass has float64
and int64 whatever the image's dtype). The scene's small leaves travel as one
packed array and the mesh's arrays are converted once per mesh object, so the
Python work per call stays small. A call inside the user's `jit`/`grad` is
traced inline.
"""

import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._cache import program
from ._geometry import Geometry, transform
from ._raster import _visibility64
from ._scene import SceneError, check_components, check_shading
from ._scene_io import Scene
from ._schemes import MeshRaster
from ._shading import group_lights, raster_order_material, shade_points
from ._sources import AbstractSource, MeshSource, _clip64, scene_visibility, source_of


def float_dtype():
    """The float dtype JAX runs in: float64 under jax_enable_x64, else float32."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def check_dtype(dtype, field: str = "dtype") -> np.dtype:
    """float32 or float64 (default: JAX's); float64 needs jax_enable_x64."""
    if dtype is None:
        return np.dtype(float_dtype())
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise SceneError(f"{field}: expected float32 or float64, got {dtype!r}") from None
    if dt not in (np.float32, np.float64):
        raise SceneError(f"{field}: expected float32 or float64, got {dt}")
    if dt == np.float64 and not jax.config.jax_enable_x64:
        raise SceneError(f"{field}: float64 needs jax_enable_x64 (jax.config.update('jax_enable_x64', True))")
    return dt


def to_device(x, dtype):
    """A host array on the device, cast on the host first (floats to `dtype`, ints to
    int32): a transfer, not an eager JAX program per leaf."""
    a = np.asarray(x)
    if np.issubdtype(a.dtype, np.floating):
        a = a.astype(dtype, copy=False)
    elif np.issubdtype(a.dtype, np.integer):
        a = a.astype(np.int32, copy=False)
    return jax.device_put(a)


def to_jax(tree, dtype=None):
    """Numpy leaves to JAX arrays: floats in `dtype` (default: JAX's), ints int32."""
    dtype = check_dtype(dtype)

    def conv(x):
        if isinstance(x, jax.core.Tracer):  # kept traced, cast when asked for another float
            return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != dtype else x
        if isinstance(x, jax.Array):
            if not x.weak_type and x.dtype in (dtype, jnp.int32):
                return x  # already converted
            x = np.asarray(x)
        return to_device(x, dtype)

    return jax.tree_util.tree_map(conv, tree)


class RenderSpec(NamedTuple):
    """Everything static about a render: one compiled program per value."""

    shading: str
    components: tuple
    specular_gate: bool
    provoking_vertex: str
    supersample: int

    @classmethod
    def of(cls, scene: Scene, shading=None, components=None) -> "RenderSpec":
        return cls(
            check_shading(scene.shading if shading is None else shading),
            check_components(scene.components if components is None else components),
            scene.specular_gate,
            scene.provoking_vertex,
            scene.supersample,
        )


def scene_capacity(scene: Scene) -> int:  # pragma: no cover - kept for phongfit 0.1 scripts
    """phongfit 0.1's fragment capacity; `render` no longer needs one (returns 0)."""
    warnings.warn("scene_capacity: render no longer needs a capacity", DeprecationWarning, stacklevel=2)
    return 0


# -- the program --------------------------------------------------------------------


class Parts(eqx.Module):
    """The dynamic parts of a scene, as `render`'s program takes them: the
    geometry as a source (`_sources`: a mesh or a normal map) and the small leaves."""

    source: AbstractSource
    model: Array
    camera: eqx.Module
    light_groups: tuple  # the lights, stacked by type (`_shading.group_lights`)
    material: eqx.Module
    background: Array


def mesh_raster(parts: Parts, spec: RenderSpec, tri_id=None) -> MeshRaster:
    """The raster of `parts` (phongfit 0.2's name; any source: `parts.source.raster`)."""
    return parts.source.raster(parts.model, parts.camera, spec, tri_id)


def _image(parts: Parts, spec: RenderSpec, vis=None) -> Float[Array, "H W 4"]:
    """The image of `parts`, top row first (`vis`: the visibility, when known)."""
    k = spec.supersample
    cam = parts.camera
    h, w = cam.height * k, cam.width * k
    dtype = parts.source.dtype
    raster = parts.source.raster(parts.model, cam, spec, vis)
    recipe = raster.scheme(spec.shading)
    covered = raster.covered
    lit = bool(parts.light_groups) and ("diffuse" in spec.components or "specular" in spec.components)
    if lit:
        pts = recipe.points(raster)
        e = cam.eye_direction(pts.p) if "specular" in spec.components else None
        values = shade_points(
            pts.p, pts.n, e, parts.light_groups, parts.material, spec.components, spec.specular_gate, dtype, 4
        )
        rgba = recipe.to_pixels(values, raster)
    else:
        # The ambient term (or nothing) needs no shading point at all.
        zero = (jnp.zeros((), dtype),) * 3
        rgba = shade_points(zero, zero, None, parts.light_groups, parts.material, spec.components, dtype=dtype, channels=4)
    # The colour channels over the background, and the coverage as alpha.
    bg = jnp.concatenate([jnp.asarray(parts.background, dtype), jnp.zeros(1, dtype)])
    is_alpha = jnp.arange(4) == 3
    img = jnp.where(is_alpha, covered[..., None].astype(dtype), jnp.where(covered[..., None], rgba, bg))
    if k > 1:
        img = img.reshape(h // k, k, w // k, k, 4).mean(axis=(1, 3))
    return jnp.flipud(img)


def _pack(tree, dtype):
    """The float leaves of a small pytree as one flat host array, and how to unpack it."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    arrays = [np.asarray(x, dtype) for x in leaves]
    shapes = tuple(a.shape for a in arrays)
    flat = np.concatenate([a.ravel() for a in arrays]) if arrays else np.zeros(0, dtype)
    return flat, (treedef, shapes)


def _unpack(flat, layout):
    treedef, shapes = layout
    out, off = [], 0
    for shape in shapes:
        n = int(np.prod(shape, dtype=np.int64))
        out.append(flat[off : off + n].reshape(shape))
        off += n
    return jax.tree_util.tree_unflatten(treedef, out)


@program(static_argnames=("cam_layout", "resolution"))
def _visibility_packed(positions, faces, cam_flat, *, cam_layout, resolution):
    model, camera = _unpack(cam_flat, cam_layout)
    h, w = resolution
    return _visibility64(_clip64(positions, model, camera), faces, w, h)[0]


@program(static_argnames=("cam_layout", "layout", "spec"))
def _render_packed(source, cam_flat, flat, vis, *, cam_layout, layout, spec):
    model, camera = _unpack(cam_flat, cam_layout)
    light_groups, material, background = _unpack(flat, layout)
    return _image(Parts(source, model, camera, light_groups, material, background), spec, vis)


def scene_parts(scene: Scene, dtype) -> Parts:
    """The scene's dynamic parts in `dtype` (traced leaves are kept traced)."""
    xp = jnp if _is_traced(scene.lights) else np
    small = (scene.model, scene.camera, group_lights(scene.lights, xp), raster_order_material(scene.material), scene.background)
    return Parts(source_of(scene.mesh, dtype), *to_jax(small, dtype))


def device_mesh(mesh, dtype) -> tuple:
    """The mesh's positions, normals and faces as device arrays in `dtype`, made once
    per mesh object and dtype (a Mesh's numpy arrays are read-only)."""
    src = source_of(mesh, dtype)
    return src.positions, src.normals, src.faces


def _jax_dtype(tree):
    """The float dtype of a tree's JAX leaves (a converted or traced scene runs in
    its own dtype), or None when it has none (numpy leaves: JAX's default)."""
    dts = {x.dtype for x in jax.tree_util.tree_leaves(tree)
           if isinstance(x, (jax.Array, jax.core.Tracer)) and jnp.issubdtype(x.dtype, jnp.floating)}
    return dts.pop() if len(dts) == 1 else None


def _is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def render(
    scene: Scene,
    *,
    shading: str | None = None,
    components=None,
    dtype=None,
    capacity=None,
) -> Float[Array, "H W 4"]:
    """Render a scene: `(H, W, 4)`, linear RGB and coverage alpha, top row first.

    **Arguments:**

    - `scene`: a `Scene` (its leaves may be traced: `render` is differentiable in
      the camera, lights, material, model matrix and vertex positions).
    - `shading`, `components`: override the scene's.
    - `dtype`: float32 or float64 (default: the dtype of the scene's JAX leaves when
      it has some, as `to_jax` or a trace leaves them; else JAX's, float32 unless
      jax_enable_x64).
    - `capacity`: ignored (phongfit 0.1 needed it for traced cameras).

    **Returns:** the image, in `dtype`.

    Compiled once per mesh size, resolution and set of options: new values of the
    camera, the lights, the material or the vertices never recompile.
    """
    if not isinstance(scene, Scene):
        raise SceneError(f"scene: expected a phongfit Scene, got {type(scene).__name__}")
    if capacity is not None:
        warnings.warn("render: capacity is no longer needed and is ignored", DeprecationWarning, stacklevel=2)
    spec = RenderSpec.of(scene, shading, components)
    dt = check_dtype(dtype if dtype is not None else _jax_dtype(scene))
    small = (scene.model, scene.camera, scene.lights, scene.material, scene.background)
    if _is_traced((scene.mesh, small)):
        return _image(scene_parts(scene, dt), spec)
    source = source_of(scene.mesh, dt)
    cam_flat, cam_layout = _pack((scene.model, scene.camera), dt)
    flat, layout = _pack((group_lights(scene.lights, np), raster_order_material(scene.material), scene.background), dt)
    vis = _concrete_visibility(scene, source, cam_flat, cam_layout)
    return _render_packed(source, cam_flat, flat, vis, cam_layout=cam_layout, layout=layout, spec=spec)


def _concrete_visibility(scene, source, cam_flat, cam_layout):
    """The visibility of a concrete scene: a mesh's float64 pass (one program per
    mesh size, resolution and camera type), or a normal map's mask."""
    if not isinstance(source, MeshSource):
        return source.visibility(scene.model, scene.camera, None)
    k = scene.supersample
    resolution = (scene.camera.height * k, scene.camera.width * k)
    with jax.enable_x64(True):
        return _visibility_packed(source.positions, source.faces, cam_flat, cam_layout=cam_layout, resolution=resolution)


def visibility_of(scene: Scene, dtype) -> Array:
    """What covers every sample of a concrete scene, bottom row first: the program
    `render` runs first (a mesh's visible triangles, float64, whatever the shading
    options; a normal map's mask)."""
    source = source_of(scene.mesh, dtype)
    cam_flat, cam_layout = _pack((scene.model, scene.camera), dtype)
    return _concrete_visibility(scene, source, cam_flat, cam_layout)


__all__ = ["render", "transform", "scene_visibility", "to_jax", "float_dtype", "RenderSpec", "Geometry"]
