"""`pf.render` with textured materials and normal maps (docs/textures.md, "What each
scheme does with a texture"): the lighting factors where each scheme computes them,
the reflectance textures sampled per fragment and multiplied in."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phongfit as pf
from phongfit._geometry import transform
from phongfit._prepare import prepare
from phongfit._texture import Texture, bilinear, taps
from phongfit.testing import check_gradients

SCHEMES = ("gouraud", "phong", "flat", "flat_face")
DTYPES = (jnp.float32, jnp.float64)
ULP = {jnp.float32: 4e-7, jnp.float64: 1e-15}


def _sphere(**changes):
    d = {
        "mesh": {"builtin": "uv_sphere", "rings": 8, "segments": 16},
        "camera": {"eye": [0.3, 0.6, 3.6], "target": [0, 0, 0], "up": [0, 1, 0], "width": 40, "height": 40},
        "lights": [
            {"type": "point", "position": [2, 2, 3], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.6, 0.9], "L_s": [0.6, 0.5, 0.9], "attenuation": [1, 0.1, 0.02]},
            {"type": "directional", "direction": [0.5, -0.2, -1], "L_a": [0.1, 0, 0], "L_d": [0.3, 0.4, 0.2], "L_s": [0.2, 0.2, 0.2]},
        ],
        "material": {"rho_a": [0.3, 0.2, 0.1], "rho_d": [0.5, 0.6, 0.7], "rho_s": 0.8, "shininess": 12.0},
    }
    d.update(changes)
    return pf.Scene.from_dict(d)


def _facing_plane(width=8, height=8, light=(0.0, 0.0, -1.0), **changes):
    """A 2 x 2 plane at z = 0 filling an orthographic view along -z: pixel (row r from
    the top, column c) sees (u, v) = ((c + 1/2) / W, 1 - (r + 1/2) / H)."""
    d = {
        "mesh": {"builtin": "plane", "size": 2.0, "subdivisions": 2},
        "camera": {"projection": "orthographic", "eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0],
                   "height_world": 2.0, "near": 0.5, "far": 10.0, "width": width, "height": height},
        "lights": [{"type": "directional", "direction": list(light), "L_a": [0, 0, 0], "L_d": [0.5, 0.25, 1.0], "L_s": [0, 0, 0]}],
        "material": {"rho_a": 0.0, "rho_d": 1.0, "rho_s": 0.0, "shininess": 10.0},
        "components": ["diffuse"],
    }
    d.update(changes)
    return pf.Scene.from_dict(d)


def _pixel_uv(width, height):
    c = (np.arange(width) + 0.5) / width
    r = 1 - (np.arange(height) + 0.5) / height
    return np.stack(np.meshgrid(c, r, indexing="xy"), -1)


def _with_mesh(scene, **fields):
    m = scene.mesh
    kw = {"uv": m.uv, "normal_map": m.normal_map, **fields}
    return scene.replace(mesh=pf.Mesh(m.positions, m.faces, m.normals, **kw))


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
@pytest.mark.parametrize("shading", SCHEMES)
def test_constant_textures_render_as_their_values(shading, dtype):
    """A texture whose texels all hold one value renders as that value (the factor
    times the texel is the value times the factor: rounding apart)."""
    scene = _sphere()
    textured = scene.replace(material={
        "rho_a": Texture(np.tile([0.3, 0.2, 0.1], (2, 3, 1))),
        "rho_d": Texture(np.tile([0.5, 0.6, 0.7], (4, 8, 1))),
        "rho_s": Texture(np.full((3, 3), 0.8), "clamp"),
        "shininess": Texture(np.full((5, 2), 12.0)),
    })
    a = np.asarray(pf.render(scene, shading=shading, dtype=dtype))
    b = np.asarray(pf.render(textured, shading=shading, dtype=dtype))
    assert b.dtype == np.dtype(dtype)
    assert np.all(np.isfinite(b))
    assert (a[..., 3] > 0).sum() > 400
    np.testing.assert_allclose(b, a, rtol=0, atol=4 * ULP[dtype])


@pytest.mark.parametrize("shading", ("gouraud", "phong", "flat"))
def test_a_diffuse_texture_is_sampled_per_fragment_the_right_way_up(shading):
    """Light along -z on a plane facing +z: every scheme's diffuse factor is L_d, and
    each pixel is L_d times the texture at its own (u, v): bilinear, v = 0 at the
    bottom, texel row 0 at the top of the image."""
    texels = np.array([[[1.0, 0, 0], [0, 1.0, 0]], [[0, 0, 1.0], [1.0, 1.0, 1.0]]])  # top: red green; bottom: blue white
    for wrap in ("clamp", "repeat"):
        scene = _facing_plane(material={"rho_d": Texture(texels, wrap)}, shading=shading)
        img = np.asarray(pf.render(scene, dtype=jnp.float64))
        assert np.all(img[..., 3] == 1)
        want = bilinear(texels, _pixel_uv(8, 8), wrap) * np.array([0.5, 0.25, 1.0])
        np.testing.assert_allclose(img[..., :3], want, rtol=1e-12, atol=1e-15)
    # the top-left pixel is mostly red, the bottom-right mostly white (clamp: exactly)
    img = np.asarray(pf.render(_facing_plane(material={"rho_d": Texture(texels, "clamp")}, shading=shading)))
    np.testing.assert_allclose(img[0, 0, :3], [0.5, 0, 0], atol=1e-7)
    np.testing.assert_allclose(img[-1, -1, :3], [0.5, 0.25, 1.0], atol=1e-7)


def test_a_grey_texture_scales_every_channel_and_ambient_is_textured_too():
    scene = _facing_plane(components=["ambient"], lights=[{"type": "directional", "direction": [0, 0, -1], "L_a": [0.5, 0.25, 1.0]}],
                          material={"rho_a": Texture(np.array([[0.2, 0.4], [0.6, 0.8]]), "clamp")})
    img = np.asarray(pf.render(scene, dtype=jnp.float64))
    want = bilinear(np.array([[0.2, 0.4], [0.6, 0.8]])[..., None], _pixel_uv(8, 8), "clamp") * np.array([0.5, 0.25, 1.0])
    np.testing.assert_allclose(img[..., :3], want, rtol=1e-12)


def test_phong_samples_the_shininess_texture_per_fragment():
    """Left half s = 4, right half s = 40 (two texels, clamp): Phong pixels whose u
    is below 1/4 (above 3/4) are the untextured render with s = 4 (s = 40)."""
    scene = _sphere(mesh={"builtin": "plane", "size": 2.0, "subdivisions": 4}, components=["specular"],
                    camera={"eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0], "width": 48, "height": 48, "fov_y": 45.0})
    tex = scene.replace(material={"shininess": Texture(np.array([[4.0, 40.0]]), "clamp")})
    img = np.asarray(pf.render(tex, dtype=jnp.float64))
    low = np.asarray(pf.render(scene.replace(material={"shininess": 4.0}), dtype=jnp.float64))
    high = np.asarray(pf.render(scene.replace(material={"shininess": 40.0}), dtype=jnp.float64))
    frags = pf.rasterize(transform(scene).pos_clip, scene.mesh.faces, (48, 48))
    u = np.flipud(np.asarray(pf.interpolate(scene.mesh.uv, frags, scene.mesh.faces))[..., 0])
    cov = img[..., 3] > 0
    left, right = cov & (u < 0.24), cov & (u > 0.76)
    assert left.sum() > 100 and right.sum() > 100
    np.testing.assert_allclose(img[left], low[left], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(img[right], high[right], rtol=1e-12, atol=1e-15)
    assert np.abs(low[left] - high[left]).max() > 1e-2  # the two exponents do differ there


@pytest.mark.parametrize("shading", ("gouraud", "phong", "flat"))
def test_a_flat_normal_map_changes_nothing(shading):
    scene = _sphere()
    mapped = _with_mesh(scene, normal_map=Texture(np.tile([0.0, 0.0, 1.0], (4, 4, 1))))
    a = np.asarray(pf.render(scene, shading=shading, dtype=jnp.float64))
    b = np.asarray(pf.render(mapped, shading=shading, dtype=jnp.float64))
    np.testing.assert_allclose(b, a, atol=1e-14)


def test_a_geometry_seen_again_is_not_rasterized_again(monkeypatch):
    """Meshes that share their arrays (`with_normal_map`) share their device arrays
    and visibility passes: a new map, material or light renders as a freshly built
    mesh does, without a second visibility pass; a moved eye or a new mesh runs one."""
    from phongfit import _sources

    passes = []
    inner = _sources._mesh_visibility
    monkeypatch.setattr(_sources, "_mesh_visibility", lambda *a, **k: passes.append(1) or inner(*a, **k))
    rng = np.random.default_rng(3)
    tilt = np.concatenate([rng.normal(0, 0.3, (4, 4, 2)), np.ones((4, 4, 1))], -1)
    tilt /= np.linalg.norm(tilt, axis=-1, keepdims=True)
    scene = _with_mesh(_sphere(), normal_map=Texture(np.tile([0.0, 0.0, 1.0], (4, 4, 1))))
    flat = np.asarray(pf.render(scene))
    assert len(passes) == 1
    moved = scene.replace(mesh=scene.mesh.with_normal_map(Texture(tilt)), material={"rho_d": 0.4})
    assert moved.mesh.positions is scene.mesh.positions
    got = np.asarray(pf.render(moved))
    assert len(passes) == 1
    np.testing.assert_array_equal(got, np.asarray(pf.render(_with_mesh(moved))))  # a new mesh: rasterized again
    assert len(passes) == 2
    assert np.abs(got - flat).max() > 0.05
    pf.render(moved.replace(camera={"eye": [0.4, 0.6, 3.6]}))
    assert len(passes) == 3
    pf.render(moved)
    assert len(passes) == 3  # kept ...
    pf.clear_caches()  # ... until the caches are cleared
    np.testing.assert_array_equal(np.asarray(pf.render(moved)), got)
    assert len(passes) == 4
    with pytest.raises(pf.SceneError, match="3 channels"):
        scene.mesh.with_normal_map(Texture(np.ones((4, 4, 1))))
    assert scene.mesh.with_normal_map(None).normal_map is None


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: d.__name__)
@pytest.mark.parametrize("shading", ("gouraud", "phong", "flat"))
def test_a_tilted_normal_map_tilts_the_normal_towards_the_tangent(shading, dtype):
    """m = (sin a, 0, cos a) on a plane whose tangent is +x: n = (sin a, 0, cos a), so
    a light travelling along -(sin b, 0, cos b) gives cos(a - b)."""
    a, b = np.deg2rad(30.0), np.deg2rad(-20.0)
    m = [np.sin(a), 0.0, np.cos(a)]
    scene = _facing_plane(light=(-np.sin(b), 0.0, -np.cos(b)), shading=shading)
    mapped = _with_mesh(scene, normal_map=Texture(np.tile(m, (3, 3, 1))))
    img = np.asarray(pf.render(mapped, dtype=dtype))
    want = np.cos(a - b) * np.array([0.5, 0.25, 1.0])
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(want, img[..., :3].shape), rtol=8 * ULP[dtype])
    # mirrored u: the tangent is -x and the frame left-handed; the same map tilts -x
    flipped = _with_mesh(mapped, uv=np.c_[1 - scene.mesh.uv[:, 0], scene.mesh.uv[:, 1]])
    img = np.asarray(pf.render(flipped, dtype=dtype))
    want = np.cos(-a - b) * np.array([0.5, 0.25, 1.0])
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(want, img[..., :3].shape), rtol=8 * ULP[dtype])


def test_a_normal_map_that_cancels_is_finite_in_value_and_gradient():
    """Texels (0, 0, 1) and (0, 0, -1) side by side: halfway the filtered normal is
    zero, the lit terms vanish there, and nothing is NaN."""
    scene = _facing_plane(width=9, height=3, components=["ambient", "diffuse", "specular"],
                          lights=[{"type": "point", "position": [0.3, 0.2, 2.0], "L_a": [0.1, 0.1, 0.1], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}])
    texels = jnp.asarray(np.array([[[0.0, 0, 1], [0, 0, -1]]]))
    for wrap in ("clamp",):
        def f(t, scene=scene, wrap=wrap):
            return pf.render(_with_mesh(scene, normal_map=Texture(t, wrap)), dtype=jnp.float64)[..., :3]
        img = np.asarray(f(texels))
        assert np.all(np.isfinite(img))
        np.testing.assert_allclose(img[1, 4], [0.0, 0.0, 0.0], atol=1e-12)  # u = 1/2: the zero normal (ambient 0: rho_a = 0)
        g = jax.jacfwd(lambda t: f(t).sum())(texels)
        assert np.all(np.isfinite(np.asarray(g)))


def test_gradients_in_texels_and_texture_coordinates():
    """float64 central differences, one leaf at a time (phongfit.testing)."""
    rng = np.random.default_rng(0)
    scene = _sphere(camera={"eye": [0.3, 0.6, 3.6], "target": [0, 0, 0], "up": [0, 1, 0], "width": 12, "height": 12})
    rho_d = rng.uniform(0.2, 0.8, (4, 8, 3))
    rho_s = rng.uniform(0.2, 0.8, (2, 4, 1))
    gloss = rng.uniform(5.0, 20.0, (3, 5, 1))
    normal = np.tile([0.0, 0.0, 1.0], (4, 4, 1)) + rng.uniform(-0.3, 0.3, (4, 4, 3))

    def render(rho_d, rho_s, gloss, normal, uv, shading):
        mesh = eqx.tree_at(lambda m: m.uv, scene.mesh, uv)
        sc = scene.replace(mesh=mesh, material={"rho_d": Texture(rho_d), "rho_s": Texture(rho_s, "clamp"), "shininess": Texture(gloss)})
        return pf.render(sc, shading=shading)[..., :3]

    # the builtin's vertex uv sit on texel centres, where the lookup has a kink (its
    # gradient is one-sided there, docs/textures.md): move them off it
    uv = scene.mesh.uv * 0.93 + 0.0123
    for shading in ("phong", "gouraud"):
        check_gradients(lambda *a, shading=shading: render(*a[:3], None, a[3], shading), rho_d, rho_s, gloss, uv, max_entries=6)
    # the normal map's texels (the tangent frames need a concrete mesh)
    def mapped(normal, shading):
        return pf.render(_with_mesh(scene, normal_map=Texture(normal)), shading=shading)[..., :3]

    for shading in ("phong", "gouraud", "flat"):
        check_gradients(lambda n, shading=shading: mapped(n, shading), normal, max_entries=6)


def test_tangent_frames_in_jax_are_the_hosts_and_carry_gradients():
    """A normal-mapped mesh whose positions, normals or uv are traced gets its tangent
    frames from `_tangents.tangents_traced`: the host's frames to rounding (builtins,
    and a sphere with mirrored uv and a degenerate uv triangle), and the render's
    gradients in the positions and uv pass float64 central differences."""
    from phongfit._tangents import tangents, tangents_traced

    meshes = [pf.Scene.from_dict({**_sphere().to_dict(), "mesh": m}).mesh for m in
              ({"builtin": "uv_sphere", "rings": 8, "segments": 16}, {"builtin": "torus"}, {"builtin": "plane"})]
    m = meshes[0]
    uv = np.array(m.uv)
    uv[:, 0] = 1 - uv[:, 0]  # mirrored uv: every frame left-handed (w = -1)
    uv[m.faces[3]] = uv[m.faces[3][0]]  # one triangle of zero uv area
    meshes.append(pf.Mesh(m.positions, m.faces, m.normals, uv=uv))
    for mesh in meshes:
        host = tangents(mesh)
        traced = np.asarray(jax.jit(tangents_traced)(mesh.positions, mesh.normals, mesh.uv, mesh.faces))
        np.testing.assert_allclose(traced, host, rtol=0, atol=1e-12)
    rng = np.random.default_rng(1)
    scene = _sphere(camera={"eye": [0.3, 0.6, 3.6], "target": [0, 0, 0], "up": [0, 1, 0], "width": 12, "height": 12})
    normal = np.tile([0.0, 0.0, 1.0], (4, 4, 1)) + rng.uniform(-0.3, 0.3, (4, 4, 3))
    mapped = _with_mesh(scene, normal_map=Texture(normal))

    def render(positions, uv, shading):
        mesh = eqx.tree_at(lambda m: (m.positions, m.uv), mapped.mesh, (positions, uv))
        return pf.render(mapped.replace(mesh=mesh), shading=shading)[..., :3]

    uv0 = scene.mesh.uv * 0.93 + 0.0123  # off the texel centres (the lookup's kink)
    for shading in ("phong", "gouraud"):
        check_gradients(lambda p, t, shading=shading: render(p, t, shading), scene.mesh.positions, uv0, max_entries=6)
    g = jax.grad(lambda p: render(p, uv0, "phong").sum())(jnp.asarray(scene.mesh.positions))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)


def test_render_under_jit_and_grad_matches_the_concrete_render():
    scene = _sphere()
    texels = np.random.default_rng(1).uniform(0.1, 0.9, (4, 8, 3))
    concrete = pf.render(scene.replace(material={"rho_d": Texture(texels)}), dtype=jnp.float32)

    @jax.jit
    def traced(t):
        return pf.render(scene.replace(material={"rho_d": Texture(t)}), dtype=jnp.float32)

    np.testing.assert_allclose(np.asarray(traced(jnp.asarray(texels, jnp.float32))), np.asarray(concrete), atol=1e-6)
    # the diffuse image is linear in rho_d's texels: <gradient of its sum, texels> = its sum
    diffuse = scene.replace(components=["diffuse"])
    g = jax.grad(lambda t: pf.render(diffuse.replace(material={"rho_d": Texture(t)}))[..., :3].sum())(jnp.asarray(texels, jnp.float32))
    full = pf.render(diffuse.replace(material={"rho_d": Texture(texels)}), dtype=jnp.float32)[..., :3].sum()
    np.testing.assert_allclose(float(jnp.sum(g * texels.astype(np.float32))), float(full), rtol=1e-5)


def test_taps_are_the_bilinear_lookup():
    """The fitter's view of the sampler: four texel indices and weights per point."""
    rng = np.random.default_rng(2)
    texels = rng.uniform(size=(5, 7, 3))
    uv = rng.uniform(-1.5, 2.5, (50, 2))
    for wrap in ("repeat", "clamp"):
        t = taps((5, 7), jnp.asarray(uv[:, 0]), jnp.asarray(uv[:, 1]), wrap)
        flat = texels.reshape(35, 3)
        got = sum(np.asarray(w)[:, None] * flat[np.asarray(i)] for i, w in zip(t.index, t.weight))
        np.testing.assert_allclose(got, bilinear(texels, uv, wrap), atol=1e-12)
        np.testing.assert_allclose(sum(np.asarray(w) for w in t.weight), 1.0, atol=1e-12)


