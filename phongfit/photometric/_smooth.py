r"""The normal field's prior, after the per-pixel solve (numpy, no JAX):

1. **Smoothing** (`smooth` = $\sigma_0$ pixels): each normal component is replaced by
   its Gaussian-weighted *local linear* regression over the object's pixels (a
   plane in the image coordinates fitted around every pixel; unlike a local mean it
   follows a curved surface without bias, and stays unbiased at the mask's edge,
   where the kernel is cut off). The width shrinks with foreshortening,
   $\sigma = \sigma_0\, n_z$: a fixed width on the surface, so the rim, where the
   normal turns fast across few pixels, is hardly smoothed. The result is
   renormalised.
2. **Highlight anchors** (`anchors`): a sharp highlight sits near the pixels whose
   normal is the half vector $h_k = (d_k + v) / |d_k + v|$ ($v = (0, 0, 1)$ the
   view); the saturated pixels of a photograph are its highlight's core, and they
   are observations the fit cannot use as values (they bound the value from below
   only) but can use as a place. Among the pixels whose fitted normal is within
   `ANCHOR_DEGREES` of $h_k$, the $N_k$ observed saturated and the $N_k$ the
   model (the fitted material at the fitted normals) predicts brightest should
   have the same mean normal; their difference, $\bar n^{\rm model}_k - \bar
   n^{\rm seen}_k$, is the normals' local error (one anchor per photograph; the
   model's own set, not $h_k$ itself, because the diffuse term shifts a saturated
   core towards its light). A correction affine in the normal, $\delta(n) = c_0 +
   C\,(n_x, n_y)$ (six numbers, ridge-regularised), is fitted to the anchors'
   differences in $(x, y)$ and added to every normal, faded out
   linearly beyond the anchors' range of $|(n_x, n_y)|$ (to zero at twice it). The
   diffuse estimate's bias comes from the BRDF's departure from the model, so it
   varies smoothly with the normal; the anchors measure it where the highlights
   are, which is where a sharp lobe needs the normals most. Fewer than
   `MIN_ANCHORS` anchors: no correction (reported).

Measured on the DiLiGenT ball in docs/photos.md.
"""

import numpy as np

__all__ = ["smooth_normals", "highlight_anchors", "anchor_correction", "MIN_ANCHORS", "ANCHOR_DEGREES"]

#: The fixed widths blended into the varying one, as fractions of sigma0.
LEVELS = (0.5, 1.0)
#: The Gaussian's support, in standard deviations.
TRUNCATE = 3.0
#: An anchor needs its saturated pixels' fitted normals within this of the half vector.
ANCHOR_DEGREES = 10.0
#: Fewer anchors than this: no correction.
MIN_ANCHORS = 6
#: The ridge on the correction's six coefficients.
RIDGE = 1e-3


