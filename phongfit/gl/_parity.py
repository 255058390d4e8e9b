"""Pixel parity between `phongfit.render` and the GLSL reference: the comparison
and the scenes that tests/test_gl_parity.py and experiments/parity_table.py share.

Comparison (`compare`): coverage is alpha > 0.5; coverage mismatch is over all
pixels; colour differences are max over RGB of |JAX - GLSL|, taken over the
common coverage eroded by one pixel in the 8-neighbourhood (a pixel is kept only
when it and its 8 neighbours are covered in both images; the image border counts
as uncovered).
"""

from __future__ import annotations

import os

import numpy as np

from ..io._image import ImageError

#: Pass thresholds (tests/test_gl_parity.py, docs/validation.md).
MAX_COVERAGE_MISMATCH = 1e-3  # fraction of all pixels
MAX_P999 = 1e-3  # gouraud, phong: 99.9th percentile of |difference|
FLAT_TOL = 1e-3  # flat: a pixel "differs" when |difference| > FLAT_TOL ...
MAX_FLAT_FRACTION = 1e-2  # ... and at most this fraction of the eroded pixels may

COMPONENT_SETS = (("ambient",), ("diffuse",), ("specular",), ("ambient", "diffuse", "specular"))


def erode8(mask: np.ndarray) -> np.ndarray:
    """Binary erosion by a 3x3 square (8-neighbourhood); outside the image is False."""
    p = np.pad(mask, 1, constant_values=False)
    h, w = mask.shape
    out = np.ones_like(mask)
    for dy in range(3):
        for dx in range(3):
            out &= p[dy : dy + h, dx : dx + w]
    return out


def compare(img_jax, img_gl) -> dict:
    """Parity numbers of two `(H, W, 4)` images (linear RGB + coverage alpha)."""
    a = np.asarray(img_jax, np.float64)
    b = np.asarray(img_gl, np.float64)
    if a.shape != b.shape:
        raise ImageError(f"compare: shapes differ: {a.shape} vs {b.shape}")
    cov_a, cov_b = a[..., 3] > 0.5, b[..., 3] > 0.5
    mismatch = cov_a != cov_b
    inner = erode8(cov_a & cov_b)
    diff = np.abs(a[..., :3] - b[..., :3]).max(-1)[inner]
    stats = {
        "pixels": int(cov_a.size),
        "covered_jax": int(cov_a.sum()),
        "covered_glsl": int(cov_b.sum()),
        "coverage_mismatch": int(mismatch.sum()),
        "coverage_mismatch_frac": float(mismatch.mean()),
        "eroded": int(inner.sum()),
        "p999": float(np.quantile(diff, 0.999)) if diff.size else 0.0,
        "max": float(diff.max()) if diff.size else 0.0,
        "frac_over_tol": float(np.mean(diff > FLAT_TOL)) if diff.size else 0.0,
    }
    if mismatch.any():
        ys, xs = np.nonzero(mismatch)
        stats["mismatch_pixels"] = [(int(y), int(x)) for y, x in zip(ys[:8], xs[:8])]  # (row from top, col)
    if diff.size:
        full = np.zeros(cov_a.shape)
        full[inner] = diff
        y, x = np.unravel_index(np.argmax(full), full.shape)
        stats["argmax"] = (int(y), int(x))
    return stats


def passes(stats: dict, shading: str) -> bool:
    if stats["coverage_mismatch_frac"] > MAX_COVERAGE_MISMATCH:
        return False
    if shading in ("flat", "flat_face"):
        return stats["frac_over_tol"] <= MAX_FLAT_FRACTION
    return stats["p999"] <= MAX_P999


def describe(stats: dict) -> str:
    s = (
        f"coverage mismatch {stats['coverage_mismatch']} px ({stats['coverage_mismatch_frac']:.4%}, "
        f"JAX {stats['covered_jax']}, GLSL {stats['covered_glsl']} of {stats['pixels']}); "
        f"eroded {stats['eroded']} px: p99.9 {stats['p999']:.3g}, max {stats['max']:.3g} at "
        f"{stats.get('argmax')}, over {FLAT_TOL:g}: {stats['frac_over_tol']:.4%}"
    )
    if "mismatch_pixels" in stats:
        s += f"; first mismatches (row, col): {stats['mismatch_pixels']}"
    return s


# -- the scenes ----------------------------------------------------------------


