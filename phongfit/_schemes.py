"""The shading schemes: where each evaluates the model, and how values reach a pixel.

| scheme      | shading points                        | to a pixel                       |
|-------------|---------------------------------------|----------------------------------|
| `gouraud`   | the vertices                          | perspective-correct barycentrics |
| `phong`     | the pixel samples (interpolated p, n) | identity                         |
| `flat`      | the faces, at the provoking vertex    | the face's value (gather)        |
| `flat_face` | the faces, with the geometric normal  | the face's value (gather)        |

`render` and the fitter's precomputation both go through these recipes: render
shades the points and calls `to_pixels`; the fitter evaluates the lights' factors
at the same points and keeps `pixel_map`, the same path as a sparse linear map
(pixel = sum over k of `w[..., k]` times point `idx[..., k]`). A new source of
shading points (a normal map) or a new scheme is one more class here.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._geometry import Geometry, face_normals
from ._numerics import normalize, unstack
from ._raster import barycentrics, interpolate_rows


class MeshRaster(eqx.Module):
    """A mesh in world and clip space, and the visible triangle of every sample."""

    geom: Geometry
    faces: Int[Array, "F 3"]
    tri_id: Int[Array, "H W"]
    provoking_vertex: str = eqx.field(static=True, default="last")

    @property
    def covered(self):
        return self.tri_id >= 0

    @property
    def resolution(self) -> tuple[int, int]:
        return tuple(self.tri_id.shape)


class ShadingPoints(eqx.Module):
    """World positions and unit normals where the model is evaluated (any shape)."""

    p: tuple
    n: tuple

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


class Gouraud(AbstractScheme):
    name: ClassVar[str] = "gouraud"

    def points(self, raster):
        return ShadingPoints(unstack(raster.geom.pos_world), unstack(raster.geom.n_world))

    def to_pixels(self, values, raster):
        g = raster.geom
        frags, (rows,) = barycentrics(g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (values,))
        return jnp.stack(interpolate_rows(frags.weights, rows, raster.covered), -1)

    def pixel_map(self, raster):
        g = raster.geom
        frags, _ = barycentrics(g.pos_clip, raster.faces, raster.tri_id, raster.resolution)
        covered = raster.covered
        idx = raster.faces[jnp.where(covered, raster.tri_id, 0)]
        w = jnp.where(covered[..., None], jnp.stack(frags.weights, -1), 0)
        return idx, w


class Phong(AbstractScheme):
    name: ClassVar[str] = "phong"

    def points(self, raster):
        g = raster.geom
        frags, (p_rows, n_rows) = barycentrics(
            g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (g.pos_world, g.n_world)
        )
        covered = raster.covered
        p = interpolate_rows(frags.weights, p_rows, covered)
        n, _ = normalize(interpolate_rows(frags.weights, n_rows, covered))
        return ShadingPoints(p, n)

    def to_pixels(self, values, raster):
        return values

    def pixel_map(self, raster):
        h, w = raster.resolution
        covered = raster.covered
        idx = jnp.arange(h * w, dtype=jnp.int32).reshape(h, w, 1)
        return idx, covered[..., None].astype(raster.geom.pos_world.dtype)


class Flat(AbstractScheme):
    """GLSL `flat`: every pixel of a face takes its provoking vertex's values."""

    name: ClassVar[str] = "flat"

    def _vertex(self, raster):
        return raster.faces[:, 2 if raster.provoking_vertex == "last" else 0]

    def normals(self, raster):
        return unstack(raster.geom.n_world[self._vertex(raster)])

    def points(self, raster):
        v = self._vertex(raster)
        return ShadingPoints(unstack(raster.geom.pos_world[v]), self.normals(raster))

    def to_pixels(self, values, raster):
        return values[jnp.where(raster.covered, raster.tri_id, 0)]

    def pixel_map(self, raster):
        covered = raster.covered
        idx = jnp.where(covered, raster.tri_id, 0)[..., None]
        return idx, covered[..., None].astype(raster.geom.pos_world.dtype)


class FlatFace(Flat):
    """Flat shading with the geometric face normal (not a GLSL `flat` attribute)."""

    name: ClassVar[str] = "flat_face"

    def normals(self, raster):
        return unstack(face_normals(raster.geom.pos_world, raster.faces))


SCHEMES: dict[str, AbstractScheme] = {s.name: s for s in (Gouraud(), Phong(), Flat(), FlatFace())}


def scheme(name: str) -> AbstractScheme:
    return SCHEMES[name]


__all__ = ["AbstractScheme", "Gouraud", "Phong", "Flat", "FlatFace", "MeshRaster", "ShadingPoints", "SCHEMES"]
