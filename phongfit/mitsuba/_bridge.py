"""A phongfit scene as a Mitsuba 3 scene that sees the same thing, and its renders.

The mapping (docs/mitsuba.md has the table):

- mesh: the scene's triangles with their vertex normals, in world space (the
  model matrix applied as phongfit applies it: positions by M, normals by the
  inverse transpose of M's 3x3, made unit per vertex); Mitsuba interpolates the
  normals barycentrically at the hit point and renormalises, as the Phong scheme does.
- sensor: per camera type (`phongfit.mitsuba._translate.sensor`): `perspective`
  (`fov_axis: "y"`) or `orthographic` (its to_world scaled to glOrtho's view
  volume), the camera's look_at, near and far, an `hdrfilm` of the camera's size
  (rgba, float32) with a `box` filter.
- integrator: `direct` with one emitter sample and no BSDF sample.
- point light -> `point` (intensity; it falls off as 1/d^2, i.e. phongfit's
  attenuation [0, 0, 1]); directional light -> `directional` (irradiance).
- ambient rho_a * sum(L_a) -> an `area` emitter on the mesh with that radiance
  (sampling weight 0: it is seen, never sampled as a light).
- textures (`pf.Texture` as rho_a, rho_d, rho_s or shininess) -> `bitmap`
  textures (`texture_dict`: the linear texels as a float32 `mi.Bitmap`, `raw`,
  `filter_type: bilinear`, the texture's `wrap_mode`); the mesh's texture
  coordinates go to Mitsuba as `(u, 1 - v)`, since its bitmaps put v = 0 at the
  top row; `texture_from_mitsuba` reads a bitmap back.
- a tangent-space normal map (`mesh.normal_map`): with `gl_phong`, a raw bitmap
  of the decoded texels and the mesh's world tangent frames as the shape
  attributes `vertex_tangent` (phongfit's `_tangents.tangents` through the model
  matrix, made unit) and `vertex_handedness`, which gl_phong interpolates at the
  hit point and perturbs the normal with as phongfit's renderer does; with a
  physically based BSDF, Mitsuba's own `normalmap` BSDF around it (a bitmap of
  (n + 1) / 2; its frame is built from each triangle's dp/du, not from
  phongfit's per-vertex tangents, so the two agree only where those are close).

`render_mitsuba` renders one light at a time and sums (Mitsuba would otherwise
pick one light at random per sample), and with `gl_phong` folds L_d and L_s into
that pass's BSDF, so that the contract's model is matched for any light colours
and (through gl_phong's attenuation correction) any attenuation.
"""

import numpy as np

from .._bars import progress
from .._geometry import world_mesh_np
from .._scene import Mesh, SceneError, check_components, check_shading
from .._scene_io import BSDF_TYPES, Scene
from .._texture import Texture
from ._env import require_mitsuba
from ._translate import correction, emitter, sensor

#: Defaults for the physically based BSDFs (Mitsuba's own names).
PBR_DEFAULTS = {
    "diffuse": {"reflectance": 0.5},
    "roughplastic": {"alpha": 0.1, "distribution": "beckmann", "diffuse_reflectance": 0.5},
    "plastic": {"diffuse_reflectance": 0.5},
    "conductor": {"material": "Au"},
    "roughconductor": {"material": "Au", "alpha": 0.1, "distribution": "beckmann"},
}
_COLOUR_KEYS = {"reflectance", "diffuse_reflectance", "specular_reflectance", "rho_d", "rho_s", "eta", "k"}


def parse_bsdf_option(text: str) -> dict:
    """Parse a `--bsdf` command-line value: `"roughplastic:alpha=0.1,int_ior=1.5"`,
    `"diffuse:reflectance=0.2/0.4/0.8"` (an RGB triple) or just `"plastic"`.

    **Returns:** a BSDF dict `{"type": ..., **params}` as the scene file's
    `material.bsdf` takes it. Raises `SceneError` (one line) on a bad value.
    """
    name, _, rest = text.strip().partition(":")
    name = name.strip()
    if name not in BSDF_TYPES:
        raise SceneError(f"--bsdf: unknown BSDF {name!r} (expected one of: {', '.join(BSDF_TYPES)})")
    out: dict = {"type": name}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise SceneError(f"--bsdf: expected key=value, got {item!r}")
        parts = value.strip().split("/")
        try:
            nums = [float(p) for p in parts]
        except ValueError:
            if len(parts) != 1:
                raise SceneError(f"--bsdf: {key}: expected a number or r/g/b, got {value!r}") from None
            out[key] = value.strip()
            continue
        if len(nums) not in (1, 3):
            raise SceneError(f"--bsdf: {key}: expected a number or r/g/b, got {value!r}")
        out[key] = nums[0] if len(nums) == 1 else nums
    return out


