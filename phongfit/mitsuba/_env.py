"""Finding a working LLVM for Dr.Jit, importing Mitsuba, choosing the variant.

Dr.Jit's LLVM backend (Mitsuba's `llvm_*` variants) crashes with LLVM 14 and 15
("Cannot select ... fmaximum") and works with LLVM 19. `require_mitsuba` points
`DRJIT_LIBLLVM_PATH` at a working library when the variable is unset, before
mitsuba (and drjit) is first imported: Dr.Jit reads it once, at its first JIT use.
"""

import glob
import os
import re

from .._errors import PhongfitError
from .._optional import require

VARIANT = "llvm_ad_rgb"
_MIN_LLVM = 16  # 14 and 15 fail on fmaximum; 19 is the one tested
_LIBLLVM_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.*",
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/llvm-*/lib/libLLVM.so*",
    "/usr/lib/llvm-*/lib/libLLVM-*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    "/usr/local/opt/llvm/lib/libLLVM.dylib",
)

_state = {"mi": None}


class MitsubaUnavailable(PhongfitError, RuntimeError):
    """Mitsuba is installed but cannot run here (no working LLVM, variant missing)."""


def _llvm_major(path: str) -> int | None:
    name = os.path.basename(path)
    m = re.search(r"libLLVM(?:\.so)?[.-](\d+)", name) or re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm() -> str | None:
    """The newest libLLVM (major >= 16) on this machine, or None."""
    found = []
    for pattern in _LIBLLVM_GLOBS:
        for path in glob.glob(pattern):
            major = _llvm_major(path)
            if major is None and path.endswith(".dylib"):
                major = _MIN_LLVM
            if major is not None and major >= _MIN_LLVM and os.path.isfile(path):
                found.append((major, os.path.realpath(path)))
    return max(found)[1] if found else None


def _set_llvm_path():
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    path = find_libllvm()
    if path is None:
        raise MitsubaUnavailable(
            "Mitsuba's LLVM backend needs libLLVM >= 16 (LLVM 14/15 crash on 'fmaximum'); "
            "install it with: apt-get install libllvm19 (or set DRJIT_LIBLLVM_PATH)"
        )
    os.environ["DRJIT_LIBLLVM_PATH"] = path


def require_mitsuba():
    """Import Mitsuba with the `llvm_ad_rgb` variant and the `gl_phong` BSDF registered.

    Sets `DRJIT_LIBLLVM_PATH` first when it is unset and a working libLLVM exists.
    Raises `MissingExtra` (mitsuba not installed) or `MitsubaUnavailable`, a
    `RuntimeError` (no working
    LLVM, or the variant cannot be set), each with one line.

    **Returns:** the `mitsuba` module.
    """
    if _state["mi"] is not None:
        return _state["mi"]
    _set_llvm_path()
    mi = require("mitsuba")
    try:
        mi.set_variant(VARIANT)
    except Exception as err:  # noqa: BLE001
        raise MitsubaUnavailable(
            f"cannot set Mitsuba variant {VARIANT} ({str(err).splitlines()[0] if str(err) else err}); "
            f"DRJIT_LIBLLVM_PATH={os.environ.get('DRJIT_LIBLLVM_PATH')!r}; try: apt-get install libllvm19"
        ) from None
    from ._bsdf import register_gl_phong

    register_gl_phong(mi)
    _state["mi"] = mi
    return mi
