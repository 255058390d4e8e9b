"""phongfit: the Phong reflection model under Gouraud, Phong and flat shading, as a
differentiable JAX rasterizer checked against GLSL, and a material fitter."""


from . import _cache
from ._fitplot import plot_fit_report as plot_fit_report
from ._geometry import Geometry as Geometry
from ._geometry import transform as transform
from ._numerics import reflect as reflect
from ._numerics import safe_normalize as safe_normalize
from ._numerics import safe_pow as safe_pow
from ._raster import Fragments as Fragments
from ._raster import fragment_count as fragment_count
from ._raster import gather_faces as gather_faces
from ._raster import interpolate as interpolate
from ._raster import rasterize as rasterize
from ._render import render as render
from ._render import scene_capacity as scene_capacity
from ._render import to_jax as to_jax
from ._scene import AbstractCamera as AbstractCamera
from ._scene import AbstractLight as AbstractLight
from ._scene import Camera as Camera
from ._scene import DirectionalLight as DirectionalLight
from ._scene import Material as Material
from ._scene import Mesh as Mesh
from ._scene import OrthographicCamera as OrthographicCamera
from ._scene import PerspectiveCamera as PerspectiveCamera
from ._scene import PointLight as PointLight
from ._scene import Scene as Scene
from ._scene import SceneError as SceneError
from ._scene import look_at as look_at
from ._scene import orthographic as orthographic
from ._scene import perspective as perspective
from ._scene_io import default_scene as default_scene
from ._scene_io import load_scene as load_scene
from ._shading import light_factors as light_factors
from ._shading import shade as shade
from ._version import __version__ as __version__
from .batch import fit_many as fit_many
from .fit import FitError as FitError
from .fit import FitResult as FitResult
from .fit import fit as fit
from .io import ImageError as ImageError
from .io import load_image as load_image
from .io import save_image as save_image

_cache.enable()  # compiled programs are kept between processes ($PHONGFIT_CACHE_DIR)

__all__ = [
    "AbstractCamera",
    "AbstractLight",
    "Camera",
    "DirectionalLight",
    "FitError",
    "FitResult",
    "Fragments",
    "Geometry",
    "ImageError",
    "Material",
    "Mesh",
    "OrthographicCamera",
    "PerspectiveCamera",
    "PointLight",
    "Scene",
    "SceneError",
    "default_scene",
    "fit",
    "fit_many",
    "fragment_count",
    "gather_faces",
    "interpolate",
    "light_factors",
    "load_image",
    "load_scene",
    "look_at",
    "orthographic",
    "perspective",
    "plot_fit_report",
    "rasterize",
    "reflect",
    "render",
    "safe_normalize",
    "safe_pow",
    "save_image",
    "scene_capacity",
    "shade",
    "to_jax",
    "transform",
]
