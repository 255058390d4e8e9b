"""The documentation site: every public name has an API entry in docs/api/, and
the tutorials' code blocks run.

To document a new public name, add a `::: module.name` line to the page of
docs/api/ where it belongs (a name re-exported from two modules needs one entry,
under either). A new public module goes into MODULES below and gets a page in
docs/api/ and in mkdocs.yml's nav. `make test` also builds the site with
`mkdocs build --strict`, which resolves every entry and link.

Entries name public paths (`::: phongfit.render`), so moving code between
private modules changes nothing here. A subpackage named like a public name
(phongfit/fit/ beside the function `phongfit.fit`) makes `::: phongfit.fit`
show the package: the test then reports `phongfit.fit` as missing.
"""

import importlib
import inspect
import os
import pkgutil
import re

import pytest

import phongfit

pytest_plugins = ["pytester"]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(ROOT, "docs")

#: The modules whose public names need an entry: `__all__` where a module has
#: one, else every attribute not starting with "_" that is not a module and was
#: not imported from outside phongfit.
MODULES = [
    "phongfit",
    "phongfit.fit",
    "phongfit.batch",
    "phongfit.io",
    "phongfit.datasets",
    "phongfit.photometric",
    "phongfit.gl",
    "phongfit.mitsuba",
    "phongfit.testing",
    "_phongfit_pytestplugin",
]

#: The tutorials whose code runs here (docs/tutorials/NAME.md), with their marks.
TUTORIALS = {
    "seed_figures": [pytest.mark.slow],
    "fit_mitsuba": [pytest.mark.mitsuba, pytest.mark.slow],
    "gradient_check": [pytest.mark.slow],
    "photographs": [pytest.mark.slow],
}



def public_names(module) -> list[str]:
    if hasattr(module, "__all__"):
        return list(module.__all__)
    names = []
    for name, value in vars(module).items():
        if name.startswith("_") or inspect.ismodule(value):
            continue
        origin = getattr(value, "__module__", None) or module.__name__
        if origin.split(".")[0] in ("phongfit", "_phongfit_pytestplugin"):
            names.append(name)
    return names


def api_entries() -> dict[str, str]:
    """`::: path` entry -> the docs/api page that holds it."""
    entries = {}
    for page in sorted(os.listdir(os.path.join(DOCS, "api"))):
        if page.endswith(".md"):
            with open(os.path.join(DOCS, "api", page), encoding="utf-8") as f:
                for path in re.findall(r"^::: *([\w.]+)\s*$", f.read(), re.M):
                    entries[path] = f"docs/api/{page}"
    return entries


def resolve(path: str):
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(path)


def test_every_public_name_has_an_api_entry():
    resolved = {}
    for path in api_entries():
        try:
            resolved[path] = resolve(path)
        except (ImportError, AttributeError):
            continue  # test_every_api_entry_exists reports it
    documented = {id(obj) for obj in resolved.values() if inspect.isclass(obj) or inspect.isroutine(obj)}
    missing = []
    for modname in MODULES:
        module = importlib.import_module(modname)
        for name in public_names(module):
            obj = getattr(module, name)
            path = f"{modname}.{name}"
            # By path, the entry must show this object: `::: phongfit.fit` shows
            # the subpackage phongfit/fit/ if there is one, not the function.
            if (path in resolved and resolved[path] is obj) or (
                (inspect.isclass(obj) or inspect.isroutine(obj)) and id(obj) in documented
            ):
                continue
            missing.append(path)
    assert not missing, (
        "public names without an API entry (add a `::: name` line to a page of docs/api/): " + ", ".join(missing)
    )


def test_every_api_entry_exists():
    bad = []
    for path, page in api_entries().items():
        try:
            resolve(path)
        except (ImportError, AttributeError):
            bad.append(f"{page}: ::: {path}")
    assert not bad, "API entries that name nothing: " + "; ".join(bad)


def test_every_public_subpackage_is_listed():
    """A new public subpackage of phongfit (phongfit/NAME/ without a leading
    underscore) needs a place in MODULES and an API page."""
    unlisted = [
        f"phongfit.{info.name}"
        for info in pkgutil.iter_modules(phongfit.__path__)
        if info.ispkg and not info.name.startswith("_") and f"phongfit.{info.name}" not in MODULES
    ]
    assert not unlisted, f"public subpackages missing from MODULES in tests/test_docs.py: {unlisted}"


# -- the site's nav and its strict build --------------------------------------------


def _config() -> dict:
    import yaml

    with open(os.path.join(ROOT, "mkdocs.yml"), encoding="utf-8") as f:
        return yaml.safe_load(f)


def nav_pages(nav) -> list[str]:
    """The pages (paths relative to docs/) that mkdocs.yml's nav lists, in order."""
    if isinstance(nav, str):
        return [nav]
    if isinstance(nav, dict):
        return [p for v in nav.values() for p in nav_pages(v)]
    return [p for item in nav for p in nav_pages(item)]


def _without(nav, page):
    """The nav with `page` left out (and any section it leaves empty)."""
    if isinstance(nav, list):
        kept = [_without(item, page) for item in nav]
        return [item for item in kept if item not in (None, [], {})]
    if isinstance(nav, dict):
        kept = {k: _without(v, page) for k, v in nav.items()}
        return {k: v for k, v in kept.items() if v not in (None, [], {})} or None
    return None if nav == page else nav


