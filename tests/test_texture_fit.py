"""`pf.fit` of a textured `rho_d` (docs/textures.md, "Fitting textures";
phongfit/fit/_textured.py): texels from several views of phongfit's own renders,
the free shininess and rho_s with them, the undetermined texels reported; a
textured `rho_a` beside it; the smoothness prior."""

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _aheads import record_aheads

import phongfit as pf
from phongfit._texture import Texture
from phongfit.fit import _textured
from phongfit.testing import check_gradients

DTYPES = (jnp.float32, jnp.float64)


def _texels(h, w, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    smooth = 0.5 + 0.25 * np.stack([np.sin(2 * np.pi * 3 * x), np.cos(2 * np.pi * 2 * y), np.sin(2 * np.pi * (x + y))], -1)
    return np.clip(smooth + 0.05 * rng.standard_normal((h, w, 3)), 0.05, 1.0)


def _views(n, size, texels, *, s=20.0, rho_s=0.4, light=(0.8, 0.8, 0.8)):
    """n views of a textured uv sphere around it (and up and down), each lit by a
    point light near its camera."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = [3.2 * np.sin(a), 0.8 * np.cos(3 * a), 3.2 * np.cos(a)]
        d = {
            "mesh": {"builtin": "uv_sphere", "rings": 16, "segments": 32},
            "camera": {"eye": eye, "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size, "fov_y": 40},
            "lights": [{"type": "point", "position": [eye[0] + 1.5, eye[1] + 2, eye[2]], "L_a": [0.1, 0.1, 0.1],
                        "L_d": list(light), "L_s": [0.6, 0.6, 0.6]}],
            "material": {"rho_a": 0.2, "rho_d": 0.5, "rho_s": rho_s, "shininess": s},
        }
        out.append(pf.Scene.from_dict(d).replace(material={"rho_d": Texture(texels)}))
    return out


def _relative_rms(fit, truth, where):
    return float(np.sqrt(np.sum((fit - truth)[where] ** 2) / np.sum(truth[where] ** 2)))


@pytest.fixture(scope="module")
def views():
    truth = _texels(32, 32)
    scenes = _views(6, 64, truth)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    return truth, scenes, targets


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
def test_texels_and_shininess_are_recovered_from_six_views(views, dtype):
    truth, scenes, targets = views
    start = np.full(truth.shape, 0.3)
    starts = [sc.replace(material={"rho_d": Texture(start), "shininess": 5.0, "rho_s": 0.1}) for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d", "rho_s", "shininess"), dtype=dtype,
               truth={"rho_d": truth, "rho_s": 0.4, "shininess": 20.0})
    fitted = np.asarray(r.material["rho_d"])
    info = r.textures["rho_d"]
    # truth=: the largest relative error, the texture's over its determined texels
    det = ~info["undetermined_map"]
    assert info["truth_max_rel"] == pytest.approx(np.max(np.abs(fitted[det] - truth[det]) / truth[det]), rel=1e-12)
    assert r.param_error == pytest.approx(max(info["truth_max_rel"], abs(r.material["shininess"] / 20 - 1),
                                              abs(r.material["rho_s"] / 0.4 - 1)), rel=1e-12)
    assert r.truth == {"rho_d": {"shape": list(truth.shape)}, "rho_s": 0.4, "shininess": 20.0}
    undetermined = info["undetermined_map"]
    assert fitted.shape == truth.shape and undetermined.shape == truth.shape[:2]
    assert np.all(np.isfinite(fitted))
    assert 0.4 * truth.size / 3 < info["determined"] == int((~undetermined).sum())
    assert info["undetermined"] > 0  # the poles
    assert _relative_rms(fitted, truth, ~undetermined) <= 0.01
    np.testing.assert_array_equal(fitted[undetermined], start[undetermined])  # kept at the start
    assert r.converged, r.reason
    assert abs(r.material["shininess"] / 20.0 - 1) < 1e-3
    assert abs(r.material["rho_s"] / 0.4 - 1) < 1e-3
    assert r.dtype == np.dtype(dtype).name
    assert any("not determined by the views" in w for w in r.warnings)
    se = np.asarray(r.standard_errors["rho_d"])
    assert np.all(np.isinf(se[undetermined])) and np.all(np.isfinite(se[~undetermined]))
    assert np.isfinite(r.standard_errors["shininess"]) and np.isfinite(r.standard_errors["rho_s"])
    # the model images match the targets where the texels are determined
    model = r.model_images()[0]
    used = np.isfinite(model[..., 0])
    assert used.sum() > 1000
    assert np.median(np.abs(model[used] - targets[0][..., :3][used])) < 1e-3
    # the fitted texture renders: as a Texture in a scene
    tex = r.texture("rho_d")
    assert isinstance(tex, Texture) and tex.shape == truth.shape
    img = np.asarray(pf.render(scenes[0].replace(material={"rho_d": tex, "shininess": r.material["shininess"]})))
    assert np.all(np.isfinite(img))
    d = r.to_dict()
    json.dumps(d)  # plain JSON: the texels as lists, infinite standard errors as null
    assert np.asarray(d["material"]["rho_d"]).shape == truth.shape


def test_one_view_sees_half_the_texture_and_reports_the_rest():
    truth = _texels(16, 32, seed=1)
    scene = _views(1, 64, truth)[0]
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    start = np.full(truth.shape, 0.25)
    r = pf.fit(scene.replace(material={"rho_d": Texture(start)}), target, free=("rho_d",), dtype=jnp.float64)
    undetermined = r.textures["rho_d"]["undetermined_map"]
    fitted = np.asarray(r.material["rho_d"])
    # the back of the sphere is never seen: about half the texels and more
    assert undetermined.sum() > 0.45 * undetermined.size
    assert not undetermined.all()
    np.testing.assert_array_equal(fitted[undetermined], start[undetermined])
    assert _relative_rms(fitted, truth, ~undetermined) <= 0.01
    assert r.material["shininess"] == 20.0 and r.material["rho_s"] == 0.4  # fixed: not free


def test_a_textured_fit_asks_its_program_ahead_of_a_views_visibility_pass(monkeypatch):
    """A view whose visibility pass has to run starts its texture program compiling
    first (`prepare(..., ahead=_texture_program)`), as a render does; the fit is the
    same fit."""
    truth = _texels(16, 32, seed=1)
    target = np.asarray(pf.render(_views(1, 48, truth)[0], dtype=jnp.float64))
    events = record_aheads(monkeypatch)
    scene = _views(1, 48, truth)[0]  # a mesh of its own: the target's visibility is not kept for it
    r = pf.fit(scene.replace(material={"rho_d": Texture(np.full(truth.shape, 0.25))}), target, free=("rho_d",),
               dtype=jnp.float64)
    assert [e[:2] for e in events[:2]] == [("ahead", "ShapeDtypeStruct"), ("visibility",)]
    assert events[0][3] is _textured._texture_program
    undetermined = r.textures["rho_d"]["undetermined_map"]
    assert not undetermined.all()
    assert _relative_rms(np.asarray(r.material["rho_d"]), truth, ~undetermined) <= 0.01
    assert r.compile_seconds >= 0


def test_free_rho_a_and_rgb_rho_s_with_coloured_lights():
    """Channels whose factors differ (a coloured light) are factored apart; rho_a and
    an RGB rho_s are free beside the texels."""
    truth = _texels(16, 16, seed=2)
    scenes = [sc.replace(material={"rho_s": [0.3, 0.4, 0.5]}) for sc in _views(4, 48, truth, light=(0.9, 0.6, 0.3))]
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth.shape, 0.5)), "rho_a": 0.05, "rho_s": [0.1, 0.1, 0.1],
                                   "shininess": 50.0}) for sc in scenes]
    r = pf.fit(starts, targets, dtype=jnp.float64)
    assert r.free == ["rho_a", "rho_d", "rho_s", "shininess"]
    det = ~r.textures["rho_d"]["undetermined_map"]
    assert _relative_rms(np.asarray(r.material["rho_d"]), truth, det) <= 0.01
    np.testing.assert_allclose(r.material["rho_s"], [0.3, 0.4, 0.5], rtol=1e-3)
    # rho_a and the texels: the ambient factor is constant, so rho_a trades with a
    # constant over the texels only through the undetermined texels, which are held
    assert abs(r.material["rho_a"] - 0.2) < 0.02
    assert abs(r.material["shininess"] / 20.0 - 1) < 1e-3


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
def test_a_grey_texture_is_fitted_through_every_colour_channel(dtype, tmp_path):
    """A 1-channel rho_d (one texel value times each colour channel's factor) under
    a coloured light: the grey texels from the three channels together, with rho_s
    and s; one factorisation of the summed stencil. The same views fitted with an
    RGB start give each channel's texels equal to the grey ones (the model is the
    same), so the two paths agree."""
    truth = _texels(16, 16, seed=8)[..., 1:2]
    scenes = _views(4, 48, truth, light=(0.9, 0.6, 0.3))
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3)), "rho_s": 0.1, "shininess": 5.0})
              for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d", "rho_s", "shininess"), dtype=dtype)
    fitted = np.asarray(r.material["rho_d"])
    det = ~r.textures["rho_d"]["undetermined_map"]
    assert fitted.shape == truth.shape == (16, 16, 1) and r.textures["rho_d"]["shape"] == [16, 16, 1]
    assert det.sum() > 0.4 * det.size
    assert _relative_rms(fitted, truth, det) <= 0.01
    assert abs(r.material["shininess"] / 20.0 - 1) < 1e-3 and r.converged, r.reason
    se = np.asarray(r.standard_errors["rho_d"])
    assert se.shape == truth.shape and np.all(np.isfinite(se[det])) and np.all(np.isinf(se[~det]))
    rgb = pf.fit([sc.replace(material={"rho_d": Texture(np.full((16, 16, 3), 0.3))}) for sc in starts], targets,
                 free=("rho_d", "rho_s", "shininess"), dtype=dtype)
    both = det & ~rgb.textures["rho_d"]["undetermined_map"]
    assert both.sum() > 0.4 * det.size
    for ch in range(3):
        assert _relative_rms(np.asarray(rgb.material["rho_d"])[..., ch:ch + 1], fitted, both) <= 0.01
    assert r.texture("rho_d").shape == (16, 16, 1)
    r.save(tmp_path / "grey")  # a one-channel (Y) EXR that the scene file reads back
    back = pf.load_scene(tmp_path / "grey" / "scene.json").material.rho_d.texels
    np.testing.assert_allclose(np.asarray(back), fitted, rtol=1e-6)


@pytest.mark.slow
def test_the_fitted_jacobian_is_the_renderers_derivative():
    """The fit's linear map of the texels (diffuse factor x bilinear taps) is the
    derivative of pf.render in the texels (a JVP along a random texel direction), in
    float64; and check_gradients passes for the texels and the texture coordinates
    of the scene the fit takes."""
    truth = _texels(8, 16, seed=3)
    scene = _views(1, 24, truth)[0]
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    view = _textured._View(scene, target, None, np.float64, None, "target")
    direction = np.random.default_rng(4).standard_normal(truth.shape)

    def image(t):
        return pf.render(scene.replace(material={"rho_d": Texture(t)}), dtype=jnp.float64)[..., :3]

    _, tangent = jax.jvp(image, (jnp.asarray(truth),), (jnp.asarray(direction),))
    tangent = np.asarray(tangent)[view.used]
    flat = direction.reshape(-1, 3)
    mine = view.D * np.einsum("na,nac->nc", view.weights, flat[view.taps])
    assert view.n > 100
    np.testing.assert_allclose(mine, tangent, rtol=0, atol=1e-12)

    uv = scene.mesh.uv * 0.93 + 0.0123  # off the texel centres (one-sided kinks there)

    def render(t, uv):
        mesh = eqx.tree_at(lambda m: m.uv, scene.mesh, uv)
        return pf.render(scene.replace(mesh=mesh, material={"rho_d": Texture(t)}))[..., :3]

    with jax.enable_x64(True):
        check_gradients(render, truth, uv, max_entries=6)


def test_what_a_textured_fit_refuses_in_one_line(views):
    truth, scenes, targets = views
    sc, tg = scenes[0], targets[0]
    cases = [
        (dict(free=("rho_s", "shininess")), r"^free: a textured fit fits the rho_d texture: free needs rho_d$"),
        (dict(solver="lm"), r"^solver: a textured fit uses variable projection"),
        (dict(free=("rho_d", "L_d")), r"^free: L_d: a textured fit frees rho_a, rho_d"),
    ]
    for kw, msg in cases:
        with pytest.raises(pf.FitError, match=msg):
            pf.fit(sc, tg, **kw)
    other = sc.replace(material={"rho_d": Texture(np.full((8, 8, 3), 0.5))})
    with pytest.raises(pf.FitError, match=r"^material.rho_d: scene 1's texture is \(8, 8, 3\)"):
        pf.fit([sc, other], [tg, tg])
    with pytest.raises((pf.FitError, pf.SceneError), match=r"^material.rho_d: .*2"):
        pf.fit(sc.replace(material={"rho_d": Texture(np.full((8, 8, 2), 0.5))}), tg)
    with pytest.raises(pf.FitError, match=r"^supersample: a textured fit takes one sample per pixel"):
        pf.fit(sc.replace(supersample=2), tg)
    with pytest.raises(pf.FitError, match=r"^material.rho_a: scene 1's is \(8, 8, 1\) \(repeat\), scene 0's a value"):
        pf.fit([sc, sc.replace(material={"rho_a": Texture(np.full((8, 8), 0.2))})], [tg, tg])
    with pytest.raises((pf.FitError, pf.SceneError), match=r"^material.rho_a: .*2"):
        pf.fit(sc.replace(material={"rho_a": Texture(np.full((8, 8, 2), 0.2))}), tg)
    with pytest.raises(pf.FitError, match=r"^target: expected 64x64 pixels"):
        pf.fit(sc, tg[:10])


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
def test_a_plane_seen_face_on_gives_every_texel_exactly(wrap):
    """An orthographic view of a textured plane filling the image, 4 pixels per
    texel side: every texel is determined and recovered to rounding (the stencil's
    edges: `repeat` couples the first and last columns and rows, `clamp` taps an
    edge texel twice)."""
    truth = _texels(8, 8, seed=5)
    d = {
        "mesh": {"builtin": "plane", "size": 2.0, "subdivisions": 2},
        "camera": {"projection": "orthographic", "eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0],
                   "height_world": 2.0, "near": 0.5, "far": 10.0, "width": 32, "height": 32},
        "lights": [{"type": "directional", "direction": [0.3, -0.2, -1.0], "L_a": [0, 0, 0], "L_d": [0.5, 0.25, 1.0],
                    "L_s": [0, 0, 0]}],
        "material": {"rho_a": 0.0, "rho_d": 1.0, "rho_s": 0.0, "shininess": 10.0},
        "components": ["diffuse"],
    }
    scene = pf.Scene.from_dict(d).replace(material={"rho_d": Texture(truth, wrap)})
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    r = pf.fit(scene.replace(material={"rho_d": Texture(np.full(truth.shape, 0.5), wrap)}), target, dtype=jnp.float64)
    assert r.free == ["rho_d"]
    assert r.textures["rho_d"]["undetermined"] == 0
    np.testing.assert_allclose(np.asarray(r.material["rho_d"]), truth, rtol=0, atol=1e-8)
    assert r.rmse < 1e-9
    assert r.texture("rho_d").wrap == wrap


def test_save_writes_textures_a_scene_that_renders_the_fit_and_the_json(views, tmp_path):
    """`result.save(folder)`: the scene file it writes, loaded and rendered, is the
    fit's model image on the pixels whose four taps are determined texels (the
    EXR holds the texels to float32); the JSON names the files; a second save over
    the first replaces it; a folder that cannot be made writes nothing."""
    truth, scenes, targets = views
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3)), "shininess": 5.0, "rho_s": 0.1})
              for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d", "rho_s", "shininess"), dtype=jnp.float64)
    folder = tmp_path / "fitted"
    paths = r.save(folder)
    names = sorted(p.name for p in folder.iterdir())
    others = [f"scene_{i}.json" for i in range(1, len(scenes))]
    assert names == sorted(["mesh.mtl", "mesh.obj", "result.json", "rho_d.exr", "rho_d.png", "rho_d_se.exr",
                            "rho_d_undetermined.png", "scene.json"] + others)
    assert paths["result"] == str(folder / "result.json")
    data = json.loads((folder / "result.json").read_text())
    assert data["views"] == ["scene.json"] + others and paths["views"] == [str(folder / n) for n in data["views"]]
    assert data["material"]["rho_d"] == {"texture": "rho_d.exr", "wrap": "repeat"}
    assert data["standard_errors"]["rho_d"] == {"texture": "rho_d_se.exr"}
    assert data["textures"]["rho_d"]["undetermined_map"] == {"texture": "rho_d_undetermined.png"}
    assert data["textures"]["rho_d"]["determined"] == r.textures["rho_d"]["determined"]
    assert data["material"]["shininess"] == pytest.approx(r.material["shininess"])
    # the scene file renders the fit
    loaded = pf.load_scene(folder / "scene.json")
    np.testing.assert_allclose(np.asarray(loaded.material.rho_d.texels), np.asarray(r.material["rho_d"]), rtol=1e-6)
    image = np.asarray(pf.render(loaded, dtype=jnp.float64))[..., :3]
    view = _textured._View(scenes[0], targets[0], None, np.float64, None, "target")
    ok = np.zeros(view.used.shape, bool)
    ok[view.used] = np.all(~r.textures["rho_d"]["undetermined_map"].ravel()[view.taps], 1)
    assert ok.sum() > 1000
    model = r.model_images()[0]
    np.testing.assert_allclose(image[ok], model[ok], rtol=0, atol=1e-6)
    # (and on the other fitted pixels too: the model image holds the undetermined
    # texels at their start values, as the saved texture does)
    np.testing.assert_allclose(image[view.used], model[view.used], rtol=0, atol=1e-6)
    # every view's scene file renders that view's model image (its camera and lights)
    for i in (1, len(scenes) - 1):
        v = _textured._View(scenes[i], targets[i], None, np.float64, None, "target")
        img = np.asarray(pf.render(pf.load_scene(folder / f"scene_{i}.json"), dtype=jnp.float64))[..., :3]
        np.testing.assert_allclose(img[v.used], r.model_images()[i][v.used], rtol=0, atol=1e-6)
        assert np.abs(img[v.used] - image[v.used]).max() > 0.1  # (not the first view's)
    # the start's texture renders far from it: the comparison can fail
    start_image = np.asarray(pf.render(starts[0], dtype=jnp.float64))[..., :3]
    assert np.abs(start_image[ok] - model[ok]).max() > 0.1
    # the standard errors and the undetermined map read back
    se = pf.load_image(folder / "rho_d_se.exr")
    und = r.textures["rho_d"]["undetermined_map"]
    assert np.all(np.isinf(se[und])) and np.all(np.isfinite(se[~und]))
    np.testing.assert_allclose(se[~und], np.asarray(r.standard_errors["rho_d"])[~und], rtol=1e-6)
    mask = pf.load_image(folder / "rho_d_undetermined.png", encoding="linear")
    np.testing.assert_array_equal(mask[..., 0] > 0.5, r.textures["rho_d"]["undetermined_map"])
    # replaced whole by a second save; nothing written where the folder cannot be made
    r.save(folder)
    assert sorted(p.name for p in folder.iterdir()) == names
    with pytest.raises(pf.FitError, match=r"^save: .*no such folder"):
        r.save(tmp_path / "missing" / "fitted")
    assert not (tmp_path / "missing").exists()


def test_progress_reports_every_iteration_of_a_textured_fit(tmp_path, capsys, monkeypatch):
    """`progress=` gets one `{"iteration", "t", "rmse"}` per history entry of a
    textured fit (rho_d alone, and with a shininess texture), and `phongfit fit` on
    a terminal (which passes it) fits a textured scene: it used to stop with
    "progress: not taken by a textured fit"."""
    from phongfit import _bars, _cli

    truth = _texels(8, 16, seed=3)
    scene = _views(1, 32, truth)[0]
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    start = scene.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3))})
    gloss = Texture(np.full((8, 16, 1), 30.0))
    for sc, free in ((start, ("rho_d", "rho_s", "shininess")), (start.replace(material={"shininess": gloss}), ("rho_d", "shininess"))):
        calls = []
        r = pf.fit(sc, target, free=free, dtype=jnp.float64, progress=calls.append)
        assert len(calls) == len(r.history) > 1
        assert [c["iteration"] for c in calls] == list(range(1, len(calls) + 1))
        assert [c["rmse"] for c in calls] == [h["rmse"] for h in r.history]
        assert all(set(c) == {"iteration", "t", "rmse"} for c in calls)
    pf.save_image(tmp_path / "target.exr", target.astype(np.float32))
    pf.io.save_textured(start, tmp_path / "start")
    monkeypatch.setattr(_bars, "enabled", lambda quiet=None, stream=None: True)  # as on a terminal
    argv = ["fit", tmp_path / "start" / "scene.json", "--target", tmp_path / "target.exr", "--out", tmp_path / "fitted.json",
            "--free", "rho_d"]
    assert _cli.main([str(a) for a in argv]) == 0, capsys.readouterr().err
    assert (tmp_path / "fitted" / "rho_d.exr").is_file()


def test_cli_texture_smoothness_fills_the_undetermined_texels(tmp_path, capsys):
    """`--texture-smoothness LAM` is pf.fit's texture_smoothness: the fitted JSON
    records the prior and the texels it filled; with an untextured scene, one line
    and exit 2, nothing written."""
    from phongfit import _cli

    truth = _texels(8, 16, seed=3)
    scene = _views(1, 32, truth)[0]
    pf.save_image(tmp_path / "target.exr", np.asarray(pf.render(scene, dtype=jnp.float64), np.float32))
    pf.io.save_textured(scene.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3))}), tmp_path / "start")
    argv = ["fit", tmp_path / "start" / "scene.json", "--target", tmp_path / "target.exr", "--out", tmp_path / "fitted.json",
            "--free", "rho_d", "--quiet", "--texture-smoothness", "1e-4"]
    assert _cli.main([str(a) for a in argv]) == 0
    info = json.loads((tmp_path / "fitted.json").read_text())["textures"]["rho_d"]
    assert info["smoothness"] == 1e-4 and info["filled"] > 0
    capsys.readouterr()
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(pf.default_scene(camera={"width": 32, "height": 32}).to_dict()))
    argv[1], argv[argv.index("--out") + 1] = plain, tmp_path / "no.json"
    assert _cli.main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "texture_smoothness: applies to a textured fit only" in err[0]
    assert not (tmp_path / "no.json").exists()


def test_cli_fit_of_a_textured_scene_writes_the_textures_beside_the_json(tmp_path, capsys):
    """`phongfit fit SCENE.json --target T.exr --out DIR/fitted.json` on a textured
    scene file: DIR/fitted.json names the files in DIR/fitted/ (save's layout), whose
    scene.json holds the fitted texels; when DIR/fitted is a file, one line, exit 2,
    and neither the JSON nor any texture is written."""
    from phongfit import _cli

    truth = _texels(16, 32, seed=7)
    scene = _views(1, 48, truth)[0]
    pf.save_image(tmp_path / "target.exr", np.asarray(pf.render(scene, dtype=jnp.float64), np.float32))
    pf.io.save_textured(scene.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3))}), tmp_path / "start")
    out = tmp_path / "fit"
    out.mkdir()
    argv = ["fit", tmp_path / "start" / "scene.json", "--target", tmp_path / "target.exr", "--out", out / "fitted.json",
            "--free", "rho_d", "--quiet", "--plot", out / "report.png"]
    assert _cli.main([str(a) for a in argv]) == 0
    said = capsys.readouterr().out
    assert f"and the fitted textures in {out / 'fitted'}" in said
    data = json.loads((out / "fitted.json").read_text())
    assert data["material"]["rho_d"] == {"texture": os.path.join("fitted", "rho_d.exr"), "wrap": "repeat"}
    assert sorted(p.name for p in out.iterdir()) == ["fitted", "fitted.json", "report.png"]
    import imagecodecs

    report = imagecodecs.png_decode((out / "report.png").read_bytes())
    assert report.shape[0] > 1.8 * 420  # two rows of panels: the views' and the texture's (4.2 in at 100 dpi each)
    fitted = pf.load_scene(out / "fitted" / "scene.json").material.rho_d.texels
    und = np.asarray(pf.load_image(out / "fitted" / "rho_d_undetermined.png", encoding="linear"))[..., 0] > 0.5
    assert 0 < und.sum() < und.size
    assert _relative_rms(np.asarray(fitted), truth, ~und) <= 0.01
    # refused whole: the textures' folder is a file
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "fitted").write_text("not a folder")
    argv[argv.index("--out") + 1] = bad / "fitted.json"
    argv[argv.index("--plot") + 1] = bad / "report.png"
    assert _cli.main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a folder" in err[0]
    assert sorted(p.name for p in bad.iterdir()) == ["fitted"]


def _fit_mitsuba_renders(n, size, side, rings=16, segments=32):
    """Mitsuba renders (pixel centres, the bridge's gl_phong with a bitmap rho_d) of
    `n` views of the textured sphere, fitted from texels 0.3, rho_s 0.1, s 5."""
    import phongfit.mitsuba as pfm

    truth = _texels(side, side)
    scenes = [sc.replace(mesh={"builtin": "uv_sphere", "rings": rings, "segments": segments})
              for sc in _views(n, size, truth)]
    targets = [pfm.render_mitsuba(sc, pixel_centres=True, quiet=True) for sc in scenes]
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3)), "rho_s": 0.1, "shininess": 5.0})
              for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d", "rho_s", "shininess"), dtype=jnp.float64)
    det = ~r.textures["rho_d"]["undetermined_map"]
    return r, truth, det, scenes, targets


def test_texels_from_mitsuba_renders_quick(mitsuba_available):
    """The issue's Mitsuba bar at a small size (4 views of 64^2, a 32^2 texture):
    Mitsuba's pixel-centre renders differ from phongfit's only near the terminator
    (shadow rays, conventions section 7), so the determined texels come within 2%
    (here well within: 0.1%), with rho_s and s; and the targets are Mitsuba's, not
    phongfit's (they differ somewhere by more than rounding)."""
    r, truth, det, scenes, targets = _fit_mitsuba_renders(4, 64, 32)
    assert det.sum() > 0.4 * det.size
    assert _relative_rms(np.asarray(r.material["rho_d"]), truth, det) <= 0.02
    assert abs(r.material["shininess"] / 20.0 - 1) < 0.02 and abs(r.material["rho_s"] / 0.4 - 1) < 0.02
    ours = np.asarray(pf.render(scenes[0], dtype=jnp.float64))
    both = (ours[..., 3] == 1) & (targets[0][..., 3] == 1)
    assert np.abs(ours[..., :3] - targets[0][..., :3])[both].max() > 1e-3


@pytest.mark.slow
def test_texels_from_mitsuba_renders_at_the_bar(mitsuba_available):
    """The bar's configuration: 8 Mitsuba views of 256^2 of a uv sphere (rings 32,
    segments 64), a 256^2 texture: the determined texels' rho_d within 2% (measured
    0.8%; the seconds are in experiments/bench_texture_fit.py --mitsuba)."""
    r, truth, det, _, _ = _fit_mitsuba_renders(8, 256, 256, rings=32, segments=64)
    assert det.sum() > 0.4 * det.size
    assert _relative_rms(np.asarray(r.material["rho_d"]), truth, det) <= 0.02
    assert abs(r.material["shininess"] / 20.0 - 1) < 0.02
    assert r.converged, r.reason


def test_save_of_an_untextured_result_writes_the_json_alone(tmp_path):
    from phongfit.fit import FitResult

    r = FitResult(material={"rho_a": 0.1, "rho_d": [0.5, 0.4, 0.3], "rho_s": 0.2, "shininess": 12.0}, converged=True,
                  reason="ok", iterations=3, fit_seconds=0.1, compile_seconds=0.0, raster_seconds=0.0, rmse=1e-3,
                  history=[], standard_errors={"rho_d": [np.inf, 0.1, 0.1]}, warnings=[], pixels=[], solver="varpro",
                  free=["rho_d"], dtype="float64", start={})
    paths = r.save(tmp_path / "out")
    assert paths == {"result": str(tmp_path / "out" / "result.json")}
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["result.json"]
    data = json.loads((tmp_path / "out" / "result.json").read_text())
    assert data == r.to_dict() and data["standard_errors"]["rho_d"][0] is None


def _lit_views(n, size, rho_d, rho_a, lights=3, L_d=(0.8, 0.7, 0.9)):
    """n cameras around a textured uv sphere, each under `lights` point lights one at
    a time (one scene each: the diffuse factor varies across a texel's scenes, so
    ambient and diffuse separate); every light's L_d is `L_d`."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([3.2 * np.sin(a), 0.8 * np.cos(3 * a), 3.2 * np.cos(a)])
        side = np.cross(eye, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        for j in range(lights):
            pos = eye * 0.8 + [side * 3, np.array([0, 3.0, 0]), -side * 3 + [0, -1.5, 0]][j]
            d = {
                "mesh": {"builtin": "uv_sphere", "rings": 16, "segments": 32},
                "camera": {"eye": eye.tolist(), "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size,
                           "fov_y": 40},
                "lights": [{"type": "point", "position": pos.tolist(), "L_a": [0.3, 0.3, 0.3], "L_d": list(L_d),
                            "L_s": [0.6, 0.6, 0.6]}],
                "material": {"rho_a": 0.2, "rho_d": 0.5, "rho_s": 0.4, "shininess": 20.0},
            }
            out.append(pf.Scene.from_dict(d).replace(material={"rho_d": Texture(rho_d), "rho_a": Texture(rho_a)}))
    return out


def _ambient(h, w, channels=3, seed=9):
    return np.clip(0.3 + 0.2 * _texels(h, w, seed=seed)[..., ::-1][..., :channels], 0.0, 1.0)


@pytest.mark.parametrize("dtype, ambient", [(jnp.float64, (16, 16, 3)), (jnp.float32, (16, 16, 3)),
                                            (jnp.float64, (8, 12, 1))], ids=["f64-same", "f32-same", "f64-grey-8x12"])
def test_rho_a_and_rho_d_textures_are_recovered_jointly(dtype, ambient, tmp_path):
    """A textured rho_a beside the rho_d texture (the same size, or another size and
    grey), with rho_s and s, from 4 cameras x 3 lights: the texels the views
    determine of both to rounding; the rest kept at their start values."""
    truth_d, truth_a = _texels(16, 16, seed=2), _ambient(*ambient)
    scenes = _lit_views(4, 48, truth_d, truth_a)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    start_a = np.full(truth_a.shape, 0.1)
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth_d.shape, 0.3)), "rho_a": Texture(start_a),
                                   "rho_s": 0.1, "shininess": 5.0}) for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_a", "rho_d", "rho_s", "shininess"), dtype=dtype)
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    for name, truth in (("rho_d", truth_d), ("rho_a", truth_a)):
        info = r.textures[name]
        det = ~info["undetermined_map"]
        fitted = np.asarray(r.material[name])
        assert fitted.shape == truth.shape and info["shape"] == list(truth.shape)
        assert det.sum() > 0.4 * det.size and info["undetermined"] > 0  # (the poles, the back of some views)
        assert _relative_rms(fitted, truth, det) <= tol, name
        start = np.full(truth.shape, 0.3 if name == "rho_d" else 0.1)
        np.testing.assert_array_equal(fitted[~det], start[~det])
        se = np.asarray(r.standard_errors[name])
        assert np.all(np.isfinite(se[det])) and np.all(np.isinf(se[~det]))
    assert r.converged, r.reason
    assert abs(r.material["shininess"] / 20.0 - 1) < 1e-3 and abs(r.material["rho_s"] / 0.4 - 1) < 1e-3
    assert any(w.startswith("rho_a: ") and "not determined" in w for w in r.warnings)
    assert r.texture("rho_a").shape == truth_a.shape
    json.dumps(r.to_dict())
    if dtype == jnp.float64:  # saved beside rho_d's, and the scene file reads both back
        r.save(tmp_path / "fit")
        names = {p.name for p in (tmp_path / "fit").iterdir()}
        assert {"rho_a.exr", "rho_a.png", "rho_a_se.exr", "rho_a_undetermined.png", "rho_d.exr"} <= names
        back = pf.load_scene(tmp_path / "fit" / "scene.json").material
        np.testing.assert_allclose(np.asarray(back.rho_a.texels), np.asarray(r.material["rho_a"]), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(back.rho_d.texels), np.asarray(r.material["rho_d"]), rtol=1e-6)


def test_a_fixed_rho_a_texture_is_subtracted():
    """rho_a a texture but not free: its share of the image is taken out, the rho_d
    texels fitted beside it, and the result returns the rho_a texels as given."""
    truth_d, truth_a = _texels(16, 16, seed=2), _ambient(8, 8)
    scenes = _lit_views(3, 48, truth_d, truth_a, lights=1)
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth_d.shape, 0.3))}) for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d",), dtype=jnp.float64)
    det = ~r.textures["rho_d"]["undetermined_map"]
    assert det.sum() > 0.3 * det.size and "rho_a" not in r.textures
    assert _relative_rms(np.asarray(r.material["rho_d"]), truth_d, det) <= 1e-6
    np.testing.assert_array_equal(np.asarray(r.material["rho_a"]), truth_a)
    # a wrong fixed rho_a texture shows: the texels come out wrong
    wrong = [sc.replace(material={"rho_a": Texture(truth_a * 0.5)}) for sc in starts]
    r2 = pf.fit(wrong, targets, free=("rho_d",), dtype=jnp.float64)
    det2 = det & ~r2.textures["rho_d"]["undetermined_map"]
    assert _relative_rms(np.asarray(r2.material["rho_d"]), truth_d, det2) > 0.01


def test_one_view_under_one_light_leaves_ambient_and_diffuse_undetermined():
    """One camera, one light: at a texel the ambient and the diffuse columns differ
    only by the diffuse factor's variation over its few pixels, so the joint
    system's variance inflation calls (nearly) every texel of both undetermined;
    what is reported is either the start (undetermined) or right (determined),
    never a trade-off's garbage."""
    truth_d, truth_a = _texels(16, 16, seed=2), _ambient(16, 16)
    scene = _views(1, 64, truth_d)[0].replace(material={"rho_a": Texture(truth_a)})
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    start = scene.replace(material={"rho_d": Texture(np.full(truth_d.shape, 0.3)), "rho_a": Texture(np.full(truth_a.shape, 0.1))})
    r = pf.fit(start, target, free=("rho_a", "rho_d"), dtype=jnp.float64)
    # the same view fits rho_d alone: its visible texels are determined there
    alone = pf.fit(start.replace(material={"rho_a": Texture(truth_a)}), target, free=("rho_d",), dtype=jnp.float64)
    seen = ~alone.textures["rho_d"]["undetermined_map"]
    assert seen.sum() > 0.15 * seen.size
    for name, truth, s0 in (("rho_d", truth_d, 0.3), ("rho_a", truth_a, 0.1)):
        und = r.textures[name]["undetermined_map"]
        assert und[seen].mean() > 0.9, name  # the trade-off is caught
        fitted = np.asarray(r.material[name])
        np.testing.assert_array_equal(fitted[und], np.full(truth.shape, s0)[und])
        if (~und).any():
            assert _relative_rms(fitted, truth, ~und) <= 0.01
    # the smoothness prior fills them all (finite, non-negative), the map unchanged
    rp = pf.fit(start, target, free=("rho_a", "rho_d"), dtype=jnp.float64, texture_smoothness=1e-2)
    for name in ("rho_d", "rho_a"):
        info = rp.textures[name]
        np.testing.assert_array_equal(info["undetermined_map"], r.textures[name]["undetermined_map"])
        assert info["filled"] == info["undetermined"] and info["smoothness"] == 1e-2
        assert np.all(np.isfinite(np.asarray(rp.material[name])))


def _ramp_plane(wrap="clamp", size=32, side=8):
    """An orthographic face-on view of a plane textured with a linear ramp (a
    harmonic function: the prior's fill of a hole in it is the ramp itself)."""
    y, x = np.mgrid[0:side, 0:side] / (side - 1)
    ramp = np.stack([0.2 + 0.6 * x, 0.3 + 0.4 * y, 0.2 + 0.3 * x + 0.3 * y], -1)
    d = {
        "mesh": {"builtin": "plane", "size": 2.0, "subdivisions": 2},
        "camera": {"projection": "orthographic", "eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0],
                   "height_world": 2.0, "near": 0.5, "far": 10.0, "width": size, "height": size},
        "lights": [{"type": "directional", "direction": [0.3, -0.2, -1.0], "L_a": [0, 0, 0], "L_d": [0.5, 0.25, 1.0],
                    "L_s": [0, 0, 0]}],
        "material": {"rho_a": 0.0, "rho_d": 1.0, "rho_s": 0.0, "shininess": 10.0},
        "components": ["diffuse"],
    }
    scene = pf.Scene.from_dict(d).replace(material={"rho_d": Texture(ramp, wrap)})
    return scene, ramp


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
def test_the_smoothness_prior_fills_an_unseen_patch_of_a_ramp(dtype):
    """A masked square of pixels leaves a patch of texels undetermined; with the
    prior they are filled from their neighbours, to the ramp; the determined
    texels do not move measurably; without it (None, the default) the patch keeps
    its start values, bit for bit the fit without the keyword."""
    scene, ramp = _ramp_plane()
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    mask = np.ones((32, 32), bool)
    mask[10:22, 10:22] = False
    start = scene.replace(material={"rho_d": Texture(np.full(ramp.shape, 0.9), "clamp")})
    plain = pf.fit(start, target, mask=mask, dtype=dtype)
    same = pf.fit(start, target, mask=mask, dtype=dtype, texture_smoothness=None)
    np.testing.assert_array_equal(np.asarray(same.material["rho_d"]), np.asarray(plain.material["rho_d"]))
    assert same.textures["rho_d"].keys() == plain.textures["rho_d"].keys()
    assert all(np.array_equal(same.textures["rho_d"][k], plain.textures["rho_d"][k]) for k in plain.textures["rho_d"])
    und = plain.textures["rho_d"]["undetermined_map"]
    assert 4 <= und.sum() <= 16 and "filled" not in plain.textures["rho_d"]
    np.testing.assert_array_equal(np.asarray(plain.material["rho_d"])[und], 0.9)
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    for lam in (1e-5, 1.0):
        r = pf.fit(start, target, mask=mask, dtype=dtype, texture_smoothness=lam)
        info = r.textures["rho_d"]
        np.testing.assert_array_equal(info["undetermined_map"], und)  # the data's own verdict
        assert info["filled"] == und.sum() and info["smoothness"] == lam
        fitted = np.asarray(r.material["rho_d"])
        np.testing.assert_allclose(fitted[und], ramp[und], rtol=0, atol=1e-3)
        assert np.abs(fitted[und] - 0.9).min() > 0.2  # (not the start)
        np.testing.assert_allclose(fitted[~und], np.asarray(plain.material["rho_d"])[~und], rtol=0,
                                   atol=tol if lam < 0.1 else 0.05)  # (lam 1: as strong as the data)
        assert any("filled from their neighbours" in w for w in r.warnings)


def test_a_small_prior_leaves_the_determined_texels_of_a_rough_texture(views):
    """On the six views of the noisy texture (its Laplacian is large), a prior of
    1e-5 moves the determined texels by less than 1e-4 relative (the bias grows
    like the weight times the texture's Laplacian), and fills the poles with finite
    values inside the texture's range."""
    truth, scenes, targets = views
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3))}) for sc in scenes]
    plain = pf.fit(starts, targets, free=("rho_d",), dtype=jnp.float64)
    r = pf.fit(starts, targets, free=("rho_d",), dtype=jnp.float64, texture_smoothness=1e-5)
    und = plain.textures["rho_d"]["undetermined_map"]
    np.testing.assert_array_equal(r.textures["rho_d"]["undetermined_map"], und)
    a, b = np.asarray(r.material["rho_d"]), np.asarray(plain.material["rho_d"])
    assert 0 < _relative_rms(a, b, ~und) < 1e-4
    assert np.all(np.isfinite(a[und])) and a[und].min() >= 0 and a[und].max() <= 1.2
    assert np.abs(a[und] - 0.3).max() > 0.05  # filled: not the start


