"""The Blender export, opened in Blender: what its OBJ importer attaches, and a
Cycles render of the diffuse term against phongfit's.

docs/textures.md ("Importing into Blender") says which Principled BSDF input
each map of `phongfit.io.save_textured` reaches, and that the diffuse colour and
the normal map are exact. This script checks both in Blender itself (the `bpy`
module from PyPI: Blender as a Python package, no GUI):

1. phongfit writes a textured uv_sphere (a smooth `rho_d` texture, a `rho_s`
   and a `shininess` texture, and, unless `--no-normal-map`, a gentle tangent-space
   normal map) with `phongfit.io.save_textured`, and renders its **diffuse term
   only** under one directional light (`components=["diffuse"]`, the Phong scheme).
2. Blender (a second process: `--blender-python`) resets to an empty file,
   imports `mesh.obj` with its default axes, and lists every image node and the
   Principled BSDF input it feeds (through a Normal Map node for `map_Bump`).
   It then follows the recipe of docs/textures.md (normal_map.png and
   shininess.png to Non-Color), sets Specular IOR Level to 0 (this is a check of
   the diffuse term), adds a Sun lamp of Strength pi L_d along phongfit's light
   direction and a camera at phongfit's eye (fovy, aspect), and renders with
   Cycles on the CPU (black world, pixel filter 0.01 px: samples at the pixel
   centre, as phongfit's) to a linear EXR.
3. The two images are compared on the pixels that both cover, 2 pixels inside
   the silhouette, that are lit (above 0.1, and above 0.4, of the brightest
   pixel: near the terminator Cycles' shadow rays leave from the flat triangles
   and its Normal Map node keeps perturbed normals from facing away, so the
   dim pixels differ more).

    python -m venv /tmp/bpyvenv && /tmp/bpyvenv/bin/pip install bpy==5.0.1
    python experiments/blender_check.py --blender-python /tmp/bpyvenv/bin/python
    python experiments/blender_check.py --blender-python /tmp/bpyvenv/bin/python --no-normal-map

Writes experiments/out/blender_check/ (the export, both images, results.json) and
prints the node table and the errors. `bpy` is not a dependency of phongfit: it is
a 300 MB wheel for one Python version (bpy 5.0 needs Python 3.11).
"""

import argparse
import json
import math
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))

# --------------------------------------------------------------------------- Blender side


