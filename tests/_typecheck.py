"""The test suite's type check (jaxtyping's import hook with beartype on the
phongfit package, `--jaxtyping-packages` in pyproject.toml) as tests meet it.

A test that passes an argument against a public annotation on purpose, to see
the library's own one-line error (what a user's unchecked code gets), makes the
call `annotations_unchecked()`; `refused_by_annotation` tells such a refusal at
the call into phongfit from a violation inside it.
"""

import contextlib
import os
import traceback


def refused_by_annotation(err: BaseException) -> bool:
    """Whether `err` is the test suite's type check (jaxtyping's import hook, see
    pyproject.toml) refusing an argument at the call into phongfit: a
    `TypeCheckError` with no phongfit frame in its traceback. One raised inside
    phongfit (a frame there) is a violation of phongfit's own annotations."""
    if type(err).__name__ != "TypeCheckError" or type(err).__module__.split(".")[0] != "jaxtyping":
        return False
    import phongfit

    package = os.path.dirname(os.path.abspath(phongfit.__file__)) + os.sep
    return not any(os.path.abspath(f.filename).startswith(package) for f in traceback.extract_tb(err.__traceback__))


@contextlib.contextmanager
def annotations_unchecked():
    """Calls into phongfit as a user's are, without the test suite's type check."""
    import jaxtyping

    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)
