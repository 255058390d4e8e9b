"""The seed report's figures (TP4, illumination models), by both renderers.

The seed's sequence on its blob: Gouraud ambient, diffuse, specular with s = 1,
specular with s = 10, and the sum (rho_a = rho_d = rho_s = 1, L_a = L_d = L_s one
bluish colour); then the sum under Phong shading (a violet light) and under flat
shading (a green light). Each PNG shows the JAX render, the GLSL render and a map
of max_rgb |JAX - GLSL| (log10, from 1e-8 to 1e-2; coverage mismatches in red).
Writes docs/figures/seed_*.png and docs/seed_figures.md.

    .venv/bin/python experiments/seed_figures.py [--size 256] [--out docs]
"""

import argparse
import json
import os
import sys
import time

import numpy as np

BLUISH = [0.12, 0.2, 0.42]
VIOLET = [0.3, 0.12, 0.42]
GREEN = [0.12, 0.4, 0.15]

#: (file stem, title, shading, components, shininess, light colour)
FIGURES = [
    ("seed_gouraud_ambient", "Gouraud, ambient", "gouraud", ("ambient",), 1.0, BLUISH),
    ("seed_gouraud_diffuse", "Gouraud, diffuse", "gouraud", ("diffuse",), 1.0, BLUISH),
    ("seed_gouraud_specular_s1", "Gouraud, specular, s = 1", "gouraud", ("specular",), 1.0, BLUISH),
    ("seed_gouraud_specular_s10", "Gouraud, specular, s = 10", "gouraud", ("specular",), 10.0, BLUISH),
    ("seed_gouraud_sum", "Gouraud, ambient + diffuse + specular (s = 10)", "gouraud", ("ambient", "diffuse", "specular"), 10.0, BLUISH),
    ("seed_phong_sum", "Phong, ambient + diffuse + specular (s = 10), violet", "phong", ("ambient", "diffuse", "specular"), 10.0, VIOLET),
    ("seed_flat_sum", "Flat, ambient + diffuse + specular (s = 10), green", "flat", ("ambient", "diffuse", "specular"), 10.0, GREEN),
]