def _resolve_bsdf(scene: Scene, bsdf) -> dict:
    if bsdf is None:
        bsdf = scene.bsdf
    if bsdf is None:
        return {"type": "gl_phong"}
    if isinstance(bsdf, str):
        bsdf = parse_bsdf_option(bsdf)
    bsdf = dict(bsdf)
    if bsdf.get("type") not in BSDF_TYPES:
        raise SceneError(f"bsdf.type: unknown value {bsdf.get('type')!r} (expected one of: {', '.join(BSDF_TYPES)})")
    return bsdf


def _rgb(x) -> np.ndarray:
    return np.broadcast_to(np.asarray(x, np.float64), (3,)).copy()


def _check_mesh(scene: Scene) -> None:
    if not isinstance(scene.mesh, Mesh):
        raise SceneError("normal_map: Mitsuba traces rays against triangles; render a normal-map geometry with the jax backend")
    nm = scene.mesh.normal_map
    if nm is not None and scene.mesh.uv is None:
        raise SceneError("mesh.normal_map: a normal map needs the mesh's texture coordinates (uv)")


def texture_dict(texture: Texture) -> dict:
    """A `pf.Texture` as a Mitsuba `bitmap` texture dict: the linear texels as a
    float32 `mi.Bitmap` (rows as stored: row 0 the top row, which is where
    Mitsuba's bitmaps put v = 0; one channel -> a `Y` bitmap), `raw: True` (no
    sRGB or spectral conversion), `filter_type: bilinear` and the texture's wrap
    (`repeat` or `clamp`)."""
    mi = require_mitsuba()
    if not isinstance(texture, Texture):
        raise SceneError(f"texture: expected a phongfit Texture, got {type(texture).__name__}")
    a = np.ascontiguousarray(np.asarray(texture.texels, np.float64), np.float32)
    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(a),
        "raw": True,
        "filter_type": "bilinear",
        "wrap_mode": texture.wrap,
    }


def world_mesh(scene: Scene):
    """World-space positions and unit vertex normals, as phongfit's `transform` computes them."""
    _check_mesh(scene)
    p, n, f = world_mesh_np(scene)
    return p, n, f.astype(np.int64)


def world_tangents(scene: Scene) -> np.ndarray:
    """The mesh's world tangent frames, (V, 4): unit t through the model's 3x3 (as
    `_sources` carries them), and the handedness w."""
    from .._tangents import tangents

    tw = np.asarray(tangents(scene.mesh), np.float64)
    t = tw[:, :3] @ np.asarray(scene.model, np.float64)[:3, :3].T
    norm = np.linalg.norm(t, axis=1, keepdims=True)
    return np.concatenate([np.where(norm > 0, t / np.where(norm > 0, norm, 1), 0.0), tw[:, 3:]], 1)