def _rot_x(deg):
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(deg):
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _affine(m3, t=(0, 0, 0)):
    m = np.eye(4)
    m[:3, :3] = m3
    m[:3, 3] = t
    return m.tolist()


def _camera(eye, target=(0, 0, 0), width=128, height=128, **kw):
    return {"eye": list(eye), "target": list(target), "up": [0, 1, 0], "width": width, "height": height, **kw}


_POINT = {"type": "point", "position": [2, 2, 3], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9], "L_s": [0.6, 0.6, 0.9]}


def write_two_spheres_obj(path: str) -> str:
    """An OBJ (v, vn, f v//vn) of two icospheres, one in front of the other."""
    from .._meshes import builtin_mesh

    v, f, n = builtin_mesh("icosphere", {"subdivisions": 2, "radius": 1.0})
    parts = [(v, n, f), (v * 0.5 + [0.7, 0.35, 1.1], n, f)]
    lines, base = ["# two icospheres (phongfit GL parity)"], 0
    for pv, pn, pf in parts:
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in pv]
        lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in pn]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in pf + base + 1]
        base += len(pv)
    with open(path, "w", encoding="ascii") as fh:
        fh.write("\n".join(lines) + "\n")
    return path


def parity_scene_dicts(tmp_dir: str) -> dict:
    """name -> (scene dict, base_dir, what it exercises). Writes an OBJ into tmp_dir."""
    obj = write_two_spheres_obj(os.path.join(tmp_dir, "two_spheres.obj"))
    scale = np.diag([1.4, 0.7, 1.0])
    return {
        "blob_rgb": (
            {
                "mesh": {"builtin": "blob", "subdivisions": 3, "seed": 0},
                "camera": _camera([0, 0, 4]),
                "lights": [_POINT],
                "material": {"rho_a": [1.0, 0.8, 0.6], "rho_d": [0.9, 0.6, 0.3], "rho_s": [0.5, 0.7, 1.0], "shininess": 10.0},
            },
            None,
            "blob, RGB rho",
        ),
        "icosphere_nonuniform": (
            {
                "mesh": {"builtin": "icosphere", "subdivisions": 3},
                "model": _affine(_rot_y(30) @ _rot_x(20) @ scale, (0.1, -0.1, 0)),
                "camera": _camera([0, 0, 4]),
                "lights": [_POINT],
                "material": {"rho_a": 1.0, "rho_d": 1.0, "rho_s": 1.0, "shininess": 25.0},
            },
            None,
            "icosphere, rotated, non-uniform scale (1.4, 0.7, 1)",
        ),
        "torus_two_lights": (
            {
                "mesh": {"builtin": "torus"},
                "model": _affine(_rot_x(55)),
                "camera": _camera([0.3, 0.6, 3.6], width=160, height=96),
                "lights": [
                    {
                        "type": "point",
                        "position": [1.5, 2.0, 2.0],
                        "L_a": [0.1, 0.05, 0.05],
                        "L_d": [1.6, 1.0, 0.6],
                        "L_s": [1.6, 1.6, 1.6],
                        "attenuation": [0.5, 0.2, 0.1],
                    },
                    {"type": "directional", "direction": [0.6, -0.3, -1.0], "L_a": [0.0, 0.05, 0.1], "L_d": [0.2, 0.4, 0.7], "L_s": [0.3, 0.3, 0.5]},
                ],
                "material": {"rho_a": [1.0, 1.0, 1.0], "rho_d": [0.8, 0.7, 0.6], "rho_s": 0.6, "shininess": 15.0},
            },
            None,
            "torus seen at an angle (self-occlusion), 160x96, attenuated point + directional light",
        ),
        "plane_near_clip": (
            {
                "mesh": {"builtin": "plane", "size": 20.0, "subdivisions": 4},
                "model": _affine(_rot_x(-90), (0, -0.6, 0)),
                "camera": _camera([0, 0, 3], [0, -0.4, 0], near=0.5, far=50.0),
                "lights": [{"type": "point", "position": [0.5, 1.5, 0.0], "L_a": [0.1, 0.1, 0.1], "L_d": [0.7, 0.7, 0.7], "L_s": [0.8, 0.8, 0.6], "attenuation": [1.0, 0.0, 0.05]}],
                "material": {"rho_a": 1.0, "rho_d": 0.8, "rho_s": 0.8, "shininess": 8.0},
            },
            None,
            "ground plane reaching behind the eye: triangles cross the near plane",
        ),
        "obj_two_spheres": (
            {
                "mesh": {"path": obj},
                "camera": _camera([0.5, 0.4, 4.5], [0.2, 0.1, 0]),
                "lights": [_POINT],
                "material": {"rho_a": 0.8, "rho_d": [0.3, 0.8, 0.4], "rho_s": 1.0, "shininess": 5.0},
                "specular_gate": True,
            },
            tmp_dir,
            "OBJ file, two spheres (occlusion), specular gate on",
        ),
        "uv_sphere_first_ss2": (
            {
                "mesh": {"builtin": "uv_sphere", "rings": 12, "segments": 24},
                "camera": _camera([0, 1.0, 3.5], width=64, height=64),
                "lights": [_POINT],
                "material": {"rho_a": 1.0, "rho_d": [0.7, 0.5, 0.9], "rho_s": 1.0, "shininess": 12.0},
                "provoking_vertex": "first",
                "supersample": 2,
                "background": [0.1, 0.2, 0.3],
            },
            None,
            "uv sphere, provoking vertex first, supersample 2, coloured background",
        ),
        "icosphere_ortho": (
            {
                "mesh": {"builtin": "icosphere", "subdivisions": 3},
                "model": _affine(_rot_y(-25) @ _rot_x(15) @ np.diag([1.2, 0.8, 1.0]), (0.1, 0.05, 0)),
                "camera": _camera([1.2, 0.9, 3.5], [0.05, 0.0, 0.0], width=112, height=88, projection="orthographic",
                                  height_world=2.4, near=0.5, far=20.0),
                "lights": [
                    _POINT,
                    {"type": "directional", "direction": [-0.5, -0.2, -1.0], "L_a": [0.05, 0.05, 0.0], "L_d": [0.3, 0.5, 0.2], "L_s": [0.5, 0.5, 0.5]},
                ],
                "material": {"rho_a": 1.0, "rho_d": [0.6, 0.8, 0.9], "rho_s": 0.8, "shininess": 30.0},
            },
            None,
            "icosphere, orthographic camera (glOrtho, e = the view direction), oblique, 112x88, point + directional light",
        ),
    }


