"""Hostile input (issue 13): the rule, fuzzed, and every item the fuzzing run found.

The rule: loading and rendering a scene (and fitting a target) either succeeds
with finite output, or raises the library's one-line error (`SceneError`,
`ImageError`, `MeshFileError`, `FitError`, `InputFileError`) whose message
starts with the field it names, within a time bound; and it never hangs nor
eats the machine's memory.

- Property tests (hypothesis, marked `fuzz`): mutated scene files (types,
  shapes, extreme and non-finite numbers, big integer literals, unknown keys,
  bad enums, bad UTF-8, truncation, wrong mesh paths, ...), mutated targets and
  fit options, render options. `make test` runs a small fixed (derandomized)
  budget; `PHONGFIT_FUZZ_EXAMPLES=2000 pytest -m fuzz tests/test_fuzz.py` runs
  a random one of that many examples per test (and keeps failures in
  `.hypothesis/`). Scenes are tiny (a few pixels, 20 triangles): their cost is
  compilation, so a run compiles at most `PHONGFIT_FUZZ_COMPILES` (default 1; 30 with a budget)
  programs beyond the bases', and skips rendering any other new one.
- `test_issue_13`: each item of the issue, one id each. Those whose fix belongs
  to someone else and is not in yet are `xfail(strict=True)` with the owner
  (`OPEN`): when the fix lands they XPASS, which fails, and the mark (and the
  `OPEN` entry, which also keeps the fuzzer off that class of input) goes.
  `test_no_finding_is_open` fails while any entry is left in `OPEN` or
  `CLI_OPEN`: an open finding is a red suite, not a quiet xfail.
- `test_cli_hostile_command_line`: 81 command lines (bad flags, missing files,
  FIFOs, /dev/zero, folders as paths, unwritable --out, ...): exit status 2,
  one line, no file written.

Cases that could hang or eat memory while their fix is open run in a forked
child with a time and memory bound (tests/_bounded.py).
"""

import copy
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
import zlib

import _bounded
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _bounded import check_refusal, outcome_of, related
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

import phongfit as pf

# -- budgets -----------------------------------------------------------------------

EXAMPLES = int(os.environ.get("PHONGFIT_FUZZ_EXAMPLES", "0") or 0)
COMPILES = int(os.environ.get("PHONGFIT_FUZZ_COMPILES", "1" if not EXAMPLES else "30"))
SMALL = {"scene": 40, "fit": 15, "render": 20}


def _settings(kind: str):
    return settings(
        max_examples=EXAMPLES or SMALL[kind],
        deadline=None,  # the bounds are checked per example below (compilation is not a hang)
        derandomize=not EXAMPLES,  # make test: the same examples every run
        database=None if not EXAMPLES else settings.default.database,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
        print_blob=True,
    )


#: Seconds. A refusal is fast: QUICK for the cases of the issue (measured in the
#: child, on a 2-core machine that others share: hangs took minutes); a render
#: or a fit may compile first (RUN_WITHIN only catches a hang).
QUICK = 3.0
REFUSE_WITHIN = 10.0
RUN_WITHIN = 600.0
_CASE = {"open": False}


def _timeout(seconds: float) -> float:
    """A bounded child's time limit: `seconds` while the current case is open (it
    fails anyway: do not wait long), generous once it is fixed (a loaded machine
    must not make a fixed case flaky)."""
    return seconds if _CASE["open"] else max(20.0, 5 * seconds)


# -- who fixes what ----------------------------------------------------------------

LEAD_SCENE = "owner: lead (scene validation, issue 9)"
LEAD_WIRING = "owner: lead (load_scene to read through phongfit._jsonio.load_json)"
LEAD_MESH = "owner: lead (mesh builders)"
LEAD_RASTER = "owner: lead (rasterizer / render limits)"
LEAD_RENDER = "owner: lead (render options)"
LEAD_FIT = "owner: lead (fit options and results)"
LEAD_LIGHTS = "owner: lead (stacked lights)"
IO = "owner: io helper"

#: Regression ids still failing, with the owner of the fix. Removing an entry
#: turns its case into a plain test and lets the fuzzer generate that input.
OPEN: dict = {}


#: PHONGFIT_FUZZ_ALL=1: the fuzzers generate the inputs of open items too (to try fixes).
SKIPPED = {} if os.environ.get("PHONGFIT_FUZZ_ALL") else OPEN


# -- scenes ----------------------------------------------------------------------

TET_OBJ = "v 0 0 0.8\nv -0.7 -0.5 -0.3\nv 0.7 -0.5 -0.3\nv 0 0.8 -0.3\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n"

