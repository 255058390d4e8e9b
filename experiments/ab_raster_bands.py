"""The visibility pass with each triangle's box cut into bands of rows, against whole boxes.

In-process paired rounds: `_raster.visibility64(..., bands=k)` for each `k` of
`--bands`, jitted under x64, on the benchmark's icosphere at 512x512
(`bench_render.scene_file`, 5 moved eyes a round). Checks that every `k` decides
the pixels `bands=1` decides, and prints the candidates per pixel (whole tiles:
8 per tile) and each `k`'s median ms and per-round ratio to `bands=1`
(median [min-max]). `bands_for(F)` (in `_raster`) is what a render uses.

    python experiments/ab_raster_bands.py --sizes 3 4 5 6 --bands 1 2 4 8 --rounds 5
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_render import moved_scenes, scene_file

import phongfit as pf
from phongfit import _raster


def clip_positions(subdivisions: int, size: int, n: int = 5):
    scene = pf.load_scene(scene_file(subdivisions, size))
    out = []
    for s in moved_scenes(scene, n):
        pos = np.asarray(pf.transform(s).pos_clip, np.float64)
        out.append((jnp.asarray(pos), jnp.asarray(np.asarray(s.mesh.faces), jnp.int32)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 4, 5, 6], help="icosphere subdivisions")
    ap.add_argument("--bands", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    bands = [1] + [k for k in args.bands if k != 1]
    with jax.enable_x64(True):
        for sub in args.sizes:
            data = clip_positions(sub, args.size)
            fns = {k: jax.jit(lambda p, f, k=k: _raster.visibility64(p, f, args.size, args.size, bands=k)) for k in bands}
            ref = [np.asarray(fns[1](p, f)[0]) for p, f in data]
            for k, fn in fns.items():
                for (p, f), r in zip(data, ref, strict=True):
                    got = np.asarray(fn(p, f)[0])
                    assert np.array_equal(got, r), f"bands={k}: {int((got != r).sum())} pixels differ"
                tiles = int(fn(*data[0])[2])
                print(f"{20 * 4**sub} triangles, bands={k}: {8 * tiles / args.size**2:.2f} candidates / px (default {_raster.bands_for(20 * 4**sub)})")
            res = {k: [] for k in fns}
            for _ in range(args.rounds):
                for k, fn in fns.items():
                    ts = []
                    for p, f in data:
                        t0 = time.perf_counter()
                        jax.block_until_ready(fn(p, f))
                        ts.append(time.perf_counter() - t0)
                    res[k].append(np.median(ts))
            base = np.asarray(res[1])
            for k in fns:
                r = np.asarray(res[k]) / base
                print(f"{20 * 4**sub} triangles, bands={k}: {1e3 * np.median(res[k]):.1f} ms, "
                      f"ratio {np.median(r):.2f} [{r.min():.2f}-{r.max():.2f}]")


if __name__ == "__main__":
    main()
