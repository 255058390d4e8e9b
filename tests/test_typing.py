"""The test suite's type check is on: jaxtyping's import hook wraps the phongfit
package in beartype (`--jaxtyping-packages` in pyproject.toml), so a wrong shape
or dtype at a public annotation raises while the tests run. These tests fail
when the hook is off (`-o addopts=""`: the option removed)."""

import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError

import phongfit as pf
from phongfit._raster import Fragments


def test_a_wrong_shape_is_refused_at_a_public_function():
    good = jnp.ones((4, 3))
    assert pf.safe_normalize(good).shape == (4, 3)  # Float[ArrayLike, "*batch 3"]
    with pytest.raises(TypeCheckError, match="safe_normalize"):
        pf.safe_normalize(jnp.ones((4, 2)))


def test_a_wrong_dtype_and_inconsistent_dims_are_refused():
    frags = Fragments(jnp.zeros((2, 2), jnp.int32), (jnp.zeros((2, 2)),) * 3, jnp.ones((2, 2)))
    with pytest.raises(TypeCheckError, match="rasterize"):  # faces: Int[..., "F 3"]
        pf.rasterize(jnp.ones((3, 4)), jnp.zeros((1, 3)), (2, 2))
    with pytest.raises(TypeCheckError, match="interpolate"):  # faces: (F, 3), not (1, 2)
        pf.interpolate(jnp.ones((3, 2)), frags, np.zeros((1, 2), np.int32))
    with pytest.raises(TypeCheckError, match="Fragments"):  # tri_id and depth: one (H, W)
        Fragments(jnp.zeros((2, 2), jnp.int32), (), jnp.ones((3, 3)))


def test_modules_imported_later_are_checked_too():
    """phongfit is a lazy package (PEP 562): submodules imported after the hook
    was installed are instrumented as well."""
    from phongfit.fit._params import LightColours

    with pytest.raises(TypeCheckError, match="LightColours"):
        LightColours(np.ones(2), np.ones(3), np.ones(3))
    # the scene's classes: a numpy leaf of the wrong shape
    scene = pf.default_scene()
    with pytest.raises(TypeCheckError, match="PointLight"):
        type(scene.lights[0])(np.ones(2), np.ones(3), np.ones(3), np.ones(3), np.ones(3))
