"""No import cycles inside the ``vigen`` package.

Every module under ``vigen/`` is parsed with :mod:`ast` (nothing is imported). Every
``import`` and ``from ... import`` statement counts, at module level and inside
functions or methods alike (a function-level import is a cycle that bites later, at
the first call), relative (``from ..errors import X``) and absolute (``import vigen.x``,
``from vigen.x import y``). Only imports under ``if TYPE_CHECKING:`` are left out:
they never run.

``from pkg import name`` is an edge to the module ``pkg.name`` when there is one (the
package's namespace is not needed for it), else to ``pkg``, which defines ``name``.
Importing ``vigen.a.b`` also runs the ``__init__`` of ``vigen`` and ``vigen.a``, but
that implicit edge is not counted (every submodule would otherwise sit in a cycle with
any package ``__init__`` that imports it); what a package's ``__init__`` itself
imports is counted.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "vigen"


def module_name(path: Path) -> str:
    """``vigen/backends/c/runtime.py`` -> ``vigen.backends.c.runtime``; a package's ``__init__`` -> the package."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    """Every module of the package, by dotted name."""
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement of ``tree``, at any depth, except under ``if TYPE_CHECKING:``."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The modules of the package that the module ``name`` (file ``path``) imports."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in _imports(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    out.add(alias.name)
            continue
        if node.level:
            base = name.split(".") if is_package else name.split(".")[:-1]
            if node.level > 1:
                base = base[:len(base) - (node.level - 1)]
            target = ".".join([*base, *([node.module] if node.module else [])])
        else:
            target = node.module or ""
        for alias in node.names:
            sub = f"{target}.{alias.name}"
            if sub in known:  # a submodule: that module, not the package's namespace
                out.add(sub)
            elif target in known:  # a name defined by the module (or package __init__) itself
                out.add(target)
    out.discard(name)
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports."""
    mods = modules()
    known = set(mods)
    return {name: imported(name, path, known) for name, path in mods.items()}


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), those of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    comp.append(top)
                    if top == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return sorted(out)


def a_cycle(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One shortest cycle through the first module of ``component``, as a path a -> ... -> a."""
    members = set(component)
    start = component[0]
    previous: dict[str, str] = {}
    frontier = [start]
    seen = {start}
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [*reversed(path), start]
                if child not in seen:
                    seen.add(child)
                    previous[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in {component}")


def describe_cycles(graph: dict[str, set[str]]) -> list[str]:
    """One line per import cycle: the modules involved and one cycle through them."""
    lines = []
    for comp in strongly_connected(graph):
        cycle = a_cycle(graph, comp)
        lines.append(f"{len(comp)} modules {{{', '.join(comp)}}}: " + " -> ".join(cycle))
    return lines


def test_the_graph_sees_every_kind_of_import() -> None:
    """The parser finds relative, absolute, function-level and package-init imports."""
    graph = import_graph()
    assert "vigen.errors" in graph["vigen.runtime"]            # from .errors import ... (module level)
    assert "vigen.backends.c.runtime" in graph["vigen.runtime"]  # inside load(): function level
    assert "vigen.runtime" in graph["vigen"]                   # a package __init__'s import
    assert "vigen.errors" in graph["vigen.backends.c.runtime"]   # from ...errors (three dots)
    assert "vigen._version" in graph["vigen.build"]            # from ._version import __version__: a name
    assert "vigen" not in graph["vigen.spec"]                  # from . import schema: a submodule


def test_cycle_finder_on_a_known_graph() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": set()}
    assert strongly_connected(graph) == [["a", "b", "c"]]
    assert a_cycle(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]


def test_no_import_cycles() -> None:
    cycles = describe_cycles(import_graph())
    assert not cycles, "import cycles in vigen/:\n" + "\n".join(cycles)
