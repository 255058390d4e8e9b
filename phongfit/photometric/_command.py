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
        "report.json into OUTDIR, all or nothing.",
    )
    p.add_argument("folder", metavar="FOLDER")
    p.add_argument("--out", required=True, metavar="OUTDIR", help="output folder (made when it does not exist)")
    p.add_argument("--images", metavar="LIST", help="comma-separated 0-based indices into filenames.txt and/or file names (default: all)")
    p.add_argument("--specular", choices=("shared", "none"), default="shared", help="one specular lobe for the object (default) or none")
    p.add_argument("--exponent", choices=("fit", "phong"), default="fit",
                   help="the normal stage's diffuse fall-off: fitted (default) or Lambert's cosine")
    p.add_argument("--iterations", type=int, default=2, metavar="N", help="refinement rounds after the start (default: 2)")
    p.add_argument("--plot", metavar="REPORT.png", help="also write a picture (.png, .pdf or .svg)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .._atomic import probe_folder
    from .._cli import PROG, InputError, _check_ext, _check_writable, _images

    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out: {args.out} exists and is not a folder")
    parent = os.path.dirname(out)
    if not os.path.isdir(parent):
        raise InputError(f"--out: {args.out}: the folder {parent} does not exist")
    try:
        probe_folder(parent)
        if os.path.isdir(out):
            probe_folder(out)
    except OSError as err:
        raise InputError(f"--out: {args.out}: cannot write there ({err.strerror or err})") from None
    if args.plot is not None:
        from .._optional import check

        _check_ext(args.plot, "--plot", PLOT_OUT)
        _check_writable(args.plot, "--plot")
        check("matplotlib", "--plot", "plot")  # before the fit, not after it
    if args.iterations < 0:
        raise InputError(f"--iterations: must be >= 0, got {args.iterations}")
    from ._capture import photometric_stereo

    start = time.perf_counter()
    capture = photometric_stereo(args.folder, _images(args.images), specular=args.specular,
                                 exponent=args.exponent, iterations=args.iterations)
    capture.save(out, plot=args.plot)
    err = capture.angular_error()
    extra = "" if err is None else f", mean angular error {float(np_mean(err, capture.mask)):.2f} deg"
    print(f"{PROG}: wrote {args.out} ({len(capture.names)} photographs, {int(capture.mask.sum())} pixels fitted, "
          f"{int(capture.object_mask.sum() - capture.mask.sum())} excluded; fit {capture.fit_seconds:.2f} s{extra}; "
          f"{time.perf_counter() - start:.1f} s)", file=sys.stdout)
    return 0


def np_mean(err, mask):
    import numpy as np

    return np.mean(err[mask])
