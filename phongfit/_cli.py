"""The `phongfit` command line: render, fit, fit-many, demo.

Exit status: 0 on success; 2 for a bad input (a bad scene, image, option or path:
one line `phongfit: error: <message>` on stderr, nothing written) and for
argparse usage errors; 1 for anything unexpected (one line too; set
PHONGFIT_DEBUG=1 for the traceback); 130 / 143 when SIGINT / SIGTERM stopped the
run (`phongfit: error: interrupted`, no file written: a command's outputs are
staged and committed together, `phongfit._atomic.together`, so a run that says it
was interrupted has left every output as it was, and one that writes them writes
all of them).

This module imports only the standard library at import time (and `phongfit`'s
`__init__` is lazy), so that `main` installs its signal handlers before JAX is
imported: see `phongfit._signals`.
"""

import argparse
import json
import os
import re
import sys
import time

from . import _signals
from ._atomic import atomic_path, probe_folder, together
from ._errors import PhongfitError

PROG = "phongfit"
BACKENDS = ("jax", "glsl", "mitsuba")
FREE = ("rho_a", "rho_d", "rho_s", "shininess")  # phongfit.fit.DEFAULT_FREE
IMAGE_OUT = (".exr", ".png", ".npy")
IMAGE_IN = (".exr", ".png", ".jpg", ".jpeg", ".npy")
PLOT_OUT = (".png", ".pdf", ".svg")
ENCODINGS = ("srgb", "linear")


class InputError(PhongfitError, ValueError):
    """A bad input found by the command line itself (exit status 2)."""


class NotBuilt(PhongfitError, RuntimeError):
    """A feature whose module is not there (exit status 1)."""


