"""Compiled programs kept between processes (docs/conventions.md section 9): on by
default in $PHONGFIT_CACHE_DIR, off with PHONGFIT_CACHE_DIR=off; a second process
loads the programs the first compiled without tracing them; and the folder cannot
be turned against its user: a foreign or open folder is not used, and an entry that
does not check out (planted, truncated, replaced) is compiled again, never run."""

import ast
import json
import os
import pathlib
import pickle
import re
import shutil
import subprocess
import sys
import threading

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

CODE = """
import json, jax, numpy as np
traces = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, fun_name="", **kw:
        traces.append(fun_name) if name.endswith("jaxpr_trace_duration") and fun_name != "call" else None)
import phongfit as pf
scene = pf.default_scene(mesh={"builtin": "icosphere", "subdivisions": 1}, camera={"width": 12, "height": 10})
target = np.asarray(pf.render(scene.replace(material={"rho_d": 0.5})))
r = pf.fit(scene, target, free=["rho_d"])
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir, "compile": r.compile_seconds,
                  "traces": len(traces), "material": r.material}))
"""

# README.md's "Ten lines of Python" (less the file write), run with warnings as
# errors: a warning from JAX or phongfit about the cache would fail it. Traces of
# `call` are those of a loaded program's wrapper (`jax.jit(exported.call)`): they
# run no phongfit code.
README_JOB = """
import json, jax
traces = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, fun_name="", **kw:
        traces.append(fun_name) if name.endswith("jaxpr_trace_duration") and fun_name != "call" else None)
import phongfit as pf
scene = pf.default_scene()
target = pf.render(scene.replace(material={"rho_d": 0.7, "rho_s": 0.4, "shininess": 40}))
result = pf.fit(scene, target)
img = pf.render(scene, shading="flat", components=("specular",))
geom = pf.transform(pf.to_jax(scene))
frags = pf.rasterize(geom.pos_clip, scene.mesh.faces, (256, 256))
print(json.dumps({"material": result.material, "rmse": result.rmse, "traces": len(traces),
                  "dir": jax.config.jax_compilation_cache_dir}))
"""
TRUTH = {"rho_d": 0.7, "rho_s": 0.4, "shininess": 40.0}


