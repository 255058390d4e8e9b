"""Built-in meshes: icosphere, uv_sphere, blob (the seed's blob), torus, plane.

Each builder returns `(positions (V, 3) float64, faces (F, 3) int32, normals)`,
with counter-clockwise (outward-facing) triangles and analytic unit normals
where the surface has them.
"""

import functools
import io
import os

import numpy as np

# trimesh's icosahedron (trimesh/resources/creation.json), the start of its icosphere
_ICOSAHEDRON_V = (
    (-0.5257311121191336, 0.85065080835204, 0.0), (0.5257311121191336, 0.85065080835204, 0.0),
    (-0.5257311121191336, -0.85065080835204, 0.0), (0.5257311121191336, -0.85065080835204, 0.0),
    (0.0, -0.5257311121191336, 0.85065080835204), (0.0, 0.5257311121191336, 0.85065080835204),
    (0.0, -0.5257311121191336, -0.85065080835204), (0.0, 0.5257311121191336, -0.85065080835204),
    (0.85065080835204, 0.0, -0.5257311121191336), (0.85065080835204, 0.0, 0.5257311121191336),
    (-0.85065080835204, 0.0, -0.5257311121191336), (-0.85065080835204, 0.0, 0.5257311121191336),
)
_ICOSAHEDRON_F = (
    (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
    (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
)


def _to_radius(v: np.ndarray, radius: float) -> None:
    scalar = np.sqrt(np.dot(v**2, [1, 1, 1]))
    unit = v / scalar.reshape((-1, 1))
    v += unit * (radius - scalar).reshape((-1, 1))


def icosphere_arrays(subdivisions: int, radius: float = 1.0):
    """`(positions (V, 3) float64, faces (F, 3) int64)` of trimesh's
    `creation.icosphere(subdivisions, radius)`, to the bit and in its order
    (tests/test_lean.py compares them), without trimesh: each step splits every
    edge at its midpoint (one new vertex per edge, the edges ordered as trimesh's
    row hash orders them: by the larger index, then the smaller), makes four
    faces of each, and moves every vertex onto the sphere."""
    v = np.array(_ICOSAHEDRON_V, np.float64)
    f = np.array(_ICOSAHEDRON_F, np.int64)
    for _ in range(subdivisions):
        edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape((-1, 2)), axis=1)
        _, unique, inverse = np.unique((edges[:, 1] << 32) | edges[:, 0], return_index=True, return_inverse=True)
        mid = v[edges[unique]].mean(axis=1)
        m = inverse.reshape((-1, 3)) + len(v)
        f = np.column_stack(
            [f[:, 0], m[:, 0], m[:, 2], m[:, 0], f[:, 1], m[:, 1], m[:, 2], m[:, 1], f[:, 2], m[:, 0], m[:, 1], m[:, 2]]
        ).reshape((-1, 3))
        v = np.vstack((v, mid))
        _to_radius(v, radius)
    if subdivisions <= 0:
        _to_radius(v, radius)
    return v, f


def _icosphere(subdivisions: int = 3, radius: float = 1.0):
    v, faces = icosphere_arrays(subdivisions, 1.0)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * radius, faces.astype(np.int32), v.copy()


def _uv_sphere(rings: int = 16, segments: int = 32, radius: float = 1.0):
    theta = np.linspace(0, np.pi, rings + 1)  # from +y (north) to -y
    phi = np.linspace(0, 2 * np.pi, segments + 1)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    n = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1)
    n = n.reshape(-1, 3)
    idx = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    # Per quad (i, j): (a, c, b) except on the top ring, (b, c, d) except on the
    # bottom ring; quads in raster order, the first triangle of a quad first.
    upper = np.stack([a, c, b], -1)
    lower = np.stack([b, c, d], -1)
    keep_upper = np.broadcast_to((np.arange(rings) != 0)[:, None], (rings, segments))
    keep_lower = np.broadcast_to((np.arange(rings) != rings - 1)[:, None], (rings, segments))
    tris = np.stack([upper, lower], 2).reshape(-1, 3)
    keep = np.stack([keep_upper, keep_lower], 2).reshape(-1)
    return n * radius, tris[keep].astype(np.int32), n.copy()