# -- arguments -----------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    from . import __version__
    from ._scene import SHADINGS

    p = argparse.ArgumentParser(
        prog=PROG,
        description="Differentiable Phong rendering (Gouraud, Phong, flat) and material fitting.",
        epilog="Compiled programs are kept in $PHONGFIT_CACHE_DIR (default ~/.cache/phongfit, about 1 MB\n"
        "per scene shape), a folder of this user's own (0o700): one another user owns or others can\n"
        "write is not used. Clear it: rm -rf the folder. Turn it off: PHONGFIT_CACHE_DIR=off.\n"
        "More in docs/latency.md.\n\n"
        "Exit status: 0 success, 2 bad input or usage, 1 unexpected error.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser("render", help="render a scene file to an image", description="Render SCENE.json to an image.")
    r.add_argument("scene", metavar="SCENE.json")
    r.add_argument("--out", required=True, metavar="IMG", help="output image: .exr (R, G, B, A float32), .png (8-bit sRGB) or .npy")
    r.add_argument("--backend", choices=BACKENDS, default="jax", help="renderer (default: jax)")
    r.add_argument("--shading", choices=SHADINGS, help="override the scene's shading")
    r.add_argument("--components", metavar="LIST", help="comma-separated subset of ambient,diffuse,specular")
    r.add_argument("--spp", type=_positive_int, metavar="N", help="samples per pixel (mitsuba only)")
    r.add_argument("--seed", type=_nonneg_int, metavar="N", help="random seed (mitsuba only)")
    r.add_argument(
        "--bsdf",
        metavar="SPEC",
        help='Mitsuba BSDF for a physically based target, e.g. "roughplastic:alpha=0.1" (mitsuba only; '
        "default: the scene's material.bsdf, else gl_phong)",
    )
    r.add_argument("--supersample", type=_positive_int, metavar="K", help="k x k samples per pixel, box-filtered")
    r.add_argument("--quiet", action="store_true", help="no progress bar (none is shown off a terminal anyway)")
    r.set_defaults(func=_render)

    f = sub.add_parser(
        "fit",
        help="fit the material of a scene to a target image, or to photometric-stereo photographs",
        description="Fit the scene's material to a target image (SCENE.json --target IMG), or one material to "
        "the photographs of a photometric-stereo folder (--photometric-stereo FOLDER).",
    )
    f.add_argument("scene", metavar="SCENE.json", nargs="?", help="the scene (not with --photometric-stereo)")
    f.add_argument("--target", metavar="IMG", help="target image: .exr, .png, .jpg or .npy (linear after decoding)")
    f.add_argument(
        "--encoding", choices=ENCODINGS, help="how a PNG/JPEG target's codes map to linear values (default: srgb "
        "for 8-bit files; a 16-bit file must say)"
    )
    f.add_argument(
        "--photometric-stereo", metavar="FOLDER", dest="photometric_stereo",
        help="a folder in the DiLiGenT layout (filenames.txt, light_directions.txt, light_intensities.txt, "
        "mask.png, Normal_gt.mat, 16-bit linear photographs): one fit to all its photographs",
    )
    f.add_argument(
        "--images", metavar="LIST", help="with --photometric-stereo: comma-separated 0-based indices into "
        "filenames.txt and/or file names it lists (default: all)"
    )
    f.add_argument("--out", required=True, metavar="RESULT.json", help="where to write the fit result (JSON)")
    f.add_argument(
        "--free", metavar="LIST", help=f"parameters to fit (default: {','.join(FREE)} for a scene; the parameters of "
        "the components the scenes have, rho_d,rho_s,shininess, for --photometric-stereo; also L_a, L_d, L_s, "
        "lights[i].L_d, ...; normal_map: the mesh's normal map, beside a rho_d texture)"
    )
    f.add_argument("--solver", metavar="NAME", help="solver name (default: the fitter's)")
    f.add_argument("--mask", metavar="IMG", help="image of the target's size: pixels whose mean RGB is > 0.5 are fitted")
    f.add_argument("--plot", metavar="REPORT.png", help="also write a report figure (.png, .pdf or .svg)")
    f.add_argument("--max-steps", type=_positive_int, metavar="N", help="solver step limit")
    f.add_argument("--texture-smoothness", type=_positive_float, metavar="LAM", dest="texture_smoothness",
                   help="a textured fit of rho_d (and rho_a, and a fitted normal map): the smoothness prior's weight, "
                   "which fills the texels no view determines from their neighbours (1e-5 to 1e-4 suggested; default: no prior)")
    f.add_argument("--quiet", action="store_true", help="no live progress (none is shown off a terminal anyway)")
    f.set_defaults(func=_fit)

    _fit_many_parser(sub)

    from .photometric._command import add_parser as _photometric_stereo_parser

    _photometric_stereo_parser(sub)

    d = sub.add_parser("demo", help="render and fit the built-in demo", description="Run the built-in demo.")
    d.add_argument("--out", default="phongfit-demo", metavar="DIR", help="output folder (default: ./phongfit-demo)")
    d.set_defaults(func=_demo)
    return p


def _int_at_least(lo: int):
    """An argparse type: an integer >= lo."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v

    return parse


_positive_int = _int_at_least(1)
_nonneg_int = _int_at_least(0)


def _positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return v


def _components(text: str) -> tuple:
    """--components: a comma-separated subset of ambient,diffuse,specular."""
    from ._scene import SceneError, check_components

    items = [t.strip() for t in text.split(",") if t.strip()]
    if len(set(items)) != len(items):
        raise InputError(f"--components: a value is repeated in {text!r}")
    try:
        return check_components(items, "--components")
    except SceneError as err:
        raise InputError(str(err)) from None


def _free(text: str) -> tuple:
    """--free: the fitter's names (the material's, and the lights' colours: L_d for
    every light, lights[i].L_d for one), in the order given; the fitter refuses
    the sets it cannot identify."""
    from .fit._params import FitError, parse_free_names
    from .fit._texnormal import split_free

    try:
        rest, wants_map = split_free(text)  # (the mesh's normal map: a textured fit's)
        return (parse_free_names(rest) + ("normal_map",)) if wants_map else parse_free_names(text)
    except FitError as err:
        raise InputError("--" + str(err)) from None


# -- checks done before any work -----------------------------------------------


def _check_ext(path: str, flag: str, allowed) -> None:
    ext = os.path.splitext(path)[1].lower()
    if ext not in allowed:
        raise InputError(f"{flag}: {path}: unsupported extension {ext or '(none)'!r} (use one of: {', '.join(allowed)})")


def _check_writable(path: str, flag: str) -> None:
    """The folder exists and a file can be created in it (tried, not guessed:
    os.access says yes to root on a read-only file system)."""
    if os.path.isdir(path):
        raise InputError(f"{flag}: {path} is a folder")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"{flag}: {path}: the folder {folder} does not exist")
    try:
        probe_folder(folder)
    except OSError as err:
        raise InputError(f"{flag}: {path}: cannot write in {folder} ({err.strerror or err})") from None


def _load_scene(path: str):
    from ._scene_io import load_scene

    return load_scene(path)


def _check_size(image, scene, flag: str, path: str) -> None:
    h, w = scene.camera.height, scene.camera.width
    if image.shape[:2] != (h, w):
        raise InputError(
            f"{flag}: {path} is {image.shape[1]}x{image.shape[0]} pixels but the scene renders "
            f"{w}x{h} (camera.width x camera.height)"
        )


def _write_json(path: str, data) -> None:
    """Whole or not at all: a temporary file in the same folder, then a rename."""
    import numpy as np

    def convert(x):
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, np.generic):
            return x.item()
        if hasattr(x, "__array__"):
            return np.asarray(x).tolist()
        raise TypeError(f"cannot write {type(x).__name__} as JSON")

    text = json.dumps(data, indent=2, default=convert) + "\n"
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)


# -- commands ------------------------------------------------------------------


def _render(args) -> int:
    import numpy as np

    from .io import save_image

    _check_ext(args.out, "--out", IMAGE_OUT)
    _check_writable(args.out, "--out")
    if args.backend != "mitsuba" and (args.spp is not None or args.seed is not None or args.bsdf is not None):
        raise InputError("--spp, --seed and --bsdf apply to --backend mitsuba only")
    components = None if args.components is None else _components(args.components)
    scene = _load_scene(args.scene)
    changes = {}
    if args.shading is not None:
        changes["shading"] = args.shading
    if components is not None:
        changes["components"] = list(components)
    if args.supersample is not None:
        changes["supersample"] = args.supersample
    if changes:
        scene = scene.replace(**changes)  # validated as the scene file's keys

    if args.backend == "jax":
        from ._render import render

        image = render(scene, shading=args.shading, components=components)
    elif args.backend == "glsl":
        from .gl import render_glsl

        image = render_glsl(scene, shading=args.shading, components=components)
    else:
        render_mitsuba = _import("phongfit.mitsuba", "render_mitsuba", "the mitsuba backend")
        kwargs = {k: getattr(args, k) for k in ("spp", "seed") if getattr(args, k) is not None}
        if args.bsdf is not None:
            from .mitsuba import parse_bsdf_option

            kwargs["bsdf"] = parse_bsdf_option(args.bsdf)
        image = render_mitsuba(scene, quiet=args.quiet, **kwargs)
    with together():
        save_image(args.out, np.asarray(image))
    print(f"{PROG}: wrote {args.out} ({scene.camera.width}x{scene.camera.height}, backend {args.backend})")
    return 0


def _fit(args) -> int:
    import numpy as np

    from .io import load_image

    if os.path.splitext(args.out)[1].lower() != ".json":
        raise InputError(f"--out: {args.out}: the fit result is written as JSON (use a .json file name)")
    photometric = args.photometric_stereo is not None
    if photometric:
        for flag, value in (("SCENE.json", args.scene), ("--target", args.target), ("--mask", args.mask), ("--encoding", args.encoding)):
            if value is not None:
                raise InputError(f"{flag}: not with --photometric-stereo (the folder gives the scenes and targets)")
    else:
        if args.scene is None or args.target is None:
            raise InputError("fit: give SCENE.json --target IMG, or --photometric-stereo FOLDER")
        if args.images is not None:
            raise InputError("--images: applies to --photometric-stereo only")
    _check_writable(args.out, "--out")
    if args.plot is not None:
        from ._optional import check

        _check_ext(args.plot, "--plot", PLOT_OUT)
        _check_writable(args.plot, "--plot")
        check("matplotlib", "--plot", "plot")  # before the fit, not after it
    if not photometric:
        _check_ext(args.target, "--target", IMAGE_IN)
    if args.mask is not None:
        _check_ext(args.mask, "--mask", IMAGE_IN)
    free = _free(args.free) if args.free is not None else (None if photometric else FREE)
    kwargs = {"free": free}
    if photometric:
        from .datasets import read_photometric_stereo
        from .datasets._photometric import photometric_scenes

        photos = read_photometric_stereo(args.photometric_stereo, _images(args.images))
        scene, target = photometric_scenes(photos), list(photos.targets)
    else:
        scene = _load_scene(args.scene)
        folder = os.path.splitext(args.out)[0]
        if scene.material.textures and os.path.exists(folder) and not os.path.isdir(folder):
            raise InputError(f"--out: {folder}: not a folder (a textured fit writes its textures there)")
        target = load_image(args.target, encoding=args.encoding)
        _check_size(target, scene, "--target", args.target)
        if os.path.splitext(args.target)[1].lower() in (".png", ".jpg", ".jpeg"):
            # An 8-bit (or 16-bit) encoded target clips at 1: such pixels are saturated.
            kwargs["saturation"] = 1.0
    if args.mask is not None:
        mask_image = load_image(args.mask)
        _check_size(mask_image, scene, "--mask", args.mask)
        kwargs["mask"] = np.mean(mask_image[:, :, :3], axis=2) > 0.5
    if args.solver is not None:
        kwargs["solver"] = args.solver
    if args.max_steps is not None:
        kwargs["max_steps"] = args.max_steps
    if args.texture_smoothness is not None:
        if photometric:
            raise InputError("--texture-smoothness: applies to a textured scene's fit, not to --photometric-stereo")
        kwargs["texture_smoothness"] = args.texture_smoothness
    fit = _import("phongfit.fit", "fit", "fitting")
    plot = _import("phongfit._fitplot", "plot_fit_report", "--plot") if args.plot is not None else None

    start = time.perf_counter()
    result = _fit_with_progress(fit, scene, target, kwargs, quiet=args.quiet)
    data = result.to_dict()
    if photometric:
        data["photometric_stereo"] = {"folder": os.path.abspath(args.photometric_stereo), "images": list(photos.names)}
    textures = os.path.splitext(args.out)[0] if getattr(result, "textures", None) else None
    with together():  # --out, its textures and --plot: all or none
        if plot is not None:
            if photometric:
                plot(scene[0], target[0], result, args.plot)
            else:
                plot(scene, target, result, args.plot)
        if textures is None:
            _write_json(args.out, data)
        else:
            # A textured fit: the JSON names the files written in the folder beside it
            # (RESULT/ for RESULT.json: phongfit.fit._save).
            from .fit._save import save_fit

            save_fit(result, textures, json_path=args.out)
    summary = ", ".join(f"{k} {data[k]:.6g}" if isinstance(data[k], float) else f"{k} {data[k]}" for k in ("rmse", "iterations", "converged") if k in data)
    what = f"{len(scene)} photographs, " if photometric else ""
    also = f" and the fitted textures in {textures}{os.sep}" if textures is not None else ""
    print(f"{PROG}: wrote {args.out}{also} ({what}{summary}; {time.perf_counter() - start:.1f} s)")
    return 0


def _images(text):
    """--images: comma-separated 0-based indices and/or file names, or None (all)."""
    if text is None:
        return None
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise InputError("--images: expected a comma-separated list of 0-based indices or file names")
    return [int(t) if re.fullmatch(r"[0-9]+", t) else t for t in items]


def _fit_with_progress(fit, scene, target, kwargs, quiet=False):
    """Run `fit`, on a terminal with a live line on stderr (iteration, rmse,
    elapsed) that starts with the first iteration, so that an error raised before
    (a bad `free` or solver) stays the only line, and a spinner for the wait.
    Elsewhere (or with --quiet) the fit runs without live progress, which keeps
    its compiled program cacheable between processes."""
    from ._bars import enabled

    if not enabled(quiet):
        return fit(scene, target, **kwargs)
    from rich.console import Console
    from rich.progress import Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    spinner = console.status("fit: preparing and compiling")
    state = {}

    def progress(info: dict) -> None:
        if "bar" not in state:
            if spinner is not None:
                spinner.stop()
            bar = Progress(TextColumn("{task.description}"), TimeElapsedColumn(), console=console)
            bar.start()
            state["bar"], state["task"] = bar, bar.add_task("fit", total=None)
        state["bar"].update(
            state["task"],
            description=f"fit: iteration {int(info['iteration']):4d}  rmse {float(info['rmse']):.6g}  solve {float(info['t']):.2f} s",
        )

    if spinner is not None:
        spinner.start()
    try:
        return fit(scene, target, progress=progress, **kwargs)
    finally:
        if spinner is not None:
            spinner.stop()
        if "bar" in state:
            state["bar"].stop()


def _fit_many_parser(sub) -> None:
    m = sub.add_parser(
        "fit-many",
        help="fit many jobs (JSON lines), resumable, in this process, on worker processes or on Dask",
        description="Fit every job of JOBS.jsonl (one JSON object per line: id, scene, target, and "
        "optionally free, solver, mask, max_steps) and append one result line per job to RESULTS.jsonl. "
        "A rerun with the same --out skips the jobs already there.",
    )
    m.add_argument("jobs", metavar="JOBS.jsonl")
    m.add_argument("--out", required=True, metavar="RESULTS.jsonl", help="results file (JSON lines), appended to")
    m.add_argument("--executor", choices=("inline", "local", "dask"), default="inline",
                   help="inline: this process, stacked programs (default); local: worker processes on this "
                   "machine; dask: Dask distributed")
    m.add_argument("--workers", type=_nonneg_int, metavar="N",
                   help="with --executor local or dask: worker processes (default: the CPU count; 0 with local: "
                   "this process)")
    m.add_argument("--scheduler", metavar="ADDRESS", help="with --executor dask: a running scheduler (default: a local cluster)")
    m.add_argument("--batch-size", type=_positive_int, default=32, metavar="N", help="jobs taken at a time, the largest stack solved at once (default: 32)")
    m.add_argument("--mode", choices=("vmap", "map"), help="how a stack is solved on a device (default: map on CPUs, vmap on accelerators)")
    m.add_argument("--quiet", action="store_true", help="no progress bar (none is shown off a terminal anyway)")
    m.set_defaults(func=_fit_many)


def _fit_many(args) -> int:
    """`phongfit fit-many`: the checks of `fit`'s --out, then `phongfit.batch.fit_many`."""
    if args.scheduler is not None and args.executor != "dask":
        raise InputError("--scheduler applies to --executor dask only")
    if args.workers and args.executor == "inline":
        raise InputError("--workers: applies to --executor local or dask (the default, inline, fits in this process)")
    if os.path.isdir(args.out):
        raise InputError(f"--out: {args.out} is a folder")
    if not os.path.exists(args.out):
        _check_writable(args.out, "--out")
    from .batch import ExecutorError, fit_many

    start = time.perf_counter()
    try:
        lines = fit_many(args.jobs, out=args.out, executor=args.executor, workers=args.workers,
                         scheduler=args.scheduler, batch_size=args.batch_size, mode=args.mode,
                         progress=False if args.quiet else None)
    except ExecutorError as err:  # no scheduler, a dead worker: the results so far are kept
        _error(_one_line(err))
        return 1
    errors = sum("error" in line for line in lines)
    print(f"{PROG}: {args.out}: {len(lines)} results ({len(lines) - errors} fitted, {errors} errors; "
          f"{time.perf_counter() - start:.1f} s)")
    return 0