class _Payload:
    """Unpickled, it creates the file `path` (what a planted entry would do)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _run(env_value, tmp_path, code=CODE, extra_env=None):
    env = {**os.environ, "PHONGFIT_CACHE_DIR": env_value, "JAX_PLATFORMS": "cpu", **(extra_env or {})}
    out = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=900)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def _readme(folder, tmp_path):
    """The README job in a fresh process, with an empty HOME and working folder that
    must stay empty; its result (the material checked) and stderr."""
    home, work = tmp_path / "home", tmp_path / "work"
    home.mkdir(exist_ok=True)
    work.mkdir(exist_ok=True)
    result, stderr = _run(str(folder), work, README_JOB, {"HOME": str(home)})
    for name, value in TRUTH.items():
        assert result["material"][name] == pytest.approx(value, rel=1e-3), result
    assert result["rmse"] < 1e-4
    assert _files(home) == [] and _files(work) == []  # nothing written beside the cache
    return result, stderr


def _files(folder):
    folder = pathlib.Path(folder)
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def warm_folder(tmp_path_factory):
    """A cache folder filled by one README job (copied by each test that spoils it)."""
    base = tmp_path_factory.mktemp("warm")
    folder = base / "cache"
    _readme(folder, base)
    return folder


def _copy(warm, tmp_path):
    folder = tmp_path / "cache"
    shutil.copytree(warm, folder)
    return folder


def _assert_checks_out(folder):
    """Every entry is phongfit's again: programs and meshes with their header, JAX's
    entries each with a digest that matches."""
    from phongfit import _cache

    for name in _files(folder / "programs") + [f"../meshes/{m}" for m in _files(folder / "meshes")]:
        assert (folder / "programs" / name).read_bytes().startswith(_cache._MAGIC), name
    xla = _files(folder / "xla")
    assert xla
    for name in xla:
        record = json.loads((folder / "xla-digests" / (name + ".json")).read_text())
        assert record["sha256"] == _cache._digest_of(str(folder / "xla" / name))


def test_the_payload_would_run(tmp_path):
    """The planted pickle is live: loading it creates its file (so the tests below,
    which check that the file never appears, can fail)."""
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(_Payload(marker))).close()
    assert marker.exists()


@pytest.mark.slow
def test_a_fresh_folder_is_made_private_and_kept(tmp_path):
    folder = tmp_path / "new" / "cache"  # neither exists yet
    first, stderr = _readme(folder, tmp_path)
    assert "phongfit" not in stderr
    assert first["dir"] == str(folder / "xla")
    for sub in ("", "programs", "xla", "xla-digests", "meshes"):
        assert (folder / sub).stat().st_mode & 0o777 == 0o700, sub
    assert len(_files(folder / "programs")) >= 8  # render, visibility, fit (3), transform, rasterize (2)
    assert _files(folder / "xla") and len(_files(folder / "xla-digests")) == len(_files(folder / "xla"))
    _assert_checks_out(folder)
    second, _ = _readme(folder, tmp_path)
    assert second["traces"] == 0  # loaded, not traced


@pytest.mark.slow
def test_every_file_replaced_by_a_pickle_never_runs(warm_folder, tmp_path):
    folder = _copy(warm_folder, tmp_path)
    marker = tmp_path / "ran"
    payload = pickle.dumps(_Payload(marker))
    names = _files(folder)
    assert len(names) > 10
    for name in names:
        (folder / name).write_bytes(payload)
    result, stderr = _readme(folder, tmp_path)
    assert not marker.exists()
    assert result["traces"] > 0  # compiled again
    _assert_checks_out(folder)
    assert all((folder / name).read_bytes() != payload for name in _files(folder))


@pytest.mark.slow
def test_planted_entries_never_run(warm_folder, tmp_path):
    """New files with the names phongfit and JAX use, and one program replaced."""
    folder = _copy(warm_folder, tmp_path)
    marker = tmp_path / "ran"
    payload = pickle.dumps(_Payload(marker))
    env = next((folder / "programs").iterdir())
    (env / ("0" * 40 + ".pfx")).write_bytes(payload)
    (folder / "xla" / ("jit_call-" + "0" * 64 + "-cache")).write_bytes(payload)
    (folder / "xla-digests" / "bogus.json").write_bytes(payload)
    (folder / "meshes" / ("0" * 32 + ".npz")).write_bytes(payload)
    victim = sorted(env.iterdir())[-1]
    victim.write_bytes(payload)
    result, _ = _readme(folder, tmp_path)
    assert not marker.exists()
    assert not (folder / "xla" / ("jit_call-" + "0" * 64 + "-cache")).exists()  # removed before JAX could load it
    assert victim.read_bytes().startswith(b"phongfit-cache-entry\n")  # replaced by a fresh one


@pytest.mark.slow
def test_truncated_entries_are_compiled_again(warm_folder, tmp_path):
    folder = _copy(warm_folder, tmp_path)
    for name in _files(folder):
        data = (folder / name).read_bytes()
        (folder / name).write_bytes(data[: len(data) // 2])
    result, _ = _readme(folder, tmp_path)
    assert result["traces"] > 0
    _assert_checks_out(folder)
    again, _ = _readme(folder, tmp_path)
    assert again["traces"] == 0  # the replacements load


def _refused(folder, tmp_path, why):
    before = _files(folder)
    result, stderr = _readme(folder, tmp_path)
    assert result["dir"] is None  # JAX's cache left off
    assert _files(folder) == before  # nothing written there
    lines = [ln for ln in stderr.splitlines() if "cache folder" in ln]
    assert len(lines) == 1, stderr
    assert str(folder) in lines[0] and re.search(why, lines[0]), lines[0]


@pytest.mark.slow
def test_an_open_folder_is_not_used(tmp_path):
    folder = tmp_path / "open"
    folder.mkdir()
    folder.chmod(0o777)
    _refused(folder, tmp_path, "group or others can write it")
    assert folder.stat().st_mode & 0o777 == 0o777


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown to another user needs root")
def test_a_foreign_folder_is_not_used(warm_folder, tmp_path):
    folder = _copy(warm_folder, tmp_path)  # a full folder: none of it may be read
    marker = tmp_path / "ran"
    for name in _files(folder):
        (folder / name).write_bytes(pickle.dumps(_Payload(marker)))
    os.chown(folder, 12345, 12345)
    _refused(folder, tmp_path, "owned by another user")
    assert not marker.exists()


def test_an_open_subfolder_refuses_the_cache(tmp_path, caplog):
    from phongfit import _cache

    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    (folder / "xla").mkdir()
    (folder / "xla").chmod(0o757)
    sub, reason = _cache._verdict(str(folder))
    assert sub == str(folder / "xla") and "others can write" in reason
    assert _cache._verdict(str(tmp_path / "fresh")) == (str(tmp_path / "fresh"), None)
    assert (tmp_path / "fresh").stat().st_mode & 0o777 == 0o700


def test_entries_are_checked(tmp_path):
    from phongfit import _cache

    path = str(tmp_path / "e")
    _cache.write_entry(path, "mesh", "key", b"payload" * 100, extra=[1, 2])
    payload, header = _cache.read_entry(path, "mesh", "key")
    assert payload == b"payload" * 100 and header["extra"] == [1, 2]
    data = pathlib.Path(path).read_bytes()
    spoilt = {
        "truncated": data[:-1],
        "payload changed": data[:-1] + b"X",
        "header changed": data.replace(b'"extra":[1,2]', b'"extra":[1,3]'),
        "empty": b"",
        "a pickle": pickle.dumps(_Payload(tmp_path / "ran")),
    }
    for what, bad in spoilt.items():
        pathlib.Path(path).write_bytes(bad)
        with pytest.raises(ValueError):
            _cache.read_entry(path, "mesh", "key")
        assert not (tmp_path / "ran").exists(), what
    pathlib.Path(path).write_bytes(data)
    for kind, key in (("program", "key"), ("mesh", "another key")):
        with pytest.raises(ValueError):
            _cache.read_entry(path, kind, key)


def test_output_structures_round_trip():
    import jax
    import jax.numpy as jnp

    from phongfit import _cache
    from phongfit._geometry import Geometry

    x, y = jnp.zeros((5, 3)), jnp.zeros((5, 4))
    out = (x, [x, None], {"a": x}, Geometry(x, x, y))
    data = json.loads(json.dumps(_cache._encode(out)))
    treedef = jax.tree_util.tree_structure(out)
    assert _cache._structure(data, treedef.num_leaves) == treedef
    with pytest.raises(_cache._Unstorable):
        _cache._encode(object())


# -- no private APIs, no pickle ---------------------------------------------------------

_PICKLE = ("pickle", "cPickle", "_pickle", "copyreg", "dill", "cloudpickle", "shelve", "marshal", "joblib")
_PRIVATE_OWNERS = ("equinox", "eqx", "optimistix", "optx", "lineax", "lx")


def _forbidden_module(name: str) -> str | None:
    parts = name.split(".")
    private = any(p.startswith("_") and not p.startswith("__") for p in parts[1:])
    if parts[:2] == ["jax", "_src"] or (parts[0] == "jaxlib" and private):
        return "a private JAX module"
    if "serialize_executable" in parts:
        return "jax.experimental.serialize_executable"
    if parts[0] in _PICKLE:
        return "pickle"
    if parts[0] in _PRIVATE_OWNERS and private:
        return "a private Equinox/Optimistix/Lineax name"
    return None


def _dotted(node) -> str | None:
    names = []
    while isinstance(node, ast.Attribute):
        names.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        return ".".join([node.id, *reversed(names)])
    return None


def forbidden_uses(text: str) -> list[str]:
    """The private-API and pickle uses in a source text: imports, attribute uses,
    `importlib.import_module`/`__import__` of a literal name, `allow_pickle=True`
    (prose in docstrings and comments is not code)."""
    found = []
    for node in ast.walk(ast.parse(text)):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Attribute):
            names = [_dotted(node) or ""]
        elif isinstance(node, ast.Call):
            func = _dotted(node.func) or ""
            if func.endswith(("import_module", "__import__")) and node.args and isinstance(node.args[0], ast.Constant):
                names = [str(node.args[0].value)]
            for kw in node.keywords:
                if kw.arg == "allow_pickle" and not (isinstance(kw.value, ast.Constant) and kw.value.value is False):
                    found.append(f"line {node.lineno}: allow_pickle not False")
        for name in names:
            what = _forbidden_module(name)
            if what:
                found.append(f"line {node.lineno}: {what} ({name})")
    return sorted(set(found))


def test_the_forbidden_names_check_can_fail():
    samples = [
        "from jax._src.lax import linalg",
        "import jax._src.config",
        "x = jax._src.core.Tracer",
        "from jax.experimental import serialize_executable as se",
        "import jax.experimental.serialize_executable",
        "import pickle",
        "def f():\n    import copyreg",
        "data = pickle.load(f)",
        "from equinox._module._flatten import MISSING",
        "x = optimistix._solution.RESULTS",
        "x = eqx._module.Module",
        "from jaxlib import _jax",
        "importlib.import_module('jax._src.lax.linalg')",
        "__import__('pickle')",
        "np.load(path, allow_pickle=True)",
    ]
    for sample in samples:
        assert forbidden_uses(sample), sample
    clean = '"""jax._src and pickle in prose"""\nimport equinox as eqx\nimport jax.export\nnp.load(p, allow_pickle=False)\n'
    assert forbidden_uses(clean) == []


def test_no_private_apis_or_pickle_in_phongfit():
    found = []
    for path in sorted((ROOT / "phongfit").rglob("*.py")):
        found += [f"{path.relative_to(ROOT)}: {f}" for f in forbidden_uses(path.read_text())]
    assert found == []


# -- the cache's other behaviour ----------------------------------------------------------


@pytest.mark.slow
def test_a_second_process_loads_the_programs(tmp_path):
    folder = tmp_path / "cache"
    first, _ = _run(str(folder), tmp_path)
    assert first["dir"] == str(folder / "xla")
    entries = _files(folder / "programs")
    assert len(entries) >= 5  # visibility, shading, precomputation, solve, statistics
    assert first["traces"] >= 5
    second, _ = _run(str(folder), tmp_path)
    assert _files(folder / "programs") == entries  # nothing new was compiled
    assert second["traces"] == 0  # loaded, not traced
    assert second["compile"] < first["compile"]
    assert second["material"] == first["material"]


def test_debug_nans_traces_as_usual(tmp_path):
    folder = tmp_path / "cache"
    _run(str(folder), tmp_path)
    second, _ = _run(str(folder), tmp_path, extra_env={"JAX_DEBUG_NANS": "1"})
    assert second["traces"] >= 5


def test_off_leaves_jax_alone(tmp_path):
    env = {**os.environ, "PHONGFIT_CACHE_DIR": "off", "HOME": str(tmp_path)}
    code = "import jax, phongfit; phongfit.default_scene(); print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "None"
    assert _files(tmp_path) == []


# --- memory maps: compiled programs are dropped before the process runs out ---


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="memory maps are counted on Linux")
def test_clear_caches_frees_the_maps_of_compiled_programs():
    """A render's compiled program holds hundreds of memory maps; `pf.clear_caches`
    gives them back (a process may hold only vm.max_map_count of them)."""
    import gc

    import numpy as np

    import phongfit as pf
    from phongfit import _cache

    # a shape no other test renders, so that a program is compiled here
    scene = pf.default_scene(camera={"width": 37, "height": 29})
    pf.clear_caches()
    gc.collect()
    before = _cache.maps_in_use()
    np.asarray(pf.render(scene))
    held = _cache.maps_in_use()
    assert held > before + 100
    pf.clear_caches()
    gc.collect()
    assert _cache.maps_in_use() < held - 100


def test_past_the_map_budget_the_least_recently_used_half_is_dropped(monkeypatch, caplog):
    import weakref

    from phongfit import _cache

    a, b = _cache.ProgramCache(), _cache.ProgramCache()
    # only these two: the programs earlier tests of this process compiled would be older
    monkeypatch.setattr(_cache, "_ALL_CACHES", weakref.WeakSet([a, b]))
    for i in range(3):
        a.get(("a", i), lambda: object())
        b.get(("b", i), lambda: object())
    a.get(("a", 0), lambda: pytest.fail("a hit builds nothing"))  # now the most recent
    monkeypatch.setattr(_cache, "MAP_BUDGET", 10**9)
    _cache._relieve()
    assert len(a) == len(b) == 3  # under the budget: nothing dropped
    monkeypatch.setattr(_cache, "MAP_BUDGET", 1)
    cleared = []
    monkeypatch.setattr(_cache, "clear_caches", lambda: cleared.append(True))
    with caplog.at_level("INFO", logger="phongfit.cache"):
        _cache._relieve()
    # built a0 b0 a1 b1 a2 b2, then a0 used: the oldest three are b0, a1 and b1
    assert sorted(k for k, _ in a._uses()) == [("a", 0), ("a", 2)]
    assert sorted(k for k, _ in b._uses()) == [("b", 2)]
    assert cleared == [True]  # still over the budget of one map: JAX's caches too
    assert "memory maps in use" in caplog.text


# --- compiling ahead, on phongfit's compile thread ---


def test_a_program_compiled_ahead_serves_the_call_and_is_compiled_once(tmp_path, monkeypatch):
    """`Program.ahead` on `jax.ShapeDtypeStruct`s traces now and compiles on the
    compile thread; the later call on arrays of those shapes runs that program (no
    second trace), with the same result as a program compiled on the call."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from phongfit import _cache

    monkeypatch.setenv("PHONGFIT_CACHE_DIR", str(tmp_path / "cache"))
    traces = []

    def f(x, *, k):
        traces.append(threading.current_thread().name)
        return jnp.cumsum(x * k) + 1

    prog = _cache.Program(f, static_argnames=("k",))
    x = np.arange(7.0, dtype=np.float32)
    prog.ahead(jax.ShapeDtypeStruct(x.shape, x.dtype), k=3)
    assert traces == [threading.current_thread().name]  # traced here, not on the compile thread
    entry = next(iter(prog._items._items.values()))
    later = entry._compiled if isinstance(entry, _cache._Loaded) else entry  # (stored, or not)
    assert isinstance(later, _cache._Later)  # compiling (or compiled) there
    out = prog(x, k=3)
    assert len(traces) == 1  # the call used the program compiled ahead
    np.testing.assert_array_equal(np.asarray(out), np.cumsum(x * 3) + 1)
    prog.ahead(jax.ShapeDtypeStruct(x.shape, x.dtype), k=3)  # in memory: nothing to do
    assert len(traces) == 1 and len(prog._items) == 1
    other = _cache.Program(f, static_argnames=("k",))
    np.testing.assert_array_equal(np.asarray(other(x, k=3)), np.asarray(out))