def local_linear(values: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-weighted local linear regression of `values` `(H, W, C)` over the
    `mask`'s pixels, at every mask pixel: `(N, C)` in the mask's row-major order."""
    from scipy.ndimage import gaussian_filter  # scipy comes with JAX

    h, w = mask.shape
    blur = lambda a: gaussian_filter(a, sigma, mode="constant", truncate=TRUNCATE)  # noqa: E731
    m = mask.astype(np.float64)
    jj, ii = np.meshgrid(np.arange(h, dtype=np.float64) / h, np.arange(w, dtype=np.float64) / h, indexing="ij")
    phi = (np.ones_like(ii), ii, jj)
    A = np.empty((int(mask.sum()), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            A[:, a, b] = A[:, b, a] = blur(m * phi[a] * phi[b])[mask]
    A += 1e-12 * np.eye(3) * np.maximum(A[:, :1, :1], 1e-300)
    out = np.empty((A.shape[0], values.shape[-1]))
    for c in range(values.shape[-1]):
        f = values[..., c] * m
        rhs = np.stack([blur(f), blur(f * ii), blur(f * jj)], -1)[mask]
        coef = np.linalg.solve(A, rhs[..., None])[..., 0]
        out[:, c] = coef[:, 0] + coef[:, 1] * ii[mask] + coef[:, 2] * jj[mask]
    return out


def smooth_normals(normals: np.ndarray, mask: np.ndarray, sigma0: float) -> np.ndarray:
    """`normals` `(H, W, 3)` (unit on `mask`) smoothed with the width
    `sigma0 * n_z` (pixels): `(H, W, 3)`, unit on the mask, 0 elsewhere. The work
    is done on the mask's bounding box."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    out = np.zeros(mask.shape + (3,))
    out[box] = _smooth_box(np.asarray(normals, np.float64)[box], mask[box], sigma0)
    return out


def _smooth_box(normals, mask, sigma0):
    n = normals[mask]
    levels = tuple(float(f * sigma0) for f in LEVELS)
    stack = [n] + [local_linear(normals, mask, s) for s in levels]
    xs = np.array((0.0,) + levels)
    sig = np.clip(sigma0 * np.clip(n[:, 2], 0, 1), 0, levels[-1])
    i = np.clip(np.searchsorted(xs, sig) - 1, 0, len(xs) - 2)
    t = ((sig - xs[i]) / (xs[i + 1] - xs[i]))[:, None]
    st = np.stack(stack)
    ar = np.arange(len(n))
    m = (1 - t) * st[i, ar] + t * st[i + 1, ar]
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)
    out = np.zeros(mask.shape + (3,))
    out[mask] = m
    return out


def highlight_anchors(normals: np.ndarray, saturated: np.ndarray, predicted: np.ndarray, directions: np.ndarray):
    """`normals` `(P, 3)`, `saturated` `(K, P)`, `predicted` `(K, P)` the model's
    brightest channel at those normals, `directions` `(K, 3)` towards the lights:
    the anchors `(mean normal where observed saturated (A, 3), mean normal of as many
    pixels the model predicts brightest (A, 3))`, both among the pixels whose normal
    is within `ANCHOR_DEGREES` of the light's half vector."""
    v = np.array([0.0, 0.0, 1.0])
    got, want = [], []
    for k in range(len(directions)):
        h = directions[k] + v
        h = h / np.linalg.norm(h)
        near = normals @ h > np.cos(np.radians(ANCHOR_DEGREES))
        seen = saturated[k] & near
        count = int(seen.sum())
        if count == 0 or count * 2 > int(near.sum()):
            continue
        ids = np.flatnonzero(near)
        top = ids[np.argsort(-predicted[k, ids], kind="stable")[:count]]
        a, b = normals[seen].mean(0), normals[top].mean(0)
        got.append(a / np.linalg.norm(a))
        want.append(b / np.linalg.norm(b))
    return np.reshape(got, (-1, 3)), np.reshape(want, (-1, 3))


def _features(xy):
    return np.stack([np.ones(len(xy)), xy[:, 0], xy[:, 1]], 1)


def anchor_correction(normals: np.ndarray, anchors) -> tuple[np.ndarray, dict]:
    """Apply the anchors' affine correction to `normals` `(P, 3)`: the corrected
    `(P, 3)` and what was done (a dict for report.json)."""
    got, want = anchors
    info = {"anchors": int(len(got))}
    if len(got) < MIN_ANCHORS:
        info["applied"] = False
        info["why"] = f"fewer than {MIN_ANCHORS} highlight anchors"
        return normals, info
    F = _features(got[:, :2])
    D = want[:, :2] - got[:, :2]
    coef = np.linalg.solve(F.T @ F + RIDGE * np.eye(3), F.T @ D)
    reach = float(np.max(np.linalg.norm(got[:, :2], axis=1)))
    r = np.linalg.norm(normals[:, :2], axis=1)
    fade = np.clip(1 - (r - reach) / max(reach, 1e-6), 0, 1)
    delta = (_features(normals[:, :2]) @ coef) * fade[:, None]
    m = normals + np.concatenate([delta, np.zeros((len(normals), 1))], 1)
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)
    before = np.degrees(np.arccos(np.clip(np.sum(got * want, 1), -1, 1)))
    info.update(applied=True, mean_degrees_before=float(np.mean(before)), reach=reach,
                coefficients=coef.T.tolist())
    return m, info