def _smooth_texture(rng, h, w, c, low, high):
    """Seeded, smooth-ish texels in [low, high]: a few random sinusoids in u and v, so
    that bilinear filtering matters at every texel and neighbours are correlated."""
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    out = np.zeros((h, w, c))
    for k in range(c):
        for _ in range(3):
            fu, fv = rng.integers(1, 5, 2)
            out[..., k] += np.sin(2 * np.pi * (fu * u + fv * v) + rng.uniform(0, 2 * np.pi))
    out = (out - out.min()) / (out.max() - out.min())
    return low + (high - low) * out


def _bumps(rng, h, w, amplitude=0.35):
    """A tangent-space normal map of smooth bumps (unit texels, +z out)."""
    xy = _smooth_texture(rng, h, w, 2, -amplitude, amplitude)
    n = np.concatenate([xy, np.ones((h, w, 1))], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def textured_parity_scene_dicts(tmp_dir: str) -> dict:
    """name -> (scene dict, base_dir, what it exercises): textured materials and
    normal maps (inline texels, and one texture from a .npy file in tmp_dir)."""
    rng = np.random.default_rng(22)
    albedo = os.path.join(tmp_dir, "albedo.npy")
    np.save(albedo, _smooth_texture(rng, 48, 96, 3, 0.1, 0.9))
    tex = lambda a, **kw: {"texels": a.tolist(), **kw}  # noqa: E731
    return {
        "uv_sphere_textured": (
            {
                "mesh": {"builtin": "uv_sphere", "rings": 24, "segments": 48},
                "model": _affine(_rot_y(25) @ _rot_x(-15)),
                "camera": _camera([0.3, 0.8, 3.4]),
                "lights": [_POINT],
                "material": {
                    "rho_a": tex(_smooth_texture(rng, 8, 8, 1, 0.2, 1.0)),
                    "rho_d": {"texture": "albedo.npy"},
                    "rho_s": tex(_smooth_texture(rng, 16, 16, 3, 0.2, 1.0), wrap="clamp"),
                    "shininess": tex(_smooth_texture(rng, 12, 24, 1, 4.0, 40.0)),
                },
            },
            tmp_dir,
            "uv sphere, rotated: rho_a (grey), rho_d (a .npy file), rho_s (clamp) and shininess textures",
        ),
        "torus_normal_map": (
            {
                "mesh": {"builtin": "torus", "major_segments": 48, "minor_segments": 24,
                         "normal_map": tex(_bumps(rng, 32, 64))},
                "model": _affine(_rot_x(55) @ np.diag([1.2, 0.9, 1.0])),
                "camera": _camera([0.3, 0.6, 3.6], width=160, height=96),
                "lights": [
                    {"type": "point", "position": [1.5, 2.0, 2.0], "L_a": [0.1, 0.05, 0.05], "L_d": [1.6, 1.0, 0.6],
                     "L_s": [1.6, 1.6, 1.6], "attenuation": [0.5, 0.2, 0.1]},
                    {"type": "directional", "direction": [0.6, -0.3, -1.0], "L_a": [0.0, 0.05, 0.1], "L_d": [0.2, 0.4, 0.7], "L_s": [0.3, 0.3, 0.5]},
                ],
                "material": {"rho_a": 0.5, "rho_d": tex(_smooth_texture(rng, 16, 32, 3, 0.2, 0.9)), "rho_s": 0.6, "shininess": 15.0},
            },
            None,
            "torus, non-uniform scale: a normal map (tangent frames) and an rho_d texture, two lights",
        ),
        "plane_textured_ortho": (
            {
                "mesh": {"builtin": "plane", "size": 2.0, "subdivisions": 6, "normal_map": tex(_bumps(rng, 16, 16, 0.5), wrap="clamp")},
                "model": _affine(_rot_x(-35) @ _rot_y(20)),
                "camera": _camera([0.4, 0.6, 3.0], [0, 0, 0], width=112, height=88, projection="orthographic",
                                  height_world=2.6, near=0.5, far=20.0),
                "lights": [{"type": "point", "position": [0.5, 1.5, 1.5], "L_a": [0.1, 0.1, 0.1], "L_d": [0.7, 0.7, 0.7],
                            "L_s": [0.8, 0.8, 0.6], "attenuation": [1.0, 0.0, 0.05]}],
                "material": {"rho_a": 1.0, "rho_d": tex(_smooth_texture(rng, 24, 24, 3, 0.1, 0.9), wrap="clamp"),
                             "rho_s": tex(_smooth_texture(rng, 6, 6, 1, 0.3, 1.0)), "shininess": 20.0},
                "specular_gate": True,
            },
            None,
            "plane, orthographic, oblique: normal map and rho_d (clamp), grey rho_s, specular gate",
        ),
    }


def sphere_normals(h: int, w: int, bumps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit camera-space normals `(h, w, 3)` of a sphere filling most of an h x w
    orthographic view (optionally with a bump pattern of amplitude `bumps`, so the
    normals are not a sphere's), top row first, and its mask `(h, w)`; zero
    outside the mask."""
    j, i = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    r = 0.45 * min(h, w)
    x, y = (i - w / 2) / r, -(j - h / 2) / r
    mask = x * x + y * y < 0.96
    z = np.sqrt(np.maximum(1 - x * x - y * y, 0))
    n = np.stack([x + bumps * np.sin(7 * y), y + bumps * np.cos(5 * x), z], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(mask[..., None], n, 0.0), mask


def normal_map_parity_scene_dicts(tmp_dir: str) -> dict:
    """name -> (scene dict, base_dir, what it exercises): normal-map geometry (files
    in tmp_dir), with a per-pixel rho_d map (RGB from a file, grey inline) or none."""
    rng = np.random.default_rng(21)
    h, w = 72, 96
    normals, mask = sphere_normals(h, w, bumps=0.15)
    np.save(os.path.join(tmp_dir, "normals.npy"), normals)
    np.save(os.path.join(tmp_dir, "mask.npy"), mask)
    np.save(os.path.join(tmp_dir, "rho_d.npy"), _smooth_texture(rng, h, w, 3, 0.1, 0.9))
    np.save(os.path.join(tmp_dir, "rho_s.npy"), _smooth_texture(rng, h, w, 3, 0.2, 0.9))
    gloss = _smooth_texture(rng, h, w, 1, 4.0, 90.0)[..., 0]
    geometry = {"normal_map": {"path": "normals.npy", "mask": "mask.npy"}}
    ortho = lambda eye, target=(0, 0, 0): {"projection": "orthographic", "eye": list(eye), "target": list(target),  # noqa: E731
                                           "up": [0, 1, 0], "height_world": 2.0, "near": 0.1, "far": 10.0,
                                           "width": w, "height": h}
    return {
        "normal_map_rgb_map": (
            {
                **geometry,
                "camera": ortho([0, 0, 1]),
                "lights": [
                    {"type": "directional", "direction": [0.3, -0.4, -1.0], "L_a": [0.1, 0.1, 0.15],
                     "L_d": [0.9, 0.8, 0.7], "L_s": [0.8, 0.8, 0.8]},
                    {"type": "point", "position": [-1.0, 1.0, 1.5], "L_a": [0.05, 0.0, 0.0], "L_d": [0.5, 0.6, 0.9],
                     "L_s": [0.6, 0.6, 0.9], "attenuation": [1.0, 0.1, 0.2]},
                ],
                "material": {"rho_a": 0.4, "rho_d": {"path": "rho_d.npy"}, "rho_s": [0.5, 0.45, 0.4], "shininess": 30.0},
                "shading": "phong",
                "background": [0.1, 0.2, 0.3],
            },
            tmp_dir,
            "normal map, camera frame = world, an RGB rho_d map from a file, two lights (one attenuated)",
        ),
        "normal_map_grey_oblique": (
            {
                **geometry,
                "camera": ortho([1.0, 0.6, 2.0], [0.2, 0.0, 0.0]),
                "lights": [{"type": "point", "position": [1.5, 1.5, 2.5], "L_a": [0.2, 0.2, 0.2],
                            "L_d": [0.8, 0.8, 0.8], "L_s": [0.9, 0.9, 0.7]}],
                "material": {"rho_a": [0.3, 0.4, 0.5], "rho_d": _smooth_texture(rng, h, w, 1, 0.2, 1.0)[..., 0].tolist(),
                             "rho_s": 0.7, "shininess": 12.0},
                "shading": "phong",
                "specular_gate": True,
            },
            tmp_dir,
            "normal map seen obliquely (camera frame != world), a grey rho_d map inline, a point light, specular gate",
        ),
        "normal_map_lobe_maps": (
            {
                **geometry,
                "camera": ortho([0.4, 0.3, 2.0], [0.0, 0.1, 0.0]),
                "lights": [
                    {"type": "directional", "direction": [0.4, -0.3, -1.0], "L_a": [0.1, 0.1, 0.1],
                     "L_d": [0.6, 0.7, 0.8], "L_s": [1.0, 0.9, 0.8]},
                    {"type": "point", "position": [-1.5, 0.5, 2.0], "L_a": [0.0, 0.0, 0.0], "L_d": [0.4, 0.3, 0.2],
                     "L_s": [0.7, 0.7, 0.9]},
                ],
                "material": {"rho_a": 0.2, "rho_d": {"path": "rho_d.npy"}, "rho_s": {"path": "rho_s.npy"},
                             "shininess": gloss.tolist()},
                "shading": "phong",
            },
            tmp_dir,
            "normal map seen obliquely, rho_d and rho_s (RGB) maps from files, a shininess map (4 to 90) inline, two lights",
        ),
        "normal_map_uniform": (
            {
                **geometry,
                "camera": ortho([0, 0, 1]),
                "lights": [{"type": "directional", "direction": [-0.2, -0.5, -1.0], "L_a": [0.1, 0.1, 0.1],
                            "L_d": [0.7, 0.7, 0.7], "L_s": [0.9, 0.9, 0.9]}],
                "material": {"rho_a": 1.0, "rho_d": [0.6, 0.4, 0.3], "rho_s": 0.5, "shininess": 60.0},
                "shading": "phong",
            },
            tmp_dir,
            "normal map, a uniform material",
        ),
    }


def parity_scenes(tmp_dir: str) -> dict:
    """name -> (Scene, description)."""
    from .._scene_io import Scene

    return {name: (Scene.from_dict(d, base), text) for name, (d, base, text) in parity_scene_dicts(tmp_dir).items()}


def textured_parity_scenes(tmp_dir: str) -> dict:
    """name -> (Scene, description), textured."""
    from .._scene_io import Scene

    return {name: (Scene.from_dict(d, base), text) for name, (d, base, text) in textured_parity_scene_dicts(tmp_dir).items()}


def normal_map_parity_scenes(tmp_dir: str) -> dict:
    """name -> (Scene, description), normal-map geometry."""
    from .._scene_io import Scene

    return {name: (Scene.from_dict(d, base), text) for name, (d, base, text) in normal_map_parity_scene_dicts(tmp_dir).items()}
