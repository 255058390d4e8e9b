r"""The Phong reflection model at shading points (reads line for line against
shaders/phong_model.glsl).

A shading point has a world position $p$ and a unit normal $n$ (any batch shape:
vertices, faces or pixels, see `_schemes`), and an eye direction $e$ from the
camera. `light_terms` computes the geometric factors of one light, which do not
depend on the material; `shade_points` combines them with the material. The
fitter uses the split to precompute everything that does not change in a fit.

The specular base $x = -r\cdot e$ is computed without cancellation near the
peak: for unit $r$ and $e$, $1 - x = |r + e|^2 / 2$, so that $\log x =
\operatorname{log1p}(-|r + e|^2/2)$ keeps float32 accurate to the lobe's peak up
to $s = 10^7$ (the direct $1 + r\cdot e$ loses every digit there). GLSL's `pow`
does not do this; at the shininess of the parity scenes the two agree.

Lights are shaded in groups of one type (`AbstractLight.group_key`): a group of
more than `UNROLL` lights runs as one loop, so compile time does not grow with
the number of lights.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._numerics import Vec3, dot, normalize, reflect_vec, sub, unstack
from ._scene import AbstractLight, Material
from ._texture import Texture
from ._typing import Leaf

#: Groups of more lights than this are shaded in a loop rather than unrolled.
UNROLL = 4


def specular_floor(dtype):
    """Below this, max(-r.e, 0) is taken as 0. It lies far under the rounding error
    of the dot product itself, and it keeps d/dx x^s = s x^(s-1) finite for s < 1."""
    return jnp.sqrt(jnp.finfo(dtype).tiny)


def light_terms(p: Vec3, n: Vec3, e: Vec3 | None, light, *, diffuse=True, specular=True, specular_gate=False):
    """The geometric factors of one light at shading points.

    **Returns:** `(cos_d, lobe, att)`: `max(-n.l, 0)`; the specular lobe as a pair
    `(log_x, visible)` with `log_x = log(-r.e)` where `visible` (0 elsewhere), so
    that the lobe is `where(visible, exp(s log_x), 0)` (`lobe_value`); and the
    inverse attenuation `1 / (k_c + k_l d + k_q d^2)` (None when the light has
    none). A factor not asked for is None.
    """
    l, att = light.incident(p)
    ndotl = dot(n, l)
    cos_d = jnp.maximum(-ndotl, 0) if diffuse else None
    lobe = None
    if specular:
        r = reflect_vec(l, n, ndotl)
        x = -dot(r, e)
        r_plus_e = tuple(rc + ec for rc, ec in zip(r, e))
        one_minus_x = 0.5 * dot(r_plus_e, r_plus_e)
        near_peak = x > 0.5  # r and e unit: 1 - x = |r + e|^2 / 2 exactly
        visible = x > specular_floor(jnp.result_type(x))
        if specular_gate:
            visible = visible & (ndotl < 0)
        log_x = jnp.where(
            near_peak,
            jnp.log1p(-jnp.where(near_peak, jnp.minimum(one_minus_x, 0.5), 0)),
            jnp.log(jnp.where(visible & ~near_peak, x, 1)),
        )
        lobe = (jnp.where(visible, log_x, 0), visible)
    return cos_d, lobe, att


def lobe_value(lobe, s):
    """`max(-r.e, 0)^s` from `light_terms`'s `(log_x, visible)`."""
    log_x, visible = lobe
    return jnp.where(visible, jnp.exp(s * log_x), 0)


def group_lights(lights, xp=jnp) -> tuple:
    """The lights as stacked groups of one `group_key`, in order of first appearance:
    each a light whose leaves have a leading axis (the group's count). `xp=numpy`
    stacks on the host, so that a program takes a few arrays whatever the count."""
    groups: dict = {}
    for light in lights:
        groups.setdefault(light.group_key, []).append(light)
    return tuple(jax.tree.map(lambda *xs: xp.stack([xp.asarray(x) for x in xs]), *g) for g in groups.values())


def group_order(lights) -> list:
    """The scene's light index of each light in `group_lights`' order."""
    groups: dict = {}
    for i, light in enumerate(lights):
        groups.setdefault(light.group_key, []).append(i)
    return [i for ids in groups.values() for i in ids]


def _one(group, i):
    return jax.tree.map(lambda x: x[i], group)


