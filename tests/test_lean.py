"""The core install (`pip install phongfit`, no extras): `import phongfit`, render,
fit, scene files, PNG / EXR images and the command line's render and fit work
without any optional package, and each feature that needs an extra says which
one, in one line (phongfit/_optional.py). The optional packages are refused
in a subprocess by a meta-path finder, as if they were not installed."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: What the core install does not have (the extras' packages, the test tools).
BLOCKED = ("matplotlib", "trimesh", "plyfile", "tifffile", "rich", "PIL", "moderngl", "glcontext", "mitsuba",
           "drjit", "dask", "distributed", "pytest", "hypothesis", "beartype")

CHILD = r'''
import json, os, sys

BLOCKED = set(sys.argv[2].split(","))


class Refuse:
    """A meta-path finder that refuses the optional packages (as if not installed)."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, Refuse())
os.chdir(sys.argv[1])
out = {}

import numpy as np
import phongfit as pf
from phongfit import _cli
from phongfit._optional import MissingExtra

scene = pf.default_scene(camera={"width": 24, "height": 20})  # the blob: the numpy icosphere
with open("scene.json", "w") as f:
    json.dump(scene.to_dict(), f)
scene = pf.load_scene("scene.json")
truth = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 30.0}
image = np.asarray(pf.render(scene.replace(material=truth)))
pf.save_image("t.exr", image)
pf.save_image("t.png", image)
out["exr_max_diff"] = float(np.max(np.abs(pf.load_image("t.exr") - image)))
png = pf.load_image("t.png")
out["png_shape"] = list(png.shape)
out["png_max_diff"] = float(np.max(np.abs(png[..., 3] - image[..., 3])))
result = pf.fit(scene, pf.load_image("t.exr"))
out["fit_shininess"] = float(result.material["shininess"])
out["fit_many"] = [sorted(line) for line in pf.fit_many([{"id": 0, "scene": scene, "target": image}], progress=True)]
out["cli_render"] = _cli.main(["render", "scene.json", "--out", "r.png"])
out["cli_fit"] = _cli.main(["fit", "scene.json", "--target", "t.exr", "--out", "r.json"])
out["cli_fit_written"] = os.path.exists("r.json")
with open("jobs.jsonl", "w") as f:
    f.write(json.dumps({"id": 0, "scene": "scene.json", "target": "t.exr"}) + "\n")
out["cli_fit_many"] = _cli.main(["fit-many", "jobs.jsonl", "--out", "results.jsonl"])
with open("results.jsonl") as f:
    out["cli_fit_many_lines"] = [sorted(json.loads(line)) for line in f]


def gated(name, call):
    try:
        call()
    except MissingExtra as err:
        out[name] = str(err)
    else:
        out[name] = "no error"


for ext in ("ply", "stl", "tif", "jpg"):
    with open(f"x.{ext}", "wb") as f:
        f.write(b"not empty\n")
gated("plot", lambda: pf.plot_fit_report(scene, image, result, "report.png"))
gated("ply", lambda: pf.io.load_mesh_file("x.ply"))
gated("stl", lambda: pf.io.load_mesh_file("x.stl"))
gated("tiff", lambda: pf.load_image("x.tif", encoding="linear"))
gated("jpeg", lambda: pf.load_image("x.jpg"))
gated("dask", lambda: pf.fit_many([{"id": 0, "scene": scene, "target": image}], executor="dask", workers=1))
import io, contextlib
err = io.StringIO()
with contextlib.redirect_stderr(err):
    out["cli_plot"] = _cli.main(["fit", "scene.json", "--target", "t.exr", "--out", "p.json", "--plot", "p.png"])
    out["cli_demo"] = _cli.main(["demo", "--out", "demo"])
out["cli_stderr"] = err.getvalue().splitlines()
out["cli_plot_written"] = os.path.exists("p.json") or os.path.exists("p.png")
import types
# (colour-science leaves MagicMocks in sys.modules for matplotlib: not imports)
out["imported"] = sorted({m.split(".")[0] for m, v in sys.modules.items() if isinstance(v, types.ModuleType)} & BLOCKED)
print(json.dumps(out))
'''


@pytest.mark.slow
def test_core_install_runs_without_the_extras(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT, "PHONGFIT_QUIET": ""}
    proc = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path), ",".join(BLOCKED)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["imported"] == []
    assert out["exr_max_diff"] == 0.0
    assert out["png_shape"] == [20, 24, 4] and out["png_max_diff"] <= 0.5 / 255
    assert abs(out["fit_shininess"] - 30.0) < 0.5
    assert out["fit_many"] == [sorted(out["fit_many"][0])] and "material" in out["fit_many"][0]
    assert out["cli_render"] == 0 and out["cli_fit"] == 0 and out["cli_fit_written"]
    assert out["cli_fit_many"] == 0 and len(out["cli_fit_many_lines"]) == 1 and "material" in out["cli_fit_many_lines"][0]
    for name, extra in (("plot", "plot"), ("ply", "mesh"), ("stl", "mesh"), ("tiff", "tiff"), ("jpeg", "jpeg"),
                        ("dask", "dask")):
        assert out[name].endswith(f"install it with: pip install 'phongfit[{extra}]'"), (name, out[name])
        assert "\n" not in out[name]
    assert out["cli_plot"] == 2 and not out["cli_plot_written"]  # refused before the fit: nothing written
    assert out["cli_demo"] == 2
    assert out["cli_stderr"] == [
        "phongfit: error: --plot needs matplotlib, which is not installed (No module named 'matplotlib'); "
        "install it with: pip install 'phongfit[plot]'",
        "phongfit: error: the demo needs matplotlib, which is not installed (No module named 'matplotlib'); "
        "install it with: pip install 'phongfit[demo]'",
    ]


@pytest.mark.parametrize("subdivisions", [0, 1, 2, 4, 5])
@pytest.mark.parametrize("radius", [1.0, 0.7])
def test_the_numpy_icosphere_is_trimeshs_to_the_bit(subdivisions, radius):
    trimesh = pytest.importorskip("trimesh")
    from phongfit._meshes import icosphere_arrays

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v, f = icosphere_arrays(subdivisions, radius)
    assert np.array_equal(v, np.asarray(m.vertices)) and np.array_equal(f, np.asarray(m.faces))


def test_the_extras_are_in_pyproject_and_all():
    import tomllib

    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    core = {d.split(">")[0].split("<")[0].split("=")[0].lower() for d in project["dependencies"]}
    assert core.isdisjoint({"matplotlib", "trimesh", "plyfile", "tifffile", "rich", "pillow"})
    extras = project["optional-dependencies"]
    from phongfit._optional import _EXTRAS

    named = set(extras["all"][0].split("[")[1].rstrip("]").split(","))
    assert set(_EXTRAS.values()) <= set(extras) and set(extras) - {"all", "lint"} <= named
