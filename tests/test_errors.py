"""One base for every error phongfit raises: `except pf.PhongfitError` catches
"phongfit refused this input", and each error keeps the builtin class it always
had, so `except ValueError` (or `ImportError`, `RuntimeError`) still works.

The classes are found by walking the package, so a new error class that forgets
the base (or its builtin side) fails here."""

import importlib
import inspect
import pkgutil

import pytest

import phongfit as pf

#: Each error phongfit had when the base came (by class name: it may move between
#: modules) -> the builtin class it always had, and keeps.
BUILTIN_SIDE = {
    "SceneError": ValueError,
    "InputFileError": ValueError,
    "MissingExtra": ImportError,
    "InputError": ValueError,
    "NotBuilt": RuntimeError,
    "ImageError": ValueError,
    "MeshFileError": ValueError,
    "FitError": ValueError,
    "DatasetError": ValueError,
    "JobFileError": ValueError,
    "JobError": ValueError,
    "ResultsFileError": ValueError,
    "ExecutorError": RuntimeError,
    "GLUnavailable": RuntimeError,
    "MitsubaUnavailable": RuntimeError,
}


def error_classes(package) -> dict[str, type]:
    """Every exception class defined in `package` and its modules (imported
    here), by class name (two classes of one name would be an error), leaving
    out private ones (`_Name`: raised and caught inside one module), warning
    categories (`phongfit.batch.WorkersWarning`: a `Warning` says the run went on)
    and those that are not an `Exception`
    (`phongfit._signals.Interrupted` is a `KeyboardInterrupt` on purpose:
    `except Exception` must not catch an interrupt)."""
    modules = [package] + [
        importlib.import_module(info.name)
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
        if not info.name.endswith("__main__")
    ]
    found = {}
    for module in modules:
        for name, obj in vars(module).items():
            if (
                inspect.isclass(obj)
                and issubclass(obj, Exception)
                and not issubclass(obj, Warning)
                and (obj.__module__ + ".").startswith(package.__name__ + ".")
                and not name.startswith("_")
            ):
                found.setdefault(obj.__qualname__, set()).add(obj)
    assert all(len(v) == 1 for v in found.values()), {k: v for k, v in found.items() if len(v) > 1}
    return {k: v.pop() for k, v in found.items()}


#: The builtin classes an error may keep (a new error derives from one of them).
BUILTINS = (ValueError, TypeError, LookupError, ImportError, RuntimeError, OSError)


def test_every_error_derives_from_phongfit_error_and_keeps_its_builtin_side():
    found = error_classes(pf)
    assert found.pop("PhongfitError") is pf.PhongfitError
    gone = sorted(set(BUILTIN_SIDE) - set(found))
    assert gone == [], f"errors listed in BUILTIN_SIDE that phongfit no longer defines: {gone}"
    wrong = []
    for name, cls in sorted(found.items()):
        side = BUILTIN_SIDE.get(name, BUILTINS)  # a new error: any builtin side, but one
        if not (issubclass(cls, pf.PhongfitError) and issubclass(cls, side)):
            wrong.append(f"{cls.__module__}.{name}")
    assert wrong == [], f"not a PhongfitError keeping its builtin side ({', '.join(c.__name__ for c in BUILTINS)}): {wrong}"


def test_phongfit_error_is_public_and_plain():
    assert "PhongfitError" in pf.__all__
    assert pf.PhongfitError.__mro__ == (pf.PhongfitError, Exception, BaseException, object)
    assert issubclass(pf.SceneError, pf.PhongfitError) and issubclass(pf.SceneError, ValueError)
    for cls in (pf.FitError, pf.ImageError, pf.DatasetError):
        assert issubclass(cls, pf.PhongfitError) and issubclass(cls, ValueError)


def test_the_walk_finds_a_class_that_forgets_the_base(tmp_path, monkeypatch):
    """The check can fail: a planted package whose error derives from ValueError
    only is found, and is not a PhongfitError."""
    pkg = tmp_path / "planted"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "_sub.py").write_text("class OopsError(ValueError):\n    pass\n\nclass _Private(Exception):\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    found = error_classes(importlib.import_module("planted"))
    assert list(found) == ["OopsError"]
    assert not issubclass(found["OopsError"], pf.PhongfitError)


def _interpolate(mode):
    import jax.numpy as jnp

    pos_clip = jnp.array([[-1.0, -1, 0, 1], [1, -1, 0, 1], [0, 1, 0, 1]])
    faces = jnp.array([[0, 1, 2]], jnp.int32)
    return pf.interpolate(jnp.zeros((3, 3)), pf.rasterize(pos_clip, faces, (4, 4)), faces, mode=mode)


@pytest.mark.parametrize(
    "call",
    [
        lambda: pf.default_scene(shading="toon"),
        lambda: pf.load_scene("/nonexistent/scene.json"),
        lambda: pf.load_image("/nonexistent/image.png"),
        lambda: _interpolate(mode="sideways"),
    ],
    ids=["scene", "scene-file", "image-file", "interpolate-mode"],
)
def test_one_except_catches_refused_input(call):
    with pytest.raises(pf.PhongfitError) as info:
        call()
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


def test_a_new_error_without_the_base_or_a_builtin_side_fails(tmp_path, monkeypatch):
    """What the walk reports for a new class: the base is needed, and a builtin side."""
    pkg = tmp_path / "planted2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "import phongfit as pf\n"
        "class GoodError(pf.SceneError):\n    pass\n"
        "class NoBaseError(ValueError):\n    pass\n"
        "class NoSideError(pf.PhongfitError):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    found = error_classes(importlib.import_module("planted2"))
    ok = {name for name, cls in found.items() if issubclass(cls, pf.PhongfitError) and issubclass(cls, BUILTINS)}
    assert set(found) == {"GoodError", "NoBaseError", "NoSideError"} and ok == {"GoodError"}
