"""The three shading schemes as short recipes over the pipeline stages, and `render`.

    transform -> rasterize -> interpolate -> shade -> image

They differ only in *where* L_f is evaluated: per vertex then interpolated
(Gouraud), per pixel after interpolating position and normal (Phong), or per face
at the provoking vertex (flat, GLSL `flat`). The scene's structure (shading,
components, light types, attenuation on or off) is static: a term nobody asked
for is not traced at all; values (camera, lights, material) are traced, so new
values never recompile.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._geometry import face_normals, to_clip, view_projection, world_normals, world_positions
from ._raster import (
    Fragments,
    capacity_for,
    fragment_count,
    gather_faces,
    interpolate,
    barycentrics,
    barycentrics3,
    interpolate3,
    visibility,
)
from ._scene import COMPONENTS, SHADINGS, Scene, SceneError
from ._shading import _shade_channels, shade
from ._misc import safe_normalize, safe_normalize3


def float_dtype():
    """The float dtype JAX runs in: float64 under jax_enable_x64, else float32."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def to_jax(tree, dtype=None):
    """Numpy leaves to JAX arrays: floats in `dtype` (default: JAX's), ints int32."""
    dtype = dtype or float_dtype()

    def conv(x):
        if isinstance(x, jax.core.Tracer):
            return x
        if isinstance(x, jax.Array) and not x.weak_type and x.dtype in (dtype, jnp.int32):
            return x  # already converted (the per-frame cost of a converted scene)
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        if jnp.issubdtype(x.dtype, jnp.integer):
            return x.astype(jnp.int32)
        return x

    return jax.tree_util.tree_map(conv, tree)


class Geometry(eqx.Module):
    """World-space positions and unit normals, and clip-space positions."""

    pos_world: jax.Array
    n_world: jax.Array
    pos_clip: jax.Array


def transform(scene: Scene) -> Geometry:
    """Model and view-projection transforms of the scene's mesh."""
    mesh = scene.mesh
    pos_world = world_positions(scene.model, mesh.positions)
    n_world = world_normals(scene.model, mesh.normals)
    pos_clip = to_clip(view_projection(scene.camera), pos_world)
    return Geometry(pos_world, n_world, pos_clip)


def shade_fragments(
    scene: Scene,
    geom: Geometry,
    frags: Fragments,
    shading: str,
    components: tuple,
):
    """Shade rasterized fragments with one of the three schemes; (H, W, 3), bottom row first."""
    faces = scene.mesh.faces
    eye = scene.camera.eye
    opts = dict(components=components, specular_gate=scene.specular_gate)
    if components == ("ambient",):
        # The ambient term needs no geometry at all.
        colour = shade(jnp.zeros((1, 3), eye.dtype), jnp.zeros((1, 3), eye.dtype), eye, scene.lights, scene.material, **opts)
        return jnp.where(frags.mask[..., None], colour[0], 0)
    if shading == "gouraud":
        c_v = shade(geom.pos_world, geom.n_world, eye, scene.lights, scene.material, **opts)
        return interpolate(c_v, frags, faces, mode="smooth")
    if shading == "phong":
        p = interpolate(geom.pos_world, frags, faces, mode="smooth")
        n = safe_normalize(interpolate(geom.n_world, frags, faces, mode="smooth"))
        c = shade(p, n, eye, scene.lights, scene.material, **opts)
        return jnp.where(frags.mask[..., None], c, 0)
    if shading in ("flat", "flat_face"):
        k = 2 if scene.provoking_vertex == "last" else 0
        v = faces[:, k]
        p = geom.pos_world[v]
        if shading == "flat":
            n = geom.n_world[v]
        else:
            n = face_normals(geom.pos_world, faces)
        c_f = shade(p, n, eye, scene.lights, scene.material, **opts)
        return gather_faces(c_f, frags)
    raise SceneError(f"shading: unknown value {shading!r} (expected one of: {', '.join(SHADINGS)})")


def _check_options(shading, components):
    if shading not in SHADINGS:
        raise SceneError(f"shading: unknown value {shading!r} (expected one of: {', '.join(SHADINGS)})")
    if isinstance(components, str):
        components = (components,)
    components = tuple(components)
    if not components:
        raise SceneError("components: expected a non-empty list of: " + ", ".join(COMPONENTS))
    for c in components:
        if c not in COMPONENTS:
            raise SceneError(f"components: unknown value {c!r} (expected one of: {', '.join(COMPONENTS)})")
    return tuple(c for c in COMPONENTS if c in components)


def _is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _raster_size(scene: Scene):
    k = scene.supersample
    return scene.camera.height * k, scene.camera.width * k


def scene_capacity(scene: Scene) -> int:
    """The fragment capacity `render` needs at the scene's camera (pass it as
    `capacity=` when the camera, model or mesh is traced)."""
    scene = to_jax(scene)
    geom = transform(scene)
    return capacity_for(fragment_count(geom.pos_clip, scene.mesh.faces, _raster_size(scene)))


@eqx.filter_jit
def _clip_jit(mesh, model, camera):
    """Clip-space positions (`transform`'s), from only the leaves they depend on."""
    return to_clip(view_projection(camera), world_positions(model, mesh.positions))


