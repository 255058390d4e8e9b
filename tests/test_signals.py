"""SIGINT and SIGTERM end a `phongfit` run with one line, status 130 / 143 and no
file written, wherever they land (issue 13): real processes, real signals, and
markers written by tests/_signal_child.py at the moment to interrupt (no blind
sleeps). Also: the lazy package import that lets `main` install its handlers
before JAX, and `--plot` writing the format its extension names."""

import ast
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import phongfit as pf
from phongfit import _atomic, _cli, _signals

HERE = os.path.dirname(os.path.abspath(__file__))
CHILD = os.path.join(HERE, "_signal_child.py")
OLD = b"the previous --out, which must survive"

SCENE = {
    "mesh": {"builtin": "icosphere", "subdivisions": 0},
    "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 6, "height": 5},
    "lights": [{"type": "point", "position": [2, 2, 3], "L_a": [0.1, 0.1, 0.1], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}],
    "material": {"rho_a": 0.5, "rho_d": 0.5, "rho_s": 0.5, "shininess": 10},
}


@pytest.fixture
def work(tmp_path):
    (tmp_path / "scene.json").write_text(json.dumps(SCENE))
    (tmp_path / "out.exr").write_bytes(OLD)
    return tmp_path


def _start(work, scenario, ignore_sigint=False, argv=None):
    marker = str(work / "marker")
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("PHONGFIT_DEBUG", None)
    argv = argv or ["render", str(work / "scene.json"), "--out", str(work / "out.exr")]
    cmd = [sys.executable, CHILD, scenario, marker, *argv]
    if ignore_sigint:  # through a shell: a preexec_fn would fork this (multithreaded) process
        cmd = ["sh", "-c", 'trap "" INT; exec "$@"', "sh", *cmd]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 120
    while not os.path.exists(marker):
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the child ended before its marker: {proc.returncode}\n{err.decode()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("the child never reached its marker")
        time.sleep(0.01)
    return proc


def _finish(proc, timeout=60):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"still running {timeout} s after the signal\n{err.decode()}")
    return proc.returncode, out.decode(), err.decode()


def _leftovers(work):
    return sorted(n for n in os.listdir(work) if n not in ("scene.json", "out.exr", "marker"))


@pytest.mark.parametrize(
    "scenario, signum",
    [
        ("import_swallowed", signal.SIGINT),  # the "SIGINT during start-up is lost"
        ("gc_swallowed", signal.SIGINT),
        ("write", signal.SIGTERM),  # the "SIGTERM during the EXR write leaves a .tmp.exr"
        ("write", signal.SIGINT),
        ("write_stuck", signal.SIGTERM),  # the main thread inside C code: no Python handler runs
    ],
)
def test_signal_stops_the_run_with_one_line_and_no_file(work, scenario, signum):
    proc = _start(work, scenario)
    sent = time.monotonic()
    proc.send_signal(signum)
    code, out, err = _finish(proc)
    elapsed = time.monotonic() - sent
    assert code == 128 + signum, err
    assert err == "phongfit: error: interrupted\n" and out == ""
    assert (work / "out.exr").read_bytes() == OLD  # --out untouched
    assert _leftovers(work) == []  # no hidden .out.exr.*.tmp.exr
    if scenario == "write_stuck":  # the watchdog ended it, GRACE seconds after the signal
        assert _signals.GRACE - 0.2 < elapsed < _signals.GRACE + 20


def test_sigkill_cannot_be_caught_but_out_is_intact(work):
    """What docs/cli.md says of SIGKILL: at most a hidden temporary file stays
    beside --out, and --out itself is the old file, never a half-written one."""
    proc = _start(work, "write")
    proc.send_signal(signal.SIGKILL)
    code, _, _ = _finish(proc)
    assert code == -signal.SIGKILL
    assert (work / "out.exr").read_bytes() == OLD
    left = _leftovers(work)
    assert len(left) == 1 and left[0].startswith(".out.exr.") and left[0].endswith(".tmp.exr")


def test_inherited_ignored_sigint_stays_ignored(work):
    """`phongfit ... &` in a non-interactive shell starts with SIGINT ignored (as
    nohup does): a POSIX program keeps it so, and the run completes."""
    proc = _start(work, "write_release", ignore_sigint=True)
    proc.send_signal(signal.SIGINT)
    with pytest.raises(subprocess.TimeoutExpired):  # honoured, it would end within GRACE
        proc.wait(timeout=_signals.GRACE + 0.5)
    (work / "marker.go").touch()
    code, out, err = _finish(proc)
    assert code == 0 and err == "" and "wrote" in out
    np.testing.assert_array_equal(pf.io.load_image(work / "out.exr"), np.full((5, 6, 4), 0.5, np.float32))


