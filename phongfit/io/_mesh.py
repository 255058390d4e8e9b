"""Mesh files: OBJ, PLY, OFF and STL, read as the file gives them.

- Vertices are not merged, except in STL (which has no shared vertices): its
  duplicate positions are merged first, in order of first appearance.
- OBJ: our own parser (trimesh's drops `vn`, and merges or splits vertices). A
  corner is a (v, vn) pair; each distinct pair is one vertex. The first pair met
  for a position keeps that position's index, further pairs are appended in the
  order they are met. Polygons are fan-triangulated as (0, i, i+1), and so are
  OFF's and PLY's.
- Normals: the file's (OBJ `vn`, PLY nx/ny/nz) when it has them, else None (the
  scene then computes area-weighted vertex normals). OBJ corners without a `vn`
  in a file that has some get the area-weighted normal of their position.
"""

import os

import numpy as np

from .._geometry import vertex_normals_np

__all__ = ["MeshFileError", "load_mesh_file"]

FORMATS = (".obj", ".ply", ".off", ".stl")


class MeshFileError(ValueError):
    """A mesh file is missing, unreadable, empty or malformed (one short line)."""


def load_mesh_file(path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a mesh file.

    **Arguments:**

    - `path`: an `.obj`, `.ply`, `.off` or `.stl` file.

    **Returns:**

    `(positions, faces, normals)`: `(V, 3)` float64, `(F, 3)` int32, and `(V, 3)`
    float64 or `None` when the file has no normals.

    Raises `MeshFileError` with a short message for a missing, unreadable, empty
    or unparseable file, and for faces whose indices are out of range.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise MeshFileError(f"unknown mesh format {ext or '(no extension)'!r} (expected one of: {', '.join(FORMATS)})")
    if not os.path.exists(path):
        raise MeshFileError("no such file")
    if not os.path.isfile(path):
        raise MeshFileError("not a file")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as err:
        raise MeshFileError(f"cannot read the file ({err.strerror or err})") from None
    if not data.strip():
        raise MeshFileError("the file is empty")
    try:
        if ext == ".obj":
            positions, faces, normals = _parse_obj(_text(data))
        elif ext == ".off":
            positions, faces, normals = _parse_off(_text(data))
        elif ext == ".ply":
            positions, faces, normals = _load_ply(path)
        else:
            positions, faces, normals = _load_stl(path)
    except MeshFileError:
        raise
    except Exception as err:  # noqa: BLE001 -- any parser failure is a bad file
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise MeshFileError(f"cannot parse the {ext[1:].upper()} file ({msg})") from None
    return _check(positions, faces, normals)


def _text(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _check(positions, faces, normals):
    positions = np.asarray(positions, np.float64).reshape(-1, 3)
    if len(positions) == 0:
        raise MeshFileError("the file has no vertices")
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshFileError("the file has no faces")
    if faces.min() < 0 or faces.max() >= len(positions):
        bad = int(faces.min() if faces.min() < 0 else faces.max())
        raise MeshFileError(f"a face index ({bad}) is out of range (the file has {len(positions)} vertices)")
    if not np.all(np.isfinite(positions)):
        raise MeshFileError("a vertex position is not finite")
    if normals is not None:
        normals = np.asarray(normals, np.float64).reshape(-1, 3)
        if normals.shape != positions.shape:
            raise MeshFileError(f"{len(normals)} normals for {len(positions)} vertices")
        if not np.all(np.isfinite(normals)):
            raise MeshFileError("a vertex normal is not finite")
    return positions, faces.astype(np.int32), normals


def _fan(polygon):
    """(0, i, i+1) for a polygon of n >= 3 corners."""
    return [(polygon[0], polygon[i], polygon[i + 1]) for i in range(1, len(polygon) - 1)]


# -- OBJ ---------------------------------------------------------------------


def _obj_index(token: str, count: int, lineno: int, what: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise MeshFileError(f"line {lineno}: bad {what} index {token!r}") from None
    if i == 0:
        raise MeshFileError(f"line {lineno}: {what} index 0 (OBJ indices start at 1)")
    j = i - 1 if i > 0 else count + i  # negative: relative to the end so far
    if not 0 <= j < count:
        raise MeshFileError(f"line {lineno}: {what} index {i} is out of range ({count} defined)")
    return j


def _parse_obj(text: str):
    v, vn, corners = [], [], []  # corners: per triangle, three (vi, ni or -1)
    lines = text.replace("\\\r\n", " ").replace("\\\n", " ").splitlines()
    for lineno, line in enumerate(lines, 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        tag = parts[0]
        if tag == "v":
            if len(parts) < 4:
                raise MeshFileError(f"line {lineno}: a vertex needs 3 coordinates")
            try:
                v.append([float(x) for x in parts[1:4]])
            except ValueError:
                raise MeshFileError(f"line {lineno}: bad vertex coordinates") from None
        elif tag == "vn":
            if len(parts) < 4:
                raise MeshFileError(f"line {lineno}: a normal needs 3 coordinates")
            try:
                vn.append([float(x) for x in parts[1:4]])
            except ValueError:
                raise MeshFileError(f"line {lineno}: bad normal coordinates") from None
        elif tag == "f":
            if len(parts) < 4:
                raise MeshFileError(f"line {lineno}: a face needs at least 3 corners")
            polygon = []
            for tok in parts[1:]:
                fields = tok.split("/")
                vi = _obj_index(fields[0], len(v), lineno, "vertex")
                ni = -1
                if len(fields) >= 3 and fields[2]:
                    ni = _obj_index(fields[2], len(vn), lineno, "normal")
                polygon.append((vi, ni))
            corners.extend(_fan(polygon))
        # vt, vp, o, g, s, usemtl, mtllib, l, p, ...: not needed for shading
    if not v:
        raise MeshFileError("the file has no vertices")
    if not corners:
        raise MeshFileError("the file has no faces")
    positions = np.asarray(v, np.float64)
    tri = np.asarray(corners, np.int64)  # (F, 3, 2)
    if not np.any(tri[..., 1] >= 0):
        return positions, tri[..., 0], None

    # One vertex per distinct (v, vn) pair: the first pair met for a position
    # keeps its slot, the others are appended in the order they are met.
    smooth = vertex_normals_np(positions, tri[..., 0].astype(np.int32))
    normals_in = np.asarray(vn, np.float64).reshape(-1, 3)
    slot_pair = {}  # vi -> the pair occupying slot vi
    index = {}  # pair -> vertex index
    extra = []  # appended pairs
    faces = np.empty(tri.shape[:2], np.int64)
    for f, face in enumerate(tri.tolist()):
        for k, (vi, ni) in enumerate(face):
            key = (vi, ni)
            j = index.get(key)
            if j is None:
                if vi not in slot_pair:
                    slot_pair[vi] = key
                    j = vi
                else:
                    j = len(v) + len(extra)
                    extra.append(key)
                index[key] = j
            faces[f, k] = j
    out_pos = np.concatenate([positions, positions[[vi for vi, _ in extra]].reshape(-1, 3)])
    out_n = np.concatenate([smooth, np.zeros((len(extra), 3))])
    for vi, key in slot_pair.items():
        if key[1] >= 0:
            out_n[vi] = normals_in[key[1]]
    for j, (vi, ni) in enumerate(extra, len(v)):
        out_n[j] = normals_in[ni] if ni >= 0 else smooth[vi]
    return out_pos, faces, out_n


# -- OFF ---------------------------------------------------------------------


def _parse_off(text: str):
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        raise MeshFileError("the file is empty")
    head = lines[0][0].upper()
    if not head.endswith("OFF"):
        raise MeshFileError("not an OFF file (no OFF header)")
    if head not in ("OFF", "COFF", "NOFF", "CNOFF"):
        raise MeshFileError(f"unsupported OFF variant {lines[0][0]!r}")
    has_normals = "N" in head
    counts = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[1:] if lines[0][1:] else lines[2:]
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise MeshFileError("bad vertex/face count line") from None
    if nv <= 0:
        raise MeshFileError("the file has no vertices")
    if nf <= 0:
        raise MeshFileError("the file has no faces")
    if len(body) < nv + nf:
        raise MeshFileError(f"the file ends before its {nv} vertices and {nf} faces")
    width = 6 if has_normals else 3
    try:
        block = np.asarray([[float(x) for x in ln[:width]] for ln in body[:nv]], np.float64)
    except ValueError:
        raise MeshFileError("bad vertex coordinates") from None
    if block.shape != (nv, width):
        raise MeshFileError(f"a vertex line has fewer than {width} numbers")
    faces = []
    for i, ln in enumerate(body[nv : nv + nf]):
        try:
            n = int(ln[0])
            polygon = [int(t) for t in ln[1 : 1 + n]]
        except ValueError:
            raise MeshFileError(f"bad face {i}") from None
        if n < 3 or len(polygon) != n:  # numbers after the corners: a face colour
            raise MeshFileError(f"bad face {i}")
        faces.extend(_fan(polygon))
    return block[:, :3], faces, block[:, 3:6] if has_normals else None


# -- PLY and STL (through trimesh's readers) ----------------------------------


def _load_ply(path):
    from trimesh.exchange.ply import load_ply

    try:
        with open(path, "rb") as f:
            kw = load_ply(f, fix_texture=False, skip_materials=True)
    except ValueError as err:
        if "unexpected length" not in str(err):
            raise
        # trimesh's binary reader takes every face list to be as long as the
        # first one: read polygons of mixed sizes ourselves
        return _read_binary_ply(path)
    if "vertices" not in kw:
        raise MeshFileError("the file has no vertices")
    positions = np.asarray(kw["vertices"], np.float64)
    normals = kw.get("vertex_normals")
    polygons = _ply_polygons(kw.get("metadata", {}).get("_ply_raw", {}))
    if polygons is not None:
        faces = [t for p in polygons for t in _fan(p)]
    else:
        faces = kw.get("faces")
        if faces is None:
            raise MeshFileError("the file has no faces")
    return positions, faces, normals


def _ply_polygons(elements):
    """The face lists as the file gives them (so that polygons are fanned as
    (0, i, i+1), in file order), or None where the layout is not recognised."""
    try:
        data = elements["face"]["data"]
        if isinstance(data, dict):
            for name in ("vertex_indices", "vertex_index"):
                if name in data:
                    arr = data[name]
                    break
            else:
                return None
        elif isinstance(data, np.ndarray) and data.dtype.names:
            names = [n for n in data.dtype.names if n in ("vertex_indices", "vertex_index")]
            name = names[0] if names else data.dtype.names[0]
            arr = data[name]
            if arr.dtype.names and "f1" in arr.dtype.names:
                arr = arr["f1"]
        else:
            return None
        polygons = [[int(i) for i in np.ravel(p)] for p in arr]
    except Exception:  # noqa: BLE001 -- fall back to trimesh's triangles
        return None
    if any(len(p) < 3 for p in polygons):
        raise MeshFileError("a face has fewer than 3 corners")
    return polygons


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _read_binary_ply(path):
    """A binary PLY whose face lists differ in length (read element by element)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header")
    if end < 0:
        raise MeshFileError("no end_header in the PLY header")
    body = data.index(b"\n", end) + 1
    order = None
    elements = []  # (name, count, [(prop, dtype or (count dtype, item dtype))])
    for line in data[:end].decode("ascii", "replace").splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(w[1])
        elif w[0] == "element":
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements:
            if w[1] == "list":
                elements[-1][2].append((w[4], (_PLY_TYPES[w[2]], _PLY_TYPES[w[3]])))
            else:
                elements[-1][2].append((w[2], _PLY_TYPES[w[1]]))
    if order is None:
        raise MeshFileError("not a binary PLY file")
    pos, out = body, {}
    for name, count, props in elements:
        if all(isinstance(t, str) for _, t in props):
            dt = np.dtype([(p, order + t) for p, t in props])
            out[name] = np.frombuffer(data, dt, count, pos)
            pos += count * dt.itemsize
            continue
        rows = []
        for _ in range(count):
            row = {}
            for p, t in props:
                if isinstance(t, str):
                    row[p] = np.frombuffer(data, order + t, 1, pos)[0]
                    pos += np.dtype(t).itemsize
                else:
                    n = int(np.frombuffer(data, order + t[0], 1, pos)[0])
                    pos += np.dtype(t[0]).itemsize
                    row[p] = np.frombuffer(data, order + t[1], n, pos)
                    pos += n * np.dtype(t[1]).itemsize
            rows.append(row)
        out[name] = rows
    if "vertex" not in out or "face" not in out:
        raise MeshFileError("the file has no vertex or face element")
    v = out["vertex"]
    positions = np.stack([v[k] for k in "xyz"], axis=1)
    names = v.dtype.names
    normals = np.stack([v[k] for k in ("nx", "ny", "nz")], axis=1) if {"nx", "ny", "nz"} <= set(names) else None
    key = next((k for k in ("vertex_indices", "vertex_index") if out["face"] and k in out["face"][0]), None)
    if key is None:
        raise MeshFileError("the face element has no vertex_indices list")
    polygons = [[int(i) for i in row[key]] for row in out["face"]]
    if any(len(p) < 3 for p in polygons):
        raise MeshFileError("a face has fewer than 3 corners")
    return positions, [t for p in polygons for t in _fan(p)], normals


def _load_stl(path):
    from trimesh.exchange.stl import load_stl

    with open(path, "rb") as f:
        kw = load_stl(f)
    corners = np.asarray(kw["vertices"], np.float64).reshape(-1, 3)
    faces = np.asarray(kw["faces"], np.int64).reshape(-1, 3)
    if len(corners) == 0 or len(faces) == 0:
        raise MeshFileError("the file has no triangles")
    # merge exactly equal positions, keeping the order of first appearance
    _, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    positions = corners[first[order]]
    return positions, rank[inverse.ravel()][faces], None