def render(
    scene: Scene,
    *,
    shading: str | None = None,
    components=None,
    capacity: int | None = None,
    dtype=None,
) -> jax.Array:
    """Render a scene: `(H, W, 4)`, linear RGB and coverage alpha, top row first.

    **Arguments:**

    - `scene`: a `Scene` (its leaves may be traced: `render` is differentiable in
      the camera, lights, material, model matrix and vertex positions).
    - `shading`, `components`: override the scene's.
    - `capacity`: fragment capacity (see `scene_capacity`); needed only when the
      camera, model matrix or mesh is traced.
    - `dtype`: float dtype (default: JAX's, float32 unless jax_enable_x64).

    Compiled once per mesh size, resolution and set of options.
    """
    shading = scene.shading if shading is None else shading
    components = _check_options(shading, scene.components if components is None else components)
    scene = to_jax(scene, dtype)
    if _is_traced((scene.mesh.positions, scene.mesh.faces, scene.model, scene.camera)):
        if capacity is None:
            raise ValueError(
                "render: the camera, model matrix or mesh is traced, so the fragment count "
                "cannot be taken here; pass capacity=phongfit.scene_capacity(scene) (computed "
                "outside the trace)"
            )
        tri_id = None  # rasterized inside the trace
    else:
        h, w = _raster_size(scene)
        tri_id = visibility(_clip_jit(scene.mesh, scene.model, scene.camera), scene.mesh.faces, (h, w), capacity=capacity)
        capacity = 0
    return _render(scene, shading, components, capacity_for(capacity) if capacity else 0, tri_id)


@eqx.filter_jit
def _render_jit(arrays, static, shading, components, capacity, tri_id):
    scene = Scene(**arrays, **static)
    return _render_impl(scene, shading, components, capacity, tri_id)


def _static(scene):
    return dict(
        shading=scene.shading,
        components=scene.components,
        specular_gate=scene.specular_gate,
        provoking_vertex=scene.provoking_vertex,
        supersample=scene.supersample,
        source="",
        base_dir="",
    )


def _render(scene, shading, components, capacity, tri_id):
    arrays = {k: getattr(scene, k) for k in ("mesh", "model", "camera", "lights", "material", "background")}
    return _render_jit(arrays, _static(scene), shading, components, capacity, tri_id)


def _render_impl(scene: Scene, shading, components, capacity, tri_id):
    h, w = _raster_size(scene)
    geom = transform(scene)
    if tri_id is None:
        tri_id = visibility(geom.pos_clip, scene.mesh.faces, (h, w), capacity=capacity)
    covered = tri_id >= 0
    # The image's four channels at once: RGB and alpha (the colour computed with
    # a fourth channel of 0, then replaced by the coverage).
    bg = jnp.concatenate([scene.background, jnp.zeros(1, scene.background.dtype)])
    if shading == "phong" and components != ("ambient",):
        rgba = _phong_channels(scene, geom, tri_id, components)
    elif shading == "gouraud" and components != ("ambient",):
        rgba = _gouraud_channels(scene, geom, tri_id, components)
    else:
        bary, depth = barycentrics(geom.pos_clip, scene.mesh.faces, tri_id, w, h)
        frags = Fragments(tri_id, bary, depth)
        rgb = shade_fragments(scene, geom, frags, shading, components)
        rgba = jnp.concatenate([rgb, jnp.zeros_like(rgb[..., :1])], -1)
    is_alpha = jnp.arange(4) == 3
    img = jnp.where(is_alpha, covered[..., None].astype(rgba.dtype), jnp.where(covered[..., None], rgba, bg))
    k = scene.supersample
    if k > 1:
        img = img.reshape(h // k, k, w // k, k, 4).mean(axis=(1, 3))
    return jnp.flipud(img)


def _phong_channels(scene: Scene, geom: Geometry, tri_id, components):
    """`shade_fragments` for the Phong scheme, with a fourth channel of 0: (H, W, 4).

    Every vector is held as three (H, W) arrays (barycentrics, position, normal,
    light and eye directions), read from one per-face table; only the final
    combination with the colours has a minor axis.
    """
    h, w = tri_id.shape
    covered = tri_id >= 0
    bary, _, (p_rows, n_rows) = barycentrics3(
        geom.pos_clip, scene.mesh.faces, tri_id, w, h, attrs=(geom.pos_world, geom.n_world)
    )
    p = interpolate3(bary, p_rows, covered)
    n, _ = safe_normalize3(interpolate3(bary, n_rows, covered))
    return _shade_channels(
        p, n, scene.camera.eye, scene.lights, scene.material, components, scene.specular_gate, (h, w), pad=1
    )


def _gouraud_channels(scene: Scene, geom: Geometry, tri_id, components):
    """`shade_fragments` for the Gouraud scheme, with a fourth channel of 0: (H, W, 4);
    the vertex colours are read from the same per-face table as the barycentrics."""
    h, w = tri_id.shape
    c_v = shade(
        geom.pos_world, geom.n_world, scene.camera.eye, scene.lights, scene.material, components, scene.specular_gate
    )
    bary, _, (c_rows,) = barycentrics3(geom.pos_clip, scene.mesh.faces, tri_id, w, h, attrs=(c_v,))
    rgb = interpolate3(bary, c_rows, tri_id >= 0)
    return jnp.stack([*rgb, jnp.zeros_like(rgb[0])], -1)


__all__ = ["render", "transform", "shade_fragments", "scene_capacity", "Geometry", "to_jax", "float_dtype"]
