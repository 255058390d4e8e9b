r"""The preparation stage under `render` and `fit`: a scene -> a `Frame`.

    scene --prepare--> Frame: source (device arrays), packed small leaves, visibility
                         |
                         +-- frame.points(): the scheme's shading points and the gather
                         |                   to the pixels (`_schemes`)
                 render: shade the points -> to pixels -> compose (`_render`)
                    fit: the lights' factors at the points -> varpro / LM (`fit._model`)

`prepare` is the only way in, for `render`, the fitter, `fit_many` and the GL
renderer (which reads its `RenderSpec`):

1. the scene's static options as a `RenderSpec` (one compiled program per value);
2. its geometry as a source (`_sources.source_of`: a mesh or a normal map, made
   once per geometry object and dtype);
3. its small leaves (model matrix and camera; lights grouped by type, material,
   background) packed into two flat arrays (`pack`, `Layout`): host arrays for a
   concrete scene, one transfer each per program call;
4. its visibility, through the source's own `visibility`: a mesh's float64 pass
   (one program per mesh size, resolution and camera type, whatever the shading
   options), a normal map's mask.

A `Frame` is a pytree (its layouts and spec are static); `FrameProgram` compiles
a function of a frame, one program per static shape; inside the program
`frame.points()` unpacks the leaves and evaluates the scheme's recipe. A scene with traced leaves (inside the user's
`jit` or `grad`) gives a traced frame, and the same lines run inline.
"""

import threading
import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._cache import Program, register_clear
from ._scene import SceneError, check_components, check_shading
from ._scene_io import Scene
from ._schemes import AbstractScheme, ShadingPoints
from ._shading import group_lights, raster_order_material
from ._sources import AbstractSource, source_of
from ._texture import Texture
from ._typing import Leaf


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


def is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _jax_dtype(tree):
    """The float dtype of a tree's JAX leaves (a converted or traced scene runs in
    its own dtype), or None when it has none (numpy leaves: JAX's default)."""
    dts = {x.dtype for x in jax.tree_util.tree_leaves(tree)
           if isinstance(x, (jax.Array, jax.core.Tracer)) and jnp.issubdtype(x.dtype, jnp.floating)}
    return dts.pop() if len(dts) == 1 else None


class Layout(NamedTuple):
    """How a flat array that `pack` made unpacks: the tree's structure and its
    leaves' shapes (static: one compiled program per layout)."""

    treedef: object
    shapes: tuple

    def unpack(self, flat):
        """The tree that `pack` made `flat` from (slices and reshapes: free in a program)."""
        out, off = [], 0
        for shape in self.shapes:
            n = int(np.prod(shape, dtype=np.int64))
            out.append(flat[off : off + n].reshape(shape))
            off += n
        return jax.tree_util.tree_unflatten(self.treedef, out)


def pack(tree, dtype, xp=np) -> tuple[Leaf, Layout]:
    """The leaves of a small pytree as one flat array in `dtype` (numpy: on the host,
    one transfer per program call; `xp=jax.numpy` for traced leaves), and its `Layout`.

    A scene's camera, model matrix, lights, material and background are a few dozen
    numbers in a few dozen leaves: a program that takes them as one array costs one
    argument per call, not one per leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    arrays = [xp.asarray(x).astype(dtype) for x in leaves] if xp is jnp else [np.asarray(x, dtype) for x in leaves]
    shapes = tuple(tuple(a.shape) for a in arrays)
    flat = xp.concatenate([a.ravel() for a in arrays]) if arrays else xp.zeros(0, dtype)
    return flat, Layout(treedef, shapes)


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


class Points(NamedTuple):
    """A frame's shading points and how values there reach the samples (bottom row
    first): `recipe.to_pixels(values, raster)`, or as a sparse map, `pixel_map()`."""

    points: ShadingPoints
    recipe: AbstractScheme
    raster: eqx.Module

    @property
    def covered(self) -> Array:
        return self.raster.covered

    def to_pixels(self, values):
        return self.recipe.to_pixels(values, self.raster)

    def pixel_map(self):
        return self.recipe.pixel_map(self.raster)


class Frame(eqx.Module):
    """A scene prepared for rendering or fitting (see the module docstring).

    - `source`: the geometry's device arrays (`_sources`).
    - `view`: the model matrix and the camera, packed (`view_layout`).
    - `rest`: the lights (grouped by type, `_shading.group_lights`), the material
      and the background, packed (`layout`).
    - `vis`: what covers each sample, bottom row first (`source.visibility`).
    - `textures`: the material's textured parameters, `{name: Texture}` on the
      device in the frame's dtype (made once per texture object and dtype), kept
      out of `rest` (whose material holds None in their place): `material` puts
      them back. Empty for an untextured scene.
    """

    source: AbstractSource
    view: Leaf
    rest: Leaf
    vis: Array
    textures: dict
    spec: RenderSpec = eqx.field(static=True)
    view_layout: Layout = eqx.field(static=True)
    layout: Layout = eqx.field(static=True)

    @property
    def dtype(self):
        return self.source.dtype

    @property
    def resolution(self) -> tuple[int, int]:
        """The samples' `(rows, columns)`: the camera's size times the supersampling."""
        k = self.spec.supersample
        camera = self.view_layout.unpack(self.view)[1]
        return camera.height * k, camera.width * k

    @property
    def model(self):
        return self.view_layout.unpack(self.view)[0]

    @property
    def camera(self):
        return self.view_layout.unpack(self.view)[1]

    @property
    def light_groups(self) -> tuple:
        return self.layout.unpack(self.rest)[0]

    @property
    def material(self):
        return _with_fields(self.layout.unpack(self.rest)[1], self.textures)

    @property
    def background(self):
        return self.layout.unpack(self.rest)[2]

    @property
    def covered(self):
        """Which samples the geometry covers (bottom row first)."""
        return self.source.covered(self.vis)

    def points(self) -> Points:
        """The scheme's shading points and the gather to the samples."""
        model, camera = self.view_layout.unpack(self.view)
        raster = self.source.raster(model, camera, self.spec, self.vis)
        recipe = raster.scheme(self.spec.shading)
        return Points(recipe.points(raster), recipe, raster)

    def with_lights(self, lights) -> "Frame":
        """The same frame (one visibility) under other lights, in `group_lights`' order."""
        xp = jnp if is_traced(lights) else np
        _, material, background = self.layout.unpack(self.rest)
        rest, layout = pack((group_lights(lights, xp), material, background), self.dtype, xp)
        return _frame(self.source, self.view, rest, self.vis, self.textures, self.spec, self.view_layout, layout)


