"""phongfit: the Phong reflection model under Gouraud, Phong and flat shading, as a
differentiable JAX rasterizer checked against GLSL, and a material fitter."""

from ._fitplot import plot_fit_report as plot_fit_report
from ._geometry import Geometry as Geometry, transform as transform
from ._numerics import reflect as reflect, safe_normalize as safe_normalize, safe_pow as safe_pow
from ._raster import (
    Fragments as Fragments,
    fragment_count as fragment_count,
    gather_faces as gather_faces,
    interpolate as interpolate,
    rasterize as rasterize,
)
from ._render import render as render, scene_capacity as scene_capacity, to_jax as to_jax
from ._scene import (
    AbstractCamera as AbstractCamera,
    AbstractLight as AbstractLight,
    Camera as Camera,
    DirectionalLight as DirectionalLight,
    Material as Material,
    Mesh as Mesh,
    NormalMap as NormalMap,
    OrthographicCamera as OrthographicCamera,
    PerspectiveCamera as PerspectiveCamera,
    PointLight as PointLight,
    Scene as Scene,
    SceneError as SceneError,
    look_at as look_at,
    orthographic as orthographic,
    perspective as perspective,
)
from ._scene_io import default_scene as default_scene, load_scene as load_scene
from ._shading import light_factors as light_factors, shade as shade
from ._version import __version__ as __version__
from .fit import FitError as FitError, FitResult as FitResult, fit as fit
from .datasets import DatasetError as DatasetError, load_photometric_stereo as load_photometric_stereo
from .io import (
    ImageError as ImageError,
    load_image as load_image,
    load_mask as load_mask,
    load_normal_map as load_normal_map,
    save_image as save_image,
)

__all__ = [
    "AbstractCamera",
    "AbstractLight",
    "Camera",
    "DatasetError",
    "DirectionalLight",
    "FitError",
    "FitResult",
    "Fragments",
    "Geometry",
    "ImageError",
    "Material",
    "Mesh",
    "NormalMap",
    "OrthographicCamera",
    "PerspectiveCamera",
    "PointLight",
    "Scene",
    "SceneError",
    "default_scene",
    "fit",
    "fragment_count",
    "gather_faces",
    "interpolate",
    "light_factors",
    "load_image",
    "load_mask",
    "load_normal_map",
    "load_photometric_stereo",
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