def _blob(subdivisions: int = 4, seed: int = 0, amplitude: float = 0.2, octaves: int = 3):
    """A smooth, seeded, noise-displaced unit sphere: r(u) = 1 + amplitude * f(u),
    with f a sum of random smooth (trigonometric) waves over the unit sphere."""
    u, faces = icosphere_arrays(subdivisions, 1.0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    f = np.zeros(len(u))
    for k in range(octaves):
        freq = 1.5 * 2.0**k
        for _ in range(4):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            f += np.cos(freq * (u @ d) + rng.uniform(0, 2 * np.pi)) / 2.0**k / 4
    r = 1.0 + amplitude * f
    v = u * r[:, None]
    return v, faces.astype(np.int32), None  # normals: area-weighted, from the displaced surface


def _torus(
    major_radius: float = 1.0,
    minor_radius: float = 0.4,
    major_segments: int = 48,
    minor_segments: int = 24,
):
    u = np.linspace(0, 2 * np.pi, major_segments, endpoint=False)
    w = np.linspace(0, 2 * np.pi, minor_segments, endpoint=False)
    uu, ww = np.meshgrid(u, w, indexing="ij")
    centre = np.stack([np.cos(uu), np.zeros_like(uu), np.sin(uu)], -1) * major_radius
    n = np.stack([np.cos(ww) * np.cos(uu), np.sin(ww), np.cos(ww) * np.sin(uu)], -1)
    v = (centre + minor_radius * n).reshape(-1, 3)
    n = n.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(major_segments), np.arange(minor_segments), indexing="ij")
    i1, j1 = (i + 1) % major_segments, (j + 1) % minor_segments
    a = i * minor_segments + j
    b = i1 * minor_segments + j
    c = i * minor_segments + j1
    d = i1 * minor_segments + j1
    faces = np.concatenate(
        [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    )
    return v, faces.astype(np.int32), n


def _plane(size: float = 2.0, subdivisions: int = 1):
    """A square in the z = 0 plane, facing +z, split into 2 * subdivisions^2 triangles."""
    t = np.linspace(-size / 2, size / 2, subdivisions + 1)
    x, y = np.meshgrid(t, t, indexing="xy")
    v = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)
    idx = np.arange((subdivisions + 1) ** 2).reshape(subdivisions + 1, subdivisions + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    return v, faces.astype(np.int32), n


#: name -> (builder, {parameter: (type, default, lower bound, upper bound)})
BUILTINS = {
    "icosphere": (_icosphere, {"subdivisions": (int, 3, 0, 9), "radius": (float, 1.0, 0.0, None)}),
    "uv_sphere": (
        _uv_sphere,
        {"rings": (int, 16, 2, 4096), "segments": (int, 32, 3, 4096), "radius": (float, 1.0, 0.0, None)},
    ),
    "blob": (
        _blob,
        {
            "subdivisions": (int, 4, 0, 9),
            "seed": (int, 0, 0, 2**63 - 1),
            "amplitude": (float, 0.2, 0.0, None),
            "octaves": (int, 3, 1, 16),
        },
    ),
    "torus": (
        _torus,
        {
            "major_radius": (float, 1.0, 0.0, None),
            "minor_radius": (float, 0.4, 0.0, None),
            "major_segments": (int, 48, 3, 4096),
            "minor_segments": (int, 24, 3, 4096),
        },
    ),
    "plane": (_plane, {"size": (float, 2.0, 0.0, None), "subdivisions": (int, 1, 1, 2048)}),
}


def builtin_face_count(name: str, params: dict) -> int:
    """The number of triangles `builtin_mesh(name, params)` makes, without making them."""
    p = params
    if name in ("icosphere", "blob"):
        return 20 * 4 ** p["subdivisions"]
    if name == "uv_sphere":
        return 2 * p["rings"] * p["segments"] - 2 * p["segments"]
    if name == "torus":
        return 2 * p["major_segments"] * p["minor_segments"]
    return 2 * p["subdivisions"] ** 2


def builtin_mesh(name: str, params: dict):
    """`(positions, faces, normals or None)` of a built-in mesh (parameters as
    validated against `BUILTINS`), read-only: made once per name and parameters
    in a process (scene files of one catalogue often share their mesh).

    The icosphere and the blob (trimesh's icosphere, rebuilt here with numpy:
    `icosphere_arrays`) take tens of milliseconds at the sizes scenes use; their
    arrays are kept in the persistent cache's folder (`meshes/`, keyed by the name,
    the parameters and `_BUILDER`), so that a later process reads them back instead.
    """
    return _builtin_mesh(name, tuple(sorted(params.items())))


@functools.lru_cache(maxsize=16)
def _builtin_mesh(name: str, items: tuple):
    out = tuple(None if a is None else np.array(a) for a in _build(name, dict(items)))
    for a in out:
        if a is not None:
            a.flags.writeable = False
    return out


def _build(name: str, params: dict):
    builder, _ = BUILTINS[name]
    if name not in ("icosphere", "blob"):
        return builder(**params)
    path, key = _cache_path(name, params)
    if path is not None and os.path.isfile(path):
        try:
            from ._cache import read_entry

            payload, _ = read_entry(path, "mesh", key)  # checked: kind, versions, digest
            with np.load(io.BytesIO(payload), allow_pickle=False) as z:
                normals = z["normals"] if z["normals"].size else None
                return z["positions"], z["faces"], normals
        except Exception:  # noqa: BLE001 -- a damaged or foreign entry is rebuilt
            pass
    positions, faces, normals = builder(**params)
    if path is not None:
        _store(path, key, positions, faces, normals)
    return positions, faces, normals


#: The version of the icosphere builder in the cache's keys (was trimesh's version).
_BUILDER = "numpy-icosphere-1"


def _cache_path(name: str, params: dict) -> tuple[str | None, str]:
    import hashlib
    import json

    from ._cache import cache_dir

    folder = cache_dir()
    if folder is None:
        return None, ""
    key = json.dumps([name, params, _BUILDER, 2], sort_keys=True)
    return os.path.join(folder, "meshes", hashlib.blake2b(key.encode(), digest_size=16).hexdigest() + ".npz"), key


def _store(path: str, key: str, positions, faces, normals) -> None:
    from ._cache import write_entry

    buffer = io.BytesIO()
    np.savez(buffer, positions=positions, faces=faces, normals=np.zeros(0) if normals is None else normals)
    try:
        write_entry(path, "mesh", key, buffer.getvalue())
    except OSError:
        pass  # a read-only cache: build again next time
