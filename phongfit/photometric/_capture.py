"""`photometric_stereo` and its result, `Capture`: per-pixel normals and diffuse
colour, the shared specular lobe, and what was left out and why."""

import os
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ._data import CaptureData, CaptureError, capture_from_arrays, read_capture
from ._solve import BACKGROUND, SolveConfig, _lights, _model_all, material, numerics, solve
from ._specular import pixel_model

__all__ = ["Capture", "photometric_stereo", "SPECULAR", "EXPONENT"]

SPECULAR = ("shared", "clusters", "pixel", "none")
EXPONENT = ("fit", "phong")


@dataclass(frozen=True, eq=False)
class Capture:
    """A photometric-stereo capture: what `photometric_stereo` recovered.

    **Attributes:**

    - `normals`: `(H, W, 3)` unit normals in camera coordinates (x right, y up, z
      towards the viewer), row 0 the top; zero where no normal was fitted.
    - `rho_d`: `(H, W, 3)` linear diffuse colour (photo / 65535 per unit light
      intensity, so that a Lambertian pixel reads `rho_d * E * max(n.d, 0)`).
    - `rho_s` and `shininess`: the specular lobe: `(3,)` and a float shared by the
      object (`specular="shared"`), `(C, 3)` and `(C,)` one per cluster
      (`"clusters"`, with `clusters` the label map), `(H, W, 3)` and `(H, W)` per
      pixel (`"pixel"`; 1 and 0 off the fitted pixels); zeros and 1 for `"none"`.
    - `clusters`: `(H, W)` int the cluster of each fitted pixel (-1 elsewhere),
      with `specular="clusters"`; else None.
    - `specular_determined`: `(H, W)` bool, with "pixel": the pixels whose own
      observations place a lobe (a highlight); the others take their neighbours'.
    - `specular_info`: how the lobes were chosen (clusters: K, the criterion and
      its values, per-cluster standard errors; pixel: the prior and the pixels
      without a highlight), or None for "shared" and "none".
    - `mask`: `(H, W)` the pixels with a fitted normal; `object_mask` the mask given.
    - `status`: `(H, W)` int8: 0 fitted, 1 saturated (fewer than three unsaturated
      observations), 2 dark (fewer than three above the dark level), 3 undetermined
      (the kept lights do not span three dimensions); -1 off the object.
    - `residual`: `(H, W)` RMS of model - photo over the observations each pixel
      used (photo units); NaN where nothing was fitted.
    - `used`, `outliers`: `(H, W)` how many observations each pixel's normal used,
      and how many the outlier rule left out.
    - `start_normals`: the robust least-squares start.
    - `prior`: what the normal field's prior did (`smooth`, and the highlight
      anchors: how many, whether the correction was applied), or None without one.
    - `diffuse_exponent`: the normal stage's diffuse fall-off p (1 = Lambert).
    - `skirt`: the normal stage's broad second lobe, `{"rho_s": [r, g, b],
      "shininess": s2}`, when `photometric_stereo(skirt=...)` asked for one, else
      None (it shapes the normals only; the material is one Phong lobe).
    - `directions`, `intensities`: `(K, 3)` the fitted lights (towards each light;
      RGB); `names` the photographs.
    - `image_rmse`, `image_relative_rmse`: `(K,)` per photograph, over the mask's
      fitted, unsaturated pixels (docs/conventions.md section 8).
    - `fit_seconds` (the solve alone), `compile_seconds`.
    - `ground_truth`: `(H, W, 3)` normals when the folder had `Normal_gt.mat`
      (never used by the fit), else None.
    """

    normals: np.ndarray
    rho_d: np.ndarray
    rho_s: np.ndarray
    shininess: float | np.ndarray
    mask: np.ndarray
    object_mask: np.ndarray
    status: np.ndarray
    residual: np.ndarray
    used: np.ndarray
    outliers: np.ndarray
    start_normals: np.ndarray
    diffuse_exponent: float
    directions: np.ndarray
    intensities: np.ndarray
    names: tuple
    image_rmse: np.ndarray
    image_relative_rmse: np.ndarray
    fit_seconds: float
    compile_seconds: float
    specular: str = "shared"
    clusters: np.ndarray | None = None
    specular_info: dict | None = None
    specular_determined: np.ndarray | None = None
    skirt: dict | None = None
    prior: dict | None = None
    ground_truth: np.ndarray | None = None
    folder: str | None = None
    options: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(x) for x in self.mask.shape)

    @property
    def material(self) -> dict:
        """The specular parameters (material.json's): the shared lobe, the clusters'
        lobes (`{"clusters": [{"rho_s", "shininess"}, ...]}`) or, per pixel, the
        maps' file names."""
        if self.specular == "clusters":
            return {"clusters": [{"rho_s": [float(x) for x in r], "shininess": float(s)}
                                 for r, s in zip(self.rho_s, self.shininess)], "labels": {"path": "clusters.png"}}
        if self.specular == "pixel":
            return {"rho_s": {"path": "rho_s.exr"}, "shininess": {"path": "shininess.exr"}}
        return {"rho_s": [float(x) for x in self.rho_s], "shininess": float(self.shininess)}

    def specular_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """The lobe as maps whatever the mode: `rho_s` `(H, W, 3)` and `shininess`
        `(H, W)`, the fitted pixels' values (0 and 1 elsewhere)."""
        h, w = self.shape
        if self.specular == "pixel":
            return np.asarray(self.rho_s, np.float64), np.asarray(self.shininess, np.float64)
        if self.specular == "clusters":
            lab = np.where(self.mask, self.clusters, 0)
            rho = np.asarray(self.rho_s, np.float64)[lab]
            s = np.asarray(self.shininess, np.float64)[lab]
        else:
            rho = np.broadcast_to(np.asarray(self.rho_s, np.float64), (h, w, 3))
            s = np.full((h, w), float(self.shininess))
        return np.where(self.mask[..., None], rho, 0.0), np.where(self.mask, s, 1.0)

    def predict(self, direction, intensity) -> np.ndarray:
        """The photograph under a new directional light: `direction` `(3,)` towards
        the light (camera coordinates, as light_directions.txt), `intensity` RGB
        `(3,)`; `(H, W, 3)` linear photo units, 0 where no normal was fitted (and
        nothing is clipped at the sensor's top). `(K, 3)` of each gives `(K, H, W, 3)`."""
        d = np.asarray(direction, np.float64)
        e = np.asarray(intensity, np.float64)
        one = d.ndim == 1
        d, e = np.atleast_2d(d), np.atleast_2d(e)
        if d.shape[1:] != (3,) or e.shape != d.shape:
            raise CaptureError(f"predict: expected a direction and an intensity of 3 numbers each (or (K, 3) both), got {d.shape} and {e.shape}")
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        dt = self.normals.dtype
        pix = np.flatnonzero(self.mask.ravel())
        n = jnp.asarray(self.normals.reshape(-1, 3)[pix].T, dt)
        rho_d = jnp.asarray(self.rho_d.reshape(-1, 3)[pix].T, dt)
        lights, E = _lights(jnp.asarray(d, dt)), jnp.asarray(e.T[:, :, None], dt)
        with numerics():
            if self.specular in ("clusters", "pixel"):
                rho_s, s = self.specular_maps()
                m = pixel_model(n, lights, E, rho_d, jnp.asarray(rho_s.reshape(-1, 3)[pix].T, dt),
                                jnp.asarray(s.reshape(-1)[pix], dt))
            else:
                s = None if self.specular == "none" else jnp.asarray(self.shininess, dt)
                m = _model_all(n, lights, E, rho_d, jnp.asarray(self.rho_s, dt), s, None)
        h, w = self.shape
        out = np.zeros((len(d), h * w, 3), dt)
        out[:, pix] = np.asarray(m).transpose(1, 2, 0)
        out = out.reshape(len(d), h, w, 3)
        return out[0] if one else out

    def angular_error(self) -> np.ndarray | None:
        """`(H, W)` degrees between the fitted and the ground-truth normals (NaN where
        none was fitted), or None without ground truth."""
        if self.ground_truth is None:
            return None
        gt = self.ground_truth / np.maximum(np.linalg.norm(self.ground_truth, axis=-1, keepdims=True), 1e-300)
        c = np.clip(np.sum(self.normals.astype(np.float64) * gt, -1), -1, 1)
        return np.where(self.mask, np.degrees(np.arccos(c)), np.nan)

    def scenes(self, directions=None, intensities=None) -> list:
        """phongfit scenes that render the capture: the normal map (the fitted
        pixels as its mask), an orthographic camera of the photographs' size, one
        directional light per photograph (default: the fitted ones), components
        diffuse and specular, and the material with `rho_d` the per-pixel map."""
        from ._scenes import capture_scenes

        return capture_scenes(self, directions, intensities)

    def report(self) -> dict:
        """report.json's content."""
        from ._write import report

        return report(self)

    def save(self, folder, plot=None) -> list[str]:
        """Write the capture into `folder` (made when missing), all or nothing:
        normals.exr, normal.png, albedo.exr, albedo.png, material.json, scene.json,
        report.json (and `plot`, a picture, when given). Returns the paths written."""
        from ._write import save_capture

        return save_capture(self, folder, plot=plot)


