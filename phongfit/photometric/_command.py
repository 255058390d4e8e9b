"""`phongfit photometric-stereo FOLDER --out OUTDIR`: the subcommand's parser and
handler (registered by `phongfit._cli`)."""

import os
import sys
import time

PLOT_OUT = (".png", ".pdf", ".svg")


def add_parser(sub) -> None:
    """Add the `photometric-stereo` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "photometric-stereo",
        help="recover per-pixel normals and a Phong material from photographs under known lights",
        description="Photometric stereo on a folder in the DiLiGenT layout (filenames.txt, light_directions.txt, "
        "light_intensities.txt, mask.png, 16-bit linear photographs; Normal_gt.mat optional, only reported "
        "against). Writes normals.exr, normal.png, albedo.exr, albedo.png, material.json, scene.json and "
        "report.json into OUTDIR, all or nothing (and rho_s.exr, shininess.exr with --specular pixel or clusters, "
        "clusters.png with clusters).",
    )
    p.add_argument("folder", metavar="FOLDER")
    p.add_argument("--out", required=True, metavar="OUTDIR", help="output folder (made when it does not exist)")
    p.add_argument("--images", metavar="LIST", help="comma-separated 0-based indices into filenames.txt and/or file names (default: all)")
    p.add_argument("--specular", choices=("shared", "clusters", "pixel", "none"), default="shared",
                   help="one specular lobe for the object (default), one per cluster of pixels, one per pixel "
                   "(a smoothness prior), or none")
    p.add_argument("--clusters", type=int, metavar="K",
                   help="with --specular clusters: the number of clusters (default: chosen by held-out RSS, 1 to 4)")
    p.add_argument("--exponent", choices=("fit", "phong"), default="fit",
                   help="the normal stage's diffuse fall-off: fitted (default) or Lambert's cosine")
    p.add_argument("--skirt", type=float, default=0.0, metavar="S2",
                   help="the normal stage also fits a broad second lobe, starting at shininess S2 (default 0: off)")
    p.add_argument("--smooth", type=float, default=8.0, metavar="PIXELS",
                   help="the normal field's smoothing width in pixels, 0 for none (default: 8)")
    p.add_argument("--no-anchors", dest="anchors", action="store_false",
                   help="do not correct the normals from the highlights (the saturated pixels)")
    p.add_argument("--iterations", type=int, default=2, metavar="N", help="refinement rounds after the start (default: 2)")
    p.add_argument("--plot", metavar="REPORT.png", help="also write a picture (.png, .pdf or .svg)")
    p.add_argument("--tile", type=int, metavar="PIXELS",
                   help="fit in tiles of this many pixels, for captures too big for memory (needs --smooth 0 --no-anchors; "
                   "default: the whole capture in memory)")
    p.add_argument("--executor", choices=("inline", "dask"), default="inline",
                   help="where the tiles run: this process (default) or Dask (a local cluster of --workers, or --scheduler)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="local Dask worker processes (default: 2)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler (tcp://host:8786) instead of a local cluster")
    p.add_argument("--staging", metavar="DIR",
                   help="folder for the decoded photographs of a tiled fit (default: the temporary folder; "
                   "a remote cluster needs one it can read)")
    p.set_defaults(func=run)


def _images(text):
    """--images: comma-separated 0-based indices and/or file names, or None (all)."""
    if text is None:
        return None
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        _bad("--images: expected a comma-separated list of 0-based indices or file names")
    return [int(t) if t.isdigit() else t for t in items]


def _bad(message: str):
    """A bad option: one line and exit status 2 (a `DatasetError`, as the CLI counts it)."""
    from ._data import CaptureError

    raise CaptureError(message)


def _writable(folder: str, flag: str, path: str) -> None:
    from .._atomic import probe_folder

    try:
        probe_folder(folder)
    except OSError as err:
        _bad(f"{flag}: {path}: cannot write in {folder} ({err.strerror or err})")


def run(args) -> int:
    """The handler: checks the options before any work, fits, writes all or nothing."""
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        _bad(f"--out: {args.out} exists and is not a folder")
    parent = os.path.dirname(out)
    if not os.path.isdir(parent):
        _bad(f"--out: {args.out}: the folder {parent} does not exist")
    _writable(out if os.path.isdir(out) else parent, "--out", args.out)
    if args.plot is not None:
        from .._optional import check

        ext = os.path.splitext(args.plot)[1].lower()
        if ext not in PLOT_OUT:
            _bad(f"--plot: {args.plot}: unsupported extension {ext or '(none)'!r} (use one of: {', '.join(PLOT_OUT)})")
        plot_dir = os.path.dirname(os.path.abspath(args.plot))
        if not os.path.isdir(plot_dir):
            _bad(f"--plot: {args.plot}: the folder {plot_dir} does not exist")
        _writable(plot_dir, "--plot", args.plot)
        check("matplotlib", "--plot", "plot")  # before the fit, not after it
    if args.iterations < 0:
        _bad(f"--iterations: must be >= 0, got {args.iterations}")
    if args.tile is not None and args.tile < 1:
        _bad(f"--tile: must be a number of pixels >= 1, got {args.tile}")
    if args.tile is None and (args.executor != "inline" or args.scheduler):
        _bad("--executor dask / --scheduler: run tiles, they need --tile PIXELS")
    if args.workers < 1:
        _bad(f"--workers: must be >= 1, got {args.workers}")
    if args.clusters is not None and args.specular != "clusters":
        _bad(f"--clusters: needs --specular clusters (got --specular {args.specular})")
    if args.clusters is not None and args.clusters < 1:
        _bad(f"--clusters: must be a number of clusters >= 1, got {args.clusters}")
    if args.tile is not None and args.specular in ("clusters", "pixel"):
        _bad(f"--tile: --specular {args.specular} is not tiled; use --specular shared or none")
    if args.tile is not None and (args.smooth > 0 or args.anchors):
        _bad("--tile: the normal field's prior is not tiled: add --smooth 0 --no-anchors")
    from ._capture import photometric_stereo

    start = time.perf_counter()
    capture = photometric_stereo(args.folder, _images(args.images), specular=args.specular, clusters=args.clusters,
                                 exponent=args.exponent, iterations=args.iterations, skirt=args.skirt,
                                 smooth=args.smooth, anchors=args.anchors, tile=args.tile,
                                 executor="dask" if args.scheduler else args.executor, workers=args.workers,
                                 scheduler=args.scheduler, staging=args.staging)
    capture.save(out, plot=args.plot)
    err = capture.angular_error()
    extra = "" if err is None else f", mean angular error {float(err[capture.mask].mean()):.2f} deg"
    print(f"phongfit: wrote {args.out} ({len(capture.names)} photographs, {int(capture.mask.sum())} pixels fitted, "
          f"{int(capture.object_mask.sum() - capture.mask.sum())} excluded; fit {capture.fit_seconds:.2f} s{extra}; "
          f"{time.perf_counter() - start:.1f} s)", file=sys.stdout)
    return 0
