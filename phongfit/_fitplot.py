"""The fit report: target | fit | difference heat map, beside the error-against-time curve;
for a textured fit, one more row per fitted texture: the texels, their standard
errors and the undetermined texels."""

import os
from collections.abc import Sequence

import numpy as np

from ._atomic import atomic_path
from ._scene_io import Scene
from ._typing import AnyTarget, Target
from .io._image import ImageError

#: The formats a report is written in, by file extension.
FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}


def _preview(rgb):
    """Linear RGB -> display values (sRGB curve, clipped); NaN -> black."""
    x = np.clip(np.nan_to_num(np.asarray(rgb, np.float64), nan=0.0), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _texture_row(fig, row, name, result) -> None:
    """A fitted texture (image order), its standard errors (largest over the
    channels; blank where not determined) and its undetermined texels."""
    info = result.textures[name]
    und = np.asarray(info["undetermined_map"], bool)
    tex = np.asarray(result.material[name], np.float64)
    row[0].imshow(_preview(tex if tex.shape[2] == 3 else np.repeat(tex, 3, axis=2)), interpolation="nearest")
    row[0].set_title(f"{name} (fitted)")
    se = np.max(np.asarray(result.standard_errors[name], np.float64), axis=-1)
    se = np.where(und | ~np.isfinite(se), np.nan, se)
    top = np.nanmax(se) if np.any(np.isfinite(se)) else 1.0
    im = row[1].imshow(se, cmap="viridis", vmin=0, vmax=top if top > 0 else 1, interpolation="nearest")
    row[1].set_title(f"{name}: standard error")
    fig.colorbar(im, ax=row[1], fraction=0.046, pad=0.04)
    row[2].imshow(und, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    row[2].set_title(f"{name}: undetermined (white: {int(und.sum())})")
    for ax in row[:3]:
        ax.set_xticks([])
        ax.set_yticks([])
    row[3].axis("off")


def plot_fit_report(
    scene: Scene | Sequence[Scene] | None,
    target: Target | Sequence[AnyTarget],
    result,
    path,
    *,
    index: int = 0,
    title: str | None = None,
) -> str:
    """Write the report figure of `result` for target `index`, whole or not at all.

    **Arguments:**

    - `scene`, `target`: what was fitted (the target as given to `fit`).
    - `result`: the `FitResult`.
    - `path`: the file; its extension names the format: `.png`, `.pdf` or `.svg`
      (anything else raises `ValueError` before any work).
    - `index`: which target of a joint fit.
    - `title`: an optional title above the figure.

    **Returns:** `path`."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise ImageError(f"{path}: unsupported extension {ext or '(none)'!r} for a report (use one of: {', '.join(FORMATS)})")
    from ._optional import require

    matplotlib = require("matplotlib", "a report figure", "plot")
    matplotlib.use("Agg", force=False)
    plt = require("matplotlib.pyplot", "a report figure", "plot")

    if isinstance(target, (list, tuple)):  # a joint fit's targets: the one shown
        target = target[index]
    tgt = np.asarray(target, np.float64)[..., :3]
    model = result.model_images()[index]
    fitted = np.isfinite(model[..., 0])
    shown = np.where(fitted[..., None], model, 0.0)
    diff = np.where(fitted, np.sqrt(np.mean((np.nan_to_num(tgt) - shown) ** 2, axis=-1)), np.nan)

    textures = list(getattr(result, "textures", None) or {})
    fig, rows = plt.subplots(1 + len(textures), 4, figsize=(16, 4.2 * (1 + len(textures))),
                             gridspec_kw={"width_ratios": [1, 1, 1.2, 1.5]}, squeeze=False)
    axes = rows[0]
    axes[0].imshow(_preview(tgt), interpolation="nearest")
    axes[0].set_title("target")
    axes[1].imshow(_preview(np.where(fitted[..., None], model, np.nan_to_num(tgt) * 0)), interpolation="nearest")
    axes[1].set_title("fit (fitted pixels)")
    vmax = np.nanmax(diff) if np.any(fitted) else 1.0
    im = axes[2].imshow(diff, cmap="inferno", vmin=0, vmax=vmax if vmax > 0 else 1, interpolation="nearest")
    axes[2].set_title("|target - fit| (RMS over RGB)")
    fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.04)
    for ax in axes[:3]:
        ax.set_xticks([])
        ax.set_yticks([])
    ax = axes[3]
    t = np.array([h["t"] for h in result.history]) * 1e3
    rm = np.array([h["rmse"] for h in result.history])
    ax.semilogy(t, np.maximum(rm, 1e-17), "o-", label="image RMSE")
    if result.history and "param_error" in result.history[0]:
        pe = np.array([h["param_error"] for h in result.history])
        ax.semilogy(t, np.maximum(pe, 1e-17), "s-", label="parameter error (max rel.)")
    ax.set_xlabel("time since the start of the solve [ms]")
    ax.set_title(f"{result.solver}: {result.iterations} it., {result.fit_seconds * 1e3:.1f} ms "
                 f"(+{result.compile_seconds:.1f} s compile)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    for name, row in zip(textures, rows[1:]):
        _texture_row(fig, row, name, result)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    try:
        with atomic_path(path, ext) as tmp:
            fig.savefig(tmp, dpi=100, format=FORMATS[ext])
    finally:
        plt.close(fig)
    return path