def _as_data(folder_or_data, images, directions, intensities, mask, ground_truth) -> CaptureData:
    if isinstance(folder_or_data, CaptureData):
        data = folder_or_data
    elif isinstance(folder_or_data, (str, os.PathLike)):
        return read_capture(folder_or_data, images)
    elif isinstance(folder_or_data, dict):
        kw = dict(folder_or_data)
        unknown = set(kw) - {"images", "directions", "intensities", "mask", "ground_truth", "names"}
        if unknown:
            raise CaptureError(f"photometric_stereo: unknown keys {sorted(unknown)} (expected images, directions, intensities, mask, ground_truth, names)")
        for key in ("images", "directions", "intensities"):
            if key not in kw:
                raise CaptureError(f"photometric_stereo: the arrays need {key!r}")
        data = capture_from_arrays(**kw)
    elif hasattr(folder_or_data, "light_directions") and hasattr(folder_or_data, "targets"):
        # phongfit.datasets.PhotometricStereoData
        t = np.asarray(folder_or_data.targets)
        data = capture_from_arrays(t[..., :3], folder_or_data.light_directions, folder_or_data.light_intensities,
                                   folder_or_data.mask, names=folder_or_data.names, ground_truth=folder_or_data.normals)
        data = CaptureData(data.images, data.saturated | (t[..., 3] == 0) & folder_or_data.mask[None], data.directions,
                           data.intensities, data.mask, data.names, folder_or_data.folder, data.ground_truth)
    else:
        if directions is None or intensities is None:
            raise CaptureError("photometric_stereo: give a folder, or images with directions= and intensities=")
        data = capture_from_arrays(folder_or_data, directions, intensities, mask, ground_truth=ground_truth)
    if images is not None and not isinstance(folder_or_data, (str, os.PathLike)):
        idx = [int(i) for i in images]
        if not idx or any(not 0 <= i < len(data.names) for i in idx) or len(set(idx)) != len(idx):
            raise CaptureError(f"images: expected distinct indices in 0..{len(data.names) - 1}, got {list(images)}")
        from ._data import check_lights

        check_lights(data.directions[idx], data.intensities[idx], "directions", "intensities")
        data = CaptureData(data.images[idx], data.saturated[idx], data.directions[idx], data.intensities[idx],
                           data.mask, tuple(data.names[i] for i in idx), data.folder, data.ground_truth)
    return data


