"""The Mitsuba 3 bridge: reference renders of phongfit scenes, the contract's Phong
model as a Mitsuba BSDF (`gl_phong`), and physically based targets.

Importing this package does not import Mitsuba; `require_mitsuba()` does (and
every function here calls it).
"""

from ._bridge import PBR_DEFAULTS as PBR_DEFAULTS
from ._bridge import parse_bsdf_option as parse_bsdf_option
from ._bridge import render_mitsuba as render_mitsuba
from ._bridge import texture_dict as texture_dict
from ._bridge import to_mitsuba_dict as to_mitsuba_dict
from ._bridge import world_mesh as world_mesh
from ._env import VARIANT as VARIANT
from ._env import MitsubaUnavailable as MitsubaUnavailable
from ._env import find_libllvm as find_libllvm
from ._env import require_mitsuba as require_mitsuba
from ._read import texture_from_mitsuba as texture_from_mitsuba