def fold_lights(groups, add, init):
    """`add(light, acc)` folded over every light of every group: unrolled for a
    group of at most `UNROLL` lights, a `fori_loop` beyond."""
    acc = init
    for group in groups:
        count = group.L_a.shape[0]
        if count <= UNROLL:
            for i in range(count):
                acc = add(_one(group, i), acc)
        else:
            acc = jax.lax.fori_loop(0, count, lambda i, a, group=group: add(_one(group, i), a), acc)
    return acc


def shade_points(
    p: Vec3, n: Vec3, e: Vec3 | None, groups, material, components, specular_gate=False, dtype=None, channels=3
):
    """L_f at shading points: an array of the points' shape plus a last axis of
    `channels` (RGB, then zeros: the renderer asks for 4 and puts the coverage in
    the fourth).

    `groups`: the lights as `group_lights` stacks them. Only the terms named in
    `components` are computed; `e` may be None when specular is not among them.

    Each light's factors (`cos_d`, the lobe, the attenuation) are arrays of the
    points' shape, combined with its colours by broadcasting them along the last
    axis: XLA on CPU then computes every factor once, where a stack of three
    channel expressions would have it redo the light's whole computation for
    each channel.
    """
    want_d = "diffuse" in components
    want_s = "specular" in components
    dtype = dtype or jnp.result_type(p[0])
    shape = tuple(jnp.broadcast_shapes(*(jnp.shape(c) for c in (*p, *n))))

    def colour(c):
        c = jnp.asarray(c, dtype)
        if c.ndim > 1:  # a map over the points (raster order), (..., 3)
            return jnp.concatenate([c, jnp.zeros(c.shape[:-1] + (channels - 3,), dtype)], -1) if channels > 3 else c
        c = jnp.broadcast_to(c, (3,))
        return jnp.concatenate([c, jnp.zeros(channels - 3, dtype)]) if channels > 3 else c

    out = jnp.zeros(shape + (channels,), dtype)
    if "ambient" in components:
        total = sum((jnp.sum(jnp.asarray(g.L_a, dtype), 0) for g in groups), jnp.zeros(3, dtype))
        out = out + colour(jnp.broadcast_to(material.rho_a, (3,)) * total)
    if not (want_d or want_s) or not groups:
        return out

    def add(light, acc):
        cos_d, lobe, att = light_terms(p, n, e, light, diffuse=want_d, specular=want_s, specular_gate=specular_gate)
        term = 0
        if want_d:
            rho_d = jnp.asarray(material.rho_d)
            rho_d = rho_d[..., None] if rho_d.ndim == 2 else rho_d  # an (H, W) map: grey
            term = term + colour(rho_d * light.L_d) * jnp.broadcast_to(cos_d, shape)[..., None]
        if want_s:
            spec = lobe_value(lobe, material.shininess)  # an (H, W) shininess map broadcasts with the points
            rho_s = jnp.asarray(material.rho_s)
            rho_s = rho_s[..., None] if rho_s.ndim == 2 else rho_s  # an (H, W) map: grey
            term = term + colour(rho_s * light.L_s) * jnp.broadcast_to(spec, shape)[..., None]
        if att is not None:
            term = term * jnp.broadcast_to(att, shape)[..., None]
        return acc + term

    return fold_lights(groups, add, out)


def raster_order_material(material):
    """The material with its maps (a `rho_d` or `rho_s` of ndim >= 2, a `shininess`
    of ndim 2, top row first, as the scene holds them) in the raster's row order
    (bottom row first), so that they broadcast against a normal map's shading
    points; a material without maps is returned as is."""
    names = [k for k in ("rho_d", "rho_s", "shininess")
             if not isinstance(getattr(material, k), Texture) and np.ndim(getattr(material, k)) >= 2]
    if not names:  # a UV texture is sampled, not flipped
        return material

    def flip(a):
        return a[::-1] if isinstance(a, np.ndarray) else jnp.flip(a, 0)

    return eqx.tree_at(lambda m: [getattr(m, k) for k in names], material, [flip(getattr(material, k)) for k in names])