def test_a_term_left_out_does_not_sample_its_texture_and_untextured_scenes_keep_their_source():
    scene = _sphere()
    frame = prepare(scene)
    assert frame.source.uv is None and frame.source.tangents is None  # the uv sphere has uv, unused
    textured = scene.replace(material={"rho_s": Texture(np.full((2, 2), 0.8))})
    assert prepare(textured).source.uv is not None
    a = np.asarray(pf.render(scene, components=("ambient", "diffuse")))
    b = np.asarray(pf.render(textured, components=("ambient", "diffuse")))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)  # the products in another order
    def floors(components, texture=True):
        from phongfit import _sources

        _sources.GEOMETRY.clear()  # (the geometry made in the trace, as in each of the three)
        _sources.VISIBILITY.clear()

        def f(t):
            rho_s = Texture(t) if texture else t[0, 0, 0]
            return pf.render(eqx.tree_at(lambda s: s.material.rho_s, scene, rho_s), components=components)
        return str(jax.make_jaxpr(f)(jnp.ones((2, 2, 1)))).count("floor")

    # the lookup's floor is traced only when its term is asked for
    assert floors(("diffuse",)) == floors(("diffuse",), texture=False) < floors(("diffuse", "specular"))


def test_what_is_refused_in_one_line():
    scene = _with_mesh(_sphere(), normal_map=Texture(np.tile([0.0, 0.0, 1.0], (2, 2, 1))))
    with pytest.raises(pf.SceneError, match=r'^mesh.normal_map: the "flat_face" scheme has no tangent frame for a normal map'):
        pf.render(scene, shading="flat_face")
    textured = _sphere(material={"shininess": {"texels": [[10.0]]}})
    target = np.zeros((40, 40, 3))
    with pytest.raises(pf.FitError, match=r"^material.shininess: a shininess texture is fitted beside a rho_d texture: give rho_d as a texture too"):
        pf.fit(textured, target)


