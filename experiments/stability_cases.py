"""The stiff and extreme cases of docs/stability.md (experiments/stability.py), and
the noisy sharp-highlight fit of tests/test_stability.py.

`cases()`: name -> (scene, length scale of its positions, for finite-difference
steps), from the sweep of issue 12: shininess 1e-3 to 1e7, grazing light, a
light on a vertex / at the eye / inside the mesh, scenes scaled by 1e-4 and 1e4,
near/far 1e-6/1e6, edge-on, zero-area and duplicated triangles, zero normals, the
eye 1e-3 from the surface. `mirror_cases()`: a plane whose mirror direction lands on
one pixel centre with 1 - x = 0.5 / s there, so that the specular lobe is sampled at
its peak even at s = 1e7. `noisy_highlight(seed)`: the s = 2000 blob with Gaussian
noise of 0.05 (the highlight covers one pixel above half its peak).
"""

import numpy as np

import phongfit as pf

N = 48  # resolution

LIGHT = {"type": "point", "position": [1.5, 1.0, 2.5], "L_a": [0.2, 0.2, 0.3],
         "L_d": [0.6, 0.5, 0.9], "L_s": [0.7, 0.6, 0.9], "attenuation": [1.0, 0.1, 0.02]}
CAM = {"eye": [0.3, 0.4, 3.5], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 45.0,
       "near": 0.1, "far": 20.0, "width": N, "height": N}
MAT = {"rho_a": 0.4, "rho_d": 0.6, "rho_s": 0.7, "shininess": 6.0}


def base(**ch):
    d = dict(mesh={"builtin": "icosphere", "subdivisions": 3}, camera=dict(CAM), lights=[dict(LIGHT)],
             material=dict(MAT))
    for k, v in ch.items():
        if k in ("camera", "material") and isinstance(v, dict):
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    return pf.default_scene(**d)


def with_mesh(scene, positions, normals, faces):
    mesh = pf.Mesh(np.asarray(positions, np.float64), np.asarray(faces, np.int32), np.asarray(normals, np.float64))
    return pf.Scene(**{**{k: getattr(scene, k) for k in scene.__dataclass_fields__}, "mesh": mesh})


def scaled(k):
    light = dict(LIGHT)
    light["position"] = [k * x for x in LIGHT["position"]]
    light["attenuation"] = [1.0, 0.1 / k, 0.02 / k**2]  # same attenuation at the scaled distance
    cam = dict(CAM, eye=[k * x for x in CAM["eye"]], near=0.1 * k, far=20.0 * k)
    sc = base(camera=cam, lights=[light])
    return with_mesh(sc, sc.mesh.positions * k, sc.mesh.normals, sc.mesh.faces), k


