"""The Mitsuba 3 bridge: gl_phong renders what phongfit renders, silhouettes agree
with box-filtered coverage, the physically based targets render, and fitting a
gl_phong target recovers its parameters."""

import math
import os

import numpy as np
import pytest

import phongfit as pf
import phongfit.mitsuba as pfm
from phongfit._scene import SceneError

SPP = 32


def _scene(width=80, height=64, **changes):
    """A convex mesh (icosphere) under lights in front: no light is ever below the
    geometric surface where phongfit's terms are nonzero, except in the band near
    the terminator (masked out below)."""
    base = dict(
        mesh={"builtin": "icosphere", "subdivisions": 3},
        model=[[0.9, 0.0, 0.2, 0.1], [0.0, 1.1, 0.0, -0.05], [-0.2, 0.0, 0.9, 0.0], [0, 0, 0, 1]],
        camera={"eye": [0.4, 0.6, 4.0], "width": width, "height": height},
        lights=[
            {"type": "point", "position": [2, 2, 3], "L_a": [0.1, 0.2, 0.3],
             "L_d": [0.6, 0.3, 0.9], "L_s": [0.3, 0.7, 0.4], "attenuation": [0, 0, 1]},
            {"type": "directional", "direction": [0.4, -0.5, -1.0], "L_a": [0.05, 0.0, 0.0],
             "L_d": [0.4, 0.4, 0.2], "L_s": [0.4, 0.4, 0.2]},
        ],
        material={"rho_a": [0.5, 0.6, 0.7], "rho_d": [0.8, 0.5, 0.3], "rho_s": 0.7, "shininess": 20.0},
    )
    base.update(changes)
    return pf.default_scene(**base)


def _erode(mask):
    m = mask.copy()
    m[1:] &= mask[:-1]
    m[:-1] &= mask[1:]
    m[:, 1:] &= mask[:, :-1]
    m[:, :-1] &= mask[:, 1:]
    m[0, :] = m[-1, :] = m[:, 0] = m[:, -1] = False
    return m


def _lit_everywhere(scene, cos_min=0.1):
    """Pixels where max(-n.l, 0) > cos_min for every light (the contract's cosine,
    rendered by phongfit itself): away from each light's terminator."""
    ok = None
    for light in scene.to_dict()["lights"]:
        one = {**light, "L_a": [0, 0, 0], "L_d": [1, 1, 1], "L_s": [0, 0, 0]}
        if one["type"] == "point":
            one["attenuation"] = [1, 0, 0]
        s = scene.replace(lights=[one], material={"rho_d": 1.0})
        cos = np.asarray(pf.render(s, components=("diffuse",)))[..., 0]
        ok = cos > cos_min if ok is None else ok & (cos > cos_min)
    return ok


def _interior(scene, *images):
    mask = np.ones(images[0].shape[:2], bool)
    for img in images:
        mask &= img[..., 3] == 1
    return _erode(mask) & _lit_everywhere(scene)


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_parse_bsdf_option():
    assert pfm.parse_bsdf_option("plastic") == {"type": "plastic"}
    assert pfm.parse_bsdf_option("roughplastic:alpha=0.1, distribution=ggx") == {
        "type": "roughplastic", "alpha": 0.1, "distribution": "ggx"}
    assert pfm.parse_bsdf_option("diffuse:reflectance=0.2/0.4/0.8") == {
        "type": "diffuse", "reflectance": [0.2, 0.4, 0.8]}
    for bad in ("velvet", "diffuse:reflectance", "diffuse:reflectance=1/2"):
        with pytest.raises(SceneError, match="--bsdf"):
            pfm.parse_bsdf_option(bad)


def test_refuses_gouraud_and_flat():
    # Checked before Mitsuba is imported: no Mitsuba needed.
    for shading in ("gouraud", "flat", "flat_face"):
        with pytest.raises(SceneError, match="no Mitsuba counterpart"):
            pfm.render_mitsuba(pf.default_scene(), shading=shading)


@pytest.mark.mitsuba
def test_llvm_library(mitsuba_available):
    path = os.environ["DRJIT_LIBLLVM_PATH"]
    assert os.path.isfile(path)
    found = pfm.find_libllvm()
    assert found is not None and "14" not in os.path.basename(found) and "15" not in os.path.basename(found)