def test_an_error_of_a_background_compile_is_raised_by_the_call(monkeypatch):
    import jax.numpy as jnp

    from phongfit import _cache

    def failing(lowered, xla_defaults=False):
        raise RuntimeError("compile failed on purpose")

    monkeypatch.setattr(_cache, "compile_lowered", failing)
    later = _cache.load_or_compile(("test", "failing", threading.get_ident()), lambda x: x + 1, (jnp.ones(3),), background=True)
    with pytest.raises(RuntimeError, match="on purpose"):
        later(jnp.ones(3))


def test_the_garbage_collector_is_paused_while_tracing_and_restored_after():
    import gc

    import jax.numpy as jnp

    from phongfit import _cache

    seen = []

    def f(x):
        seen.append(gc.isenabled())
        return x * 2

    assert gc.isenabled()
    _cache.load_or_compile(("test", "gc", id(seen)), f, (jnp.ones(5),))
    assert seen == [False] and gc.isenabled()
    gc.disable()  # a caller that keeps it off finds it off
    try:
        _cache.load_or_compile(("test", "gc", id(seen), 2), f, (jnp.ones(6),))
        assert seen == [False, False] and not gc.isenabled()
    finally:
        gc.enable()
    with pytest.raises(ZeroDivisionError):  # and on again after a failed trace
        _cache.load_or_compile(("test", "gc", id(seen), 3), lambda x: 1 / 0, (jnp.ones(7),))
    assert gc.isenabled()


