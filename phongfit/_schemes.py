"""The shading schemes: where each evaluates the model, and how values reach a pixel.

| scheme      | shading points                        | to a pixel                       |
|-------------|---------------------------------------|----------------------------------|
| `gouraud`   | the vertices                          | perspective-correct barycentrics |
| `phong`     | the pixel samples (interpolated p, n) | identity                         |
| `flat`      | the faces, at the provoking vertex    | the face's value (gather)        |
| `flat_face` | the faces, with the geometric normal  | the face's value (gather)        |
| `phong` on a normal map | the pixels (p, n given per pixel) | identity               |

`render` and the fitter's precomputation both go through these recipes: render
shades the points and calls `to_pixels`; the fitter evaluates the lights' factors
at the same points and keeps `pixel_map`, the same path as a sparse linear map
(pixel = sum over k of `w[..., k]` times point `idx[..., k]`). The raster says
which recipes it takes (`raster.scheme(shading)`): a `MeshRaster` every scheme, a
`PixelRaster` (a normal map's world points and normals, `_sources`) only the
per-pixel one. A new source of shading points or a new scheme is one more class here.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._geometry import Geometry, face_normals
from ._numerics import normalize, unstack
from ._raster import barycentrics, interpolate_packed, interpolate_rows
from ._scene import check_pixel_shading


class MeshRaster(eqx.Module):
    """A mesh in world and clip space, and the visible triangle of every sample."""

    geom: Geometry
    faces: Int[Array, "F 3"]
    tri_id: Int[Array, "H W"]
    provoking_vertex: str = eqx.field(static=True, default="last")
    # Only for a textured scene (None otherwise, so an untextured program is unchanged):
    # texture coordinates (V, 2), the world tangent frame (V, 4: unit t, handedness w)
    # and the tangent-space normal map (a `Texture`).
    uv: Float[Array, "V 2"] | None = None
    tangent: Float[Array, "V 4"] | None = None
    normal_map: object = None
    # A band of the image's rows (`band`): `tri_id` holds rows `row0 ..` of an image
    # `height` rows high (None: the whole image, row0 = 0).
    row0: object = 0
    height: int | None = eqx.field(static=True, default=None)
    # the normal map's quad table (`_texture.quad_table`), or None: sampled tap by tap
    normal_quads: object = None

    @property
    def covered(self):
        return self.tri_id >= 0

    @property
    def resolution(self) -> tuple[int, int]:
        """The whole image's `(rows, columns)` (a band's `tri_id` has fewer rows)."""
        rows, cols = self.tri_id.shape
        return (rows if self.height is None else self.height), cols

    def band(self, tri_id, row0) -> "MeshRaster":
        """The same raster restricted to rows `row0 .. row0 + len(tri_id)` (`tri_id`
        those rows' triangles): what a per-pixel scheme shades one band at a time."""
        return MeshRaster(
            self.geom, self.faces, tri_id, self.provoking_vertex, self.uv, self.tangent, self.normal_map,
            row0, self.resolution[0], self.normal_quads,
        )

    @property
    def dtype(self):
        return self.geom.pos_world.dtype

    def scheme(self, shading: str) -> "AbstractScheme":
        """The recipe of `shading`: a mesh takes every scheme."""
        return SCHEMES[shading]


class PixelRaster(eqx.Module):
    """A world point and unit normal at every pixel, and the pixels covered (a
    normal map's geometry, bottom row first)."""

    p: tuple
    n: tuple
    mask: Bool[Array, "H W"]

    @property
    def covered(self):
        return self.mask

    @property
    def resolution(self) -> tuple[int, int]:
        return tuple(self.mask.shape)

    @property
    def dtype(self):
        return jnp.result_type(self.p[0])

    def scheme(self, shading: str) -> "AbstractScheme":
        """Only the per-pixel recipe: the other schemes need vertices or faces."""
        check_pixel_shading(shading)
        return PIXEL_PHONG


class ShadingPoints(eqx.Module):
    """World positions and unit normals where the model is evaluated (any shape);
    on a textured mesh also the texture coordinates `uv` (u, v) and the tangent
    frame `tangent` (t as a Vec3, the handedness w) there, else None."""

    p: tuple
    n: tuple
    uv: tuple | None = None
    tangent: tuple | None = None

    @property
    def shape(self) -> tuple:
        return jnp.broadcast_shapes(*(jnp.shape(c) for c in (*self.p, *self.n)))


class AbstractScheme(eqx.Module):
    """Where a scheme evaluates the model and how those values reach the pixels."""

    name: ClassVar[str]

    def points(self, raster: MeshRaster) -> ShadingPoints:
        raise NotImplementedError

    def to_pixels(self, values, raster: MeshRaster):
        """Values at the shading points, `points' shape + (C,)` -> at the samples,
        `(H, W, C)` (undefined where uncovered: the caller masks them)."""
        raise NotImplementedError

    def pixel_map(self, raster: MeshRaster) -> tuple[Int[Array, "H W K"], Float[Array, "H W K"]]:
        """`to_pixels` as a sparse linear map: (point index, weight) per sample, K each."""
        raise NotImplementedError

    def fragment_uv(self, raster: MeshRaster, points: ShadingPoints) -> tuple:
        """The texture coordinates at the samples, `(u, v)` (H, W) each: interpolated
        perspective-correctly, as every varying is (0 where uncovered)."""
        g = raster.geom
        frags, (rows,) = barycentrics(g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (raster.uv,), raster.row0)
        return interpolate_rows(frags.weights, rows, raster.covered)


def _vertex_frame(raster, v=None) -> tuple | None:
    """The tangent frame (t, w) at the vertices (`v`: a subset), None without one."""
    if raster.tangent is None:
        return None
    t = raster.tangent if v is None else raster.tangent[v]
    return (t[:, 0], t[:, 1], t[:, 2]), t[:, 3]


def _vertex_uv(raster, v=None) -> tuple | None:
    if raster.uv is None:
        return None
    uv = raster.uv if v is None else raster.uv[v]
    return uv[:, 0], uv[:, 1]


class Gouraud(AbstractScheme):
    name: ClassVar[str] = "gouraud"

    def points(self, raster):
        return ShadingPoints(
            unstack(raster.geom.pos_world), unstack(raster.geom.n_world), _vertex_uv(raster), _vertex_frame(raster)
        )

    def to_pixels(self, values, raster):
        g = raster.geom
        frags, (rows,) = barycentrics(g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (values,), raster.row0)
        return jnp.stack(interpolate_rows(frags.weights, rows, raster.covered), -1)

    def pixel_map(self, raster):
        g = raster.geom
        frags, _ = barycentrics(g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (), raster.row0)
        covered = raster.covered
        idx = raster.faces[jnp.where(covered, raster.tri_id, 0)]
        w = jnp.where(covered[..., None], jnp.stack(frags.weights, -1), 0)
        return idx, w


class Phong(AbstractScheme):
    name: ClassVar[str] = "phong"

    def points(self, raster):
        g = raster.geom
        extra = tuple(a for a in (raster.uv, raster.tangent) if a is not None)
        frags, (p_rows, n_rows) = barycentrics(
            g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (g.pos_world, g.n_world), raster.row0
        )
        covered = raster.covered
        p = interpolate_rows(frags.weights, p_rows, covered)
        n, _ = normalize(interpolate_rows(frags.weights, n_rows, covered))
        if not extra:
            return ShadingPoints(p, n)
        # A textured mesh's uv and tangent frame: one packed gather (`interpolate_packed`)
        extra = interpolate_packed(frags.weights, raster.faces, raster.tri_id, extra, covered)
        uv = extra.pop(0)[:2] if raster.uv is not None else None
        tangent = None
        if raster.tangent is not None:  # interpolated, not renormalised (MikkTSpace)
            t = extra.pop(0)
            tangent = (t[:3], t[3])
        return ShadingPoints(p, n, uv, tangent)

    def fragment_uv(self, raster, points):
        return points.uv  # the shading points are the samples

    def to_pixels(self, values, raster):
        return values

    def pixel_map(self, raster):
        h, w = raster.resolution
        covered = raster.covered
        idx = jnp.arange(h * w, dtype=jnp.int32).reshape(h, w, 1)
        return idx, covered[..., None].astype(raster.dtype)


class Flat(AbstractScheme):
    """GLSL `flat`: every pixel of a face takes its provoking vertex's values."""

    name: ClassVar[str] = "flat"

    def _vertex(self, raster):
        return raster.faces[:, 2 if raster.provoking_vertex == "last" else 0]

    def normals(self, raster):
        return unstack(raster.geom.n_world[self._vertex(raster)])

    def points(self, raster):
        v = self._vertex(raster)
        return ShadingPoints(
            unstack(raster.geom.pos_world[v]), self.normals(raster), _vertex_uv(raster, v), _vertex_frame(raster, v)
        )

    def to_pixels(self, values, raster):
        return values[jnp.where(raster.covered, raster.tri_id, 0)]

    def pixel_map(self, raster):
        covered = raster.covered
        idx = jnp.where(covered, raster.tri_id, 0)[..., None]
        return idx, covered[..., None].astype(raster.dtype)


class FlatFace(Flat):
    """Flat shading with the geometric face normal (not a GLSL `flat` attribute)."""

    name: ClassVar[str] = "flat_face"

    def normals(self, raster):
        return unstack(face_normals(raster.geom.pos_world, raster.faces))


class PixelPhong(Phong):
    """Phong shading where the geometry gives a point and a normal per pixel (a
    normal map): nothing to interpolate; to the pixels as `Phong` does."""

    def points(self, raster: PixelRaster) -> ShadingPoints:
        return ShadingPoints(raster.p, raster.n)


SCHEMES: dict[str, AbstractScheme] = {s.name: s for s in (Gouraud(), Phong(), Flat(), FlatFace())}
PIXEL_PHONG = PixelPhong()


def scheme(name: str) -> AbstractScheme:
    return SCHEMES[name]


__all__ = [
    "AbstractScheme",
    "Gouraud",
    "Phong",
    "Flat",
    "FlatFace",
    "PixelPhong",
    "MeshRaster",
    "PixelRaster",
    "ShadingPoints",
    "SCHEMES",
]
