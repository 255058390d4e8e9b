"""No import circles inside phongfit.

The module graph is read from the source with `ast`: every `import` and
`from ... import` statement of every module, at module level or inside a
function or method (a function-level import is a circle deferred, not removed),
except those under `if TYPE_CHECKING:` (never run). An edge goes to the module
named (and to `pkg.name` when `from pkg import name` names a submodule); the
packages above a module are not edges (Python has them in `sys.modules` before
their submodules run). Imports by string (`importlib.import_module`) are not
seen: phongfit's lazy `__init__` is the only user, and it names leaves.
"""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Circles known and owned elsewhere, each a frozenset of modules, with why.
#: An entry only excuses its circle while it is there (no test fails when it goes).
EXPECTED_CIRCLES: dict = {}


def module_files(package_dir: str, package: str) -> dict[str, str]:
    """module name -> file, for every .py file of the package."""
    out = {}
    for folder, dirs, files in os.walk(package_dir):
        dirs[:] = sorted(d for d in dirs if os.path.exists(os.path.join(folder, d, "__init__.py")))
        rel = os.path.relpath(folder, package_dir)
        parts = [package] + ([] if rel == "." else rel.split(os.sep))
        for f in sorted(files):
            if f.endswith(".py"):
                name = ".".join(parts if f == "__init__.py" else [*parts, f[:-3]])
                out[name] = os.path.join(folder, f)
    return out


def _type_checking_blocks(tree) -> set[int]:
    """ids of the statements under `if TYPE_CHECKING:` (or `typing.TYPE_CHECKING`)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def import_graph(package_dir: str, package: str) -> dict[str, set[str]]:
    """module -> the modules of the package that it imports (anywhere in its body)."""
    files = module_files(package_dir, package)
    graph = {}
    for name, path in files.items():
        with open(path, encoding="utf-8") as f:
            tree = ast.parse(f.read(), path)
        is_pkg = path.endswith("__init__.py")
        here = name if is_pkg else name.rpartition(".")[0]
        skip = _type_checking_blocks(tree)
        edges = set()
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
                found = []
                for t in targets:  # `import a.b.c` runs a.b.c (its packages are not edges: see above)
                    found.append(t)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module
                found = [mod] + [f"{mod}.{alias.name}" for alias in node.names if f"{mod}.{alias.name}" in files]
                if not node.module and node.level:  # `from . import x`: x is the module, not the package
                    subs = [f"{mod}.{alias.name}" for alias in node.names]
                    found = subs if all(s in files for s in subs) else found
            else:
                continue
            edges.update(m for m in found if m in files and m != name)
        graph[name] = edges
    return graph


def circles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        # iterative: a deep chain of modules does not hit the recursion limit
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.add(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _show(circle) -> str:
    return " <-> ".join(sorted(circle))


def test_no_import_circles():
    found = circles(import_graph(os.path.join(ROOT, "phongfit"), "phongfit"))
    unexpected = [_show(c) for c in found if c not in EXPECTED_CIRCLES]
    assert unexpected == [], "import circles in phongfit: " + "; ".join(unexpected)


def _package(tmp_path, files: dict[str, str]) -> str:
    root = tmp_path / "planted"
    for rel, text in {"__init__.py": "", **files}.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return str(root)


@pytest.mark.parametrize(
    "files, expected",
    [
        # a function-level import closing the circle, relative and absolute
        ({"a.py": "from . import b\n", "b.py": "def f():\n    from .a import x\n"}, {"planted.a", "planted.b"}),
        ({"a.py": "import planted.b\n", "b.py": "def f():\n    import planted.a\n"}, {"planted.a", "planted.b"}),
        # across subpackages, three long, through `from .. import`
        (
            {"sub/__init__.py": "", "sub/c.py": "from .. import a\n", "a.py": "from .b import y\n",
             "b.py": "class K:\n    def m(self):\n        from .sub.c import z\n"},
            {"planted.a", "planted.b", "planted.sub.c"},
        ),
    ],
    ids=["function-level", "absolute", "three-across-packages"],
)
def test_a_planted_circle_is_found(tmp_path, files, expected):
    found = circles(import_graph(_package(tmp_path, files), "planted"))
    assert found == [frozenset(expected)]


def test_no_circle_is_reported_where_there_is_none(tmp_path):
    files = {
        "a.py": "from . import b\nfrom .sub import c\n",
        "b.py": "import os\nfrom .sub.c import z\n",
        "sub/__init__.py": "from .c import z\n",  # a package importing its own submodule
        "sub/c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..a import x\nz = 1\n",
    }
    assert circles(import_graph(_package(tmp_path, files), "planted")) == []