def test_compile_thread_off_compiles_on_the_callers_thread(monkeypatch):
    """`PHONGFIT_COMPILE_THREAD=0` (for A/B runs): a background compile runs at
    once, on the caller's thread."""
    import jax.numpy as jnp

    from phongfit import _cache

    threads = []

    def compile_here(lowered, xla_defaults=False):
        threads.append(threading.current_thread().name)
        return lowered.compile()

    monkeypatch.setattr(_cache, "compile_lowered", compile_here)
    monkeypatch.setenv("PHONGFIT_COMPILE_THREAD", "0")
    key = ("test", "thread-off", threading.get_ident())
    out = _cache.load_or_compile(key, lambda x: x * 3, (jnp.ones(4),), background=True)
    assert threads == [threading.current_thread().name]
    assert float(out(jnp.ones(4))[0]) == 3.0
    monkeypatch.delenv("PHONGFIT_COMPILE_THREAD")
    later = _cache.load_or_compile(key + (2,), lambda x: x * 4, (jnp.ones(5),), background=True)
    assert float(later(jnp.ones(5))[0]) == 4.0
    assert threads[1].startswith("phongfit-compile")


# --- a frame's programs in two tiers ---


def _recorded_compiles(monkeypatch):
    """`compile_lowered` recording `(thread name, xla_defaults)` of each compile."""
    from phongfit import _cache

    calls = []
    real = _cache.compile_lowered

    def recording(lowered, xla_defaults=False):
        calls.append((threading.current_thread().name, bool(xla_defaults)))
        return real(lowered, xla_defaults)

    monkeypatch.setattr(_cache, "compile_lowered", recording)
    return calls


