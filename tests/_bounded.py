"""Run a test case in a forked child process with a wall-time and a memory bound.

For the cases that may hang or eat memory while their fix is open (a FIFO or
`/dev/zero` as an input path, 16384 x 16384 pixels, a million-ring sphere, ...):
in the test process they would block the suite or the machine. Here a child
forked from a server that has imported phongfit (multiprocessing's
`forkserver`, so a case starts in milliseconds) runs the case; the parent polls
its resident memory and kills it past `max_mb` or `timeout` seconds.

The case functions below run in the child and return an `Outcome`-ready dict.
They and `obey` (the fuzz rule) are shared with tests/test_fuzz.py.
"""

import contextlib
import io
import math
import multiprocessing as mp
import os
import re
import sys
import time
import traceback

import numpy as np
from _typecheck import annotations_unchecked, refused_by_annotation

HERE = os.path.dirname(os.path.abspath(__file__))

# -- the rule --------------------------------------------------------------------

#: A message names its field first: `camera.fov_y: ...`, `lights[0].position: ...`,
#: `--out: ...`, `free: ...`, or a path (`/tmp/x.json: ...`).
FIELD = re.compile(r"^(?P<field>[^\s:]+|[^:\n]*/[^:\n]*): .")


def library_errors() -> tuple:
    """The one-line error types of phongfit's API."""
    import phongfit as pf
    from phongfit._files import InputFileError
    from phongfit.io import MeshFileError

    return (pf.SceneError, pf.ImageError, MeshFileError, pf.FitError, InputFileError)


def outcome_of(fn, *args, **kwargs) -> dict:
    """Run `fn`: {"kind": "ok", "value": ..., "seconds"} or {"kind": "raised",
    "type", "message", "library": bool, "seconds", "where"}.

    Where the test suite's type check refuses an argument at the call into
    phongfit (`refused_by_annotation`), the input breaks a public annotation, and
    what counts is what a user's code (unchecked) gets: `fn` runs again without
    the check, and its outcome carries the refusal under "annotation"."""
    start = time.perf_counter()
    try:
        value = fn(*args, **kwargs)
    except Exception as err:  # noqa: BLE001
        if refused_by_annotation(err):
            with annotations_unchecked():
                outcome = outcome_of(fn, *args, **kwargs)
            return {**outcome, "annotation": str(err).splitlines()[0]}
        return {
            "kind": "raised",
            "type": type(err).__name__,
            "message": str(err),
            "library": isinstance(err, library_errors()),
            "seconds": time.perf_counter() - start,
            "where": "".join(traceback.format_exception(err)[-3:])[-1500:],
        }
    return {"kind": "ok", "value": value, "seconds": time.perf_counter() - start}


def field_of(message: str) -> str | None:
    """The field (or path) a message starts with, or None."""
    m = FIELD.match(message)
    return m.group("field") if m else None


def check_refusal(outcome: dict, fields=None, *, within: float = 3.0, scene_path: str | None = None) -> str:
    """The outcome is a one-line library error naming a field (one of `fields`, a
    part of one, or a field beside it: see `related`) within `within` seconds;
    returns the field."""
    assert outcome["kind"] == "raised", f"not refused: {outcome!r}"
    message = outcome["message"]
    assert outcome["library"], f"not a library error: {outcome['type']}: {message}\n{outcome.get('where', '')}"
    assert "\n" not in message, f"more than one line: {message!r}"
    field = field_of(message)
    assert field is not None, f"does not start with the field it names: {message!r}"
    if fields is not None:
        assert any(related(field, f, scene_path) for f in fields), f"names {field!r}, expected one of {fields}: {message!r}"
    assert outcome["seconds"] < within, f"refused after {outcome['seconds']:.2f} s (> {within} s): {message}"
    return field


def _tokens(field: str) -> list:
    """`lights[0].L_d[2]` -> ["lights", 0, "L_d", 2] (names may be any text but `.` and `[`)."""
    return [int(i) if i else n for n, i in re.findall(r"([^.\[\]]+)|\[(\d+)\]", field)]


