"""The tiled photometric-stereo fit (phongfit/photometric/_tiles.py): throughput in
pixels x photographs per second and peak memory, in this process and on a local
Dask cluster, on a synthetic capture written to a folder of 16-bit PNGs.

    PYTHONPATH=. python experiments/photometric_tiles.py --size 1024 --images 48 --tile 16384

Writes the capture (a bumpy sphere, a varying albedo, one Phong lobe, noise,
16-bit quantisation, saturated highlights) into --folder when it is not there,
then runs each fit in a fresh process (so that ru_maxrss is that fit's peak)
and prints one JSON line per run and a table.
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def write_capture(folder, size, k, seed=0):
    import imagecodecs

    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)
    j, i = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
    r = 0.45 * size
    x, y = (i - size / 2) / r, -(j - size / 2) / r
    mask = x * x + y * y < 0.96
    z = np.sqrt(np.maximum(1 - x * x - y * y, 0))
    n = np.stack([x + 0.1 * np.sin(7 * y), y + 0.1 * np.cos(5 * x), z], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rho = np.stack([0.3 + 0.4 * i / size, 0.5 - 0.2 * j / size, 0.35 * np.ones_like(i)], -1)
    rho *= 1 - 0.4 * ((i // 48 + j // 48) % 2)[..., None]
    d = rng.normal(size=(k, 3)) * [0.45, 0.45, 0.0]
    d[:, 2] = 1.0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e = rng.uniform(0.8, 1.4, (k, 3))
    rho_s, s = np.array([0.5, 0.45, 0.4]), 60.0
    names = [f"{q:03d}.png" for q in range(1, k + 1)]
    for q in range(k):
        nd = n @ d[q]
        rz = -d[q, 2] + 2 * nd * n[..., 2]  # -r.e for the view e = (0, 0, -1)
        img = e[q] * (rho * np.maximum(nd, 0)[..., None] + rho_s * (np.maximum(rz, 0) ** s)[..., None])
        img = np.where(mask[..., None], img + 2e-4 * rng.normal(size=img.shape), 0)
        codes = np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16)
        with open(os.path.join(folder, names[q]), "wb") as f:
            f.write(imagecodecs.png_encode(codes))
    with open(os.path.join(folder, "mask.png"), "wb") as f:
        f.write(imagecodecs.png_encode(np.where(mask, 255, 0).astype(np.uint8)))
    np.savetxt(os.path.join(folder, "light_directions.txt"), d, fmt="%.8f")
    np.savetxt(os.path.join(folder, "light_intensities.txt"), e, fmt="%.6f")
    with open(os.path.join(folder, "filenames.txt"), "w") as f:
        f.write("".join(f"{nm}\n" for nm in names))
    np.save(os.path.join(folder, "truth_normals.npy"), n.astype(np.float32))


def one_run(folder, tile, executor, workers):
    """One fit in this (fresh) process; prints a JSON line. `executor`: "inline",
    "dask" (phongfit's default local cluster: worker programs) or "dask-threads"
    (a `LocalCluster(processes=False)` of `workers` single-threaded workers in this
    process, passed as a Client: what threads give JAX)."""
    import resource

    import phongfit as pf

    t0 = time.perf_counter()
    if executor == "dask-threads":
        import distributed

        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=False,
                                      dashboard_address=None) as cluster, distributed.Client(cluster) as client:
            cap = pf.photometric_stereo(folder, smooth=0.0, anchors=False, tile=tile, executor="dask",
                                        workers=workers, scheduler=client)
    else:
        cap = pf.photometric_stereo(folder, smooth=0.0, anchors=False, tile=tile, executor=executor, workers=workers)
    wall = time.perf_counter() - t0
    stats = cap.options["passes"]
    truth = np.load(os.path.join(folder, "truth_normals.npy"))
    c = np.clip(np.sum(cap.normals * truth, -1), -1, 1)[cap.mask]
    P, K = int(cap.object_mask.sum()), len(cap.names)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({
        "executor": executor, "workers": workers if executor.startswith("dask") else 0, "tile": tile, "pixels": P, "images": K,
        "wall_seconds": wall, "fit_seconds": cap.fit_seconds, **{k: v for k, v in stats.items() if k != "worker_maxrss"},
        "pixel_images_per_second_pass2": P * K / stats["pass2_seconds"],
        "pixel_images_per_second_wall": P * K / wall,
        "client_maxrss_bytes": rss, "worker_maxrss_bytes": sorted((stats.get("worker_maxrss") or {}).values()),
        "mean_angle_deg": float(np.degrees(np.arccos(c)).mean()), "version": pf.__version__,
    }), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", default="/tmp/phongfit-tiles-capture")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--images", type=int, default=48)
    ap.add_argument("--tile", type=int, default=16384)
    ap.add_argument("--runs", default="inline,dask", help="comma-separated: inline, dask, dask-threads")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--one", choices=("inline", "dask", "dask-threads"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        return one_run(args.folder, args.tile, args.one, args.workers)
    if not os.path.exists(os.path.join(args.folder, "filenames.txt")):
        t0 = time.perf_counter()
        write_capture(args.folder, args.size, args.images)
        print(f"wrote {args.images} photographs of {args.size} x {args.size} in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for run in args.runs.split(","):
        cmd = [sys.executable, __file__, "--folder", args.folder, "--tile", str(args.tile), "--one", run,
               "--workers", str(args.workers)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        print(out, flush=True)
        rows.append(json.loads(out))
    print("| executor | pixels x images | stage s | pass 1 s | pass 2 s | px x img / s (pass 2) | peak RSS client | peak RSS workers |")
    for r in rows:
        gib = lambda b: f"{b / 2**30:.2f} GiB"  # noqa: E731
        print(f"| {r['executor']} {r['workers'] or ''} | {r['pixels']} x {r['images']} | {r['stage_seconds']:.1f} | "
              f"{r['pass1_seconds']:.1f} | {r['pass2_seconds']:.1f} | {r['pixel_images_per_second_pass2']:.3g} | "
              f"{gib(r['client_maxrss_bytes'])} | {', '.join(gib(b) for b in r['worker_maxrss_bytes']) or '-'} |")


if __name__ == "__main__":
    main()