def test_texture_smoothness_refuses_bad_values_in_one_line(views):
    truth, scenes, targets = views
    sc, tg = scenes[0], targets[0]
    for bad in (-1.0, 0.0, float("nan"), float("inf"), "1", True):
        with pytest.raises(pf.FitError, match=r"^texture_smoothness: expected a finite number > 0 \(or None: no prior\), got "):
            pf.fit(sc, tg, free=("rho_d",), texture_smoothness=bad)
    plain = pf.Scene.from_dict({**sc.to_dict(), "material": {"rho_a": 0.2, "rho_d": 0.5, "rho_s": 0.4, "shininess": 20.0}})
    with pytest.raises(pf.FitError, match=r"^texture_smoothness: applies to a textured fit only"):
        pf.fit(plain, tg, texture_smoothness=1.0)


def test_save_of_views_on_two_meshes_writes_each_its_mesh(tmp_path):
    """Views of one texture on two meshes (a coarse and a fine uv sphere): the second
    view's scene file gets its own OBJ and renders that view's model image."""
    truth = _texels(16, 16)
    a, b = _views(2, 48, truth)
    b = pf.Scene.from_dict({**b.to_dict(), "mesh": {"builtin": "uv_sphere", "rings": 24, "segments": 48}}).replace(
        material={"rho_d": Texture(truth)})
    scenes = [a, b]
    targets = [np.asarray(pf.render(sc, dtype=jnp.float64)) for sc in scenes]
    starts = [sc.replace(material={"rho_d": Texture(np.full(truth.shape, 0.3))}) for sc in scenes]
    r = pf.fit(starts, targets, free=("rho_d",), dtype=jnp.float64)
    r.save(tmp_path / "fit")
    names = {p.name for p in (tmp_path / "fit").iterdir()}
    assert {"scene.json", "scene_1.json", "mesh.obj", "mesh_1.obj"} <= names
    d = json.loads((tmp_path / "fit" / "scene_1.json").read_text())
    assert d["mesh"] == {"path": "mesh_1.obj"} and d["material"]["rho_d"] == {"texture": "rho_d.exr", "wrap": "repeat"}
    for i in (0, 1):
        v = _textured._View(scenes[i], targets[i], None, np.float64, None, "target")
        name = "scene.json" if i == 0 else "scene_1.json"
        img = np.asarray(pf.render(pf.load_scene(tmp_path / "fit" / name), dtype=jnp.float64))[..., :3]
        np.testing.assert_allclose(img[v.used], r.model_images()[i][v.used], rtol=0, atol=1e-6)
