"""The fitted parameters as a pytree, and which of them are free (a mask of the same shape).

`Params` holds the material (each rho of the scene's shape, scalar or RGB, and the
shininess) and every light's colours. A `FreeSet` is the static description of
what is free: its `mask` is a `Params` of bools, so that `eqx.partition` /
`eqx.combine` split the free leaves from the fixed ones and
`jax.flatten_util.ravel_pytree` turns the free leaves into the solvers' vector.
The names (`rho_d`, `lights[0].L_d`) come from the tree paths, in one order
everywhere: the material's in the order rho_a, rho_d, rho_s, shininess, then the
lights'.
"""

import dataclasses
import functools
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Float

from .._errors import PhongfitError
from .._typing import Coefficient, Leaf

RHOS = ("rho_a", "rho_d", "rho_s")
COLOURS = ("L_a", "L_d", "L_s")
COMPONENT_OF = {"rho_a": "ambient", "rho_d": "diffuse", "rho_s": "specular", "L_a": "ambient", "L_d": "diffuse", "L_s": "specular"}
DEFAULT_FREE = ("rho_a", "rho_d", "rho_s", "shininess")
NAMES_HELP = "rho_a, rho_d, rho_s, shininess, L_a, L_d, L_s or lights[i].L_a, lights[i].L_d, lights[i].L_s"
_LIGHT_RE = re.compile(r"^lights\[(\d+)\]\.(L_a|L_d|L_s)$")
_FREE_NAME_RE = re.compile(r"^(rho_a|rho_d|rho_s|shininess|L_a|L_d|L_s|lights\[\d+\]\.L_[ads])$")


class FitError(PhongfitError, ValueError):
    """A fit cannot be set up (bad target, bad `free`, nothing to fit); one line."""


class LightColours(eqx.Module):
    # A light's colours; in a `FreeSet.mask` (and so in `Params`), a bool each.
    L_a: Float[Leaf, "3"] | bool
    L_d: Float[Leaf, "3"] | bool
    L_s: Float[Leaf, "3"] | bool


class Params(eqx.Module):
    """The parameters a fit can change (natural units: rho >= 0, s > 0)."""

    # Arrays (numpy on the host, JAX or traced in programs), or bools in a `FreeSet.mask`.
    rho_a: Coefficient | bool
    rho_d: Coefficient | bool
    rho_s: Coefficient | bool
    shininess: Float[Leaf, ""] | bool
    lights: tuple[LightColours, ...]

    @classmethod
    def of_scene(cls, scene, dtype=np.float64) -> "Params":
        m = scene.material
        as_ = lambda x: np.asarray(x, dtype)  # noqa: E731
        leaves = [as_(m.rho_a), as_(m.rho_d), as_(m.rho_s), as_(m.shininess)]
        leaves += [as_(getattr(l, k)) for l in scene.lights for k in ("L_a", "L_d", "L_s")]
        return jax.tree_util.tree_unflatten(_params_def(len(scene.lights)), leaves)


@functools.lru_cache(maxsize=64)
def _params_def(num_lights: int):
    """The tree structure of a `Params` of `num_lights` lights (`of_scene` builds one
    from its leaves, without equinox's checks: 30 us a module)."""
    z, z3 = np.zeros(()), np.zeros(3)
    return jax.tree_util.tree_structure(Params(z, z, z, z, tuple(LightColours(z3, z3, z3) for _ in range(num_lights))))


def names_of(tree) -> list[str]:
    """The dotted names of a `Params`-shaped tree's leaves, in flatten order."""
    out = []
    for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
        parts = []
        for key in path:
            if isinstance(key, jax.tree_util.GetAttrKey):
                parts.append(("." if parts else "") + key.name)
            elif isinstance(key, jax.tree_util.SequenceKey):
                parts.append(f"[{key.idx}]")
        out.append("".join(parts))
    return out


def parse_free_names(free) -> tuple:
    """`free` (names, or a comma-separated string) as a tuple of valid names, in the
    order given; refuses unknown, repeated or non-string names with one line."""
    if isinstance(free, str):
        free = [f.strip() for f in free.split(",") if f.strip()]
    if free is None or not isinstance(free, (list, tuple)):
        raise FitError(f"free: expected a list of parameter names ({NAMES_HELP}), got {type(free).__name__}")
    if not free:
        raise FitError("free: nothing to fit (name at least one of rho_a, rho_d, rho_s, shininess)")
    for name in free:
        if not isinstance(name, str) or not _FREE_NAME_RE.match(name):
            raise FitError(f"free: unknown parameter {name!r} (expected {NAMES_HELP})")
    if len(set(free)) != len(free):
        raise FitError(f"free: a name is repeated in {list(free)}")
    return tuple(free)


