"""The one base of the errors phongfit raises for bad input, and the scene's own.

Every error phongfit raises because it refuses an input (a scene, a file, an
option, a job, a missing optional dependency, a backend that cannot run here)
is a `PhongfitError`, and also keeps the builtin class it always had
(`ValueError`, `ImportError` or `RuntimeError`), so `except ValueError:` still
works and `except pf.PhongfitError:` catches them all. This module imports
nothing, so that any module of phongfit can raise these without an import
circle.
"""


class PhongfitError(Exception):
    """phongfit refused an input, or cannot run what was asked here; the message
    is one line (and names the field, file or option).

    Every phongfit error derives from it and from the builtin class it always had:

    | error | builtin side | raised for |
    |-------|--------------|------------|
    | `phongfit.SceneError` | `ValueError` | a scene (file, dict or option) |
    | `phongfit.ImageError` | `ValueError` | an image file that cannot be read or written |
    | `phongfit.io.MeshFileError` | `ValueError` | a mesh file |
    | `phongfit.io.ExportError` | `ValueError` | a scene that `save_textured` cannot export |
    | `phongfit.FitError` | `ValueError` | a fit that cannot be set up |
    | `phongfit.DatasetError` | `ValueError` | a dataset folder |
    | `phongfit.batch.JobFileError`, `JobError` | `ValueError` | a job file, one job |
    | `phongfit.batch.ResultsFileError` | `ValueError` | a results file |
    | `phongfit.batch.ExecutorError` | `RuntimeError` | an executor that cannot go on |
    | `phongfit.gl.GLUnavailable` | `RuntimeError` | no OpenGL 3.3 context here |
    | `phongfit.mitsuba.MitsubaUnavailable` | `RuntimeError` | Mitsuba cannot run here |
    | `MissingExtra` (`phongfit._optional`) | `ImportError` | an optional dependency not installed |
    | `InputFileError` (`phongfit._files`) | `ValueError` | an input path that is not a readable file |
    """


class SceneError(PhongfitError, ValueError):
    """A scene (file, dict or option) is invalid; the message names the field."""


__all__ = ["PhongfitError", "SceneError"]
