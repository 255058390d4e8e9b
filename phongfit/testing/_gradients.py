"""`check_gradients`: JAX's derivatives against central finite differences,
argument leaf by argument leaf, entry by entry."""

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: Defaults by the least precise floating dtype of f's output: the relative
#: step of the finite differences, and the tolerances.
DEFAULTS = {
    np.dtype(np.float64): {"eps": 1e-6, "rtol": 1e-5, "atol": 1e-8},
    np.dtype(np.float32): {"eps": 1e-3, "rtol": 1e-2, "atol": 1e-3},
    np.dtype(np.float16): {"eps": 3e-2, "rtol": 1e-1, "atol": 1e-1},
    np.dtype(jnp.bfloat16): {"eps": 3e-2, "rtol": 1e-1, "atol": 1e-1},
}

_MAX_LINES = 12  # failures listed in the message


def _is_float(x) -> bool:
    if isinstance(x, float):
        return True
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jnp.floating)


def _index(idx: tuple) -> str:
    return "[" + ", ".join(str(int(i)) for i in idx) + "]" if idx else ""


class _Output:
    """f's output flattened to one float64 vector, and back to names."""

    def __init__(self, y):
        paths_leaves, _ = jax.tree_util.tree_flatten_with_path(y)
        if not paths_leaves:
            raise TypeError("check_gradients: f returned no arrays")
        self.parts = []  # (name, shape, offset)
        dtypes, offset = [], 0
        single = len(paths_leaves) == 1 and not paths_leaves[0][0]
        for path, leaf in paths_leaves:
            if not _is_float(leaf):
                raise TypeError(
                    f"check_gradients: f's output{jax.tree_util.keystr(path)} is not a floating array "
                    f"(dtype {getattr(leaf, 'dtype', type(leaf).__name__)})"
                )
            shape = np.shape(leaf)
            self.parts.append(("output" if single else "output" + jax.tree_util.keystr(path), shape, offset))
            offset += int(np.prod(shape, dtype=int))
            dtypes.append(np.dtype(jnp.result_type(leaf)))
        self.size = offset
        self.dtype = max(dtypes, key=lambda d: float(jnp.finfo(d).eps))  # the least precise

    @staticmethod
    def flat(y) -> jax.Array:
        return jnp.concatenate([jnp.ravel(jnp.asarray(leaf, jnp.float64)) for leaf in jax.tree_util.tree_leaves(y)])

    def name(self, k: int) -> str:
        for name, shape, offset in reversed(self.parts):
            if k >= offset:
                return name + _index(np.unravel_index(k - offset, shape)) if shape else name
        raise IndexError(k)