@dataclasses.dataclass(frozen=True)
class FreeSet:
    """Which parameters are free (static: it decides the compiled program)."""

    rho_size: tuple  # (m_a, m_d, m_s): 1 for a scalar rho, 3 for RGB
    rho_free: tuple  # three bools
    s_free: bool
    lights_free: tuple  # ((colour index, light index), ...)
    num_lights: int

    @property
    def mask(self) -> Params:
        """A `Params` of bools: True where the leaf is free."""
        return _mask(self)

    def names(self) -> list[str]:
        """The free parameters' names, in the solvers' order."""
        return list(_layout(self)[0])

    def sizes(self) -> list[int]:
        return list(_layout(self)[1])

    @property
    def size(self) -> int:
        return sum(self.sizes())

    @property
    def num_linear(self) -> int:
        """The linear unknowns (every free parameter but the shininess)."""
        return self.size - int(self.s_free)

    def product(self, x: int) -> tuple:
        """Per light: is coefficient row (x, l) a free product rho_x L_x[l]?"""
        return tuple(self.rho_free[x] and (x, l) in self.lights_free for l in range(self.num_lights))

    # -- the solvers' vector ---------------------------------------------------------

    def split(self, params: Params):
        """`(free, fixed)` halves of `params` (eqx.partition by the mask)."""
        return eqx.partition(params, self.mask, is_leaf=lambda x: x is None)

    def ravel(self, params: Params, xp=jnp):
        """The free leaves as one vector, and the function that puts a vector back.

        `xp=numpy` does it on the host (numpy leaves, numpy vectors: no JAX
        program runs); inside programs `jax.flatten_util.ravel_pytree` does it."""
        free, fixed = self.split(params)
        if xp is not np:
            vec, unravel = ravel_pytree(free)
            return vec, lambda v: eqx.combine(unravel(v), fixed)
        leaves, treedef = jax.tree_util.tree_flatten(free)
        shapes = [np.shape(x) for x in leaves]
        vec = self.vector(params)

        def unravel_np(v):
            out, off = [], 0
            for shape in shapes:
                n = int(np.prod(shape, dtype=np.int64))
                out.append(np.reshape(np.asarray(v[off : off + n]), shape))
                off += n
            return eqx.combine(jax.tree_util.tree_unflatten(treedef, out), fixed)

        return vec, unravel_np

    def vector(self, params: Params) -> np.ndarray:
        """`ravel(params, numpy)[0]`, the free leaves as one vector, without the
        function that puts it back (a job's start, in `fit`'s set-up)."""
        leaves = [np.ravel(x) for x, free in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(self.mask)) if free]
        return np.concatenate(leaves) if leaves else np.zeros(0)

    def values(self, v) -> dict:
        """A free vector as `{name: float or [r, g, b]}` (host side)."""
        out, off = {}, 0
        for name, m in zip(self.names(), self.sizes()):
            piece = np.asarray(v[off : off + m], np.float64)
            out[name] = float(piece[0]) if m == 1 else [float(t) for t in piece]
            off += m
        return out


def default_free(scenes) -> tuple:
    """The parameters of the components every scene has (what `fit` frees when not
    told): rho_a for ambient (when some light has an L_a, else the term is 0),
    rho_d for diffuse, rho_s and the shininess for specular (when there are lights)."""
    comps = set.intersection(*(set(sc.components) for sc in scenes))
    lit = all(sc.lights for sc in scenes)
    out = []
    if "ambient" in comps and any(np.any(np.asarray(l.L_a) > 0) for sc in scenes for l in sc.lights):
        out.append("rho_a")
    if lit and "diffuse" in comps:
        out.append("rho_d")
    if lit and "specular" in comps:
        out += ["rho_s", "shininess"]
    return tuple(out) or DEFAULT_FREE  # nothing enters: parse_free says why


@functools.lru_cache(maxsize=1024)
def _mask(fs: FreeSet) -> Params:
    """`fs.mask`, made once per free set (an immutable module: fits share it)."""
    lights = tuple(LightColours(*((x, l) in fs.lights_free for x in range(3))) for l in range(fs.num_lights))
    return Params(*fs.rho_free, fs.s_free, lights)


