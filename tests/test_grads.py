"""Gradients: finite differences (check_grads, float64, forward and reverse) in the
three schemes, and no NaN or inf in any value or gradient at the extreme cases,
in float32 and float64."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import phongfit as pf
from phongfit._numerics import safe_normalize, safe_pow

SIZE = 14


def small_scene(**changes):
    d = dict(
        mesh={"builtin": "icosphere", "subdivisions": 1},
        camera={"eye": [0.3, 0.4, 3.5], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 45.0, "near": 0.1, "far": 20.0, "width": SIZE, "height": SIZE},
        lights=[
            {"type": "point", "position": [1.5, 1.0, 2.5], "L_a": [0.2, 0.2, 0.3], "L_d": [0.6, 0.5, 0.9], "L_s": [0.7, 0.6, 0.9], "attenuation": [1.0, 0.1, 0.02]},
            {"type": "directional", "direction": [-0.5, -0.2, -1.0], "L_a": [0.05, 0.0, 0.0], "L_d": [0.2, 0.3, 0.1], "L_s": [0.4, 0.4, 0.4]},
        ],
        material={"rho_a": 0.4, "rho_d": [0.8, 0.6, 0.5], "rho_s": 0.7, "shininess": 6.0},
    )
    d.update(changes)
    return pf.default_scene(**d)


WEIGHTS = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (SIZE, SIZE, 4)))

# name -> (getter for eqx.tree_at, the camera is traced)
PARAMS = {
    "rho_a": (lambda s: s.material.rho_a, False),
    "rho_d": (lambda s: s.material.rho_d, False),
    "rho_s": (lambda s: s.material.rho_s, False),
    "shininess": (lambda s: s.material.shininess, False),
    "L_a": (lambda s: s.lights[0].L_a, False),
    "L_d": (lambda s: s.lights[0].L_d, False),
    "L_s": (lambda s: s.lights[1].L_s, False),
    "light_position": (lambda s: s.lights[0].position, False),
    "light_direction": (lambda s: s.lights[1].direction, False),
    "eye": (lambda s: s.camera.eye, True),
}


def loss_fn(scene, names, shading, dtype=None):
    """A scalar function of the parameters `names` (a tuple), and their values."""
    scene = pf.to_jax(scene, dtype)
    getters = [PARAMS[n][0] for n in names]

    def f(*xs):
        sc = scene
        for get, x in zip(getters, xs):
            sc = eqx.tree_at(get, sc, x)
        img = pf.render(sc, shading=shading)
        return jnp.sum(img * WEIGHTS.astype(img.dtype))

    return f, tuple(get(scene) for get in getters)


@pytest.mark.parametrize("shading", ["gouraud", "phong", "flat"])
def test_check_grads(shading):
    """All parameters at once: check_grads compares forward- and reverse-mode
    derivatives against central differences along random directions."""
    scene = small_scene()
    names = tuple(PARAMS)
    f, x0 = loss_fn(scene, names, shading)
    check_grads(f, x0, order=1, modes=("fwd", "rev"), eps=1e-5, atol=1e-6, rtol=1e-5)
    grads = jax.grad(f, argnums=tuple(range(len(names))))(*x0)
    for name, g in zip(names, grads):
        g = np.asarray(g)
        assert np.all(np.isfinite(g)), name
        assert np.any(g != 0), f"{name}: zero gradient"


@pytest.mark.parametrize("name", ["rho_s", "shininess", "light_position", "eye"])
def test_check_grads_one_parameter(name):
    """Each of the stiffer parameters alone (a joint check could hide one)."""
    scene = small_scene()
    f, x0 = loss_fn(scene, (name,), "phong")
    check_grads(f, x0, order=1, modes=("fwd", "rev"), eps=1e-5, atol=1e-6, rtol=1e-5)


def test_safe_pow_and_normalize_at_zero():
    for s in [1e-3, 0.5, 1.0, 10.0, 1e5]:
        v, (dx, ds) = jax.value_and_grad(lambda x, s: safe_pow(x, s), argnums=(0, 1))(0.0, s)
        assert v == 0 and dx == 0 and ds == 0
        v, (dx, ds) = jax.value_and_grad(lambda x, s: safe_pow(x, s), argnums=(0, 1))(0.25, s)
        assert np.isclose(v, 0.25**s) and np.isclose(dx, s * 0.25 ** (s - 1)) and np.isclose(ds, np.log(0.25) * 0.25**s)
    n, jac = safe_normalize(jnp.zeros(3)), jax.jacfwd(safe_normalize)(jnp.zeros(3))
    assert np.all(n == 0) and np.all(jac == 0)
    np.testing.assert_allclose(safe_normalize(jnp.array([3.0, 0, 4])), [0.6, 0, 0.8])


def _extreme_scenes():
    base = small_scene()
    yield "s=1e-3", base.replace(material={"shininess": 1e-3})
    yield "s=1e5", base.replace(material={"shininess": 1e5})
    # A light direction grazing the whole sphere's terminator, and a point light
    # exactly on a vertex of the mesh (d = 0 there).
    yield "grazing", base.replace(lights=[{"type": "directional", "direction": [1.0, 0.0, 0.0], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}])
    v0 = base.mesh.positions[0].tolist()
    yield "light_on_surface", base.replace(lights=[{"type": "point", "position": v0, "L_d": [1, 1, 1], "L_s": [1, 1, 1], "attenuation": [0.0, 0.0, 1.0]}])
    # Zero-length normals at some vertices, and zero-area triangles.
    n = base.mesh.normals.copy()
    n[::3] = 0
    p = base.mesh.positions.copy()
    f = base.mesh.faces.copy()
    f[::5, 2] = f[::5, 1]  # degenerate: two equal corners
    yield "zero_normals_and_areas", base.replace(mesh=pf.Mesh(p, f, n))
    # Eye looking along a face (r.e = 0 on it) and the light at the eye.
    yield "light_at_eye", base.replace(lights=[{"type": "point", "position": [0.3, 0.4, 3.5], "L_d": [1, 1, 1], "L_s": [1, 1, 1]}])


EXTREMES = list(_extreme_scenes())


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("case", EXTREMES, ids=[c[0] for c in EXTREMES])
def test_no_nan_at_extremes(case, dtype):
    _, scene = case
    names = ("rho_a", "rho_d", "rho_s", "shininess", "eye")
    if isinstance(scene.lights[0], pf.PointLight):
        names = names + ("light_position",)
    for shading in ("gouraud", "phong", "flat"):
        img = pf.render(scene, shading=shading, dtype=dtype)
        assert img.dtype == dtype
        assert np.all(np.isfinite(np.asarray(img))), shading
        f, x0 = loss_fn(scene, names, shading, dtype=dtype)
        grads = jax.grad(f, argnums=tuple(range(len(names))))(*x0)
        for name, g in zip(names, grads):
            assert g.dtype == dtype
            assert np.all(np.isfinite(np.asarray(g))), (shading, name, g)
        t = jax.jvp(f, x0, tuple(jnp.ones_like(x) for x in x0))[1]
        assert np.isfinite(float(t)), shading


@pytest.mark.parametrize("s", [1e-3, 1e-1, 1.0, 1e2, 1e4, 1e5])
def test_shininess_gradient_finite_over_range(s):
    scene = small_scene(material={"rho_a": 0.4, "rho_d": 0.5, "rho_s": 0.7, "shininess": s})
    for dtype in (jnp.float32, jnp.float64):
        f, (x0,) = loss_fn(scene, ("shininess",), "phong", dtype=dtype)
        log_f = lambda u, f=f: f(jnp.exp(u))  # noqa: E731  (the fitter's parametrisation)
        g = jax.grad(log_f)(jnp.log(x0))
        assert np.isfinite(float(g))