def _demo(args) -> int:
    run_demo = _import("phongfit._demo", "run_demo", "the demo")
    code = run_demo(args.out)
    return 0 if code is None else int(code)


def _import(module: str, name: str, what: str):
    """`module.name`, or NotBuilt when that module (not one it imports) is missing."""
    import importlib

    from ._optional import MissingExtra

    try:
        mod = importlib.import_module(module)
    except MissingExtra:
        raise
    except ModuleNotFoundError as err:
        if err.name == module:
            raise NotBuilt(f"{what} is not built yet ({module} is missing)") from None
        raise
    if not hasattr(mod, name):
        raise NotBuilt(f"{what} is not built yet ({module}.{name} is missing)")
    return getattr(mod, name)


# -- errors --------------------------------------------------------------------


def _bad_input_types() -> tuple:
    """The exception types that mean a bad input (exit status 2). Those of the
    optional backends count only where their module was imported (it is the
    only way they could have been raised)."""
    from ._optional import MissingExtra
    from ._scene import SceneError
    from .io import ImageError, MeshFileError

    types = [InputError, SceneError, ImageError, MeshFileError, MissingExtra]
    for module, name in (
        ("phongfit.datasets._diligent", "DatasetError"),
        ("phongfit.gl", "GLUnavailable"),
        ("phongfit.mitsuba", "MitsubaUnavailable"),
        ("phongfit.fit._params", "FitError"),
        ("phongfit.batch", "JobFileError"),
        ("phongfit.batch", "ResultsFileError"),
    ):
        t = getattr(sys.modules.get(module), name, None)
        if isinstance(t, type) and issubclass(t, BaseException):
            types.append(t)
    return tuple(types)


