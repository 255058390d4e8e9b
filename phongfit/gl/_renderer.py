"""The GLSL reference renderer: phongfit/shaders/*.glsl through moderngl.

One headless EGL context (Mesa's llvmpipe on a CPU box), float32 colour and depth
renderbuffers, depth test LESS, no culling, the provoking vertex set explicitly,
one sample per pixel (supersampling renders k times larger and box-filters, as the
JAX renderer does). The result has the layout of `phongfit.render`: `(H, W, 4)`
float32, linear RGB and coverage alpha, top row first (flipped once, here).

What the shaders get:

- positions and normals in model space; the model matrix `model` and the normal
  matrix `normal_matrix` (the inverse transpose of the model's 3x3, computed here
  in float64) are uniforms, and the vertex shader makes each normal unit, as
  `phongfit._geometry.world_normals` does. So a new model matrix or camera costs
  uniforms only, never a buffer upload.
- `view_projection` = gluPerspective (or glOrtho) @ gluLookAt, computed here in
  float64; the camera's uniforms (`eye`, and `orthographic`, `view_dir`: an
  orthographic camera's e is its view direction) from `camera_uniforms(camera)`
  (phongfit/gl/_uniforms.py: the scene's types carry no backend method).
- the material (`rho_a`, `rho_d`, `rho_s` as vec3, `shininess`), up to
  `MAX_LIGHTS` lights as uniform arrays (`light_type`, `light_position`,
  `light_direction`, `L_a`, `L_d`, `L_s`, `attenuation`, `attenuated`), the
  components (`ambient`, `diffuse`, `specular`: 0 or 1) and `specular_gate`.

Normal-map geometry (`phongfit.NormalMap`, "phong" only) is one full-screen
triangle (vertex_normal_map.glsl, no vertex buffer) and fragment_normal_map.glsl:
the camera-space normals with the mask in alpha, and a per-pixel `rho_d` map, as
float32 textures of the image's size read with texelFetch (one texel per pixel,
nothing filtered or quantised), the camera frame as uniforms
(`normal_map_uniforms`), and the same Phong model (phong_model.glsl) as the mesh
shaders.

`flat_face` (the face-normal variant of flat shading) runs vertex_flat_face.glsl
and geometry_flat_face.glsl, which computes the normal of each triangle from its
three world positions, cross(p1 - p0, p2 - p0), as `phongfit._geometry.face_normals`
does; it then shares fragment_flat_phong.glsl.
"""

from __future__ import annotations

import os
import re

import numpy as np

from .._errors import PhongfitError, SceneError
from .._geometry import view_projection_np
from .._optional import MissingExtra, require
from ._uniforms import camera_uniforms, light_uniforms, normal_map_uniforms

MAX_LIGHTS = 8
SHADER_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "shaders")

# shading -> (vertex, geometry or None, fragment)
_PROGRAMS = {
    "gouraud": ("vertex_gouraud.glsl", None, "fragment_gouraud.glsl"),
    "phong": ("vertex_phong.glsl", None, "fragment_phong.glsl"),
    "flat": ("vertex_flat_phong.glsl", None, "fragment_flat_phong.glsl"),
    "flat_face": ("vertex_flat_face.glsl", "geometry_flat_face.glsl", "fragment_flat_phong.glsl"),
    # normal-map geometry: one full-screen triangle, the model per pixel
    "normal_map": ("vertex_normal_map.glsl", None, "fragment_normal_map.glsl"),
}
#: The texture units of a normal-map pass: the camera-space normals and mask, and
#: a rho_d map (after the mesh path's units, `_TEXTURED`).
_PIXEL_NORMALS_UNIT = 5
_MAP_UNITS = {"rho_d": 6, "rho_s": 7, "shininess": 8}  # normal-map geometry's material maps

_EGL_HINT = "install Mesa's EGL and GL drivers, e.g. apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"


class GLUnavailable(PhongfitError, RuntimeError):
    """No OpenGL 3.3 context can be had here (no moderngl, no EGL, no driver)."""


def _moderngl():
    try:
        return require("moderngl")
    except MissingExtra as err:
        raise GLUnavailable(str(err)) from None


