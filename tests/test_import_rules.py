"""Who may import whom, read from the source with ``ast`` (no module is imported).

- ``firmware_ref`` is what runs on the robot: it imports neither the bench (``rig``) nor the
  provisioning tool, nor ``time``, ``socket``, ``threading`` or ``logging`` (time is injected,
  I/O belongs to the host, log lines go to an injected sink).
- ``provisioning`` stands on its own: it may import ``firmware_ref``, never ``rig``.
- ``rig`` may import both.
- No import cycle, between the three packages or among the modules inside each.

Every ``import`` statement counts, wherever it is: at module level, inside a function, and
under ``if TYPE_CHECKING:``. A function-level or type-only import that closes a loop is still
two modules that each need the other, which is what these rules are there to stop; moving an
import into a function must not be a way around them.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("firmware_ref", "rig", "provisioning")
FIRMWARE_FORBIDDEN = ("rig", "provisioning", "time", "socket", "threading", "logging")

def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(module: str, path: Path) -> Iterator[tuple[str, list[str], int]]:
    """Each import statement of ``module``: (the module it names, the names it takes from it
    (empty for ``import x``), its line), with relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                source = ".".join([*base, *([node.module] if node.module else [])])
            else:
                source = node.module or ""
            yield source, [alias.name for alias in node.names], node.lineno


def _imported_names(module: str, path: Path) -> Iterator[tuple[str, int]]:
    """Every module name an import of ``module`` names, with its line."""
    for source, _, line in _imports(module, path):
        yield source, line


def _edges(module: str) -> set[str]:
    """The project modules ``module`` imports: ``from a.b import c`` is an edge to ``a.b.c``
    when that is a module, else to ``a.b`` (never to the parent packages' ``__init__``)."""
    out: set[str] = set()
    for source, names, _ in _imports(module, MODULES[module]):
        targets = [f"{source}.{n}" if f"{source}.{n}" in MODULES else source for n in names]
        out.update(t for t in targets or [source] if t in MODULES and t != module)
    return out


GRAPH: dict[str, set[str]] = {module: _edges(module) for module in MODULES}


def _top(name: str) -> str:
    return name.split(".")[0]


def test_the_walk_sees_every_package() -> None:
    for package in PACKAGES:
        assert package in MODULES
    assert len(MODULES) > 100
    assert "firmware_ref.xrce.session" in GRAPH["firmware_ref.uros.node"]


def test_firmware_ref_imports_no_bench_provisioning_clock_socket_thread_or_logging() -> None:
    offences = [
        f"{MODULES[module].relative_to(ROOT)}:{line}: imports {name}"
        for module in MODULES
        if _top(module) == "firmware_ref"
        for name, line in _imported_names(module, MODULES[module])
        if _top(name) in FIRMWARE_FORBIDDEN
    ]
    assert not offences, "\n".join(sorted(set(offences)))


def test_provisioning_does_not_import_rig() -> None:
    offences = [
        f"{MODULES[module].relative_to(ROOT)}:{line}: imports {name}"
        for module in MODULES
        if _top(module) == "provisioning"
        for name, line in _imported_names(module, MODULES[module])
        if _top(name) == "rig"
    ]
    assert not offences, "\n".join(sorted(set(offences)))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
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
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_packages_import_each_other_one_way_only() -> None:
    allowed = {
        "firmware_ref": set(),
        "provisioning": {"firmware_ref"},
        "rig": {"firmware_ref", "provisioning"},
    }
    offences = sorted(
        f"{module} -> {target}"
        for module, targets in GRAPH.items()
        for target in targets
        if _top(target) != _top(module) and _top(target) not in allowed[_top(module)]
    )
    assert not offences, "\n".join(offences)


def test_no_import_cycle_inside_or_between_the_packages() -> None:
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)
