"""A tiny scene to build test cases from (the `phongfit_scene` fixture), and the
normals of a sphere for normal-map and photometric cases."""

from .._scene_io import Scene
from ..gl._parity import sphere_normals as sphere_normals

#: The scene dict of `small_scene()`: an icosphere with 42 vertices and 80
#: triangles covering 152 of the 256 pixels of a 16x16 image, one attenuated
#: point light, an RGB diffuse colour (so the channels differ), Phong shading.
SMALL_SCENE = {
    "mesh": {"builtin": "icosphere", "subdivisions": 1},
    "camera": {
        "eye": [0.3, 0.4, 3.5],
        "target": [0, 0, 0],
        "up": [0, 1, 0],
        "fov_y": 36.0,
        "near": 0.1,
        "far": 20.0,
        "width": 16,
        "height": 16,
    },
    "lights": [
        {
            "type": "point",
            "position": [1.5, 1.0, 2.5],
            "L_a": [0.2, 0.2, 0.3],
            "L_d": [0.6, 0.5, 0.9],
            "L_s": [0.7, 0.6, 0.9],
            "attenuation": [1.0, 0.1, 0.02],
        }
    ],
    "material": {"rho_a": 0.4, "rho_d": [0.8, 0.6, 0.5], "rho_s": 0.7, "shininess": 6.0},
    "shading": "phong",
}


def small_scene(**changes) -> Scene:
    """A small scene for tests: `SMALL_SCENE` with some scene-file keys changed.

    **Arguments:**

    - `**changes`: scene-file keys, as for `Scene.replace`: `camera` and
      `material` are merged one level deep (`small_scene(camera={"width": 32})`
      keeps the eye), any other key replaces the default (`lights=[...]`,
      `mesh={"builtin": "torus"}`, `shading="flat"`).

    **Returns:** a validated `Scene`. A bad change raises `SceneError` naming the
    field, as a scene file would.
    """
    scene = Scene.from_dict(SMALL_SCENE)
    return scene.replace(**changes) if changes else scene
