"""File input and output: images (EXR, PNG, JPEG, NPY) and meshes. The one place
where images are flipped between OpenGL's bottom-row-first and top-row-first."""