def test_fit_many_fits_normal_mapped_meshes_each_with_its_own_map():
    """Jobs whose meshes share positions, normals and faces but not their normal maps
    are not given one another's factors (`fit._batch.geometry_key` digests the uv and
    the map too): each job's values come back exactly."""
    from phongfit.batch import fit_many

    rng = np.random.default_rng(5)
    base = _sphere()
    jobs, truths = [], []
    for k in range(2):
        normal = np.tile([0.0, 0.0, 1.0], (8, 16, 1)) + rng.uniform(-0.4, 0.4, (8, 16, 3))
        scene = _with_mesh(base, normal_map=Texture(normal)).replace(material={"rho_d": [0.2 + 0.3 * k, 0.5, 0.6]})
        target = np.asarray(pf.render(scene))
        jobs.append({"id": str(k), "scene": scene.replace(material={"rho_d": [0.3, 0.3, 0.3]}), "target": target,
                     "free": ["rho_d"]})
        truths.append([0.2 + 0.3 * k, 0.5, 0.6])
    lines = fit_many(jobs, workers=0)
    for line, truth in zip(lines, truths):
        assert "error" not in line, line
        np.testing.assert_allclose(line["material"]["rho_d"], truth, rtol=1e-4)


@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_a_normal_mapped_mesh_is_fitted_with_its_normals(shading):
    """pf.fit of a normal-mapped mesh takes the map's normals where the scheme shades
    (`_model.factors_at_points`, as `_texturing` does): the material values from a
    render are recovered exactly, and a rho_d texture from two views; the same fit
    without the map is not exact (the map matters)."""
    rng = np.random.default_rng(4)
    normal = np.tile([0.0, 0.0, 1.0], (8, 16, 1)) + rng.uniform(-0.4, 0.4, (8, 16, 3))
    scene = _with_mesh(_sphere(shading=shading), normal_map=Texture(normal))
    target = np.asarray(pf.render(scene, dtype=jnp.float64))
    start = scene.replace(material={"rho_d": [0.3, 0.3, 0.3], "rho_s": 0.3, "shininess": 30.0})
    free = ("rho_d", "rho_s", "shininess")
    r = pf.fit(start, target, free=free, dtype=jnp.float64)
    assert r.converged and r.rmse < 1e-9
    np.testing.assert_allclose(r.material["rho_d"], [0.5, 0.6, 0.7], rtol=1e-7)
    assert r.material["shininess"] == pytest.approx(12.0, rel=1e-7)
    plain = pf.fit(_with_mesh(start, normal_map=None), target, free=free, dtype=jnp.float64)
    assert plain.rmse > 1e3 * max(r.rmse, 1e-12)
    # a rho_d texture beside it, two views
    albedo = rng.uniform(0.2, 0.8, (8, 16, 3))
    views = [scene.replace(material={"rho_d": Texture(albedo)}, camera={**scene.to_dict()["camera"], "eye": eye})
             for eye in ([0.3, 0.6, 3.6], [-2.5, 0.3, 2.6])]
    targets = [np.asarray(pf.render(v, dtype=jnp.float64)) for v in views]
    starts = [v.replace(material={"rho_d": Texture(np.full(albedo.shape, 0.3))}) for v in views]
    t = pf.fit(starts, targets, free=("rho_d",), dtype=jnp.float64)
    det = ~t.textures["rho_d"]["undetermined_map"]
    assert det.sum() > 40
    np.testing.assert_allclose(np.asarray(t.material["rho_d"])[det], albedo[det], rtol=1e-6)


