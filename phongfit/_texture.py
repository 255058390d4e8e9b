r"""UV textures: `Texture` (texels, wrap mode) and the bilinear sampler, in OpenGL's
conventions (docs/textures.md).

- `texels` is `(H, W, C)` linear float in **image order**: row 0 is the top row
  of the image file, as every image phongfit reads or returns.
- Texture coordinates $(u, v)$: $u = 0$ is the left edge, $v = 0$ the **bottom**
  edge of the image, $(1, 1)$ its top-right corner. Texel $(i, j)$ (column $i$
  from the left, row $j$ from the bottom, i.e. image row $H - 1 - j$) has its
  centre at $((i + \frac12) / W, (j + \frac12) / H)$.
- Filtering is bilinear (`GL_LINEAR`) between the four nearest texel centres; no
  mipmaps. `wrap="repeat"` (`GL_REPEAT`, the default) takes texel indices modulo
  the size, so the left and right columns (and top and bottom rows) blend across
  the edge; `wrap="clamp"` (`GL_CLAMP_TO_EDGE`) holds the edge texels beyond the
  outermost centres.

`sample` is pure JAX, differentiable in the texels and in `uv` (the weights are
affine in $u, v$ between texel centres; `floor` is piecewise constant, so the
gradient at a texel centre or an edge is the one-sided one from the cell the
point falls in: finite, never NaN). Nothing here knows about files: the scene
reader (`phongfit._scene_io`, `phongfit.io._texture`) builds textures.
"""

import hashlib
import json
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._errors import SceneError
from ._typing import Leaf

WRAPS = ("repeat", "clamp")

#: The largest texture side in texels (both sides: 8192 x 8192 at most).
MAX_TEXTURE_SIDE = 8192


