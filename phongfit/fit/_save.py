r"""A textured fit written to files: `FitResult.save(folder)` and `phongfit fit
... --out RESULT.json` (docs/textures.md, "Saving a textured fit").

`save_fit(result, folder, json_path)` writes, all together or none
(`phongfit._atomic.together`):

| file | what |
| --- | --- |
| `rho_d.png`, `rho_d.exr`, `scene.json`, `mesh.obj`, `mesh.mtl` | `phongfit.io.save_textured` of the first view's scene with the fitted material (PNG sRGB 16-bit, EXR linear float32; `scene.json` names the EXR) |
| `scene_1.json`, `scene_2.json`, ... | a fit of several views: the others (`phongfit.io._export.save_views`: their cameras and lights, the same material files; the result JSON's `views` lists every view's scene file) |
| `rho_d_se.exr` | the texels' standard errors, linear float32 (`inf` where not determined) |
| `rho_d_undetermined.png` | 8-bit, 255 where a texel is not determined (kept at its start value), 0 elsewhere; image order |
| the result JSON | `to_dict()`, with the fitted texture, its standard errors and its undetermined map replaced by `{"texture": NAME}` (paths relative to the JSON file's folder) |

`result.save(folder)` puts the result JSON in `folder/result.json`; the command
line's `--out DIR/NAME.json` writes `DIR/NAME.json` and the rest in `DIR/NAME/`.
An untextured result writes the result JSON alone.
"""

import json
import os

import numpy as np

from .._atomic import atomic_path, together
from ._params import FitError

RESULT_FILE = "result.json"


def _write_mask_png(path: str, mask: np.ndarray) -> None:
    import imagecodecs

    with open(path, "wb") as f:
        f.write(imagecodecs.png_encode(np.where(mask, 255, 0).astype(np.uint8), level=6))


def save_fit(result, folder, json_path=None) -> dict:
    """Write `result` to `folder` (module docstring); `json_path` defaults to
    `folder/result.json`. Returns the paths written (`{"result": path, ...}` and,
    for a textured fit, `phongfit.io.save_textured`'s). Raises `FitError` (one line,
    nothing written) when the folder cannot be written or the result has no scene
    to export."""
    from .._jsonio import jsonable
    from ..io._export import ExportError, save_textured, save_views, write_exr

    folder = os.path.abspath(os.fspath(folder))
    json_path = os.path.join(folder, RESULT_FILE) if json_path is None else os.path.abspath(os.fspath(json_path))
    textured = bool(result.textures)
    if textured and result._scene is None:
        raise FitError("save: this result carries no scene to export (make it with pf.fit)")
    for where in {folder, os.path.dirname(json_path)}:
        parent = os.path.dirname(where)
        if not os.path.isdir(parent):
            raise FitError(f"save: {where}: cannot write in {parent} (no such folder)")
        if os.path.exists(where) and not os.path.isdir(where):
            raise FitError(f"save: {where}: not a folder")
    made = [p for p in dict.fromkeys((folder, os.path.dirname(json_path))) if not os.path.exists(p)]
    data = result.to_dict()
    out = {"result": json_path}
    try:
        for p in made:
            os.mkdir(p)
        with together():
            if textured:
                rel = os.path.relpath(folder, os.path.dirname(json_path))
                ref = lambda name: name if rel == "." else os.path.join(rel, name)  # noqa: E731
                scene = result._scene.replace(material=result.fitted_material())
                out.update(save_textured(scene, folder))
                others = list(result._scenes or [])[1:]
                if others:  # the other views: their cameras and lights, the same material files
                    mat = result.fitted_material()
                    out["views"] = [out["scene"]] + save_views(scene, [v.replace(material=mat) for v in others], folder)
                    data["views"] = [ref(os.path.basename(p)) for p in out["views"]]
                for name, info in result.textures.items():
                    se = os.path.join(folder, f"{name}_se.exr")
                    und = os.path.join(folder, f"{name}_undetermined.png")
                    with atomic_path(se, ".exr") as tmp:
                        write_exr(tmp, np.asarray(result.standard_errors[name], np.float64))
                    with atomic_path(und, ".png") as tmp:
                        _write_mask_png(tmp, np.asarray(info["undetermined_map"], bool))
                    where = data if name == "normal_map" else data["material"]  # (the mesh's map: beside the material)
                    where[name] = {"texture": ref(f"{name}.exr"), "wrap": info["wrap"]}
                    data["standard_errors"][name] = {"texture": ref(f"{name}_se.exr")}
                    data["textures"][name]["undetermined_map"] = {"texture": ref(f"{name}_undetermined.png")}
                    data["textures"][name]["files"] = {k: ref(f"{name}{k}") for k in (".png", ".exr")}
                    data["textures"][name]["scene"] = ref("scene.json")
                    out[f"{name}_se"], out[f"{name}_undetermined"] = se, und
            text = json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n"
            with atomic_path(json_path, ".json") as tmp:
                with open(tmp, "w", encoding="utf-8") as f:
                    f.write(text)
    except BaseException as err:
        for p in reversed(made):
            try:
                os.rmdir(p)
            except OSError:
                pass
        if isinstance(err, FitError) or not isinstance(err, Exception):
            raise
        if isinstance(err, ExportError):
            raise FitError(f"save: {err}") from None
        msg = getattr(err, "strerror", None) or (str(err).splitlines() or [type(err).__name__])[0]
        raise FitError(f"save: {folder}: cannot write the fit ({msg})") from None
    return out


__all__ = ["RESULT_FILE", "save_fit"]