BASES = {
    "phong": {
        "mesh": {"builtin": "icosphere", "subdivisions": 0},
        "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40.0, "near": 0.1, "far": 100.0, "width": 5, "height": 4},
        "lights": [{"type": "point", "position": [2, 2, 3], "L_a": [0.1, 0.1, 0.1], "L_d": [1, 1, 1], "L_s": [1, 1, 1], "attenuation": [1, 0.1, 0.01]}],
        "material": {"rho_a": 0.5, "rho_d": 0.6, "rho_s": 0.4, "shininess": 12.0},
        "shading": "phong",
    },
    "gouraud": {
        "mesh": {"builtin": "icosphere", "subdivisions": 0, "radius": 1.2},
        "model": [[1, 0, 0, 0.1], [0, 0.8, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
        "camera": {"eye": [1, 1, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 4, "height": 4},
        "lights": [
            {"type": "point", "position": [-2, 1, 3], "L_d": [0.6, 0.5, 0.4], "L_s": [0.5, 0.5, 0.5]},
            {"type": "directional", "direction": [0, -1, -1], "L_a": [0.05, 0.05, 0.05], "L_d": [0.3, 0.3, 0.3]},
        ],
        "material": {"rho_a": [0.2, 0.3, 0.4], "rho_d": [0.8, 0.5, 0.3], "rho_s": 0.7, "shininess": 30.0},
        "shading": "gouraud",
        "specular_gate": True,
        "background": [0.1, 0.2, 0.3],
    },
    "flat": {
        "mesh": {"path": "tet.obj"},
        "camera": {"eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0], "width": 4, "height": 3},
        "lights": [{"type": "directional", "direction": [0.3, -0.5, -1], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}],
        "material": {"rho_d": 0.7, "rho_s": 0.2, "shininess": 5.0},
        "shading": "flat",
        "components": ["diffuse", "specular"],
        "provoking_vertex": "first",
    },
}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A folder with the bases' mesh and the hostile files scene paths may name."""
    d = tmp_path_factory.mktemp("fuzz")
    (d / "tet.obj").write_text(TET_OBJ)
    (d / "empty.obj").write_bytes(b"")
    (d / "garbage.obj").write_bytes(bytes(range(256)) * 4)
    (d / "garbage.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nend_header\n1 2\n")
    (d / "text.stl").write_text("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nendloop\nendfacet\nendsolid\n")
    (d / "folder.obj").mkdir()
    (d / "scene.json").write_text(json.dumps(BASES["phong"]))
    return d


def _scene(name, **changes):
    d = copy.deepcopy(BASES[name])
    for key, value in changes.items():
        _set(d, _parse_path(key), value)
    return d


def _parse_path(text: str) -> tuple:
    parts = []
    for name, index in re.findall(r"([A-Za-z_]\w*)|\[(\d+)\]", text):
        parts.append(name if name else int(index))
    return tuple(parts)


def _set(tree, path, value):
    for p in path[:-1]:
        tree = tree[p]
    tree[path[-1]] = value


def _dotted(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


# -- the scene fuzzer ------------------------------------------------------------

HOSTILE = [None, True, False, "", "x", "phong", [], {}, [1], [1, 2], [1, 2, 3, 4], [[1, 2, 3]], {"a": 1}, 0, -1, 1.5, 3]
EXTREME = [0.0, -0.0, -1.0, 1e-320, 5e-324, 1e-45, 1e-30, 1e-7, 1e6, 1e12, 1e15, -1e15, 2**31, 2**53 + 1, -(2**63), 179.999, 180.0]
BEYOND_FLOAT32 = [1e19, 1e30, 3e38, 1e39, 1e100, 1e300, -1e300, 1.7976931348623157e308]
NONFINITE = [math.nan, math.inf, -math.inf]
ENUMS = {
    ("shading",): ["Phong", "phong ", "PHONG", "toon", "", "flat-face"],
    ("provoking_vertex",): ["middle", "Last", ""],
    ("mesh", "builtin"): ["cube", "Icosphere", "", "icosphere "],
}
MESH_PATHS = ["", "missing.obj", "../missing.obj", "/", ".", "folder.obj", "scene.json", "empty.obj", "garbage.obj",
              "garbage.ply", "text.stl", "tet.OBJ", "tet.obj\x00x", "\ud800.obj", "a" * 300 + ".obj", "tet.obj/", "  tet.obj"]  # fmt: skip
INTEGER_KEYS = ("width", "height", "supersample", "subdivisions")
MESH_PARAM_VALUES = [-1, -(2**40), 0.5, 1.5, True, "1", None, [], 1e-300, -0.0]


def _paths(tree, prefix=()):
    """Every (path, value) in a JSON tree."""
    out = [(prefix, tree)]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def _mutation(draw, d, text_ok=True):
    """Apply one mutation to the scene dict `d` in place; returns (expected field, tracked-by id or None, raw-text op or None)."""
    # weights: "tweak" keeps most scenes valid, so that they reach the renderer
    ops = ["tweak"] * 7 + ["vector"] * 2 + ["number"] * 3 + ["replace"] * 2 + ["delete", "unknown_key", "enum", "shape", "mesh"]
    op = draw(st.sampled_from(ops + ["raw"] * (2 * text_ok)))
    paths = [(p, v) for p, v in _paths(d) if p and p[0] != "mesh"]
    if op == "tweak":  # a valid-looking change of magnitude (and sometimes sign)
        numbers = [(p, v) for p, v in paths if isinstance(v, (int, float)) and not isinstance(v, bool) and p[-1] not in INTEGER_KEYS]
        path, v = draw(st.sampled_from(numbers))
        scale = 10.0 ** draw(st.floats(-12, 12)) * draw(st.sampled_from([1, 1, 1, -1]))
        _set(d, path, float(v) * scale if v else scale)
        return _dotted(path), None, None
    if op == "vector":  # a random vector where a vector is
        vectors = [(p, v) for p, v in paths if isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v)]
        path, _ = draw(st.sampled_from(vectors))
        component = st.one_of(st.floats(-10, 10), st.sampled_from([0.0, 1e-9, -1e-9, 1e6, -1e6]))
        _set(d, path, draw(st.lists(component, min_size=3, max_size=3)))
        return _dotted(path), None, None
    if op == "number":
        numbers = [(p, v) for p, v in paths if isinstance(v, (int, float)) and not isinstance(v, bool)]
        path, _ = draw(st.sampled_from(numbers))
        kind = draw(st.sampled_from(["extreme", "nonfinite", "beyond", "float"]))
        if kind == "extreme":
            value = draw(st.sampled_from(EXTREME))
        elif kind == "nonfinite":
            value = draw(st.sampled_from(NONFINITE))
        elif kind == "beyond":
            value = draw(st.sampled_from(BEYOND_FLOAT32))
        else:
            value = draw(st.floats(allow_nan=True, allow_infinity=True, width=64))
        _set(d, path, value)
        beyond = isinstance(value, float) and math.isfinite(value) and abs(value) > 1e15
        return _dotted(path), ("light-position-1e39" if beyond else None), None
    if op == "replace":
        path, _ = draw(st.sampled_from(paths))
        _set(d, path, copy.deepcopy(draw(st.sampled_from(HOSTILE))))
        return _dotted(path), None, None
    if op == "delete":
        containers = [(p, v) for p, v in _paths(d) if isinstance(v, (dict, list)) and v and (not p or p[0] != "mesh")]
        path, container = draw(st.sampled_from(containers))
        key = draw(st.sampled_from(sorted(container) if isinstance(container, dict) else list(range(len(container)))))
        del container[key]
        return (_dotted((*path, key)) if isinstance(container, dict) else _dotted(path) or "file"), None, None
    if op == "unknown_key":
        dicts = [(p, v) for p, v in _paths(d) if isinstance(v, dict)]
        path, target = draw(st.sampled_from(dicts))
        key = draw(st.sampled_from(["zoom", "Mesh", "", "__proto__", "rho_D", "lights[0]", "\u00e9"]))
        target[key] = 1
        tracked = "found-empty-top-level-key" if not path and key == "" else None  # "unknown key" names nothing
        return _dotted((*path, key)) if path else key, tracked, None
    if op == "enum":
        options = [(p, vals) for p, vals in ENUMS.items() if _get(d, p) is not None]
        options += [(p, ["spot", "Point", ""]) for p, v in _paths(d) if p[-1:] == ("type",) and p[0] == "lights"]
        options += [(p, ["glow", "Diffuse", ""]) for p, v in _paths(d) if len(p) == 2 and p[0] == "components"]
        path, values = draw(st.sampled_from(options))
        value = draw(st.one_of(st.sampled_from(values), st.text(max_size=8)))
        _set(d, path, value)
        return _dotted(path), None, None
    if op == "shape":
        vectors = [(p, v) for p, v in paths if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v)]
        path, v = draw(st.sampled_from(vectors))
        new = draw(st.sampled_from([[], v[:1], v[:-1], v + [0], v * 30, [v], v[0], {"x": v[0]}, [str(x) for x in v]]))
        _set(d, path, new)
        return _dotted(path), None, None
    if op == "mesh":
        return draw(_mesh_mutation(d))
    return draw(_raw_mutation(d))


def _get(tree, path):
    try:
        for p in path:
            tree = tree[p]
    except (KeyError, IndexError, TypeError):
        return None
    return tree


@st.composite
def _mesh_mutation(draw, d):
    from phongfit._meshes import BUILTINS

    kind = draw(st.sampled_from(["path", "param", "builtin", "both", "not_object"]))
    if kind == "path":
        d["mesh"] = {"path": draw(st.sampled_from(MESH_PATHS))}
        return "mesh.path", None, None
    if kind == "param":
        name = draw(st.sampled_from(sorted(BUILTINS)))
        params = BUILTINS[name][1]
        key = draw(st.sampled_from(sorted(params) + ["bogus"]))
        value = draw(st.sampled_from(MESH_PARAM_VALUES))
        mesh = {"builtin": name, **({"subdivisions": 0} if name in ("icosphere", "blob") else {})}
        if name == "uv_sphere":
            mesh.update(rings=3, segments=4)
        if name == "torus":
            mesh.update(major_segments=3, minor_segments=3)
        mesh[key] = value
        tracked = "mesh-seed-minus-1-message" if key == "seed" and isinstance(value, int) and not isinstance(value, bool) and value < 0 else None
        if key == "octaves" and isinstance(value, (int, float)) and not isinstance(value, bool) and value > 1:
            tracked = "blob-octaves-1100"
        d["mesh"] = mesh
        return f"mesh.{key}", tracked, None
    if kind == "builtin":
        d["mesh"] = {"builtin": draw(st.sampled_from(["cube", "", None, 3, ["icosphere"]]))}
        return "mesh.builtin", None, None
    if kind == "both":
        d["mesh"] = {"builtin": "icosphere", "path": "tet.obj"}
        return "mesh", None, None
    d["mesh"] = draw(st.sampled_from([None, "tet.obj", ["tet.obj"], 3, {}]))
    return "mesh", None, None


@st.composite
def _raw_mutation(draw, d):
    """A mutation of the file's text, applied in `_write` (after the dict mutations)."""
    kind = draw(st.sampled_from(["truncate", "bad_utf8", "bom", "duplicate", "nan_literal", "int_literal", "deep", "control", "not_object"]))
    if kind == "int_literal":
        numbers = [(p, v) for p, v in _paths(d) if isinstance(v, (int, float)) and not isinstance(v, bool) and p[0] != "mesh"]
        path, _ = draw(st.sampled_from(numbers))
        digits = draw(st.sampled_from([16, 40, 400, 5000]))
        _set(d, path, f"@@INT{digits}@@")
        # 40 digits: a float64 beyond float32, as 1e39 is
        tracked = {16: None, 40: "light-position-1e39", 400: "int-literal-too-large-for-float", 5000: "int-literal-over-4300-digits"}[digits]
        return _dotted(path), tracked, ("int", digits)
    if kind == "nan_literal":
        numbers = [(p, v) for p, v in _paths(d) if isinstance(v, (int, float)) and not isinstance(v, bool) and p[0] != "mesh"]
        path, _ = draw(st.sampled_from(numbers))
        _set(d, path, draw(st.sampled_from([math.nan, math.inf, -math.inf])))
        return _dotted(path), None, None
    if kind == "deep":
        depth = draw(st.sampled_from([50, 150, 1000]))
        return "file", (None if depth <= 50 else "json-nested-1000-deep"), ("deep", depth)
    if kind == "not_object":
        return "file", None, ("not_object", draw(st.sampled_from(["[]", "null", "3", '"scene"', "[{}]"])))
    where = draw(st.floats(0, 1))
    return "file", None, (kind, where)


def _write(path, d, raws) -> None:
    text = json.dumps(d)
    for raw in raws:
        kind, arg = raw
        if kind == "int":
            text = text.replace(f'"@@INT{arg}@@"', "1" + "0" * (arg - 1), 1)
        elif kind == "deep":
            text = '{"mesh": ' + "[" * arg + "]" * arg + ", " + text[1:]
        elif kind == "not_object":
            text = arg
    data = text.encode("utf-8", "surrogatepass")
    for raw in raws:
        kind, where = raw
        at = int(where * len(data)) if isinstance(where, float) else 0
        if kind == "truncate":
            data = data[:at]
        elif kind == "bad_utf8":
            data = data[:at] + b"\xff\xc3" + data[at:]
        elif kind == "bom":
            data = b"\xef\xbb\xbf" + data
        elif kind == "duplicate":
            data = data[:1] + b'"shading": "gouraud", ' + data[1:] if data.startswith(b"{") and len(data) > 2 else data
        elif kind == "control":
            data = data.replace(b'"phong"', b'"ph\x01ong"', 1).replace(b'"tet.obj"', b'"tet\x07.obj"', 1)
    path.write_bytes(data)


_SEEN_SIGNATURES: set = set()


def _signature(scene) -> tuple:
    return (
        scene.shading, scene.components, scene.supersample, scene.specular_gate, scene.provoking_vertex,
        scene.camera.width, scene.camera.height, scene.mesh.num_vertices, scene.mesh.num_faces,
        tuple(type(light).__name__ for light in scene.lights),
        tuple(np.shape(getattr(scene.material, k)) for k in ("rho_a", "rho_d", "rho_s")),
    )  # fmt: skip


def _may_render(scene) -> bool:
    """Small enough, and a program already compiled or one of the few new ones allowed."""
    k = scene.supersample
    if scene.camera.width * scene.camera.height * k * k > 4096 or scene.mesh.num_faces > 2000 or len(scene.lights) > 4:
        return False
    sig = _signature(scene)
    if sig in _SEEN_SIGNATURES:
        return True
    if len(_SEEN_SIGNATURES) >= len(BASES) + COMPILES:
        return False
    _SEEN_SIGNATURES.add(sig)
    return True


def _check_scene_rule(path, expected, text_level) -> str:
    """Load `path`, render when loaded; assert the rule. Returns what happened."""
    loaded = outcome_of(pf.load_scene, path)
    if loaded["kind"] == "raised":
        field = check_refusal(loaded, within=REFUSE_WITHIN, scene_path=str(path))
        assert any(related(field, e, str(path)) for e in expected) or (text_level and field == str(path)), (
            f"the message names {field!r}, the mutations were at {expected}: {loaded['message']}"
        )
        return "refused"
    scene = loaded["value"]
    if not _may_render(scene):
        return "loaded"
    rendered = outcome_of(lambda: np.asarray(pf.render(scene, dtype=jnp.float32)))
    if rendered["kind"] == "raised":
        field = check_refusal(rendered, within=REFUSE_WITHIN)
        assert any(related(field, e, str(path)) for e in expected), f"render names {field!r}: {rendered['message']}"
        return "refused at render"
    _bounded.finite_image(rendered["value"], (scene.camera.height, scene.camera.width, 4))
    assert rendered["seconds"] < RUN_WITHIN
    alpha = rendered["value"][..., 3]
    assert np.all((alpha >= 0) & (alpha <= 1))
    return "rendered"


def _warm_bases(files):
    for name in BASES:
        scene = pf.Scene.from_dict(BASES[name], str(files))
        _SEEN_SIGNATURES.add(_signature(scene))


@pytest.mark.fuzz
@_settings("scene")
@given(data=st.data(), base=st.sampled_from(sorted(BASES)), n=st.integers(1, 3))
def test_fuzz_scene_files(files, data, base, n):
    """Mutated scene files: refused with one line naming the mutated field (or the
    file), or loaded and rendered to a finite image."""
    _warm_bases(files)
    d = copy.deepcopy(BASES[base])
    expected, raws = [], []
    for _ in range(n):
        field, tracked, raw = data.draw(_mutation(d, text_ok=not raws))
        assume(tracked not in SKIPPED)  # a known open item: its regression case tracks it
        expected.append(field)
        if raw is not None:
            raws.append(raw)
    path = files / f"fuzz-{base}.json"
    _write(path, d, raws)
    event(_check_scene_rule(path, expected, bool(raws)))


# -- the fit fuzzer --------------------------------------------------------------


_FIT_CASE = []


def _fit_case():
    """A scene to fit from a perturbed start, its target (float32, as the CLI
    renders) and the truth (built once; not a fixture, so that hypothesis does not
    print it with every failing example)."""
    if not _FIT_CASE:
        truth = pf.Scene.from_dict(BASES["phong"])
        target = np.asarray(pf.render(truth, dtype=jnp.float32))
        start = truth.replace(material={"rho_a": 0.3, "rho_d": 0.3, "rho_s": 0.6, "shininess": 20.0})
        _FIT_CASE.append((start, target, truth))
    return _FIT_CASE[0]


@pytest.fixture(scope="module")
def fit_case():
    return _fit_case()


def _boom(info):
    raise RuntimeError("the progress callback failed")


FIT_OPTIONS = {
    "free": [("rho_d",), ("rho_x",), ("lights[5].L_d",), (), ("rho_d", "rho_d"), "rho_d", ["rho_a", "rho_a", "rho_x"]],
    "solver": ["bogus", 42, "", None],
    "mask": ["all", "none", "wrong_shape", "string", "random"],
    "saturation": [0.5, 0.9, 0.0, -1.0, 1e30, math.inf, math.nan],
    "max_steps": [200, 1.5, "5", 0, -1, 10**30],  # 200: the default (no new compilation)
    "rtol": [None, -1.0, math.nan, "x"],
    "truth": ["scene", {"rho_d": 0.6}, {"rho_x": 1}, "x", 3],
    "dtype": [np.float16, "bogus", jnp.int32],
    "progress": ["ok", 3, "boom"],
}
TRACKED_OPTIONS = {
    ("free", "None"): "fit-free-None",
    ("max_steps", "0"): "fit-max-steps-0",
    ("max_steps", "-1"): "fit-max-steps-minus-1",
    ("max_steps", "5"): "found-fit-max-steps-str",
    ("max_steps", "1.5"): "found-fit-max-steps-str",
    ("max_steps", str(10**30)): "found-fit-max-steps-str",
    ("rtol", "-1.0"): "found-fit-rtol-negative",
    ("rtol", "nan"): "found-fit-rtol-negative",
    ("rtol", "x"): "found-fit-rtol-negative",
    ("truth", "{'rho_x': 1}"): "fit-truth-rho_x",
    ("truth", "x"): "found-fit-truth-str",
    ("truth", "{'rho_d': 0.6}"): "found-fit-truth-partial",
    ("truth", "3"): "found-fit-truth-str",
    ("dtype", "bogus"): "fit-dtype-bogus",
    ("dtype", str(jnp.int32)): "fit-dtype-bogus",
    ("progress", "3"): "found-fit-progress-not-callable",
    ("progress", "boom"): "fit-progress-raises",
    ("saturation", "nan"): "found-fit-saturation-nan",
}


@st.composite
def _target(draw, target):
    """(mutated target, tracked id or None): values, dtypes, shapes."""
    t = np.array(target, np.float64)
    kinds = ["same", "rgb", "scale", "holes", "dtype", "shape"] + (["list"] if "fit-target-list-read-as-rows" not in SKIPPED else [])
    kind = draw(st.sampled_from(kinds))
    if kind == "same":
        return t, None
    if kind == "rgb":
        return t[..., :3], None
    if kind == "scale":
        factors = [0.0, 0.5, 2.0, 1e-30, -1.0, 1e3, 1e15] + ([1e30, -1e30] if "fit-target-1e30" not in SKIPPED else [])
        factor = draw(st.sampled_from(factors))
        tracked = None
        t = t.copy()
        t[..., :3] *= factor
        return t, tracked
    if kind == "holes":
        rng = np.random.default_rng(draw(st.integers(0, 2**16)))
        t = t.copy()
        t[rng.uniform(size=t.shape[:2]) < draw(st.sampled_from([0.1, 0.5, 1.0]))] = draw(st.sampled_from(NONFINITE))
        return t, None
    if kind == "dtype":
        dtype = draw(st.sampled_from(["float16", "uint8", "bool", "complex64", "int64big", "object"]))
        if dtype == "int64big":
            return np.full(t.shape, 2**62, np.int64), None
        return t.astype(dtype), None
    if kind == "shape":
        h, w = t.shape[:2]
        shaped = draw(st.sampled_from([t[:-1], t[:, :-1], t[..., :1], t[..., :2], np.concatenate([t, t[..., :1]], -1), t[..., 0], t[None], np.float64(0.5), None]))
        return shaped, None
    return t.tolist(), "fit-target-list-read-as-rows"


def _shown(value) -> str:
    if value is _boom or (isinstance(value, str) and value == "boom"):
        return "boom"
    if isinstance(value, np.ndarray):
        return f"array{value.shape}"
    if callable(value) and not isinstance(value, type):
        return "ok"
    return str(value)


def _fit_options(draw, truth):
    """Up to two options with hostile values (those of open items left out)."""
    options, named = {}, []
    for name in draw(st.lists(st.sampled_from(sorted(FIT_OPTIONS)), max_size=2, unique=True)):
        values = [v for v in FIT_OPTIONS[name] if TRACKED_OPTIONS.get((name, _shown(v))) not in SKIPPED]
        value = draw(st.sampled_from(values))
        named.append(name)
        if name == "mask":
            value = {"all": np.ones((4, 5), bool), "none": np.zeros((4, 5), bool), "wrong_shape": np.ones((3, 3), bool),
                     "string": "x", "random": np.random.default_rng(0).uniform(size=(4, 5)) < 0.7}[value]  # fmt: skip
        elif name == "truth":
            value = truth if value == "scene" else value
        elif name == "progress":
            value = {"ok": lambda info: None, 3: 3, "boom": _boom}[value]
        options[name] = value
    return options, named


def _tracked_options(options) -> list:
    """The OPEN ids that the options fall under."""
    return [TRACKED_OPTIONS[(k, _shown(v))] for k, v in options.items() if (k, _shown(v)) in TRACKED_OPTIONS]


def _check_fit_result(result) -> None:
    d = result.to_dict()
    text = json.dumps(d, allow_nan=False, default=lambda x: np.asarray(x).tolist())  # no NaN or Infinity anywhere
    assert isinstance(json.loads(text), dict)
    assert math.isfinite(result.rmse), f"rmse {result.rmse} (converged={result.converged})"
    m = d["material"]
    for k in ("rho_a", "rho_d", "rho_s"):
        v = np.asarray(m[k], np.float64)
        assert np.all(np.isfinite(v)) and np.all(v >= 0), f"material.{k} = {m[k]}: outside the scene format's domain"
    assert math.isfinite(m["shininess"]) and m["shininess"] > 0, f"material.shininess = {m['shininess']}"


@pytest.mark.fuzz
@_settings("fit")
@given(data=st.data())
def test_fuzz_fit(data):
    """Mutated targets and fit options: refused with one line naming the option
    (or `target`), or a result with a finite RMSE and a material in the scene
    format's domain (also when not converged)."""
    start, target, truth = _fit_case()
    t, tracked = data.draw(_target(target))
    options, named = _fit_options(data.draw, truth)
    assume(tracked not in SKIPPED and not any(k in SKIPPED for k in _tracked_options(options)))
    options.setdefault("dtype", jnp.float32)
    outcome = outcome_of(pf.fit, start, t, **options)
    if outcome["kind"] == "raised" and options.get("progress") is _boom and outcome["type"] == "RuntimeError":
        assert outcome["message"] == "the progress callback failed"  # the callback's own error, passed on
        event("callback error passed on")
        return
    if outcome["kind"] == "raised":
        fields = [*named, "target", "scenes"]
        check_refusal(outcome, fields, within=REFUSE_WITHIN)
        event("refused")
        return
    _check_fit_result(outcome["value"])
    event("fitted")
    assert outcome["seconds"] < RUN_WITHIN


# -- the render-options fuzzer ----------------------------------------------------


RENDER_OPTIONS = {
    # option: [(value, the open item it falls under or None)]
    "shading": [(None, None), ("phong", None), ("bogus", None), (42, None), ("", None), ("PHONG", None)],
    "components": [(None, None), (("ambient", "diffuse", "specular"), None), ((), None), (("glow",), None),
                   ([["diffuse"]], None), (42, "render-components-42")],
    "dtype": [(jnp.float32, None), (np.float16, "render-dtype-float16"), ("bogus", "render-dtype-float16"),
              (jnp.int32, "found-render-dtype-int32")],
    "scene": [("scene", None), ("None", "render-None"), ("dict", "found-render-dict")],
}  # fmt: skip


def _render_option(name):
    return st.sampled_from([v for v, tracked in RENDER_OPTIONS[name] if tracked not in SKIPPED])


@pytest.mark.fuzz
@_settings("render")
@given(**{name: _render_option(name) for name in RENDER_OPTIONS})
def test_fuzz_render_options(shading, components, dtype, scene):
    """Hostile render() arguments: refused naming the argument, or a finite float32 image."""
    scene = {"scene": pf.Scene.from_dict(BASES["phong"]), "None": None, "dict": BASES["phong"]}[scene]
    kwargs = {k: v for k, v in dict(shading=shading, components=components, dtype=dtype).items() if v is not None}
    outcome = outcome_of(lambda: np.asarray(pf.render(scene, **kwargs)))
    if outcome["kind"] == "raised":
        check_refusal(outcome, [*kwargs, "scene"], within=REFUSE_WITHIN)
        event("refused")
    else:
        _bounded.finite_image(outcome["value"], (4, 5, 4))
        assert outcome["value"].dtype == np.float32
        event("rendered")


# -- the issue's items, one case each ----------------------------------------------


def _xfail_if_open(case_id):
    return [pytest.mark.xfail(strict=True, reason=OPEN[case_id])] if case_id in OPEN else []


def _refused_scene(files, d, fields, *, within=QUICK, render=True):
    """Validating (and rendering, when it validates) `d` is refused naming one of
    `fields`, within `within` seconds (in a bounded child: the fix may be open)."""
    name = "case_load_render" if render else "case_from_dict"
    result = _bounded.run(name, d, base_dir=str(files), timeout=_timeout(2.5), max_mb=1500)
    assert result["kind"] in ("ok", "raised"), f"{result['kind']}: {result.get('message')} after {result['seconds']:.1f} s"
    check_refusal(result, fields, within=within)


def _scene_file(files, name, text):
    path = files / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def _render_rule(d, fields):
    """In this process: validated and rendered in float32 (a compiled base's
    program): refused naming one of `fields`, or a finite image."""
    loaded = outcome_of(pf.Scene.from_dict, d)
    if loaded["kind"] == "raised":
        check_refusal(loaded, fields, within=REFUSE_WITHIN)
        return
    image = outcome_of(lambda: np.asarray(pf.render(loaded["value"], dtype=jnp.float32)))
    if image["kind"] == "raised":
        check_refusal(image, fields, within=REFUSE_WITHIN)
        return
    _bounded.finite_image(image["value"], (d["camera"]["height"], d["camera"]["width"], 4))


def _fit_refused(fields, options, *, target=None, scene=None, within=30.0):
    """`fit` with `options` is refused naming one of `fields`, in a bounded child
    (`within`: some options are checked after the rasterization, which a fresh
    process compiles: seconds)."""
    scene = scene or _scene("phong", **{"material.rho_d": 0.3})
    if target is None:
        target = np.concatenate([np.full((4, 5, 3), 0.5, np.float32), np.ones((4, 5, 1), np.float32)], -1)
    result = _bounded.run("case_fit", scene, target, timeout=_timeout(2.5), max_mb=2500, **options)
    assert result["kind"] in ("ok", "raised"), f"{result['kind']}: {result.get('message')}"
    check_refusal(result, fields, within=within)


def _fit_rule(fit_case, target, fields, **options):
    start, _, _ = fit_case
    outcome = outcome_of(pf.fit, start, target, **{"dtype": jnp.float32, **options})
    if outcome["kind"] == "raised":
        check_refusal(outcome, fields, within=REFUSE_WITHIN)
        return
    _check_fit_result(outcome["value"])


def _png16_paeth(rgb16: np.ndarray, rows: int | None = None) -> bytes:
    """A 16-bit RGB PNG whose every row uses the Paeth filter (type 4); with
    `rows`, its image data holds only that many rows."""
    h, w, _ = rgb16.shape
    raw = rgb16.astype(">u2").view(np.uint8).reshape(h, w * 6).astype(np.int32)
    bpp = 6
    left = np.zeros_like(raw)
    left[:, bpp:] = raw[:, :-bpp]
    up = np.zeros_like(raw)
    up[1:] = raw[:-1]
    upleft = np.zeros_like(raw)
    upleft[1:, bpp:] = raw[:-1, :-bpp]
    p = left + up - upleft
    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
    pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
    cut, rows = rows, ((raw - pred) % 256).astype(np.uint8)
    data = b"".join(b"\x04" + row.tobytes() for row in rows[: h if cut is None else cut])

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(data)) + chunk(b"IEND", b"")


def _grid_obj(n_faces: int, face_normals: bool = False) -> str:
    k = int(math.ceil(math.sqrt(n_faces / 2))) + 1
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    v = np.stack([i.ravel() / k, j.ravel() / k, np.zeros(k * k)], 1)
    idx = np.arange(k * k).reshape(k, k)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])[:n_faces] + 1
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    if face_normals:
        lines += ["vn 0 0 1"] * len(f) + [f"f {a}//{k} {b}//{k} {c}//{k}" for k, (a, b, c) in enumerate(f, 1)]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f]
    return "\n".join(lines) + "\n"


