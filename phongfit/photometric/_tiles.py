r"""The tiled fit: a capture too big for memory, fitted in tiles of pixels
(`photometric_stereo(folder, tile=PIXELS)`, `--tile PIXELS`).

0. **Staging.** Each photograph is decoded once (a PNG is a zlib stream of rows:
   a tile of it cannot be read without decoding the rows above it, so the whole
   image is decoded, one at a time) and its 16-bit codes appended to one
   uncompressed `.npy` file, `(K, H, W, 3)` uint16, in a staging folder. From then
   on any rows of any photograph are one `read` away. Peak memory: one decoded
   photograph. On Dask the workers decode the photographs (one task each,
   writing their own slice of the file).
1. **The shared parameters** (pass 1): the mask's pixels on a regular grid of
   stride `t` = ceil(sqrt(mask pixels / `sample`)), read row by row from every
   photograph, are fitted by the untiled solver (stages 1-4): the normal stage's
   lobe and diffuse exponent, its outlier scales per round, and the material's
   lobe.
2. **Per pixel** (pass 2): the mask's pixels in row-major order, `tile` at a
   time (the last tile padded), each tile read from every photograph (the rows
   it spans, one photograph at a time), solved with every shared parameter fixed
   (`_solve.solve_fixed`: given them the pixels are independent), the maps
   written into the output arrays. Inline, or on Dask (`executor="dask"`):
   each task gets the staging file's path and its pixels' indices, never pixel
   values, and returns its tile's maps.

The normal field's prior (`smooth`, `anchors`) is not run in tiled mode (it needs
the neighbours and, to accept the smoothing, the whole capture's residuals
again): `photometric_stereo` refuses the combination.
"""

import os
import shutil
import tempfile
import time

import numpy as np

from .._workers import DaskWorkers
from ..datasets._diligent import SATURATED, read_photograph
from ._data import CaptureError, check_photograph, read_header

__all__ = ["fit_tiled", "stage_image", "solve_tile", "read_pixels", "TILE_EXECUTORS", "SAMPLE"]

TILE_EXECUTORS = ("inline", "dask")
#: About this many pixels fit the shared parameters (pass 1).
SAMPLE = 16384


def _header(staged: str) -> tuple[tuple, int]:
    with open(staged, "rb") as f:
        np.lib.format.read_magic(f)
        shape, _, _ = np.lib.format.read_array_header_1_0(f)
        return shape, f.tell()


def stage_image(path: str, staged: str, k: int, mask: np.ndarray) -> int:
    """Decode photograph `k` (`path`) and write its codes into the staging file
    (pre-sized by `_make_staging`); checks it as `read_capture` does. Returns k."""
    (K, h, w, _), offset = _header(staged)
    codes = read_photograph(path, h, w, CaptureError)
    check_photograph(codes, mask, path)
    with open(staged, "r+b") as f:
        f.seek(offset + k * h * w * 3 * 2)
        f.write(np.ascontiguousarray(codes, "<u2").tobytes())
    return k


