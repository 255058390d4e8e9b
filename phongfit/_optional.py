"""Optional dependencies: imported only when their feature is used."""

import importlib

from ._errors import PhongfitError


class MissingExtra(PhongfitError, ImportError):
    """An optional dependency is missing; the message says which extra to install."""


_EXTRAS = {"moderngl": "glsl", "glcontext": "glsl", "mitsuba": "mitsuba", "drjit": "mitsuba"}


def require(module: str):
    """Import `module`, or raise `MissingExtra` with one line naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        extra = _EXTRAS.get(module.split(".")[0], "all")
        raise MissingExtra(
            f"{module} is not installed ({err}); install it with: pip install 'phongfit[{extra}]'"
        ) from None
