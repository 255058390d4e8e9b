"""`pf.photometric_stereo(specular="clusters" | "pixel")`: lobes that vary over the
object, recovered from captures phongfit renders itself (its renderer draws rho_s
and shininess maps on a normal map), their files, scenes and CLI, and bad input."""

import json
import os

import jax
import numpy as np
import pytest
from test_photometric_stereo import lights, render_capture, sphere, write_folder

import phongfit as pf
from phongfit._cli import main
from phongfit.photometric import CaptureError

OFF = {"smooth": 0.0, "anchors": False}
#: Two materials: left of the centre line a red, sharp, bright lobe; right a blue, broad, dim one.
LOBES = ({"rho_s": [0.6, 0.55, 0.5], "shininess": 80.0}, {"rho_s": [0.25, 0.3, 0.35], "shininess": 12.0})


def two_materials(h=40, w=48):
    normals, mask = sphere(h, w)
    j, i = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    right = i >= w // 2
    rho_d = np.where(right[..., None], [0.15, 0.3, 0.6], [0.6, 0.3, 0.15]) * (1 - 0.1 * (j / h))[..., None]
    rho_s = np.where(right[..., None], LOBES[1]["rho_s"], LOBES[0]["rho_s"])
    s = np.where(right, LOBES[1]["shininess"], LOBES[0]["shininess"])
    return normals, mask, rho_d, rho_s, s, right


@pytest.fixture(scope="module")
def clustered(tmp_path_factory):
    normals, mask, rho_d, rho_s, s, right = two_materials()
    d, e = lights(24, seed=3)
    codes = render_capture(normals, mask, rho_d, d, e, truth={"rho_s": rho_s, "shininess": s}, noise=2e-4)
    folder = write_folder(tmp_path_factory.mktemp("spec") / "capture", codes, d, e, mask, normals)
    return {"folder": folder, "normals": normals, "mask": mask, "right": right, "d": d, "e": e}


def _check_two_lobes(cap, synth, rtol_s=0.1, rtol_rho=0.25):
    mask = cap.mask
    assert cap.rho_s.shape == (2, 3) and cap.shininess.shape == (2,)
    assert cap.clusters.shape == mask.shape and np.all(cap.clusters[~mask] == -1)
    # Each true material's pixels: one cluster (>= 95 %), and that cluster's lobe.
    for side, truth in zip((False, True), LOBES):
        labels = cap.clusters[mask & (synth["right"] == side)]
        c = np.bincount(labels, minlength=2).argmax()
        assert np.mean(labels == c) > 0.95
        np.testing.assert_allclose(cap.shininess[c], truth["shininess"], rtol=rtol_s)
        np.testing.assert_allclose(cap.rho_s[c], truth["rho_s"], rtol=rtol_rho)
    se = cap.specular_info["standard_errors"]
    assert all(x is not None and 0 < x < 0.2 for x in se["log_shininess"])
    assert np.all(np.isfinite(cap.rho_d)) and np.all(np.isfinite(cap.normals))


def test_clusters_given_recover_both_lobes(clustered):
    cap = pf.photometric_stereo(clustered["folder"], specular="clusters", clusters=2, **OFF)
    _check_two_lobes(cap, clustered)
    assert cap.specular_info["criterion"] == "given" and cap.specular_info["k"] == 2
    # The shared lobe cannot follow two materials: the clusters predict the photographs better.
    shared = pf.photometric_stereo(clustered["folder"], **OFF)
    assert np.mean(cap.image_relative_rmse) < 0.8 * np.mean(shared.image_relative_rmse)


def test_clusters_chosen_by_held_out_rss(clustered):
    cap = pf.photometric_stereo(clustered["folder"], specular="clusters", **OFF)
    info = cap.specular_info
    assert info["k"] == 2 and info["tried"] == [1, 2, 3, 4] and len(info["held_out_rss"]) == 4
    assert info["held_out_rss"][1] < 0.9 * info["held_out_rss"][0]
    _check_two_lobes(cap, clustered)


