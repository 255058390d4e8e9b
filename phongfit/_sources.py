r"""Where shading points come from: a mesh (rasterized) or a normal map (one per pixel).

A *source* is a scene's geometry as device arrays. It answers three questions,
so that `render` and the fitter's precomputation never ask which kind it is:

- `visibility(view, layout, resolution)`: what covers each sample (bottom row
  first), from the model matrix and camera packed in one array (`layout.unpack`
  gives them back, `_prepare.Layout`). A mesh runs the float64 visibility pass
  (`_raster`), decided from the leaves as given; a normal map's coverage is its
  mask, nothing to compute.
- `raster(model, camera, spec, vis)`: the raster a scheme's recipe starts from:
  `MeshRaster` (world and clip space, the visible triangle of every sample) or
  `PixelRaster` (a world point and normal at every pixel).
- through the raster, `scheme(shading)`: the recipe (`_schemes`) that evaluates
  the model there. A mesh takes every scheme; a normal map takes "phong" only.

For a normal map seen by an orthographic camera with gluLookAt frame $(s, u, -f)$
($f$ the view direction), pixel $(i, j)$ (window coordinates) has the normal

$$n_\text{world} = n_x s + n_y u - n_z f$$

and the point where its view ray meets the plane through the target perpendicular
to $f$:

$$p = \text{target} + \tfrac{w_\text{world}}{2} x_\text{ndc}\, s + \tfrac{h_\text{world}}{2} y_\text{ndc}\, u,
  \quad x_\text{ndc} = \tfrac{2 (i + 1/2)}{W} - 1,\ y_\text{ndc} = \tfrac{2 (j + 1/2)}{H} - 1.$$

Which class a scene's geometry becomes is looked up in `SOURCES` (a registry
keyed by the geometry's type): a new source of geometry is one class here and one entry
there, with its raster and recipe in `_schemes`. The preparation stage
(`_prepare`) is the one caller of `source_of` and `visibility`.
"""

import collections
import functools
import threading
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._cache import program, register_clear
from ._geometry import to_clip, transform_mesh, world_positions
from ._numerics import normalize, unstack
from ._raster import in_x64, visibility_of_clip
from ._scene import Mesh, NormalMap, OrthographicCamera, SceneError, fail
from ._schemes import MeshRaster, PixelRaster
from ._tangents import tangents as mesh_tangents
from ._tangents import tangents_traced
from ._texture import Texture, quad_table

#: The largest normal map (texels) whose quad table (`_texture.quad_table`: four times
#: the texels, 48 MiB in float32 at this size) a mesh source keeps.
QUAD_TEXELS = 1024 * 1024


class _Reused:
    """Values made from arrays, handed out again while those very array objects
    live: keyed by their ids, checked through weak references (an id can be reused
    after its array is gone), at most `limit_bytes` of values kept (the least
    recently used go first). This is how a geometry is not rasterized twice: two
    `Mesh` objects that share their arrays (`Mesh.with_normal_map`) share their
    device arrays and tangent frames, and a source seen again through the same
    model matrix, camera and resolution gets its visibility back."""

    def __init__(self, limit_bytes: int):
        self.limit = limit_bytes
        self._items: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, arrays, extra, make):
        key = (tuple(id(a) for a in arrays), extra)
        with self._lock:
            hit = self._items.get(key)
            if hit is not None and all(r() is a for r, a in zip(hit[0], arrays)):
                self._items.move_to_end(key)
                return hit[1]
        value = make()
        leaves = jax.tree_util.tree_leaves(value)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return value  # made inside a trace (`jax.device_put` there is traced too): not kept
        size = sum(getattr(x, "nbytes", 0) for x in leaves)
        with self._lock:
            for k in [k for k, item in self._items.items() if any(r() is None for r in item[0])]:
                del self._items[k]  # (their arrays are gone)
            self._items[key] = (tuple(weakref.ref(a) for a in arrays), value, size)
            total = sum(item[2] for item in self._items.values())
            while total > self.limit and len(self._items) > 1:
                _, (_, _, dropped) = self._items.popitem(last=False)
                total -= dropped
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


#: Device geometry (and tangent frames) of the meshes in use, and visibility passes.
GEOMETRY = _Reused(512 * 2**20)
VISIBILITY = _Reused(256 * 2**20)
register_clear(GEOMETRY.clear)  # (`pf.clear_caches` empties them)
register_clear(VISIBILITY.clear)


def _clip64(positions, model, camera):
    """Clip-space positions in float64 (call in x64 mode), from the given leaves."""
    up = lambda x: jnp.asarray(x).astype(jnp.float64)  # noqa: E731
    cam = jax.tree.map(up, camera)
    return to_clip(cam.view_projection(), world_positions(up(model), up(positions)))


@program(static_argnames=("layout",))
def _clip64_program(positions, view, *, layout):
    model, camera = layout.unpack(view)
    return _clip64(positions, model, camera)


