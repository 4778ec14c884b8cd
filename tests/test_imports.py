"""The import graph of ``services/`` and ``orchestrator/``, read from the source with
``ast`` (nothing is imported): no import cycles at module level, and the services
never import the orchestrator (the orchestrator calls the services, not the other way
round).

What counts as an edge of the graph: an import a module runs when it is imported,
that is one at module level, also inside ``try``/``except``, ``with``, ``if`` and
class bodies; not one inside a function, nor under ``if TYPE_CHECKING:`` (its ``else``
counts). ``import a.b`` imports module ``a.b``; ``from a import b`` imports ``a.b``
where that is a module, else ``a`` (a package's ``__init__`` is the module ``a``);
relative imports are resolved against the importing module's package. Only modules
of the two packages are nodes; the implicit import of parent packages is not an
edge. The services-never-import-the-orchestrator rule counts every import, wherever
it is (a lazy import of the orchestrator is the same dependency).
"""

from __future__ import annotations

import ast
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "orchestrator")


@dataclass
class ImportGraph:
    modules: dict[str, Path]  # dotted name -> file
    edges: dict[str, set[str]] = field(default_factory=dict)  # module-level imports between these modules
    imports: dict[str, set[str]] = field(default_factory=dict)  # every import anywhere, resolved, known or not


def find_modules(root: Path, packages: Iterable[str] = PACKAGES) -> dict[str, Path]:
    """Every ``.py`` file under ``root/<package>`` by dotted module name."""
    modules: dict[str, Path] = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if "__pycache__" in parts:
                continue
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(body: Iterable[ast.stmt], module_level: bool = True) -> Iterator[tuple[ast.stmt, bool]]:
    """(import statement, runs when the module is imported) for every import in ``body``."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, module_level
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield from _imports(node.body, False)
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from _imports(node.body, False)
            yield from _imports(node.orelse, module_level)
        else:  # try, with, for, while, if, class bodies, match: all run at import
            for name in ("body", "orelse", "finalbody"):
                yield from _imports(getattr(node, name, ()), module_level)
            for wrapper in (*getattr(node, "handlers", ()), *getattr(node, "cases", ())):
                yield from _imports(wrapper.body, module_level)


def _resolve_from(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    base = parts[: len(parts) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is one of ``modules``."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        prefix = ".".join(parts[:end])
        if prefix in modules:
            return prefix
    return None


def module_imports(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, bool]]:
    """(imported module name, at module level) for every import of ``module``; the name
    is resolved but may lie outside ``modules`` (a library, or a module that is gone)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found: list[tuple[str, bool]] = []
    for node, module_level in _imports(tree.body):
        if isinstance(node, ast.Import):
            found += [(alias.name, module_level) for alias in node.names]
            continue
        assert isinstance(node, ast.ImportFrom)
        source = _resolve_from(node, module, is_package)
        for alias in node.names:
            submodule = f"{source}.{alias.name}"
            found.append((submodule if submodule in modules else source, module_level))
    return found


def build_graph(root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> ImportGraph:
    graph = ImportGraph(find_modules(root, packages))
    for module, path in graph.modules.items():
        edges, everything = graph.edges.setdefault(module, set()), graph.imports.setdefault(module, set())
        for name, module_level in module_imports(module, path, graph.modules):
            everything.add(name)
            target = _known(name, graph.modules)
            if module_level and target is not None and target != module:
                edges.add(target)
    return graph


def _shortest_cycle(edges: dict[str, set[str]], start: str, members: set[str]) -> list[str]:
    """The shortest path start -> ... -> start inside ``members``."""
    parent: dict[str, str] = {}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for nxt in sorted(edges.get(node, ()) & members):
            if nxt == start:
                chain = [node]  # back from the last module before start to start
                while chain[-1] != start:
                    chain.append(parent[chain[-1]])
                return [*reversed(chain), start]
            if nxt not in parent:
                parent[nxt] = node
                queue.append(nxt)
    raise AssertionError(f"{start} is on no cycle within {sorted(members)}")


def import_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One line of modules per strongly connected component of more than one module:
    the shortest cycle through its first module (by name); sorted."""
    graph = nx.DiGraph()
    graph.add_nodes_from(edges)
    graph.add_edges_from((a, b) for a, targets in edges.items() for b in targets)
    cycles = []
    for component in nx.strongly_connected_components(graph):
        if len(component) > 1:
            cycles.append(_shortest_cycle(edges, min(component), set(component)))
    return sorted(cycles)


def layer_violations(graph: ImportGraph, lower: str = "services", upper: str = "orchestrator") -> list[str]:
    """``module -> imported`` for every import of ``upper`` by a module of ``lower``."""
    return sorted(
        f"{module} -> {name}"
        for module, names in graph.imports.items()
        if module == lower or module.startswith(lower + ".")
        for name in names
        if name == upper or name.startswith(upper + ".")
    )


def _describe(cycles: list[list[str]]) -> str:
    return "\n".join(" -> ".join(cycle) for cycle in cycles)


# ---------------------------------------------------------------------- the real tree


def test_no_import_cycles() -> None:
    graph = build_graph()
    assert len(graph.modules) > 20, f"found only {sorted(graph.modules)} under {ROOT}"
    cycles = import_cycles(graph.edges)
    assert not cycles, f"{len(cycles)} import cycle(s) at module level:\n{_describe(cycles)}"


def test_services_do_not_import_the_orchestrator() -> None:
    violations = layer_violations(build_graph())
    assert not violations, "the services import the orchestrator:\n" + "\n".join(violations)


# ---------------------------------------------------------------------- the checker itself


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_finds_a_cycle_and_ignores_lazy_and_type_only_imports(tmp_path: Path) -> None:
    files = {
        "services/__init__.py": "",
        "services/pkg/__init__.py": "",
        "services/pkg/a.py": "from . import b\n",  # a -> b -> a: the cycle
        "services/pkg/b.py": "try:\n    from services.pkg.a import NAME\nexcept ImportError:\n    NAME = None\n",
        "services/pkg/c.py": "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from .d import D\n",
        "services/pkg/d.py": "import services.pkg.c\n\n\ndef f():\n    from . import c\n    import orchestrator.x\n",
        "orchestrator/__init__.py": "",
        "orchestrator/x.py": "from services.pkg import a\n",
    }
    _write(tmp_path, files)
    graph = build_graph(tmp_path)
    assert graph.edges["services.pkg.a"] == {"services.pkg.b"}
    assert graph.edges["services.pkg.b"] == {"services.pkg.a"}
    assert graph.edges["services.pkg.c"] == set()
    assert graph.edges["services.pkg.d"] == {"services.pkg.c"}
    assert graph.edges["orchestrator.x"] == {"services.pkg.a"}
    assert import_cycles(graph.edges) == [["services.pkg.a", "services.pkg.b", "services.pkg.a"]]
    assert layer_violations(graph) == ["services.pkg.d -> orchestrator.x"]


def test_the_checker_reports_every_cycle() -> None:
    edges = {"m.a": {"m.b"}, "m.b": {"m.c"}, "m.c": {"m.a", "m.d"}, "m.d": set(), "m.e": {"m.f"}, "m.f": {"m.e"}}
    assert import_cycles(edges) == [["m.a", "m.b", "m.c", "m.a"], ["m.e", "m.f", "m.e"]]
