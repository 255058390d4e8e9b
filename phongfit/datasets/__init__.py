"""Datasets of real photographs: `read_photometric_stereo` reads a folder as plain
numpy data (no JAX); `load_photometric_stereo` makes phongfit scenes and targets
of it."""

from ._diligent import DatasetError as DatasetError
from ._diligent import PhotometricStereoData as PhotometricStereoData
from ._diligent import read_photometric_stereo as read_photometric_stereo
from ._photometric import load_photometric_stereo as load_photometric_stereo
