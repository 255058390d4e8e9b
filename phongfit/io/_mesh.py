"""Mesh files (OBJ, PLY, OFF, STL) through trimesh. (Minimal version; see issue 3.)"""

import os

import numpy as np


class MeshFileError(ValueError):
    pass


def load_mesh_file(path):
    """Return `(positions, faces, normals or None)` as the file gives them."""
    import trimesh

    if not os.path.isfile(path):
        raise MeshFileError("no such file")
    m = trimesh.load(path, force="mesh", process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32), None
