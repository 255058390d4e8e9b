"""The command line: `render` writes exactly what `pf.render` returns, every bad
input is one line on stderr with exit status 2 and no file, and `fit` / `demo`
drive their modules through the documented API."""

import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest

import phongfit as pf
from phongfit import _cli
from phongfit._scene_io import DEFAULT_SCENE
from phongfit.io import _image

W, H = 48, 40  # small: compile time


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    scene = json.loads(json.dumps(DEFAULT_SCENE))
    scene["mesh"] = {"builtin": "icosphere", "subdivisions": 2}
    scene["camera"].update(width=W, height=H)
    scene["material"] = {"rho_a": 0.5, "rho_d": [0.8, 0.5, 0.3], "rho_s": 0.7, "shininess": 20.0}
    (d / "scene.json").write_text(json.dumps(scene))
    return d


@pytest.fixture(scope="module")
def scene(scene_dir):
    return pf.load_scene(scene_dir / "scene.json")


@pytest.fixture(scope="module")
def reference(scene):
    return np.asarray(pf.render(scene), np.float32)


def _run(capsys, *argv):
    code = _cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _srgb8(x):
    colour = _image._colour()
    return np.round(colour.cctf_encoding(np.clip(x.astype(np.float64), 0, 1), function="sRGB") * 255).astype(np.uint8)


# -- render --------------------------------------------------------------------


def test_render_exr_npy_png_equal_pf_render(capsys, tmp_path, scene_dir, reference):
    from PIL import Image

    assert reference.shape == (H, W, 4) and reference[..., 3].max() == 1  # something is covered
    for name in ("r.exr", "r.npy", "r.png"):
        code, out, err = _run(capsys, "render", scene_dir / "scene.json", "--out", tmp_path / name)
        assert (code, err) == (0, ""), err
        assert name in out
    np.testing.assert_array_equal(pf.io.load_image(tmp_path / "r.exr"), reference)
    np.testing.assert_array_equal(np.load(tmp_path / "r.npy"), reference)
    with Image.open(tmp_path / "r.png") as im:
        assert im.mode == "RGBA"
        png = np.asarray(im)
    np.testing.assert_array_equal(png[..., :3], _srgb8(reference[..., :3]))
    np.testing.assert_array_equal(png[..., 3], np.round(reference[..., 3] * 255))
    assert sorted(os.listdir(tmp_path)) == ["r.exr", "r.npy", "r.png"]  # no temporary files


def test_render_options_match_the_api(capsys, tmp_path, scene_dir, scene):
    code, _, err = _run(
        capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "f.npy", "--shading", "flat", "--components", "specular,diffuse"
    )
    assert code == 0, err
    expected = np.asarray(pf.render(scene, shading="flat", components=("diffuse", "specular")), np.float32)
    np.testing.assert_array_equal(np.load(tmp_path / "f.npy"), expected)
    assert not np.array_equal(expected, np.asarray(pf.render(scene), np.float32))  # the options did something


def test_render_supersample(capsys, tmp_path, scene_dir, scene):
    code, _, err = _run(capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "s.npy", "--supersample", "2")
    assert code == 0, err
    expected = np.asarray(pf.render(scene.replace(supersample=2)), np.float32)
    np.testing.assert_array_equal(np.load(tmp_path / "s.npy"), expected)
    alpha = expected[..., 3]
    assert np.any((alpha > 0) & (alpha < 1))  # partial coverage on the silhouette: 2x2 samples averaged


