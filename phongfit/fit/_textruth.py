"""`truth=` for textured fits: the fitted textures and values against a known
material (docs/textures.md, "Fitting textures"), after the fit.

`check(truth, scenes, free)` reads the truth before the fit (one line for what is
wrong); `apply(result, truth)` adds to the result:

- `param_error`: the largest relative error over the free parameters, as an
  untextured fit reports it, a texture's over its *determined* texels and
  channels ($|x - t| / |t|$, $|t| = 0$ counted as 1); for the normal map, the
  length of the difference of the unit normals (the chord: the angle's size, in
  radians, to second order);
- `truth`: the true values of the free values, and for each texture its shape;
- `textures[name]["truth_max_rel"]`, `["truth_rel_rms"]`: per texture, the largest
  and the RMS relative error over its determined texels (the RMS: $\\|x - t\\| /
  \\|t\\|$ over them).

The history's entries carry no `param_error` (a textured fit's history holds no
material per iteration).
"""

import dataclasses

import numpy as np

from .._texture import Texture
from ._params import FitError

NAMES = ("rho_a", "rho_d", "rho_s", "shininess")


def check(truth, scenes, free):
    """The truth as `{name: array}` for the names in `free` it gives (textures as (H, W,
    C)), or None; `free`: the names that may be free ("normal_map" among them when
    the map is fitted)."""
    if truth is None:
        return None
    from .._scene_io import Scene

    if isinstance(truth, Scene):
        mat = {k: getattr(truth.material, k) for k in NAMES}
        if truth.mesh is not None and getattr(truth.mesh, "normal_map", None) is not None:
            mat["normal_map"] = truth.mesh.normal_map
    elif isinstance(truth, dict):
        mat = dict(truth)
    else:
        raise FitError(f"truth: expected a material dict or a Scene, got {type(truth).__name__}")
    unknown = set(mat) - set(NAMES) - {"normal_map"}
    if unknown:
        raise FitError(f"truth: unknown key {sorted(unknown)[0]!r} (expected {', '.join(NAMES)}, normal_map)")
    start = scenes[0].material
    out = {}
    for name in free:
        if name not in mat:
            continue  # (compared: the free parameters with a true value)
        if name == "normal_map" and getattr(scenes[0].mesh, "normal_map", None) is None:
            raise FitError("truth: normal_map: the scenes' mesh has no normal map")
        given = scenes[0].mesh.normal_map if name == "normal_map" else getattr(start, name)
        t = mat[name]
        t = np.asarray(t.texels if isinstance(t, Texture) else t, np.float64)
        if isinstance(given, Texture):
            if t.shape != given.texels.shape:
                raise FitError(f"truth: {name}: a texture of shape {t.shape} for a fitted texture of shape "
                               f"{given.texels.shape} (texel for texel)")
        elif t.size not in (1, 3):
            raise FitError(f"truth: {name}: expected a value (1 or 3 numbers), got shape {t.shape}")
        if not np.isfinite(t).all():
            raise FitError(f"truth: {name}: not finite")
        out[name] = t
    return out


def _relative(x, t, name):
    if name == "normal_map":
        return np.linalg.norm(x - t, axis=-1)
    scale = np.where(np.abs(t) > 0, np.abs(t), 1.0)
    return np.abs(x - t) / scale


def apply(result, truth):
    """`result` with its errors against `truth` (`check`'s); as it is for None."""
    if truth is None:
        return result
    textures = {k: dict(v) for k, v in (result.textures or {}).items()}
    worst, summary = 0.0, {}
    for name, t in truth.items():
        if name not in result.free:
            continue
        fitted = result.normal_map if name == "normal_map" else result.material[name]
        x = np.asarray(fitted, np.float64)
        if name in textures:
            det = ~np.asarray(textures[name]["undetermined_map"], bool)
            x, t_d = x[det], t[det]
            rel = _relative(x, t_d, name)
            norm = np.linalg.norm(t_d) if name != "normal_map" else np.sqrt(len(t_d))
            textures[name]["truth_max_rel"] = float(rel.max(initial=0.0))
            textures[name]["truth_rel_rms"] = float(np.linalg.norm(x - t_d) / max(norm, 1e-300))
            summary[name] = {"shape": list(t.shape)}
            err = textures[name]["truth_max_rel"]
        else:
            t_b = np.broadcast_to(t.reshape(-1) if t.size > 1 else t.reshape(()), np.shape(x))
            err = float(np.max(_relative(x, t_b, name)))
            summary[name] = t.tolist() if t.size > 1 else float(t.reshape(()))
        worst = max(worst, err)
    if not summary:
        return result
    return dataclasses.replace(result, truth=summary, param_error=worst, textures=textures or None)


__all__ = ["apply", "check"]