def _make_staging(staged: str, shape: tuple) -> None:
    with open(staged, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<u2", "fortran_order": False, "shape": tuple(shape)})
        offset = f.tell()
        f.truncate(offset + int(np.prod(shape)) * 2)


def read_pixels(staged: str, pix: np.ndarray) -> np.ndarray:
    """`(K, P, 3)` uint16 codes of the flat pixel indices `pix` (sorted) of every
    photograph: the rows they span, one photograph at a time (plain reads, no
    memory map: the pages read are not kept resident)."""
    (K, h, w, _), offset = _header(staged)
    r0, r1 = int(pix[0]) // w, int(pix[-1]) // w + 1
    local = np.asarray(pix) - r0 * w
    out = np.empty((K, len(pix), 3), np.uint16)
    with open(staged, "rb") as f:
        for k in range(K):
            f.seek(offset + (k * h + r0) * w * 3 * 2)
            rows = np.fromfile(f, "<u2", (r1 - r0) * w * 3).reshape(-1, 3)
            out[k] = rows[local]
    return out


def _observations(codes: np.ndarray, size: int):
    """(3, K, size) float photo values and (K, size) usable flags, padded (unusable)."""
    K, P, _ = codes.shape
    Y = np.zeros((3, K, size), np.float32)
    Y[:, :, :P] = codes.transpose(2, 0, 1) / np.float32(SATURATED)
    usable = np.zeros((K, size), bool)
    usable[:, :P] = ~np.any(codes == SATURATED, axis=-1)
    return Y, usable


def solve_tile(staged: str, pix: np.ndarray, size: int, d, E, shared: dict, cfg, dtype_name: str) -> dict:
    """Pass 2 on one tile (a task: runs where it is sent, reads its own pixels)."""
    import jax

    from ._solve import solve_fixed

    dtype = np.dtype(dtype_name)
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    Y, usable = _observations(read_pixels(staged, pix), size)
    out = solve_fixed(Y, usable, d, E, shared, cfg, dtype)
    P = len(pix)
    return {k: (v[..., :P] if v.ndim and v.shape[-1] == size else v) for k, v in out.items()}


def _sample_pixels(mask: np.ndarray, sample: int) -> np.ndarray:
    """Flat indices of the mask's pixels on a grid of stride t = ceil(sqrt(mask / sample)): at most about `sample`."""
    t = max(1, int(np.ceil(np.sqrt(mask.sum() / sample))))
    grid = np.zeros_like(mask)
    grid[::t, ::t] = True
    return np.flatnonzero((mask & grid).ravel())


class _Inline:
    def run(self, fn, *args):
        fn(*args)

    def map(self, fn, items):
        for item in items:
            yield fn(*item)

    def close(self):
        pass


class _Dask(DaskWorkers):
    """The tiles on Dask (`phongfit._workers.DaskWorkers`, as `phongfit.batch`'s
    executor): the cluster at `scheduler` (an address or a `distributed.Client`),
    or a local one of `workers` single-threaded worker programs."""

    def __init__(self, workers: int, scheduler):
        super().__init__(workers, scheduler, CaptureError)

    def worker_maxrss(self) -> dict:
        """Each worker's peak resident memory, bytes (ru_maxrss)."""
        return self.run(_maxrss)


def _maxrss() -> int:
    import resource
    import sys

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r if sys.platform == "darwin" else r * 1024)