def photometric_stereo(
    folder_or_data,
    images=None,
    *,
    specular: str = "shared",
    clusters=None,
    exponent: str = "fit",
    iterations: int = 2,
    final: int = 0,
    skirt: float = 0.0,
    smooth: float = 8.0,
    anchors: bool = True,
    outlier: float = 6.0,
    trim: tuple = (0.25, 0.25),
    dark: float = 1e-3,
    directions=None,
    intensities=None,
    mask=None,
    ground_truth=None,
    dtype=np.float32,
    tile=None,
    executor: str = "inline",
    workers=2,
    scheduler=None,
    staging=None,
) -> Capture:
    r"""Photometric stereo: per-pixel normals and diffuse colour, and the specular
    lobe shared by the object, from photographs under known directional lights.

    **Arguments:**

    - `folder_or_data`: a folder in the DiLiGenT layout (`filenames.txt`,
      `light_directions.txt`, `light_intensities.txt`, `mask.png`, 16-bit linear
      photographs; `Normal_gt.mat` optional, only ever compared with); or
      `(K, H, W, 3)` images (linear photo values, 1 = saturated; uint16 codes are
      divided by 65535) with `directions=` (towards each light) and
      `intensities=` (RGB) `(K, 3)` and optionally `mask=` `(H, W)`; or a dict of
      those; or a `phongfit.datasets.PhotometricStereoData`.
    - `images`: which photographs (None: all; 0-based indices, or file names for
      a folder).
    - `specular`: "shared" (one lobe, rho_s RGB and s, for the object; the
      default: the best held-out prediction on the ball, docs/photos.md),
      "clusters" (K lobes, each pixel in one cluster), "pixel" (a lobe per pixel
      under a smoothness prior) or "none" (Lambertian). The normals come from the
      shared lobe's normal stage in every mode but "none"; "clusters" and "pixel"
      change the material (phongfit/photometric/_specular.py).
    - `clusters`: with "clusters", the number of clusters K >= 1, or None (the
      default): K in 1 .. 4 chosen by the held-out RSS on a split of the lights.
    - `exponent`: "fit" (the normal stage fits a diffuse fall-off
      $\max(n\cdot d, 0)^p$ shared by the object: real diffuse surfaces darken
      faster than Lambert's cosine towards grazing light, and a cosine biases the
      normals outwards) or "phong" ($p = 1$). The material is Phong either way.
    - `iterations`: rounds of refinement after the start (0: the start alone).
    - `final`: robust rounds after them (default 0: none): the normals again on every
      unsaturated lit observation, highlights included, Cauchy-weighted
      (IRLS) instead of the hard outlier rule, the exponent p kept.
    - `skirt`: 0 (default: off), or the starting shininess of a second, broad
      specular lobe that the normal stage fits beside the sharp one (its own
      `rho_s` RGB and shininess, shared by the object, fitted jointly with the
      normals): a glossy surface's wide skirt around the highlight, which a
      single sharp lobe leaves to the diffuse term, where it tilts the normals
      towards the mirror direction. The capture's material stays one Phong lobe.
      On the ball it lowers the held-out error (0.105 -> 0.096) at a cost in
      angle (1.27 -> 1.40 degrees): docs/photos.md.
    - `smooth`: the normal field's smoothing width $\sigma_0$ in pixels (0: off):
      after the per-pixel solve, every normal is replaced by its Gaussian-weighted
      local linear fit over the object's pixels, of width $\sigma_0 n_z$ (a fixed
      width on the surface). It trades fine relief (below a few $\sigma_0$) for
      normals consistent enough to place a sharp highlight under a light not
      seen; `anchors`: correct the normals' bias from the highlights (the
      saturated pixels of a photograph sit where the normal is the half vector of
      its light and the view), an affine correction in the normal fitted to them.
      The material is fitted again on the normals they give.
      phongfit/photometric/_smooth.py; measured in docs/photos.md.
    - `outlier`: observations whose residual exceeds this many robust standard
      deviations are left out of the next round's normals (0: none).
    - `trim`: fractions of each pixel's darkest and brightest usable observations
      the start leaves out; `dark`: observations at or below this (photo units, on
      every channel) count as black.
    - `directions`, `intensities`, `mask`, `ground_truth`: with arrays.
    - `dtype`: the solve's float type (float32, the default, or float64).
    - `tile`: None (default: the capture is read into memory and fitted whole), or
      the number of pixels per tile: the tiled fit for captures too big for memory
      (phongfit/photometric/_tiles.py, docs/photos.md): the photographs decoded
      once into an uncompressed staging file, the shared parameters fitted on a
      grid sample of pixels, then every tile's normals and `rho_d` with them
      fixed. Needs a folder, and `smooth=0`, `anchors=False`, `final=0`,
      `skirt=0` (the prior and those stages are not tiled).
    - `executor`: where the tiles run: "inline" (this process) or "dask" (a local
      cluster of `workers` single-threaded worker programs, which work from a
      script without a main guard; or the scheduler at the address `scheduler`,
      or a `distributed.Client` passed as `scheduler`; the workers read
      their tiles from the staging file, so a remote cluster needs `staging=` on
      a shared file system). `staging`: the folder of the staging file (default:
      the system's temporary folder); it is removed after the fit.

    **Returns:** a `Capture`.

    Raises `CaptureError` (a `phongfit.DatasetError`, so a `ValueError`) with one
    line for a capture it cannot use: fewer than three lights, a light below the
    horizon, counts that disagree, photographs of different sizes, a black or
    saturated photograph, a mask that covers nothing, NaN in the lights.
    """
    if specular not in SPECULAR:
        raise CaptureError(f"specular: unknown value {specular!r} (expected one of: {', '.join(SPECULAR)})")
    if clusters is not None:
        if specular != "clusters":
            raise CaptureError(f"clusters: needs specular='clusters' (got specular={specular!r})")
        if isinstance(clusters, bool) or not isinstance(clusters, (int, np.integer)) or clusters < 1:
            raise CaptureError(f"clusters: expected a number of clusters >= 1 (or None: chosen), got {clusters!r}")
    if exponent not in EXPONENT:
        raise CaptureError(f"exponent: unknown value {exponent!r} (expected one of: {', '.join(EXPONENT)})")
    if not isinstance(iterations, int) or iterations < 0:
        raise CaptureError(f"iterations: expected an integer >= 0, got {iterations!r}")
    if not isinstance(final, int) or final < 0:
        raise CaptureError(f"final: expected an integer >= 0, got {final!r}")
    if isinstance(skirt, bool) or not isinstance(skirt, (int, float)) or not (np.isfinite(skirt) and skirt >= 0):
        raise CaptureError(f"skirt: expected a shininess > 0 (or 0: off), got {skirt!r}")
    if skirt > 0 and specular != "shared":
        raise CaptureError("skirt: needs specular='shared' (a broad lobe beside the sharp one)")
    if isinstance(smooth, bool) or not isinstance(smooth, (int, float)) or not (np.isfinite(smooth) and smooth >= 0):
        raise CaptureError(f"smooth: expected a width >= 0 in pixels (0: off), got {smooth!r}")
    if not isinstance(anchors, bool):
        raise CaptureError(f"anchors: expected True or False, got {anchors!r}")
    if not (np.isfinite(outlier) and outlier >= 0):
        raise CaptureError(f"outlier: expected a number >= 0, got {outlier!r}")
    if len(trim) != 2 or not all(0 <= t < 0.5 for t in trim):
        raise CaptureError(f"trim: expected two fractions in [0, 0.5), got {trim!r}")
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise CaptureError(f"dtype: expected float32 or float64, got {dtype}")
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        raise CaptureError("dtype: float64 needs jax_enable_x64 (jax.config.update('jax_enable_x64', True))")
    cfg = SolveConfig(iterations=iterations, final=final, specular=specular != "none",
                      fit_exponent=exponent == "fit", outlier=float(outlier), skirt=float(skirt),
                      trim=tuple(float(t) for t in trim), dark=float(dark))
    from ._tiles import TILE_EXECUTORS

    if executor not in TILE_EXECUTORS:
        raise CaptureError(f"executor: unknown value {executor!r} (expected one of: {', '.join(TILE_EXECUTORS)})")
    if tile is not None:
        if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 1:
            raise CaptureError(f"tile: expected a number of pixels >= 1, got {tile!r}")
        if not isinstance(folder_or_data, (str, os.PathLike)):
            raise CaptureError("tile: the tiled fit reads a folder (photographs on disk); arrays in memory are fitted whole")
        if specular in ("clusters", "pixel"):
            raise CaptureError(f"tile: specular={specular!r} is not tiled (its lobes need every pixel): "
                               "use specular='shared' or 'none' with tile=")
        if smooth > 0 or anchors or final or skirt > 0:
            raise CaptureError("tile: the normal field's prior, the final round and the skirt are not tiled: "
                               "pass smooth=0, anchors=False, final=0, skirt=0 (--smooth 0 --no-anchors)")
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise CaptureError(f"workers: expected an integer >= 1, got {workers!r}")
        staging = None if staging is None else os.fspath(staging)
        if staging is not None and not os.path.isdir(staging):
            raise CaptureError(f"staging: {staging}: not a folder")
        from ._tiles import fit_tiled

        return fit_tiled(folder_or_data, images, cfg, dtype, specular, tile=int(tile), executor=executor,
                         workers=int(workers), scheduler=scheduler, staging=staging, capture=Capture)
    if executor != "inline":
        raise CaptureError(f"executor: {executor!r} runs tiles: it needs tile=PIXELS")
    data = _as_data(folder_or_data, images, directions, intensities, mask, ground_truth)
    return fit_capture(data, SolveConfig(iterations=iterations, final=final, specular=specular != "none",
                                         fit_exponent=exponent == "fit", outlier=float(outlier), skirt=float(skirt),
                                         trim=tuple(float(t) for t in trim), dark=float(dark)), dtype, specular,
                       smooth=float(smooth), anchors=anchors, clusters=clusters)