def _mitsuba_mesh(mi, scene: Scene, bsdf_obj, ambient_rgb, sampled=False):
    import drjit as dr

    p, n, f = world_mesh(scene)
    uv = scene.mesh.uv
    props = mi.Properties()
    props["bsdf"] = bsdf_obj
    if ambient_rgb is not None:
        if isinstance(ambient_rgb, Texture):
            radiance = texture_dict(ambient_rgb)
        else:
            radiance = {"type": "rgb", "value": [float(x) for x in ambient_rgb]}
        props["emitter"] = mi.load_dict(
            {"type": "area", "radiance": radiance, "sampling_weight": 1.0 if sampled else 0.0}
        )
    mesh = mi.Mesh(
        "phongfit_mesh", len(p), len(f), props, has_vertex_normals=True, has_vertex_texcoords=uv is not None
    )
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.Point3f(*[mi.Float(p[:, i].astype(np.float32)) for i in range(3)]))
    params["vertex_normals"] = dr.ravel(mi.Normal3f(*[mi.Float(n[:, i].astype(np.float32)) for i in range(3)]))
    if uv is not None:  # Mitsuba's bitmaps put v = 0 at the top row: flip v here, once
        uv = np.asarray(uv, np.float64)
        params["vertex_texcoords"] = dr.ravel(
            mi.Point2f(mi.Float(uv[:, 0].astype(np.float32)), mi.Float((1.0 - uv[:, 1]).astype(np.float32)))
        )
    params["faces"] = dr.ravel(mi.Vector3u(*[mi.UInt32(f[:, i].astype(np.uint32)) for i in range(3)]))
    if scene.mesh.normal_map is not None:  # (gl_phong's normal map reads them; harmless otherwise)
        tw = world_tangents(scene).astype(np.float32)
        mesh.add_attribute("vertex_tangent", 3, np.ascontiguousarray(tw[:, :3]).ravel().tolist())
        mesh.add_attribute("vertex_handedness", 1, np.ascontiguousarray(tw[:, 3]).tolist())
    params.update()
    return mesh


def _sensor(scene: Scene, spp: int, pixel_centres: bool = False) -> dict:
    import mitsuba as mi

    cam = scene.camera
    look_at = mi.ScalarTransform4f().look_at(
        origin=[float(x) for x in cam.eye], target=[float(x) for x in cam.target], up=[float(x) for x in cam.up]
    )
    return {
        **sensor(cam, look_at),
        "film": {
            "type": "hdrfilm",
            "width": int(cam.width),
            "height": int(cam.height),
            "pixel_format": "rgba",
            "component_format": "float32",
            "rfilter": {"type": "box"},
        },
        # pixel centres: a 1 x 1 stratified grid without jitter puts the one sample
        # (and every other 2D sample, unused with delta lights) at (0.5, 0.5)
        "sampler": {"type": "stratified", "sample_count": 1, "jitter": False} if pixel_centres
        else {"type": "independent", "sample_count": int(spp)},
    }


def _pbr_dict(bsdf: dict) -> dict:
    kind = bsdf["type"]
    d = {**PBR_DEFAULTS[kind], **{k: v for k, v in bsdf.items() if k != "type"}}
    out = {"type": kind}
    for k, v in d.items():
        if isinstance(v, Texture):
            out[k] = texture_dict(v)
        elif k in _COLOUR_KEYS and not isinstance(v, str):
            v = _rgb(v)
            out[k] = {"type": "rgb", "value": [float(x) for x in v]}
        else:
            out[k] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
    return out


def _gl_phong_dict(scene: Scene, bsdf: dict, light, components, *, fold=True) -> dict:
    """gl_phong for a pass with one light: L_d and L_s folded into rho_d and rho_s
    (the light's intensity is I = max(L_d, L_s) per channel), and the light's
    attenuation made the contract's."""
    mat = scene.material
    rho_d = bsdf.get("rho_d", mat.rho_d)
    rho_s = bsdf.get("rho_s", mat.rho_s)
    s = bsdf.get("shininess", mat.shininess)
    # a texture stays a texture (its texels as given); the pass's factors go to *_scale
    scale_d, scale_s = np.ones(3), np.ones(3)
    if "diffuse" not in components:
        scale_d = scale_d * 0
    if "specular" not in components:
        scale_s = scale_s * 0
    out = {"type": "gl_phong", "specular_gate": bool(scene.specular_gate)}
    out["shininess"] = texture_dict(s) if isinstance(s, Texture) else float(s)
    if scene.mesh.normal_map is not None:
        out["normal_map"] = texture_dict(scene.mesh.normal_map)
    if light is not None and fold:
        i = _intensity(light)
        safe = np.where(i > 0, i, 1.0)
        scale_d = scale_d * np.where(i > 0, np.asarray(light.L_d) / safe, 0)
        scale_s = scale_s * np.where(i > 0, np.asarray(light.L_s) / safe, 0)
        out.update(correction(light) or {})
    for key, rho, scale in (("rho_d", rho_d, scale_d), ("rho_s", rho_s, scale_s)):
        if isinstance(rho, Texture):
            out[key] = texture_dict(rho)
            if not np.all(scale == 1):
                out[f"{key}_scale"] = [float(x) for x in scale]
        else:
            out[key] = [float(x) for x in _rgb(rho) * scale]
    return out


