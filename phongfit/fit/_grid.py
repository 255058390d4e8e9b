"""The texel grid's graph Laplacian: the smoothness prior's matrix, shared by the
textured fits (`_textured`, `_texnormal`)."""

import numpy as np


def laplacian(h, w, wrap):
    """The graph Laplacian of the texel grid's 4-neighbour edges (across the edges of
    the image with `repeat`, not with `clamp`), sparse (h w, h w): `x^T L x` is the
    sum over the edges of the squared differences."""
    import scipy.sparse as sp

    k = np.arange(h * w).reshape(h, w)
    if wrap == "repeat":
        pairs = [(k, np.roll(k, -1, 1)), (k, np.roll(k, -1, 0))]
    else:
        pairs = [(k[:, :-1], k[:, 1:]), (k[:-1], k[1:])]
    a = np.concatenate([p[0].ravel() for p in pairs])
    b = np.concatenate([p[1].ravel() for p in pairs])
    a, b = a[a != b], b[a != b]  # (a 1-texel-wide repeat texture: no self edges)
    # (a 2-texel-wide repeat texture has each edge twice, as its two wraps: both kept)
    n = h * w
    adj = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    return (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsc()


__all__ = ["laplacian"]
