"""A capture's files (docs/conventions.md section 10), written all or nothing.

Every file is first written into a hidden temporary folder beside the output
folder; only when all of them are there are they moved into place (the whole
folder renamed when it did not exist). Any failure, or an interrupt, removes the
temporary folder, so the output folder never holds half a capture.
"""

import contextlib
import json
import os
import shutil
import tempfile

import numpy as np

from .. import _signals
from ..io._image import save_image
from ._solve import status_names

__all__ = ["save_capture", "report", "FILES", "MAP_FILES", "files_of"]

FILES = ("normals.exr", "normal.png", "albedo.exr", "albedo.png", "material.json", "scene.json", "report.json")
#: Written beside FILES when the lobe varies: per pixel, or per cluster (with the labels).
MAP_FILES = {"pixel": ("rho_s.exr", "shininess.exr"), "clusters": ("rho_s.exr", "shininess.exr", "clusters.png")}


def files_of(capture) -> tuple:
    """The files a capture's folder holds."""
    return FILES + MAP_FILES.get(capture.specular, ())


def _json(path, data) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(json.dumps(data, indent=2) + "\n")


def _png16(path, rgb01) -> None:
    import imagecodecs

    codes = np.round(np.clip(np.asarray(rgb01, np.float64), 0, 1) * 65535).astype(np.uint16)
    with open(path, "wb") as f:
        f.write(imagecodecs.png_encode(np.ascontiguousarray(codes)))


def _finite(x):
    x = float(x)
    return x if np.isfinite(x) else None


def report(capture) -> dict:
    """report.json's content."""
    names = status_names()
    counts = {names[k]: int(np.sum(capture.status == k)) for k in (1, 2, 3)}
    out = {
        "fit_seconds": capture.fit_seconds,
        "compile_seconds": capture.compile_seconds,
        "images": list(capture.names),
        "image_rmse": [_finite(x) for x in capture.image_rmse],
        "image_relative_rmse": [_finite(x) for x in capture.image_relative_rmse],
        "pixels": {
            "object": int(capture.object_mask.sum()),
            "fitted": int(capture.mask.sum()),
            "excluded": counts,
            "why": {
                "saturated": "fewer than three observations without a saturated channel",
                "dark": "fewer than three observations above the dark level",
                "undetermined": "the lights kept do not span three dimensions",
            },
        },
        "observations": {
            "used": int(capture.used.sum()),
            "outliers": int(capture.outliers.sum()),
            "rule": "unsaturated, lit by the fitted normal (n.d > 0), and a residual within "
            f"{capture.options.get('outlier', 0):g} robust standard deviations (1.4826 median |r|)",
        },
        "material": capture.material,
        "specular_info": capture.specular_info,
        "diffuse_exponent": capture.diffuse_exponent,
        "skirt": capture.skirt,
        "prior": capture.prior,
        "specular": capture.specular,
        "options": dict(capture.options),
    }
    err = capture.angular_error()
    if err is not None:
        v = err[capture.mask]
        out["angular_error"] = {"mean": float(np.mean(v)), "median": float(np.median(v)),
                                "start_mean": float(_start_error(capture))}
    return out


def _start_error(capture):
    gt = capture.ground_truth / np.maximum(np.linalg.norm(capture.ground_truth, axis=-1, keepdims=True), 1e-300)
    c = np.clip(np.sum(capture.start_normals.astype(np.float64) * gt, -1), -1, 1)
    return np.mean(np.degrees(np.arccos(c))[capture.mask])


def _scene_lobe(capture) -> dict:
    if capture.specular in MAP_FILES:
        return {"rho_s": {"path": "rho_s.exr"}, "shininess": {"path": "shininess.exr"}}
    return capture.material


