"""The numerics kernel: safe normalize, safe pow, reflect, safe division.

Every function here is finite in value *and* gradient at its singular points, by
the double-where trick of the JAX FAQ: make the input safe, compute, then select.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float


def safe_norm(x: Float[Array, "... 3"], axis: int = -1) -> Float[Array, "..."]:
    """Euclidean norm whose gradient at zero is zero rather than NaN."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    nonzero = sq > 0
    safe_sq = jnp.where(nonzero, sq, 1)
    return jnp.squeeze(jnp.where(nonzero, jnp.sqrt(safe_sq), 0), axis=axis)


def safe_normalize(x: Float[Array, "... 3"], axis: int = -1) -> Float[Array, "... 3"]:
    """`x / |x|`, and `0` (with a zero gradient) where `|x| = 0`."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    nonzero = sq > 0
    safe_sq = jnp.where(nonzero, sq, 1)
    return jnp.where(nonzero, x * jnp.reciprocal(jnp.sqrt(safe_sq)), 0)


def safe_div(a, b):
    """`a / b`, and `0` where `b = 0`, with finite gradients."""
    nonzero = b != 0
    return jnp.where(nonzero, a / jnp.where(nonzero, b, 1), 0)


def safe_pow(x, s):
    """`x**s` for `x >= 0`, `s > 0`, with `pow(0, s) = 0`.

    Computed as `where(x > 0, exp(s log(where(x > 0, x, 1))), 0)`: the value and
    the derivative in `s` are finite for every `s > 0`, `x = 0` included. The
    derivative in `x` is `s x^(s-1)`, which for `s < 1` grows without bound as
    `x -> 0+`; at `x = 0` itself it is defined as 0 (the branch that is taken is
    the constant 0).
    """
    positive = x > 0
    safe_x = jnp.where(positive, x, 1)
    return jnp.where(positive, jnp.exp(s * jnp.log(safe_x)), 0)


def reflect(l: Float[Array, "... 3"], n: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """GLSL `reflect(l, n) = l - 2 <n, l> n`."""
    return l - 2 * jnp.sum(n * l, axis=-1, keepdims=True) * n


def dot(a, b):
    return jnp.sum(a * b, axis=-1)


# -- Structure of arrays ---------------------------------------------------------
#
# The same operations on vectors held as three separate arrays (x, y, z) of any
# one shape, rather than one array with a minor axis of 3: XLA on CPU vectorises
# elementwise work on (H, W) arrays well and work on (H, W, 3) arrays poorly. The
# numerics (the double-where trick) are exactly those of the functions above.


def dot3(a, b):
    """`<a, b>` of two vectors given as 3-tuples of arrays (or of scalars)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def safe_normalize3(x):
    """`safe_normalize` of a 3-tuple of arrays; also returns `|x|^2`."""
    sq = dot3(x, x)
    nonzero = sq > 0
    inv = jnp.reciprocal(jnp.sqrt(jnp.where(nonzero, sq, 1)))
    return tuple(jnp.where(nonzero, c * inv, 0) for c in x), sq


def safe_norm_sq(sq):
    """`safe_norm` from the squared norm."""
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1)), 0)


def reflect3(l, n, ndotl=None):
    """`reflect` of 3-tuples of arrays; `ndotl` = `<n, l>` if already known."""
    k = 2 * (dot3(n, l) if ndotl is None else ndotl)
    return tuple(lc - k * nc for lc, nc in zip(l, n))


def unstack3(x):
    """A (..., 3) array as a 3-tuple of (...) arrays."""
    return x[..., 0], x[..., 1], x[..., 2]