def _bad_scene(tmp_path, change):
    d = json.loads(json.dumps(DEFAULT_SCENE))
    d["camera"].update(width=W, height=H)
    change(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    return path


@pytest.mark.parametrize(
    "case, words",
    [
        ("ext", "unsupported extension '.bmp'"),
        ("nofolder", "does not exist"),
        ("folder", "is a folder"),
        ("noscene", "cannot read the scene file"),
        ("badjson", "not valid JSON"),
        ("unknownkey", "camera.zoom: unknown key"),
        ("nan", "material.rho_d: must be finite"),
        ("nomesh", "mesh.path: gone.obj: cannot read the mesh file (no such file)"),
        ("components", "--components[1]: unknown value \"glow\""),
        ("spp", "--spp, --seed and --bsdf apply to --backend mitsuba only"),
    ],
)
def test_render_bad_input_exits_2_with_one_line_and_no_file(capsys, tmp_path, scene_dir, case, words):
    work = tmp_path / "work"
    work.mkdir()
    scene_path = scene_dir / "scene.json"
    out = work / "out.png"
    extra = []
    if case == "ext":
        out = work / "out.bmp"
    elif case == "nofolder":
        out = work / "missing" / "out.png"
    elif case == "folder":
        out = work / "out.png"
        out.mkdir()
    elif case == "noscene":
        scene_path = tmp_path / "nothing.json"
    elif case == "badjson":
        scene_path = tmp_path / "bad.json"
        scene_path.write_text('{"mesh": {')
    elif case == "unknownkey":
        scene_path = _bad_scene(tmp_path, lambda d: d["camera"].update(zoom=2))
    elif case == "nan":
        scene_path = tmp_path / "bad.json"
        scene_path.write_text(json.dumps(DEFAULT_SCENE).replace('"rho_d": 1.0', '"rho_d": NaN'))
    elif case == "nomesh":
        scene_path = _bad_scene(tmp_path, lambda d: d.update(mesh={"path": "gone.obj"}))
    elif case == "components":
        extra = ["--components", "ambient,glow"]
    elif case == "spp":
        extra = ["--spp", "4"]
    code, stdout, err = _run(capsys, "render", scene_path, "--out", out, *extra)
    assert code == 2
    assert stdout == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("phongfit: error: "), err
    assert words in lines[0]
    assert os.listdir(work) == ([] if case != "folder" else ["out.png"])
    assert not out.is_dir() or os.listdir(out) == []


def test_backend_unavailable_is_exit_2(capsys, tmp_path, scene_dir, monkeypatch):
    import phongfit.gl
    from phongfit._optional import MissingExtra

    def no_gl(scene, **kw):
        raise phongfit.gl.GLUnavailable("no headless OpenGL 3.3 context through EGL")

    monkeypatch.setattr(phongfit.gl, "render_glsl", no_gl)
    code, _, err = _run(capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "g.exr", "--backend", "glsl")
    assert code == 2 and err == "phongfit: error: no headless OpenGL 3.3 context through EGL\n"

    fake = types.ModuleType("phongfit.mitsuba")

    def no_mitsuba(scene, **kw):
        raise MissingExtra("mitsuba is not installed; install it with: pip install 'phongfit[mitsuba]'")

    fake.render_mitsuba = no_mitsuba
    monkeypatch.setitem(sys.modules, "phongfit.mitsuba", fake)
    code, _, err = _run(capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "m.exr", "--backend", "mitsuba")
    assert code == 2 and err.startswith("phongfit: error: mitsuba is not installed") and err.count("\n") == 1
    assert os.listdir(tmp_path) == []


def test_mitsuba_backend_gets_spp_and_seed(capsys, tmp_path, scene_dir, monkeypatch, reference):
    calls = []
    fake = types.ModuleType("phongfit.mitsuba")

    def render_mitsuba(scene, **kw):
        calls.append(kw)
        return reference * 0.5

    fake.render_mitsuba = render_mitsuba
    monkeypatch.setitem(sys.modules, "phongfit.mitsuba", fake)
    code, _, err = _run(
        capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "m.npy", "--backend", "mitsuba", "--spp", "16", "--seed", "3"
    )
    assert code == 0, err
    assert calls == [{"spp": 16, "seed": 3, "quiet": False}]
    np.testing.assert_array_equal(np.load(tmp_path / "m.npy"), reference * 0.5)


def test_unexpected_error_is_exit_1_one_line(capsys, tmp_path, scene_dir, monkeypatch):
    import phongfit._render

    def broken(*a, **kw):
        raise RuntimeError("the rasterizer fell over\nsecond line")

    monkeypatch.setattr(phongfit._render, "render", broken)
    code, _, err = _run(capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "x.exr")
    assert code == 1
    assert err == "phongfit: error: unexpected RuntimeError: the rasterizer fell over second line\n"
    assert os.listdir(tmp_path) == []


def test_gl_backend_matches_render_glsl(capsys, tmp_path, scene_dir, scene, gl_available):
    from phongfit.gl import render_glsl

    code, _, err = _run(capsys, "render", scene_dir / "scene.json", "--out", tmp_path / "g.npy", "--backend", "glsl")
    assert code == 0, err
    np.testing.assert_array_equal(np.load(tmp_path / "g.npy"), np.asarray(render_glsl(scene), np.float32))


# -- fit -----------------------------------------------------------------------


class _FakeResult:
    def __init__(self, material):
        self.material = material

    def to_dict(self):
        return {
            "material": self.material,
            "converged": True,
            "iterations": np.int64(3),
            "fit_seconds": np.float64(0.25),
            "compile_seconds": 0.0,
            "rmse": np.float32(0.125),
            "history": [{"t": 0.1 * i, "rmse": 1.0 / (i + 1), "material": self.material} for i in range(3)],
        }


@pytest.fixture
def fake_fit(monkeypatch):
    import phongfit.fit._params  # noqa: F401  (the CLI parses --free with it; loaded before the fake)

    calls = {}
    mod = types.ModuleType("phongfit._fit")

    def fit(scene, target, *, free, progress=None, **kw):
        calls.update(scene=scene, target=target, free=free, live=progress is not None, **kw)
        for i in range(3):
            if progress is not None:
                progress({"iteration": i, "t": 0.1 * i, "rmse": 1.0 / (i + 1)})
        return _FakeResult({"rho_a": 0.5, "rho_d": np.array([0.8, 0.5, 0.3]), "rho_s": 0.7, "shininess": 20.0})

    mod.fit = fit
    plot = types.ModuleType("phongfit._fitplot")

    def plot_fit_report(scene, target, result, path):
        calls["plot"] = path
        with open(path, "wb") as f:
            f.write(b"png")

    plot.plot_fit_report = plot_fit_report
    monkeypatch.setitem(sys.modules, "phongfit.fit", mod)
    monkeypatch.setitem(sys.modules, "phongfit._fitplot", plot)
    return calls


def test_fit_writes_result_json(capsys, tmp_path, scene_dir, reference, fake_fit, monkeypatch):
    monkeypatch.setattr("phongfit._bars.enabled", lambda quiet=None, stream=None: not quiet)  # as on a terminal
    pf.io.save_image(tmp_path / "target.exr", reference)
    mask = np.zeros((H, W, 3), np.float32)
    mask[: H // 2] = 1
    pf.io.save_image(tmp_path / "mask.png", mask)
    code, out, err = _run(
        capsys, "fit", scene_dir / "scene.json", "--target", tmp_path / "target.exr", "--out", tmp_path / "res.json",
        "--free", "rho_d,shininess", "--solver", "lm", "--mask", tmp_path / "mask.png", "--max-steps", "7",
        "--plot", tmp_path / "report.png",
    )  # fmt: skip
    assert code == 0, err
    result = json.loads((tmp_path / "res.json").read_text())
    assert result["material"]["rho_d"] == [0.8, 0.5, 0.3] and result["iterations"] == 3 and result["rmse"] == 0.125
    assert len(result["history"]) == 3
    assert fake_fit["free"] == ("rho_d", "shininess")
    assert fake_fit["solver"] == "lm" and fake_fit["max_steps"] == 7
    np.testing.assert_array_equal(fake_fit["target"], reference)
    np.testing.assert_array_equal(fake_fit["mask"], np.arange(H)[:, None].repeat(W, 1) < H // 2)
    assert fake_fit["plot"] == str(tmp_path / "report.png")
    assert "iteration" in err and "rmse" in err and fake_fit["live"]  # the progress line, on stderr
    assert "res.json" in out
    assert sorted(os.listdir(tmp_path)) == ["mask.png", "report.png", "res.json", "target.exr"]


def test_fit_defaults(capsys, tmp_path, scene_dir, reference, fake_fit):
    np.save(tmp_path / "target.npy", reference[..., :3])
    code, _, err = _run(capsys, "fit", scene_dir / "scene.json", "--target", tmp_path / "target.npy", "--out", tmp_path / "r.json")
    assert code == 0, err
    assert fake_fit["free"] == ("rho_a", "rho_d", "rho_s", "shininess")
    assert "solver" not in fake_fit and "mask" not in fake_fit and "max_steps" not in fake_fit
    assert not fake_fit["live"]  # off a terminal: no live progress, so the fit's program can be cached


def test_fit_failed_write_leaves_nothing(capsys, tmp_path, scene_dir, reference, fake_fit, monkeypatch):
    np.save(tmp_path / "target.npy", reference)

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_cli.os, "replace", boom)
    code, _, err = _run(capsys, "fit", scene_dir / "scene.json", "--target", tmp_path / "target.npy", "--out", tmp_path / "r.json")
    assert code == 1 and err.splitlines()[-1].startswith("phongfit: error: unexpected OSError")
    assert os.listdir(tmp_path) == ["target.npy"]


@pytest.mark.parametrize(
    "case, words",
    [
        ("size", "is 40x48 pixels but the scene renders 48x40"),
        ("masksize", "--mask:"),
        ("missing", "no such file"),
        ("corrupt", "cannot read the image"),
        ("ext", "--target:"),
        ("free", "--free: unknown parameter 'rho_x'"),
        ("out", "use a .json file name"),
        ("plot", "--plot:"),
    ],
)
def test_fit_bad_input_exits_2_with_one_line_and_no_file(capsys, tmp_path, scene_dir, reference, fake_fit, case, words):
    inputs = tmp_path / "in"
    inputs.mkdir()
    np.save(inputs / "target.npy", reference)
    np.save(inputs / "wrong.npy", reference.transpose(1, 0, 2))
    work = tmp_path / "work"
    work.mkdir()
    target, out, extra = inputs / "target.npy", work / "r.json", []
    if case == "size":
        target = inputs / "wrong.npy"
    elif case == "masksize":
        extra = ["--mask", inputs / "wrong.npy"]
    elif case == "missing":
        target = inputs / "nope.exr"
    elif case == "corrupt":
        target = inputs / "bad.png"
        target.write_bytes(b"\x89PNG garbage")
    elif case == "ext":
        target = inputs / "target.tiff"
    elif case == "free":
        extra = ["--free", "rho_a,rho_x"]
    elif case == "out":
        out = work / "r.txt"
    elif case == "plot":
        extra = ["--plot", work / "nodir" / "p.png"]
    code, stdout, err = _run(capsys, "fit", scene_dir / "scene.json", "--target", target, "--out", out, *extra)
    assert code == 2 and stdout == ""
    assert err.count("\n") == 1 and err.startswith("phongfit: error: ") and words in err, err
    assert os.listdir(work) == []
    assert "scene" not in fake_fit  # never reached the fitter


def test_fit_not_built_is_one_line(capsys, tmp_path, scene_dir, reference, monkeypatch):
    monkeypatch.setitem(sys.modules, "phongfit.fit", None)  # import raises ModuleNotFoundError(name="phongfit.fit")
    np.save(tmp_path / "t.npy", reference)
    code, _, err = _run(capsys, "fit", scene_dir / "scene.json", "--target", tmp_path / "t.npy", "--out", tmp_path / "r.json")
    assert code == 1 and err == "phongfit: error: fitting is not built yet (phongfit.fit is missing)\n"
    assert os.listdir(tmp_path) == ["t.npy"]


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--free", "rho_d,L_d"], "free: rho_d and L_d enter only as a product"),
        (["--solver", "simulated_annealing"], "solver: unknown value 'simulated_annealing'"),
    ],
)
def test_fit_errors_of_the_fitter_exit_2(capsys, tmp_path, scene_dir, reference, extra, words):
    pytest.importorskip("phongfit._fit")
    np.save(tmp_path / "t.npy", reference)
    out = tmp_path / "work"
    out.mkdir()
    code, _, err = _run(capsys, "fit", scene_dir / "scene.json", "--target", tmp_path / "t.npy", "--out", out / "r.json", *extra)
    assert code == 2 and err.count("\n") == 1 and err.startswith("phongfit: error: " + words), err
    assert os.listdir(out) == []


