"""The package boundary: `import phongfit` pulls in none of the optional or I/O
back ends, and the public names exist."""

import subprocess
import sys

import phongfit as pf

HEAVY = ("moderngl", "glcontext", "mitsuba", "drjit", "OpenEXR", "colour", "trimesh", "matplotlib")


def test_import_is_light():
    code = f"import sys, phongfit; print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import phongfit imported: {out.stdout.strip()}"


def test_public_names():
    for name in (
        "render", "rasterize", "interpolate", "shade", "transform", "load_scene", "Scene",
        "SceneError", "default_scene", "save_image", "load_image", "Material", "PointLight",
        "DirectionalLight", "PerspectiveCamera", "Fragments", "fit", "FitResult",
    ):
        assert hasattr(pf, name), name
    assert isinstance(pf.__version__, str) and pf.__version__.count(".") == 2