_FIELDS = ("source", "view", "rest", "vis", "textures", "spec", "view_layout", "layout")


def _with_fields(module, fields: dict):
    """`module` with some fields replaced, without its `__init__` (its checks ran when
    it was made); `module` itself when `fields` is empty."""
    if not fields:
        return module
    out = object.__new__(type(module))
    for name, value in {**module.__dict__, **fields}.items():
        object.__setattr__(out, name, value)
    return out


def _texture_on_device(texture: Texture, dtype) -> Texture:
    """A texture's texels in `dtype` on the device: traced texels kept traced (cast),
    read-only numpy texels converted once per texture object and dtype."""
    texels = texture.texels
    if isinstance(texels, (jax.Array, jax.core.Tracer)):
        return _with_fields(texture, {"texels": texels.astype(dtype) if texels.dtype != dtype else texels})
    key = "_device_" + np.dtype(dtype).name
    cached = texture.__dict__.get(key)
    if cached is None:
        cached = _with_fields(texture, {"texels": to_device(texels, dtype)})
        if isinstance(texels, np.ndarray) and not texels.flags.writeable:
            object.__setattr__(texture, key, cached)
    return cached


def split_textures(material, dtype) -> tuple:
    """`(material with None for its textured parameters, {name: device Texture})`."""
    textures = {k: _texture_on_device(t, dtype) for k, t in material.textures.items()}
    return _with_fields(material, dict.fromkeys(textures)), textures


def _frame(*values) -> Frame:
    """`Frame(*values)` without equinox's checks in `__init__` (60 us a call, 2% of a
    small render's Python work), as `jax.tree_util.tree_unflatten` makes one."""
    frame = object.__new__(Frame)
    for name, value in zip(_FIELDS, values, strict=True):
        object.__setattr__(frame, name, value)
    return frame


class FrameProgram:
    """`fn(frame, *args)` as a compiled program (`_cache.Program`): its arguments are
    the frame's arrays and `args`, its spec and layouts static arguments by name, so
    one program serves every frame of one static shape. A traced frame (or traced
    `args`) is traced inline, as `Program` does."""

    def __init__(self, fn, xla_defaults: bool = False):
        def run(source, view, rest, vis, textures, args, *, spec, view_layout, layout):
            return fn(_frame(source, view, rest, vis, textures, spec, view_layout, layout), *args)

        run.__module__, run.__qualname__ = fn.__module__, fn.__qualname__
        self.fn = fn
        self._program = Program(run, static_argnames=("spec", "view_layout", "layout"), xla_defaults=xla_defaults)
        self._aheads: dict = {}  # (what `ahead` was asked for already)
        register_clear(self._aheads.clear)
        self._spent = threading.local()  # (`ahead_seconds`, per thread)

    def __call__(self, frame: "Frame", *args):
        f = frame
        return self._program(f.source, f.view, f.rest, f.vis, f.textures, args, spec=f.spec, view_layout=f.view_layout, layout=f.layout)

    def ahead(self, frame: "Frame", *args) -> None:
        """Start compiling the program of `frame`'s static shape (`Program.ahead`:
        its leaves may be `jax.ShapeDtypeStruct`s). Once per source object and static
        shape (its textures' shapes included): a frame of a new eye asks again, and
        finding its program in memory costs 40-70 us, against 2 us for this check."""
        f = frame
        mark = (id(f.source), f.spec, f.view_layout, f.layout, tuple(f.vis.shape), len(args))
        if f.textures:  # (textures of another size: another program)
            mark += tuple((tuple(x.shape), str(x.dtype)) for x in jax.tree_util.tree_leaves(f.textures))
        if mark in self._aheads:
            return
        if len(self._aheads) >= 256:
            self._aheads.clear()
        self._aheads[mark] = None
        t0 = time.perf_counter()
        self._program.ahead(f.source, f.view, f.rest, f.vis, f.textures, args, spec=f.spec, view_layout=f.view_layout, layout=f.layout)
        self._spent.seconds = self.ahead_seconds() + time.perf_counter() - t0

    def ahead_seconds(self) -> float:
        """The seconds this thread's `ahead` calls have spent so far (tracing and
        lowering; the compile goes on in the background): a caller that reports
        compile time takes the difference over its `prepare`."""
        return getattr(self._spent, "seconds", 0.0)

    def _cache_size(self) -> int:
        return self._program._cache_size()

    def clear_cache(self) -> None:
        self._program.clear_cache()
        self._aheads.clear()


