"""Mesh files: OBJ, PLY, OFF and STL, read as the file gives them.

- Vertices are not merged, except in STL (which has no shared vertices): its
  duplicate positions are merged first, in order of first appearance.
- Normals: the file's (OBJ `vn`, PLY nx/ny/nz, NOFF) when it has them, else
  None (the scene then computes area-weighted vertex normals). OBJ corners
  without a `vn` in a file that has some get the area-weighted normal of their
  position.
- Polygons are fan-triangulated as (0, i, i+1), in file order.

Readers:

- PLY: trimesh's reader (vectorised; it keeps the vertex records and nx/ny/nz
  as stored when called directly, without `trimesh.load`'s processing). Binary
  files whose face lists differ in length, which trimesh's binary reader
  refuses, are read with plyfile. plyfile's header parser checks the header
  first, and the counts it gives are checked against the file's size, so a
  header that claims a billion vertices is refused at once.
- PLY and STL need the `mesh` extra (`pip install 'phongfit[mesh]'`: trimesh,
  plyfile); OBJ and OFF need nothing beyond the core install.
- STL: trimesh's reader, after checking a binary file's size against the
  triangle count its header claims (84 + 50 n bytes).
- OBJ and OFF: our own parsers, vectorised with numpy (see `_parse_obj` and
  `_parse_off` for why no library reader keeps what the contract needs).

Every path is read through `phongfit._files.read_input` (regular files only,
size cap). Errors are one line that begins with the file's path.
"""

import io
import os
import re
import struct
import warnings

import numpy as np
from jaxtyping import Float64, Int32

from .._errors import PhongfitError
from .._files import InputFileError, read_input
from .._geometry import vertex_normals_np

__all__ = ["MeshFileError", "load_mesh_file"]

FORMATS = (".obj", ".ply", ".off", ".stl")

#: The most vertices or faces a mesh file may hold (face indices are int32).
MAX_ELEMENTS = (1 << 31) - 1


class MeshFileError(PhongfitError, ValueError):
    """A mesh file is missing, unreadable, empty or malformed: one line that
    begins with the file's path (`path`); `reason` is the rest of the line."""

    def __init__(self, path, reason=None):
        super().__init__(path if reason is None else f"{path}: {reason}")
        self.path, self.reason = (None, path) if reason is None else (path, reason)