def related(named: str, expected: str, scene_path: str | None = None) -> bool:
    """Whether an error that names `named` is about the input at `expected`: the
    field itself, a part of it, an element of a vector or matrix reported at the
    vector (`camera.eye` for `camera.eye[1]`, `model` for `model[1][2]`), or a
    field of the same object (`camera.far` for `camera.near`); not the object
    itself (`mesh` for `mesh.seed`). `expected` "file": the file's path
    (`scene_path`, or any path when not given)."""
    if expected == "file":
        return named == scene_path if scene_path is not None else "/" in named
    n, e = _tokens(named), _tokens(expected)
    if not n or "/" in named:
        return False
    if n == e[: len(n)]:  # the field itself, or the vector / matrix it is an element of
        return all(isinstance(t, int) for t in e[len(n) :])
    if e == n[: len(e)]:  # a part of it
        return True
    base = list(e)
    while base and isinstance(base[-1], int):  # an element: its vector's siblings
        base.pop()
    parent = base[:-1]
    return bool(parent) and n[: len(parent)] == parent and len(n) > len(parent)


def finite_image(image, shape) -> None:
    a = np.asarray(image)
    assert a.shape == shape, f"shape {a.shape}, expected {shape}"
    assert np.all(np.isfinite(a)), f"non-finite pixels: {int(np.sum(~np.isfinite(a)))} of {a.size}"


# -- cases, run in the child -------------------------------------------------------


def case_load(path) -> dict:
    import phongfit as pf

    return outcome_of(lambda: pf.load_scene(path) and "loaded")


def case_from_dict(d: dict, base_dir=None) -> dict:
    import phongfit as pf

    return outcome_of(lambda: pf.Scene.from_dict(d, base_dir) and "validated")


def case_load_render(path_or_dict, dtype="float32", base_dir=None) -> dict:
    """Load (a path) or validate (a dict), then render: the image's finiteness."""
    import jax.numpy as jnp

    import phongfit as pf

    def run():
        scene = pf.load_scene(path_or_dict) if isinstance(path_or_dict, str) else pf.Scene.from_dict(path_or_dict, base_dir)
        image = np.asarray(pf.render(scene, dtype=getattr(jnp, dtype)))
        return {"shape": image.shape, "finite": bool(np.all(np.isfinite(image)))}

    return outcome_of(run)


def case_mesh_file(path) -> dict:
    from phongfit.io import load_mesh_file

    def run():
        positions, faces, normals = load_mesh_file(path)
        return {"vertices": len(positions), "faces": len(faces)}

    return outcome_of(run)


def case_image_file(path, expected=None, **kwargs) -> dict:
    import phongfit as pf

    def run():
        image = pf.load_image(path, **kwargs)
        same = None if expected is None else bool(np.array_equal(image[..., : expected.shape[-1]], expected.astype(image.dtype)))
        return {"shape": image.shape, "same": same}

    return outcome_of(run)


def case_cli(argv, cwd=None) -> dict:
    """`phongfit ARGV` in this process (as `main(argv)`): status, stdout, stderr, seconds."""
    from phongfit import _cli

    if cwd is not None:
        os.chdir(cwd)
    out, err = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = _cli.main([str(a) for a in argv])
        except SystemExit as stop:  # pragma: no cover - main returns, never exits
            code = stop.code
    return {"kind": "ok", "value": {"code": code, "out": out.getvalue(), "err": err.getvalue()}, "seconds": time.perf_counter() - start}


def case_fit(scene_dict: dict, target, **options) -> dict:
    """`fit(Scene.from_dict(scene_dict), target, **options)`: the result's rmse,
    converged flag and material, or the error."""
    import phongfit as pf

    def run():
        r = pf.fit(pf.Scene.from_dict(scene_dict), target, **options)
        return {"rmse": float(r.rmse), "converged": bool(r.converged), "material": r.to_dict()["material"]}

    return outcome_of(run)