def _mesh_visibility(positions, faces, view, *, layout, resolution):
    """Two programs: the float64 clip-space positions (one per mesh size and camera
    type), then the visibility pass, which `pf.rasterize` runs too (`_raster.visibility`:
    one program per mesh size and resolution, compiled once for both)."""
    return visibility_of_clip(_clip64_program(positions, view, layout=layout), faces, resolution)


class AbstractSource(eqx.Module):
    """A scene's geometry as device arrays (see the module docstring)."""

    @property
    def dtype(self):
        raise NotImplementedError

    def visibility(self, view, layout, resolution: tuple[int, int], before=None):
        """What covers each of the `resolution` samples, bottom row first, seen through
        the model matrix and camera that `view` packs (`layout.unpack(view)`).
        `before(aval)`, if given, is called with the result's `jax.ShapeDtypeStruct`
        just before a pass runs (not where it is cached)."""
        raise NotImplementedError

    def covered(self, vis):
        """Which samples `vis` (what `visibility` returned) covers."""
        raise NotImplementedError

    def raster(self, model, camera, spec, vis):
        """The raster of the scheme's recipes, `vis` what `visibility` returned."""
        raise NotImplementedError


class MeshSource(AbstractSource):
    """Vertex positions and normals (model space) and the faces; for a textured
    scene also the texture coordinates, and with a normal map the model-space
    tangent frames (`_tangents.tangents`: unit t, handedness w) and the map (None
    otherwise: an untextured scene's program does not change)."""

    positions: Float[Array, "V 3"]
    normals: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    uv: Float[Array, "V 2"] | None = None
    tangents: Float[Array, "V 4"] | None = None
    normal_map: Texture | None = None
    # the normal map's bilinear taps side by side (`_texture.quad_table`), made with
    # the source (once per mesh object) when the map is at most QUAD_TEXELS texels
    normal_quads: Float[Array, "K C4"] | None = None

    @property
    def dtype(self):
        return jnp.result_type(self.positions)

    def visibility(self, view, layout, resolution, before=None) -> Int[Array, "H W"]:
        """The visible triangle of every sample, decided in float64 from the leaves as
        given (traced or not, whatever the mode: `_raster.in_x64`), so traced and
        untraced renders, float32 and float64, decide the same pixels."""
        fn = functools.partial(_mesh_visibility, layout=layout, resolution=resolution)

        out = jax.ShapeDtypeStruct(resolution, jnp.int32)

        def run():
            if before is not None:
                before(out)
            return in_x64(fn, out, self.positions, self.faces, view)

        if not isinstance(view, np.ndarray) or any(isinstance(a, jax.core.Tracer) for a in (self.positions, self.faces)):
            return run()
        # the same geometry seen again through the same view: its visibility again
        return VISIBILITY.get((self.positions, self.faces), (view.dtype.str, view.tobytes(), layout, tuple(resolution)), run)

    def covered(self, vis):
        return vis >= 0

    def raster(self, model, camera, spec, vis) -> MeshRaster:
        geom = transform_mesh(model, self.positions, self.normals, camera)
        tangent = None
        if self.tangents is not None:
            # a direction on the surface: through M's 3x3 (not its inverse transpose),
            # made unit at each vertex as the normals are
            t, _ = normalize(unstack(self.tangents[:, :3] @ jnp.asarray(model)[:3, :3].T))
            tangent = jnp.stack([*t, self.tangents[:, 3]], -1)
        return MeshRaster(
            geom, self.faces, vis, spec.provoking_vertex, self.uv, tangent, self.normal_map, normal_quads=self.normal_quads
        )


class NormalMapSource(AbstractSource):
    """Unit normals in camera coordinates and the mask, bottom row first (raster order)."""

    normals: Float[Array, "H W 3"]
    mask: Bool[Array, "H W"]

    @property
    def dtype(self):
        return jnp.result_type(self.normals)

    def visibility(self, view, layout, resolution, before=None) -> Bool[Array, "H W"]:
        return self.mask

    def covered(self, vis):
        return vis

    def raster(self, model, camera, spec, vis) -> PixelRaster:
        if not isinstance(camera, OrthographicCamera):
            fail("camera.projection", 'a normal-map geometry needs an orthographic camera ("projection": "orthographic")')
        if spec.supersample != 1:
            fail("supersample", "a normal map has one normal per pixel: supersample must be 1")
        h, w = self.mask.shape
        if (camera.height, camera.width) != (h, w):
            fail("normal_map", f"a {w} x {h} normal map for a {camera.width} x {camera.height} camera (one normal per pixel)")
        dt = self.dtype
        eye, target, up = (jnp.asarray(x, dt) for x in (camera.eye, camera.target, camera.up))
        f = normalize(unstack(target - eye))[0]
        side = normalize(unstack(jnp.cross(jnp.stack(f), up)))[0]
        upv = tuple(jnp.cross(jnp.stack(side), jnp.stack(f)))
        half_h = jnp.asarray(camera.height_world, dt) / 2
        half_w = half_h * (w / h)
        x = (2 * (jnp.arange(w, dtype=dt) + 0.5) / w - 1)[None, :] * half_w
        y = (2 * (jnp.arange(h, dtype=dt) + 0.5) / h - 1)[:, None] * half_h
        p = tuple(target[c] + x * side[c] + y * upv[c] for c in range(3))
        nx, ny, nz = unstack(self.normals)
        n = tuple(nx * side[c] + ny * upv[c] - nz * f[c] for c in range(3))
        return PixelRaster(p, n, self.mask)


