"""`assert_images_close`: the GLSL parity metric (phongfit/gl/_parity.py) as an
assertion for users' tests."""

import numpy as np

from .._typing import Image
from ..gl._parity import FLAT_TOL, compare, erode8


def _rgba(img, name: str) -> np.ndarray:
    a = np.asarray(img, np.float64)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"assert_images_close: {name}: expected an (H, W, 4) or (H, W, 3) image, got shape {a.shape}")
    if a.shape[-1] == 3:  # no alpha: every pixel is covered
        a = np.concatenate([a, np.ones(a.shape[:2] + (1,))], -1)
    return a


def assert_images_close(actual: Image, expected: Image, *, coverage: float = 1e-3, p999: float = 1e-3, flat_ties: float | None = None) -> dict:
    r"""Assert that two renders agree by the metric phongfit holds itself to
    against GLSL ([validation.md](../validation.md)).

    Coverage is alpha $> 0.5$. Colour differences are $\max_{RGB} |a - e|$ per
    pixel, over the common coverage eroded by one pixel in the 8-neighbourhood
    (a pixel counts when it and its 8 neighbours are covered in both images;
    the border counts as uncovered), so silhouette pixels, where one rasterizer
    may legitimately differ from another, are judged by coverage only.

    1. *Coverage*: the fraction of all pixels covered in one image only must be
       at most `coverage`.
    2. *Colour*, smooth shading (`flat_ties=None`): the 99.9th percentile of
       the differences must be at most `p999`.
    3. *Colour*, flat shading (`flat_ties` a fraction): at most `flat_ties` of
       the eroded pixels may differ by more than `p999`. A flat pixel takes the
       colour of one whole face, so a tie broken the other way changes it by a
       face-to-face step; phongfit's own flat parity test uses
       `flat_ties=1e-2`.

    **Arguments:**

    - `actual`, `expected`: `(H, W, 4)` linear RGB and coverage alpha (numpy or
      JAX arrays; an `(H, W, 3)` image counts as covered everywhere).
    - `coverage`: the largest coverage-mismatch fraction allowed.
    - `p999`: the largest 99.9th percentile of the colour difference (smooth),
      or the per-pixel tolerance (flat).
    - `flat_ties`: `None`, or the largest fraction of eroded pixels allowed over
      `p999` (the flat-shading rule).

    **Returns:** the parity numbers (`phongfit.gl._parity.compare`'s dict), when
    the images agree.

    **Raises:** `AssertionError` naming each figure that failed, its value and
    its limit. Non-finite values fail.
    """
    a, e = _rgba(actual, "actual"), _rgba(expected, "expected")
    if a.shape != e.shape:
        raise AssertionError(f"assert_images_close: shapes differ: actual {a.shape}, expected {e.shape}")
    errors = []
    for name, img in (("actual", a), ("expected", e)):
        bad = ~np.isfinite(img)
        if bad.any():
            errors.append(f"{name} has {int(bad.any(-1).sum())} pixel(s) with non-finite values")
    if errors:
        raise AssertionError("assert_images_close: " + "; ".join(errors))

    stats = compare(a, e)
    if stats["coverage_mismatch_frac"] > coverage:
        msg = (
            f"coverage: {stats['coverage_mismatch_frac']:.4%} of the pixels ({stats['coverage_mismatch']} of "
            f"{stats['pixels']}) are covered (alpha > 0.5) in one image only, allowed {coverage:.4%} "
            f"(actual covers {stats['covered_jax']}, expected {stats['covered_glsl']})"
        )
        if "mismatch_pixels" in stats:
            msg += f"; first mismatches (row, col): {stats['mismatch_pixels']}"
        errors.append(msg)
    eroded = f"the {stats['eroded']} pixels of the eroded common coverage"
    if flat_ties is None:
        if stats["p999"] > p999:
            errors.append(
                f"p999: the 99.9th percentile of max_RGB |actual - expected| over {eroded} is {stats['p999']:.3g}, "
                f"allowed {p999:.3g} (max {stats['max']:.3g} at (row, col) {stats.get('argmax')})"
            )
    else:
        if p999 == FLAT_TOL:
            frac = stats["frac_over_tol"]
        else:
            inner = erode8((a[..., 3] > 0.5) & (e[..., 3] > 0.5))
            diff = np.abs(a[..., :3] - e[..., :3]).max(-1)[inner]
            frac = float(np.mean(diff > p999)) if diff.size else 0.0
        stats["frac_over_tol"] = frac
        if frac > flat_ties:
            errors.append(
                f"flat_ties: {frac:.4%} of {eroded} differ by more than {p999:.3g}, "
                f"allowed {flat_ties:.4%} (max {stats['max']:.3g} at (row, col) {stats.get('argmax')})"
            )
    if errors:
        raise AssertionError("assert_images_close: the images differ:\n  " + "\n  ".join(errors))
    return stats