def _exr_grey(path, plane) -> None:
    """A one-channel (Y) float32 EXR: a scalar map (docs/conventions.md section 10)."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Y": np.ascontiguousarray(np.asarray(plane, np.float32))}) as f:
        f.write(path)


def _png_labels(path, labels) -> None:
    """Cluster labels as a grey PNG: label + 1 (0 off the fitted pixels), 8-bit (16 past 254 clusters)."""
    import imagecodecs

    codes = np.asarray(labels) + 1
    codes = codes.astype(np.uint8 if codes.max(initial=0) < 256 else np.uint16)
    with open(path, "wb") as f:
        f.write(imagecodecs.png_encode(np.ascontiguousarray(codes)))


def scene_dict(capture) -> dict:
    """scene.json: the capture under its first photograph's light, naming the maps."""
    h, w = capture.shape
    d, e = capture.directions[0], capture.intensities[0]
    return {
        "normal_map": {"path": "normals.exr"},
        "camera": {"projection": "orthographic", "eye": [0, 0, 1], "target": [0, 0, 0], "up": [0, 1, 0],
                   "height_world": float(h), "near": 0.5, "far": 1.5, "width": w, "height": h},
        "lights": [{"type": "directional", "direction": [-float(x) for x in d], "L_a": [0, 0, 0],
                    "L_d": [float(x) for x in e], "L_s": [float(x) for x in e]}],
        "material": {"rho_a": 0.0, "rho_d": {"path": "albedo.exr"}, **_scene_lobe(capture)},
        "shading": "phong",
        "components": ["diffuse"] if capture.specular == "none" else ["diffuse", "specular"],
        "background": [0, 0, 0],
    }


def _write_all(capture, tmp, plot_name=None) -> None:
    n = np.where(capture.mask[..., None], capture.normals, 0).astype(np.float32)
    save_image(os.path.join(tmp, "normals.exr"), n)
    flat = np.where(capture.mask[..., None], n, np.array([0, 0, 1], np.float32))  # the flat normal off the object
    _png16(os.path.join(tmp, "normal.png"), (flat + 1) / 2)
    rho_d = np.where(capture.mask[..., None], capture.rho_d, 0).astype(np.float32)
    save_image(os.path.join(tmp, "albedo.exr"), rho_d)
    save_image(os.path.join(tmp, "albedo.png"), np.concatenate([rho_d, capture.mask[..., None].astype(np.float32)], -1))
    material = {**capture.material, "specular": capture.specular, "units": "photo / 65535 per unit light intensity"}
    if capture.specular in MAP_FILES:
        rho_s, shininess = capture.specular_maps()
        save_image(os.path.join(tmp, "rho_s.exr"), rho_s.astype(np.float32))
        _exr_grey(os.path.join(tmp, "shininess.exr"), shininess)
    if capture.specular == "clusters":
        _png_labels(os.path.join(tmp, "clusters.png"), np.where(capture.mask, capture.clusters, -1))
        material["standard_errors"] = (capture.specular_info or {}).get("standard_errors")
        material["maps"] = "rho_s.exr and shininess.exr: each pixel's cluster's lobe; clusters.png: label + 1 (0: none)"
    _json(os.path.join(tmp, "material.json"), material)
    _json(os.path.join(tmp, "scene.json"), scene_dict(capture))
    _json(os.path.join(tmp, "report.json"), report(capture))
    if plot_name is not None:
        from ._plot import plot_capture

        plot_capture(capture, os.path.join(tmp, plot_name))


def save_capture(capture, folder, plot=None) -> list[str]:
    """Write the capture's files into `folder` (made when missing), all or nothing;
    `plot`: also a picture at that path (.png, .pdf or .svg). Returns the paths."""
    folder = os.path.abspath(os.fspath(folder))
    parent = os.path.dirname(folder)
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise OSError(f"{folder}: exists and is not a folder")
    plot_name = None
    if plot is not None:
        plot = os.path.abspath(os.fspath(plot))
        plot_name = ".plot" + os.path.splitext(plot)[1].lower()
    tmp = None
    try:
        with _signals.critical():
            tmp = tempfile.mkdtemp(prefix="." + os.path.basename(folder) + ".", suffix=".tmp", dir=parent)
        _write_all(capture, tmp, plot_name)
        files = files_of(capture)
        written = [os.path.join(folder, f) for f in files]
        with _signals.critical():
            if plot_name is not None:
                shutil.move(os.path.join(tmp, plot_name), plot)
            if not os.path.exists(folder):
                umask = os.umask(0)
                os.umask(umask)
                os.chmod(tmp, 0o777 & ~umask)
                os.rename(tmp, folder)
                tmp = None
            else:
                for f in files:
                    os.replace(os.path.join(tmp, f), os.path.join(folder, f))
                # another mode's lobe maps from an earlier run would contradict material.json
                for f in sorted({m for names in MAP_FILES.values() for m in names} - set(files)):
                    with contextlib.suppress(FileNotFoundError):
                        os.remove(os.path.join(folder, f))
        return written + ([plot] if plot else [])
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                shutil.rmtree(tmp)