@pytest.mark.mitsuba
def test_gl_phong_matches_phong_interior(mitsuba_available):
    """Interior pixels agree to within the Monte-Carlo noise of the pixel box
    filter, estimated from two seeds: E|a - b|^2 = 2 sigma^2, E|a - r|^2 =
    sigma^2 + bias^2. The same bound rejects a shininess 10% off."""
    scene = _scene()
    a = pfm.render_mitsuba(scene, spp=SPP, seed=0)
    b = pfm.render_mitsuba(scene, spp=SPP, seed=1)
    r = np.asarray(pf.render(scene, shading="phong"))
    m = _interior(scene, a, b, r)
    assert m.sum() > 1000
    sigma = _rms((a - b)[m][:, :3]) / math.sqrt(2)
    assert 1e-5 < sigma < 5e-3
    err = _rms((a - r)[m][:, :3])
    assert err < 1.5 * sigma, (err, sigma)
    assert np.quantile(np.abs(a - r)[m][:, :3], 0.999) < 10 * sigma
    wrong = np.asarray(pf.render(scene.replace(material={"shininess": 22.0})))
    assert _rms((a - wrong)[m][:, :3]) > 1.5 * sigma
    # Each term on its own, too.
    for comps in (("ambient",), ("diffuse",), ("specular",)):
        a1 = pfm.render_mitsuba(scene, spp=SPP, seed=0, components=comps)
        r1 = np.asarray(pf.render(scene, components=comps))
        assert _rms((a1 - r1)[m][:, :3]) < 1.5 * sigma + 1e-6, comps


@pytest.mark.mitsuba
def test_gl_phong_attenuation_correction(mitsuba_available):
    """gl_phong undoes Mitsuba's 1/d^2 for a light whose attenuation is not [0, 0, 1]."""
    scene = _scene(48, 48, lights=[{"type": "point", "position": [1.5, 2, 3], "L_a": [0, 0, 0],
                                    "L_d": [1, 1, 1], "L_s": [1, 1, 1], "attenuation": [1, 0.2, 0.1]}])
    a = pfm.render_mitsuba(scene, spp=SPP, seed=0)
    b = pfm.render_mitsuba(scene, spp=SPP, seed=1)
    r = np.asarray(pf.render(scene))
    m = _interior(scene, a, b, r)
    sigma = _rms((a - b)[m][:, :3]) / math.sqrt(2)
    assert _rms((a - r)[m][:, :3]) < 1.5 * sigma
    inv_sq = np.asarray(pf.render(scene.replace(lights=[{**scene.to_dict()["lights"][0], "attenuation": [0, 0, 1]}])))
    assert _rms((a - inv_sq)[m][:, :3]) > 10 * sigma


@pytest.mark.mitsuba
def test_silhouettes_agree(mitsuba_available):
    """Mitsuba's alpha is the box-filtered coverage; phongfit's supersampled alpha
    estimates the same integral, its 1-sample alpha thresholds it."""
    scene = _scene()
    a = pfm.render_mitsuba(scene, spp=64, seed=0)[..., 3]
    r1 = np.asarray(pf.render(scene))[..., 3]
    r4 = np.asarray(pf.render(scene.replace(supersample=4)))[..., 3]
    hard = ((a > 0.5) & (r1 > 0.5)).sum() / ((a > 0.5) | (r1 > 0.5)).sum()
    soft = np.minimum(a, r4).sum() / np.maximum(a, r4).sum()
    assert hard >= 0.99 and soft >= 0.99, (hard, soft)
    edge = (a > 0) & (a < 1)
    assert edge.sum() > 100
    # 64 samples: binomial noise <= 1/16; the 4x4 grid: a quantisation of 1/16.
    assert np.mean(np.abs(a - r4)[edge]) < 0.06


@pytest.mark.mitsuba
def test_diffuse_bsdf_closed_form(mitsuba_available):
    """Mitsuba's `diffuse` is rho/pi * cos under intensity/d^2: phongfit with
    rho_d = R/pi, no specular, attenuation [0, 0, 1]."""
    R = np.array([0.2, 0.5, 0.8])
    scene = _scene(48, 48, lights=[{"type": "point", "position": [2, 2, 3], "L_a": [0, 0, 0],
                                    "L_d": [5, 5, 5], "L_s": [5, 5, 5], "attenuation": [0, 0, 1]}])
    bsdf = {"type": "diffuse", "reflectance": R.tolist()}
    a = pfm.render_mitsuba(scene, spp=SPP, seed=0, bsdf=bsdf)
    b = pfm.render_mitsuba(scene, spp=SPP, seed=1, bsdf=bsdf)
    r = np.asarray(pf.render(scene.replace(material={"rho_d": (R / np.pi).tolist(), "rho_s": 0.0})))
    m = _interior(scene, a, b, r)
    sigma = _rms((a - b)[m][:, :3]) / math.sqrt(2)
    assert _rms((a - r)[m][:, :3]) < 1.5 * sigma + 1e-7


