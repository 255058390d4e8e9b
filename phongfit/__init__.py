"""phongfit: the Phong reflection model under Gouraud, Phong and flat shading, as a
differentiable JAX rasterizer checked against GLSL, and a material fitter.

The public names are imported on first use (PEP 562), so that `import
phongfit._cli` stays light: the command line installs its SIGINT / SIGTERM
handlers before JAX is imported (see `phongfit._signals`). `pf.render` etc. work
as if imported here, and the first of them turns the persistent compilation
cache on (`phongfit._cache`); the block under `TYPE_CHECKING` is what static
tools read, and `_EXPORTS` lists the same names (tests/test_signals.py checks it).
"""

import importlib
import sys
import types
from typing import TYPE_CHECKING

from ._version import __version__ as __version__

if TYPE_CHECKING:  # pragma: no cover
    from . import io as io
    from ._cache import clear_caches as clear_caches
    from ._errors import PhongfitError as PhongfitError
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
    from ._render import to_jax as to_jax
    from ._scene import AbstractCamera as AbstractCamera
    from ._scene import AbstractLight as AbstractLight
    from ._scene import DirectionalLight as DirectionalLight
    from ._scene import Material as Material
    from ._scene import Mesh as Mesh
    from ._scene import NormalMap as NormalMap
    from ._scene import OrthographicCamera as OrthographicCamera
    from ._scene import PerspectiveCamera as PerspectiveCamera
    from ._scene import PointLight as PointLight
    from ._scene import SceneError as SceneError
    from ._scene import look_at as look_at
    from ._scene import orthographic as orthographic
    from ._scene import perspective as perspective
    from ._scene_io import Scene as Scene
    from ._scene_io import default_scene as default_scene
    from ._scene_io import load_scene as load_scene
    from ._shading import light_factors as light_factors
    from ._shading import shade as shade
    from ._texture import Texture as Texture
    from .batch import fit_many as fit_many
    from .datasets import DatasetError as DatasetError
    from .datasets import load_photometric_stereo as load_photometric_stereo
    from .fit import FitError as FitError
    from .fit import FitResult as FitResult
    from .fit import fit as fit
    from .io import ImageError as ImageError
    from .io import load_image as load_image
    from .io import load_mask as load_mask
    from .io import load_normal_map as load_normal_map
    from .io import save_image as save_image
    from .photometric import Capture as Capture
    from .photometric import photometric_stereo as photometric_stereo

#: module -> the public names it defines (the same as the block above).
_EXPORTS = {
    "._cache": ('clear_caches',),
    "._errors": ('PhongfitError',),
    "._fitplot": ('plot_fit_report',),
    "._geometry": ('Geometry', 'transform',),
    "._numerics": ('reflect', 'safe_normalize', 'safe_pow',),
    "._raster": ('Fragments', 'fragment_count', 'gather_faces', 'interpolate', 'rasterize',),
    "._render": ('render', 'to_jax',),
    "._scene": ('AbstractCamera', 'AbstractLight', 'DirectionalLight', 'Material', 'Mesh', 'NormalMap', 'OrthographicCamera', 'PerspectiveCamera', 'PointLight', 'SceneError', 'look_at', 'orthographic', 'perspective',),
    "._scene_io": ('Scene', 'default_scene', 'load_scene',),
    "._shading": ('light_factors', 'shade',),
    "._texture": ('Texture',),
    ".datasets": ('DatasetError', 'load_photometric_stereo',),
    ".batch": ('fit_many',),
    ".fit": ('FitError', 'FitResult', 'fit',),
    ".io": ('ImageError', 'load_image', 'load_mask', 'load_normal_map', 'save_image',),
    ".photometric": ('Capture', 'photometric_stereo',),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
_SUBMODULES = ("io",)

__all__ = sorted(_WHERE)


def _load(module: str):
    importlib.import_module("._cache", __name__).enable()  # programs kept between processes
    return importlib.import_module(module, __name__)


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(_load(_WHERE[name]), name)
    elif name in _SUBMODULES or (name.startswith("_") and not name.startswith("__")):
        # a submodule (`pf.io`, and `pf._render` as the eager imports used to bind it)
        try:
            value = _load("." + name) if name in _SUBMODULES else importlib.import_module("." + name, __name__)
        except ModuleNotFoundError as err:
            if err.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """`phongfit.fit` stays the function when the `phongfit.fit` package is
    imported (the import system binds a subpackage on its parent), as it was
    with the eager imports."""

    def __setattr__(self, name, value):
        if name in _WHERE and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