def _create_context():
    mgl = _moderngl()
    try:
        return mgl.create_standalone_context(backend="egl", require=330)
    except Exception as err:  # noqa: BLE001 (glcontext raises bare Exceptions)
        msg = " ".join(str(err).split()) or type(err).__name__
        raise GLUnavailable(f"no headless OpenGL 3.3 context through EGL ({msg}); {_EGL_HINT}") from None


def read_shader(name: str) -> str:
    """The source of one of phongfit/shaders/*.glsl, with its `#include "file"`
    lines replaced by that file's text (the shared Phong model)."""
    with open(os.path.join(SHADER_DIR, name), encoding="utf-8") as f:
        text = f.read()
    out = []
    for line in text.splitlines(keepends=True):
        m = re.match(r'\s*#include\s+"([\w.]+)"\s*$', line)
        out.append(read_shader(m.group(1)) if m else line)
    return "".join(out)


def _mat(m) -> bytes:
    """A matrix as GLSL wants it: column-major float32."""
    return np.asarray(m, np.float64).T.astype("f4").tobytes()


def _rgb(x) -> tuple:
    return tuple(float(v) for v in np.broadcast_to(np.asarray(x, np.float64), (3,)))


#: The material parameters and the mesh's normal map that may be textures, in the
#: order of their texture units.
_TEXTURED = ("rho_a", "rho_d", "rho_s", "shininess", "normal_map")


# -- the renderer --------------------------------------------------------------