def load_mesh_file(path) -> tuple[Float64[np.ndarray, "V 3"], Int32[np.ndarray, "F 3"], Float64[np.ndarray, "V 3"] | None]:
    """Read a mesh file.

    **Arguments:**

    - `path`: an `.obj`, `.ply`, `.off` or `.stl` file.

    **Returns:**

    `(positions, faces, normals)`: `(V, 3)` float64, `(F, 3)` int32, and `(V, 3)`
    float64 or `None` when the file has no normals.

    Raises `MeshFileError` with one line that begins with the path, for a
    missing, unreadable, oversized, empty or unparseable file, a header whose
    counts the file cannot hold, and faces whose indices are out of range.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise MeshFileError(path, f"unknown mesh format {ext or '(no extension)'!r} (expected one of: {', '.join(FORMATS)})")
    if not os.path.lexists(path):
        raise MeshFileError(path, "no such file")
    try:
        data = read_input(path, "mesh")
    except InputFileError as err:
        raise MeshFileError(path, str(err).removeprefix(f"{path}: ")) from None
    if not data.strip():
        raise MeshFileError(path, "the file is empty")
    if ext in (".ply", ".stl"):  # trimesh's readers (and plyfile's header parser for PLY)
        from .._optional import check

        for module in ("trimesh", "plyfile") if ext == ".ply" else ("trimesh",):
            check(module, f"{path}: reading {ext[1:].upper()} files", "mesh")
    try:
        if ext == ".obj":
            positions, faces, normals = _parse_obj(path, data)
        elif ext == ".off":
            positions, faces, normals = _parse_off(path, _text(data))
        elif ext == ".ply":
            positions, faces, normals = _load_ply(path, data)
        else:
            positions, faces, normals = _load_stl(path, data)
    except MeshFileError:
        raise
    except Exception as err:  # noqa: BLE001 -- any parser failure is a bad file
        lines = str(err).strip().splitlines()
        raise MeshFileError(path, f"cannot parse the {ext[1:].upper()} file ({lines[0] if lines else type(err).__name__})") from None
    return _check(path, positions, faces, normals)


def _text(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _check(path, positions, faces, normals):
    positions = np.asarray(positions, np.float64).reshape(-1, 3)
    if len(positions) == 0:
        raise MeshFileError(path, "the file has no vertices")
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshFileError(path, "the file has no faces")
    if len(positions) > MAX_ELEMENTS or len(faces) > MAX_ELEMENTS:
        raise MeshFileError(path, f"more than {MAX_ELEMENTS} vertices or faces")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= len(positions):
        raise MeshFileError(path, f"a face index ({lo if lo < 0 else hi}) is out of range (the file has {len(positions)} vertices)")
    if not np.all(np.isfinite(positions)):
        raise MeshFileError(path, "a vertex position is not finite")
    if normals is not None:
        normals = np.asarray(normals, np.float64).reshape(-1, 3)
        if normals.shape != positions.shape:
            raise MeshFileError(path, f"{len(normals)} normals for {len(positions)} vertices")
        if not np.all(np.isfinite(normals)):
            raise MeshFileError(path, "a vertex normal is not finite")
    return positions, faces.astype(np.int32), normals


def _fan(counts, flat) -> np.ndarray:
    """Fan-triangulate polygons given as corner counts and their corners, one
    after the other: polygon (c0, ..., c{n-1}) -> (c0, ci, c{i+1}), i = 1..n-2.

    **Returns:** `(T, 3)` corners (of `flat`'s dtype), T = sum(n - 2).
    """
    counts = np.asarray(counts, np.int64)
    flat = np.asarray(flat)
    ntri = counts - 2
    starts = np.cumsum(counts) - counts
    first = np.repeat(starts, ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    return np.stack([flat[first], flat[first + k], flat[first + k + 1]], axis=1)


# -- OBJ ---------------------------------------------------------------------

_SPACE = np.zeros(256, bool)
_SPACE[[9, 10, 11, 12, 13, 32]] = True


def _numbers(text: bytes, dtype) -> np.ndarray:
    """The whitespace-separated numbers of `text`; ValueError at the first that
    is not one (numpy's C parser, which only warns at a bad token)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except DeprecationWarning as err:
            raise ValueError(str(err)) from None


def _first_bad_line(path, data, starts, ends, lines, what, parse):
    """The one-line error for the first of `lines` whose numbers do not parse."""
    for i in lines:
        fields = data[starts[i] : ends[i]].split()[1:]
        try:
            parse(fields)
        except (ValueError, OverflowError, IndexError):
            return MeshFileError(path, f"line {i + 1}: bad {what}")
    return MeshFileError(path, f"bad {what}")


def _obj_rows(path, data, buf, starts, ends, kind, counts, k, what):
    """The first three numbers of every line of kind `k` (`v` may add w or a
    colour) -> (N, 3) float64."""
    lines = np.flatnonzero(kind == k)
    n = counts[lines]
    if not len(lines):
        return np.zeros((0, 3))
    if np.any(n < 3):
        raise MeshFileError(path, f"line {lines[np.argmax(n < 3)] + 1}: a {what} needs 3 coordinates")
    try:
        values = _numbers(buf[np.repeat(kind, ends - starts + 1)[: len(buf)] == k].tobytes(), np.float64)
    except ValueError:
        raise _first_bad_line(path, data, starts, ends, lines, f"{what} coordinates", lambda f: [float(x) for x in f[:3]]) from None
    if len(values) != int(n.sum()):
        raise _first_bad_line(path, data, starts, ends, lines, f"{what} coordinates", lambda f: [float(x) for x in f])
    if np.all(n == 3):
        return values.reshape(-1, 3)
    first = np.cumsum(n) - n
    return values[first[:, None] + np.arange(3)]


def _obj_corners(path, data, text, ncorners, f_lines, corner_face):
    """The v and vn index of each face corner, as written (1-based, negative =
    relative); `has_n` False where a corner gives no vn."""
    fb = np.frombuffer(text, np.uint8)
    space = _SPACE[fb]
    tok_start = np.flatnonzero(~space & np.concatenate([[True], space[:-1]]))
    slash_pos = np.flatnonzero(fb == ord("/"))
    slashes = np.bincount(np.searchsorted(tok_start, slash_pos, side="right") - 1, minlength=ncorners)
    k = int(slashes[0]) if ncorners else 0
    if np.all(slashes == k) and k <= 2:
        # one corner form throughout (v, v/vt, v//vn or v/vt/vn): parse them all at once
        t = text.replace(b"//", b"/0/") if k == 2 else text
        try:
            raw = _numbers(t.replace(b"/", b" "), np.int64)
        except ValueError:
            raw = None
        if raw is not None and len(raw) == ncorners * (k + 1):
            raw = raw.reshape(ncorners, k + 1)
            vi = raw[:, 0]
            ni = raw[:, 2] if k == 2 else np.zeros(ncorners, np.int64)
            return vi, ni, np.full(ncorners, k == 2)
    # mixed forms, or empty fields: corner by corner
    vi = np.zeros(ncorners, np.int64)
    ni = np.zeros(ncorners, np.int64)
    has_n = np.zeros(ncorners, bool)
    for c, corner in enumerate(text.split()):
        fields = corner.split(b"/")
        try:
            vi[c] = int(fields[0])
            if len(fields) >= 3 and fields[2]:
                ni[c] = int(fields[2])
                has_n[c] = True
        except (ValueError, OverflowError):
            what = "vertex" if not _is_int(fields[0]) else "normal"
            raise MeshFileError(path, f"line {f_lines[corner_face[c]] + 1}: bad {what} index {corner.decode('latin-1')!r}") from None
    return vi, ni, has_n


def _is_int(s) -> bool:
    try:
        int(s)
    except ValueError:
        return False
    return True


def _obj_index(path, raw, count, given, corner_face, f_lines, what) -> np.ndarray:
    """1-based (negative: relative to the elements defined so far) -> 0-based;
    -1 where not `given`."""
    j = np.where(raw > 0, raw - 1, count + raw)
    bad = given & ((raw == 0) | (j < 0) | (j >= count))
    if np.any(bad):
        c = int(np.argmax(bad))
        line = f_lines[corner_face[c]] + 1
        if raw[c] == 0:
            raise MeshFileError(path, f"line {line}: {what} index 0 (OBJ indices start at 1)")
        raise MeshFileError(path, f"line {line}: {what} index {int(raw[c])} is out of range ({int(count[c])} defined)")
    return np.where(given, j, -1)


def _lines(data: bytes):
    """The bytes, line starts and ends (without the newline), and the bytes
    padded with newlines so that the first three bytes of every line exist."""
    buf = np.frombuffer(data, np.uint8)
    newlines = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], newlines + 1])
    ends = np.concatenate([newlines, [len(buf)]])
    return buf, starts, ends, np.concatenate([buf, np.full(3, 10, np.uint8)])


