"""The shape of the library: imports flow one way (no circles), one owner per concept, and each
name is imported from the module that owns it (not through a package's façade or a re-export).

The import graph is read from the source (an AST walk over ``deltasim/``), counting every import:
at module level, inside functions, and under ``TYPE_CHECKING``. A module importing a package's
submodule depends on that submodule; ``from deltasim.robot import folder`` names the submodule
``deltasim.robot.folder``, ``from deltasim.robot import robot_folder`` the package
``deltasim.robot``. A package importing its own parent's ``__init__`` implicitly is not counted
(Python runs a package's ``__init__`` first, whatever imports it).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import deltasim

PACKAGE = Path(deltasim.__file__).resolve().parent


def _module_name(path: Path, root: Path) -> str:
    parts = (root.name, *path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """``{module: modules of the package it imports}`` for every module under `root`."""
    files = {_module_name(p, root): p for p in root.rglob("*.py")}
    top = root.name

    def resolve(name: str) -> str | None:
        while name and name not in files:  # `from a.b import c`: c a module, or a name in a.b
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{parent}.{base}" if base else parent
                targets = [f"{base}.{alias.name}" for alias in node.names]
            else:
                continue
            for target in targets:
                if target == top or target.startswith(top + "."):
                    resolved = resolve(target)
                    if resolved is not None and resolved != module:
                        edges.add(resolved)
        graph[module] = edges
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return circles


def test_the_walk_finds_the_library():
    graph = import_graph()
    assert len(graph) > 60
    assert "deltasim.plant" in graph["deltasim.simulate"]  # a module-level import
    assert "deltasim.logs.reader" in graph["deltasim.runfiles"]  # an import inside a function
    assert "deltasim.robot.folder" in graph["deltasim.runconfig"]


def test_the_library_has_no_import_circles():
    assert import_circles(import_graph()) == []


@pytest.mark.parametrize("spelling", [
    "import deltasim.a",
    "from deltasim import a",
    "from deltasim.a import thing",
    "from . import a",
    "from .a import thing",
    "def later():\n    from deltasim.a import thing",
    "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from deltasim.a import thing",
])
def test_a_planted_circle_is_found_whatever_its_spelling(tmp_path, spelling):
    # the check above cannot pass vacuously: b -> a -> b, with b's import spelled each way
    root = tmp_path / "deltasim"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "a.py").write_text("from deltasim.b import other\n")
    (root / "b.py").write_text(spelling + "\n")
    assert import_circles(import_graph(root)) == [["deltasim.a", "deltasim.b"]]
    (root / "a.py").write_text("")
    assert import_circles(import_graph(root)) == []


def _top_level_statements(body: list[ast.stmt]):
    """The module's own statements, those inside top-level try/if/with blocks included (not the
    bodies of its functions and classes)."""
    for node in body:
        yield node
        if isinstance(node, (ast.If, ast.Try, ast.With)):
            for block in ("body", "orelse", "finalbody", "handlers"):
                for child in getattr(node, block, []):
                    yield from _top_level_statements(child.body if isinstance(child, ast.ExceptHandler) else [child])


def _owned_and_forwarded(path: Path, top: str) -> tuple[set[str], set[str]]:
    """Names `path` binds itself (definitions, assignments, third-party imports), and names it
    imports from another module of the package (forwarded)."""
    owned: set[str] = set()
    forwarded: set[str] = set()
    for node in _top_level_statements(ast.parse(path.read_text(), filename=str(path)).body):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            owned.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            owned.update(n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name))
        elif isinstance(node, ast.Import):
            owned.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            ours = node.level > 0 or (node.module or "").split(".")[0] == top
            (forwarded if ours else owned).update(a.asname or a.name for a in node.names)
    return owned, forwarded


def imports_not_from_their_owner(root: Path = PACKAGE) -> list[str]:
    """``module:line from X import name`` for every import, anywhere in a module, of a name that
    X does not own: a name X forwards from another module, or one a package's lazy façade
    (`deltasim.lazy`) hands out."""
    files = {_module_name(p, root): p for p in root.rglob("*.py")}
    top = root.name
    cache: dict[str, tuple[set[str], set[str]]] = {}
    found = []
    for module, path in sorted(files.items()):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not isinstance(node, ast.ImportFrom) or node.level or node.module not in files:
                continue
            if node.module not in cache:
                cache[node.module] = _owned_and_forwarded(files[node.module], top)
            owned, _ = cache[node.module]
            found += [f"{module}:{node.lineno} from {node.module} import {a.name}" for a in node.names
                      if a.name not in owned and f"{node.module}.{a.name}" not in files]
    return found


def test_the_library_imports_each_name_from_its_owner():
    # docs/architecture.md: inside the library, modules import from the room that owns a name;
    # the packages' façades and re-exports are for the package's users.
    assert imports_not_from_their_owner() == []


def test_an_import_through_a_facade_or_a_re_export_is_found(tmp_path):
    root = tmp_path / "deltasim"
    (root / "pkg").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "pkg" / "__init__.py").write_text("from deltasim.lazy_names import lazy\n__getattr__ = lazy('deltasim.pkg', {'room': ('thing',)})\n")
    (root / "pkg" / "room.py").write_text("import math\ntry:\n    import zlib\nexcept ImportError:\n    zlib = None\ndef thing():\n    pass\n")
    (root / "forward.py").write_text("from deltasim.pkg.room import thing\n")
    (root / "user.py").write_text("from deltasim.pkg import thing\nfrom deltasim.forward import thing as t\nfrom deltasim.pkg import room\n"
                                  "from deltasim.pkg.room import thing as fine, math, zlib\n")
    assert imports_not_from_their_owner(root) == ["deltasim.user:1 from deltasim.pkg import thing", "deltasim.user:2 from deltasim.forward import thing"]
