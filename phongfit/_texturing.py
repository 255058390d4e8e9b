r"""Textured materials in the renderer: where each scheme evaluates a texture.

A material parameter is a value or a UV `Texture`; either is *evaluated at* a
place (`evaluate`: a value broadcasts, a texture is sampled with `GL_LINEAR`),
so a texture is a shape, not a branch. The classic OpenGL answer, which the GLSL
reference (phongfit/shaders) follows line for line:

- The **lighting factors** are computed where the scheme always computes them
  (`_schemes`: the vertices for Gouraud, the samples for Phong, the provoking
  vertex for flat): per term, the material's reflectance left out,
  $A = \sum L_a$, $D = \sum L_d \max(-n\cdot l, 0)\,\text{att}$,
  $S = \sum L_s \max(-r\cdot e, 0)^s\,\text{att}$ (`_shading.term_factors`).
  The parameters that change the factors themselves are evaluated there too:
  `shininess` at the points' texture coordinates, and the mesh's tangent-space
  normal map, which turns the normal into
  $\operatorname{normalize}(m_x t + m_y b + m_z n)$ with $b = w\,(n \times t)$
  and $m$ the map's texel (`perturb`).
- The untextured terms are multiplied in at the points (their sum is `base`), and
  the factors of the textured reflectances travel to the samples as varyings do
  (`to_pixels`: perspective-correct for Gouraud, identity for Phong, the face's
  value for flat).
- At each sample (fragment), the texture coordinates are interpolated
  perspective-correctly and each textured reflectance is sampled and multiplied
  in: $L_f = \text{base} + \rho_a(uv) A + \rho_d(uv) D + \rho_s(uv) S$ over the
  textured ones. The image is linear in the texels of $\rho_a, \rho_d, \rho_s$,
  with the weights `_texture.taps` gives times the factors (`fragment_terms`):
  what a fitter of texels needs.

A term that `components` leaves out is not computed, and neither is its texture's
lookup. `flat_face` takes textured reflectances and shininess (at the provoking
vertex), but not a normal map: its geometric normal has no tangent frame.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._numerics import normalize
from ._prepare import Points
from ._scene import SceneError
from ._schemes import MeshRaster, ShadingPoints
from ._shading import term_factors
from ._texture import Texture, sample_at, sample_channels, sample_quads

FLAT_FACE_NORMAL_MAP = 'mesh.normal_map: the "flat_face" scheme has no tangent frame for a normal map; use "flat", "gouraud" or "phong"'

#: The term each reflectance multiplies.
TERMS = {"rho_a": "ambient", "rho_d": "diffuse", "rho_s": "specular"}


def evaluate(parameter, uv):
    """A material parameter at texture coordinates `uv` (`(u, v)`, arrays of one
    shape): a value as it is (it broadcasts), a texture sampled, `uv`'s shape plus
    `(C,)`."""
    if not isinstance(parameter, Texture):
        return parameter
    return sample_at(parameter, *uv)


def is_textured(material, raster) -> bool:
    """Whether a frame's material or geometry has a texture (static: the pytree's
    structure says it)."""
    return bool(material.textures) or getattr(raster, "normal_map", None) is not None


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def perturb(n, tangent, uv, normal_map, quads=None):
    """The normal-mapped normal at points with unit normal `n`, tangent frame
    `tangent = (t, w)` and texture coordinates `uv`: the map's texel $m$ taken from
    the tangent frame $(t, b = w (n \\times t), n)$ to world space, made unit.
    `quads`: the map's `quad_table` when the source keeps one (the same values,
    one gather per point instead of four)."""
    t, w = tangent
    if quads is None:
        m = sample_channels(normal_map, *uv)
    else:
        out = sample_quads(normal_map, *uv, quads)
        m = tuple(out[..., k] for k in range(out.shape[-1]))
    b = tuple(w * c for c in cross(n, t))
    return normalize(tuple(m[0] * t[c] + m[1] * b[c] + m[2] * n[c] for c in range(3)))[0]


class FragmentTerms(NamedTuple):
    """A textured frame at its samples (bottom row first), before the textures of the
    reflectances are sampled: `base` (H, W, 3), the untextured terms; `factors`,
    `{name: factor}` for each textured reflectance whose term is asked for, the
    lighting factor it multiplies ((H, W, 3), or (3,) for `rho_a`); `uv`, the
    samples' texture coordinates (None when no reflectance is textured)."""

    base: object
    factors: dict
    uv: tuple | None