#: The smoothing is kept when the median pixel's RSS rises by at most this many
#: robust variances of an observation's residual (docs/photos.md: -24 and 6.7 on the
#: ball with 48 and 24 photographs at 8 pixels, 1,100 on a fine relief at 1 pixel).
SMOOTH_TOLERANCE = 20.0


def _apply_prior(out, data, pix, sat, smooth, anchors, mat_fn, margs):
    """The normal field's prior on the solve's normals, then the material again."""
    from ._smooth import anchor_correction, highlight_anchors, smooth_normals

    fitted = out["status"] == 0
    n = out["normals"].T.astype(np.float64)  # (P, 3)
    info = {"smooth": float(smooth)}
    _, Yj, usable, d, E, idx, _ = margs

    def refit(n):
        mat = mat_fn(jnp.asarray(np.where(fitted[:, None], n, 0.0).T, Yj.dtype), Yj, usable, d, E, idx, jnp.asarray(fitted))
        return {k: np.asarray(v) for k, v in jax.block_until_ready(mat).items()}

    model = out["model"]
    if smooth > 0:
        # The widest of smooth, smooth / 2, ... (down to 1 pixel) whose normals explain
        # the photographs about as well as the per-pixel ones (the median pixel's RSS,
        # the material refitted, rises by at most SMOOTH_TOLERANCE robust variances).
        h, w = data.shape
        full = np.zeros((h * w, 3))
        keep = np.zeros(h * w, bool)
        full[pix[fitted]] = n[fitted]
        keep[pix[fitted]] = True
        Y = np.asarray(Yj)
        r0 = np.where(out["used"][None], out["model"] - Y, 0)
        var = (1.4826 * np.median(np.abs(r0[:, out["used"]]))) ** 2 if out["used"].any() else 0.0
        rss0 = np.sum(r0 * r0, (0, 1))
        width, tried = float(smooth), []
        while width >= 1 and var > 0:
            sm = smooth_normals(full.reshape(h, w, 3), keep.reshape(h, w), width).reshape(-1, 3)[pix]
            m = np.where(fitted[:, None], sm, n)
            mat = refit(m)
            r1 = np.where(mat["used"][None], mat["model"] - Y, 0)
            rise = float(np.median((np.sum(r1 * r1, (0, 1)) - rss0)[fitted]) / var)
            tried.append({"width": width, "median_rss_rise": rise})
            if rise <= SMOOTH_TOLERANCE:
                n, model = m, mat["model"]
                break
            width /= 2
        else:
            width = 0.0
        info.update(smooth_used=width, smooth_tried=tried)
    if anchors:
        got = highlight_anchors(n[fitted], sat[:, fitted], np.max(model, 0)[:, fitted], data.directions)
        m, info["anchors"] = anchor_correction(n[fitted], got)
        n[fitted] = m
    mat = refit(n)
    n_out = np.where(fitted[:, None], n, np.asarray([0.0, 0, 1])).T.astype(out["normals"].dtype)
    return {**out, **mat, "normals": n_out}, info