class GLRenderer:
    """One OpenGL context, the compiled programs, the mesh's buffers and a framebuffer.

    `render` re-uploads the vertex and index buffers only when it is given a
    different `scene.mesh` object, and re-creates the framebuffer only when the
    size changes: a repeated frame with a new camera, model matrix, lights or
    material costs uniforms, one draw and one readback.
    """

    def __init__(self):
        self._mgl = _moderngl()
        self.ctx = _create_context()
        self._programs = {}
        self._vaos = {}
        self._mesh = None
        self._buffers = ()
        self._attributes = {}
        self._textures = {}
        self._fbo = None
        self._fbo_size = None
        self._pixel_textures = {}
        self._empty_vao = None

    @property
    def info(self) -> dict:
        info = self.ctx.info
        return {
            "renderer": info.get("GL_RENDERER"),
            "vendor": info.get("GL_VENDOR"),
            "version": info.get("GL_VERSION"),
            "backend": "egl",
        }

    # -- resources -------------------------------------------------------------

    def program(self, shading: str):
        """The compiled program of a shading scheme (compiled once, then cached)."""
        if shading not in self._programs:
            if shading not in _PROGRAMS:
                raise SceneError(f"shading: unknown value {shading!r} (expected one of: {', '.join(_PROGRAMS)})")
            vs, gs, fs = _PROGRAMS[shading]
            self._programs[shading] = self.ctx.program(
                vertex_shader=read_shader(vs),
                geometry_shader=read_shader(gs) if gs else None,
                fragment_shader=read_shader(fs),
            )
        return self._programs[shading]

    def _set_mesh(self, mesh):
        if mesh is self._mesh:
            return
        self._release_mesh()
        positions = np.ascontiguousarray(np.asarray(mesh.positions, np.float64).astype("f4"))
        normals = np.ascontiguousarray(np.asarray(mesh.normals, np.float64).astype("f4"))
        faces = np.ascontiguousarray(np.asarray(mesh.faces).astype("i4"))
        if faces.size and (faces.min() < 0 or faces.max() >= len(positions)):
            raise SceneError("mesh.faces: vertex index out of range")
        self._buffers = (
            self.ctx.buffer(positions.tobytes()),
            self.ctx.buffer(normals.tobytes()),
            self.ctx.buffer(faces.tobytes()),
        )
        # texture coordinates, and the tangent frames of a normal map (_tangents, float64
        # on the host, as the JAX renderer takes them)
        self._attributes = {}
        if mesh.uv is not None:
            self._attributes["uv"] = (self.ctx.buffer(np.asarray(mesh.uv, np.float64).astype("f4").tobytes()), "2f")
        if mesh.normal_map is not None:
            from .._tangents import tangents

            self._attributes["tangent"] = (self.ctx.buffer(tangents(mesh).astype("f4").tobytes()), "4f")
        self._mesh = mesh

    def _release_mesh(self):
        for vao in self._vaos.values():
            vao.release()
        self._vaos = {}
        for b in (*self._buffers, *(b for b, _ in self._attributes.values())):
            b.release()
        self._buffers = ()
        self._attributes = {}
        self._mesh = None

    def _vao(self, shading):
        if shading not in self._vaos:
            prog = self.program(shading)
            pos, nrm, idx = self._buffers
            content = [(pos, "3f", "position")]
            if "normal" in prog:
                content.append((nrm, "3f", "normal"))
            for name, (buf, fmt) in self._attributes.items():
                if name in prog:  # an attribute left unbound reads (0, 0, 0, 1): untextured
                    content.append((buf, fmt, name))
            self._vaos[shading] = self.ctx.vertex_array(prog, content, index_buffer=idx, index_element_size=4)
        return self._vaos[shading]

    def _texture(self, unit: int, texture, channels: int):
        """`texture` (a `phongfit.Texture`) bound to texture unit `unit`, uploaded once
        per texture object: float32 texels (GL_RGB32F / GL_R32F, nothing quantised),
        rows from the bottom (the upload's first row is v = 0), GL_LINEAR without
        mipmaps, GL_REPEAT or GL_CLAMP_TO_EDGE as the texture's wrap."""
        held = self._textures.get(unit)
        if held is None or held[0] is not texture:
            if held is not None:
                held[1].release()
            texels = np.asarray(texture.texels, np.float64)[::-1]  # image order -> bottom row first
            if texels.shape[2] != channels:
                texels = np.broadcast_to(texels, texels.shape[:2] + (channels,))  # grey -> RGB
            h, w = texels.shape[:2]
            tex = self.ctx.texture((w, h), channels, np.ascontiguousarray(texels.astype("f4")).tobytes(), dtype="f4")
            tex.filter = (self._mgl.LINEAR, self._mgl.LINEAR)
            tex.repeat_x = tex.repeat_y = texture.wrap == "repeat"
            self._textures[unit] = held = (texture, tex)
        held[1].use(location=unit)

    def _framebuffer(self, width, height):
        if self._fbo_size != (width, height):
            if self._fbo is not None:
                for a in (*self._fbo.color_attachments, self._fbo.depth_attachment):
                    a.release()
                self._fbo.release()
            colour = self.ctx.renderbuffer((width, height), components=4, dtype="f4")
            depth = self.ctx.depth_renderbuffer((width, height))
            self._fbo = self.ctx.framebuffer(color_attachments=[colour], depth_attachment=depth)
            self._fbo_size = (width, height)
        return self._fbo

    # -- uniforms --------------------------------------------------------------

    @staticmethod
    def _set(prog, name, value):
        if name in prog:  # the compiler drops uniforms a program does not use
            prog[name].value = value

    @staticmethod
    def _set_array(prog, name, values, fmt):
        if name not in prog:
            return
        u = prog[name]
        n = max(u.array_length, 1)
        values = list(values)[:n]
        if fmt == "i":
            arr = np.zeros(n, "i4")
            arr[: len(values)] = values
        else:
            arr = np.zeros((n, 3), "f4")
            if values:
                arr[: len(values)] = np.asarray(values, np.float64)
        u.write(arr.tobytes())

    def _set_uniforms(self, prog, scene, components, shading):
        model = np.asarray(scene.model, np.float64)
        prog["model"].write(_mat(model))
        if "normal_matrix" in prog:
            prog["normal_matrix"].write(_mat(np.linalg.inv(model[:3, :3]).T))
        prog["view_projection"].write(_mat(view_projection_np(scene.camera)))
        self._set(prog, "provoking_last", int(scene.provoking_vertex == "last"))
        self._set_textures(prog, scene)
        self._set_shading(prog, scene, components)

    def _set_textures(self, prog, scene):
        m = scene.material
        textures = {**m.textures, "normal_map": scene.mesh.normal_map}
        self._set(prog, "textured", int(any(t is not None for t in textures.values())))
        for unit, name in enumerate(_TEXTURED):
            texture = textures.get(name)
            flag = "normal_mapped" if name == "normal_map" else f"{name}_textured"
            self._set(prog, flag, int(texture is not None))
            sampler = "normal_map" if name == "normal_map" else f"{name}_texture"
            if sampler in prog:
                prog[sampler].value = unit
            if texture is not None:
                self._texture(unit, texture, 1 if name == "shininess" else 3)
            elif name != "normal_map":
                self._set(prog, name, float(m.shininess) if name == "shininess" else _rgb(getattr(m, name)))

    def _set_shading(self, prog, scene, components):
        """The camera's, the lights' and the components' uniforms (every program)."""
        for name, value in camera_uniforms(scene.camera).items():
            self._set(prog, name, value)
        lights = scene.lights
        if len(lights) > MAX_LIGHTS:
            raise SceneError(f"lights: the GLSL renderer takes at most {MAX_LIGHTS} lights, got {len(lights)}")
        uniforms = [light_uniforms(light) for light in lights]
        column = lambda key: [u[key] for u in uniforms]  # noqa: E731
        self._set(prog, "num_lights", len(lights))
        for name in ("light_type", "attenuated"):
            self._set_array(prog, name, column(name), "i")
        for name in ("light_position", "light_direction", "attenuation"):
            self._set_array(prog, name, column(name), "f")
        for name in ("L_a", "L_d", "L_s"):
            self._set_array(prog, name, [np.asarray(getattr(l, name), np.float64) for l in lights], "f")
        for c in ("ambient", "diffuse", "specular"):
            self._set(prog, c, int(c in components))
        self._set(prog, "specular_gate", int(bool(scene.specular_gate)))

    # -- rendering -------------------------------------------------------------

    def render(self, scene, shading: str | None = None, components=None) -> np.ndarray:
        """Render `scene` with the GLSL shaders: `(H, W, 4)` float32, top row first.

        `shading` and `components` override the scene's, as in `phongfit.render`.
        """
        from .._prepare import RenderSpec
        from .._scene import Mesh, NormalMap

        spec = RenderSpec.of(scene, shading, components)
        shading, components = spec.shading, spec.components
        if isinstance(scene.mesh, NormalMap):
            return self._render_normal_map(scene, shading, components)
        if not isinstance(scene.mesh, Mesh):
            raise SceneError(f"mesh: the GLSL renderer draws a Mesh or a NormalMap, not a {type(scene.mesh).__name__}")
        if scene.mesh.normal_map is not None and shading == "flat_face" and scene.lights and (
            "diffuse" in components or "specular" in components
        ):
            from .._texturing import FLAT_FACE_NORMAL_MAP

            raise SceneError(FLAT_FACE_NORMAL_MAP)
        mgl = self._mgl
        ctx = self.ctx
        k = scene.supersample
        w, h = scene.camera.width, scene.camera.height
        W, H = w * k, h * k
        self._set_mesh(scene.mesh)
        prog = self.program(shading)
        self._set_uniforms(prog, scene, components, shading)
        vao = self._vao(shading)
        fbo = self._framebuffer(W, H)
        fbo.use()
        fbo.viewport = (0, 0, W, H)
        ctx.disable(mgl.CULL_FACE | mgl.BLEND)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.depth_func = "<"
        ctx.provoking_vertex = (
            mgl.LAST_VERTEX_CONVENTION if scene.provoking_vertex == "last" else mgl.FIRST_VERTEX_CONVENTION
        )
        bg = _rgb(scene.background)
        fbo.clear(bg[0], bg[1], bg[2], 0.0, depth=1.0)
        vao.render(mgl.TRIANGLES)
        data = fbo.read(components=4, dtype="f4")
        img = np.frombuffer(data, np.float32).reshape(H, W, 4)  # bottom row first
        if k > 1:
            img = img.reshape(h, k, w, k, 4).mean(axis=(1, 3), dtype=np.float32)
        return np.ascontiguousarray(img[::-1])

    def _pixel_texture(self, key, texels: np.ndarray):
        """A float32 texture of `texels` (H, W, C), bottom row first, under `key`:
        made once per size and channel count, its texels written on every call
        (a map is a material value: it may change from one frame to the next).
        NEAREST filtering; the shader reads it with texelFetch."""
        h, w, c = texels.shape
        held = self._pixel_textures.get(key)
        if held is None or held.size != (w, h) or held.components != c:
            if held is not None:
                held.release()
            held = self.ctx.texture((w, h), c, dtype="f4")
            held.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
            self._pixel_textures[key] = held
        held.write(np.ascontiguousarray(texels, "f4").tobytes())
        return held

    def _render_normal_map(self, scene, shading, components) -> np.ndarray:
        """Normal-map geometry (module docstring): refused, with one line, where
        `pf.render` refuses it (the camera, the shading, supersampling, a map's shape)."""
        from .._scene import check_material_maps, check_normal_map_scene

        geometry, camera, m = scene.mesh, scene.camera, scene.material
        check_normal_map_scene(geometry, camera, shading, scene.supersample)
        check_material_maps(m, geometry)
        mgl, ctx = self._mgl, self.ctx
        w, h = camera.width, camera.height
        prog = self.program("normal_map")
        normals = np.asarray(geometry.normals, np.float64)[::-1]  # top row first -> window row 0 first
        mask = np.asarray(geometry.mask, bool)[::-1, :, None]
        self._pixel_texture("normals", np.concatenate([normals, mask], -1)).use(location=_PIXEL_NORMALS_UNIT)
        prog["pixel_normals"].value = _PIXEL_NORMALS_UNIT
        maps = {}
        for name in ("rho_d", "rho_s", "shininess"):  # a value, or a map of the image's size
            value = np.asarray(getattr(m, name), np.float64)
            if value.ndim >= 2:
                value = value[::-1]  # top row first -> window row 0 first
                maps[name] = value if value.ndim == 3 else np.broadcast_to(value[..., None], (h, w, 1 if name == "shininess" else 3))
        self._set(prog, "textured", int(bool(maps)))
        self._set(prog, "rho_a", _rgb(m.rho_a))
        self._set(prog, "rho_a_textured", 0)
        for name in ("rho_d", "rho_s", "shininess"):
            self._set(prog, f"{name}_textured", int(name in maps))
            if name in maps:
                unit = _MAP_UNITS[name]
                self._pixel_texture(name, maps[name]).use(location=unit)
                self._set(prog, f"{name}_texture", unit)
            else:
                self._set(prog, name, float(m.shininess) if name == "shininess" else _rgb(getattr(m, name)))
        for name, value in normal_map_uniforms(camera).items():
            self._set(prog, name, value)
        self._set_shading(prog, scene, components)
        if self._empty_vao is None:
            self._empty_vao = ctx.vertex_array(prog, [])
        fbo = self._framebuffer(w, h)
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        ctx.disable(mgl.CULL_FACE | mgl.BLEND | mgl.DEPTH_TEST)
        bg = _rgb(scene.background)
        fbo.clear(bg[0], bg[1], bg[2], 0.0, depth=1.0)
        self._empty_vao.render(mgl.TRIANGLES, vertices=3)
        img = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32).reshape(h, w, 4)  # bottom row first
        return np.ascontiguousarray(img[::-1])

    def close(self):
        """Release every GL object and the context."""
        if self.ctx is None:
            return
        self._release_mesh()
        for _, tex in self._textures.values():
            tex.release()
        self._textures = {}
        for tex in self._pixel_textures.values():
            tex.release()
        self._pixel_textures = {}
        if self._empty_vao is not None:
            self._empty_vao.release()
            self._empty_vao = None
        for prog in self._programs.values():
            prog.release()
        self._programs = {}
        if self._fbo is not None:
            for a in (*self._fbo.color_attachments, self._fbo.depth_attachment):
                a.release()
            self._fbo.release()
            self._fbo = None
            self._fbo_size = None
        self.ctx.release()
        self.ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_DEFAULT: GLRenderer | None = None


def _default_renderer() -> GLRenderer:
    global _DEFAULT
    if _DEFAULT is None or _DEFAULT.ctx is None:
        _DEFAULT = GLRenderer()
    return _DEFAULT


def probe_context() -> dict:
    """Check that an OpenGL 3.3 context can be had and the shaders compile.

    **Returns:** a dict with the `renderer` string (e.g. `llvmpipe (LLVM 15.0.6,
    256 bits)`), `vendor`, `version` and `backend`. **Raises:** `GLUnavailable`
    with one line saying what is missing.
    """
    r = _default_renderer()
    try:
        for shading in _PROGRAMS:
            r.program(shading)
    except Exception as err:  # noqa: BLE001
        msg = " ".join(str(err).split())
        raise GLUnavailable(f"the GLSL shaders do not compile on {r.info['renderer']}: {msg}") from None
    return r.info


def render_glsl(scene, *, shading: str | None = None, components=None) -> np.ndarray:
    """Render `scene` with the GLSL reference shaders (a cached `GLRenderer`):
    `(H, W, 4)` float32, linear RGB and coverage alpha, top row first."""
    return _default_renderer().render(scene, shading=shading, components=components)
