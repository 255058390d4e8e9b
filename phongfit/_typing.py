"""Array types for phongfit's annotations (jaxtyping shapes and dtypes).

A scene's leaves are numpy arrays on the host (`load_scene`, `Mesh(...)`), JAX
arrays once on the device (`to_jax`), and tracers under `jit` / `grad` (tracers
are `jax.Array`s): `Float[Leaf, "3"]` takes all three. Functions that only ever
see JAX values keep `jaxtyping.Array`. The test suite checks every annotation at
run time (jaxtyping's import hook with beartype, see pyproject.toml).
"""

from typing import TypeAlias

import numpy as np
from jaxtyping import Array, Bool, Float, Real

#: A JAX array, a tracer or a numpy array.
Leaf: TypeAlias = Array | np.ndarray

#: A material coefficient rho: a scalar or an RGB triple, each rho on its own.
Coefficient: TypeAlias = Float[Leaf, ""] | Float[Leaf, "3"]

#: A material coefficient that may also be a map over a normal map's pixels
#: (`(H, W)` or `(H, W, 3)`, top row first; docs/conventions.md section 10).
MapCoefficient: TypeAlias = Float[Leaf, ""] | Float[Leaf, "3"] | Float[Leaf, "H W"] | Float[Leaf, "H W 3"]

#: An image: `(H, W, 3)` RGB or `(H, W, 4)` RGBA, top row first.
Image: TypeAlias = Float[Leaf, "H W C"]

#: A fit's target image (`fit` reads integer codes too, as floats).
Target: TypeAlias = Real[Leaf, "H W C"]

#: A pixel mask, `(H, W)` booleans.
Mask: TypeAlias = Bool[Leaf, "H W"]

# In a list (a joint fit), each image has its own size: its dimensions are not
# bound across the list's items.
AnyTarget: TypeAlias = Real[Leaf, "_ _ _"]
AnyMask: TypeAlias = Bool[Leaf, "_ _"]

__all__ = ["AnyMask", "AnyTarget", "Coefficient", "MapCoefficient", "Image", "Leaf", "Mask", "Target"]