@pytest.mark.mitsuba
def test_physically_based_targets(mitsuba_available):
    """Each BSDF renders by name (scene file or argument); roughplastic's highlight
    sharpens as alpha falls; a smooth conductor under point lights is black (a
    delta lobe never meets a delta light)."""
    scene = _scene(48, 48)
    peaks = []
    for alpha in (0.05, 0.2, 0.5):
        img = pfm.render_mitsuba(scene, spp=16, bsdf=f"roughplastic:alpha={alpha}", components=("diffuse", "specular"))
        assert np.all(np.isfinite(img)) and img.min() >= 0
        peaks.append(img[..., :3].max())
    assert peaks[0] > peaks[1] > peaks[2]
    for name in ("diffuse", "plastic", "roughconductor"):
        img = pfm.render_mitsuba(scene.replace(material={"bsdf": {"type": name}}), spp=8)
        assert img.shape == (48, 48, 4) and np.all(np.isfinite(img)) and img[..., :3].max() > 0.01, name
    img = pfm.render_mitsuba(scene, spp=8, bsdf="conductor", components=("diffuse", "specular"))
    assert img[..., :3].max() == 0 and img[..., 3].max() == 1


@pytest.mark.mitsuba
def test_to_mitsuba_dict_loads(mitsuba_available):
    mi = pfm.require_mitsuba()
    scene = _scene(32, 24, lights=[_scene().to_dict()["lights"][1]])
    s = mi.load_dict(pfm.to_mitsuba_dict(scene, spp=4))
    params = mi.traverse(s)
    assert "mesh.bsdf.shininess" in params and "mesh.emitter.radiance.value" in params
    assert tuple(mi.render(s).shape) == (24, 32, 4)
    with pytest.raises(SceneError, match="lights\\[0\\]"):
        pfm.to_mitsuba_dict(_scene(), spp=4)  # two lights, L_s != L_d


@pytest.mark.mitsuba
def test_fit_gl_phong_target_recovers_parameters(mitsuba_available):
    """pf.fit on a gl_phong render (alpha < 1 pixels left out) recovers every
    parameter to within 2%."""
    from phongfit.fit import fit

    truth = {"rho_a": 0.4, "rho_d": 0.7, "rho_s": 0.5, "shininess": 15.0}
    scene = _scene(96, 96, lights=[_scene().to_dict()["lights"][0]], material=truth)
    target = pfm.render_mitsuba(scene, spp=64, seed=3)
    start = scene.replace(material={"rho_a": 0.2, "rho_d": 0.4, "rho_s": 0.8, "shininess": 30.0})
    mask = _lit_everywhere(scene)
    result = fit(start, target, free=("rho_a", "rho_d", "rho_s", "shininess"), mask=mask)
    for k, v in truth.items():
        got = float(np.mean(result.material[k]))
        assert abs(got - v) <= 0.02 * v, (k, got, v)


def test_missing_llvm_says_what_to_install(monkeypatch):
    from phongfit.mitsuba import _env

    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(_env, "find_libllvm", lambda: None)
    with pytest.raises(pfm.MitsubaUnavailable, match="apt-get install libllvm19"):
        _env._set_llvm_path()
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", "/somewhere/libLLVM.so")
    _env._set_llvm_path()  # a path the user set is left alone
    assert os.environ["DRJIT_LIBLLVM_PATH"] == "/somewhere/libLLVM.so"
    assert _env._llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1") == 19
    assert _env._llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1") == 15


