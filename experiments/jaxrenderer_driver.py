"""Time jaxrenderer (PyPI jaxrenderer==0.3.2) on the scene of bench_render.py.

Runs in a venv of its own (jax==0.4.13, jaxlib==0.4.13: newer jax lacks an option
jaxrenderer sets at import), so it imports nothing from phongfit: the mesh comes
in as an .npz written by bench_render.py, and the result goes out as one JSON
line on stdout.

The scene is phongfit's as closely as jaxrenderer's API allows: a custom
`Shader` passes world-space position and normal to the fragment stage, which
evaluates the same Phong model (one point light, L_a, L_d, L_s, rho, s) per
pixel, keeps every fragment (no culling), and takes the nearest. The camera is
jaxrenderer's own gluLookAt / gluPerspective / viewport, at the same eye, fov,
near, far and size. What differs: jaxrenderer's rasterizer and depth range (it
tests every pixel against every triangle, row by row), its pixel-centre rule,
and its image layout (width, height); none of that changes the work per frame.

    python jaxrenderer_driver.py MESH.npz --frames 3 [--max-frame-s 60]
"""

import argparse
import json
import resource
import sys
import time
from functools import partial
from typing import NamedTuple

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mesh", help=".npz with positions, normals, faces and the scene's numbers")
    ap.add_argument("--frames", type=int, default=3, help="timed frames after one warm-up frame")
    ap.add_argument("--save", help="write the last frame (top row first, (H, W, 3)) to this .npy")
    ap.add_argument("--max-frame-s", type=float, default=60.0, help="stop after a frame slower than this")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import renderer
    from renderer import Camera
    from renderer.geometry import normalise, to_homogeneous
    from renderer.shader import PerFragment, PerVertex, Shader

    d = np.load(args.mesh)
    width, height = int(d["width"]), int(d["height"])

    class Extra(NamedTuple):
        position: jax.Array  # (V, 3) world
        normal: jax.Array  # (V, 3) world, unit
        light_pos: jax.Array
        L_a: jax.Array
        L_d: jax.Array
        L_s: jax.Array
        rho: jax.Array  # (rho_a, rho_d, rho_s, s)
        eye: jax.Array

    class Varying(NamedTuple):
        p: jax.Array = jnp.zeros(3)
        n: jax.Array = jnp.zeros(3)
        colour: jax.Array = jnp.zeros(3)

    class MixOut(NamedTuple):
        canvas: jax.Array

    class PhongPointShader(Shader):
        @staticmethod
        @partial(jax.jit, inline=True)
        def vertex(gl_VertexID, gl_InstanceID, camera, extra):
            pos = to_homogeneous(extra.position[gl_VertexID])
            return PerVertex(gl_Position=camera.to_clip(pos)), Varying(
                p=extra.position[gl_VertexID], n=extra.normal[gl_VertexID], colour=jnp.zeros(3)
            )

        @staticmethod
        @partial(jax.jit, inline=True)
        def fragment(gl_FragCoord, gl_FrontFacing, gl_PointCoord, varying, extra):
            built_in = Shader.fragment(gl_FragCoord, gl_FrontFacing, gl_PointCoord, varying, extra)[0]
            n = normalise(varying.n)
            l = normalise(varying.p - extra.light_pos)
            r = l - 2 * jnp.dot(n, l) * n
            e = normalise(varying.p - extra.eye)
            cos_d = jnp.maximum(-jnp.dot(n, l), 0.0)
            x_s = jnp.maximum(-jnp.dot(r, e), 0.0)
            spec = jnp.where(x_s > 0, jnp.exp(extra.rho[3] * jnp.log(jnp.where(x_s > 0, x_s, 1.0))), 0.0)
            colour = extra.rho[0] * extra.L_a + extra.rho[1] * extra.L_d * cos_d + extra.rho[2] * extra.L_s * spec
            return (
                PerFragment(keeps=built_in.keeps, use_default_depth=built_in.use_default_depth),
                Varying(p=varying.p, n=varying.n, colour=colour),
            )

        @staticmethod
        @partial(jax.jit, inline=True)
        def mix(gl_FragDepth, keeps, extra):
            out, v = Shader.mix(gl_FragDepth, keeps, extra)
            return out, MixOut(canvas=v.colour)

    def camera_for(eye):
        view = Camera.view_matrix(eye=eye, centre=jnp.asarray(d["target"]), up=jnp.asarray(d["up"]))
        proj = Camera.perspective_projection_matrix(
            fovy=float(d["fov_y"]), aspect=width / height, z_near=float(d["near"]), z_far=float(d["far"])
        )
        viewport = Camera.viewport_matrix(
            lowerbound=jnp.zeros(2, dtype=int), dimension=jnp.array((width, height)), depth=jnp.array(1)
        )
        return Camera.create(view=view, projection=proj, viewport=viewport)

    faces = jnp.asarray(d["faces"], jnp.int32)
    lights = d["light"]  # position, L_a, L_d, L_s as rows

    @jax.jit
    def frame(eye):
        camera = camera_for(eye)
        extra = Extra(
            position=jnp.asarray(d["positions"], jnp.float32),
            normal=jnp.asarray(d["normals"], jnp.float32),
            light_pos=jnp.asarray(lights[0], jnp.float32),
            L_a=jnp.asarray(lights[1], jnp.float32),
            L_d=jnp.asarray(lights[2], jnp.float32),
            L_s=jnp.asarray(lights[3], jnp.float32),
            rho=jnp.asarray(d["rho"], jnp.float32),
            eye=eye,
        )
        buffers = renderer.Renderer.create_buffers(
            width, height, colour_default=jnp.zeros(3, jnp.float32)
        )
        out = renderer.render(camera, PhongPointShader, buffers, faces, extra)
        return out.targets[0]

    eyes = np.asarray(d["eyes"], np.float32)  # (frames + 1, 3): warm-up, then one per frame
    t0 = time.perf_counter()
    img = np.asarray(frame(jnp.asarray(eyes[0])))
    first = time.perf_counter() - t0
    times = []
    for i in range(min(args.frames, len(eyes) - 1)):
        t0 = time.perf_counter()
        img = np.asarray(frame(jnp.asarray(eyes[i + 1])))
        times.append(time.perf_counter() - t0)
        if times[-1] > args.max_frame_s:
            break
    if args.save:
        np.save(args.save, np.flipud(np.transpose(img, (1, 0, 2))))  # (W, H, 3) bottom-up -> (H, W, 3) top-down
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    covered = float(np.mean(np.any(img > 0, -1)))
    json.dump(
        {
            "first_call_s": first,
            "frame_s": times,
            "median_ms": 1e3 * float(np.median(times)) if times else None,
            "compile_s": first - float(np.median(times)) if times else None,
            "peak_rss_mb": rss_mb,
            "coverage": covered,
            "jax": jax.__version__,
            "image_layout": list(img.shape),
        },
        sys.stdout,
    )
    print()


if __name__ == "__main__":
    main()
