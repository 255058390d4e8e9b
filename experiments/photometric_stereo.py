"""Photometric stereo on the DiLiGenT ball: angular error and held-out error against
run time, for the start and each refinement (docs/photos.md's table).

    PYTHONPATH=. .venv/bin/python experiments/photometric_stereo.py [--folder F] [--quick]

- Angular error: mean / median degrees against Normal_gt.mat (only compared
  with) of the capture fitted on all the folder's photographs.
- Held out: fitted on the even positions of filenames.txt (24 of the 48), the
  relative RMSE sqrt(sum d^2 / sum t^2) on the odd ones (docs/conventions.md
  section 8: mask, no saturated channel, photo units), via `Capture.predict`;
  and the reference: today's `pf.fit` (one uniform material) on the
  ground-truth normals, on the same split.
- fit_seconds: the solve alone (median of `--repeats` after the compiled one);
  peak memory: the process's maximum resident set (ru_maxrss).
- `--modes`: the default against `specular="clusters"` (K chosen, K = 2, 3) and
  `specular="pixel"`, the timed solves interleaved round by round, fit_seconds
  also as the median ratio to the default's in the same round.

Writes experiments/out/photometric_stereo/results_SPLIT.json. The machine it runs on is
shared: timings move with the load, which the output records.
"""

import argparse
import json
import os
import resource
import time

import numpy as np

import phongfit as pf

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT = os.environ.get("PHONGFIT_DILIGENT") or os.path.join(HERE, "..", "..", "shared", "data", "diligent_ball")

OFF = {"smooth": 0.0, "anchors": False}
CONFIGS = [
    ("start (robust Woodham)", {"iterations": 0, **OFF}),
    ("refined, Phong (p = 1), 2 rounds, no prior", {"iterations": 2, "exponent": "phong", **OFF}),
    ("refined, fitted p, 1 round, no prior", {"iterations": 1, **OFF}),
    ("refined, fitted p, 2 rounds, no prior (0.3 before the prior)", {"iterations": 2, **OFF}),
    ("refined + final robust round, no prior", {"iterations": 2, "final": 1, **OFF}),
    ("refined + skirt (s2 from 10), no prior", {"iterations": 2, "skirt": 10.0, **OFF}),
    ("refined + anchors only", {"iterations": 2, "smooth": 0.0}),
    ("refined + smoothing 8 px only", {"iterations": 2, "anchors": False}),
    ("refined + smoothing 6 px + anchors", {"iterations": 2, "smooth": 6.0}),
    ("refined + smoothing 8 px + anchors (default)", {"iterations": 2}),
    ("refined + smoothing 10 px + anchors", {"iterations": 2, "smooth": 10.0}),
    ("refined + skirt + smoothing 8 px + anchors", {"iterations": 2, "skirt": 10.0}),
    # The specular modes (phongfit/photometric/_specular.py), each on the default's normals.
    ("default, specular clusters, K chosen", {"iterations": 2, "specular": "clusters"}),
    ("default, specular clusters, K = 2", {"iterations": 2, "specular": "clusters", "clusters": 2}),
    ("default, specular clusters, K = 3", {"iterations": 2, "specular": "clusters", "clusters": 3}),
    ("default, specular pixel", {"iterations": 2, "specular": "pixel"}),
]
DEFAULT_ROW = 9
#: --modes: the default and the specular modes, interleaved round by round.
MODE_ROWS = (9, 12, 13, 14, 15)


def held_out(capture, data, ids):
    num = den = 0.0
    for i in ids:
        pred = capture.predict(data.directions[i], data.intensities[i])
        used = capture.mask & ~data.saturated[i]
        num += float(np.sum((pred[used] - data.images[i][used]) ** 2))
        den += float(np.sum(data.images[i][used].astype(np.float64) ** 2))
    return float(np.sqrt(num / den))


