"""Optional dependencies: imported only when their feature is used.

The core install (`pip install phongfit`) renders, fits, reads and writes scene
files and EXR, PNG and NPY images. Each other feature names the extra that
installs what it needs (pyproject.toml's `[project.optional-dependencies]`):

| extra | installs | for |
|---|---|---|
| `plot` | matplotlib | report figures (`plot_fit_report`, `phongfit fit --plot`) |
| `mesh` | trimesh, plyfile | PLY and STL mesh files (OBJ and OFF need nothing) |
| `tiff` | tifffile | TIFF images |
| `jpeg` | Pillow | JPEG images (read only) |
| `progress` | rich | live progress bars on a terminal (without it: none, nothing else changes) |
| `demo` | matplotlib, rich | `phongfit demo` |
| `photo` | scipy | MATLAB `.mat` normal maps (scipy comes with JAX today) |
| `glsl`, `mitsuba`, `dask` | moderngl; Mitsuba 3; Dask distributed | the other backends and executors |
| `all` | everything, the development and documentation tools too | `make demo`, `make test` |
"""

import importlib
import importlib.util
import sys
import types

from ._errors import PhongfitError


class MissingExtra(PhongfitError, ImportError):
    """An optional dependency is missing; the message says which extra to install."""


_EXTRAS = {
    "moderngl": "glsl",
    "glcontext": "glsl",
    "mitsuba": "mitsuba",
    "drjit": "mitsuba",
    "matplotlib": "plot",
    "trimesh": "mesh",
    "plyfile": "mesh",
    "tifffile": "tiff",
    "PIL": "jpeg",
    "rich": "progress",
    "dask": "dask",
    "distributed": "dask",
    "scipy": "photo",
}


_DISTRIBUTIONS = {"PIL": "Pillow"}  # where the import name is not the package's


def extra_of(module: str) -> str:
    """The extra that installs `module` ("all" for one not listed)."""
    return _EXTRAS.get(module.split(".")[0], "all")


def missing(module: str, why: str, what: str | None = None, extra: str | None = None) -> MissingExtra:
    """The one-line `MissingExtra` for `module` (`what`: the feature that needs it)."""
    extra = extra or extra_of(module)
    top = module.split(".")[0]
    head = f"{what} needs {_DISTRIBUTIONS.get(top, top)}, which" if what else module
    return MissingExtra(f"{head} is not installed ({why}); install it with: pip install 'phongfit[{extra}]'")


def _stand_in(name: str) -> bool:
    """Whether `sys.modules` holds something that is not a module under `name`:
    colour-science's `colour.plotting`, imported with `colour` when matplotlib is
    missing, puts `unittest.mock.MagicMock()`s there for matplotlib and its
    submodules, which `import matplotlib` would then hand back."""
    found = sys.modules.get(name)
    return found is not None and not isinstance(found, types.ModuleType)


def require(module: str, what: str | None = None, extra: str | None = None):
    """Import `module`, or raise `MissingExtra` with one line naming the extra."""
    top = module.split(".")[0]
    if _stand_in(top) or _stand_in(module):
        raise missing(module, f"No module named {top!r}", what, extra)
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise missing(module, str(err) or type(err).__name__, what, extra) from None


def available(module: str) -> bool:
    """Whether `module` can be imported, without importing it (its top-level
    package is looked up only)."""
    top = module.split(".")[0]
    if _stand_in(top):
        return False
    try:
        return importlib.util.find_spec(top) is not None
    except (ImportError, ValueError, AttributeError):
        return False


def check(module: str, what: str | None = None, extra: str | None = None) -> None:
    """Raise `MissingExtra` now when `module` is not installed, without importing
    it (for a command that would otherwise find out after its long work)."""
    if not available(module):
        raise missing(module, f"No module named {module.split('.')[0]!r}", what, extra)