def test_one_material_chooses_one_cluster(tmp_path):
    normals, mask = sphere(30, 36)
    d, e = lights(20, seed=1)
    rho_d = np.broadcast_to([0.5, 0.4, 0.3], mask.shape + (3,)).copy()
    codes = render_capture(normals, mask, rho_d, d, e, noise=2e-4)
    cap = pf.photometric_stereo(write_folder(tmp_path / "c", codes, d, e, mask), specular="clusters", **OFF)
    assert cap.specular_info["k"] == 1 and cap.rho_s.shape == (1, 3)
    np.testing.assert_allclose(cap.shininess[0], 60.0, rtol=0.1)


def test_clusters_float64(clustered):
    with jax.enable_x64(True):
        cap = pf.photometric_stereo(clustered["folder"], specular="clusters", clusters=2, dtype=np.float64, **OFF)
    assert cap.normals.dtype == np.float64
    _check_two_lobes(cap, clustered)


def test_clusters_scenes_files_and_cli(clustered, tmp_path, capsys):
    """scenes() carry the clusters' lobes as maps (pf.render draws them: = predict);
    save writes rho_s.exr, shininess.exr, clusters.png; scene.json renders the same;
    the CLI writes them all or nothing."""
    import imagecodecs

    cap = pf.photometric_stereo(clustered["folder"], specular="clusters", clusters=2, **OFF)
    for k in (0, 5):
        image = np.asarray(pf.render(cap.scenes()[k], dtype=np.float64))
        np.testing.assert_allclose(image[..., :3], cap.predict(clustered["d"][k], clustered["e"][k]), rtol=5e-6, atol=2e-6)
    out = tmp_path / "out"
    paths = cap.save(out)
    names = {"rho_s.exr", "shininess.exr", "clusters.png", "scene.json", "material.json", "report.json"}
    assert names <= set(os.listdir(out)) == {os.path.basename(p) for p in paths}
    labels = imagecodecs.png_decode((out / "clusters.png").read_bytes()).astype(int) - 1
    np.testing.assert_array_equal(labels, cap.clusters)
    rho_s, s = cap.specular_maps()
    np.testing.assert_allclose(pf.load_image(out / "rho_s.exr"), rho_s, rtol=1e-6)
    material = json.loads((out / "material.json").read_text())
    assert len(material["clusters"]) == 2 and material["standard_errors"]["log_shininess"][0] > 0
    report = json.loads((out / "report.json").read_text())
    assert report["specular"] == "clusters" and report["specular_info"]["k"] == 2
    scene = pf.load_scene(out / "scene.json")
    np.testing.assert_allclose(np.asarray(scene.material.shininess), s, rtol=1e-6)
    image = np.asarray(pf.render(scene, dtype=np.float64))
    np.testing.assert_allclose(image[..., :3], cap.predict(cap.directions[0], cap.intensities[0]), atol=1e-5)
    # The CLI; then a failure while writing the labels leaves no folder behind.
    cli = tmp_path / "cli"
    argv = ["photometric-stereo", str(clustered["folder"]), "--out", str(cli), "--specular", "clusters",
            "--clusters", "2", "--smooth", "0", "--no-anchors"]
    assert main(argv) == 0
    assert names <= set(os.listdir(cli))
    from phongfit.photometric import _write

    def broken(*a, **k):
        raise RuntimeError("disk full")

    before = set(os.listdir(tmp_path))
    _png = _write._png_labels
    _write._png_labels = broken
    try:
        with pytest.raises(RuntimeError):
            cap.save(tmp_path / "never")
    finally:
        _write._png_labels = _png
    assert set(os.listdir(tmp_path)) == before


