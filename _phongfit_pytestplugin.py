"""phongfit's pytest plugin (registered by the `pytest11` entry point): the
fixtures `phongfit_scene` and `phongfit_float64`.

A top-level module, not part of the `phongfit` package, so that pytest can load
it without importing phongfit or JAX: every pytest run in an environment where
phongfit is installed loads it, and only a test that asks for a fixture pays
for the import (hypothesis's plugin is shipped the same way).
"""

import pytest

__all__ = ["phongfit_float64", "phongfit_scene"]


@pytest.fixture
def phongfit_scene():
    """A factory of small scenes: `phongfit_scene(**changes)` is
    `phongfit.testing.small_scene(**changes)`, an 80-triangle icosphere in a
    16x16 image under one point light, with scene-file keys changed
    (`phongfit_scene(shading="flat", material={"shininess": 40.0})`).

        def test_flat_is_piecewise_constant(phongfit_scene):
            img = phongfit.render(phongfit_scene(shading="flat"))
    """
    from phongfit.testing import small_scene

    return small_scene


@pytest.fixture
def phongfit_float64():
    """Run the test under `jax.enable_x64(True)`: JAX's default float dtype is
    float64 inside it, and the setting is restored afterwards.

        def test_in_float64(phongfit_float64):
            assert jnp.ones(()).dtype == jnp.float64
    """
    import jax

    with jax.enable_x64(True):
        yield