@pytest.mark.slow
def test_fit_recovers_the_material_through_the_cli(capsys, tmp_path, scene_dir, reference):
    pytest.importorskip("phongfit._fit")
    pf.io.save_image(tmp_path / "target.exr", reference)
    d = json.loads((scene_dir / "scene.json").read_text())
    d["material"] = {"rho_a": 0.2, "rho_d": [0.4, 0.4, 0.4], "rho_s": 0.3, "shininess": 60.0}  # the start
    (tmp_path / "start.json").write_text(json.dumps(d))
    code, out, err = _run(capsys, "fit", tmp_path / "start.json", "--target", tmp_path / "target.exr", "--out", tmp_path / "r.json")
    assert code == 0, err
    result = json.loads((tmp_path / "r.json").read_text())
    m = result["material"]
    np.testing.assert_allclose(m["rho_d"], [0.8, 0.5, 0.3], rtol=1e-3)
    np.testing.assert_allclose([m["rho_a"], m["rho_s"], m["shininess"]], [0.5, 0.7, 20.0], rtol=1e-3)
    assert result["converged"] is True and result["rmse"] < 1e-4


# -- demo, version, help, usage --------------------------------------------------


def test_demo_returns_run_demo_status(capsys, tmp_path, monkeypatch):
    mod = types.ModuleType("phongfit._demo")
    seen = []
    mod.run_demo = lambda out_dir: seen.append(out_dir) or 3
    monkeypatch.setitem(sys.modules, "phongfit._demo", mod)
    assert _run(capsys, "demo", "--out", tmp_path / "d")[0] == 3
    assert seen == [str(tmp_path / "d")]
    mod.run_demo = lambda out_dir: None
    assert _run(capsys, "demo")[0] == 0


