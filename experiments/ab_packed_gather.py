"""A/B of `Phong.points` on textured frames: the packed face-table gathers
(`_raster.interpolate_packed`, this tree) against the row gathers they replaced
(`_old_points` below, 0.3's code), in one process, the image program only (no
visibility pass), paired interleaved rounds (order reversed every other round).

Prints, per scene of `bench_textured.py` (512², 16,128 triangles), the largest
image difference new - old (0 expected: the same products in the same order) and
the median [min-max] of the per-round ratio new / old; `plain` has no texture, so
its ratio is an A/A check of the noise.

    python experiments/ab_packed_gather.py 7
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from bench_textured import scenes  # noqa: E402

import phongfit._schemes as S  # noqa: E402
from phongfit._numerics import normalize  # noqa: E402
from phongfit._prepare import prepare  # noqa: E402
from phongfit._raster import barycentrics, interpolate_rows  # noqa: E402
from phongfit._render import image  # noqa: E402


def _old_points(self, raster):
    g = raster.geom
    extra = tuple(a for a in (raster.uv, raster.tangent) if a is not None)
    frags, (p_rows, n_rows, *extra_rows) = barycentrics(
        g.pos_clip, raster.faces, raster.tri_id, raster.resolution, (g.pos_world, g.n_world, *extra)
    )
    covered = raster.covered
    p = interpolate_rows(frags.weights, p_rows, covered)
    n, _ = normalize(interpolate_rows(frags.weights, n_rows, covered))
    if not extra:
        return S.ShadingPoints(p, n)
    extra = [interpolate_rows(frags.weights, rows, covered) for rows in extra_rows]
    uv = extra.pop(0)[:2] if raster.uv is not None else None
    tangent = None
    if raster.tangent is not None:
        t = extra.pop(0)
        tangent = (t[:3], t[3])
    return S.ShadingPoints(p, n, uv, tangent)


def main(rounds: int = 7):
    v = scenes(512, 512)
    names = ["plain", "rho_d", "normal_map"]
    frames = {k: prepare(v[k]) for k in names}
    new_points = S.Phong.points
    compiled = {}
    for k in names:
        outs = {}
        for tag, pts in (("old", _old_points), ("new", new_points)):
            S.Phong.points = pts
            try:  # a fresh lambda: jit caches traces by function
                c = jax.jit(lambda f: image(f)).lower(frames[k]).compile()
            finally:
                S.Phong.points = new_points
            compiled[(k, tag)] = c
            outs[tag] = np.asarray(c(frames[k]))
        print(f"{k}: max |new - old| = {np.abs(outs['new'] - outs['old']).max():.3g}", flush=True)
    times = {key: [] for key in compiled}
    for r in range(rounds):
        order = list(compiled.items())
        for key, c in order if r % 2 == 0 else order[::-1]:
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                jax.block_until_ready(c(frames[key[0]]))
                ts.append(time.perf_counter() - t0)
            times[key].append(np.median(ts))
    for k in names:
        ratio = np.array(times[(k, "new")]) / np.array(times[(k, "old")])
        print(f"{k}: new / old = {np.median(ratio):.2f} [{ratio.min():.2f}-{ratio.max():.2f}] "
              f"(old {1e3 * np.median(times[(k, 'old')]):.1f} ms)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