def _parse_obj(path, data: bytes):
    """Wavefront OBJ: `v`, `vn` and `f` (other statements are not needed for
    shading and are skipped).

    Written here because no maintained reader keeps the contract's vertices:
    trimesh's OBJ loader merges and reorders vertices and splits them on
    texture coordinates as well (and keeps `vn` only with the right processing
    flags); meshio, pywavefront and plyfile-like readers either drop `vn` or
    flatten the (v, vn) pairing. Here a corner is a (v, vn) pair and each
    distinct pair is one vertex: the first pair met for a position keeps that
    position's index, further pairs are appended in the order they are met.

    Vectorised on the whole text: the lines are classified by their first
    bytes, each kind's numbers parsed in one call of numpy's C parser, and the
    indices, fan triangulation and pairing are array operations (a 330k-face
    file reads in about a second rather than a minute).
    """
    if b"\\" in data:  # line continuations
        data = data.replace(b"\\\r\n", b" ").replace(b"\\\n", b" ")
    if b"\n" not in data and b"\r" in data:  # old Mac line ends
        data = data.replace(b"\r", b"\n")
    if b"#" in data:
        data = re.sub(rb"#[^\n]*", b"", data)
    buf, starts, ends, pad = _lines(data)
    if np.any((pad[starts] == 32) | (pad[starts] == 9)):  # indented lines
        buf, starts, ends, pad = _lines(re.sub(rb"(?m)^[ \t]+", b"", data))
        data = buf.tobytes()
    c0, c1, c2 = pad[starts], pad[starts + 1], pad[starts + 2]
    kind = np.zeros(len(starts), np.int8)  # 1: v, 2: vn, 3: f, 0: anything else
    kind[(c0 == ord("v")) & _SPACE[c1]] = 1
    kind[(c0 == ord("v")) & (c1 == ord("n")) & _SPACE[c2]] = 2
    kind[(c0 == ord("f")) & _SPACE[c1]] = 3
    # blank the tags, then count each line's tokens
    work = buf.copy()
    work[starts[kind >= 1]] = 32
    work[starts[kind == 2] + 1] = 32
    space = _SPACE[np.concatenate([work, [10]])]
    tok = ~space & np.concatenate([[True], space[:-1]])  # where a token starts
    counts = np.add.reduceat(tok, starts, dtype=np.int64)  # tokens per line

    positions = _obj_rows(path, data, work, starts, ends, kind, counts, 1, "vertex")
    normals_in = _obj_rows(path, data, work, starts, ends, kind, counts, 2, "normal")
    if not len(positions):
        raise MeshFileError(path, "the file has no vertices")
    f_lines = np.flatnonzero(kind == 3)
    if not len(f_lines):
        raise MeshFileError(path, "the file has no faces")
    ncorner = counts[f_lines]
    if np.any(ncorner < 3):
        raise MeshFileError(path, f"line {f_lines[np.argmax(ncorner < 3)] + 1}: a face needs at least 3 corners")
    corner_face = np.repeat(np.arange(len(f_lines)), ncorner)
    text = work[np.repeat(kind, ends - starts + 1)[: len(buf)] == 3].tobytes()
    v_raw, n_raw, has_n = _obj_corners(path, data, text, int(ncorner.sum()), f_lines, corner_face)
    nv = np.cumsum(kind == 1)[f_lines][corner_face]  # defined before the face
    nvn = np.cumsum(kind == 2)[f_lines][corner_face]
    vi = _obj_index(path, v_raw, nv, np.ones(len(v_raw), bool), corner_face, f_lines, "vertex")
    ni = _obj_index(path, n_raw, nvn, has_n, corner_face, f_lines, "normal")
    tri = _fan(ncorner, np.arange(len(vi)))  # (T, 3) corner numbers
    tri_v, tri_n = vi[tri], ni[tri]
    if not np.any(tri_n >= 0):
        return positions, tri_v, None

    # One vertex per distinct (v, vn) pair: the first pair met for a position
    # keeps its slot, the others are appended in the order they are met.
    V = len(positions)
    smooth = vertex_normals_np(positions, tri_v.astype(np.int32))
    key = tri_v.ravel() * (len(normals_in) + 1) + (tri_n.ravel() + 1)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # distinct pairs in the order met
    pair_v = tri_v.ravel()[first[order]]
    pair_n = tri_n.ravel()[first[order]]
    _, owner = np.unique(pair_v, return_index=True)  # first pair of each position
    is_owner = np.zeros(len(order), bool)
    is_owner[owner] = True
    slot = np.where(is_owner, pair_v, V + np.cumsum(~is_owner) - 1)
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    faces = slot[rank[inverse.ravel()]].reshape(tri_v.shape)
    extra = ~is_owner
    out_pos = np.concatenate([positions, positions[pair_v[extra]]])
    out_n = np.concatenate([smooth, smooth[pair_v[extra]]])
    given = pair_n >= 0
    out_n[slot[given]] = normals_in[pair_n[given]]
    return out_pos, faces, out_n


