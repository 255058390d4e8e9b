"""phongfit: the Phong reflection model under Gouraud, Phong and flat shading, as a
differentiable JAX rasterizer checked against GLSL, and a material fitter.

The public names are imported on first use (PEP 562), so that `import
phongfit._cli` stays light: the command line installs its SIGINT / SIGTERM
handlers before JAX is imported (see `phongfit._signals`). `pf.render` etc. work
as if imported here; the block under `TYPE_CHECKING` is what static tools read,
and `_EXPORTS` must list the same names (tests/test_signals.py checks it).
"""

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from . import io as io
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
        Geometry as Geometry,
        render as render,
        scene_capacity as scene_capacity,
        shade_fragments as shade_fragments,
        to_jax as to_jax,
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

#: module -> the public names it defines (the same as the block above).
_EXPORTS = {
    "._fit": ("FitError", "FitResult", "fit"),
    "._fitplot": ("plot_fit_report",),
    "._geometry": ("Camera", "look_at", "perspective"),
    "._material": ("AbstractLight", "DirectionalLight", "Material", "PointLight"),
    "._misc": ("reflect", "safe_normalize", "safe_pow"),
    "._raster": ("Fragments", "capacity_for", "fragment_count", "gather_faces", "interpolate", "rasterize"),
    "._render": ("Geometry", "render", "scene_capacity", "shade_fragments", "to_jax", "transform"),
    "._scene": ("Mesh", "Scene", "SceneError", "default_scene", "load_scene"),
    "._shading": ("light_factors", "shade"),
    ".io": ("ImageError", "load_image", "save_image"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
_SUBMODULES = ("io",)

__all__ = sorted([*_WHERE, *_SUBMODULES])  # __version__ too is computed on first use


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("phongfit")
    except PackageNotFoundError:  # running from a source tree
        return "0.1.0"


def __getattr__(name: str):
    if name == "__version__":
        value = _version()
    elif name in _WHERE:
        value = getattr(importlib.import_module(_WHERE[name], __name__), name)
    elif name in _SUBMODULES or (name.startswith("_") and not name.startswith("__")):
        # a submodule (`pf.io`, and `pf._render` as the eager imports used to bind it)
        try:
            value = importlib.import_module("." + name, __name__)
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