def test_a_tiered_program_runs_its_quick_code_first_and_its_tuned_code_once_compiled(monkeypatch):
    """`Program(..., xla_defaults=True)`: the first call compiles with phongfit's
    options on the caller's thread; the `TUNE_AT_CALL`-th starts XLA's defaults on
    the compile thread; once that has ended, the next call swaps it in. Every call
    gives the same result."""
    import jax.numpy as jnp
    import numpy as np

    from phongfit import _cache

    monkeypatch.delenv("PHONGFIT_TIERS", raising=False)
    monkeypatch.delenv("PHONGFIT_XLA_DEFAULTS", raising=False)
    calls = _recorded_compiles(monkeypatch)
    prog = _cache.Program(lambda x: jnp.sin(x) * 2 + 1, xla_defaults=True)
    x = np.linspace(0, 3, 11, dtype=np.float32)
    want = np.sin(x) * 2 + 1
    here = threading.current_thread().name
    for _ in range(_cache.TUNE_AT_CALL - 1):
        np.testing.assert_allclose(np.asarray(prog(x)), want, rtol=1e-6)
    assert calls == [(here, False)]  # the quick code, compiled once
    entry = next(iter(prog._items._items.values()))
    tiered = entry._compiled if isinstance(entry, _cache._Loaded) else entry
    assert isinstance(tiered, _cache._Tiered) and tiered._code is not tiered._tuned
    np.testing.assert_allclose(np.asarray(prog(x)), want, rtol=1e-6)  # asks for the tuned code
    _cache.settle()
    assert calls[1][0].startswith("phongfit-tune") and calls[1][1] is True
    np.testing.assert_allclose(np.asarray(prog(x)), want, rtol=1e-6)  # swaps it in
    assert tiered._code is tiered._tuned and tiered._calls is None
    for _ in range(3):
        np.testing.assert_allclose(np.asarray(prog(x)), want, rtol=1e-6)
    assert len(calls) == 2  # nothing compiled again