# -- OFF ---------------------------------------------------------------------


def _parse_off(path, text: str):
    """Object File Format (OFF, COFF, NOFF, CNOFF), ASCII.

    Written here because trimesh's OFF reader does not read NOFF's normals
    (nor CNOFF), and triangulates polygons its own way rather than as the fan
    (0, i, i+1) the other formats use.
    """
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        raise MeshFileError(path, "the file is empty")
    head = lines[0][0].upper()
    if not head.endswith("OFF"):
        raise MeshFileError(path, "not an OFF file (no OFF header)")
    if head not in ("OFF", "COFF", "NOFF", "CNOFF"):
        raise MeshFileError(path, f"unsupported OFF variant {lines[0][0]!r}")
    has_normals = "N" in head
    counts = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[1:] if lines[0][1:] else lines[2:]
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise MeshFileError(path, "bad vertex/face count line") from None
    if nv <= 0:
        raise MeshFileError(path, "the file has no vertices")
    if nf <= 0:
        raise MeshFileError(path, "the file has no faces")
    if len(body) < nv + nf:
        raise MeshFileError(path, f"the header claims {nv} vertices and {nf} faces, but the file has only {len(body)} lines after it")
    width = 6 if has_normals else 3
    vlines = body[:nv]
    if min(map(len, vlines)) < width:
        raise MeshFileError(path, f"a vertex line has fewer than {width} numbers")
    try:
        block = np.array([x for ln in vlines for x in ln[:width]], np.float64).reshape(nv, width)
    except ValueError:
        raise MeshFileError(path, "bad vertex coordinates") from None
    flines = body[nv : nv + nf]
    try:
        sizes = np.array([ln[0] for ln in flines]).astype(np.int64)
    except ValueError:
        raise MeshFileError(path, "bad face corner count") from None
    lens = np.fromiter(map(len, flines), np.int64, nf) - 1
    bad = (sizes < 3) | (lens < sizes)  # numbers after the corners: a face colour
    if np.any(bad):
        raise MeshFileError(path, f"bad face {int(np.argmax(bad))}")
    try:
        flat = np.array([x for ln, n in zip(flines, sizes.tolist(), strict=True) for x in ln[1 : 1 + n]]).astype(np.int64)
    except ValueError:
        raise MeshFileError(path, "bad face index") from None
    return block[:, :3], _fan(sizes, flat), block[:, 3:6] if has_normals else None


