"""Photometric stereo: per-pixel normals and diffuse colour, and a shared specular
lobe, from photographs under known directional lights (`photometric_stereo`).

The names are imported on first use (PEP 562), so that the command line's parser
can register `phongfit photometric-stereo` (`._command`) without importing the
solver."""

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from ._capture import Capture as Capture
    from ._capture import photometric_stereo as photometric_stereo
    from ._data import CaptureData as CaptureData
    from ._data import CaptureError as CaptureError
    from ._data import capture_from_arrays as capture_from_arrays
    from ._data import read_capture as read_capture
    from ._solve import woodham as woodham

_WHERE = {
    "Capture": "._capture",
    "photometric_stereo": "._capture",
    "CaptureData": "._data",
    "CaptureError": "._data",
    "capture_from_arrays": "._data",
    "read_capture": "._data",
    "woodham": "._solve",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name], __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