def _intensity(light) -> np.ndarray:
    return np.maximum(np.asarray(light.L_d, np.float64), np.asarray(light.L_s, np.float64))


def _ambient(scene: Scene, bsdf: dict, components):
    if "ambient" not in components:
        return None
    rho_a = bsdf.get("rho_a", scene.material.rho_a)
    total = sum((np.asarray(light.L_a, np.float64) for light in scene.lights), np.zeros(3))
    if isinstance(rho_a, Texture):  # the area emitter's radiance: a bitmap of rho_a * sum(L_a)
        if not np.any(total > 0) or not np.any(np.asarray(rho_a.texels) > 0):
            return None
        texels = np.asarray(rho_a.texels, np.float64)
        if texels.shape[2] == 1:
            texels = np.repeat(texels, 3, axis=2)
        return Texture(texels * total, rho_a.wrap)
    amb = _rgb(rho_a) * total
    return amb if np.any(amb > 0) else None


def _build(mi, scene, spp, bsdf, lights, components, ambient, *, fold=True, pixel_centres=False):
    if bsdf["type"] == "gl_phong":
        light = lights[0] if len(lights) == 1 else None
        bsdf_obj = mi.load_dict(_gl_phong_dict(scene, bsdf, light, components, fold=fold))
        intensity = _intensity if (fold and len(lights) == 1) else (lambda l: np.asarray(l.L_d, np.float64))
    else:
        if ("diffuse" in components) != ("specular" in components):
            raise SceneError(
                f"components: a {bsdf['type']} BSDF cannot be split into diffuse and specular terms; "
                "ask for both or neither"
            )
        pbr = _pbr_dict(bsdf)
        nm = scene.mesh.normal_map
        if nm is not None:  # Mitsuba's own normal-map BSDF (module docstring): texels (n + 1) / 2
            enc = Texture((np.asarray(nm.texels, np.float64) + 1.0) / 2.0, nm.wrap)
            pbr = {"type": "normalmap", "normalmap": texture_dict(enc), "bsdf": pbr}
        bsdf_obj = mi.load_dict(pbr)
        intensity = lambda l: np.asarray(l.L_d, np.float64)  # noqa: E731
        if "diffuse" not in components:
            lights = ()
    if not lights and ambient is None:
        ambient = np.zeros(3)  # Mitsuba needs an emitter to sample: a black one
    if not lights:
        # Nothing lights the mesh but its own area emitter, which Mitsuba must be
        # able to sample (an empty light distribution is an error); a black BSDF
        # keeps that from adding interreflections.
        bsdf_obj = mi.load_dict({"type": "diffuse", "reflectance": 0.0})
    d = {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": _sensor(scene, spp, pixel_centres),
        "mesh": _mitsuba_mesh(mi, scene, bsdf_obj, ambient, sampled=not lights),
    }
    for i, light in enumerate(lights):
        d[f"light_{i}"] = emitter(light, intensity(light))
    return d


