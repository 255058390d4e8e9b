"""A normal map and a rho_d texture fitted from 3 cameras on one side of a sphere,
3 point lights each (48², 8 x 16 textures): a weakly determined case, where the
rounds crawl (docs/textures.md, "Fitting a normal map"). A plain script, at module
level, as a user writes one; an argument is `texture_smoothness` (default: no prior):

    python experiments/normal_fit_one_side.py
    python experiments/normal_fit_one_side.py 1e-3
"""

import sys
import tempfile

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import phongfit as pf  # noqa: E402

base = pf.Scene.from_dict({"mesh": {"builtin": "uv_sphere", "rings": 16, "segments": 32},
                           "camera": {"eye": [0.4, 0.5, 3.4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 48, "height": 48},
                           "lights": [], "material": {"rho_a": 0.1, "rho_d": 0.5, "rho_s": 0.3, "shininess": 15.0}})
m = base.mesh
y, x = np.mgrid[0:8, 0:16] / np.array([8, 16])[:, None, None]
bump = np.stack([0.25 * np.sin(2 * np.pi * x), 0.25 * np.cos(2 * np.pi * 2 * y), np.ones_like(x)], -1)
bump /= np.linalg.norm(bump, axis=-1, keepdims=True)
albedo = np.stack([0.4 + 0.2 * x, 0.5 + 0.1 * y, 0.3 + 0 * x], -1)
mesh = pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=pf.Texture(bump))
scenes = []
for eye in ([0.4, 0.5, 3.4], [-2.4, 0.2, 2.4], [2.4, -0.3, 2.4]):
    for pos in ([3, 2, 3], [-3, 1, 2], [0, -3, 3]):
        scenes.append(base.replace(mesh=mesh, camera={"eye": eye}, material={"rho_d": pf.Texture(albedo)},
                                   lights=[{"type": "point", "position": pos, "L_a": [0.2] * 3, "L_d": [0.9] * 3, "L_s": [0.5] * 3}]))
targets = [np.asarray(pf.render(s, dtype=jnp.float64)) for s in scenes]
flat = pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=pf.Texture(np.tile([0, 0, 1.0], (8, 16, 1))))
starts = [s.replace(mesh=flat, material={"rho_d": pf.Texture(np.full((8, 16, 3), 0.3))}) for s in scenes]
lam = float(sys.argv[1]) if len(sys.argv) > 1 else None
r = pf.fit(starts, targets, free=["rho_d", "normal_map"], truth={"rho_d": albedo, "normal_map": bump},
           texture_smoothness=lam)
print("converged", r.converged, "rounds", r.iterations, "fit s", round(r.fit_seconds, 2), "rmse", r.rmse)
print("param_error", r.param_error, {k: v.get("truth_rel_rms") for k, v in r.textures.items()})
paths = r.save(tempfile.mkdtemp())
back = pf.load_scene(paths["scene"])
img = np.asarray(pf.render(back, dtype=jnp.float64))[..., :3]
model = r.model_images()[0]
used = np.isfinite(model[..., 0])
print("saved scene renders the model to", float(np.abs(img[used] - model[used]).max()))