def _one_line(err: BaseException) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    return " ".join(lines) if lines else type(err).__name__


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def main(argv=None) -> int:
    """Run the command line; returns the exit status.

    **Arguments:**

    - `argv`: the arguments; None (the console script, `python -m phongfit`) reads
      `sys.argv` and means that this call is the whole process: SIGINT and SIGTERM
      then end it at once (within `phongfit._signals.GRACE` seconds when it is
      inside XLA), with one line, status 130 / 143 and no file written (see
      `phongfit._signals`). With a list (a call from Python) an interrupt raises
      inside, unwinds and returns 130 / 143; the handlers are restored on return.
    """
    process = argv is None
    with _signals.handled(process=process):
        code, message = _run(argv)
    if message is not None:
        _error(message)
    return code


def _run(argv) -> tuple[int, str | None]:
    """(exit status, error line or None); interrupts end the process in process mode."""
    process = argv is None
    try:
        _signals.check()
        from . import _cache  # imports JAX: after the handlers

        _cache.enable()
        try:
            args = _parser().parse_args(argv)
        except SystemExit as stop:  # --help, --version, usage errors (status 2)
            _signals.check()
            return (stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 2)), None
        code = args.func(args)
        _signals.check()  # an interrupt swallowed on the way still counts
        return code, None
    except BaseException as err:  # noqa: BLE001 -- one line, never a traceback
        signum = _signals.pending()
        if signum is None and isinstance(err, _signals.Interrupted):
            signum = err.signum
        if signum is not None or isinstance(err, KeyboardInterrupt):
            # An error raised while a signal is pending is the signal's doing (a
            # C extension's import turns KeyboardInterrupt into ImportError).
            # (In process mode the handler has already ended the process; this
            # is for a KeyboardInterrupt from elsewhere.)
            status = 128 + (signum if signum is not None else 2)
            if process:
                _signals.finish(status, f"{PROG}: error: interrupted")
            return status, "interrupted"
        if not isinstance(err, Exception):
            raise
        if os.environ.get("PHONGFIT_DEBUG"):
            raise
        if isinstance(err, _bad_input_types()):
            return 2, _one_line(err)
        if isinstance(err, NotBuilt):
            return 1, _one_line(err)
        return 1, f"unexpected {type(err).__name__}: {_one_line(err)}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
