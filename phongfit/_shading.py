"""The Phong reflection model at surface points (any batch shape).

`light_factors` computes the geometric factors of one light (they do not depend on
the material); `shade` combines them with the material. The fitter uses the split
to precompute everything that does not change during a fit.

Internally the vectors are held as three separate arrays (x, y, z) of the batch
shape (`_light_factors3`, `_shade_channels`): XLA on CPU compiles elementwise
work on those far better than on arrays with a minor axis of 3. The renderer
calls the channel-separate functions directly.
"""

import jax.numpy as jnp

from ._material import DirectionalLight, PointLight
from ._misc import dot3, reflect3, safe_norm_sq, safe_normalize, safe_normalize3, safe_pow, unstack3


def specular_floor(dtype):
    """Below this, max(-r.e, 0) is taken as 0. It lies far under the rounding error
    of the dot product itself, and it keeps d/dx x^s = s x^(s-1) finite for s < 1."""
    return jnp.sqrt(jnp.finfo(dtype).tiny)


def _eye_dir3(p, eye):
    """e = normalize(p - eye), as a 3-tuple."""
    e, _ = safe_normalize3(tuple(p[c] - eye[c] for c in range(3)))
    return e


def _light_factors3(p, n, eye, light, *, specular=True, diffuse=True, specular_gate=False, e=None):
    """`light_factors` on 3-tuples of arrays `p`, `n`; `e` = `_eye_dir3(p, eye)` if known."""
    if isinstance(light, PointLight):
        l, sq = safe_normalize3(tuple(p[c] - light.position[c] for c in range(3)))
        if light.attenuated:
            dist = safe_norm_sq(sq)
            k_c, k_l, k_q = light.attenuation[0], light.attenuation[1], light.attenuation[2]
            denom = k_c + k_l * dist + k_q * dist * dist
            # A light exactly on the surface with k_c = 0: no direction, and
            # neither term; 0 rather than 0 * inf.
            ok = denom > 0
            att = jnp.where(ok, 1 / jnp.where(ok, denom, 1), 0)
        else:
            att = None
    elif isinstance(light, DirectionalLight):
        # The same direction at every point: three scalars, no per-point vector.
        l = unstack3(safe_normalize(light.direction))
        att = None
    else:
        raise TypeError(f"unknown light type {type(light).__name__}")
    ndotl = dot3(n, l)
    cos_d = jnp.maximum(-ndotl, 0) if diffuse else None
    x_s = None
    if specular:
        r = reflect3(l, n, ndotl)
        if e is None:
            e = _eye_dir3(p, eye)
        x_s = jnp.maximum(-dot3(r, e), 0)
        x_s = jnp.where(x_s > specular_floor(x_s.dtype), x_s, 0)
        if specular_gate:
            x_s = jnp.where(ndotl < 0, x_s, 0)
    return cos_d, x_s, att


def _batch_shape(p, n):
    return jnp.broadcast_shapes(p.shape[:-1], n.shape[:-1])


def light_factors(p, n, eye, light, *, specular=True, diffuse=True, specular_gate=False):
    """Geometric factors of one light at points `p` with unit normals `n`.

    **Returns:** `(cos_d, x_s, att)`: `max(-n.l, 0)`, `max(-r.e, 0)` and the inverse
    attenuation `1 / (k_c + k_l d + k_q d^2)` (None when the light has none); a
    factor that is not asked for is None.
    """
    shape = _batch_shape(p, n)
    out = _light_factors3(
        unstack3(p), unstack3(n), eye, light, specular=specular, diffuse=diffuse, specular_gate=specular_gate
    )
    return tuple(None if x is None else jnp.broadcast_to(x, shape) for x in out)


def ambient_colour(lights, material):
    """rho_a * sum of L_a (the same at every covered point)."""
    total = sum((light.L_a for light in lights), jnp.zeros(3, material.rho_a.dtype))
    return material.rho_a * total


def _shade_channels(p, n, eye, lights, material, components, specular_gate, shape, pad=0):
    """L_f at 3-tuples of arrays `p`, `n` (of shape `shape`), as one `shape + (3 + pad,)`
    array: the per-point factors of every light are computed channel by channel
    (no minor axis of 3), then combined with the (3,) colours by broadcasting;
    the `pad` extra channels are 0."""
    want_d = "diffuse" in components
    want_s = "specular" in components
    dtype = p[0].dtype

    def colour(c):
        return jnp.concatenate([jnp.broadcast_to(c, (3,)), jnp.zeros(pad, c.dtype)]) if pad else c

    out = jnp.zeros(tuple(shape) + (3 + pad,), dtype)
    if "ambient" in components:
        out = out + colour(ambient_colour(lights, material))
    if not (want_d or want_s):
        return out
    e = _eye_dir3(p, eye) if want_s else None
    for light in lights:
        cos_d, x_s, att = _light_factors3(
            p, n, eye, light, specular=want_s, diffuse=want_d, specular_gate=specular_gate, e=e
        )
        term = 0
        if want_d:
            term = term + colour(material.rho_d * light.L_d) * cos_d[..., None]
        if want_s:
            term = term + colour(material.rho_s * light.L_s) * safe_pow(x_s, material.shininess)[..., None]
        if att is not None:
            term = term * att[..., None]
        out = out + term
    return out


def shade(p, n, eye, lights, material, components=("ambient", "diffuse", "specular"), specular_gate=False):
    """L_f at points `p` (..., 3) with unit normals `n`, seen from `eye`.

    Only the terms named in `components` are computed.
    """
    return _shade_channels(
        unstack3(p), unstack3(n), eye, lights, material, components, specular_gate, _batch_shape(p, n)
    )