def check_gradients(
    f: Callable[..., Any],
    *args: Any,
    order: int = 1,
    modes: Sequence[str] = ("fwd", "rev"),
    rtol: float | None = None,
    atol: float | None = None,
    eps: float | None = None,
    max_entries: int = 16,
    seed: int = 0,
) -> None:
    r"""Check JAX's derivatives of `f` against central finite differences in
    float64, one argument leaf at a time.

    For every floating leaf $x$ of `args` (integer and boolean leaves are
    constants) and every direction $v$ — the unit vector of each entry of the
    leaf, or, for a leaf with more than `max_entries` entries, `max_entries`
    random unit directions — the finite difference is

    $$D_v = \frac{f(x + h v) - f(x - h v)}{2 h},$$

    with every other leaf fixed, and the step $h = \text{eps}\cdot\max(1, |x_j|)$
    along entry $j$ ($\text{eps}\cdot\max(1, \|x\|_\infty)$ along a random
    direction). Forward mode (`"fwd"`) compares the
    `jax.linearize` JVP along $v$ with $D_v$, output entry by output entry;
    reverse mode (`"rev"`) compares $\langle \bar x, v\rangle$, where
    $\bar x$ is the VJP of a random cotangent $u$ (1 for a scalar $f$), with
    $\langle u, D_v\rangle$. A value passes when $|\text{AD} - \text{FD}| \le
    \text{atol} + \text{rtol}\,|\text{FD}|$ (NaN and inf never pass).

    Floating leaves are cast to float64, under `jax.enable_x64(True)` when x64
    is off, so the check runs in float64 whatever the caller's setting; a
    function that computes in float32 inside returns float32, and gets float32
    tolerances. `order=2` checks, in the same way, the derivatives of the JVP
    of `f` along a random tangent (`"fwd"`) and of its VJP of a random
    cotangent (`"rev"`); and so on for higher orders.

    Unlike `jax.test_util.check_grads`, which checks random directions through
    all arguments at once, a failure here names the leaf and the entry.

    **Arguments:**

    - `f`: a function of `*args` returning a floating array, a scalar, or a
      pytree of them. It is called many times (twice per direction), outside
      `jit`; for the JVP and the VJP every floating leaf is traced at once
      (`f` is traced twice), the finite differences call it on concrete values.
    - `*args`: pytrees of arrays (equinox Modules such as a `Scene` or a
      `Material` included).
    - `order`: the highest order of derivatives to check.
    - `modes`: `"fwd"`, `"rev"` or both.
    - `rtol`, `atol`: tolerances; by default by the least precise floating
      dtype of `f`'s output: float64 `1e-5`, `1e-8`; float32 `1e-2`, `1e-3`.
    - `eps`: the relative finite-difference step; by default float64 `1e-6`,
      float32 `1e-3`.
    - `max_entries`: leaves with more entries are checked along this many
      random unit directions instead of entry by entry (each direction costs
      two evaluations of `f`).
    - `seed`: seeds the random directions and cotangents.

    **Returns:** nothing.

    **Raises:** `AssertionError` listing every disagreement: the mode, the leaf
    (e.g. `args[0].material.rho_d[1]`), the output entry where it is worst,
    the AD value and the finite-difference value.
    """
    if isinstance(order, bool) or not isinstance(order, int) or order < 1:
        raise ValueError(f"check_gradients: order must be an integer >= 1, got {order!r}")
    modes = (modes,) if isinstance(modes, str) else tuple(modes)
    if not modes or any(m not in ("fwd", "rev") for m in modes):
        raise ValueError(f"check_gradients: modes must be a non-empty subset of ('fwd', 'rev'), got {modes!r}")
    if max_entries < 1:
        raise ValueError(f"check_gradients: max_entries must be >= 1, got {max_entries!r}")
    with jax.enable_x64(True):
        args = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64) if _is_float(x) else x, args)
        failures = []
        rtol, atol, eps, dtype = _check(f, args, order, modes, rtol, atol, eps, max_entries, np.random.default_rng(seed), "f", failures)
    if failures:
        more = f"\n  ... and {len(failures) - _MAX_LINES} more" if len(failures) > _MAX_LINES else ""
        raise AssertionError(
            f"check_gradients: {len(failures)} derivative(s) of f disagree with central finite differences "
            f"({dtype.name} output; eps {eps:g}, rtol {rtol:g}, atol {atol:g}):\n  "
            + "\n  ".join(failures[:_MAX_LINES])
            + more
        )


def _directions(x, max_entries, rng):
    """(label, direction, step) for each direction checked in leaf x."""
    shape, n = x.shape, x.size
    scale = max(1.0, float(jnp.max(jnp.abs(x)))) if n else 1.0
    if n <= max_entries:
        for j in range(n):
            idx = np.unravel_index(j, shape) if shape else ()
            v = np.zeros(n)
            v[j] = 1.0
            yield _index(idx), v.reshape(shape), max(1.0, abs(float(x.reshape(-1)[j])))
    else:
        for j in range(max_entries):
            v = rng.standard_normal(n)
            yield f" along random direction {j + 1} of {max_entries}", (v / np.linalg.norm(v)).reshape(shape), scale


