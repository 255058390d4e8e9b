"""phongfit.testing checks itself: an injected wrong derivative and a one-pixel
shift must fail, with messages that name what failed; their correct twins pass;
the pytest plugin loads without JAX and its fixtures work in a fresh pytest."""

import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _typecheck import annotations_unchecked

import phongfit as pf
from phongfit.gl._parity import erode8
from phongfit.testing import assert_images_close, check_gradients, small_scene

pytest_plugins = ["pytester"]

WEIGHTS = np.array([0.7, 1.3, 2.1])


def _square(factor):
    """x^2 whose JVP is `factor` times the true one (factor 1: correct)."""

    @jax.custom_jvp
    def square(x):
        return x * x

    @square.defjvp
    def _(primals, tangents):
        (x,), (t,) = primals, tangents
        return x * x, factor * 2 * x * t

    return square


def _loss(square):
    """A scalar function of a whole scene that reads only its diffuse colour."""

    def f(scene):
        return jnp.sum(WEIGHTS * square(scene.material.rho_d)) + jnp.sum(scene.material.rho_s)

    return f


def _numbers(line):
    return {k: float(v) for k, v in re.findall(r"\b(AD|FD) (-?[0-9.]+(?:e[-+]?\d+)?)", line)}


def test_wrong_derivative_fails_naming_the_leaf():
    """The JVP of x^2 is 1.5 times too large: both modes fail at each entry of
    material.rho_d and print the AD and FD values, 1.5 * 2 w x and 2 w x."""
    scene = small_scene()
    with pytest.raises(AssertionError) as err:
        check_gradients(_loss(_square(1.5)), scene)
    msg = str(err.value)
    rho_d = np.asarray(scene.material.rho_d)
    for j in range(3):
        for mode in ("fwd", "rev"):
            (line,) = [s for s in msg.splitlines() if s.strip().startswith(mode) and f"args[0].material.rho_d[{j}]:" in s]
            got = _numbers(line)
            exact = 2 * WEIGHTS[j] * rho_d[j]
            assert got["AD"] == pytest.approx(1.5 * exact, rel=1e-8), line
            assert got["FD"] == pytest.approx(exact, rel=1e-6), line
    assert "6 derivative(s)" in msg  # nothing else (rho_s, the mesh, the lights) is blamed
    assert "float64 output" in msg


def test_correct_twin_passes():
    check_gradients(_loss(_square(1.0)), small_scene(), order=2)


def test_array_output_names_the_output_entry():
    square = _square(3.0)
    with pytest.raises(AssertionError, match=r"fwd \(jvp\) at args\[0\]\[2\]: output\[2\]: AD 6, FD 2"):
        check_gradients(square, np.array([0.0, 2.0, 1.0]), modes="fwd")
    check_gradients(_square(1.0), np.array([0.0, 2.0, 1.0]))


def test_big_leaf_random_directions():
    """A leaf over max_entries is checked along random directions, which still
    catch a wrong derivative, and say so."""
    x = np.linspace(-1.0, 1.0, 40)
    with pytest.raises(AssertionError, match="along random direction 1 of 4"):
        check_gradients(lambda v: jnp.sum(_square(1.01)(v)), x, max_entries=4)
    check_gradients(lambda v: jnp.sum(_square(1.0)(v)), x, max_entries=4)


def test_second_order():
    """Right first derivative, wrong second: only order=2 sees it."""

    @jax.custom_jvp
    def cube(x):
        return x**3

    @cube.defjvp
    def _(primals, tangents):
        (x,), (t,) = primals, tangents
        return x**3, 3 * jax.lax.stop_gradient(x) ** 2 * t  # second derivative 0, not 6x

    x = np.array([0.5, -1.5])
    check_gradients(cube, x, order=1)
    with pytest.raises(AssertionError, match=r"of the JVP of f along a random tangent at args\[0\]\[0\]"):
        check_gradients(cube, x, order=2, modes="fwd")
    with pytest.raises(AssertionError, match=r"of the VJP of f of a random cotangent at args\[0\]\[1\]"):
        check_gradients(cube, x, order=2, modes="rev")


def test_runs_in_float64_when_x64_is_off():
    """Float32 inputs with x64 off: the check runs in float64 (float64
    tolerances) and leaves the setting as it was."""
    with jax.enable_x64(False):
        x = jnp.array([0.3, 0.7], jnp.float32)
        check_gradients(lambda v: jnp.sum(jnp.sin(v) ** 2), x)
        with pytest.raises(AssertionError, match="float64 output"):
            check_gradients(lambda v: jnp.sum(_square(1.001)(v)), x)
        assert not jax.config.jax_enable_x64