def _mesh_source(mesh: Mesh, flt, put, xp, textured: bool = False, dtype=None) -> MeshSource:
    with_uv = textured and mesh.uv is not None
    with_frames = with_uv and mesh.normal_map is not None
    arrays = (mesh.positions, mesh.normals, mesh.faces) + ((mesh.uv,) if with_uv else ())
    traced = any(isinstance(a, jax.core.Tracer) for a in arrays)

    def geometry():
        faces = put(xp.asarray(mesh.faces).astype(np.int32))
        out = (flt(mesh.positions), flt(mesh.normals), faces)
        if not with_uv:
            return out
        tangents = None
        if with_frames:
            if traced:  # the geometry traced: the frames in JAX
                tangents = tangents_traced(*(flt(a) for a in (mesh.positions, mesh.normals, mesh.uv)), faces)
            else:
                tangents = flt(mesh_tangents(mesh))
        return (*out, flt(mesh.uv), tangents)

    if traced or not all(isinstance(a, np.ndarray) and not a.flags.writeable for a in arrays):
        parts = geometry()
    else:  # meshes that share their arrays share their device arrays (and frames)
        parts = GEOMETRY.get(arrays, (np.dtype(dtype).str, with_uv, with_frames), geometry)
    if not with_uv:
        return MeshSource(*parts)
    normal_map = quads = None
    if with_frames:
        normal_map = jax.tree_util.tree_map(flt, mesh.normal_map)
        h, w, _ = normal_map.shape
        if h * w <= QUAD_TEXELS:  # (on the host when the map is there: `quad_table`)
            host = xp is np and isinstance(mesh.normal_map.texels, np.ndarray)
            quads = flt(quad_table(mesh.normal_map, np)) if host else quad_table(normal_map)
    return MeshSource(*parts, normal_map, quads)


def _normal_map_source(nmap: NormalMap, flt, put, xp, textured: bool = False, dtype=None) -> NormalMapSource:
    # Raster order: bottom row first.
    return NormalMapSource(flt(xp.asarray(nmap.normals)[::-1]), put(xp.asarray(nmap.mask)[::-1].astype(bool)))


#: The source each type of geometry becomes (a new geometry: one more entry), made by
#: `maker(geometry, flt, put, xp, textured, dtype=)`: `flt` casts an array to `dtype`
#: on the device, `put` moves one as it is, `xp` is numpy or jax.numpy.
SOURCES = {Mesh: _mesh_source, NormalMap: _normal_map_source}


def _make_source(geometry, dtype, traced: bool, textured: bool = False) -> AbstractSource:
    make = next((SOURCES[t] for t in type(geometry).__mro__ if t in SOURCES), None)
    if make is None:
        raise SceneError(f"mesh: expected a Mesh or a NormalMap, got {type(geometry).__name__}")
    if traced:
        flt = lambda a: jnp.asarray(a).astype(dtype)  # noqa: E731
        return make(geometry, flt, jnp.asarray, jnp, textured, dtype=dtype)
    # Cast on the host, then one transfer (no eager JAX program per leaf).
    flt = lambda a: jax.device_put(np.asarray(a).astype(dtype))  # noqa: E731
    return make(geometry, flt, jax.device_put, np, textured, dtype=dtype)


def source_of(geometry, dtype, textured: bool = False) -> AbstractSource:
    """The geometry's device arrays in `dtype` (traced leaves are kept traced), made
    once per geometry object, dtype and `textured` when its arrays are read-only
    numpy arrays (a `Mesh`'s and a `NormalMap`'s are). `textured`: the scene samples
    textures, so a mesh's source also carries its uv (and its normal map and
    tangent frames); an untextured scene's source is the plain one."""
    leaves = jax.tree_util.tree_leaves(geometry)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return _make_source(geometry, dtype, traced=True, textured=textured)
    key = "_source_" + np.dtype(dtype).name + ("_textured" if textured else "")
    cached = geometry.__dict__.get(key)
    if cached is None:
        cached = _make_source(geometry, dtype, traced=False, textured=textured)
        made_in_a_trace = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(cached))
        if not made_in_a_trace and all(isinstance(a, np.ndarray) and not a.flags.writeable for a in leaves):
            object.__setattr__(geometry, key, cached)
    return cached


__all__ = ["AbstractSource", "MeshSource", "NormalMapSource", "SOURCES", "source_of"]