def case_render(d: dict, **kwargs) -> dict:
    """`render(Scene.from_dict(d), **kwargs)` (float32 unless `dtype` is given)."""
    import jax.numpy as jnp

    import phongfit as pf

    def run():
        image = np.asarray(pf.render(pf.Scene.from_dict(d), **{"dtype": jnp.float32, **kwargs}))
        return {"shape": image.shape, "finite": bool(np.all(np.isfinite(image)))}

    return outcome_of(run)


def case_many_lights(n: int, width: int = 4) -> dict:
    """A scene with `n` point lights (built here: a 50 MB dict does not cross a pipe)."""
    lights = [
        {"type": "point", "position": [math.cos(i), math.sin(i), 3.0], "L_d": [1.0 / n] * 3, "L_s": [1.0 / n] * 3}
        for i in range(n)
    ]
    d = {
        "mesh": {"builtin": "icosphere", "subdivisions": 0},
        "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": width, "height": width},
        "lights": lights,
        "material": {"rho_d": 0.5},
    }
    return case_load_render(d)


CASES = {name: fn for name, fn in globals().items() if name.startswith("case_")}


# -- the runner --------------------------------------------------------------------

_CONTEXT = []


def _context():
    """The forkserver, started once per test process with phongfit imported."""
    if not _CONTEXT:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["_bounded_preload"])
        # The server must find this folder's modules (Python 3.11's forkserver
        # ignores the parent's sys.path): PYTHONPATH while it starts.
        old = os.environ.get("PYTHONPATH")
        os.environ["PYTHONPATH"] = os.pathsep.join([HERE, *([old] if old else [])])
        try:
            from multiprocessing import forkserver

            forkserver.ensure_running()
        finally:
            if old is None:
                os.environ.pop("PYTHONPATH", None)
            else:
                os.environ["PYTHONPATH"] = old
        _CONTEXT.append(ctx)
    return _CONTEXT[0]


def _child(conn, name, args, kwargs, env):
    os.environ.update(env)
    try:
        result = CASES[name](*args, **kwargs)
    except BaseException as err:  # noqa: BLE001
        result = {"kind": "crashed", "type": type(err).__name__, "message": str(err), "where": traceback.format_exc()[-1500:]}
    try:
        conn.send(result)
    except Exception as err:  # noqa: BLE001 - an unpicklable value
        conn.send({"kind": "crashed", "type": type(err).__name__, "message": f"cannot send the result: {err}"})
    conn.close()


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def run(name: str, *args, timeout: float = 5.0, max_mb: float = 2048, env=None, **kwargs) -> dict:
    """Run `CASES[name](*args, **kwargs)` in a forked child. Returns its dict, or
    {"kind": "timeout"}, {"kind": "memory"} or {"kind": "died"} (with "seconds"
    and "peak_mb")."""
    ctx = _context()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, name, args, kwargs, {"JAX_PLATFORMS": "cpu", **(env or {})}), daemon=True)
    start = time.monotonic()
    proc.start()
    send.close()
    peak, result = 0.0, None
    try:
        while result is None:
            if recv.poll(0.02):
                try:
                    result = recv.recv()
                except EOFError:
                    proc.join(5)
                    result = {"kind": "died", "exitcode": proc.exitcode}
                break
            peak = max(peak, _rss_mb(proc.pid))
            if not proc.is_alive() and not recv.poll(0.05):
                result = {"kind": "died", "exitcode": proc.exitcode}
            elif peak > max_mb:
                result = {"kind": "memory", "message": f"more than {max_mb} MB"}
            elif time.monotonic() - start > timeout:
                result = {"kind": "timeout", "message": f"still running after {timeout} s"}
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(10)
        recv.close()
    result.setdefault("seconds", time.monotonic() - start)
    result["peak_mb"] = peak
    return result


def main() -> None:  # pragma: no cover - a manual check: python tests/_bounded.py
    print(run("case_load", "/dev/zero", timeout=3, max_mb=500), file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    main()