# -- in-process: the pieces ----------------------------------------------------


def test_swallowed_interrupt_never_commits_a_file(tmp_path):
    """An `Interrupted` that something swallowed stays pending: `atomic_path`
    refuses to create or rename, and removes its temporary file."""
    out = tmp_path / "out.txt"
    out.write_text("old")
    with _signals.handled(process=False):
        try:
            with _atomic.atomic_path(out) as tmp:
                with open(tmp, "w") as f:
                    f.write("new")
                try:
                    signal.raise_signal(signal.SIGTERM)
                    while True:  # the handler raises at the next check of the eval loop
                        pass
                except BaseException:  # noqa: BLE001 -- swallowed, as JAX's bare excepts do
                    pass
                assert _signals.pending() == signal.SIGTERM
        except _signals.Interrupted as err:
            assert err.status == 143 and str(err) == "interrupted"
        else:
            pytest.fail("the rename went ahead after a signal")
        with pytest.raises(_signals.Interrupted):
            with _atomic.atomic_path(tmp_path / "other.txt"):
                pass
    assert out.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["out.txt"]
    assert _signals.pending() is None  # cleared on leaving the block


def test_handlers_are_restored_after_an_in_process_main(capsys, tmp_path):
    before = {s: signal.getsignal(s) for s in _signals.SIGNALS}
    assert _cli.main(["render", str(tmp_path / "none.json"), "--out", str(tmp_path / "x.npy")]) == 2
    assert {s: signal.getsignal(s) for s in _signals.SIGNALS} == before
    assert "cannot read the scene file" in capsys.readouterr().err


def test_cli_import_is_stdlib_only():
    """What lets `main` install its handlers first: `import phongfit._cli` (the
    console script's import) loads neither JAX nor numpy."""
    code = "import sys, phongfit._cli; print(','.join(m for m in ('jax', 'numpy', 'equinox', 'jaxlib') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_lazy_exports_match_the_type_checking_block():
    with open(pf.__file__) as f:
        tree = ast.parse(f.read())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
    declared = {}
    for node in block.body:
        module = "." * node.level + (node.module or "")
        for alias in node.names:
            assert alias.asname == alias.name  # re-exports: `from ._x import y as y`
            declared[alias.name] = module
    submodules = {k for k, v in declared.items() if v == "."}
    assert submodules == set(pf._SUBMODULES)
    assert {k: v for k, v in declared.items() if v != "."} == pf._WHERE
    for name in pf.__all__:
        assert getattr(pf, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        getattr(pf, "nothing")  # noqa: B009
    # As with the eager imports: private submodules are attributes from the start.
    code = "import phongfit as pf; print(pf._render.to_jax.__name__, pf._scene_io.DEFAULT_SCENE['shading'])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["to_jax", "phong"]


# -- --plot writes the format its extension names ------------------------------


class _Result:
    solver, iterations, fit_seconds, compile_seconds = "lm", 2, 0.01, 0.0

    def __init__(self, image):
        self.image = image
        self.history = [{"t": 0.0, "rmse": 0.5}, {"t": 0.01, "rmse": 0.1}]

    def model_images(self):
        return [self.image]


MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".pdf": b"%PDF-", ".svg": b"<?xml"}


@pytest.mark.parametrize("ext", [".png", ".pdf", ".svg", ".PDF"])
def test_plot_writes_the_format_of_its_extension(tmp_path, ext):
    rng = np.random.default_rng(0)
    target = rng.uniform(size=(5, 6, 3))
    path = tmp_path / f"report{ext}"
    assert pf.plot_fit_report(None, target, _Result(target * 0.9), path) == str(path)
    data = path.read_bytes()
    assert data.startswith(MAGIC[ext.lower()]), data[:16]
    if ext == ".svg":
        assert b"<svg" in data[:2000]
    assert os.listdir(tmp_path) == [path.name]


def test_plot_refuses_other_extensions(tmp_path):
    with pytest.raises(ValueError, match=r"report\.jpg: unsupported extension '\.jpg'"):
        pf.plot_fit_report(None, np.zeros((2, 2, 3)), _Result(np.zeros((2, 2, 3))), tmp_path / "report.jpg")
    assert os.listdir(tmp_path) == []


# -- several outputs: all of them new, or all as they were ----------------------------

OLD_JSON, OLD_PNG = b'{"old": true}\n', b"the previous --plot"