@functools.lru_cache(maxsize=1024)
def _layout(fs: FreeSet) -> tuple:
    """The free parameters' names and sizes (a FreeSet is immutable: computed once)."""
    mask = fs.mask
    leaves = jax.tree_util.tree_leaves(mask)
    sizes = list(fs.rho_size) + [1] + [3] * (3 * fs.num_lights)
    return (tuple(n for n, free in zip(names_of(mask), leaves) if free),
            tuple(m for m, free in zip(sizes, leaves) if free))


def parse_free(free, scenes) -> FreeSet:
    """Check `free` against the scenes; refuse what the image cannot determine."""
    free = parse_free_names(free)
    n_lights = len(scenes[0].lights)
    rho_free = [False, False, False]
    s_free = False
    lights = set()
    for name in free:
        if name in RHOS:
            rho_free[RHOS.index(name)] = True
        elif name == "shininess":
            s_free = True
        elif name in COLOURS:
            if n_lights == 0:
                raise FitError(f"free: {name}: the scene has no lights")
            lights |= {(COLOURS.index(name), l) for l in range(n_lights)}
        else:
            m = _LIGHT_RE.match(name)
            l = int(m.group(1))
            if l >= n_lights:
                raise FitError(f"free: {name}: the scene has {n_lights} light(s)")
            lights.add((COLOURS.index(m.group(2)), l))
    if lights and len(scenes) > 1:
        raise FitError("free: the lights' L_a, L_d, L_s can be fitted on one scene only, not jointly")
    for x, rho in enumerate(RHOS):
        uses = rho_free[x] or any(xx == x for xx, _ in lights)
        comp = COMPONENT_OF[rho]
        for sc in scenes:
            if uses and comp not in sc.components:
                raise FitError(
                    f"free: the scene's components leave out {comp}, so {rho} and {COLOURS[x]} do not enter the image"
                )
        if x > 0 and rho_free[x] and n_lights == 0:
            raise FitError(f"free: {rho}: the scene has no lights, so the {comp} term is 0")
    if s_free and any("specular" not in sc.components for sc in scenes):
        raise FitError("free: the scene's components leave out specular, so shininess does not enter the image")
    if s_free and n_lights == 0:
        raise FitError("free: shininess: the scene has no lights, so the specular term is 0")
    if rho_free[0] and all(not np.any(np.asarray(l.L_a) > 0) for sc in scenes for l in sc.lights):
        if not any(xx == 0 for xx, _ in lights):
            raise FitError("free: rho_a: no light has an L_a, so the ambient term is 0")
    n_amb = rho_free[0] + sum(1 for x, _ in lights if x == 0)
    if n_amb > 1:
        raise FitError(
            "free: the ambient term is rho_a * (L_a of all lights summed): free at most one "
            "of rho_a and a single light's L_a"
        )
    for x in (1, 2):
        mine = {l for xx, l in lights if xx == x}
        if rho_free[x] and n_lights and len(mine) == n_lights:
            raise FitError(
                f"free: {RHOS[x]} and {COLOURS[x]} enter only as a product: with "
                f"{COLOURS[x]} free for every light, {RHOS[x]} is not identifiable; fix "
                f"{RHOS[x]} or one light's {COLOURS[x]}"
            )
    m0 = scenes[0].material
    sizes = tuple(int(np.size(getattr(m0, r))) for r in RHOS)
    for sc in scenes[1:]:
        if tuple(int(np.size(getattr(sc.material, r))) for r in RHOS) != sizes:
            raise FitError("scenes: a joint fit needs the same material shapes (scalar or RGB) in every scene")
        if len(sc.lights) != n_lights and lights:
            raise FitError("scenes: a joint fit with free light colours needs the same lights")
    return FreeSet(sizes, tuple(rho_free), s_free, tuple(sorted(lights, key=lambda t: (t[1], t[0]))), n_lights)


def material_dict(params: Params) -> dict:
    """The material part of `params` in the scene file's form (each rho keeps its shape)."""
    out = {}
    for name in RHOS:
        r = np.asarray(getattr(params, name), np.float64)
        out[name] = float(r) if r.ndim == 0 else [float(t) for t in r]
    out["shininess"] = float(np.asarray(params.shininess))
    return out


def lights_list(params: Params) -> list:
    return [{k: [float(t) for t in np.asarray(getattr(l, k), np.float64)] for k in COLOURS} for l in params.lights]


def as_dtype(params: Params, dtype) -> Params:
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), params)