def prepare(scene: Scene, *, shading=None, components=None, dtype=None, lights=None, ahead=None) -> Frame:
    """The `Frame` of `scene` (see the module docstring).

    **Arguments:**

    - `scene`: a `Scene`; its leaves may be traced.
    - `shading`, `components`: override the scene's.
    - `dtype`: float32 or float64 (default: the dtype of the scene's JAX leaves when
      it has some, else JAX's).
    - `lights`: other lights than the scene's (the fitter evaluates many scenes'
      lights at one scene's shading points).
    - `ahead`: a `FrameProgram` the frame is for: where the visibility pass has to
      run, the program starts compiling first (`FrameProgram.ahead`), on phongfit's
      compile thread while the pass compiles and runs on this one.
    """
    if not isinstance(scene, Scene):
        raise SceneError(f"scene: expected a phongfit Scene, got {type(scene).__name__}")
    spec = RenderSpec.of(scene, shading, components)
    dt = check_dtype(dtype if dtype is not None else _jax_dtype(scene))
    lights = scene.lights if lights is None else tuple(lights)
    material = raster_order_material(scene.material)  # maps in the raster's row order
    material, textures = split_textures(material, dt)  # textures: device arrays of their own
    small = (scene.model, scene.camera, lights, material, scene.background)
    xp = jnp if is_traced(small) else np
    view, view_layout = pack((scene.model, scene.camera), dt, xp)
    rest, layout = pack((group_lights(lights, xp), material, scene.background), dt, xp)
    k = spec.supersample
    source = source_of(scene.mesh, dt, textured=is_textured(scene))
    before = None
    if ahead is not None and xp is np:

        def before(vis_aval):
            ahead.ahead(_frame(source, view, rest, vis_aval, textures, spec, view_layout, layout))

    vis = source.visibility(view, view_layout, (scene.camera.height * k, scene.camera.width * k), before=before)
    return _frame(source, view, rest, vis, textures, spec, view_layout, layout)


def run_on_scene(program: "FrameProgram", scene: Scene, dtype) -> tuple[list, float]:
    """`program` on `scene`'s frame (prepared here, the program asked for ahead of a
    visibility pass that has to run), its outputs as numpy arrays, and the seconds
    this call spent compiling: the trace of the program asked ahead and the wait for
    what is left of its compile, or the compile on the call; 0 when the program was
    in memory. The fits' views call it (`fit._textured`, `_texshine`, `_texnormal`)."""
    programs, traced = program._cache_size(), program.ahead_seconds()
    frame = prepare(scene, dtype=dtype, ahead=program)
    t0 = time.perf_counter() - (program.ahead_seconds() - traced)
    out = [np.asarray(a) for a in program(frame)]
    # (a call that built its program: compiled, or loaded from the persistent cache)
    return out, (time.perf_counter() - t0 if program._cache_size() > programs else 0.0)


def is_textured(scene: Scene) -> bool:
    """Whether rendering `scene` samples a texture: a textured material parameter or
    a mesh's normal map (`_texturing`)."""
    return bool(scene.material.textures) or getattr(scene.mesh, "normal_map", None) is not None


def view_key(scene: Scene) -> tuple:
    """Scenes with equal keys see the same shading points: one geometry object, one
    camera and model matrix, one set of options (their lights may differ)."""
    flat, layout = pack((scene.model, scene.camera), np.float64)
    return (id(scene.mesh), flat.tobytes(), layout, RenderSpec.of(scene))


def prepare_shared(scenes, dtype) -> list[tuple[list[int], Frame]]:
    """The scenes grouped by `view_key`, each group prepared once: `(members, frame)`
    per group, the frame under the lights of all its members, in their order (the
    fitter evaluates them all in one program)."""
    groups: dict = {}
    for i, sc in enumerate(scenes):
        groups.setdefault(view_key(sc), []).append(i)
    out = []
    for members in groups.values():
        lights = tuple(light for i in members for light in scenes[i].lights)
        out.append((members, prepare(scenes[members[0]], dtype=dtype, lights=lights)))
    return out


__all__ = ["Frame", "FrameProgram", "Layout", "Points", "RenderSpec", "pack", "prepare", "prepare_shared", "view_key", "check_dtype", "float_dtype", "is_textured", "to_device", "to_jax"]