def test_float32_output_gets_float32_tolerances():
    f = lambda v: jnp.sin(v).astype(jnp.float32)  # noqa: E731
    check_gradients(f, np.array([0.3, 0.7]))
    with pytest.raises(AssertionError, match="float32 output; eps 0.001, rtol 0.01"):
        check_gradients(lambda v: _square(1.1)(v).astype(jnp.float32), np.array([0.3, 0.7]))


def test_bad_arguments():
    with pytest.raises(ValueError, match="order"):
        check_gradients(jnp.sin, 1.0, order=0)
    with pytest.raises(ValueError, match="modes"):
        check_gradients(jnp.sin, 1.0, modes=("bwd",))
    with pytest.raises(ValueError, match="no floating leaves"):
        check_gradients(lambda n: jnp.sin(n * 1.0), 3)
    with pytest.raises(TypeError, match="not a floating array"):
        check_gradients(lambda x: jnp.round(x).astype(jnp.int32), 1.0)


# -- assert_images_close ---------------------------------------------------------


@pytest.fixture(scope="module")
def image():
    return np.asarray(pf.render(small_scene(camera={"width": 32, "height": 32})))


def test_identical_images_pass(image):
    stats = assert_images_close(image, image.copy())
    assert stats["coverage_mismatch"] == 0 and stats["p999"] == 0.0 and stats["eroded"] > 200


def test_one_pixel_shift_fails_on_coverage(image):
    shifted = np.roll(image, 1, axis=1)
    with pytest.raises(AssertionError, match=r"coverage: \d+\.\d+% of the pixels \(\d+ of 1024\) are covered") as err:
        assert_images_close(shifted, image)
    n = int(re.search(r"\((\d+) of 1024\)", str(err.value)).group(1))
    assert n == int(((shifted[..., 3] > 0.5) != (image[..., 3] > 0.5)).sum()) > 2


def test_colour_offset_fails_p999(image):
    offset = image.copy()
    offset[..., :3] += 2e-3
    with pytest.raises(AssertionError, match=r"p999: .* is 0\.002, allowed 0\.001") as err:
        assert_images_close(offset, image)
    assert "coverage:" not in str(err.value)
    small = image.copy()
    small[..., :3] += 5e-4
    assert_images_close(small, image)


def test_flat_ties(image):
    """A few pixels off by a face-to-face step: the 99.9th percentile fails, the
    flat rule (fraction over the tolerance) passes up to its limit."""
    stats = assert_images_close(image, image)
    inner = np.argwhere(erode8(image[..., 3] > 0.5))[::41][:2]  # 2 pixels of the eroded coverage
    assert len(inner) == 2
    ties = image.copy()
    ties[inner[:, 0], inner[:, 1], 0] += 0.05
    with pytest.raises(AssertionError, match="p999"):
        assert_images_close(ties, image)
    out = assert_images_close(ties, image, flat_ties=1e-2)
    assert out["frac_over_tol"] == pytest.approx(2 / stats["eroded"])
    with pytest.raises(AssertionError, match=r"flat_ties: .* differ by more than 0\.001, allowed 0\.1000%"):
        assert_images_close(ties, image, flat_ties=1e-3)


def test_non_finite_fails(image):
    bad = image.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(AssertionError, match="actual has 1 pixel"):
        assert_images_close(bad, image)
    # an (H, W) image breaks the annotation: the function's own check, as a user meets it
    with annotations_unchecked(), pytest.raises(ValueError, match=r"expected an \(H, W, 4\)"):
        assert_images_close(image[..., 0], image[..., 0])


# -- the plugin ------------------------------------------------------------------


def test_small_scene():
    scene = small_scene(camera={"width": 24}, material={"shininess": 40.0})
    assert (scene.mesh.num_vertices, scene.mesh.num_faces) == (42, 80)
    assert (scene.camera.width, scene.camera.height) == (24, 16)
    assert np.allclose(scene.camera.eye, [0.3, 0.4, 3.5]) and float(scene.material.shininess) == 40.0
    with pytest.raises(pf.SceneError, match="material.shininess"):
        small_scene(material={"shininess": -1.0})


def test_fixture_is_the_factory(phongfit_scene):
    assert phongfit_scene is small_scene
    assert phongfit_scene(shading="flat").shading == "flat"


def test_plugin_loads_without_jax():
    code = "import sys, _phongfit_pytestplugin; print([m for m in ('jax', 'phongfit', 'numpy') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_plugin_in_a_fresh_pytest(pytester):
    """The entry point registers the fixtures in any pytest run; phongfit_float64
    turns x64 on for its test only."""
    pytester.makepyfile(
        """
        import jax, jax.numpy as jnp

        def test_scene(phongfit_scene):
            assert phongfit_scene(camera={"width": 8}).camera.width == 8

        def test_float64(phongfit_float64):
            assert jax.config.jax_enable_x64 and jnp.ones(()).dtype == jnp.float64

        def test_default_after():
            assert not jax.config.jax_enable_x64
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-p", "no:xdist")
    result.assert_outcomes(passed=3)
