"""Imported once by tests/_bounded.py's fork server: what the cases use, so that
a forked case starts in milliseconds instead of seconds."""

import _bounded  # noqa: F401
import OpenEXR  # noqa: F401

import phongfit._cli  # noqa: F401
import phongfit._jsonio  # noqa: F401
import phongfit._render  # noqa: F401
import phongfit._scene  # noqa: F401
import phongfit.fit  # noqa: F401
import phongfit.io  # noqa: F401
from phongfit.io import _image

_image._colour()
