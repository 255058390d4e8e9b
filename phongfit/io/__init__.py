"""File input and output: images (EXR, PNG, TIFF, JPEG, NPY), normal maps and
masks, and meshes (OBJ, PLY, OFF, STL). Images are top row first here, as in the
public API (`phongfit.render` returns top row first); the flip from OpenGL's
bottom-row-first is done once, in the renderer."""

from ._export import ExportError as ExportError
from ._export import roughness_from_shininess as roughness_from_shininess
from ._export import save_textured as save_textured
from ._export import shininess_from_roughness as shininess_from_roughness
from ._image import ImageError as ImageError
from ._image import load_image as load_image
from ._image import load_mask as load_mask
from ._image import load_normal_map as load_normal_map
from ._image import save_image as save_image
from ._mesh import MeshFileError as MeshFileError
from ._mesh import load_mesh_file as load_mesh_file
