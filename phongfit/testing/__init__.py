"""Helpers for your own tests of code built on phongfit.

- `check_gradients`: JAX's derivatives against central finite differences in
  float64, argument leaf by argument leaf, with a message that names the leaf,
  the entry and both values.
- `assert_images_close`: the pixel-parity metric phongfit holds itself to
  against GLSL (coverage mismatch, then the 99.9th percentile of the colour
  difference on the eroded common coverage).
- `small_scene`: a tiny scene (an 80-triangle icosphere, 16x16 pixels) to build
  test cases from.

Installing phongfit also registers a pytest plugin with two fixtures,
`phongfit_scene` (the `small_scene` factory) and `phongfit_float64` (runs the
test under `jax.enable_x64(True)`). The core never imports this package.
"""

from ._gradients import check_gradients as check_gradients
from ._images import assert_images_close as assert_images_close
from ._scenes import SMALL_SCENE as SMALL_SCENE
from ._scenes import small_scene as small_scene
from ._scenes import sphere_normals as sphere_normals

__all__ = ["SMALL_SCENE", "assert_images_close", "check_gradients", "small_scene", "sphere_normals"]