@pytest.fixture
def fit_work(work):
    scene = pf.load_scene(work / "scene.json")
    np.save(work / "t.npy", np.asarray(pf.render(scene.replace(material={"shininess": 30.0})), np.float32))
    (work / "r.json").write_bytes(OLD_JSON)
    (work / "p.png").write_bytes(OLD_PNG)
    argv = ["fit", str(work / "scene.json"), "--target", str(work / "t.npy"), "--out", str(work / "r.json"),
            "--plot", str(work / "p.png"), "--max-steps", "20"]
    return work, argv


def _all_or_nothing(work, code, out, err):
    """Either the run says it was interrupted and both outputs are the old ones,
    or it succeeded and both are new and complete; no temporary file either way."""
    left = sorted(n for n in os.listdir(work) if n not in ("scene.json", "out.exr", "marker", "t.npy", "r.json", "p.png"))
    assert left == []
    if code in (130, 143):
        assert err.endswith("phongfit: error: interrupted\n")
        assert (work / "r.json").read_bytes() == OLD_JSON and (work / "p.png").read_bytes() == OLD_PNG
        return "unchanged"
    assert code == 0, err
    assert "material" in json.loads((work / "r.json").read_text())
    assert (work / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert pf.io.load_image(work / "p.png").shape[2] in (3, 4)  # decodes whole
    return "new"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_while_the_plot_is_written_leaves_both_outputs(fit_work, signum):
    """The issue's case: --out's JSON is ready (staged) when the signal comes
    during the plot; neither file is replaced."""
    work, argv = fit_work
    proc = _start(work, "plot", argv=argv)
    proc.send_signal(signum)
    code, out, err = _finish(proc)
    assert code == 128 + signum and out == ""
    assert _all_or_nothing(work, code, out, err) == "unchanged"


def test_signal_during_the_commit_completes_it(fit_work):
    """A signal that comes while the staged outputs are being renamed waits until
    they all are; the run then ends as a success (it is too late to undo them)."""
    work, argv = fit_work
    proc = _start(work, "commit", argv=argv)
    proc.send_signal(signal.SIGTERM)
    code, out, err = _finish(proc)
    assert _all_or_nothing(work, code, out, err) == "new" and "wrote" in out


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_after_the_commit_is_too_late(fit_work, signum):
    """A signal while the finished run exits (its outputs committed) does not turn
    it into an interrupted run (or kill it: the interpreter's shutdown would put
    the default action back): status 0, both outputs new."""
    work, argv = fit_work
    proc = _start(work, "exit", argv=argv)
    proc.send_signal(signum)
    code, out, err = _finish(proc)
    assert _all_or_nothing(work, code, out, err) == "new" and code == 0 and "wrote" in out


@pytest.mark.slow
def test_signal_at_a_delay_leaves_all_outputs_new_or_all_old(fit_work):
    """Real runs of `fit --out --plot`, signalled at fractions of the time an
    uninterrupted run takes here (start-up, compilation, the solve, the plot, the
    writes, and just after them): never one new output and one old, never a
    temporary file."""
    work, argv = fit_work
    runs = []
    for _ in range(2):  # the second with the programs in the persistent cache, as the signalled runs
        t0 = time.monotonic()
        proc = _start(work, "plain", argv=argv)
        assert _all_or_nothing(work, *_finish(proc)) == "new"
        runs.append(time.monotonic() - t0)
        os.remove(work / "marker")
    whole = min(runs)
    seen = []
    for k, fraction in enumerate((0.1, 0.3, 0.5, 0.7, 0.85, 0.95, 1.05)):
        (work / "r.json").write_bytes(OLD_JSON)
        (work / "p.png").write_bytes(OLD_PNG)
        t0 = time.monotonic()
        proc = _start(work, "plain", argv=argv)
        time.sleep(max(0.0, fraction * whole - (time.monotonic() - t0)))
        signum = (signal.SIGINT, signal.SIGTERM)[k % 2]
        proc.send_signal(signum)
        seen.append((fraction, signum.name, _all_or_nothing(work, *_finish(proc))))
        os.remove(work / "marker")
    print(f"uninterrupted run {whole:.1f} s; signalled at", seen)


def test_together_commits_all_or_none(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(RuntimeError):
        with _atomic.together():
            with _atomic.atomic_path(a) as tmp, open(tmp, "w") as f:
                f.write("new a")
            assert a.read_text() == "old a"  # staged, not renamed
            raise RuntimeError("the second output failed")
    assert a.read_text() == "old a" and sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt"]
    with _atomic.together():
        for path in (a, b):
            with _atomic.atomic_path(path) as tmp, open(tmp, "w") as f:
                f.write("new " + path.stem)
    assert a.read_text() == "new a" and b.read_text() == "new b" and sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt"]
