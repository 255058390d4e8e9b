"""Test configuration: float64 on (float32 is tested by passing dtype explicitly),
and session-wide fixtures for the optional backends."""

import os
import signal

import jax

jax.config.update("jax_enable_x64", True)
# Mixing float32 and float64 (or int and float) silently is a bug in a library
# that promises both dtypes: the suite runs with JAX's strict promotion.
jax.config.update("jax_numpy_dtype_promotion", "strict")

import pytest  # noqa: E402

# Each pytest-xdist worker keeps a phongfit cache of its own (the folder named by
# PHONGFIT_CACHE_DIR, or the default, with "-gw0", "-gw1" appended), and so do the
# children it starts: two workers never write and read one program or XLA entry at
# once. (The silent worker deaths of earlier full runs, first suspected here,
# were memory maps running out: see `_bounded_memory_maps` below.)
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
_CACHE = os.environ.get("PHONGFIT_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "phongfit"))
if _WORKER and _CACHE.strip().lower() not in ("", "0", "off", "false", "no", "none"):
    os.environ["PHONGFIT_CACHE_DIR"] = os.path.abspath(os.path.expanduser(_CACHE)).rstrip(os.sep) + "-" + _WORKER

DATA = os.path.join(os.path.dirname(__file__), "data")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="session")
def diligent_folder():
    """The shared DiLiGenT ball (`PHONGFIT_DILIGENT`, else ../shared/data/diligent_ball
    beside the repository); the test is skipped where it is absent (its licence keeps
    it out of the repository)."""
    folder = os.path.normpath(os.environ.get("PHONGFIT_DILIGENT") or os.path.join(REPO, "..", "shared", "data", "diligent_ball"))
    if not os.path.isfile(os.path.join(folder, "filenames.txt")):
        pytest.skip(f"no DiLiGenT photographs at {folder} (set PHONGFIT_DILIGENT to the folder)")
    return folder


# A suite started in the background of a non-interactive shell (`make test &`)
# inherits SIGINT ignored, and so would every child it starts: the tests that
# interrupt a `phongfit` child with SIGINT would then wait for nothing. A handled
# SIGINT is reset to the default in a child (an ignored one stays ignored).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def gl_available():
    """Skip (not fail) where no OpenGL context can be had; CI installs Mesa's EGL,
    and sets PHONGFIT_REQUIRE_GL=1 so that a missing context fails there."""
    try:
        from phongfit.gl import probe_context

        probe_context()
    except Exception as err:  # noqa: BLE001
        if os.environ.get("PHONGFIT_REQUIRE_GL"):
            raise
        pytest.skip(f"no OpenGL context: {err}")
    return True


@pytest.fixture(scope="session")
def mitsuba_available():
    try:
        import phongfit.mitsuba as pfm

        pfm.require_mitsuba()
    except Exception as err:  # noqa: BLE001
        if os.environ.get("PHONGFIT_REQUIRE_MITSUBA"):
            raise
        pytest.skip(f"Mitsuba unavailable: {err}")
    return True


# Each compiled program holds memory maps of its own (a render: ~500), and a
# process may hold 65,530 (vm.max_map_count): an xdist worker that keeps every
# program of ~600 tests passes it, and then XLA ("Failed to materialize symbols"),
# malloc (SystemError) and finally the worker itself (a silent exit) fail -- the
# random "node down" of earlier full runs. phongfit drops its own programs at half
# the limit (`_cache.MAP_BUDGET`); the tests' own jits are JAX's to keep, so after
# any test that leaves the worker above this many maps, every cache is cleared.
_MAPS_AFTER_A_TEST = 16_000


@pytest.fixture(autouse=True)
def _bounded_memory_maps():
    yield
    from phongfit import _cache

    used = _cache.maps_in_use()
    if used is not None and used > _MAPS_AFTER_A_TEST:
        _cache.clear_caches()


def pytest_collection_modifyitems(config, items):
    """A test that asks for a back end's fixture carries its marker, so that
    `make test-fast` (-m "not slow and not gl and not mitsuba") leaves it out."""
    for item in items:
        names = getattr(item, "fixturenames", ())
        if "gl_available" in names:
            item.add_marker(pytest.mark.gl)
        if "mitsuba_available" in names:
            item.add_marker(pytest.mark.mitsuba)