def fit_tiled(folder, images, cfg, dtype, specular: str, *, tile: int, executor: str = "inline",
              workers: int = 2, scheduler=None, staging: str | None = None,
              sample: int = SAMPLE, quiet: bool | None = None, stats: dict | None = None, capture=None):
    """The tiled fit of a folder (module docstring); returns `capture(...)` (the
    caller's `Capture` class: this module does not import `_capture`, which imports
    it). `stats`, when given, receives the passes' seconds and, on Dask, the
    workers' peak memory."""
    from .._bars import progress
    from ._solve import BACKGROUND, solve

    head = read_header(folder, images)
    h, w = head.mask.shape
    K = len(head.names)
    mask = head.mask
    pix_all = np.flatnonzero(mask.ravel())
    tiles = [pix_all[i : i + tile] for i in range(0, len(pix_all), tile)]
    d, E = head.directions, head.intensities
    run = _Dask(workers, scheduler) if executor == "dask" else _Inline()
    stats = {} if stats is None else stats
    root = tempfile.mkdtemp(prefix=".phongfit-tiles-", dir=staging)
    try:
        staged = os.path.join(root, "codes.npy")
        _make_staging(staged, (K, h, w, 3))
        t0 = time.perf_counter()
        with progress("decoding photographs", total=K, quiet=quiet, unit="images/s") as advance:
            for _ in run.map(stage_image, [(p, staged, k, mask) for k, p in enumerate(head.paths)]):
                advance()
        stats["stage_seconds"] = time.perf_counter() - t0

        # Pass 1: the shared parameters on a grid sample, by the untiled solver.
        t0 = time.perf_counter()
        spix = _sample_pixels(mask, sample)
        Y, usable = _observations(read_pixels(staged, spix), len(spix))
        fn, args = solve(Y, usable, d, E, cfg._replace(material=True), dtype)
        t1 = time.perf_counter()
        out = {k: v for k, v in fn(*args).items()}
        shared = {"theta": {k: np.asarray(v) for k, v in out["theta"].items()}, "sigmas": np.asarray(out["sigmas"]),
                  "rho_s": np.asarray(out["rho_s"]), "shininess": np.asarray(out["shininess"])}
        stats.update(sample_pixels=int(len(spix)), pass1_compile_seconds=t1 - t0,
                     pass1_seconds=time.perf_counter() - t1)

        # Pass 2: every tile with the shared parameters fixed.
        maps = {"normals": np.zeros((h * w, 3), dtype), "start": np.zeros((h * w, 3), dtype),
                "rho_d": np.zeros((h * w, 3), dtype), "status": np.full(h * w, BACKGROUND, np.int8),
                "used": np.zeros(h * w, np.int32), "outliers": np.zeros(h * w, np.int32),
                "residual": np.full(h * w, np.nan)}
        sums = {"sq_error": np.zeros(K), "sq_photo": np.zeros(K), "scored": np.zeros(K)}
        t0 = time.perf_counter()
        # The tile's program compiled before the clock (an all-padding tile), here or on every worker.
        warm = (tile, K, d, E, shared, cfg, np.dtype(dtype).name)
        run.run(_warm, *warm)
        stats["pass2_compile_seconds"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        items = [(staged, p, tile, d, E, shared, cfg, np.dtype(dtype).name) for p in tiles]
        with progress(f"fitting {len(tiles)} tiles of {tile} pixels", total=len(tiles), quiet=quiet,
                      unit="tiles/s") as advance:
            for j, res in run.map(_indexed, list(enumerate(items))):
                p = tiles[j]
                fitted = res["status"] == 0
                maps["normals"][p] = np.where(fitted[:, None], res["normals"].T, 0)
                maps["start"][p] = np.where(fitted[:, None], res["start"].T, 0)
                maps["rho_d"][p] = np.where(fitted[:, None], res["rho_d"].T, 0)
                maps["status"][p] = res["status"]
                maps["used"][p] = res["used"]
                maps["outliers"][p] = res["outliers"]
                maps["residual"][p] = res["residual"]
                for key in sums:
                    sums[key] += res[key]
                advance()
        stats["pass2_seconds"] = time.perf_counter() - t0
        stats["tiles"] = len(tiles)
        if executor == "dask":
            stats["worker_maxrss"] = run.worker_maxrss()
    finally:
        run.close()
        shutil.rmtree(root, ignore_errors=True)

    fit_seconds = stats["pass1_seconds"] + stats["pass2_seconds"]
    status = maps["status"].reshape(h, w)
    rmse = np.sqrt(sums["sq_error"] / np.maximum(3 * sums["scored"], 1))
    rel = np.sqrt(sums["sq_error"] / np.maximum(sums["sq_photo"], 1e-300))
    return capture(
        normals=maps["normals"].reshape(h, w, 3),
        rho_d=maps["rho_d"].reshape(h, w, 3),
        rho_s=shared["rho_s"].astype(np.float64) if cfg.specular else np.zeros(3),
        shininess=float(shared["shininess"]) if cfg.specular else 1.0,
        mask=status == 0,
        object_mask=mask.copy(),
        status=status,
        residual=np.where(status == 0, maps["residual"].reshape(h, w), np.nan),
        used=maps["used"].reshape(h, w),
        outliers=maps["outliers"].reshape(h, w),
        start_normals=maps["start"].reshape(h, w, 3),
        diffuse_exponent=float(shared["theta"]["p"]),
        directions=np.array(d),
        intensities=np.array(E),
        names=tuple(head.names),
        image_rmse=rmse,
        image_relative_rmse=rel,
        fit_seconds=fit_seconds,
        compile_seconds=stats["pass1_compile_seconds"] + stats["pass2_compile_seconds"],
        specular=specular,
        skirt=None,
        ground_truth=head.ground_truth,
        folder=head.folder,
        prior=None,
        options={"iterations": cfg.iterations, "final": cfg.final, "skirt": cfg.skirt, "smooth": 0.0,
                 "anchors": False, "exponent": "fit" if cfg.fit_exponent else "phong", "outlier": cfg.outlier,
                 "trim": list(cfg.trim), "dark": cfg.dark, "dtype": np.dtype(dtype).name,
                 "tile": int(tile), "tiles": len(tiles), "sample_pixels": stats["sample_pixels"],
                 "executor": executor,
                 "passes": {k: (dict(v) if isinstance(v, dict) else v) for k, v in stats.items()}},
    )


def _warm(size, K, d, E, shared, cfg, dtype_name):
    import jax

    from ._solve import solve_fixed

    dtype = np.dtype(dtype_name)
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    solve_fixed(np.zeros((3, K, size), np.float32), np.zeros((K, size), bool), d, E, shared, cfg, dtype)


def _indexed(j, item):
    return j, solve_tile(*item)
