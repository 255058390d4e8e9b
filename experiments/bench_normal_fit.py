"""Fitting a mesh's normal map beside its rho_d texture from phongfit's own renders:
texel error against run time (`phongfit.fit._texnormal`).

The object: a uv sphere (rings 32, segments 64) with a bumpy tangent-space normal
map (tilts up to 23 degrees, 2 x 3 periods over the texture) and a smooth rho_d
texture, each camera lit by three point lights one at a time (three images per
camera), rho_a 0.2, rho_s 0.4 and shininess 20 fixed at their true values. The
start: a flat map and a grey (0.3) albedo. Each configuration fits twice in one
process; the second fit is the timed one (`fit_seconds`; the first pays the
programs' compilation, `compile_seconds`). The rows: the normal's angular error on
the determined texels (median, 90th percentile and the share above 1 degree) and
on the undetermined ones (median), rho_d's relative RMS error on the texels
determined in both, the rounds, the image RMSE and the seconds. `--smoothness LAM`
fits with `texture_smoothness=LAM` (the undetermined texels filled from their
neighbours).

    python experiments/bench_normal_fit.py                          # 4x64x16, 8x128x64
    python experiments/bench_normal_fit.py --configs 8x128x64 --shading gouraud
    python experiments/bench_normal_fit.py --configs 4x64x16 --smoothness 1e-3
"""

import argparse
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import phongfit as pf  # noqa: E402


def bumps(h, w):
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    n = np.stack([0.3 * np.sin(2 * np.pi * 2 * x), 0.3 * np.cos(2 * np.pi * 3 * y), np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def albedo(h, w, seed=2):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    smooth = 0.5 + 0.25 * np.stack([np.sin(2 * np.pi * 3 * x), np.cos(2 * np.pi * 2 * y), np.sin(2 * np.pi * (x + y))], -1)
    return np.clip(smooth + 0.05 * rng.standard_normal((h, w, 3)), 0.05, 1.0)


def with_map(scene, normal):
    m = scene.mesh
    return scene.replace(mesh=pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=pf.Texture(normal)))


def views(cameras, size, rho_d, normal, shading):
    out, mesh = [], None
    for k in range(cameras):
        a = 2 * np.pi * k / cameras
        eye = np.array([3.2 * np.sin(a), 0.8 * np.cos(3 * a), 3.2 * np.cos(a)])
        side = np.cross(eye, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        for j in range(3):
            pos = eye * 0.8 + [side * 3, np.array([0, 3.0, 0]), -side * 3 + [0, -1.5, 0]][j]
            d = {
                "mesh": {"builtin": "uv_sphere", "rings": 32, "segments": 64},
                "camera": {"eye": eye.tolist(), "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size,
                           "fov_y": 40},
                "lights": [{"type": "point", "position": pos.tolist(), "L_a": [0.3] * 3, "L_d": [0.8, 0.7, 0.9],
                            "L_s": [0.6] * 3}],
                "material": {"rho_a": 0.2, "rho_d": 0.5, "rho_s": 0.4, "shininess": 20.0},
                "shading": shading,
            }
            sc = pf.Scene.from_dict(d)
            mesh = mesh or with_map(sc, normal).mesh
            out.append(sc.replace(mesh=mesh, material={"rho_d": pf.Texture(rho_d)}))
    return out


def run(cameras, size, tex, shading, smoothness=None):
    rho_d, normal = albedo(tex, tex), bumps(tex, tex)
    scenes = views(cameras, size, rho_d, normal, shading)
    targets = [np.asarray(pf.render(s, dtype=jnp.float64)) for s in scenes]
    mesh = with_map(scenes[0], np.tile([0.0, 0.0, 1.0], (tex, tex, 1))).mesh
    starts = [s.replace(mesh=mesh, material={"rho_d": pf.Texture(np.full(rho_d.shape, 0.3))}) for s in scenes]
    kw = {"free": ["rho_d", "normal_map"], "dtype": jnp.float64, "texture_smoothness": smoothness}
    first = pf.fit(starts, targets, **kw)
    t0 = time.perf_counter()
    r = pf.fit(starts, targets, **kw)
    wall = time.perf_counter() - t0
    det = ~r.textures["normal_map"]["undetermined_map"]
    every = np.degrees(np.arccos(np.clip(np.sum(r.normal_map * normal, -1), -1, 1)))
    ang = every[det]
    both = det & ~r.textures["rho_d"]["undetermined_map"]
    fit_d = np.asarray(r.material["rho_d"])
    rel = float(np.sqrt(np.mean((fit_d[both] - rho_d[both]) ** 2) / np.mean(rho_d[both] ** 2)))
    return {
        "config": f"{cameras}x{size}x{tex}", "images": len(scenes), "compile_s": first.compile_seconds,
        "fit_s": r.fit_seconds, "wall_s": wall, "rounds": r.iterations, "determined": f"{int(det.sum())}/{det.size}",
        "angle_median_deg": float(np.median(ang)), "angle_p90_deg": float(np.percentile(ang, 90)),
        "above_1deg": float(np.mean(ang > 1)),
        "undetermined_angle_median_deg": float(np.median(every[~det])) if (~det).any() else float("nan"),
        "rho_d_rel_rms": rel, "rmse": r.rmse,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="4x64x16,8x128x64", help="CAMERASxIMAGExTEXTURE,... (3 images per camera)")
    ap.add_argument("--shading", default="phong", choices=("phong", "gouraud", "flat"))
    ap.add_argument("--smoothness", type=float, default=None, help="texture_smoothness (default: no prior)")
    args = ap.parse_args()
    keys = None
    for cfg in args.configs.split(","):
        c, s, t = (int(x) for x in cfg.split("x"))
        row = run(c, s, t, args.shading, args.smoothness)
        if keys is None:
            keys = list(row)
            print("| " + " | ".join(keys) + " |")
            print("|" + "---|" * len(keys))
        print("| " + " | ".join(f"{row[k]:.3g}" if isinstance(row[k], float) else str(row[k]) for k in keys) + " |", flush=True)


if __name__ == "__main__":
    main()
