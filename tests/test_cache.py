"""Compiled programs kept between processes (docs/conventions.md section 9): on by
default in $PHONGFIT_CACHE_DIR, off with PHONGFIT_CACHE_DIR=off, and a second
process loads the programs the first compiled without tracing them."""

import os
import subprocess
import sys

import pytest

CODE = """
import json, jax, numpy as np
traces = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: traces.append(name) if name.endswith("jaxpr_trace_duration") else None)
import phongfit as pf
scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 1}, camera={"width": 12, "height": 10})
target = np.asarray(pf.render(scene.replace(material={"rho_d": 0.5})))
r = pf.fit(scene, target, free=["rho_d"])
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir, "compile": r.compile_seconds,
                  "traces": len(traces), "material": r.material}))
"""


def _run(env_value, tmp_path):
    env = {**os.environ, "PHONGFIT_CACHE_DIR": env_value, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr
    import json

    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_second_process_loads_the_programs(tmp_path):
    folder = tmp_path / "cache"
    first = _run(str(folder), tmp_path)
    assert first["dir"] == str(folder)
    entries = _files(folder / "programs")
    assert len(entries) >= 5  # visibility, shading, precomputation, solve, statistics
    assert first["traces"] >= 5
    second = _run(str(folder), tmp_path)
    assert _files(folder / "programs") == entries  # nothing new was compiled
    assert second["traces"] == 0  # loaded, not traced
    assert second["compile"] < first["compile"]
    assert second["material"] == first["material"]


def _files(folder):
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def test_an_unreadable_program_is_compiled_again(tmp_path):
    folder = tmp_path / "cache"
    first = _run(str(folder), tmp_path)
    for name in _files(folder / "programs"):
        (folder / "programs" / name).write_bytes(b"not a program")
    second = _run(str(folder), tmp_path)
    assert second["traces"] == first["traces"]
    assert second["material"] == first["material"]
    assert all((folder / "programs" / name).stat().st_size > 1000 for name in _files(folder / "programs"))


def test_debug_nans_traces_as_usual(tmp_path):
    folder = tmp_path / "cache"
    _run(str(folder), tmp_path)
    env = {**os.environ, "PHONGFIT_CACHE_DIR": str(folder), "JAX_PLATFORMS": "cpu", "JAX_DEBUG_NANS": "1"}
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr
    import json

    assert json.loads(out.stdout.strip().splitlines()[-1])["traces"] >= 5


def test_off_leaves_jax_alone(tmp_path):
    env = {**os.environ, "PHONGFIT_CACHE_DIR": "off"}
    code = "import jax, phongfit; print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "None"