def _in_blender(job_path: str) -> None:
    import bpy
    import numpy as np
    from mathutils import Vector

    job = json.load(open(job_path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=job["obj"])  # default axes: OBJ -Z forward, +Y up
    obj = next(o for o in bpy.context.scene.objects if o.type == "MESH")
    mat = obj.active_material
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")

    def feeds(node, seen=()):
        out = []
        for link in mat.node_tree.links:
            if link.from_node == node:
                if link.to_node == bsdf:
                    out.append(link.to_socket.name)
                elif link.to_node not in seen:
                    out += [f"{link.to_node.bl_idname}->{s}" for s in feeds(link.to_node, seen + (node,))]
        return out

    images = {}
    for n in nodes:
        if n.type == "TEX_IMAGE" and n.image is not None:
            images[os.path.basename(n.image.filepath)] = {
                "feeds": feeds(n), "colorspace": n.image.colorspace_settings.name,
                "extension": n.extension, "interpolation": n.interpolation}
    inputs = {k: (list(bsdf.inputs[k].default_value) if hasattr(bsdf.inputs[k].default_value, "__len__")
                  else float(bsdf.inputs[k].default_value))
              for k in ("Base Color", "Metallic", "Roughness", "Specular IOR Level", "IOR")}
    normal_nodes = [{"space": n.space, "strength": float(n.inputs["Strength"].default_value), "uv_map": n.uv_map}
                    for n in nodes if n.type == "NORMAL_MAP"]

    # the recipe: data maps are Non-Color
    for n in nodes:
        if n.type == "TEX_IMAGE" and n.image is not None:
            name = os.path.basename(n.image.filepath)
            if name.startswith(("normal_map", "shininess")):
                n.image.colorspace_settings.name = "Non-Color"
    # the diffuse term alone: no specular layer
    for link in list(mat.node_tree.links):
        if link.to_node == bsdf and link.to_socket.name == "Specular IOR Level":
            mat.node_tree.links.remove(link)
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    bsdf.inputs["Coat Weight"].default_value = 0.0
    bsdf.inputs["Sheen Weight"].default_value = 0.0

    def to_blender(p):  # the importer's axis change: (x, y, z) -> (x, -z, y)
        return Vector((p[0], -p[2], p[1]))

    scene = bpy.context.scene
    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "VERTICAL"
    cam_data.angle_y = math.radians(job["fovy"])
    cam_data.clip_start, cam_data.clip_end = job["near"], job["far"]
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    eye, target = to_blender(job["eye"]), to_blender(job["target"])
    cam.location = eye
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = (target - eye).to_track_quat("-Z", "Y")
    scene.camera = cam

    sun_data = bpy.data.lights.new("sun", type="SUN")
    sun_data.energy = math.pi * job["L_d"]
    sun_data.angle = 0.0
    sun_data.color = job["L_d_colour"]
    sun = bpy.data.objects.new("sun", sun_data)
    scene.collection.objects.link(sun)
    sun.rotation_mode = "QUATERNION"
    sun.rotation_quaternion = to_blender(job["direction"]).to_track_quat("-Z", "Y")

    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = job["samples"]
    scene.cycles.use_denoising = False
    scene.cycles.filter_width = 0.01
    scene.cycles.max_bounces = 0  # direct light only (a convex object lights nothing of itself)
    scene.render.film_transparent = True
    scene.render.resolution_x, scene.render.resolution_y = job["width"], job["height"]
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = job["exr"]
    bpy.ops.render.render(write_still=True)

    img = bpy.data.images.load(job["exr"])
    px = np.array(img.pixels[:], dtype=np.float32).reshape(job["height"], job["width"], 4)[::-1]
    np.save(job["npy"], px)
    json.dump({"blender": bpy.app.version_string, "images": images, "principled": inputs,
               "normal_map_nodes": normal_nodes}, open(job["nodes"], "w"), indent=1)


# --------------------------------------------------------------------------- phongfit side


def _scene(normal_map: bool, size: int):
    import numpy as np

    import phongfit as pf

    h, w = 128, 256
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    rho_d = np.stack([0.45 + 0.3 * np.sin(2 * np.pi * u) * np.sin(np.pi * v),
                      0.35 + 0.25 * np.cos(4 * np.pi * u),
                      0.3 + 0.2 * np.sin(3 * np.pi * v)], -1)
    rho_s = (0.3 + 0.2 * u)[..., None]
    gloss = (10.0 + 60.0 * v)[..., None]
    base = pf.default_scene(
        mesh={"builtin": "uv_sphere", "rings": 48, "segments": 96},
        camera={"eye": [0.4, 0.9, 3.2], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40.0,
                "near": 0.1, "far": 20.0, "width": size, "height": size},
        lights=[{"type": "directional", "direction": [-0.5, -0.4, -0.8], "L_a": [0, 0, 0],
                 "L_d": [1.0, 0.9, 0.8], "L_s": [1, 1, 1]}],
        components=["diffuse"],
        material={"rho_a": [0, 0, 0], "rho_d": pf.Texture(rho_d), "rho_s": pf.Texture(rho_s),
                  "shininess": pf.Texture(gloss)},
    )
    if normal_map:
        hb, wb = 64, 128
        vb, ub = np.meshgrid((np.arange(hb) + 0.5) / hb, (np.arange(wb) + 0.5) / wb, indexing="ij")
        nx, ny = 0.25 * np.sin(6 * np.pi * ub), 0.25 * np.sin(4 * np.pi * vb)
        n = np.stack([nx, ny, np.ones_like(nx)], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        m = base.mesh
        base = base.replace(mesh=pf.Mesh(m.positions, m.faces, m.normals, uv=m.uv, normal_map=pf.Texture(n)))
    return base


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--in-blender":
        _in_blender(sys.argv[2])
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blender-python", required=True, help="a Python with bpy (see the module docstring)")
    ap.add_argument("--no-normal-map", action="store_true")
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--out", default=os.path.join(HERE, "out", "blender_check"))
    ap.add_argument("--figure", help="also draw phongfit, Cycles and their relative difference to this PNG")
    args = ap.parse_args()

    import numpy as np

    import phongfit as pf
    import phongfit.io as pio

    tag = "plain" if args.no_normal_map else "normal_map"
    out = os.path.join(os.path.abspath(args.out), tag)
    os.makedirs(out, exist_ok=True)
    scene = _scene(not args.no_normal_map, args.size)
    paths = pio.save_textured(scene, os.path.join(out, "export"), textures="png")
    ours = np.asarray(pf.render(scene, shading="phong"))
    light, cam = scene.to_dict()["lights"][0], scene.to_dict()["camera"]
    d = np.asarray(light["direction"], dtype=float)
    d = d / np.linalg.norm(d)
    L_d = np.asarray(light["L_d"], dtype=float)
    job = {"obj": paths["obj"], "exr": os.path.join(out, "cycles.exr"), "npy": os.path.join(out, "cycles.npy"),
           "nodes": os.path.join(out, "nodes.json"), "eye": cam["eye"], "target": cam["target"], "fovy": cam["fov_y"],
           "near": cam["near"], "far": cam["far"], "width": args.size, "height": args.size,
           "direction": [float(x) for x in d], "L_d": float(L_d.max()),
           "L_d_colour": [float(x) for x in L_d / L_d.max()], "samples": args.samples}
    with open(os.path.join(out, "job.json"), "w") as f:
        json.dump(job, f, indent=1)
    subprocess.run([args.blender_python, os.path.abspath(__file__), "--in-blender", os.path.join(out, "job.json")],
                   check=True, stdout=subprocess.DEVNULL)
    theirs = np.load(job["npy"]).astype(np.float64)
    nodes = json.load(open(job["nodes"]))

    # pixels both cover, 2 px inside the silhouette, away from the terminator
    from scipy.ndimage import binary_erosion

    both = (ours[..., 3] > 0.999) & (theirs[..., 3] > 0.999)
    inside = binary_erosion(both, iterations=2)
    res = {"variant": tag, "size": args.size, "samples": args.samples, **nodes, "errors": {}}
    for floor in (0.1, 0.4):  # the lit pixels: value above this fraction of the image's brightest
        keep = inside & (ours[..., :3].max(-1) > floor * ours[..., :3].max())
        a, b = ours[..., :3][keep], theirs[..., :3][keep]
        rel = np.abs(b - a) / np.maximum(np.abs(a), 1e-6)
        res["errors"][str(floor)] = {
            "pixels": int(keep.sum()), "relative_error_median": float(np.median(rel)),
            "relative_error_p99": float(np.percentile(rel, 99)), "relative_error_max": float(rel.max()),
            "mean_ratio_blender_over_phongfit": float(np.mean(b) / np.mean(a))}
    np.save(os.path.join(out, "phongfit.npy"), ours)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(res, f, indent=1)
    print(f"Blender {nodes['blender']}: the importer attached")
    for name, info in sorted(nodes["images"].items()):
        print(f"  {name:18s} -> {', '.join(info['feeds']) or '(nothing)'}  [{info['colorspace']}, {info['extension']}, {info['interpolation']}]")
    print(f"  Principled defaults: {nodes['principled']}")
    print(f"  Normal Map nodes: {nodes['normal_map_nodes']}")
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rel = np.abs(theirs[..., :3] - ours[..., :3]).max(-1) / np.maximum(ours[..., :3].max(-1), 1e-6)
        rel[~(inside & (ours[..., :3].max(-1) > 0.1 * ours[..., :3].max()))] = np.nan  # the pixels compared
        fig, ax = plt.subplots(1, 3, figsize=(11, 3.6))
        for a_, img, title in ((ax[0], ours, "phongfit (diffuse term)"), (ax[1], theirs, f"Blender {nodes['blender']} Cycles")):
            a_.imshow(np.clip(img[..., :3], 0, 1) ** (1 / 2.2))
            a_.set_title(title)
        im = ax[2].imshow(rel, vmin=0, vmax=0.02, cmap="magma")
        ax[2].set_title("|Cycles - phongfit| / phongfit, lit pixels")
        fig.colorbar(im, ax=ax[2], fraction=0.046)
        for a_ in ax:
            a_.set_axis_off()
        fig.tight_layout()
        fig.savefig(args.figure, dpi=80)
    for floor, e in res["errors"].items():
        print(f"diffuse term, Cycles / phongfit ({tag}, {e['pixels']} pixels above {floor} of the brightest): "
              f"relative error median {e['relative_error_median']:.2e}, p99 {e['relative_error_p99']:.2e}, "
              f"max {e['relative_error_max']:.2e}; mean ratio {e['mean_ratio_blender_over_phongfit']:.4f}")

if __name__ == "__main__":
    main()