@pytest.mark.mitsuba
def test_light_below_surface_is_where_they_differ(mitsuba_available):
    """The one disagreement: the seed's specular term is not gated, so phongfit
    shows a highlight where the light is below the surface; Mitsuba's shadow ray
    finds the mesh itself in the way and samples no light. With specular_gate on,
    both are zero there."""
    d = [-1.0, 0.0, 0.5]
    light = {"type": "directional", "direction": d, "L_a": [0, 0, 0], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}
    scene = _scene(48, 48, model=np.eye(4).tolist(), lights=[light], material={"shininess": 2.0})
    flipped = scene.replace(lights=[{**light, "direction": [-x for x in d]}])
    below = _erode(_lit_everywhere(flipped, cos_min=0.1))  # max(n.l, 0) > 0.1: the light is well below
    spec_pf = np.asarray(pf.render(scene, components=("specular",)))[..., 0]
    spec_mi = pfm.render_mitsuba(scene, spp=8, components=("specular",))[..., 0]
    assert below.sum() > 50
    assert spec_pf[below].max() > 0.01
    assert spec_mi[below].max() == 0
    gated = scene.replace(specular_gate=True)
    assert np.asarray(pf.render(gated, components=("specular",)))[..., 0][below].max() == 0
    assert pfm.render_mitsuba(gated, spp=8, components=("specular",))[..., 0][below].max() == 0


@pytest.mark.slow
@pytest.mark.mitsuba
def test_experiment_quick(mitsuba_available, tmp_path):
    """experiments/mitsuba_fit.py --quick: the fitted shininess of a narrow
    roughplastic lobe is near (2/alpha^2 - 2)/4, and Adam reduces the error."""
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "experiments", "mitsuba_fit.py")
    spec = importlib.util.spec_from_file_location("mitsuba_fit", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--quick", "--out", str(tmp_path), "--figures", str(tmp_path)])
    row = out["sweep"][0]
    assert row["alpha"] == 0.1 and abs(row["s_fit"] / row["s_reflect"] - 1) < 0.2
    curve = out["mitsuba_adam"]["curve"]
    assert curve[-1][1] < curve[0][1]
    assert out["phongfit"]["curve"][-1][1] < 0.05


def _ortho(scene, **camera):
    cam = {"projection": "orthographic", "eye": [0.4, 0.6, 4.0], "target": [0, 0, 0], "up": [0, 1, 0],
           "height_world": 2.6, "near": 0.5, "far": 20.0, "width": scene.camera.width, "height": scene.camera.height}
    return scene.replace(camera={**cam, **camera})


@pytest.mark.mitsuba
def test_orthographic_sensor_matches_phong(mitsuba_available):
    """Mitsuba's `orthographic` sensor, its to_world scaled to glOrtho's view volume
    (height_world high, height_world * width / height wide): the same silhouette and,
    inside, the same colours as phongfit's orthographic camera (e = the view
    direction at every pixel), within the Monte-Carlo noise of the pixel box filter.
    A view volume 3% larger, or e taken from the eye position, does not match."""
    scene = _ortho(_scene())
    a = pfm.render_mitsuba(scene, spp=SPP, seed=0)
    b = pfm.render_mitsuba(scene, spp=SPP, seed=1)
    r = np.asarray(pf.render(scene))
    m = _interior(scene, a, b, r)
    assert m.sum() > 1000
    sigma = _rms((a - b)[m][:, :3]) / math.sqrt(2)
    assert 1e-5 < sigma < 5e-3
    assert _rms((a - r)[m][:, :3]) < 1.5 * sigma
    r4 = np.asarray(pf.render(scene.replace(supersample=4)))[..., 3]
    assert np.minimum(a[..., 3], r4).sum() / np.maximum(a[..., 3], r4).sum() >= 0.99
    bigger = np.asarray(pf.render(_ortho(_scene(), height_world=2.6 * 1.03).replace(supersample=4)))[..., 3]
    assert np.minimum(a[..., 3], bigger).sum() / np.maximum(a[..., 3], bigger).sum() < 0.97
    # e from the eye position (a perspective camera's), everything else the same:
    # only the specular term moves, and by much more than the noise.
    from phongfit._scene import OrthographicCamera

    class _FromEye(OrthographicCamera):
        def eye_direction(self, p):
            return pf.PerspectiveCamera.eye_direction(self, p)

    import equinox as eqx

    c = scene.camera
    from_eye = _FromEye(
        eye=c.eye, target=c.target, up=c.up, height_world=c.height_world, near=c.near, far=c.far, width=c.width, height=c.height
    )
    wrong = np.asarray(pf.render(eqx.tree_at(lambda s: s.camera, scene, from_eye)))
    assert _rms((a - wrong)[m][:, :3]) > 5 * sigma