def to_mitsuba_dict(scene: Scene, *, spp: int, bsdf=None, components=None, pixel_centres: bool = False) -> dict:
    """A `mi.load_dict` scene dict that sees what phongfit sees (module docstring).

    All the scene's lights are in it: Mitsuba's `direct` integrator then samples
    one of them per sample (unbiased, noisier than `render_mitsuba`, which renders
    one light at a time). With `gl_phong`, a single light's L_d, L_s and
    attenuation are matched exactly; with several lights each must have
    L_s == L_d and attenuation [0, 0, 1], else use `render_mitsuba`.

    **Arguments:**

    - `scene`: a phongfit `Scene`.
    - `spp`: samples per pixel.
    - `bsdf`: None (the scene's `material.bsdf`, else `gl_phong` with the scene's
      Phong material), a name ("roughplastic"), a `--bsdf` string
      ("roughplastic:alpha=0.2") or a dict `{"type": ..., **params}`.
    - `components`: the terms (default: the scene's).
    - `pixel_centres`: one sample at each pixel's centre (see `render_mitsuba`).
    """
    _check_mesh(scene)
    mi = require_mitsuba()
    bsdf = _resolve_bsdf(scene, bsdf)
    components = check_components(scene.components if components is None else components)
    lights = tuple(scene.lights)
    if bsdf["type"] == "gl_phong" and len(lights) > 1:
        for i, light in enumerate(lights):
            if not np.allclose(light.L_d, light.L_s) or correction(light) is not None:
                raise SceneError(
                    f"lights[{i}]: with several lights in one Mitsuba scene, gl_phong needs L_s == L_d and "
                    "attenuation [0, 0, 1]; render_mitsuba renders one light at a time instead"
                )
    return _build(
        mi, scene, spp, bsdf, lights, components, _ambient(scene, bsdf, components), pixel_centres=pixel_centres
    )


def _passes(scene: Scene, bsdf: dict, components):
    """(lights, ambient) per pass: one light each, the ambient term in the first."""
    ambient = _ambient(scene, bsdf, components)
    lit = ("diffuse" in components or "specular" in components) and scene.lights
    if not lit:
        return [((), ambient)]
    return [((light,), ambient if i == 0 else None) for i, light in enumerate(scene.lights)]


def render_mitsuba(
    scene: Scene,
    *,
    spp: int = 64,
    seed: int = 0,
    bsdf=None,
    shading=None,
    components=None,
    quiet: bool | None = None,
    pixel_centres: bool = False,
) -> np.ndarray:
    """Render `scene` with Mitsuba 3 (`llvm_ad_rgb`).

    **Arguments:**

    - `scene`: a phongfit `Scene`; its shading must be "phong" (Gouraud and flat
      have no Mitsuba counterpart).
    - `spp`: samples per pixel (box filter over each pixel).
    - `seed`: the sampler's seed; two seeds give independent noise.
    - `bsdf`: as in `to_mitsuba_dict`.
    - `shading`, `components`: override the scene's.
    - `quiet`: no progress bar (one is shown, one step per light pass, on a
      terminal; default: `PHONGFIT_QUIET`).
    - `pixel_centres`: one sample per pixel, at its centre (a `stratified`
      sampler, 1 sample, no jitter; `spp` is ignored), as phongfit samples
      pixels: with delta lights nothing else is sampled, so the render has no
      Monte-Carlo noise at all, and coverage is 0 or 1.

    **Returns:** `(H, W, 4)` float32, linear RGB and coverage alpha (the film's
    alpha: the fraction of the pixel's samples that hit the mesh), top row first;
    uncovered samples show the scene's background.
    """
    _check_mesh(scene)
    shading = check_shading(scene.shading if shading is None else shading)
    if shading != "phong":
        raise SceneError(
            f"shading: {shading!r} has no Mitsuba counterpart (Mitsuba shades per sample with the "
            "interpolated normal); compare Mitsuba against the 'phong' scheme"
        )
    if int(spp) < 1:
        raise SceneError(f"spp: must be >= 1, got {spp}")
    mi = require_mitsuba()
    bsdf = _resolve_bsdf(scene, bsdf)
    components = check_components(scene.components if components is None else components)
    if pixel_centres:
        spp = 1
    rgb = None
    alpha = None
    passes = _passes(scene, bsdf, components)
    with progress(f"Mitsuba, {spp} spp", total=len(passes), quiet=quiet) as advance:
        for lights, ambient in passes:
            d = _build(mi, scene, spp, bsdf, lights, components, ambient, pixel_centres=pixel_centres)
            img = np.asarray(mi.render(mi.load_dict(d), seed=int(seed), spp=int(spp)), np.float32)
            rgb = img[..., :3] if rgb is None else rgb + img[..., :3]
            if alpha is None:
                alpha = img[..., 3]
            advance()
    bg = np.asarray(scene.background, np.float32)
    rgb = rgb + (1 - alpha)[..., None] * bg
    return np.concatenate([rgb, alpha[..., None]], -1).astype(np.float32)