def test_version_help_and_usage(capsys):
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and out == f"phongfit {pf.__version__}\n"
    code, out, _ = _run(capsys, "--help")
    assert code == 0 and all(w in out for w in ("render", "fit", "demo", "--version"))
    code, out, _ = _run(capsys, "render", "--help")
    assert code == 0 and all(w in out for w in ("--out", "--backend", "--shading", "--components", "--spp", "--seed", "--supersample"))
    for argv in ([], ["paint"], ["render", "s.json"], ["render", "s.json", "--out", "x.png", "--backend", "vulkan"], ["render", "s.json", "--out", "x.png", "--spp", "0"]):
        code, _, err = _run(capsys, *argv)
        assert code == 2 and "usage:" in err, argv


def test_subprocess_render_and_console_script(tmp_path, scene_dir):
    """Out of process there is no x64: the file equals pf.render in float32."""
    import jax.numpy as jnp

    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-m", "phongfit", "render", str(scene_dir / "scene.json"), "--out", str(tmp_path / "p.npy")],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    image = np.load(tmp_path / "p.npy")
    assert image.dtype == np.float32 and image.shape == (H, W, 4)
    expected = np.asarray(pf.render(pf.load_scene(scene_dir / "scene.json"), dtype=jnp.float32))
    np.testing.assert_array_equal(image, expected)
    script = os.path.join(os.path.dirname(sys.executable), "phongfit")
    cmd = [script] if os.path.exists(script) else [sys.executable, "-m", "phongfit"]
    proc = subprocess.run([*cmd, "render", str(tmp_path / "none.json"), "--out", str(tmp_path / "x.exr")], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.startswith("phongfit: error: ") and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.exr").exists()
