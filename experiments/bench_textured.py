"""Cost of a textured Phong frame against the untextured one (issue 22: <= 1.3x at 512²).

The scene: a `uv_sphere` (64 rings x 128 segments, 16128 triangles) filling most of
a 512x512 image, Phong shading, one attenuated point light, as a user renders it
(`np.asarray(pf.render(scene))`: the visibility pass, the compiled shading program,
the read-back). Every frame moves the eye by 0.01 rad about the target, and each
variant's path is turned by 1e-4 rad from the previous variant's, so no frame reuses
another's visibility pass (phongfit keeps those of a geometry seen again through
the same view: before 2026-12-25 the variants shared one path, and all but the
first of a round were handed its pass); the moved scenes are made before timing.

Variants (all with the same mesh object and camera path):

- `plain`: rho_a, rho_d, rho_s, shininess values (the untextured frame);
- `rho_d`: rho_d a 512x512 RGB texture (`--texture` texels a side);
- `all`: rho_a (grey), rho_d, rho_s (RGB) and shininess textures, 512x512 each;
- `normal_map`: rho_d a texture and a 512x512 tangent-space normal map on the mesh.

Timing is paired and interleaved, for a loaded machine: each round times
`--frames` frames of every variant, back to back in a rotating order (so none is
always first), and the round's ratio is a variant's median frame over `plain`'s
median frame of the same round. Before the rounds, every variant is rendered up to
its programs' tuning (`_cache.TUNE_AT_CALL` frames), the tuned code waited for
(`_cache.settle()`) and two more frames rendered: the rounds time the code a long
run renders with (docs/latency.md, "A frame's programs in two tiers"). Reported: per variant, the median, min and max of
the rounds' ratios (and the medians' medians in ms, for scale only). Written to
experiments/out/bench_textured/results.json.

    python experiments/bench_textured.py                 # 7 rounds x 5 frames
    python experiments/bench_textured.py --rounds 3 --frames 3 --size 256
"""

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "out" / "bench_textured"


def scenes(size: int, texture: int, seed: int = 0) -> dict:
    import phongfit as pf
    from phongfit._texture import Texture

    rng = np.random.default_rng(seed)
    base = pf.default_scene(
        mesh={"builtin": "uv_sphere", "rings": 64, "segments": 128},
        camera={"eye": [0.0, 0.3, 2.9], "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size},
        lights=[{"type": "point", "position": [2, 2, 3], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9],
                 "L_s": [0.6, 0.6, 0.9], "attenuation": [1, 0.05, 0.01]}],
        material={"rho_a": 0.3, "rho_d": [0.6, 0.5, 0.4], "rho_s": 0.7, "shininess": 20.0},
        shading="phong",
    )
    t = texture
    rho_d = Texture(rng.uniform(0.1, 0.9, (t, t, 3)))
    m = base.mesh
    bumps = np.concatenate([rng.uniform(-0.3, 0.3, (t, t, 2)), np.ones((t, t, 1))], -1)
    mapped = pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=Texture(bumps / np.linalg.norm(bumps, axis=-1, keepdims=True)))
    return {
        "plain": base,
        "rho_d": base.replace(material={"rho_d": rho_d}),
        "all": base.replace(material={
            "rho_a": Texture(rng.uniform(0.1, 0.5, (t, t))), "rho_d": rho_d,
            "rho_s": Texture(rng.uniform(0.2, 0.9, (t, t, 3))), "shininess": Texture(rng.uniform(5, 50, (t, t))),
        }),
        "normal_map": base.replace(mesh=mapped, material={"rho_d": rho_d}),
    }


def moved(scene, n: int, start: int, lane: int = 0):
    """`n` copies of `scene`, the eye turned by 0.01 rad a frame from frame `start`,
    and by 1e-4 rad more per `lane`: variants on different lanes never share a view,
    so none is handed another's visibility pass (`_sources.VISIBILITY`)."""
    eye = np.asarray(scene.camera.eye, np.float64)
    out = []
    for k in range(start, start + n):
        a = 0.01 * k + 1e-4 * lane
        c, s = np.cos(a), np.sin(a)
        out.append(scene.replace(camera={"eye": [c * eye[0] + s * eye[2], eye[1], -s * eye[0] + c * eye[2]]}))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512, help="image width = height")
    ap.add_argument("--texture", type=int, default=512, help="texels a side")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--frames", type=int, default=5, help="timed frames per variant per round (median)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if os.environ.get("PYTEST_CURRENT_TEST"):
        args.size, args.texture, args.rounds, args.frames = 64, 32, 2, 2

    import jax

    import phongfit as pf

    variants = scenes(args.size, args.texture)
    names = list(variants)
    import importlib

    cache = importlib.import_module("phongfit._cache")
    # Compile, then call each variant's programs up to their tuning (a frame's
    # programs compile in tiers: `_cache.TUNE_AT_CALL`), wait for the tuned code,
    # and render two more frames, so that every round times the tuned code.
    t0 = time.perf_counter()
    for lane, sc in enumerate(variants.values()):
        for s in moved(sc, cache.TUNE_AT_CALL, 0, lane):
            np.asarray(pf.render(s))
    cache.settle()
    for lane, sc in enumerate(variants.values()):
        for s in moved(sc, 2, cache.TUNE_AT_CALL, lane):
            np.asarray(pf.render(s))
    print(f"warm-up and tuning: {time.perf_counter() - t0:.1f} s", flush=True)
    frames = {name: [] for name in names}
    ratios = {name: [] for name in names if name != "plain"}
    step = cache.TUNE_AT_CALL + 2
    for r in range(args.rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        med = {}
        for name in order:
            todo = moved(variants[name], args.frames, step, names.index(name))
            times = []
            for s in todo:
                t0 = time.perf_counter()
                np.asarray(pf.render(s))
                times.append(time.perf_counter() - t0)
            med[name] = float(np.median(times))
            frames[name].append(med[name])
        step += args.frames
        for name in ratios:
            ratios[name].append(med[name] / med["plain"])
        print(f"round {r}: " + ", ".join(f"{n} {med[n] * 1e3:.1f} ms" for n in names), flush=True)
    res = {
        "size": args.size, "texture": args.texture, "rounds": args.rounds, "frames": args.frames,
        "triangles": int(variants["plain"].mesh.num_faces), "jax": jax.__version__, "cpus": os.cpu_count(),
        "median_frame_ms": {n: 1e3 * float(np.median(v)) for n, v in frames.items()},
        "ratio": {n: {"median": float(np.median(v)), "min": float(np.min(v)), "max": float(np.max(v))} for n, v in ratios.items()},
        "loadavg": os.getloadavg(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=2))
    for n, v in res["ratio"].items():
        print(f"{n}: textured / plain = {v['median']:.3f} (rounds: {v['min']:.3f} .. {v['max']:.3f})")
    return res


if __name__ == "__main__":
    main()
