"""World and clip space, with OpenGL's conventions (right-handed world, gluLookAt,
gluPerspective or glOrtho, clip space with w = -z_view for perspective).

The formulas are written once; `xp` is `jax.numpy` (differentiable, the renderer)
or `numpy` (the host side of the GLSL reference and the Mitsuba bridge).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._cache import Program
from ._numerics import normalize, stack, unstack
from ._typing import Leaf


class Geometry(eqx.Module):
    """World-space positions and unit normals, and clip-space positions, per vertex."""

    pos_world: Float[Array, "V 3"]
    n_world: Float[Array, "V 3"]
    pos_clip: Float[Array, "V 4"]


def world_positions(model: Float[Leaf, "4 4"], positions: Float[Leaf, "V 3"], xp=jnp) -> Float[Leaf, "V 3"]:
    """`M @ [p, 1]` for every vertex."""
    return positions @ model[:3, :3].T + model[:3, 3]


def _inverse3(m):
    """The inverse of a 3x3 matrix by its cofactors (no LAPACK call in the program:
    a stored program that calls LAPACK needs it loaded first, 0.08 s)."""
    c0, c1, c2 = m[:, 0], m[:, 1], m[:, 2]
    rows = jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)])
    return rows / jnp.dot(c0, rows[0])


def world_normals(model: Float[Leaf, "4 4"], normals: Float[Leaf, "V 3"], xp=jnp) -> Float[Leaf, "V 3"]:
    """Normals through the inverse transpose of the model's 3x3, made unit."""
    n = normals @ (np.linalg.inv(model[:3, :3]) if xp is np else _inverse3(model[:3, :3]))
    if xp is np:
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        return np.where(norm > 0, n / np.where(norm > 0, norm, 1), 0.0)
    return stack(normalize(unstack(n))[0])


def to_clip(vp: Float[Array, "4 4"], pos_world: Float[Array, "V 3"]) -> Float[Array, "V 4"]:
    return pos_world @ vp[:, :3].T + vp[:, 3]


def face_normals(pos: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "F 3"]:
    """Unit geometric normals (counter-clockwise winding), 0 for zero-area faces."""
    a, b, c = pos[faces[:, 0]], pos[faces[:, 1]], pos[faces[:, 2]]
    return stack(normalize(unstack(jnp.cross(b - a, c - a)))[0])


def vertex_normals_np(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The normalised sum of the area-weighted normals of the faces around each
    vertex (used when a mesh has none)."""
    a, b, c = (positions[faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)  # length = 2 * area: area weighting for free
    vn = np.zeros_like(positions)
    for i in range(3):
        np.add.at(vn, faces[:, i], fn)
    return unit_rows_np(vn)


def unit_rows_np(v: np.ndarray) -> np.ndarray:
    """Each row made unit; zero rows stay zero."""
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(norm > 0, v / np.where(norm > 0, norm, 1), 0.0)


def transform_mesh(model, positions, normals, camera) -> Geometry:
    """World positions and normals, and clip positions, of a mesh's vertices."""
    pos_world = world_positions(model, positions)
    n_world = world_normals(model, normals)
    return Geometry(pos_world, n_world, to_clip(camera.view_projection(), pos_world))


# One compiled program (kept by the persistent cache), not an eager program per op.
_transform_jit = Program(transform_mesh, jitted=eqx.filter_jit(transform_mesh))


def transform(scene) -> Geometry:
    """Model and view-projection transforms of the scene's mesh (JAX)."""
    mesh = scene.mesh
    return _transform_jit(scene.model, jnp.asarray(mesh.positions), jnp.asarray(mesh.normals), scene.camera)


def world_mesh_np(scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-space positions, unit normals and faces on the host (float64 numpy), as
    `transform` computes them."""
    m = np.asarray(scene.model, np.float64)
    p = world_positions(m, np.asarray(scene.mesh.positions, np.float64), np)
    n = world_normals(m, np.asarray(scene.mesh.normals, np.float64), np)
    return p, n, np.asarray(scene.mesh.faces)


def view_projection_np(camera) -> np.ndarray:
    """The camera's view-projection matrix on the host (float64 numpy)."""
    return np.asarray(camera.view_projection(np), np.float64)


__all__ = ["Geometry", "transform", "world_positions", "world_normals", "to_clip", "face_normals"]
