"""A/B of the normal-mapped Phong frame's shading points in bands of rows
(`_texturing.BAND_ROWS`) and the normal map's quad table (`_sources.QUAD_TEXELS`),
against the whole image read tap by tap (the code before), in one process, the
image program only (no visibility pass), paired interleaved rounds (the order
reversed every other round).

Prints, for `bench_textured.py`'s scenes (512², 16,128 triangles), the largest image
difference against `whole` (0 expected: the same arithmetic per sample) and, per
variant, the median [min-max] of the per-round ratio to `whole` and to the plain
(untextured) frame of the same round:

- `whole`: the normal-mapped frame as one image, four taps per lookup;
- `quads`: the whole image, the quad table (one gather per lookup);
- `bands`: bands of `BAND_ROWS` rows, four taps per lookup;
- `bands+quads`: both (this tree's default); `bands32`, `bands128`: other heights.

    python experiments/ab_banded.py 7
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from bench_textured import scenes  # noqa: E402

import phongfit as pf  # noqa: E402
import phongfit._sources as sources  # noqa: E402
import phongfit._texturing as texturing  # noqa: E402
from phongfit._prepare import prepare  # noqa: E402
from phongfit._render import image  # noqa: E402

#: variant: (band rows, quad table kept)
VARIANTS = {"whole": (10**9, False), "quads": (10**9, True), "bands": (64, False),
            "bands+quads": (64, True), "bands32": (32, True), "bands128": (128, True)}


def main(rounds: int = 7):
    v = scenes(512, 512)
    plain = prepare(v["plain"])
    mapped = v["normal_map"]
    compiled = {"plain": (jax.jit(lambda f: image(f)).lower(plain).compile(), plain)}
    rows0, quads0 = texturing.BAND_ROWS, sources.QUAD_TEXELS
    outs = {}
    try:
        for name, (rows, quads) in VARIANTS.items():
            texturing.BAND_ROWS, sources.QUAD_TEXELS = rows, (quads0 if quads else 0)
            m = mapped.mesh  # a new mesh object: a new source, with or without the table
            frame = prepare(mapped.replace(mesh=pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=m.normal_map)))
            assert (frame.source.normal_quads is not None) == quads
            c = jax.jit(lambda f: image(f)).lower(frame).compile()  # a fresh lambda: traced anew
            compiled[name] = (c, frame)
            outs[name] = np.asarray(c(frame))
    finally:
        texturing.BAND_ROWS, sources.QUAD_TEXELS = rows0, quads0
    for name in VARIANTS:
        print(f"{name}: max |x - whole| = {np.abs(outs[name] - outs['whole']).max():.3g}", flush=True)
    times = {k: [] for k in compiled}
    for r in range(rounds):
        order = list(compiled.items())
        for key, (c, frame) in order if r % 2 == 0 else order[::-1]:
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                jax.block_until_ready(c(frame))
                ts.append(time.perf_counter() - t0)
            times[key].append(np.median(ts))
    base, flat = np.array(times["whole"]), np.array(times["plain"])
    for k in VARIANTS:
        t = np.array(times[k])
        a, b = t / base, t / flat
        print(f"{k:12s} / whole {np.median(a):.2f} [{a.min():.2f}-{a.max():.2f}]   / plain {np.median(b):.2f} "
              f"[{b.min():.2f}-{b.max():.2f}]   ({1e3 * np.median(t):.1f} ms)")
    print(f"plain {1e3 * np.median(flat):.1f} ms")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