# -- PLY (trimesh, plyfile) ----------------------------------------------------

_HEADER_SEARCH = 1 << 20  # a PLY header longer than 1 MiB is not a mesh


def _ply_header(path, data: bytes):
    """Parse the header with plyfile and check its counts against the file's
    size; returns plyfile's (header-only) `PlyData`."""
    import plyfile

    end = data.find(b"\nend_header", 0, _HEADER_SEARCH) + 1
    if end <= 0:
        raise MeshFileError(path, f"not a PLY file (no end_header in its first {_HEADER_SEARCH >> 20} MiB)")
    nl = data.find(b"\n", end)
    head_len = len(data) if nl < 0 else nl + 1
    stream = io.BytesIO(data[:head_len])
    try:
        header = plyfile.PlyData._parse_header(stream)  # the header parser of PlyData.read
    except plyfile.PlyHeaderParseError as err:
        raise MeshFileError(path, f"bad PLY header ({err})") from None
    except UnicodeDecodeError:
        raise MeshFileError(path, "bad PLY header (not ASCII text)") from None
    body = len(data) - stream.tell()
    names = [e.name for e in header.elements]
    if "vertex" not in names:
        raise MeshFileError(path, "the PLY header declares no vertex element")
    if "face" not in names:
        raise MeshFileError(path, "the file has no faces (the PLY header declares no face element)")
    if header.text:
        lines = data.count(b"\n", stream.tell()) + 1
        total = sum(e.count for e in header.elements)
        if total > lines:
            claims = ", ".join(f"{e.count} {e.name}" for e in header.elements)
            raise MeshFileError(path, f"the PLY header claims {claims} records (one per line), but the file has {lines} lines after its header")
    else:
        for e in header.elements:
            least = 0  # bytes per record: the scalars, and each list's count
            for p in e.properties:
                least += np.dtype(p.len_dtype).itemsize if isinstance(p, plyfile.PlyListProperty) else np.dtype(p.val_dtype).itemsize
            if e.count * least > body:
                raise MeshFileError(
                    path,
                    f"the PLY header claims {e.count} {e.name} records ({e.count * least} bytes at least), "
                    f"but the file has {body} bytes after its header"
                )
            body -= e.count * least
    for e in header.elements:
        if e.name in ("vertex", "face") and e.count > MAX_ELEMENTS:
            raise MeshFileError(path, f"the PLY header claims {e.count} {e.name} records (more than {MAX_ELEMENTS})")
    return header


def _load_ply(path, data: bytes):
    header = _ply_header(path, data)
    from trimesh.exchange.ply import load_ply

    try:
        kw = load_ply(io.BytesIO(data), fix_texture=False, skip_materials=True)
    except ValueError as err:
        if header.text or "unexpected length" not in str(err):
            raise
        # trimesh's binary reader takes every face list to be as long as the first
        return _read_plyfile(path, data)
    if "vertices" not in kw:
        raise MeshFileError(path, "the file has no vertices")
    raw = kw.get("metadata", {}).get("_ply_raw", {})
    lists = _face_lists(raw)
    if lists is None:
        faces = kw.get("faces")
        if faces is None:
            raise MeshFileError(path, "the file has no faces")
    else:
        faces = _fan_lists(path, lists)
    return np.asarray(kw["vertices"], np.float64), faces, kw.get("vertex_normals")


