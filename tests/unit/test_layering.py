"""The imports read `launch -> actors -> embrl`, and inside embrl in one direction: every import statement of every
module under embrl/, actors/ and launch/ (module level, function level and `if TYPE_CHECKING:` alike), parsed, not
run. A failure prints the offending edges as `module -> imported (file:line)`."""

import ast
import os
from collections import defaultdict
from typing import Dict, List, Set, Tuple

from tests.conftest import ROOT

LAYERS = ("embrl", "actors", "launch")
# what the config package may import from the rest of embrl: it checks values, it reads no file of another layer
CONFIG_MAY_IMPORT = ("embrl.errors", "embrl.filenames")

Edge = Tuple[str, str, str]  # (importing module, imported module or name, "path:line")


def _modules() -> Dict[str, str]:
    mods = {}
    for top in LAYERS:
        for folder, dirs, files in os.walk(os.path.join(ROOT, top)):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(folder, f)
                    name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    mods[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return mods


MODULES = _modules()


def _imports(module: str, path: str) -> List[Tuple[str, int]]:
    """(imported name, line) of every import statement: `from a.b import c` gives a.b.c where that is a module of ours,
    else a.b; relative imports resolved."""
    with open(path) as f:
        tree = ast.parse(f.read(), path)
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out += [(f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base, node.lineno) for a in node.names]
    return out


def _ours(name: str) -> str:
    """The module of ours that `name` (a module, or a name inside one) lies in; '' for other packages."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name


EDGES: List[Edge] = list(dict.fromkeys((m, name, f"{os.path.relpath(p, ROOT)}:{line}") for m, p in sorted(MODULES.items())
                                       for name, line in _imports(m, p)))


def _top(name: str) -> str:
    return name.split(".")[0]


def _show(edges: List[Edge]) -> str:
    return "\n".join(f"  {a} -> {b} ({where})" for a, b, where in edges)


def _cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    found: List[List[str]] = []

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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _embrl_edges(unit=lambda m: m) -> List[Tuple[str, str, Edge]]:
    out = []
    for e in EDGES:
        a, b = e[0], _ours(e[1])
        if _top(a) == "embrl" and _top(b) == "embrl" and unit(a) != unit(b):
            out.append((unit(a), unit(b), e))
    return out


def _assert_acyclic(what: str, unit=lambda m: m) -> None:
    edges = _embrl_edges(unit)
    graph: Dict[str, Set[str]] = defaultdict(set)
    for a, b, _ in edges:
        graph[a].add(b)
    cycles = _cycles(graph)
    lines = []
    for comp in cycles:
        lines.append(f"circle among {', '.join(comp)}:")
        lines.append(_show([e for a, b, e in edges if a in comp and b in comp]))
    assert not cycles, f"import circles among embrl's {what}:\n" + "\n".join(lines)


def test_the_modules_were_found():
    assert {"embrl.config", "embrl.config.loading", "embrl.samples", "actors.driver", "launch.cli"} <= set(MODULES)
    assert any(a == "embrl.envs.alfred_goals" for a, _, _ in EDGES)  # TYPE_CHECKING imports count


def test_embrl_imports_no_ray_actors_or_launch():
    bad = [e for e in EDGES if _top(e[0]) == "embrl" and _top(e[1]) in ("ray", "actors", "launch")]
    assert not bad, "embrl imports a layer above it (or ray):\n" + _show(bad)


def test_actors_never_import_launch():
    bad = [e for e in EDGES if _top(e[0]) == "actors" and _top(e[1]) == "launch"]
    assert not bad, "actors imports launch:\n" + _show(bad)


def test_no_import_circle_among_embrls_modules():
    _assert_acyclic("modules")


def test_no_import_circle_among_embrls_packages():
    """embrl.learner, embrl.rollout, embrl.data, ... and the top-level modules, each one node: one direction."""
    _assert_acyclic("packages", lambda m: ".".join(m.split(".")[:2]))


def test_the_config_package_imports_only_errors_and_filenames():
    bad = [e for e in EDGES if _ours(e[0]).startswith("embrl.config") and _top(e[1]) == "embrl"
           and not _ours(e[1]).startswith("embrl.config") and _ours(e[1]) not in CONFIG_MAY_IMPORT]
    assert not bad, f"embrl/config imports beyond {', '.join(CONFIG_MAY_IMPORT)}:\n" + _show(bad)