def term_factors(p: Vec3, n: Vec3, e: Vec3 | None, groups, shininess, terms, specular_gate=False, dtype=None) -> dict:
    """The lighting factor of each term in `terms` at shading points, the material's
    reflectances left out: `{"ambient": sum L_a (3,), "diffuse": sum L_d max(-n.l, 0)
    att, "specular": sum L_s max(-r.e, 0)^s att}` (the last two of the points' shape
    plus (3,)), so that a term is `rho * factor` wherever rho is evaluated (a value,
    or a texture sampled at the fragments). `shininess` is a value or an array of the
    points' shape (a texture sampled at the points)."""
    dtype = dtype or jnp.result_type(p[0])
    shape = tuple(jnp.broadcast_shapes(*(jnp.shape(c) for c in (*p, *n))))
    out = {}
    if "ambient" in terms:
        out["ambient"] = sum((jnp.sum(jnp.asarray(g.L_a, dtype), 0) for g in groups), jnp.zeros(3, dtype))
    lit = [t for t in ("diffuse", "specular") if t in terms]
    if not lit:
        return out
    zero = {t: jnp.zeros(shape + (3,), dtype) for t in lit}
    if not groups:
        return {**out, **zero}

    def add(light, acc):
        cos_d, lobe, att = light_terms(
            p, n, e, light, diffuse="diffuse" in lit, specular="specular" in lit, specular_gate=specular_gate
        )
        w = None if att is None else jnp.broadcast_to(att, shape)[..., None]
        new = {}
        for t, x, colour in (("diffuse", cos_d, light.L_d), ("specular", lobe, light.L_s)):
            if t in lit:
                f = lobe_value(x, shininess) if t == "specular" else x
                term = jnp.asarray(colour, dtype) * jnp.broadcast_to(f, shape)[..., None]
                new[t] = acc[t] + (term if w is None else term * w)
        return new

    return {**out, **fold_lights(groups, add, zero)}


# -- the public (..., 3) forms --------------------------------------------------------


def _eye_dirs(p: Vec3, eye) -> Vec3:
    return normalize(sub(p, unstack(jnp.asarray(eye))))[0]


def light_factors(
    p: Float[Leaf, "*#batch 3"],
    n: Float[Leaf, "*#batch 3"],
    eye: Float[Leaf, "3"],
    light: AbstractLight,
    *,
    specular: bool = True,
    diffuse: bool = True,
    specular_gate: bool = False,
) -> tuple[Float[Array, "*#batch"] | None, Float[Array, "*#batch"] | None, Float[Array, "*#batch"] | None]:
    """Geometric factors of one light at points `p` (..., 3) with unit normals `n`,
    seen from `eye`.

    **Returns:** `(cos_d, x_s, att)`: `max(-n.l, 0)`, `max(-r.e, 0)` and the inverse
    attenuation `1 / (k_c + k_l d + k_q d^2)` (None when the light has none); a
    factor that is not asked for is None.
    """
    p3, n3 = unstack(jnp.asarray(p)), unstack(jnp.asarray(n))
    shape = jnp.broadcast_shapes(jnp.shape(p)[:-1], jnp.shape(n)[:-1])
    cos_d, lobe, att = light_terms(
        p3, n3, _eye_dirs(p3, eye), light, diffuse=diffuse, specular=specular, specular_gate=specular_gate
    )
    x_s = None if lobe is None else lobe_value(lobe, 1.0)
    return tuple(None if v is None else jnp.broadcast_to(v, shape) for v in (cos_d, x_s, att))


def shade(
    p: Float[Leaf, "*#batch 3"],
    n: Float[Leaf, "*#batch 3"],
    eye: Float[Leaf, "3"],
    lights: Sequence[AbstractLight],
    material: Material,
    components: Sequence[str] = ("ambient", "diffuse", "specular"),
    specular_gate: bool = False,
) -> Float[Array, "*#batch 3"]:
    """L_f at points `p` (..., 3) with unit normals `n`, seen from `eye`: (..., 3).

    Only the terms named in `components` are computed.
    """
    p3, n3 = unstack(jnp.asarray(p)), unstack(jnp.asarray(n))
    e = _eye_dirs(p3, eye) if "specular" in components else None
    return shade_points(p3, n3, e, group_lights(lights), material, tuple(components), specular_gate)


__all__ = ["raster_order_material", "term_factors", "fold_lights", "shade", "light_factors", "shade_points", "light_terms", "lobe_value", "group_lights", "group_order"]
