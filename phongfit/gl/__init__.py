"""The GLSL reference renderer (optional: `pip install 'phongfit[glsl]'`).

The shaders in phongfit/shaders/ (the seed's file names) run through moderngl on
a headless EGL context; the images have the layout of `phongfit.render`. It draws
meshes (every scheme, textures, normal maps) and normal-map geometry
(`phongfit.NormalMap`, with per-pixel `rho_d`, `rho_s`, `shininess` maps or without: a full-screen
pass, "phong" only). moderngl is imported only when a context is made.

    from phongfit.gl import render_glsl
    image = render_glsl(scene, shading="phong")   # (H, W, 4) float32, top row first
"""

from ._renderer import MAX_LIGHTS as MAX_LIGHTS
from ._renderer import SHADER_DIR as SHADER_DIR
from ._renderer import GLRenderer as GLRenderer
from ._renderer import GLUnavailable as GLUnavailable
from ._renderer import probe_context as probe_context
from ._renderer import read_shader as read_shader
from ._renderer import render_glsl as render_glsl

__all__ = ["GLRenderer", "GLUnavailable", "MAX_LIGHTS", "SHADER_DIR", "probe_context", "read_shader", "render_glsl"]