def _make_test_docs_command() -> list[str]:
    """`make test`'s `mkdocs build ...` line of the Makefile, as argv (without
    its --site-dir)."""
    with open(os.path.join(ROOT, "Makefile"), encoding="utf-8") as f:
        lines = [line.split() for line in f if re.match(r"\s+\S*mkdocs build\b", line)]
    assert len(lines) == 1, "expected one `mkdocs build` line in the Makefile"
    argv = lines[0][1:]
    if "--site-dir" in argv:
        i = argv.index("--site-dir")
        del argv[i : i + 2]
    return argv


def test_every_docs_page_is_in_the_nav():
    pages = sorted(
        os.path.relpath(os.path.join(folder, f), DOCS).replace(os.sep, "/")
        for folder, _, files in os.walk(DOCS)
        for f in files
        if f.endswith(".md")
    )
    listed = nav_pages(_config()["nav"])
    assert sorted(set(listed)) == sorted(listed), "a page is listed twice in mkdocs.yml's nav"
    assert [p for p in pages if p not in listed] == [], "docs pages missing from mkdocs.yml's nav"
    assert [p for p in listed if p not in pages] == [], "mkdocs.yml's nav lists pages that do not exist"


def test_make_test_docs_build_fails_on_a_page_missing_from_the_nav(tmp_path):
    """`make test`'s own docs build (the Makefile's flags: --strict, and no
    --quiet, which hid the warnings that --strict counts) fails when a page is
    left out of the nav. The site is the real one (docs/ and the API pages);
    only the nav lacks docs/stability.md."""
    import subprocess
    import sys

    import yaml

    argv = _make_test_docs_command()
    assert argv[:2] == ["build", "--strict"] and "--quiet" not in argv and "-q" not in argv, argv
    config = _config()
    assert "stability.md" in nav_pages(config["nav"])
    config["nav"] = _without(config["nav"], "stability.md")
    assert "stability.md" not in nav_pages(config["nav"])
    config["docs_dir"] = DOCS
    config.pop("watch", None)
    config["plugins"][[i for i, p in enumerate(config["plugins"]) if "mkdocstrings" in str(p)][0]][
        "mkdocstrings"]["handlers"]["python"]["paths"] = [ROOT]
    path = tmp_path / "mkdocs.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", *argv, "-f", str(path), "--site-dir", str(tmp_path / "site")],
        capture_output=True, text=True, env=env, timeout=300,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode != 0, log
    assert re.search(r"not included in the \"nav\" configuration:\s*- stability\.md\s", log), log
    assert "Aborted with 1 warnings in strict mode" in log, log  # that one, nothing else


# -- the tutorials ---------------------------------------------------------------

FENCE = re.compile(r"^```(\w+)([^\n]*)\n(.*?)^```\s*$", re.M | re.S)


def python_blocks(text: str) -> list[tuple[int, str, str | None]]:
    """(first line number, source, title) of each ```python block, in order."""
    blocks = []
    for m in FENCE.finditer(text):
        if m.group(1) != "python":
            continue
        title = re.search(r'title="([^"]+)"', m.group(2))
        line = text.count("\n", 0, m.start(3)) + 1
        blocks.append((line, m.group(3), title.group(1) if title else None))
    return blocks


def test_every_tutorial_runs_here():
    pages = {f[:-3] for f in os.listdir(os.path.join(DOCS, "tutorials")) if f.endswith(".md")}
    assert pages == set(TUTORIALS), "docs/tutorials/ and TUTORIALS in tests/test_docs.py differ"


@pytest.mark.parametrize("name", [pytest.param(n, marks=m) for n, m in TUTORIALS.items()])
def test_tutorial(name, request, tmp_path, monkeypatch):
    """Runs the page's ```python blocks in order in one namespace, in a fresh
    folder; blocks titled like a file (title="test_x.py") are also written out
    and run by pytest, as the user would."""
    if any(m.name == "mitsuba" for m in request.node.iter_markers()):
        request.getfixturevalue("mitsuba_available")
    if name == "photographs":  # skipped without the data
        monkeypatch.setenv("PHONGFIT_DILIGENT", request.getfixturevalue("diligent_folder"))
    path = os.path.join(DOCS, "tutorials", name + ".md")
    with open(path, encoding="utf-8") as f:
        blocks = python_blocks(f.read())
    assert blocks, f"{path}: no ```python blocks"
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": f"tutorial_{name}"}
    ran = 0
    for line, source, _ in blocks:
        exec(compile("\n" * (line - 1) + source, path, "exec"), namespace)
        ran += 1
    assert ran == len(blocks)

    files = {title: source for _, source, title in blocks if title and title.endswith(".py")}
    if files:
        # Only now: pytester restores sys.modules when the test ends, and must not
        # drop what the page imported (a second import of Mitsuba's extension
        # modules in this process crashes it).
        pytester = request.getfixturevalue("pytester")
        for title, source in files.items():
            pytester.path.joinpath(title).write_text(source, encoding="utf-8")
        result = pytester.runpytest_inprocess("-p", "no:cacheprovider", *sorted(t for t in files if t.startswith("test_")))
        outcomes = result.parseoutcomes()
        assert result.ret == 0 and outcomes.get("passed", 0) >= 1, result.stdout.str()
        assert not set(outcomes) - {"passed", "warnings"}, result.stdout.str()  # nothing skipped