def _fingerprint(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.blake2b(digest_size=16)
    h.update(str((a.shape, a.dtype.str)).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _fail(field: str, msg: str):
    raise SceneError(f"{field}: {msg}" if field else msg)


class Texture(eqx.Module):
    """A UV texture: `(H, W, C)` linear texels, image order (row 0 = the top row of
    the file), and how coordinates outside $[0, 1]$ wrap.

    `Texture(texels, wrap="repeat")`: `texels` is `(H, W, C)` (or `(H, W)`, one
    channel), finite, each side 1..`MAX_TEXTURE_SIDE`; `wrap` is `"repeat"` or
    `"clamp"` (static). `origin` (static) is the scene file's texture object
    (`{"texture": PATH, ...}`), kept only while the texels are the ones read from
    it: `to_dict()` falls back to the texels inline after an edit.

    A texel holds the parameter's own value: a reflectance for `rho_*`, the
    exponent for `shininess`, the tangent-space unit normal $n$ (decoded from the
    file's $(n + 1) / 2$) for a normal map.
    """

    texels: Float[Leaf, "H W C"]
    wrap: str = eqx.field(static=True, default="repeat")
    origin: str | None = eqx.field(static=True, default=None, repr=False)
    fingerprint: str | None = eqx.field(static=True, default=None, repr=False)

    def __init__(self, texels, wrap: str = "repeat", *, origin: dict | None = None, field: str = "texture"):
        if not isinstance(wrap, str) or wrap not in WRAPS:
            _fail(f"{field}.wrap", f"unknown value {wrap!r} (expected one of: {', '.join(WRAPS)})")
        if isinstance(texels, jax.Array):  # traced or on the device: kept as it is
            if texels.ndim == 2:
                texels = texels[:, :, None]
            if texels.ndim != 3:
                _fail(field, f"expected (H, W, C) texels, got shape {texels.shape}")
            self.texels = texels
            self.wrap = wrap
            self.origin = self.fingerprint = None
            return
        try:
            a = np.asarray(texels, np.float64)
        except (TypeError, ValueError, OverflowError):
            _fail(field, "expected (H, W, C) texels: nested lists of numbers")
        if a.ndim == 2:
            a = a[:, :, None]
        if a.ndim != 3 or 0 in a.shape:
            _fail(field, f"expected (H, W, C) texels, got shape {a.shape}")
        h, w, _ = a.shape
        if h > MAX_TEXTURE_SIDE or w > MAX_TEXTURE_SIDE:
            _fail(field, f"a {w} x {h} texture, larger than the limit of {MAX_TEXTURE_SIDE} x {MAX_TEXTURE_SIDE} texels")
        bad = ~np.isfinite(a)
        if bad.any():
            r, c, _ = np.argwhere(bad)[0]
            _fail(field, f"{int(bad.any(axis=2).sum())} texels are not finite (first at row {r}, column {c})")
        a.flags.writeable = False
        self.texels = a
        self.wrap = wrap
        self.origin = None if origin is None else json.dumps(origin, sort_keys=True)
        self.fingerprint = None if origin is None else _fingerprint(a)

    @property
    def shape(self) -> tuple[int, int, int]:
        """`(H, W, C)`."""
        return tuple(int(x) for x in self.texels.shape)

    @property
    def channels(self) -> int:
        return int(self.texels.shape[2])

    def to_dict(self) -> dict:
        """The scene file's texture object: its origin (`{"texture": PATH, ...}`)
        while the texels are the ones read from it, else the texels inline
        (`{"texels": [...], "wrap": ...}`, linear, image order)."""
        if self.origin is not None and isinstance(self.texels, np.ndarray):
            if _fingerprint(self.texels) == self.fingerprint:
                return json.loads(self.origin)
        try:
            texels = np.asarray(self.texels, np.float64)
        except Exception as err:  # noqa: BLE001 -- a tracer
            raise SceneError(f"to_dict: a texture is not concrete ({type(err).__name__}); call it outside jit/grad") from None
        return {"texels": texels.tolist(), "wrap": self.wrap}

    # A texture is not a number: using one where a value goes says so in one line
    # instead of failing deep inside JAX (the renderer samples it, `at_fragments`).
    def _not_a_value(self, *_):
        raise SceneError(
            "a texture is not a value: sample it at texture coordinates with phongfit._texture.sample "
            "(docs/textures.md)"
        )

    __mul__ = __rmul__ = __add__ = __radd__ = __sub__ = __rsub__ = __truediv__ = __rtruediv__ = _not_a_value
    __pow__ = __rpow__ = __neg__ = __array__ = __jax_array__ = __float__ = _not_a_value


def _indices(x, size: int, wrap: str):
    """The two texel indices around texture-space coordinate `x` (texel centres at
    integers) and the weight of the second."""
    x0 = jnp.floor(x)
    f = x - x0
    i0 = x0.astype(jnp.int32)
    i1 = i0 + 1
    if wrap == "repeat":
        i0, i1 = jnp.mod(i0, size), jnp.mod(i1, size)
    else:
        i0, i1 = jnp.clip(i0, 0, size - 1), jnp.clip(i1, 0, size - 1)
    return i0, i1, f


def bilinear(
    texels: Float[ArrayLike, "H W C"], uv: Float[ArrayLike, "*batch 2"], wrap: str = "repeat"
) -> Float[Array, "*batch C"]:
    r"""Bilinear lookup of `(H, W, C)` texels (image order) at texture coordinates
    `uv` (`v = 0` at the bottom row), OpenGL's `GL_LINEAR` without mipmaps.

    **Arguments:**

    - `texels`: `(H, W, C)` linear values, row 0 = the top row of the image.
    - `uv`: `(..., 2)` texture coordinates; any real values (outside $[0, 1]$ they
      wrap as `wrap` says).
    - `wrap`: `"repeat"` or `"clamp"` (clamp to edge).

    **Returns:** `(..., C)`: with $x = uW - \frac12$, $y = vH - \frac12$ (texel
    centres at integers, $y$ counted from the bottom row), the weights
    $x - \lfloor x\rfloor$ and $y - \lfloor y\rfloor$ between the four texels around
    $(x, y)$.
    """
    if wrap not in WRAPS:
        raise SceneError(f"wrap: unknown value {wrap!r} (expected one of: {', '.join(WRAPS)})")
    texels = jnp.asarray(texels)
    uv = jnp.asarray(uv)
    h, w = texels.shape[0], texels.shape[1]
    x = uv[..., 0] * w - 0.5
    y = uv[..., 1] * h - 0.5
    i0, i1, fx = _indices(x, w, wrap)
    j0, j1, fy = _indices(y, h, wrap)
    # rows from the bottom -> image rows from the top
    r0, r1 = (h - 1) - j0, (h - 1) - j1
    fx, fy = fx[..., None].astype(texels.dtype), fy[..., None].astype(texels.dtype)
    t00, t10 = texels[r0, i0], texels[r0, i1]
    t01, t11 = texels[r1, i0], texels[r1, i1]
    bottom = t00 + fx * (t10 - t00)
    top = t01 + fx * (t11 - t01)
    return bottom + fy * (top - bottom)


class Taps(NamedTuple):
    """The four texels of a bilinear lookup and their weights, per point: `index[k]`
    is the flat index `row * W + column` (image order) of tap `k` (bottom-left,
    bottom-right, top-left, top-right), `weight[k]` its weight; the value is
    `sum_k weight[k] * texels.reshape(H * W, C)[index[k]]`, linear in the texels.
    A fitter takes these as the texels' columns of its linear map."""

    index: tuple
    weight: tuple


def taps(size: tuple[int, int], u, v, wrap: str = "repeat") -> Taps:
    """The bilinear taps of an `(H, W)` texture at texture coordinates `u`, `v`
    (arrays of one shape): `bilinear`'s lookup, as indices and weights."""
    h, w = size
    i0, i1, fx = _indices(u * w - 0.5, w, wrap)
    j0, j1, fy = _indices(v * h - 0.5, h, wrap)
    r0, r1 = (h - 1) - j0, (h - 1) - j1  # rows from the bottom -> image rows
    index = (r0 * w + i0, r0 * w + i1, r1 * w + i0, r1 * w + i1)
    weight = ((1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy)
    return Taps(index, weight)


def sample_at(texture: Texture, u, v) -> Array:
    """The texture at `u`, `v` (arrays of one shape): that shape plus `(C,)`. The
    arithmetic of `bilinear`, with each tap one gather of a texel's `C` channels
    from the `(H W, C)` table (a third of the time of one gather per channel on CPU)."""
    h, w, c = texture.texels.shape
    i0, i1, fx = _indices(u * w - 0.5, w, texture.wrap)
    j0, j1, fy = _indices(v * h - 0.5, h, texture.wrap)
    r0, r1 = (h - 1) - j0, (h - 1) - j1
    flat = texture.texels.reshape(h * w, c)
    fx, fy = fx[..., None].astype(flat.dtype), fy[..., None].astype(flat.dtype)
    t00, t10, t01, t11 = flat[r0 * w + i0], flat[r0 * w + i1], flat[r1 * w + i0], flat[r1 * w + i1]
    bottom = t00 + fx * (t10 - t00)
    top = t01 + fx * (t11 - t01)
    return bottom + fy * (top - bottom)


def _tap_keys(size: int, wrap: str, xp=jnp):
    """The two texel indices (counted from the bottom / the left) of each value of
    `sample_quads`' key along one axis: `floor(x)` wrapped (repeat, `size` keys) or
    clipped to `[-1, size - 1]` plus one (clamp, `size + 1` keys), as `_indices` takes them."""
    if wrap == "repeat":
        k = xp.arange(size, dtype=xp.int32)
        return k, xp.mod(k + 1, size)
    k = xp.arange(size + 1, dtype=xp.int32) - 1
    return xp.clip(k, 0, size - 1), xp.clip(k + 1, 0, size - 1)


def quad_table(texture: Texture, xp=jnp) -> "Array | np.ndarray":
    """The four bilinear taps of every cell of a texture side by side, `(keys_y *
    keys_x, 4 C)` (bottom-left, bottom-right, top-left, top-right): `sample_quads`
    reads a sample's four taps with one gather of `4 C` contiguous values. `xp=np`
    makes it on the host from host texels (a source made per trial map of a fit:
    eight eager JAX gathers cost 5-10 ms)."""
    h, w, c = texture.texels.shape
    j0, j1 = _tap_keys(h, texture.wrap, xp)
    i0, i1 = _tap_keys(w, texture.wrap, xp)
    r0, r1 = (h - 1) - j0, (h - 1) - j1
    t = texture.texels
    if xp is np:  # (filled in place: a third less time than the concatenation)
        quads = np.empty((len(r0), len(i0), 4, c), t.dtype)
        bottom, top = t[r0], t[r1]
        quads[:, :, 0], quads[:, :, 1], quads[:, :, 2], quads[:, :, 3] = bottom[:, i0], bottom[:, i1], top[:, i0], top[:, i1]
    else:
        quads = xp.concatenate(
            [t[r0][:, i0], t[r0][:, i1], t[r1][:, i0], t[r1][:, i1]], -1
        )  # (keys_y, keys_x, 4 C)
    return quads.reshape(-1, 4 * c)


def sample_quads(texture: Texture, u, v, quads=None) -> Array:
    """`sample_at` (the same arithmetic, the same values) with the four taps read from
    `quad_table` (`quads`, made here if not given) by one gather per sample: cheaper
    where the sample is consumed by several expressions (a normal map's texel)."""
    h, w, c = texture.texels.shape
    quads = quad_table(texture) if quads is None else quads
    x0, fx = _floor_frac(u * w - 0.5)
    y0, fy = _floor_frac(v * h - 0.5)
    if texture.wrap == "repeat":
        kx, ky, kw = jnp.mod(x0, w), jnp.mod(y0, h), w
    else:
        kx, ky, kw = jnp.clip(x0, -1, w - 1) + 1, jnp.clip(y0, -1, h - 1) + 1, w + 1
    q = quads[ky * kw + kx]
    fx, fy = fx[..., None].astype(quads.dtype), fy[..., None].astype(quads.dtype)
    t00, t10, t01, t11 = q[..., :c], q[..., c : 2 * c], q[..., 2 * c : 3 * c], q[..., 3 * c :]
    bottom = t00 + fx * (t10 - t00)
    top = t01 + fx * (t11 - t01)
    return bottom + fy * (top - bottom)


def _floor_frac(x):
    x0 = jnp.floor(x)
    return x0.astype(jnp.int32), x - x0


def sample_channels(texture: Texture, u, v) -> tuple:
    """`sample_at`, one array of `u`'s shape per channel (the renderer's layout,
    `_numerics.Vec3`)."""
    out = sample_at(texture, u, v)
    return tuple(out[..., k] for k in range(out.shape[-1]))


def sample(texture: Texture, uv: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch C"]:
    """The texture's values at texture coordinates `uv` (`(..., 2)`): `bilinear`
    with the texture's own wrap mode.

    **Returns:** `(..., C)`, in the texels' dtype.
    """
    return bilinear(texture.texels, uv, texture.wrap)


__all__ = ["MAX_TEXTURE_SIDE", "WRAPS", "Taps", "Texture", "bilinear", "quad_table", "sample", "sample_at", "sample_channels", "sample_quads", "taps"]
