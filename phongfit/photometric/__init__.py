"""Photometric stereo: per-pixel normals and diffuse colour, and a shared specular
lobe, from photographs under known directional lights (`photometric_stereo`)."""

from ._capture import Capture as Capture
from ._capture import photometric_stereo as photometric_stereo
from ._data import CaptureData as CaptureData
from ._data import CaptureError as CaptureError
from ._data import capture_from_arrays as capture_from_arrays
from ._data import read_capture as read_capture
from ._solve import woodham as woodham