def test_a_failed_tuning_compile_keeps_the_quick_code(monkeypatch, caplog):
    import numpy as np

    from phongfit import _cache

    monkeypatch.delenv("PHONGFIT_TIERS", raising=False)
    monkeypatch.delenv("PHONGFIT_XLA_DEFAULTS", raising=False)
    real = _cache.compile_lowered

    def refusing_defaults(lowered, xla_defaults=False):
        if xla_defaults:
            raise RuntimeError("tuning failed on purpose")
        return real(lowered, xla_defaults)

    monkeypatch.setattr(_cache, "compile_lowered", refusing_defaults)
    prog = _cache.Program(lambda x: x * 5 - 1, xla_defaults=True)
    x = np.arange(6.0, dtype=np.float32)
    with caplog.at_level("INFO", logger="phongfit.cache"):
        for i in range(_cache.TUNE_AT_CALL + 3):
            if i == _cache.TUNE_AT_CALL:
                _cache.settle()
            np.testing.assert_array_equal(np.asarray(prog(x)), x * 5 - 1)
    assert "tuning failed on purpose" in caplog.text and "quick code stays" in caplog.text


def test_tiers_off_compile_the_tuned_code_at_once(monkeypatch):
    """`PHONGFIT_TIERS=0` (for A/B runs): XLA's defaults on the first call, one
    compile; a program without `xla_defaults` is never tiered."""
    import jax.numpy as jnp
    import numpy as np

    from phongfit import _cache

    monkeypatch.setenv("PHONGFIT_TIERS", "0")
    calls = _recorded_compiles(monkeypatch)
    prog = _cache.Program(lambda x: jnp.cos(x) + 3, xla_defaults=True)
    x = np.arange(9.0, dtype=np.float32)
    for _ in range(_cache.TUNE_AT_CALL + 2):
        np.testing.assert_allclose(np.asarray(prog(x)), np.cos(x) + 3, rtol=1e-6)
    assert [d for _, d in calls] == [True]
    monkeypatch.delenv("PHONGFIT_TIERS")
    plain = _cache.Program(lambda x: jnp.cos(x) + 4)
    for _ in range(_cache.TUNE_AT_CALL + 2):
        plain(x)
    assert [d for _, d in calls] == [True, False]


