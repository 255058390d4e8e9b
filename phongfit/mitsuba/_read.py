"""Reading a Mitsuba scene's bitmap textures back into phongfit `Texture`s.

`texture_from_mitsuba(obj, key=None)` finds a `bitmap` texture among the
parameters `mi.traverse` lists (by default the one diffuse reflectance:
`reflectance` of `diffuse`, `diffuse_reflectance` of the plastics, `base_color`
of `principled`, `rho_d` of `gl_phong`), takes its texels as Mitsuba holds them
(row 0 = the top row, Mitsuba's v = 0, which is phongfit's image order) and
finds how they are to be read by sampling the texture: it is evaluated at probe
points inside and outside [0, 1]^2 and compared with phongfit's own bilinear
sampler under each wrap, and for 8-bit data (Mitsuba keeps an 8-bit file's
codes and decodes sRGB at each lookup unless `raw`) under each decoding, the
exact sRGB curve (colour-science) or code / 255. Float data (a float file, or a
16-bit PNG that Mitsuba decodes to linear half floats on loading) is taken as it
is. A texture that neither reproduces (a `nearest` filter, `mirror` wrap, a
`to_uv` transform) is refused in one line rather than read as something else.
"""

import os

import numpy as np

from .._errors import SceneError
from .._texture import WRAPS, Texture, bilinear
from ._env import require_mitsuba

#: Parameter names read as a diffuse reflectance, in this order of preference.
DIFFUSE_KEYS = ("reflectance", "diffuse_reflectance", "base_color", "rho_d")


def _load(mi, obj):
    if isinstance(obj, (str, os.PathLike)):
        path = os.fspath(obj)
        if not os.path.isfile(path):
            raise SceneError(f"{path}: no such Mitsuba scene file")
        try:
            return mi.load_file(path)
        except Exception as err:  # noqa: BLE001 -- Mitsuba raises RuntimeError with many lines
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise SceneError(f"{path}: Mitsuba cannot load it ({first})") from None
    return obj


def _bitmap_keys(params) -> list[str]:
    """The traverse prefixes of every bitmap texture: those with a `data` tensor
    and a `to_uv` transform."""
    keys = set(params.keys())
    out = []
    for k in sorted(keys):
        if k == "data" or k.endswith(".data"):
            prefix = k[: -len("data")].rstrip(".")
            if (f"{prefix}.to_uv" if prefix else "to_uv") in keys:
                out.append(prefix)
    return out


def _probe_uv(h: int, w: int) -> np.ndarray:
    """Texture coordinates (Mitsuba's: v = 0 at the top) at texel centres, between
    them and outside [0, 1], where bilinear repeat and clamp differ."""
    us = np.concatenate([(np.arange(w) + 0.5) / w, np.arange(w + 1) / w, [-1.0 / w, -0.3, 1.3, 1 + 1.0 / w]])
    vs = np.concatenate([(np.arange(h) + 0.5) / h, np.arange(h + 1) / h, [-1.0 / h, -0.3, 1.3, 1 + 1.0 / h]])
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def _evaluate(mi, texture, uv_mitsuba: np.ndarray) -> np.ndarray:
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, len(uv_mitsuba))
    si.uv = mi.Point2f(mi.Float(uv_mitsuba[:, 0].astype(np.float32)), mi.Float(uv_mitsuba[:, 1].astype(np.float32)))
    value = texture.eval(si)
    return np.stack([np.asarray(value[i], np.float64) for i in range(3)], axis=1)


def texture_from_mitsuba(obj, key: str | None = None) -> Texture:
    """A Mitsuba `bitmap` texture as a `phongfit.Texture`.

    **Arguments:**

    - `obj`: a Mitsuba object (`mi.Scene`, a shape, a BSDF, a texture) or the path
      of a Mitsuba scene file (`mi.load_file`).
    - `key`: the texture's `mi.traverse` prefix (e.g. `"mesh.bsdf.reflectance"`,
      without `.data`); default: the one bitmap whose parameter name is a diffuse
      reflectance (`DIFFUSE_KEYS`), refused when there are none or several.

    **Returns:** a `Texture`: `(H, W, C)` linear texels in image order (row 0 =
    the top row, as Mitsuba stores it), and `wrap` `"repeat"` or `"clamp"` as
    the texture samples.

    Raises `SceneError` (one line): no such bitmap, several candidates, or a
    texture that phongfit's bilinear repeat/clamp lookup does not reproduce
    (nearest filtering, mirror wrap, a `to_uv` transform).
    """
    mi = require_mitsuba()
    obj = _load(mi, obj)
    try:
        params = mi.traverse(obj)
    except Exception as err:  # noqa: BLE001
        raise SceneError(f"texture_from_mitsuba: cannot traverse a {type(obj).__name__} ({err})") from None
    found = _bitmap_keys(params)
    if key is None:
        named = [k for name in DIFFUSE_KEYS for k in found if k == name or k.endswith("." + name)]
        if len(named) != 1:
            what = "no bitmap-textured diffuse reflectance" if not named else f"several: {', '.join(named)}"
            raise SceneError(
                f"texture_from_mitsuba: {what} (bitmap textures here: {', '.join(found) or 'none'}); pass key="
            )
        key = named[0]
    elif key not in found:
        raise SceneError(f"texture_from_mitsuba: no bitmap texture {key!r} (bitmap textures here: {', '.join(found) or 'none'})")
    data_key = f"{key}.data" if key else "data"
    data = np.asarray(params[data_key])
    if data.ndim == 2:
        data = data[:, :, None]
    if np.issubdtype(data.dtype, np.integer):
        from ..io._image import _srgb_decode

        codes = data.astype(np.float64) / float(np.iinfo(data.dtype).max)
        candidates = [_srgb_decode(codes), codes]
        rtol, atol = 2e-3, 2e-4  # Mitsuba's float32 sRGB curve against the exact one
    else:
        candidates = [data.astype(np.float64)]
        rtol, atol = 1e-4, 1e-5
    texture_obj = params.properties[data_key][2]
    h, w, c = data.shape
    uv_m = _probe_uv(h, w)
    seen = _evaluate(mi, texture_obj, uv_m)[:, : 3 if c == 3 else 1]
    uv = np.stack([uv_m[:, 0], 1.0 - uv_m[:, 1]], axis=1)  # back to phongfit's v = 0 at the bottom
    for texels in candidates:
        scale = max(float(np.max(np.abs(texels))), 1e-30)
        for wrap in WRAPS:
            want = np.asarray(bilinear(texels, uv, wrap))[:, : seen.shape[1]]
            if np.allclose(seen, want, rtol=rtol, atol=atol * scale):
                return Texture(texels, wrap, field=key or "texture")
    raise SceneError(
        f"texture_from_mitsuba: {key or 'the texture'} does not sample as phongfit's bilinear repeat or clamp lookup "
        "(nearest filter, mirror wrap or a to_uv transform have no phongfit counterpart)"
    )


__all__ = ["DIFFUSE_KEYS", "texture_from_mitsuba"]