def reference(folder, fit_ids, test_ids):
    """Today's uniform material on the ground-truth normals, fitted on `fit_ids`."""
    scenes, targets = pf.load_photometric_stereo(folder)
    res = pf.fit([scenes[i] for i in fit_ids], [targets[i] for i in fit_ids])
    num = den = 0.0
    for i in test_ids:
        image = np.asarray(pf.render(scenes[i].replace(material=res.material)))
        used = targets[i][..., 3] == 1
        num += float(np.sum((image[used, :3] - targets[i][used, :3]) ** 2))
        den += float(np.sum(targets[i][used, :3] ** 2))
    return float(np.sqrt(num / den)), res.fit_seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", default=DEFAULT)
    ap.add_argument("--repeats", type=int, default=3, help="timed solves per configuration (median)")
    ap.add_argument("--quick", action="store_true", help="the default configuration only")
    ap.add_argument("--rows", help="comma-separated row numbers of CONFIGS to run (0-based; default: all)")
    ap.add_argument("--modes", action="store_true",
                    help="the default and the specular modes (rows 9, 12-15), their timed solves interleaved "
                    "(round r runs every row once), with fit_seconds also as a ratio to the default's")
    ap.add_argument("--split", choices=("even", "mod4"), default="even",
                    help="fit on the even positions and predict the odd (default), or fit on positions 0, 3 mod 4 "
                    "and predict 1, 2 mod 4 (a second split, to check what was tuned on the first)")
    ap.add_argument("--out", default=os.path.join(HERE, "out", "photometric_stereo"))
    args = ap.parse_args()
    from phongfit.photometric import read_capture, woodham

    data = read_capture(args.folder)
    K = len(data.names)
    if args.split == "even":
        fit_ids, test_ids = list(range(0, K, 2)), list(range(1, K, 2))
    else:
        fit_ids, test_ids = [i for i in range(K) if i % 4 in (0, 3)], [i for i in range(K) if i % 4 in (1, 2)]
    mask = data.mask
    Y = data.images[:, mask].transpose(1, 0, 2)
    gt = data.ground_truth[mask]
    w = woodham(Y, data.directions, data.intensities)
    base = float(np.mean(np.degrees(np.arccos(np.clip(np.sum(w * gt, 1), -1, 1)))))
    print(f"Woodham least squares (every observation): {base:.3f} deg; load average {os.getloadavg()}")
    ref, ref_seconds = reference(args.folder, fit_ids, test_ids)
    print(f"reference: uniform material on the ground-truth normals, split {args.split}, held-out {ref:.4f} ({ref_seconds:.2f} s)")
    rows = []
    rows_run = [CONFIGS[int(i)] for i in args.rows.split(",")] if args.rows else CONFIGS
    if args.modes:
        rows_run = [CONFIGS[i] for i in MODE_ROWS]
    chosen = CONFIGS[DEFAULT_ROW : DEFAULT_ROW + 1] if args.quick else rows_run
    # Paired, interleaved rounds: every configuration once per round (the load moves).
    caps, timings = {}, {label: [] for label, _ in chosen}
    for _ in range(args.repeats):
        for label, kw in chosen:
            caps[label] = pf.photometric_stereo(data, **kw)
            timings[label].append(caps[label].fit_seconds)
    for label, kw in chosen:
        cap, times = caps[label], timings[label]
        err = cap.angular_error()[cap.mask]
        half = pf.photometric_stereo(data, images=fit_ids, **kw)
        row = {
            "config": label, **kw,
            "fit_seconds": float(np.median(times)), "fit_seconds_all": times, "compile_seconds": cap.compile_seconds,
            "mean_deg": float(np.mean(err)), "median_deg": float(np.median(err)),
            "held_out": held_out(half, data, test_ids), "in_sample_half": held_out(half, data, fit_ids),
            "p": cap.diffuse_exponent, "outliers": int(cap.outliers.sum()), "specular": cap.specular,
        }
        if cap.specular in ("shared", "none"):
            row.update(shininess=float(cap.shininess), rho_s=[float(x) for x in cap.rho_s])
        elif cap.specular == "clusters":
            row.update(shininess=[float(x) for x in cap.shininess], rho_s=np.asarray(cap.rho_s).tolist(),
                       k=cap.specular_info["k"], k_half=half.specular_info["k"],
                       criterion=cap.specular_info.get("held_out_rss"))
        else:
            s_map = np.log(cap.shininess[cap.mask])
            row.update(shininess_median=float(np.exp(np.median(s_map))), no_highlight=cap.specular_info["no_highlight"])
        rows.append(row)
        base = timings.get(CONFIGS[DEFAULT_ROW][0])
        if base:
            row["fit_seconds_ratio"] = float(np.median(np.asarray(times) / np.asarray(base)))
        extra = f"  ratio {row['fit_seconds_ratio']:.2f}" if base else ""
        print(f"{label:40s} {row['fit_seconds']:6.2f} s  mean {row['mean_deg']:.3f}  median {row['median_deg']:.3f}  "
              f"held-out {row['held_out']:.4f}  K {row.get('k', '-')}/{row.get('k_half', '-')}{extra}", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(f"peak resident memory {peak:.2f} GiB")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"results_{args.split}.json"), "w") as f:
        json.dump({"split": args.split, "woodham_deg": base, "reference_held_out": ref, "rows": rows, "peak_gib": peak,
                   "load_average": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M")}, f, indent=2)


if __name__ == "__main__":
    main()