def test_the_exit_handler_freezes_the_collector_unless_told_not_to(monkeypatch):
    """`_at_exit` (registered by the first compile): `gc.freeze()`, so that the
    interpreter's last collections skip the objects alive at exit;
    `PHONGFIT_EXIT_GC=1` leaves them to those collections."""
    import gc
    import types

    import jax.numpy as jnp

    from phongfit import _cache

    registered = []
    monkeypatch.setattr(_cache, "_EXIT", {"hooked": False})
    monkeypatch.setattr(_cache, "atexit", types.SimpleNamespace(register=registered.append))  # (only phongfit's)
    _cache.load_or_compile(("test", "exit-hook", threading.get_ident()), lambda x: x - 1, (jnp.ones(3),))
    _cache.load_or_compile(("test", "exit-hook", threading.get_ident(), 2), lambda x: x - 2, (jnp.ones(4),))
    assert [fn for fn in registered if fn is _cache._at_exit] == [_cache._at_exit]  # once
    assert gc.get_freeze_count() == 0
    try:
        monkeypatch.setenv("PHONGFIT_EXIT_GC", "1")
        _cache._at_exit()
        assert gc.get_freeze_count() == 0
        monkeypatch.delenv("PHONGFIT_EXIT_GC")
        _cache._at_exit()
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_a_tuning_compile_not_started_by_exit_is_dropped(monkeypatch):
    """A tuned code still waiting on the "tune" thread once the main thread has ended
    (the interpreter is exiting) is not compiled: the process does not wait at exit
    for code it will not run."""
    import types

    import jax
    import jax.numpy as jnp

    from phongfit import _cache

    compiled = []
    monkeypatch.setattr(_cache, "compile_lowered", lambda lowered, xla_defaults=False: compiled.append(1))
    lowered = jax.jit(lambda x: x + 1).lower(jnp.ones(3))
    real = threading.main_thread
    monkeypatch.setattr(_cache.threading, "main_thread", lambda: types.SimpleNamespace(is_alive=lambda: False))
    try:
        later = _cache._tune(lowered)
        _cache.settle()
    finally:
        monkeypatch.setattr(_cache.threading, "main_thread", real)
    assert isinstance(later.failed(), _cache._Exiting) and compiled == []
    _cache._tune(lowered)
    _cache.settle()
    assert compiled == [1]  # the main thread alive: compiled