def _varying_lobes(out, margs, specular, clusters, pix, shape, labels=None):
    """The clusters' or the pixels' lobes on the normals `out` holds (_specular)."""
    from ._specular import cluster_material, pixel_material

    _, Yj, _, d, E, _, _ = margs
    fitted = out["status"] == 0
    n = jnp.asarray(out["normals"], Yj.dtype)
    used = out["used"]
    if specular == "clusters":
        got, info = cluster_material(n, Yj, used, d, E, out["rho_d"], fitted, clusters, labels)
    else:
        Y = np.asarray(Yj)
        r = out["model"] - Y
        var = float((1.4826 * np.median(np.abs(r[:, used]))) ** 2) if used.any() else 1.0
        got, info = pixel_material(n, Yj, used, d, E, out["rho_s"], float(out["shininess"]), fitted, max(var, 1e-30),
                                   pix, shape)
    got["rho_d"] = np.where(fitted[None], got["rho_d"], 0)
    return {**out, **got}, info


#: Rounds of (the varying lobes, the normals under them) before the prior.
OWN_ROUNDS = 2


def _own_lobes(out, margs, specular, clusters, pix, shape):
    """Before the prior: the varying lobes on the normal stage's normals, then those
    normals again under each pixel's own lobe (`_specular.refine_normals`; not for
    one cluster, which is the shared fit), then the shared material on them (what
    the prior measures its smoothing against). Returns (out, record, labels)."""
    from ._specular import joint_clusters, refine_normals

    _, Yj, usable, d, E, idx, _ = margs
    fitted = out["status"] == 0
    labels, info = None, None
    for _ in range(OWN_ROUNDS):
        got, round_info = _varying_lobes(out, margs, specular, clusters, pix, shape, labels)
        info = round_info if info is None else info
        labels = got.get("labels")
        if specular == "clusters" and got["rho_s"].shape[0] == 1:
            return out, info, labels
        if specular == "clusters":
            n, _, _ = joint_clusters(out["normals"], Yj, out["used"], d, E, got["rho_s"], got["shininess"],
                                     float(out["exponent"]), labels, fitted)
            out = {**out, "normals": n}
            continue
        rho_s, s = got["rho_s"], got["shininess"]
        n = refine_normals(out["normals"], Yj, out["used"], d, E, rho_s, s, float(out["exponent"]), fitted)
        out = {**out, "normals": n}
    return out, info, labels


