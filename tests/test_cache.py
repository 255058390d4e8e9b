"""The persistent compilation cache (docs/conventions.md section 9): on by default
in $PHONGFIT_CACHE_DIR, off with PHONGFIT_CACHE_DIR=off, and a second process
loads the programs the first compiled."""

import os
import subprocess
import sys

import pytest

CODE = """
import json, jax, numpy as np, phongfit as pf
scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 1}, camera={"width": 12, "height": 10})
target = np.asarray(pf.render(scene.replace(material={"rho_d": 0.5})))
r = pf.fit(scene, target, free=["rho_d"])
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir, "compile": r.compile_seconds}))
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
    entries = sorted(os.listdir(folder))
    assert len(entries) >= 4  # visibility, shading, precomputation, solve, statistics
    second = _run(str(folder), tmp_path)
    assert sorted(os.listdir(folder)) == entries  # nothing new was compiled
    assert second["compile"] < first["compile"]


def test_off_leaves_jax_alone(tmp_path):
    env = {**os.environ, "PHONGFIT_CACHE_DIR": "off"}
    code = "import jax, phongfit; print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "None"
