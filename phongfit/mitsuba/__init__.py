"""The Mitsuba 3 bridge: reference renders of phongfit scenes, the contract's Phong
model as a Mitsuba BSDF (`gl_phong`), and physically based targets.

Importing this package does not import Mitsuba; `require_mitsuba()` does (and
every function here calls it).
"""

from ._bridge import (
    PBR_DEFAULTS as PBR_DEFAULTS,
    parse_bsdf_option as parse_bsdf_option,
    render_mitsuba as render_mitsuba,
    to_mitsuba_dict as to_mitsuba_dict,
    world_mesh as world_mesh,
)
from ._env import (
    VARIANT as VARIANT,
    MitsubaUnavailable as MitsubaUnavailable,
    find_libllvm as find_libllvm,
    require_mitsuba as require_mitsuba,
)
