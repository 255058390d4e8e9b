"""The capture's picture: normals, albedo, error maps and the residual per image."""

import numpy as np

from .._fitplot import _preview


def plot_capture(capture, path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rows, cols = np.nonzero(capture.object_mask)
    pad = 4
    r0, r1 = max(rows.min() - pad, 0), rows.max() + pad + 1
    c0, c1 = max(cols.min() - pad, 0), cols.max() + pad + 1
    crop = lambda a: None if a is None else a[r0:r1, c0:c1]  # noqa: E731 -- the object's box
    err = crop(capture.angular_error())
    panels = 4 + (err is not None)
    fig, axes = plt.subplots(1, panels, figsize=(3.6 * panels, 3.6), constrained_layout=True)
    m = crop(capture.mask)[..., None]
    normals, rho_d = crop(capture.normals), crop(capture.rho_d)
    axes[0].imshow(np.where(m, (normals + 1) / 2, 0))
    axes[0].set_title("normals (n + 1) / 2")
    axes[1].imshow(_preview(np.where(m, rho_d / max(float(np.max(rho_d)), 1e-12), 0)))
    axes[1].set_title("rho_d (scaled to its max, sRGB)")
    im = axes[2].imshow(crop(capture.residual), cmap="magma")
    axes[2].set_title("RMS residual per pixel")
    fig.colorbar(im, ax=axes[2], shrink=0.8)
    k = 3
    if err is not None:
        im = axes[3].imshow(err, cmap="viridis", vmin=0, vmax=max(5.0, float(np.nanpercentile(err, 99))))
        axes[3].set_title(f"angular error (deg), mean {np.nanmean(err):.2f}")
        fig.colorbar(im, ax=axes[3], shrink=0.8)
        k = 4
    axes[k].bar(np.arange(len(capture.names)), capture.image_relative_rmse)
    axes[k].set_xlabel("photograph")
    axes[k].set_title("relative RMSE per photograph")
    for ax in axes[:k]:
        ax.set_axis_off()
    fig.savefig(path)
    plt.close(fig)
