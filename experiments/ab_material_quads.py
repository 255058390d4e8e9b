"""A/B of the material textures' packed quad table (`_texture.PackedQuads`,
`_prepare.packed_quads`) against the tap-by-tap lookup (the code before), in one
process, the image program only (no visibility pass), paired interleaved rounds
(the order reversed every other round).

Prints, for `bench_textured.py`'s `rho_d` and all-four-textures scenes (512²,
16,128 triangles), the largest image difference of the packed variant against the
tap-by-tap one (0 expected: the same arithmetic per sample) and, per variant, the
median [min-max] of the per-round ratio to the plain (untextured) frame of the same
round, and of `packed` to `taps`.

    python experiments/ab_material_quads.py 7
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from bench_textured import scenes  # noqa: E402

import phongfit._prepare as _prepare  # noqa: E402
import phongfit._sources as sources  # noqa: E402
from phongfit._prepare import prepare  # noqa: E402
from phongfit._render import image  # noqa: E402
from phongfit._texture import Texture  # noqa: E402


def _fresh(scene):
    """The scene with new texture objects (so that no table is kept from before)."""
    return scene.replace(material={k: Texture(t.texels, t.wrap) for k, t in scene.material.textures.items()})


def main(rounds: int = 7):
    v = scenes(512, 512)
    compiled = {}
    for name in ("plain", "rho_d", "all"):
        for variant in (("taps", "packed", "each", "stage") if name != "plain" else ("",)):
            limit = sources.QUAD_TEXELS
            sources.QUAD_TEXELS = 0 if variant == "taps" else limit
            _prepare.PACK = {"packed": "all"}.get(variant, variant or "all")
            try:
                frame = prepare(_fresh(v[name]))
            finally:
                sources.QUAD_TEXELS = limit
            assert bool(frame.quads) == (variant not in ("taps", ""))
            key = f"{name} {variant}".strip()
            compiled[key] = (jax.jit(lambda f: image(f)).lower(frame).compile(), frame)
    outs = {k: np.asarray(c(f)) for k, (c, f) in compiled.items()}
    for name in ("rho_d", "all"):
        print(f"{name}: max |packed - taps| = {np.abs(outs[name + ' packed'] - outs[name + ' taps']).max():.3g}", flush=True)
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
    flat = np.array(times["plain"])
    for k in compiled:
        t = np.array(times[k])
        b = t / flat
        line = f"{k:12s} / plain {np.median(b):.2f} [{b.min():.2f}-{b.max():.2f}]   ({1e3 * np.median(t):.1f} ms)"
        if not k.endswith(("taps", "plain")):
            a = t / np.array(times[k.split()[0] + " taps"])
            line += f"   / taps {np.median(a):.2f} [{a.min():.2f}-{a.max():.2f}]"
        print(line)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
