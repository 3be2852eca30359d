"""The package's import floors: no upward import, no import circle between modules.

Every module of geograph_cli is parsed with ``ast`` (imports at any depth: inside
functions and ``if TYPE_CHECKING:`` blocks count too) into a module graph. A module may
import a package on a lower floor, its own package, or a same-floor package listed in
ALLOWED_SIBLINGS; and the graph must have no cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import geograph_cli

ROOT = Path(geograph_cli.__file__).resolve().parent
PKG = "geograph_cli"

# Floors, lowest first (docs/design.md, "Code map"). "" is the package root (its __version__).
FLOORS: dict[str, int] = {
    "": 0, "errors": 0, "files": 0, "geometry": 0, "clustering": 0,
    "data": 1, "model": 1, "metrics": 1, "export": 1, "synth": 1, "runtime": 1,
    "training": 2, "mapping": 2, "evaluation": 2, "bearings": 2, "viewing": 2,
    "demo": 3,
    "cli": 4, "__main__": 4,
}

# Same-floor imports that are allowed, package -> packages it may import.
ALLOWED_SIBLINGS: dict[str, set[str]] = {
    # everyone may read the version and raise the shared errors
    "geometry": {"", "errors"}, "clustering": {"", "errors"}, "files": set(),
    "data": set(), "model": set(), "metrics": set(), "export": set(), "runtime": set(),
    "synth": {"data"},  # the synthetic city writes the dataset records' sentinel values
    # training validates with the scene evaluator; evaluation runs the scene dataset and
    # the bearings baseline (module-level: training.tasks -> evaluation.scene ->
    # training.samples, no circle)
    "training": {"evaluation"},
    "evaluation": {"training", "bearings"},
    "mapping": set(),
    "bearings": set(),
    "viewing": set(),
    "demo": set(),
    "cli": set(),
    "__main__": {"cli"},
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PKG, *parts])


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def package_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def imported_modules(module: str, path: Path, known: set[str]) -> Iterator[tuple[str, int]]:
    """(imported geograph_cli module, line) for every import statement in the file."""
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == PKG or alias.name.startswith(PKG + "."):
                    yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[:len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not (target == PKG or target.startswith(PKG + ".")):
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                yield (sub if sub in known else target), node.lineno


def import_graph() -> tuple[dict[str, set[str]], list[str]]:
    """Module -> the geograph_cli modules it imports; and one line per unknown import."""
    found = modules()
    known = set(found)
    graph: dict[str, set[str]] = {m: set() for m in found}
    unknown = []
    for module, path in found.items():
        for target, line in imported_modules(module, path, known):
            if target not in known:
                unknown.append(f"{module}:{line} imports {target}, which does not exist")
            elif target != module:
                graph[module].add(target)
    return graph, unknown


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_package_has_a_floor() -> None:
    packages = {package_of(m) for m in modules()}
    assert packages <= set(FLOORS), f"no floor for {sorted(packages - set(FLOORS))}"


def test_every_import_names_a_module_that_exists() -> None:
    _, unknown = import_graph()
    assert not unknown, "\n".join(unknown)


def test_no_upward_or_unlisted_sibling_import() -> None:
    graph, _ = import_graph()
    bad = []
    for module, targets in sorted(graph.items()):
        mine = package_of(module)
        for target in sorted(targets):
            theirs = package_of(target)
            if theirs == mine:
                continue
            if FLOORS[theirs] > FLOORS[mine]:
                bad.append(f"{module} (floor {FLOORS[mine]}) imports {target} "
                           f"(floor {FLOORS[theirs]}): upward")
            elif FLOORS[theirs] == FLOORS[mine] and theirs not in ALLOWED_SIBLINGS[mine]:
                bad.append(f"{module} imports {target}: same floor {FLOORS[mine]}, and "
                           f"{theirs or 'the package root'} is not in "
                           f"ALLOWED_SIBLINGS[{mine!r}]")
    assert not bad, "\n".join(bad)


def test_no_import_cycle_between_modules() -> None:
    graph, _ = import_graph()
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_cycle_finder_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
