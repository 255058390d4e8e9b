"""The numerics kernel: safe normalize, safe pow, reflect, safe division.

Every function here is finite in value *and* gradient at its singular points, by
the double-where trick of the JAX FAQ: make the input safe, compute, then select.

Vectors are held as `Vec3`, a 3-tuple of arrays of one shape (x, y, z), rather
than one array with a minor axis of 3: XLA on CPU vectorises elementwise work on
(H, W) arrays well and work on (H, W, 3) arrays poorly. This is the one internal
layout; the public `safe_normalize`, `reflect` and `safe_norm` take and return
`(..., 3)` arrays and are thin wrappers.
"""

from typing import TypeAlias

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

#: A 3-vector as three arrays (or scalars) of one shape.
Vec3: TypeAlias = tuple


def unstack(x) -> Vec3:
    """A `(..., 3)` array as a `Vec3`."""
    return x[..., 0], x[..., 1], x[..., 2]


def stack(v: Vec3):
    """A `Vec3` as one `(..., 3)` array."""
    return jnp.stack(jnp.broadcast_arrays(*v), -1)


def dot(a: Vec3, b: Vec3):
    """`<a, b>`."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def sub(a: Vec3, b: Vec3) -> Vec3:
    """`a - b`."""
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def scale(a: Vec3, k) -> Vec3:
    """`k a`."""
    return a[0] * k, a[1] * k, a[2] * k


def sqrt_of_square(sq):
    """`sqrt(sq)` for `sq >= 0`, with a zero gradient (not NaN) at `sq = 0`."""
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1)), 0)


def normalize(x: Vec3) -> tuple[Vec3, Array]:
    """`x / |x|`, and `0` (with a zero gradient) where `|x| = 0`; also returns `|x|^2`."""
    sq = dot(x, x)
    nonzero = sq > 0
    inv = jnp.reciprocal(jnp.sqrt(jnp.where(nonzero, sq, 1)))
    return tuple(jnp.where(nonzero, c * inv, 0) for c in x), sq


def reflect_vec(l: Vec3, n: Vec3, ndotl=None) -> Vec3:
    """GLSL `reflect(l, n) = l - 2 <n, l> n`; `ndotl` = `<n, l>` if already known."""
    k = 2 * (dot(n, l) if ndotl is None else ndotl)
    return tuple(lc - k * nc for lc, nc in zip(l, n))


def safe_div(a, b):
    """`a / b`, and `0` where `b = 0`, with finite gradients."""
    nonzero = b != 0
    return jnp.where(nonzero, a / jnp.where(nonzero, b, 1), 0)


def safe_pow(x: ArrayLike, s: ArrayLike) -> Array:
    """`x**s` for `x >= 0`, `s > 0`, with `pow(0, s) = 0`.

    Computed as `where(x > 0, exp(s log(where(x > 0, x, 1))), 0)`: the value and
    the derivative in `s` are finite for every `s > 0`, `x = 0` included. The
    derivative in `x` is `s x^(s-1)`, which for `s < 1` grows without bound as
    `x -> 0+`; at `x = 0` itself it is defined as 0 (the branch that is taken is
    the constant 0).
    """
    x = jnp.asarray(x)
    positive = x > 0
    return jnp.where(positive, jnp.exp(s * jnp.log(jnp.where(positive, x, 1))), 0)


# -- the public (..., 3) forms ----------------------------------------------------


def safe_norm(x: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch"]:
    """Euclidean norm over the last axis, with a zero gradient (not NaN) at zero."""
    v = unstack(jnp.asarray(x))
    return sqrt_of_square(dot(v, v))


def safe_normalize(x: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """`x / |x|` over the last axis, and `0` (with a zero gradient) where `|x| = 0`."""
    return stack(normalize(unstack(jnp.asarray(x)))[0])


def reflect(l: Float[ArrayLike, "*batch 3"], n: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """GLSL `reflect(l, n) = l - 2 <n, l> n` over the last axis."""
    return stack(reflect_vec(unstack(jnp.asarray(l)), unstack(jnp.asarray(n))))
