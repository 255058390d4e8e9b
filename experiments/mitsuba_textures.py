"""Textures through the Mitsuba bridge and the export for Blender: accuracy and cost.

1. Accuracy (pixel centres): a textured plane (rho_a, rho_d, rho_s, shininess
   textures, N x N texels) seen orthographically with one pixel per texel under
   one directional light; Mitsuba's render (`pixel_centres=True`) against the
   closed form texel x shading. Reported: the largest absolute and relative error.
2. Render cost: a 256^2 uv_sphere (64 x 128), one point light, gl_phong, 16 spp,
   rendered with constant rho_d / rho_s / shininess and with 1024^2 textures of
   them; median wall time of `--repeats` renders each (after one warm-up),
   and their ratio.
3. Export: `phongfit.io.save_textured` of a scene with four 1024^2 material
   textures and a 1024^2 normal map (5 PNG + 5 EXR, OBJ + MTL, scene.json): wall
   time and bytes, and the time of `pf.load_scene` reading it back.

    python experiments/mitsuba_textures.py            # writes experiments/out/mitsuba_textures/results.json
    python experiments/mitsuba_textures.py --quick    # small (also under pytest)

Times on a shared machine are noisy: compare the ratios.
"""

import argparse
import json
import os
import shutil
import statistics
import time

import numpy as np

import phongfit as pf
import phongfit.io as pio
import phongfit.mitsuba as pfm

HERE = os.path.dirname(os.path.abspath(__file__))


def accuracy(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    tex = {"rho_a": rng.uniform(0.1, 1.0, (n, n, 3)), "rho_d": rng.uniform(0.0, 1.5, (n, n, 3)),
           "rho_s": rng.uniform(0.0, 1.0, (n, n, 1)), "shininess": rng.uniform(1.0, 60.0, (n, n, 1))}
    light = {"type": "directional", "direction": [0.3, -0.2, -1.0], "L_a": [0.2, 0.1, 0.3],
             "L_d": [0.7, 0.9, 0.5], "L_s": [0.6, 0.4, 0.8]}
    scene = pf.default_scene(
        mesh={"builtin": "plane", "size": 2.0},
        camera={"projection": "orthographic", "eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0],
                "height_world": 2.0, "near": 0.1, "far": 10.0, "width": n, "height": n},
        lights=[light], material={k: pf.Texture(v) for k, v in tex.items()},
    )
    img = pfm.render_mitsuba(scene, pixel_centres=True, quiet=True)[..., :3]
    l = np.asarray(light["direction"]) / np.linalg.norm(light["direction"])
    cos = -l[2]
    want = (tex["rho_a"] * light["L_a"] + tex["rho_d"] * np.asarray(light["L_d"]) * cos
            + tex["rho_s"] * np.asarray(light["L_s"]) * cos ** tex["shininess"])
    err = np.abs(img - want)
    return {"texels": n, "max_abs_error": float(err.max()), "max_rel_error": float((err / np.abs(want)).max())}


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up (Dr.Jit compiles its kernels)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def render_cost(size: int, tex_side: int, spp: int, repeats: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    base = pf.default_scene(
        mesh={"builtin": "uv_sphere", "rings": 64, "segments": 128},
        camera={"width": size, "height": size},
        lights=[{"type": "point", "position": [2, 2, 3], "L_a": [0.1] * 3, "L_d": [0.8] * 3, "L_s": [0.6] * 3,
                 "attenuation": [0, 0, 1]}],
        material={"rho_a": 0.2, "rho_d": [0.6, 0.5, 0.4], "rho_s": 0.5, "shininess": 20.0},
    )
    textured = base.replace(material={
        "rho_a": pf.Texture(rng.uniform(0, 0.3, (tex_side, tex_side, 3))),
        "rho_d": pf.Texture(rng.uniform(0, 1, (tex_side, tex_side, 3))),
        "rho_s": pf.Texture(rng.uniform(0, 1, (tex_side, tex_side, 1))),
        "shininess": pf.Texture(rng.uniform(5, 50, (tex_side, tex_side, 1))),
    })
    plain = _median_time(lambda: pfm.render_mitsuba(base, spp=spp, quiet=True), repeats)
    tex = _median_time(lambda: pfm.render_mitsuba(textured, spp=spp, quiet=True), repeats)
    return {"size": size, "texture_side": tex_side, "spp": spp, "repeats": repeats,
            "untextured_s": plain, "textured_s": tex, "ratio": tex / plain}


def export_cost(tex_side: int, out: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    nm = rng.normal(size=(tex_side, tex_side, 3))
    nm[..., 2] = np.abs(nm[..., 2]) + 2
    nm /= np.linalg.norm(nm, axis=-1, keepdims=True)
    scene = pf.default_scene(
        mesh={"builtin": "uv_sphere", "rings": 64, "segments": 128, "normal_map": pf.Texture(nm)},
        material={"rho_a": pf.Texture(rng.uniform(0, 0.3, (tex_side, tex_side, 3))),
                  "rho_d": pf.Texture(rng.uniform(0, 1, (tex_side, tex_side, 3))),
                  "rho_s": pf.Texture(rng.uniform(0, 1, (tex_side, tex_side, 1))),
                  "shininess": pf.Texture(rng.uniform(5, 50, (tex_side, tex_side, 1)))},
    )
    folder = os.path.join(out, "export")
    shutil.rmtree(folder, ignore_errors=True)
    t = time.perf_counter()
    pio.save_textured(scene, folder)
    save_s = time.perf_counter() - t
    size = sum(os.path.getsize(os.path.join(folder, f)) for f in os.listdir(folder))
    t = time.perf_counter()
    back = pf.load_scene(os.path.join(folder, "scene.json"))
    load_s = time.perf_counter() - t
    exact = bool(np.array_equal(back.material.rho_d.texels, np.asarray(scene.material.rho_d.texels, np.float32)))
    return {"texture_side": tex_side, "files": len(os.listdir(folder)), "bytes": size, "save_s": save_s,
            "load_scene_s": load_s, "rho_d_exr_exact_to_float32": exact}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, one repeat")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(HERE, "out", "mitsuba_textures"))
    args = ap.parse_args(argv)
    quick = args.quick or "PYTEST_CURRENT_TEST" in os.environ
    os.makedirs(args.out, exist_ok=True)
    size, side, spp, repeats = (64, 128, 4, 1) if quick else (256, 1024, 16, args.repeats)
    results = {
        "seed": args.seed,
        "accuracy": accuracy(16 if quick else 64, args.seed),
        "render": render_cost(size, side, spp, repeats, args.seed),
        "export": export_cost(side, args.out, args.seed),
        "load_average": os.getloadavg()[0],
    }
    with open(os.path.join(args.out, "results.json"), "w", encoding="utf-8") as f:
        json.dump(results, f, indent=2)
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
