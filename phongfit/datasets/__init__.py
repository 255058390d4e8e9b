"""Readers for datasets of real photographs, as plain numpy data (no JAX): the
scenes and targets are made from them elsewhere."""

from ._diligent import DatasetError as DatasetError
from ._diligent import PhotometricStereoData as PhotometricStereoData
from ._diligent import read_photometric_stereo as read_photometric_stereo
