r"""Tangent frames from texture coordinates, per vertex, after MikkTSpace.

A tangent-space normal map (docs/textures.md) gives its normal in the frame
$(t, b, n)$ of each surface point: $t$ the direction in which $u$ grows, $b$ the
one in which $v$ grows, $n$ the normal. MikkTSpace (Mikkelsen 2008; Blender's,
Unity's and glTF's tangent space) computes $t$ per corner as follows, and so
does `tangents`:

1. per triangle, the unnormalised $\partial p / \partial u$ and
   $\partial p / \partial v$ from its edges and UV edges, with the sign of the
   triangle's UV area (so that mirrored UVs keep a right-handed frame), each
   made unit;
2. per vertex, each face's vector projected into the plane of the vertex normal
   and made unit, weighted by the face's angle at the vertex (measured in that
   plane), summed and made unit;
3. the handedness $w = \pm 1$: the sign of the UV area of the faces (the
   renderer takes $b = w\,(n \times t)$, as Blender's and glTF's shaders do).

MikkTSpace works per corner and splits a vertex whose corners differ in UV
orientation (mirrored UVs meeting at a vertex) or lie on disconnected fans; here a
vertex is one frame, which is MikkTSpace's result wherever every corner of the
vertex has the same UV orientation and its faces are connected around it (the
builtins, and meshes whose UV seams are split vertices, as OBJ triples make
them). A vertex with mixed orientations takes the sign of the larger angle sum.
Degenerate UV triangles (zero UV area) contribute nothing; a vertex with no
usable face gets the tangent of the mesh's x axis projected into its normal
plane (or y, where x is parallel to the normal).
"""

import numpy as np
from jaxtyping import Float

from ._geometry import unit_rows_np


def tangents(mesh) -> Float[np.ndarray, "V 4"]:
    """Per-vertex tangents of a mesh with texture coordinates.

    **Arguments:** `mesh`: a `phongfit.Mesh` with `uv`.

    **Returns:** `(V, 4)` float64: the unit tangent $t$ (the direction of growing
    $u$, orthogonal to the vertex normal) and the handedness $w = \\pm 1$; the
    bitangent is $b = w\\,(n \\times t)$.

    Raises `SceneError` for a mesh without texture coordinates.
    """
    from ._scene import fail

    if mesh.uv is None:
        fail("mesh.uv", "tangents need texture coordinates: the mesh has no uv")
    p = np.asarray(mesh.positions, np.float64)
    n = np.asarray(mesh.normals, np.float64)
    uv = np.asarray(mesh.uv, np.float64)
    f = np.asarray(mesh.faces)
    # 1. per face: dp/du and dp/dv (eq. 18 and 19 of mikktspace.c), signed, unit
    p0, p1, p2 = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
    t0, t1, t2 = uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]]
    d1, d2 = p1 - p0, p2 - p0
    s1, s2 = t1 - t0, t2 - t0
    area = s1[:, 0] * s2[:, 1] - s1[:, 1] * s2[:, 0]  # twice the signed UV area
    sign = np.where(area > 0, 1.0, -1.0)
    t_face = unit_rows_np(sign[:, None] * (s2[:, 1:2] * d1 - s1[:, 1:2] * d2))
    usable = area != 0
    # 2. per corner: projected into the vertex normal's plane, weighted by the angle
    acc = np.zeros_like(p)
    orient = np.zeros(len(p))
    for k in range(3):
        v = f[:, k]
        nv = n[v]
        prev, nxt = p[f[:, (k + 2) % 3]], p[f[:, (k + 1) % 3]]
        e1 = _project(prev - p[v], nv)
        e2 = _project(nxt - p[v], nv)
        angle = np.arccos(np.clip(np.sum(e1 * e2, axis=1), -1.0, 1.0))
        w = np.where(usable, angle, 0.0)
        np.add.at(acc, v, w[:, None] * _project(t_face, nv))
        np.add.at(orient, v, w * sign)
    t = _project(acc, n)
    # vertices no usable face reaches: any tangent in the normal's plane
    lost = ~np.any(t != 0, axis=1)
    if lost.any():
        axis = np.where(np.abs(n[lost, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        t[lost] = _project(axis, n[lost])
    return np.concatenate([t, np.where(orient < 0, -1.0, 1.0)[:, None]], axis=1)


def tangents_traced(positions, normals, uv, faces):
    """`tangents` in JAX, for traced vertex positions, normals or uv (`jax.grad`
    through a normal-mapped mesh's geometry): the same frames (to rounding), with
    finite gradients everywhere. The corner angle is `atan2(|e1 x e2|, e1 . e2)`
    (`arccos` has an infinite derivative at 0 and pi); normalising is the safe one
    of `_numerics`. The handedness and the fallback tangent are piecewise
    constant (no gradient), as in any MikkTSpace implementation."""
    import jax.numpy as jnp

    from ._numerics import safe_normalize, sqrt_of_square

    p, n, uv, f = jnp.asarray(positions), jnp.asarray(normals), jnp.asarray(uv), jnp.asarray(faces)

    def project(v, nv):
        return safe_normalize(v - jnp.sum(v * nv, axis=-1, keepdims=True) * nv)

    p0, p1, p2 = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
    t0, t1, t2 = uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]]
    d1, d2 = p1 - p0, p2 - p0
    s1, s2 = t1 - t0, t2 - t0
    area = s1[:, 0] * s2[:, 1] - s1[:, 1] * s2[:, 0]
    sign = jnp.where(area > 0, 1.0, -1.0).astype(p.dtype)
    t_face = safe_normalize(sign[:, None] * (s2[:, 1:2] * d1 - s1[:, 1:2] * d2))
    usable = area != 0
    acc = jnp.zeros_like(p)
    orient = jnp.zeros(p.shape[0], p.dtype)
    for k in range(3):
        v = f[:, k]
        nv = n[v]
        e1 = project(p[f[:, (k + 2) % 3]] - p[v], nv)
        e2 = project(p[f[:, (k + 1) % 3]] - p[v], nv)
        cross = jnp.cross(e1, e2)
        c = jnp.sum(e1 * e2, axis=1)
        both = (jnp.sum(e1 * e1, axis=1) > 0) & (jnp.sum(e2 * e2, axis=1) > 0)
        # arccos(0) = pi / 2 where an edge projects to zero, as the host's clip(0)
        angle = jnp.where(both, jnp.arctan2(sqrt_of_square(jnp.sum(cross * cross, axis=1)), jnp.where(both, c, 1.0)),
                          jnp.pi / 2)
        w = jnp.where(usable, angle, 0.0)
        acc = acc.at[v].add(w[:, None] * project(t_face, nv))
        orient = orient.at[v].add(w * sign)
    t = project(acc, n)
    lost = ~jnp.any(t != 0, axis=1)
    axis = jnp.where(jnp.abs(n[:, 0:1]) < 0.9, jnp.asarray([1.0, 0.0, 0.0], p.dtype), jnp.asarray([0.0, 1.0, 0.0], p.dtype))
    t = jnp.where(lost[:, None], project(axis, n), t)
    return jnp.concatenate([t, jnp.where(orient < 0, -1.0, 1.0).astype(p.dtype)[:, None]], axis=1)


def _project(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """`v` minus its component along the unit `n`, made unit (zero stays zero)."""
    return unit_rows_np(v - np.sum(v * n, axis=1, keepdims=True) * n)


__all__ = ["tangents", "tangents_traced"]