def test_the_command_line_renders_a_textured_scene_file(tmp_path):
    """A texture from a file and a normal map, through `phongfit render`: exit 0 and
    the image equals pf.render's; flat_face with a normal map exits 2 writing nothing."""
    import json
    import os
    import subprocess
    import sys

    np.save(tmp_path / "albedo.npy", np.random.default_rng(0).uniform(0.1, 0.9, (8, 16, 3)))
    d = {
        "mesh": {"builtin": "uv_sphere", "rings": 8, "segments": 16, "normal_map": {"texels": np.tile([0.2, 0.0, 1.0], (2, 2, 1)).tolist()}},
        "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": 24, "height": 24},
        "lights": [{"type": "point", "position": [2, 2, 3], "L_a": [0.1, 0.1, 0.1], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}],
        "material": {"rho_d": {"texture": "albedo.npy"}, "shininess": {"texels": [[20.0, 5.0]]}},
    }
    (tmp_path / "scene.json").write_text(json.dumps(d))
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(pf.__file__)))}

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "phongfit", "render", str(tmp_path / "scene.json"), *args],
                              capture_output=True, text=True, env=env, timeout=300)

    proc = cli("--out", str(tmp_path / "out.npy"))
    assert proc.returncode == 0, proc.stderr
    want = np.asarray(pf.render(pf.load_scene(str(tmp_path / "scene.json")), dtype=jnp.float32))
    np.testing.assert_allclose(np.load(tmp_path / "out.npy"), want, atol=1e-6)
    assert want[..., :3].max() > 0.1
    proc = cli("--out", str(tmp_path / "ff.npy"), "--shading", "flat_face")
    assert proc.returncode == 2 and "mesh.normal_map: the \"flat_face\" scheme has no tangent frame" in proc.stderr
    assert not (tmp_path / "ff.npy").exists()