def _jaxpr_size(jaxpr) -> int:
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                inner = getattr(sub, "jaxpr", sub)
                inner = getattr(inner, "jaxpr", inner)
                if hasattr(inner, "eqns"):
                    n += _jaxpr_size(inner)
    return n


def _signal_run(tmp_path, scenario, signum):
    child = os.path.join(os.path.dirname(__file__), "_signal_child.py")
    (tmp_path / "scene.json").write_text(json.dumps(_scene("phong")))
    (tmp_path / "out.exr").write_bytes(b"old")
    marker = tmp_path / "marker"
    proc = subprocess.Popen(
        [sys.executable, child, scenario, str(marker), "render", str(tmp_path / "scene.json"), "--out", str(tmp_path / "out.exr")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum and err == b"phongfit: error: interrupted\n", (proc.returncode, err)
    assert (tmp_path / "out.exr").read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["marker", "out.exr", "scene.json"]


class _PlotResult:
    solver, iterations, fit_seconds, compile_seconds = "lm", 1, 0.0, 0.0
    history = [{"t": 0.0, "rmse": 0.1}]

    def model_images(self):
        return [np.full((3, 4, 3), 0.5)]


def _issue_cases():
    """(id, function(files, fit_case, tmp_path)) for each item of issue 13."""
    S = _scene
    big = lambda digits: "1" + "0" * (digits - 1)  # noqa: E731
    cases = {}

    def case(case_id):
        def add(fn):
            cases[case_id] = fn
            return fn

        return add

    # Crashes
    @case("int-literal-too-large-for-float")
    def _(files, fit_case, tmp_path):
        path = _scene_file(tmp_path, "s.json", json.dumps(S("phong")).replace('"fov_y": 40.0', '"fov_y": ' + big(401)))
        check_refusal(outcome_of(pf.load_scene, path), ["camera.fov_y"])

    @case("int-literal-over-4300-digits")
    def _(files, fit_case, tmp_path):
        path = _scene_file(tmp_path, "s.json", json.dumps(S("phong")).replace('"fov_y": 40.0', '"fov_y": ' + big(5000)))
        field = check_refusal(outcome_of(pf.load_scene, path))
        assert field in (str(path), "camera.fov_y")

    @case("json-nested-1000-deep")
    def _(files, fit_case, tmp_path):
        path = _scene_file(tmp_path, "s.json", '{"mesh": ' + "[" * 1000 + "]" * 1000 + "}")
        assert check_refusal(outcome_of(pf.load_scene, path)) in (str(path), "mesh")

    @case("from-dict-self-referential-list")
    def _(files, fit_case, tmp_path):
        d = S("phong")
        d["lights"].append(d["lights"])
        check_refusal(outcome_of(pf.Scene.from_dict, d), ["lights"])

    @case("blob-octaves-1100")
    def _(files, fit_case, tmp_path):
        _refused_scene(files, S("phong", mesh={"builtin": "blob", "subdivisions": 0, "octaves": 1100}), ["mesh.octaves"], render=False)

    @case("uv-sphere-rings-1e6")
    def _(files, fit_case, tmp_path):
        _refused_scene(files, S("phong", mesh={"builtin": "uv_sphere", "rings": 10**6, "segments": 10**6}), ["mesh.rings", "mesh.segments"], render=False)

    @case("torus-1e5-by-1e5")
    def _(files, fit_case, tmp_path):
        d = S("phong", mesh={"builtin": "torus", "major_segments": 10**5, "minor_segments": 10**5})
        _refused_scene(files, d, ["mesh.major_segments", "mesh.minor_segments"], render=False)

    @case("plane-subdivisions-1e5")
    def _(files, fit_case, tmp_path):
        _refused_scene(files, S("phong", mesh={"builtin": "plane", "subdivisions": 10**5}), ["mesh.subdivisions"], render=False)

    @case("4096-square-supersample-16")
    def _(files, fit_case, tmp_path):
        d = S("phong", **{"camera.width": 4096, "camera.height": 4096}, supersample=16)
        _refused_scene(files, d, ["supersample", "camera.width", "camera.height", "camera"])

    @case("fit-no-lights-free-rho_a")
    def _(files, fit_case, tmp_path):
        _fit_refused(["lights", "free"], {"free": ["rho_a"]}, scene=S("phong", lights=[]))

    @case("fit-no-lights-default-free-message")
    def _(files, fit_case, tmp_path):
        result = _bounded.run("case_fit", S("phong", lights=[]), np.full((4, 5, 4), 0.5, np.float32), timeout=_timeout(2.5))
        check_refusal(result, ["lights", "free"])
        assert "rho_d and L_d" not in result["message"], result["message"]  # there is no L_d to speak of

    @case("fit-free-None")
    def _(files, fit_case, tmp_path):
        start, target, _ = fit_case
        _fit_rule(fit_case, target, ["free"], free=None)

    @case("fit-free-123")
    def _(files, fit_case, tmp_path):
        _fit_refused(["free"], {"free": 123})

    @case("fit-dtype-bogus")
    def _(files, fit_case, tmp_path):
        _fit_refused(["dtype"], {"dtype": "bogus"})

    @case("fit-truth-rho_x")
    def _(files, fit_case, tmp_path):
        _fit_refused(["truth"], {"truth": {"rho_x": 1}})

    @case("fit-progress-raises")
    def _(files, fit_case, tmp_path):
        start, target, _ = fit_case
        outcome = outcome_of(pf.fit, start, target, dtype=jnp.float32, progress=_boom)
        assert outcome["kind"] == "raised"
        own = outcome["type"] == "RuntimeError" and outcome["message"] == "the progress callback failed"
        assert own or (outcome["library"] and outcome["message"].startswith("progress: ")), outcome

    @case("render-components-42")
    def _(files, fit_case, tmp_path):
        check_refusal(outcome_of(pf.render, pf.Scene.from_dict(S("phong")), components=42), ["components"])

    @case("render-dtype-float16")
    def _(files, fit_case, tmp_path):
        check_refusal(_bounded.run("case_render", S("phong"), dtype=np.float16, timeout=_timeout(2.5)), ["dtype"])

    @case("render-capacity-0")
    def _(files, fit_case, tmp_path):
        """With a traced camera: refused naming `capacity`, or the same image
        (`capacity` is deprecated and ignored since the architecture refactor)."""
        import warnings

        scene = pf.Scene.from_dict(S("phong"))
        expected = np.asarray(pf.render(scene, dtype=jnp.float32))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            outcome = outcome_of(lambda: np.asarray(jax.jit(lambda s: pf.render(s, capacity=0, dtype=jnp.float32))(scene)))
        if outcome["kind"] == "raised":
            check_refusal(outcome, ["capacity"])
        else:
            np.testing.assert_allclose(outcome["value"], expected, atol=1e-5)

    @case("render-None")
    def _(files, fit_case, tmp_path):
        check_refusal(outcome_of(pf.render, None), ["scene"])

    # Accepted, and NaN or inf returned (rendered in float32, as out of process)
    for case_id, change in {
        "light-position-1e39": {"lights[0].position": [1e39, 0, 0]},
        "rho_d-1e39": {"material.rho_d": 1e39},
        "L_d-1e39": {"lights[0].L_d": [1e39, 1, 1]},
        "rho_d-1e308": {"material.rho_d": 1e308},
        "L_d-1e308": {"lights[0].L_d": [1e308, 1, 1]},
        "rho_a-1e308": {"material.rho_a": 1e308},
        "L_a-1e308": {"lights[0].L_a": [1e308, 1, 1]},
        "background-1e308": {"background": [1e308, 0, 0]},
        "found-direction-1e300": {"lights[0]": {"type": "directional", "direction": [1e300, 1e300, 0]}},
        "found-rho_s-L_s-product-1e60": {"material.rho_s": 1e30, "lights[0].L_s": [1e30, 1, 1]},
    }.items():
        fields = [re.split(r"\[0\]$", k)[0] if k.endswith("]") else k for k in change]

        def check(files, fit_case, tmp_path, change=change, fields=fields):
            _render_rule(S("phong", **change), fields)

        cases[case_id] = check

    @case("fit-target-1e30")
    def _(files, fit_case, tmp_path):
        _fit_rule(fit_case, fit_case[1][..., :3] * np.float32(1e30), ["target"])

    @case("fit-target-minus-1e30")
    def _(files, fit_case, tmp_path):
        _fit_rule(fit_case, fit_case[1][..., :3] * np.float32(-1e30), ["target"])

    @case("fit-target-int64-2^62")
    def _(files, fit_case, tmp_path):
        _fit_rule(fit_case, np.full((4, 5, 3), 2**62, np.int64), ["target"])

    @case("cli-fit-target-1e30")
    def _(files, fit_case, tmp_path):
        from phongfit import _cli

        np.save(tmp_path / "t.npy", fit_case[1][..., :3] * np.float32(1e30))
        (tmp_path / "s.json").write_text(json.dumps(_scene("phong", material={"rho_a": 0.3, "rho_d": 0.3, "rho_s": 0.6, "shininess": 20.0})))
        with jax.enable_x64(False):  # float32, as the console script runs
            code = _cli.main(["fit", str(tmp_path / "s.json"), "--target", str(tmp_path / "t.npy"), "--out", str(tmp_path / "r.json")])
        if code == 0:
            result = json.loads((tmp_path / "r.json").read_text())
            assert isinstance(result["rmse"], float) and math.isfinite(result["rmse"]), result["rmse"]
        else:
            assert code == 2 and not (tmp_path / "r.json").exists()

    @case("fit-max-steps-0")
    def _(files, fit_case, tmp_path):
        _fit_refused(["max_steps"], {"max_steps": 0})

    @case("fit-max-steps-minus-1")
    def _(files, fit_case, tmp_path):
        _fit_refused(["max_steps"], {"max_steps": -1})

    # Hangs and memory: refused in well under a second, or done within the bound
    @case("render-16384-square")
    def _(files, fit_case, tmp_path):
        _refused_scene(files, S("phong", **{"camera.width": 16384, "camera.height": 16384}), ["camera.width", "camera.height", "camera"])

    @case("uv-sphere-3000-by-3000")
    def _(files, fit_case, tmp_path):
        d = S("phong", mesh={"builtin": "uv_sphere", "rings": 3000, "segments": 3000})
        _refused_scene(files, d, ["mesh.rings", "mesh.segments", "mesh"])  # "mesh": a limit on the product

    @case("lights-500-compile")
    def _(files, fit_case, tmp_path):
        """The traced program does not grow with the light count (so 500 lights
        compile as fast as 2): 12 lights trace to as many equations as 2."""
        sizes = {}
        for n in (2, 12):
            d = S("phong")
            d["lights"] = [dict(d["lights"][0], position=[2, 2, 3 + i]) for i in range(n)]
            scene = pf.Scene.from_dict(d)
            sizes[n] = _jaxpr_size(jax.make_jaxpr(lambda s: pf.render(s, dtype=jnp.float32))(scene).jaxpr)
        assert sizes[12] - sizes[2] <= 10, sizes  # at most one equation per extra light

    @case("scene-300k-lights")
    def _(files, fit_case, tmp_path):
        result = _bounded.run("case_many_lights", 300_000, timeout=_timeout(12), max_mb=4000)
        assert result["kind"] in ("ok", "raised"), f"{result['kind']} after {result['seconds']:.1f} s, {result['peak_mb']:.0f} MB"
        if result["kind"] == "raised":
            check_refusal(result, ["lights"], within=5.0)  # building the 300k-light dict takes ~0.5 s of it
        else:
            assert result["value"]["finite"]

    @case("scene-path-fifo")
    def _(files, fit_case, tmp_path):
        os.mkfifo(tmp_path / "scene.json")
        result = _bounded.run("case_load", str(tmp_path / "scene.json"), timeout=_timeout(3))
        assert result["kind"] == "raised", result
        assert check_refusal(result) == str(tmp_path / "scene.json")

    @case("scene-path-dev-zero")
    def _(files, fit_case, tmp_path):
        result = _bounded.run("case_load", "/dev/zero", timeout=_timeout(3), max_mb=300)
        assert result["kind"] == "raised", result
        assert check_refusal(result) == "/dev/zero"

    @case("obj-300k-faces")
    def _(files, fit_case, tmp_path):
        """300k faces, each with its own normal (`f a//k b//k c//k`): read in under
        10 s (51 s in the issue's run; 2-4 s now on a loaded 2-core machine)."""
        (tmp_path / "big.obj").write_text(_grid_obj(300_000, face_normals=True))
        result = _bounded.run("case_mesh_file", str(tmp_path / "big.obj"), timeout=_timeout(10.0), max_mb=3000)
        assert result["kind"] == "ok", f"{result['kind']} ({result['seconds']:.1f} s)"
        assert result["value"]["faces"] == 300_000 and result["seconds"] < 10.0, result

    @case("png16-paeth-512")
    def _(files, fit_case, tmp_path):
        """A 512 x 512 16-bit Paeth-filtered PNG decodes in under 4 seconds (the
        per-pixel loop: 1.8 s on an idle machine, 16.7 s in the issue's run; the
        codec 0.1-0.4 s, and 1.37 s once in a full suite whose two workers and a
        Dask test's workers shared the 2 cores, hence 4 s, not 1)."""
        rng = np.random.default_rng(1)
        rgb = rng.integers(0, 65536, size=(512, 512, 3), dtype=np.uint16)
        (tmp_path / "p.png").write_bytes(_png16_paeth(rgb))
        result = _bounded.run("case_image_file", str(tmp_path / "p.png"), encoding="linear", timeout=_timeout(4.0))
        assert result["kind"] == "ok", f"{result['kind']} ({result['seconds']:.1f} s)"
        assert tuple(result["value"]["shape"]) == (512, 512, 3) and result["seconds"] < 4.0, result

    # Signals and files (tests/test_signals.py has more variants)
    @case("sigint-during-start-up-lost")
    def _(files, fit_case, tmp_path):
        _signal_run(tmp_path, "import_swallowed", signal.SIGINT)

    @case("sigterm-during-exr-write-leaves-tmp")
    def _(files, fit_case, tmp_path):
        _signal_run(tmp_path, "write", signal.SIGTERM)

    @case("plot-pdf-gets-png-bytes")
    def _(files, fit_case, tmp_path):
        pf.plot_fit_report(None, np.zeros((3, 4, 3)), _PlotResult(), tmp_path / "r.pdf")
        assert (tmp_path / "r.pdf").read_bytes().startswith(b"%PDF-")

    # Messages that do not name the field
    @case("mesh-seed-minus-1-message")
    def _(files, fit_case, tmp_path):
        check_refusal(outcome_of(pf.Scene.from_dict, S("phong", mesh={"builtin": "blob", "subdivisions": 0, "seed": -1})), ["mesh.seed"])

    @case("from-dict-list-message")
    def _(files, fit_case, tmp_path):
        assert check_refusal(outcome_of(pf.Scene.from_dict, [S("phong")])) == "scene"

    @case("png16-truncated-message")
    def _(files, fit_case, tmp_path):
        """A 16-bit PNG whose image data holds half its rows."""
        (tmp_path / "t.png").write_bytes(_png16_paeth(np.full((16, 16, 3), 1000, np.uint16), rows=8))
        assert check_refusal(outcome_of(pf.load_image, tmp_path / "t.png", encoding="linear")) == str(tmp_path / "t.png")

    @case("ply-1e9-vertices-message")
    def _(files, fit_case, tmp_path):
        header = "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\nproperty float z\n"
        header += "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        (tmp_path / "bomb.ply").write_bytes(header.encode() + bytes(64))
        result = _bounded.run("case_mesh_file", str(tmp_path / "bomb.ply"), timeout=_timeout(3), max_mb=1500)
        check_refusal(result)
        assert "vertex" in result["message"].lower() and "no faces" not in result["message"], result["message"]

    @case("stl-4e9-triangles-message")
    def _(files, fit_case, tmp_path):
        (tmp_path / "bomb.stl").write_bytes(b"\0" * 80 + struct.pack("<I", 4_000_000_000) + bytes(100))
        result = _bounded.run("case_mesh_file", str(tmp_path / "bomb.stl"), timeout=_timeout(3), max_mb=1500)
        check_refusal(result)
        assert "triangle" in result["message"].lower() and "module" not in result["message"], result["message"]

    @case("fit-target-list-read-as-rows")
    def _(files, fit_case, tmp_path):
        """A nested list is one image (or refused naming `target`), not one target per row."""
        start, target, _ = fit_case
        outcome = outcome_of(pf.fit, start, target.tolist(), dtype=jnp.float32, free=("rho_d",))
        if outcome["kind"] == "raised":
            check_refusal(outcome, ["target"])
            assert "4 target(s)" not in outcome["message"], outcome["message"]
        else:
            _check_fit_result(outcome["value"])

    # Found by this suite
    @case("found-fit-progress-not-callable")
    def _(files, fit_case, tmp_path):
        _fit_refused(["progress"], {"progress": 3})

    @case("found-fit-truth-str")
    def _(files, fit_case, tmp_path):
        _fit_refused(["truth"], {"truth": "x"})

    @case("found-fit-truth-partial")
    def _(files, fit_case, tmp_path):
        """A truth that gives only some of the material: used for those (or refused naming `truth`)."""
        start, target, _ = fit_case
        outcome = outcome_of(pf.fit, start, target, dtype=jnp.float32, truth={"rho_d": 0.6})
        if outcome["kind"] == "raised":
            check_refusal(outcome, ["truth"])
        else:
            _check_fit_result(outcome["value"])

    @case("found-fit-saturation-nan")
    def _(files, fit_case, tmp_path):
        """saturation=NaN (no pixel is ever saturated) is refused, not ignored."""
        _fit_refused(["saturation"], {"saturation": math.nan})

    @case("found-fit-max-steps-str")
    def _(files, fit_case, tmp_path):
        _fit_refused(["max_steps"], {"max_steps": "5"})

    @case("found-fit-rtol-negative")
    def _(files, fit_case, tmp_path):
        _fit_refused(["rtol"], {"rtol": -1.0})

    @case("found-fit-scene-None")
    def _(files, fit_case, tmp_path):
        check_refusal(outcome_of(pf.fit, None, fit_case[1]), ["scene", "scenes"])

    @case("found-fit-no-scenes")
    def _(files, fit_case, tmp_path):
        check_refusal(outcome_of(pf.fit, [], []), ["scene", "scenes", "target"])

    @case("found-render-dict")
    def _(files, fit_case, tmp_path):
        check_refusal(outcome_of(pf.render, S("phong")), ["scene"])

    @case("found-render-dtype-int32")
    def _(files, fit_case, tmp_path):
        """Refused, not rendered in float64."""
        check_refusal(_bounded.run("case_render", S("phong"), dtype=np.int32, timeout=_timeout(2.5)), ["dtype"])

    @case("found-empty-top-level-key")
    def _(files, fit_case, tmp_path):
        """A scene with the key "" is refused with a message that names it."""
        d = S("phong")
        d[""] = 1
        message = check_refusal(outcome_of(pf.Scene.from_dict, d)) and outcome_of(pf.Scene.from_dict, d)["message"]
        assert message.startswith(('"": ', "'': ")), message

    @case("found-mesh-path-nul")
    def _(files, fit_case, tmp_path):
        """A NUL byte in mesh.path: refused naming mesh.path (os.stat raises ValueError)."""
        check_refusal(outcome_of(pf.Scene.from_dict, S("phong", mesh={"path": "tet.obj\x00x"}), str(files)), ["mesh.path"])

    @case("found-blob-amplitude-1e300")
    def _(files, fit_case, tmp_path):
        """A builder parameter whose vertices overflow: refused naming it (not a
        numpy overflow warning and a mesh of inf)."""
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _render_rule(S("phong", mesh={"builtin": "blob", "subdivisions": 0, "amplitude": 1e300}), ["mesh.amplitude"])

    return cases


ISSUE_CASES = _issue_cases()


@pytest.mark.parametrize(
    "case_id", [pytest.param(k, marks=_xfail_if_open(k), id=k) for k in ISSUE_CASES]
)
def test_issue_13(case_id, files, fit_case, tmp_path):
    _CASE["open"] = case_id in OPEN
    try:
        ISSUE_CASES[case_id](files, fit_case, tmp_path)
    finally:
        _CASE["open"] = False


def _open_findings(open_items: dict, cli_open: dict) -> list[str]:
    """One line per finding still open (or naming no case): what
    `test_no_finding_is_open` reports."""
    lines = [f"{k}: open ({why})" for k, why in open_items.items()]
    lines += [f"{k}: open on the command line ({why})" for k, why in cli_open.items()]
    lines += [f"{k}: names no case of test_issue_13" for k in open_items if k not in ISSUE_CASES]
    lines += [f"{k}: names no case of test_cli_hostile_command_line" for k in cli_open if k not in {c[0] for c in CLI_CASES}]
    return lines


def test_no_finding_is_open():
    """Every finding of the fuzzing run is fixed: an id left in `OPEN` or
    `CLI_OPEN` (its case xfails, and the fuzzers stay off its class of input)
    fails here until the fix lands and the entry goes."""
    assert _open_findings(OPEN, CLI_OPEN) == []


def test_an_open_finding_fails_the_check():
    """The check above can fail: a planted open item (real or misspelt) is reported."""
    assert _open_findings({"int-literal-too-large-for-float": LEAD_SCENE}, {}) == [
        f"int-literal-too-large-for-float: open ({LEAD_SCENE})"
    ]
    assert len(_open_findings({"no-such-case": LEAD_SCENE}, {"scene-bigint": IO})) == 3


# -- the command line: 81 hostile command lines --------------------------------------


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    (d / "in").mkdir()
    i = d / "in"
    (i / "scene.json").write_text(json.dumps(BASES["phong"]))
    (i / "tet.obj").write_text(TET_OBJ)
    target = np.full((4, 5, 4), 0.5, np.float32)
    np.save(i / "t.npy", target)
    np.save(i / "wrong.npy", target[:3])
    np.save(i / "bool.npy", target > 0)
    np.save(i / "flat.npy", target[..., 0])
    np.save(i / "object.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    (i / "empty.npy").write_bytes(b"")
    (i / "garbage.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    (i / "half.exr").write_bytes(b"v/1\x01" + bytes(30))
    (i / "empty.json").write_text("")
    (i / "bad.json").write_text('{"mesh": ')
    (i / "binary.json").write_bytes(bytes(range(256)))
    (i / "utf16.json").write_bytes(json.dumps(BASES["phong"]).encode("utf-16"))
    (i / "latin1.json").write_bytes(json.dumps(BASES["phong"]).replace("phong", "ph\u00f6ng").encode("latin-1"))
    (i / "list.json").write_text("[1, 2]")
    (i / "null.json").write_text("null")
    (i / "bigint.json").write_text(json.dumps(BASES["phong"]).replace('"fov_y": 40.0', '"fov_y": 1' + "0" * 5000))
    (i / "deep.json").write_text('{"mesh": ' + "[" * 1000 + "]" * 1000 + "}")
    (i / "unknown.json").write_text(json.dumps(_scene("phong", **{"camera.zoom": 2})))
    (i / "nan.json").write_text(json.dumps(_scene("phong", **{"material.rho_d": math.nan})))
    (i / "nomesh.json").write_text(json.dumps(_scene("phong", mesh={"path": "gone.obj"})))
    (i / "folder-mesh.json").write_text(json.dumps(_scene("phong", mesh={"path": "folder.obj"})))
    (i / "folder.obj").mkdir()
    (i / "fifo-mesh.json").write_text(json.dumps(_scene("phong", mesh={"path": "fifo.obj"})))
    (i / "zero-mesh.json").write_text(json.dumps(_scene("phong", mesh={"path": "/dev/zero"})))
    (i / "null-mesh.json").write_text(json.dumps(_scene("phong", mesh={"path": "/dev/null"})))
    os.mkfifo(i / "fifo.obj")
    os.mkfifo(i / "fifo.json")
    os.mkfifo(i / "fifo.npy")
    os.mkfifo(i / "fifo.png")
    os.symlink(i / "loop-b.json", i / "loop-a.json")
    os.symlink(i / "loop-a.json", i / "loop-b.json")
    os.symlink(i / "gone.json", i / "dangling.json")
    (i / "afile").write_text("x")
    (i / "folder.json").mkdir()
    (i / "folder.npy").mkdir()
    return d


def _cli_cases():
    """(id, argv with {in}/{out} placeholders, expected): "usage" (argparse), or
    words the one line must hold."""
    S, T, O, R = "{in}/scene.json", "{in}/t.npy", "{out}/o.png", "{out}/r.json"
    usage = "usage"
    render = lambda *a: ["render", *a]  # noqa: E731
    fit = lambda *a: ["fit", *a]  # noqa: E731
    c = [
        # argparse
        ("no-command", [], usage), ("unknown-command", ["paint"], usage),
        ("render-no-out", render(S), usage), ("render-out-no-value", render(S, "--out"), usage),
        ("backend-vulkan", render(S, "--out", O, "--backend", "vulkan"), usage),
        ("spp-0", render(S, "--out", O, "--spp", "0"), usage),
        ("seed-negative", render(S, "--out", O, "--seed", "-1"), usage),
        ("supersample-negative", render(S, "--out", O, "--supersample", "-1"), usage),
        ("supersample-float", render(S, "--out", O, "--supersample", "1e3"), usage),
        ("supersample-huge", render(S, "--out", O, "--supersample", "9" * 5000), usage),
        ("shading-toon", render(S, "--out", O, "--shading", "toon"), usage),
        ("unknown-flag", render(S, "--out", O, "--bogus-flag"), usage),
        ("extra-positional", render(S, "extra", "--out", O), usage),
        ("fit-no-target", fit(S, "--out", R), "give SCENE.json --target IMG, or --photometric-stereo FOLDER"),
        ("max-steps-0", fit(S, "--target", T, "--out", R, "--max-steps", "0"), usage),
        ("max-steps-float", fit(S, "--target", T, "--out", R, "--max-steps", "2.5"), usage),
        ("demo-unknown-flag", ["demo", "--bogus"], usage),
        # the scene path
        ("scene-missing", render("{in}/none.json", "--out", O), "cannot read the scene file"),
        ("scene-folder", render("{in}/folder.json", "--out", O), "{in}/folder.json"),
        ("scene-fifo", render("{in}/fifo.json", "--out", O), "{in}/fifo.json"),
        ("scene-dev-zero", render("/dev/zero", "--out", O), "/dev/zero"),
        ("scene-dev-null", render("/dev/null", "--out", O), "/dev/null"),
        ("scene-empty", render("{in}/empty.json", "--out", O), "not valid JSON"),
        ("scene-truncated", render("{in}/bad.json", "--out", O), "not valid JSON"),
        ("scene-binary", render("{in}/binary.json", "--out", O), "{in}/binary.json"),
        ("scene-utf16", render("{in}/utf16.json", "--out", O), "{in}/utf16.json"),
        ("scene-latin1", render("{in}/latin1.json", "--out", O), "{in}/latin1.json"),
        ("scene-list", render("{in}/list.json", "--out", O), "{in}/list.json"),
        ("scene-null", render("{in}/null.json", "--out", O), "{in}/null.json"),
        ("scene-bigint", render("{in}/bigint.json", "--out", O), "{in}/bigint.json: an integer literal of 5001 digits"),
        ("scene-deep", render("{in}/deep.json", "--out", O), "{in}/deep.json: arrays and objects nested more than 100 deep"),
        ("scene-symlink-loop", render("{in}/loop-a.json", "--out", O), "{in}/loop-a.json"),
        ("scene-dangling-symlink", render("{in}/dangling.json", "--out", O), "{in}/dangling.json"),
        ("scene-name-too-long", render("{in}/" + "a" * 300 + ".json", "--out", O), "cannot read the scene file"),
        ("scene-under-a-file", render("{in}/afile/scene.json", "--out", O), "cannot read the scene file"),
        ("scene-unknown-key", render("{in}/unknown.json", "--out", O), "camera.zoom: unknown key"),
        ("scene-nan", render("{in}/nan.json", "--out", O), "material.rho_d: must be finite"),
        ("mesh-missing", render("{in}/nomesh.json", "--out", O), "mesh.path"),
        ("mesh-folder", render("{in}/folder-mesh.json", "--out", O), "mesh.path"),
        ("mesh-fifo", render("{in}/fifo-mesh.json", "--out", O), "mesh.path"),
        ("mesh-dev-zero", render("{in}/zero-mesh.json", "--out", O), "mesh.path"),
        ("mesh-dev-null", render("{in}/null-mesh.json", "--out", O), "mesh.path"),
        # --out
        ("out-bmp", render(S, "--out", "{out}/o.bmp"), "unsupported extension '.bmp'"),
        ("out-no-extension", render(S, "--out", "{out}/o"), "unsupported extension"),
        ("out-missing-folder", render(S, "--out", "{out}/none/o.png"), "does not exist"),
        ("out-is-a-folder", render(S, "--out", "{out}/folder.png"), "is a folder"),
        ("out-under-a-file", render(S, "--out", "{in}/afile/o.png"), "does not exist"),
        ("out-in-proc", render(S, "--out", "/proc/o.png"), "/proc/o.png"),

        # render options
        ("components-glow", render(S, "--out", O, "--components", "ambient,glow"), "--components[1]: unknown value \"glow\""),
        ("components-empty", render(S, "--out", O, "--components", ""), "--components"),

        ("components-repeated", render(S, "--out", O, "--components", "diffuse,diffuse"), "--components: a value is repeated"),
        ("spp-with-jax", render(S, "--out", O, "--spp", "4"), "--spp, --seed and --bsdf"),
        ("bsdf-with-jax", render(S, "--out", O, "--bsdf", "diffuse"), "--spp, --seed and --bsdf"),
        # fit: --out and --plot
        ("fit-out-txt", fit(S, "--target", T, "--out", "{out}/r.txt"), "use a .json file name"),
        ("fit-out-folder", fit(S, "--target", T, "--out", "{out}/folder.json"), "is a folder"),
        ("fit-out-missing-folder", fit(S, "--target", T, "--out", "{out}/none/r.json"), "does not exist"),
        ("plot-jpg", fit(S, "--target", T, "--out", R, "--plot", "{out}/p.jpg"), "--plot"),
        ("plot-missing-folder", fit(S, "--target", T, "--out", R, "--plot", "{out}/none/p.png"), "--plot"),
        ("plot-is-a-folder", fit(S, "--target", T, "--out", R, "--plot", "{out}/folder.png"), "--plot"),
        # fit: the target and the mask
        ("target-missing", fit(S, "--target", "{in}/none.npy", "--out", R), "{in}/none.npy"),
        ("target-folder", fit(S, "--target", "{in}/folder.npy", "--out", R), "{in}/folder.npy"),
        ("target-fifo", fit(S, "--target", "{in}/fifo.npy", "--out", R), "{in}/fifo.npy"),
        ("target-fifo-png", fit(S, "--target", "{in}/fifo.png", "--out", R), "{in}/fifo.png"),
        ("target-tiff", fit(S, "--target", "{in}/t.tiff", "--out", R), "--target"),
        ("target-garbage-png", fit(S, "--target", "{in}/garbage.png", "--out", R), "{in}/garbage.png"),
        ("target-half-exr", fit(S, "--target", "{in}/half.exr", "--out", R), "{in}/half.exr"),
        ("target-empty-npy", fit(S, "--target", "{in}/empty.npy", "--out", R), "{in}/empty.npy"),
        ("target-object-npy", fit(S, "--target", "{in}/object.npy", "--out", R), "{in}/object.npy"),
        ("target-wrong-size", fit(S, "--target", "{in}/wrong.npy", "--out", R), "--target"),
        ("target-2d", fit(S, "--target", "{in}/flat.npy", "--out", R), "{in}/flat.npy"),
        ("target-bool-npy", fit(S, "--target", "{in}/bool.npy", "--out", R), "{in}/bool.npy: expected a numeric array"),
        ("mask-missing", fit(S, "--target", T, "--out", R, "--mask", "{in}/none.npy"), "{in}/none.npy"),
        ("mask-wrong-size", fit(S, "--target", T, "--out", R, "--mask", "{in}/wrong.npy"), "--mask"),
        ("mask-fifo", fit(S, "--target", T, "--out", R, "--mask", "{in}/fifo.npy"), "{in}/fifo.npy"),
        # fit: --free, --solver
        ("free-rho_x", fit(S, "--target", T, "--out", R, "--free", "rho_a,rho_x"), "--free: unknown parameter 'rho_x'"),
        ("free-empty", fit(S, "--target", T, "--out", R, "--free", ""), "--free"),
        ("free-repeated", fit(S, "--target", T, "--out", R, "--free", "rho_d,rho_d"), "--free: a name is repeated"),
        ("free-light-9", fit(S, "--target", T, "--out", R, "--free", "lights[9].L_d"), "free: lights[9].L_d"),
        ("free-product", fit(S, "--target", T, "--out", R, "--free", "rho_d,L_d"), "free: rho_d and L_d"),
        ("solver-bogus", fit(S, "--target", T, "--out", R, "--solver", "bogus"), "solver: unknown value 'bogus'"),
        ("fit-scene-missing", fit("{in}/none.json", "--target", T, "--out", R), "cannot read the scene file"),
    ]  # fmt: skip
    return c


CLI_CASES = _cli_cases()
CLI_OPEN: dict = {}


def test_cli_case_count():
    assert len(CLI_CASES) == 81 and len({c[0] for c in CLI_CASES}) == 81


def _listing(d):
    return sorted(os.listdir(d))


@pytest.mark.parametrize(
    "case_id, argv, expected",
    [pytest.param(*c, id=c[0], marks=[pytest.mark.xfail(strict=True, reason=CLI_OPEN[c[0]])] if c[0] in CLI_OPEN else []) for c in CLI_CASES],
)
def test_cli_hostile_command_line(cli_dir, tmp_path, case_id, argv, expected):
    """Exit status 2 and one line naming the culprit (argparse: its usage
    message), nothing written, in a bounded child, in seconds (no compilation)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "folder.png").mkdir()
    (out / "folder.json").mkdir()
    (out / "o.png").write_bytes(b"old")  # an existing --out must survive
    before = _listing(out), _listing(cli_dir / "in")
    fill = lambda s: s.replace("{in}", str(cli_dir / "in")).replace("{out}", str(out))  # noqa: E731
    result = _bounded.run("case_cli", [fill(a) for a in argv], cwd=str(tmp_path), timeout=3 if case_id in CLI_OPEN else 30, max_mb=1500)
    assert result["kind"] == "ok", f"{result['kind']}: {result.get('message')} ({result['seconds']:.1f} s, {result['peak_mb']:.0f} MB)"
    code, stdout, err = result["value"]["code"], result["value"]["out"], result["value"]["err"]
    assert code == 2, (code, err)
    assert stdout == ""
    if expected == "usage":
        assert "usage:" in err and err.rstrip("\n").splitlines()[-1].startswith("phongfit"), err
    else:
        assert err.count("\n") == 1 and err.startswith("phongfit: error: "), err
        assert fill(expected) in err, err
        assert "Traceback" not in err and "unexpected" not in err
        assert result["seconds"] < REFUSE_WITHIN
    assert (_listing(out), _listing(cli_dir / "in")) == before
    assert (out / "o.png").read_bytes() == b"old"