def _face_lists(elements):
    """The face element's vertex lists as trimesh read them: a 2-D array when
    they are all as long, else a sequence of 1-D arrays; None if not found."""
    try:
        data = elements["face"]["data"]
    except (KeyError, TypeError):
        return None
    if isinstance(data, dict):
        name = next((n for n in ("vertex_indices", "vertex_index") if n in data), None)
        return None if name is None else data[name]
    if isinstance(data, np.ndarray) and data.dtype.names:
        names = [n for n in data.dtype.names if n in ("vertex_indices", "vertex_index")]
        arr = data[names[0] if names else data.dtype.names[0]]
        if arr.dtype.names and "f1" in arr.dtype.names:
            arr = arr["f1"]
        return arr
    return None


def _fan_lists(path, lists) -> np.ndarray:
    lists = np.asarray(lists) if not isinstance(lists, np.ndarray) else lists
    if lists.dtype != object and lists.ndim == 2:
        counts = np.full(len(lists), lists.shape[1], np.int64)
        flat = lists.reshape(-1)
    else:
        seq = [np.ravel(p) for p in lists]
        counts = np.fromiter(map(len, seq), np.int64, len(seq))
        flat = np.concatenate(seq) if seq else np.zeros(0, np.int64)
    if np.any(counts < 3):
        raise MeshFileError(path, "a face has fewer than 3 corners")
    return _fan(counts, flat.astype(np.int64))


def _read_plyfile(path, data: bytes):
    """A binary PLY whose face lists differ in length, with plyfile."""
    import plyfile

    ply = plyfile.PlyData.read(io.BytesIO(data))
    v = ply["vertex"].data
    names = set(v.dtype.names)
    if not {"x", "y", "z"} <= names:
        raise MeshFileError(path, "the vertex element has no x, y, z properties")
    positions = np.stack([v[k] for k in "xyz"], axis=1)
    normals = np.stack([v[k] for k in ("nx", "ny", "nz")], axis=1) if {"nx", "ny", "nz"} <= names else None
    f = ply["face"].data
    key = next((k for k in ("vertex_indices", "vertex_index") if k in f.dtype.names), None)
    if key is None:
        raise MeshFileError(path, "the face element has no vertex_indices list")
    return positions, _fan_lists(path, f[key]), normals


# -- STL (trimesh) ---------------------------------------------------------------


def _load_stl(path, data: bytes):
    n = struct.unpack("<I", data[80:84])[0] if len(data) >= 84 else None
    binary = n is not None and len(data) == 84 + 50 * n
    if not binary and data.lstrip()[:5].lower() != b"solid":
        if n is None:
            raise MeshFileError(path, f"not an STL file ({len(data)} bytes: shorter than a binary STL header, and no 'solid')")
        raise MeshFileError(
            path,
            f"the binary STL header claims {n} triangles (84 + 50 x {n} = {84 + 50 * n} bytes), "
            f"but the file has {len(data)} bytes"
        )
    from trimesh.exchange.stl import load_stl_ascii, load_stl_binary

    if binary:
        kw = load_stl_binary(io.BytesIO(data))
    else:  # ASCII; decoded here, so that trimesh does not guess the encoding
        kw = load_stl_ascii(io.BytesIO(_text(data).encode("utf-8")))
    corners = np.asarray(kw["vertices"], np.float64).reshape(-1, 3)
    faces = np.asarray(kw["faces"], np.int64).reshape(-1, 3)
    if len(corners) == 0 or len(faces) == 0:
        raise MeshFileError(path, "the file has no triangles")
    # merge equal positions, keeping the order of first appearance (rows compared
    # as bytes, after + 0.0 has made -0.0 into 0.0: twice as fast as axis=0)
    rows = np.ascontiguousarray(corners + 0.0).view(np.dtype((np.void, 24))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    positions = corners[first[order]]
    return positions, rank[inverse.ravel()][faces], None