def cases():
    """name -> (scene, length scale of the positions)"""
    out = {}
    out["base_s6"] = (base(), 1.0)
    for s in (1e-3, 1.0, 1e3, 1e5, 1e7):
        out[f"s={s:g}"] = (base(material={"shininess": s}), 1.0)
    # Grazing: a plane (z = 0, facing +z), point light almost in the plane (elevation ~1e-3 rad),
    # seen from above at an angle.
    plane = {"builtin": "plane", "size": 2.0, "subdivisions": 8}
    cam_p = dict(CAM, eye=[0.0, -2.5, 2.5], target=[0, 0, 0], up=[0, 0, 1])
    out["grazing_point"] = (base(mesh=plane, camera=cam_p, lights=[dict(LIGHT, position=[4.0, 0.0, 0.004], attenuation=[1, 0, 0])]), 1.0)
    out["grazing_dir"] = (base(mesh=plane, camera=cam_p, lights=[{"type": "directional", "direction": [1.0, 0.0, -1e-3],
                           "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.5, 0.9], "L_s": [0.7, 0.6, 0.9]}]), 1.0)
    # Light exactly at a visible vertex (the one nearest the eye), attenuation [0, 0, 1].
    b = base()
    v = b.mesh.positions[np.argmin(np.linalg.norm(b.mesh.positions - np.array(CAM["eye"]), axis=1))]
    out["light_on_vertex"] = (base(lights=[dict(LIGHT, position=v.tolist(), attenuation=[0.0, 0.0, 1.0])]), 1.0)
    out["light_at_eye"] = (base(lights=[dict(LIGHT, position=list(CAM["eye"]))]), 1.0)
    for k in (1e-4, 1e4):
        sc, kk = scaled(k)
        out[f"scale={k:g}"] = (sc, kk)
    out["near1e-6_far1e6"] = (base(camera={"near": 1e-6, "far": 1e6}), 1.0)
    # Edge-on triangle: a triangle in the plane x = 0, which contains the eye (0, 0, 4); odd width so
    # that the centre column of pixel centres lies exactly on its projection; the sphere behind it.
    cam_e = dict(CAM, eye=[0.0, 0.0, 4.0], width=N + 1, height=N + 1)
    for name, ang in (("edge_on", 0.0), ("edge_on_1e-4", 1e-4)):
        sc = base(camera=cam_e)
        c, s_ = np.cos(ang), np.sin(ang)
        tri = np.array([[0, -0.6, 1.6], [0, 0.6, 1.6], [0, 0.0, 1.1]], float)
        # rotate about the y axis through (0, 0, 1.4) by ang
        rel = tri - [0, 0, 1.4]
        rot = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])
        tri = rel @ rot.T + [0, 0, 1.4]
        nrm = np.tile(rot @ [1.0, 0, 0], (3, 1))
        V = len(sc.mesh.positions)
        out[name] = (with_mesh(sc, np.vstack([sc.mesh.positions, tri]), np.vstack([sc.mesh.normals, nrm]),
                               np.vstack([sc.mesh.faces, [[V, V + 1, V + 2]]])), 1.0)
    # Degenerate triangles: every 5th face with two equal corners, plus 40 collinear slivers
    # (distinct vertices: an edge's end points and its midpoint), drawn first.
    b = base()
    p, n, f = b.mesh.positions.copy(), b.mesh.normals.copy(), b.mesh.faces.copy()
    f[::5, 2] = f[::5, 1]
    extra_p, extra_n, extra_f = [], [], []
    V = len(p)
    for i, (a, c_) in enumerate(b.mesh.faces[:40, :2]):
        extra_p.append((p[a] + p[c_]) / 2 * 1.0001)
        extra_n.append(n[a])
        extra_f.append([a, V + i, c_])
    out["zero_area"] = (with_mesh(b, np.vstack([p, extra_p]), np.vstack([n, extra_n]), np.vstack([extra_f, f])), 1.0)
    out["duplicated"] = (with_mesh(b, b.mesh.positions, b.mesh.normals,
                                   np.vstack([b.mesh.faces, b.mesh.faces, b.mesh.faces[:, ::-1]])), 1.0)
    n = b.mesh.normals.copy()
    n[::3] = 0
    out["zero_normals_1of3"] = (with_mesh(b, b.mesh.positions, n, b.mesh.faces), 1.0)
    out["zero_normals_all"] = (with_mesh(b, b.mesh.positions, 0 * n, b.mesh.faces), 1.0)
    # Camera 1e-3 from the surface, along the normal of the face nearest the default eye.
    P, F = b.mesh.positions, b.mesh.faces
    cen = P[F].mean(1)
    j = np.argmin(np.linalg.norm(cen - np.array(CAM["eye"]), axis=1))
    fn = np.cross(P[F[j, 1]] - P[F[j, 0]], P[F[j, 2]] - P[F[j, 0]])
    fn /= np.linalg.norm(fn)
    if fn @ cen[j] < 0:
        fn = -fn
    eye = cen[j] + 1e-3 * fn
    tgt = cen[j] - 0.5 * fn + 0.2 * np.cross(fn, [0, 1, 0])  # look obliquely at the surface
    out["eye_1e-3_from_surface"] = (base(camera={"eye": eye.tolist(), "target": tgt.tolist(), "near": 1e-4, "far": 10.0},
                                        lights=[dict(LIGHT, position=(eye + 0.05 * fn + [0.02, 0.01, 0]).tolist())]), 1e-3)
    out["light_inside_mesh"] = (base(lights=[dict(LIGHT, position=[0.05, -0.02, 0.03])]), 1.0)
    return out


def mirror_cases():
    """A plane seen head-on with the mirror direction landing on one pixel centre, the
    light offset so that 1 - x = 0.5 / s there: the lobe is sampled (peak x^s = e^-0.5)."""
    out = {}
    px = 2 * 3 * np.tan(np.deg2rad(22.5)) / N
    a = -0.5 * px
    E = np.array([a, a, 3.0])
    p = np.zeros(3)
    n = np.array([0, 0, 1.0])

    def x_of(eps):
        L = np.array([-a + eps, -a, 3.0])
        l = (p - L) / np.linalg.norm(p - L)
        r = l - 2 * (n @ l) * n
        e = (p - E) / np.linalg.norm(p - E)
        return -r @ e

    for s in (1e3, 1e5, 1e7):
        lo, hi = 0.0, 1.0
        for _ in range(200):
            mid = (lo + hi) / 2
            if 1 - x_of(mid) < 0.5 / s:
                lo = mid
            else:
                hi = mid
        L = [-a + lo, -a, 3.0]
        sc = base(mesh={"builtin": "plane", "size": 2.0, "subdivisions": 8},
                  camera=dict(CAM, eye=E.tolist(), target=[a, a, 0.0]),
                  lights=[dict(LIGHT, position=L, attenuation=[1, 0, 0])], material={"shininess": s})
        out[f"mirror_s={s:g}"] = (sc, 1.0)
    return out


#: The noisy sharp-highlight fit: a 64x64 blob with s = 2000.
NOISY_TRUTH = {"rho_a": 0.3, "rho_d": 0.7, "rho_s": 0.5, "shininess": 2000.0}
NOISY_SIGMA = 0.05


def noisy_scene():
    return pf.default_scene(camera={"width": 64, "height": 64})


def noisy_highlight(seed: int, clean=None):
    """`(scene, target, clean target)`: the blob at s = 2000 with N(0, 0.05) noise
    (numpy's default_rng(seed)) on RGB."""
    scene = noisy_scene()
    if clean is None:
        clean = np.array(pf.render(scene.replace(material=NOISY_TRUTH), dtype=np.float64))
    noisy = clean.copy()
    noisy[..., :3] += np.random.default_rng(seed).normal(0, NOISY_SIGMA, clean[..., :3].shape)
    return scene, noisy, clean
