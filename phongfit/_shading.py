"""The Phong reflection model at surface points (any batch shape).

`light_factors` computes the geometric factors of one light (they do not depend on
the material); `shade` combines them with the material. The fitter uses the split
to precompute everything that does not change during a fit.
"""

import jax.numpy as jnp

from ._material import DirectionalLight, PointLight
from ._misc import dot, reflect, safe_norm, safe_normalize, safe_pow


def specular_floor(dtype):
    """Below this, max(-r.e, 0) is taken as 0. It lies far under the rounding error
    of the dot product itself, and it keeps d/dx x^s = s x^(s-1) finite for s < 1."""
    return jnp.sqrt(jnp.finfo(dtype).tiny)


def light_factors(p, n, eye, light, *, specular=True, diffuse=True, specular_gate=False):
    """Geometric factors of one light at points `p` with unit normals `n`.

    **Returns:** `(cos_d, x_s, att)`: `max(-n.l, 0)`, `max(-r.e, 0)` and the inverse
    attenuation `1 / (k_c + k_l d + k_q d^2)` (None when the light has none); a
    factor that is not asked for is None.
    """
    if isinstance(light, PointLight):
        d = p - light.position
        l = safe_normalize(d)
        if light.attenuated:
            dist = safe_norm(d)
            k_c, k_l, k_q = light.attenuation[0], light.attenuation[1], light.attenuation[2]
            denom = k_c + k_l * dist + k_q * dist * dist
            # A light exactly on the surface with k_c = 0: no direction, and
            # neither term; 0 rather than 0 * inf.
            ok = denom > 0
            att = jnp.where(ok, 1 / jnp.where(ok, denom, 1), 0)
        else:
            att = None
    elif isinstance(light, DirectionalLight):
        l = jnp.broadcast_to(safe_normalize(light.direction), p.shape)
        att = None
    else:
        raise TypeError(f"unknown light type {type(light).__name__}")
    ndotl = dot(n, l)
    cos_d = jnp.maximum(-ndotl, 0) if diffuse else None
    x_s = None
    if specular:
        r = reflect(l, n)
        e = safe_normalize(p - eye)
        x_s = jnp.maximum(-dot(r, e), 0)
        x_s = jnp.where(x_s > specular_floor(x_s.dtype), x_s, 0)
        if specular_gate:
            x_s = jnp.where(ndotl < 0, x_s, 0)
    return cos_d, x_s, att


def ambient_colour(lights, material):
    """rho_a * sum of L_a (the same at every covered point)."""
    total = sum((light.L_a for light in lights), jnp.zeros(3, material.rho_a.dtype))
    return material.rho_a * total


def shade(p, n, eye, lights, material, components=("ambient", "diffuse", "specular"), specular_gate=False):
    """L_f at points `p` (..., 3) with unit normals `n`, seen from `eye`.

    Only the terms named in `components` are computed.
    """
    want_d = "diffuse" in components
    want_s = "specular" in components
    out = jnp.zeros(p.shape[:-1] + (3,), p.dtype)
    if "ambient" in components:
        out = out + ambient_colour(lights, material)
    if not (want_d or want_s):
        return out
    for light in lights:
        cos_d, x_s, att = light_factors(
            p, n, eye, light, specular=want_s, diffuse=want_d, specular_gate=specular_gate
        )
        term = 0
        if want_d:
            term = term + material.rho_d * light.L_d * cos_d[..., None]
        if want_s:
            term = term + material.rho_s * light.L_s * safe_pow(x_s, material.shininess)[..., None]
        if att is not None:
            term = term * att[..., None]
        out = out + term
    return out