def fit_capture(data: CaptureData, cfg: SolveConfig, dtype=np.float32, specular="shared", smooth=0.0,
                anchors=False, clusters=None) -> Capture:
    """Fit a checked `CaptureData` with the solver's configuration, then the normal
    field's prior (`smooth`, `anchors`: phongfit/photometric/_smooth.py) and the
    material again on the normals it gives."""
    h, w = data.shape
    pix = np.flatnonzero(data.mask.ravel())
    K = len(data.names)
    Y = data.images.reshape(K, h * w, 3)[:, pix].transpose(2, 0, 1)  # (3, K, P)
    sat = data.saturated.reshape(K, h * w)[:, pix]
    usable = ~sat
    t0 = time.perf_counter()
    # Two programs: the normals (stages 1-3), and the material on given normals (4),
    # which the prior (5) runs again on the normals it gives.
    fn, args = solve(Y, usable, data.directions, data.intensities, cfg._replace(material=False), dtype)
    mat_fn, margs = material(np.zeros((3, len(pix))), args, cfg)  # compiled before the clock starts
    prior = (smooth > 0 or anchors) and cfg.iterations > 0
    if specular in ("clusters", "pixel"):
        from ._specular import warm

        warm(margs[1], margs[3], specular, clusters)
    compile_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    out = {k: np.asarray(v) for k, v in out.items()}
    fitted0 = out["status"] == 0
    _, Yj, usable_j, d_j, E_j, idx_j, _ = margs
    mat = mat_fn(jnp.asarray(out["normals"]), Yj, usable_j, d_j, E_j, idx_j, jnp.asarray(fitted0))
    out.update({k: np.asarray(v) for k, v in jax.block_until_ready(mat).items()})
    spec_info, labels = None, None
    if specular in ("clusters", "pixel"):
        out, spec_info, labels = _own_lobes(out, margs, specular, clusters, pix, data.shape)
        mat = mat_fn(jnp.asarray(out["normals"]), Yj, usable_j, d_j, E_j, idx_j, jnp.asarray(fitted0))
        out.update({k: np.asarray(v) for k, v in jax.block_until_ready(mat).items()})
    prior_info = None
    if prior:
        out, prior_info = _apply_prior(out, data, pix, sat, smooth, anchors, mat_fn, margs)
    if specular in ("clusters", "pixel"):
        out, info = _varying_lobes(out, margs, specular, clusters, pix, data.shape, labels)
        spec_info = {**spec_info, **info}
    fit_seconds = time.perf_counter() - t0

    status_p = out["status"].astype(np.int8)
    fitted_p = status_p == 0
    model = out["model"]  # (3, K, P)
    used = out["used"]  # (K, P)
    diff = np.where(used[None], model - Y, 0)
    n_used = used.sum(0)
    res_p = np.where(fitted_p & (n_used > 0), np.sqrt(np.sum(diff**2, (0, 1)) / np.maximum(3 * n_used, 1)), np.nan)
    # Per photograph, over the fitted unsaturated pixels (section 8's score).
    scored = usable & fitted_p[None]
    d_all = np.where(scored[None], model - Y, 0)
    t_all = np.where(scored[None], Y, 0)
    sq = np.sum(d_all**2, (0, 2))
    cnt = np.maximum(3 * scored.sum(1), 1)
    image_rmse = np.sqrt(sq / cnt)
    image_rel = np.sqrt(sq / np.maximum(np.sum(t_all**2, (0, 2)), 1e-300))

    def to_map(v, fill=0.0):
        v = np.asarray(v)
        full = np.full((h * w,) + v.shape[1:], fill, v.dtype)
        full[pix] = v
        return full.reshape((h, w) + v.shape[1:])

    fitted = to_map(fitted_p, False)
    normals = to_map(np.where(fitted_p[:, None], out["normals"].T, 0).astype(dtype))
    status = to_map(status_p, np.int8(BACKGROUND)).astype(np.int8)
    return Capture(
        normals=normals,
        rho_d=to_map(np.where(fitted_p[:, None], out["rho_d"].T, 0).astype(dtype)),
        rho_s=(to_map(out["rho_s"].T.astype(np.float64)) if specular == "pixel" else
               out["rho_s"].astype(np.float64) if cfg.specular else np.zeros(3)),
        shininess=(to_map(out["shininess"].astype(np.float64), 1.0) if specular == "pixel" else
                   out["shininess"].astype(np.float64) if specular == "clusters" else
                   float(out["shininess"]) if cfg.specular else 1.0),
        clusters=(to_map(np.where(fitted_p, out["labels"], -1).astype(np.int32), -1)
                  if specular == "clusters" else None),
        specular_info=spec_info,
        specular_determined=to_map(out["determined"], False) if specular == "pixel" else None,
        mask=fitted,
        object_mask=data.mask.copy(),
        status=status,
        residual=to_map(res_p.astype(np.float64), np.nan),
        used=to_map(n_used.astype(np.int32), 0),
        outliers=to_map(out["outliers"].sum(0).astype(np.int32), 0),
        start_normals=to_map(np.where(fitted_p[:, None], out["start"].T, 0).astype(dtype)),
        diffuse_exponent=float(out["exponent"]),
        directions=np.array(data.directions),
        intensities=np.array(data.intensities),
        names=tuple(data.names),
        image_rmse=image_rmse,
        image_relative_rmse=image_rel,
        fit_seconds=fit_seconds,
        compile_seconds=compile_seconds,
        specular=specular,
        skirt=({"rho_s": [float(x) for x in out["skirt"][:3]], "shininess": float(out["skirt"][3])}
               if cfg.skirt > 0 and cfg.specular and cfg.iterations else None),
        ground_truth=None if data.ground_truth is None else np.array(data.ground_truth),
        folder=data.folder,
        prior=prior_info,
        options={"iterations": cfg.iterations, "final": cfg.final, "skirt": cfg.skirt, "smooth": float(smooth),
                 "anchors": bool(anchors), "exponent": "fit" if cfg.fit_exponent else "phong",
                 "outlier": cfg.outlier, "trim": list(cfg.trim), "dark": cfg.dark, "dtype": np.dtype(dtype).name},
    )