def _check(f, args, order, modes, rtol, atol, eps, max_entries, rng, what, failures):
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(args)
    leaves = [leaf for _, leaf in paths_leaves]
    floats = [k for k, leaf in enumerate(leaves) if _is_float(leaf)]
    if not floats:
        raise ValueError("check_gradients: the arguments have no floating leaves: nothing to check")

    def at(fl, base=leaves):
        """args with the floating leaves replaced by fl."""
        new = list(base)
        for k, leaf in zip(floats, fl):
            new[k] = leaf
        return jax.tree_util.tree_unflatten(treedef, new)

    y = f(*args)
    out = _Output(y)
    d = DEFAULTS.get(out.dtype, DEFAULTS[np.dtype(np.float32)])
    rtol = d["rtol"] if rtol is None else rtol
    atol = d["atol"] if atol is None else atol
    eps = d["eps"] if eps is None else eps
    of = "" if what == "f" else f" of {what}"
    u = np.ones(1) if out.size == 1 else rng.standard_normal(out.size)

    def g(*fl):
        return _Output.flat(f(*at(fl)))

    primals = [leaves[k] for k in floats]
    if "fwd" in modes:
        _, jvp = jax.linearize(g, *primals)
    if "rev" in modes:
        _, vjp = jax.vjp(g, *primals)
        xbars = [np.asarray(c, np.float64) for c in vjp(jnp.asarray(u))]
    zeros = [jnp.zeros_like(p) for p in primals]

    for i, k in enumerate(floats):
        name = "args" + jax.tree_util.keystr(paths_leaves[k][0])
        x = leaves[k]

        def along(vj, i=i):
            return [vj if j == i else z for j, z in enumerate(zeros)]

        def plus(dx, i=i):
            return [p + dx if j == i else p for j, p in enumerate(primals)]

        for label, v, scale in _directions(x, max_entries, rng):
            h = eps * scale
            vj = jnp.asarray(v, jnp.float64)
            fd = (np.asarray(g(*plus(h * vj)), np.float64) - np.asarray(g(*plus(-h * vj)), np.float64)) / (2 * h)
            if "fwd" in modes:
                ad = np.asarray(jvp(*along(vj)), np.float64)
                excess = np.abs(ad - fd) - (atol + rtol * np.abs(fd))
                bad = ~(excess <= 0)  # NaN is bad
                if bad.any():
                    o = int(np.argmax(np.where(np.isnan(excess), np.inf, excess)))
                    where = "" if out.size == 1 else f" {out.name(o)}:"
                    count = "" if out.size == 1 else f"; {int(bad.sum())} of {out.size} output entries differ"
                    failures.append(
                        f"fwd (jvp){of} at {name}{label}:{where} AD {ad[o]:.9g}, FD {fd[o]:.9g} "
                        f"(|AD - FD| {abs(ad[o] - fd[o]):.3g} > {atol + rtol * abs(fd[o]):.3g}{count})"
                    )
            if "rev" in modes:
                ad = float(np.sum(xbars[i] * v))
                fdu = float(np.dot(u, fd))
                tol = atol + rtol * abs(fdu)
                if not abs(ad - fdu) <= tol:
                    dy = "" if out.size == 1 else " <u, d output> for a random cotangent u:"
                    failures.append(
                        f"rev (vjp){of} at {name}{label}:{dy} AD {ad:.9g}, FD {fdu:.9g} "
                        f"(|AD - FD| {abs(ad - fdu):.3g} > {tol:.3g})"
                    )

    if order > 1:
        # The derivative along a fixed random tangent (cotangent) is a function of
        # the same arguments: check it the same way, one order lower.
        if "fwd" in modes:
            tangents = [jnp.asarray(rng.standard_normal(np.shape(leaves[k]))) for k in floats]

            def f_jvp(*a):
                base = jax.tree_util.tree_leaves(a)
                return jax.jvp(lambda *fl: f(*at(fl, base)), [base[k] for k in floats], tangents)[1]

            _check(f_jvp, args, order - 1, ("fwd",), rtol, atol, eps, max_entries, rng,
                   f"the JVP of {what} along a random tangent", failures)
        if "rev" in modes:
            cot = jax.tree_util.tree_map(lambda t: jnp.asarray(rng.standard_normal(np.shape(t)), jnp.result_type(t)), y)

            def f_vjp(*a):
                base = jax.tree_util.tree_leaves(a)
                return list(jax.vjp(lambda *fl: f(*at(fl, base)), *[base[k] for k in floats])[1](cot))

            _check(f_vjp, args, order - 1, ("rev",), rtol, atol, eps, max_entries, rng,
                   f"the VJP of {what} of a random cotangent", failures)
    return rtol, atol, eps, out.dtype
