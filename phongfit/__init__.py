"""phongfit: the Phong reflection model under Gouraud, Phong and flat shading, as a
differentiable JAX rasterizer checked against GLSL, and a material fitter."""

from importlib.metadata import PackageNotFoundError, version as _version

from ._fit import FitError as FitError, FitResult as FitResult, fit as fit
from ._fitplot import plot_fit_report as plot_fit_report
from ._geometry import Camera as Camera, look_at as look_at, perspective as perspective
from ._material import (
    AbstractLight as AbstractLight,
    DirectionalLight as DirectionalLight,
    Material as Material,
    PointLight as PointLight,
)
from ._misc import reflect as reflect, safe_normalize as safe_normalize, safe_pow as safe_pow
from ._raster import (
    Fragments as Fragments,
    capacity_for as capacity_for,
    fragment_count as fragment_count,
    gather_faces as gather_faces,
    interpolate as interpolate,
    rasterize as rasterize,
)
from ._render import (
    to_jax as to_jax,
    Geometry as Geometry,
    render as render,
    scene_capacity as scene_capacity,
    shade_fragments as shade_fragments,
    transform as transform,
)
from ._scene import (
    Mesh as Mesh,
    Scene as Scene,
    SceneError as SceneError,
    default_scene as default_scene,
    load_scene as load_scene,
)
from ._shading import light_factors as light_factors, shade as shade
from .io import ImageError as ImageError, load_image as load_image, save_image as save_image

try:
    __version__ = _version("phongfit")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.1.0"
