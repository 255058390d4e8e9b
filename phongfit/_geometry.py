"""Camera, transforms and normals, with OpenGL's conventions (right-handed world,
gluLookAt, gluPerspective, clip space with w = -z_view)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._misc import safe_normalize


class Camera(eqx.Module):
    """gluLookAt(eye, target, up) + gluPerspective(fov_y, width / height, near, far)."""

    eye: Float[Array, "3"]
    target: Float[Array, "3"]
    up: Float[Array, "3"]
    fov_y: Float[Array, ""]
    near: Float[Array, ""]
    far: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)


def look_at(eye, target, up) -> Float[Array, "4 4"]:
    """The view matrix of gluLookAt."""
    f = safe_normalize(target - eye)
    s = safe_normalize(jnp.cross(f, up))
    u = jnp.cross(s, f)
    rot = jnp.stack([s, u, -f])
    t = -rot @ eye
    top = jnp.concatenate([rot, t[:, None]], axis=1)
    bottom = jnp.zeros((1, 4), rot.dtype).at[0, 3].set(1)
    return jnp.concatenate([top, bottom], axis=0)


def perspective(fov_y, aspect, near, far) -> Float[Array, "4 4"]:
    """The projection matrix of gluPerspective (fov_y in degrees)."""
    f = 1 / jnp.tan(jnp.deg2rad(fov_y) / 2)
    z = jnp.zeros_like(f)
    one = jnp.ones_like(f)
    return jnp.stack(
        [
            jnp.stack([f / aspect, z, z, z]),
            jnp.stack([z, f, z, z]),
            jnp.stack([z, z, (far + near) / (near - far), 2 * far * near / (near - far)]),
            jnp.stack([z, z, -one, z]),
        ]
    )


def view_projection(camera: Camera) -> Float[Array, "4 4"]:
    aspect = camera.width / camera.height
    return perspective(camera.fov_y, aspect, camera.near, camera.far) @ look_at(
        camera.eye, camera.target, camera.up
    )


def world_positions(model, positions) -> Float[Array, "V 3"]:
    return positions @ model[:3, :3].T + model[:3, 3]


def world_normals(model, normals) -> Float[Array, "V 3"]:
    """Normals through the inverse transpose of the model's 3x3, made unit."""
    normal_matrix = jnp.linalg.inv(model[:3, :3]).T
    return safe_normalize(normals @ normal_matrix.T)


def to_clip(vp: Float[Array, "4 4"], pos_world: Float[Array, "V 3"]) -> Float[Array, "V 4"]:
    return pos_world @ vp[:, :3].T + vp[:, 3]


def face_normals(pos: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "F 3"]:
    """Unit geometric normals (counter-clockwise winding), 0 for zero-area faces."""
    a, b, c = pos[faces[:, 0]], pos[faces[:, 1]], pos[faces[:, 2]]
    return safe_normalize(jnp.cross(b - a, c - a))


def vertex_normals_np(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The normalised sum of the area-weighted normals of the faces around each
    vertex (host side, used when a mesh file stores none)."""
    a, b, c = (positions[faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)  # length = 2 * area: area weighting for free
    vn = np.zeros_like(positions)
    for i in range(3):
        np.add.at(vn, faces[:, i], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(norm > 0, vn / np.where(norm > 0, norm, 1), 0.0)