def seed_scene(size, shininess, colour):
    import phongfit as pf

    light = {"type": "point", "position": [2, 2, 3], "L_a": colour, "L_d": colour, "L_s": colour}
    return pf.default_scene(
        camera={"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "width": size, "height": size},
        lights=[light],
        material={"rho_a": 1.0, "rho_d": 1.0, "rho_s": 1.0, "shininess": shininess},
    )


def _srgb8(rgb):
    import colour

    return (np.clip(colour.cctf_encoding(np.clip(rgb, 0, 1), function="sRGB"), 0, 1) * 255 + 0.5).astype(np.uint8)


def diff_map(img_jax, img_gl, lo=-8.0, hi=-2.0):
    """max_rgb |difference| as an 8-bit RGB image: log10 in [lo, hi] through viridis,
    0 as black, coverage mismatches (alpha > 0.5 in one only) in red."""
    from matplotlib import colormaps

    d = np.abs(img_jax[..., :3] - img_gl[..., :3]).max(-1)
    t = np.clip((np.log10(np.maximum(d, 1e-30)) - lo) / (hi - lo), 0, 1)
    rgb = (colormaps["viridis"](t)[..., :3] * 255 + 0.5).astype(np.uint8)
    rgb[d == 0] = 0
    rgb[(img_jax[..., 3] > 0.5) != (img_gl[..., 3] > 0.5)] = (255, 0, 0)
    return rgb


def panel(img_jax, img_gl, title):
    from PIL import Image, ImageDraw

    row = np.concatenate([_srgb8(img_jax[..., :3]), _srgb8(img_gl[..., :3]), diff_map(img_jax, img_gl)], 1)
    im = Image.fromarray(row)
    draw = ImageDraw.Draw(im)
    w = img_jax.shape[1]
    for k, text in enumerate(["JAX (pf.render)", "GLSL (llvmpipe)", "|JAX - GLSL|, log10 1e-8..1e-2"]):
        draw.text((k * w + 4, 4), text, fill=(255, 255, 255))
    draw.text((4, img_jax.shape[0] - 14), title, fill=(255, 255, 255))
    return im


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256, help="image width and height (default 256)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs"))
    args = parser.parse_args(argv)

    import jax.numpy as jnp

    import phongfit as pf
    from phongfit.gl import probe_context, render_glsl
    from phongfit.gl._parity import compare

    info = probe_context()
    fig_dir = os.path.join(args.out, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    rows = []
    for stem, title, shading, components, s, colour in FIGURES:
        scene = seed_scene(args.size, s, colour)
        t = time.perf_counter()
        img_jax = np.asarray(pf.render(scene, shading=shading, components=components, dtype=jnp.float32))
        img_gl = render_glsl(scene, shading=shading, components=components)
        stats = compare(img_jax, img_gl)
        path = os.path.join(fig_dir, stem + ".png")
        panel(img_jax, img_gl, title).save(path, optimize=True)
        kb = os.path.getsize(path) / 1024
        rows.append((stem, title, stats, kb))
        print(
            f"{stem}: coverage mismatch {stats['coverage_mismatch']} px, p99.9 {stats['p999']:.2e}, "
            f"max {stats['max']:.2e}, {kb:.0f} KB, {time.perf_counter() - t:.1f} s",
            flush=True,
        )

    scene = seed_scene(args.size, 10.0, BLUISH)
    lines = [
        "# The seed's figures, by both renderers",
        "",
        "The sequence of the seed report (TP4, *Modèles d'illumination*): the blob under",
        "Gouraud shading, term by term, then the sum under Phong and flat shading. Each",
        "figure: the JAX render (`pf.render(scene, dtype=jnp.float32)`), the GLSL render",
        "(`phongfit.gl.render_glsl`, phongfit/shaders/, Mesa llvmpipe), and",
        "max_rgb |JAX - GLSL| on a log10 colour scale from 1e-8 (dark) to 1e-2 (yellow);",
        "exact zeros are black, coverage mismatches would be red. PNGs are sRGB-encoded",
        "(values above 1 clip, as the seed's window did); the numbers are on the linear",
        "float32 images.",
        "",
        f"Scene: `pf.default_scene()` (blob, subdivisions 4, seed 0; {scene.mesh.num_vertices} vertices,",
        f"{scene.mesh.num_faces} triangles), {args.size}x{args.size}, eye (0, 0, 4), one point light at (2, 2, 3),",
        "rho_a = rho_d = rho_s = 1, L_a = L_d = L_s = the row's colour: bluish",
        f"{BLUISH} (Gouraud), violet {VIOLET} (Phong), green {GREEN} (flat).",
        f"GL renderer: {info['renderer']}.",
        "",
        "Coverage mismatch counts pixels (of all of them) where alpha > 0.5 in one image",
        "only; p99.9 and max are of max_rgb |difference| over the common coverage eroded",
        "by one pixel (8-neighbourhood), see [validation.md](validation.md).",
        "",
        "| figure | coverage mismatch (px) | p99.9 | max |",
        "|---|---|---|---|",
    ]
    for _stem, title, stats, _ in rows:
        lines.append(f"| {title} | {stats['coverage_mismatch']} | {stats['p999']:.2e} | {stats['max']:.2e} |")
    lines.append("")
    for stem, title, _stats, _ in rows:
        lines += [f"## {title}", "", f"![{title}](figures/{stem}.png)", ""]
    lines += [
        "Regenerate with:",
        "",
        "    .venv/bin/python experiments/seed_figures.py",
        "",
        f"<!-- generated by experiments/seed_figures.py; {json.dumps({'size': args.size})} -->",
        "",
    ]
    md = os.path.join(args.out, "seed_figures.md")
    tmp = md + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    os.replace(tmp, md)
    print(f"wrote {md} and {len(rows)} PNGs in {fig_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