def fragment_terms(frame, at=None) -> FragmentTerms:
    """The lighting factors of a textured frame at its samples (see the module
    docstring); `at`: the frame's points (default `frame.points()`; `shade` passes
    one band of rows at a time)."""
    spec, dtype = frame.spec, frame.dtype
    comps = spec.components
    groups, material = frame.light_groups, frame.material
    at = frame.points() if at is None else at
    pts, raster = at.points, at.raster
    lit = bool(groups) and ("diffuse" in comps or "specular" in comps)
    n = pts.n
    if getattr(raster, "normal_map", None) is not None and lit:
        if spec.shading == "flat_face":
            raise SceneError(FLAT_FACE_NORMAL_MAP)
        n = perturb(n, pts.tangent, pts.uv, raster.normal_map, getattr(raster, "normal_quads", None))
    s = material.shininess
    if isinstance(s, Texture) and "specular" in comps:
        s = evaluate(s, pts.uv)[..., 0]
    e = frame.camera.eye_direction(pts.p) if "specular" in comps and lit else None
    factors = term_factors(pts.p, n, e, groups, s, comps, spec.specular_gate, dtype)
    shape = pts.shape
    textured = [k for k, term in TERMS.items() if isinstance(getattr(material, k), Texture) and term in comps]
    base = jnp.zeros(shape + (3,), dtype)
    for k, term in TERMS.items():
        if term in comps and k not in textured:
            base = base + jnp.broadcast_to(getattr(material, k), (3,)).astype(dtype) * factors[term]
    varying = [k for k in textured if k != "rho_a"]
    pix = at.to_pixels(jnp.concatenate([base, *(factors[TERMS[k]] for k in varying)], -1))
    out = {k: pix[..., 3 * (i + 1) : 3 * (i + 2)] for i, k in enumerate(varying)}
    if "rho_a" in textured:
        out["rho_a"] = factors["ambient"]
    uv = at.recipe.fragment_uv(raster, pts) if textured else None
    return FragmentTerms(pix[..., :3], {k: out[k] for k in textured}, uv)


#: Rows of samples whose normal-mapped normals a Phong frame computes at a time (`shade`).
BAND_ROWS = 64


def shade(frame, channels: int = 4):
    """L_f of a textured frame at its samples: `(H, W, channels)` (RGB, then zeros).

    A normal-mapped mesh under the per-pixel scheme (Phong) computes its shading
    points, the perturbed normals included, in bands of `BAND_ROWS` rows (one
    `lax.map` over the bands, `_banded_points`), then shades the whole image as an
    unmapped frame does: the same arithmetic per sample, so the same image bit for
    bit, but the perturbation's many per-pixel arrays stay in the cache
    (docs/performance.md, "Textured frames")."""
    model, camera = frame.view_layout.unpack(frame.view)
    raster = frame.source.raster(model, camera, frame.spec, frame.vis)
    recipe = raster.scheme(frame.spec.shading)
    banded = isinstance(raster, MeshRaster) and recipe.name == "phong" and raster.normal_map is not None
    if banded and raster.resolution[0] > BAND_ROWS:
        at = _banded_points(frame, raster, recipe)
    else:
        at = Points(recipe.points(raster), recipe, raster)
    return _shade_at(frame, at, channels)


def _banded_points(frame, raster, recipe) -> Points:
    """The Phong points of a normal-mapped mesh with the normals already perturbed,
    computed `BAND_ROWS` rows at a time, and a raster without the normal map (so that
    `fragment_terms` does not perturb them again)."""
    rows, cols = raster.resolution
    comps = frame.spec.components
    lit = bool(frame.light_groups) and ("diffuse" in comps or "specular" in comps)
    bands = -(-rows // BAND_ROWS)
    # the last band padded with uncovered rows (tri_id -1), cut off after
    tri = jnp.pad(raster.tri_id, ((0, bands * BAND_ROWS - rows), (0, 0)), constant_values=-1)
    tri = tri.reshape(bands, BAND_ROWS, cols)
    row0 = jnp.arange(bands, dtype=jnp.int32) * BAND_ROWS

    def one(args):
        band = raster.band(*args)
        pts = recipe.points(band)
        n = perturb(pts.n, pts.tangent, pts.uv, band.normal_map, band.normal_quads) if lit else pts.n
        return (*pts.p, *n, *pts.uv)

    out = [x.reshape(bands * BAND_ROWS, cols)[:rows] for x in jax.lax.map(one, (tri, row0))]
    pts = ShadingPoints(tuple(out[:3]), tuple(out[3:6]), tuple(out[6:8]))
    unmapped = MeshRaster(raster.geom, raster.faces, raster.tri_id, raster.provoking_vertex, raster.uv)
    return Points(pts, recipe, unmapped)


def _shade_at(frame, at, channels):
    terms = fragment_terms(frame, at)
    material = frame.material
    out = terms.base
    for k, factor in terms.factors.items():
        out = out + evaluate(getattr(material, k), terms.uv).astype(out.dtype) * factor
    if channels > 3:
        out = jnp.concatenate([out, jnp.zeros(out.shape[:-1] + (channels - 3,), out.dtype)], -1)
    return out


__all__ = ["FLAT_FACE_NORMAL_MAP", "FragmentTerms", "TERMS", "evaluate", "fragment_terms", "is_textured", "perturb", "shade"]
