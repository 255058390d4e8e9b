"""`render`: prepare -> shading points -> shade -> to pixels -> image.

    prepare (`_prepare`: source, visibility) -> frame.points() -> shade_points -> to_pixels -> compose

The geometry is a source (`_sources`: a mesh, rasterized, or a normal map, one
point per pixel); its raster says which scheme's recipe (`_schemes`) applies.

The scene's structure (shading, components, light types, attenuation on or off,
the camera's projection, supersampling, the mesh and image sizes) is static: a
term nobody asked for is not traced at all; values (camera, lights, material,
model matrix, vertices) are traced, so new values never recompile.

A call on a concrete scene runs two compiled programs: the visibility pass
(`prepare`, compiled under `jax.enable_x64` so that it has float64 and int64
whatever the image's dtype) and `render_program`, the shading and the image. The
scene's small leaves travel as two packed arrays and the mesh's arrays are
converted once per mesh object, so the Python work per call stays small. A call
inside the user's `jit`/`grad` is traced inline.
"""

import warnings

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._geometry import Geometry, transform
from ._prepare import Frame, FrameProgram, RenderSpec, float_dtype, is_traced, prepare, to_jax
from ._scene_io import Scene
from ._shading import shade_points
from ._texturing import is_textured
from ._texturing import shade as shade_textured


def image(frame: Frame) -> Float[Array, "H W 4"]:
    """The image of a prepared scene, top row first."""
    spec = frame.spec
    dtype = frame.dtype
    light_groups, material = frame.light_groups, frame.material
    lit = bool(light_groups) and ("diffuse" in spec.components or "specular" in spec.components)
    if is_textured(material, frame.source):
        rgba = shade_textured(frame, 4)  # textures sampled at the fragments (`_texturing`)
    elif lit:
        at = frame.points()
        pts = at.points
        e = frame.camera.eye_direction(pts.p) if "specular" in spec.components else None
        values = shade_points(pts.p, pts.n, e, light_groups, material, spec.components, spec.specular_gate, dtype, 4)
        rgba = at.to_pixels(values)
    else:
        # The ambient term (or nothing) needs no shading point at all.
        zero = (jnp.zeros((), dtype),) * 3
        rgba = shade_points(zero, zero, None, light_groups, material, spec.components, dtype=dtype, channels=4)
    return compose(frame, rgba)


def compose(frame: Frame, rgba) -> Float[Array, "H W 4"]:
    """The shaded samples over the background, the coverage as alpha, averaged over
    the supersamples, top row first (the last stage of `image`)."""
    k = frame.spec.supersample
    dtype = frame.dtype
    covered = frame.covered
    bg = jnp.concatenate([jnp.asarray(frame.background, dtype), jnp.zeros(1, dtype)])
    is_alpha = jnp.arange(4) == 3
    img = jnp.where(is_alpha, covered[..., None].astype(dtype), jnp.where(covered[..., None], rgba, bg))
    if k > 1:
        h, w = covered.shape
        img = img.reshape(h // k, k, w // k, k, 4).mean(axis=(1, 3))
    return jnp.flipud(img)


#: `image` of a concrete frame: one compiled program per mesh size, resolution and
#: set of options (the frame's static parts).
# XLA's default emitters: a frame of 81,920 triangles ran 1.47x slower with the
# classic ones (docs/latency.md, "Compile options"); a fit's programs use those.
render_program = FrameProgram(image, xla_defaults=True)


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
    if capacity is not None:
        warnings.warn("render: capacity is no longer needed and is ignored", DeprecationWarning, stacklevel=2)
    # (a first frame's image program compiles while its visibility pass does)
    frame = prepare(scene, shading=shading, components=components, dtype=dtype, ahead=render_program)
    return image(frame) if is_traced(frame) else render_program(frame)


__all__ = ["render", "image", "compose", "transform", "to_jax", "float_dtype", "RenderSpec", "Geometry"]
