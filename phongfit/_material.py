r"""Materials and lights of the Phong reflection model.

For one light, at a surface point $p$ with unit normal $n$, seen from the eye $c$:

$$l = \frac{p - p_\text{light}}{|p - p_\text{light}|}\ \text{(point)},\quad
  l = \frac{d}{|d|}\ \text{(directional)},\quad r = l - 2\langle n, l\rangle n,\quad
  e = \frac{p - c}{|p - c|}$$

$$L_f = \rho_a L_a + \frac{\rho_d L_d \max(-n\cdot l, 0)
       + \rho_s L_s \max(-r\cdot e, 0)^{s}}{k_c + k_l d + k_q d^2}$$

$l$ points from the light to $p$, $e$ from the eye to $p$ (the seed's minus signs
only hold that way, see docs/conventions.md). Several lights add up.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class Material(eqx.Module):
    """Phong material. Each `rho` is a scalar or an RGB triple (shape `()` or `(3,)`)."""

    rho_a: Float[Array, "*c"]
    rho_d: Float[Array, "*c"]
    rho_s: Float[Array, "*c"]
    shininess: Float[Array, ""]


class AbstractLight(eqx.Module):
    """A light with ambient, diffuse and specular RGB colours."""

    L_a: eqx.AbstractVar[Float[Array, "3"]]
    L_d: eqx.AbstractVar[Float[Array, "3"]]
    L_s: eqx.AbstractVar[Float[Array, "3"]]


class PointLight(AbstractLight):
    """A point light at `position`; `attenuation = (k_c, k_l, k_q)` divides the
    diffuse and specular terms by `k_c + k_l d + k_q d^2`. `attenuated` is static:
    when False the division is not computed at all (the default (1, 0, 0))."""

    position: Float[Array, "3"]
    L_a: Float[Array, "3"]
    L_d: Float[Array, "3"]
    L_s: Float[Array, "3"]
    attenuation: Float[Array, "3"]
    attenuated: bool = eqx.field(static=True, default=True)


class DirectionalLight(AbstractLight):
    """A light at infinity; `direction` is the way the light travels."""

    direction: Float[Array, "3"]
    L_a: Float[Array, "3"]
    L_d: Float[Array, "3"]
    L_s: Float[Array, "3"]


def as_rgb(x):
    """Broadcast a scalar-or-RGB coefficient to shape (3,)."""
    return jnp.broadcast_to(x, (3,))