# -- per pixel --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def smooth_field(tmp_path_factory):
    """Shininess varying smoothly from 15 (left) to 120 (right), rho_s uniform."""
    h, w = 40, 48
    normals, mask = sphere(h, w)
    j, i = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    s = np.exp(np.log(15.0) + np.log(120.0 / 15.0) * i / (w - 1))
    rho_d = np.broadcast_to([0.5, 0.35, 0.25], mask.shape + (3,)).copy()
    d, e = lights(32, seed=5)
    truth = {"rho_s": [0.45, 0.45, 0.4], "shininess": s}
    codes = render_capture(normals, mask, rho_d, d, e, truth=truth, noise=2e-4)
    folder = write_folder(tmp_path_factory.mktemp("pix") / "capture", codes, d, e, mask, normals)
    return {"folder": folder, "normals": normals, "mask": mask, "s": s, "rho_s": truth["rho_s"], "d": d, "e": e}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_pixel_recovers_a_smooth_shininess_field(smooth_field, dtype):
    with jax.enable_x64(dtype == np.float64):
        cap = pf.photometric_stereo(smooth_field["folder"], specular="pixel", dtype=dtype, **OFF)
    mask = cap.mask
    assert cap.rho_s.shape == mask.shape + (3,) and cap.shininess.shape == mask.shape
    assert np.all(np.isfinite(cap.rho_s)) and np.all(cap.shininess > 0) and np.all(np.isfinite(cap.rho_d))
    det = cap.specular_determined
    assert det.shape == mask.shape and not np.any(det & ~mask)
    info = cap.specular_info
    assert info["determined"] == int(det.sum()) and info["no_highlight"] == int((mask & ~det).sum())
    assert det.sum() > 0.5 * mask.sum()
    rel = np.abs(np.log(cap.shininess[det] / smooth_field["s"][det]))
    assert np.median(rel) < 0.25, np.median(rel)
    # It follows the field: the left third's shininess is well below the right third's.
    h, w = mask.shape
    cols = np.arange(w)[None].repeat(h, 0)
    left, right = det & (cols < w // 3), det & (cols >= 2 * w // 3)
    # (Weakly: the true medians are about 25 and 70; the normals' errors broaden the
    # sharp side's lobe, docs/photos.md.)
    assert np.median(cap.shininess[right]) > 1.15 * np.median(cap.shininess[left])
    np.testing.assert_allclose(np.median(cap.rho_s[det], 0), smooth_field["rho_s"], rtol=0.15)
    # Better than one shared lobe on the photographs it fitted.
    shared = pf.photometric_stereo(smooth_field["folder"], **OFF)
    assert np.mean(cap.image_relative_rmse) < np.mean(shared.image_relative_rmse)
    # scenes() draws the maps.
    image = np.asarray(pf.render(cap.scenes()[2], dtype=np.float64))
    np.testing.assert_allclose(image[..., :3], cap.predict(smooth_field["d"][2], smooth_field["e"][2]), rtol=5e-6, atol=2e-6)


def test_pixel_files(smooth_field, tmp_path):
    cap = pf.photometric_stereo(smooth_field["folder"], specular="pixel", **OFF)
    out = tmp_path / "out"
    out.mkdir()
    (out / "clusters.png").write_bytes(b"an earlier clusters capture's labels")
    cap.save(out)  # into a folder an earlier run of another mode wrote: its labels go
    assert {"rho_s.exr", "shininess.exr"} <= set(os.listdir(out)) and "clusters.png" not in os.listdir(out)
    scene = pf.load_scene(out / "scene.json")
    np.testing.assert_allclose(np.asarray(scene.material.shininess), cap.specular_maps()[1], rtol=1e-6)
    report = json.loads((out / "report.json").read_text())
    assert report["specular_info"]["no_highlight"] == cap.specular_info["no_highlight"]
    shared = pf.photometric_stereo(smooth_field["folder"], **OFF)
    shared.save(out)  # a shared lobe over it: no lobe maps left behind
    assert not {"rho_s.exr", "shininess.exr"} & set(os.listdir(out))


# -- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize("kw, words", [
    ({"specular": "clusters", "clusters": 0}, "clusters: expected a number of clusters >= 1"),
    ({"specular": "clusters", "clusters": 1.5}, "clusters: expected"),
    ({"specular": "clusters", "clusters": True}, "clusters: expected"),
    ({"specular": "shared", "clusters": 2}, "clusters: needs specular='clusters'"),
    ({"specular": "pixel", "clusters": 2}, "clusters: needs specular='clusters'"),
    ({"specular": "lumpy"}, "specular: unknown value 'lumpy'"),
    ({"specular": "pixel", "skirt": 10.0}, "skirt: needs specular='shared'"),
    ({"specular": "clusters", "tile": 64, **OFF}, "tile: specular='clusters' is not tiled"),
    ({"specular": "pixel", "tile": 64, **OFF}, "tile: specular='pixel' is not tiled"),
])
def test_bad_options_one_line(clustered, kw, words):
    with pytest.raises(CaptureError) as err:
        pf.photometric_stereo(clustered["folder"], **kw)
    assert words in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("argv, words", [
    (["--specular", "shared", "--clusters", "2"], "--clusters: needs --specular clusters"),
    (["--specular", "clusters", "--clusters", "0"], "--clusters: must be"),
    (["--specular", "pixel", "--tile", "64", "--smooth", "0", "--no-anchors"], "--tile: --specular pixel is not tiled"),
])
def test_cli_refuses(clustered, tmp_path, capsys, argv, words):
    out = tmp_path / "never"
    assert main(["photometric-stereo", str(clustered["folder"]), "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_map_shapes_are_checked():
    """rho_s and shininess maps are a normal map's size; shininess > 0; a mesh takes none;
    pf.fit refuses them in one line."""
    normals, mask = sphere(8, 10)
    nm = pf.NormalMap(normals, mask)
    scene = pf.default_scene()
    with pytest.raises(pf.SceneError, match="needs normal-map geometry"):
        scene.replace(material={"rho_s": np.ones((4, 4, 3))})
    with pytest.raises(pf.SceneError, match="shininess"):
        scene.replace(material={"shininess": np.ones((4, 4))})
    base = pf.Scene(mesh=nm, model=np.eye(4), camera=pf.OrthographicCamera(
        eye=np.array([0.0, 0, 1]), target=np.zeros(3), up=np.array([0.0, 1, 0]), near=np.array(0.5),
        far=np.array(1.5), width=10, height=8, height_world=np.array(8.0)),
        lights=(pf.DirectionalLight(direction=np.array([0.0, 0, -1]), L_a=np.zeros(3), L_d=np.ones(3), L_s=np.ones(3)),),
        material=pf.Material(rho_a=np.array(0.0), rho_d=np.array(0.5), rho_s=np.ones((8, 10)),
                             shininess=np.full((8, 10), 5.0)),
        background=np.zeros(3), shading="phong", components=("diffuse", "specular"))
    img = np.asarray(pf.render(base))
    assert np.all(np.isfinite(img))
    with pytest.raises(pf.SceneError, match="material.rho_s"):
        base.replace(material={"rho_s": np.ones((8, 9))})
    with pytest.raises(pf.SceneError, match="material.shininess"):
        base.replace(material={"shininess": np.zeros((8, 10))})
    with pytest.raises(pf.FitError, match="material.rho_s: a per-pixel map"):
        pf.fit(base, img)
    # The grey rho_s map and the shininess map in the raster's order: the top row is the top row.
    one = base.replace(material={"shininess": np.where(np.arange(8)[:, None] < 4, 1.0, 5.0) * np.ones((8, 10))})
    top, bottom = np.asarray(pf.render(one, components=("specular",)))[[3, 4], 5, 0]
    n_z = normals[[3, 4], 5, 2]
    np.testing.assert_allclose([top, bottom], [n_z[0] ** 2 * 2 - 1, (n_z[1] ** 2 * 2 - 1) ** 5], rtol=1e-4)
