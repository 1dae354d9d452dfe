"""The package's shape: the import graph of vocal_jax has no cycles, follows the layering that
docs/architecture.md ("## Layering") writes down, and is exactly its module table ("## Modules");
no "SPEC §" reference is left."""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "vocal_jax"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, modules: set[str]) -> set[str]:
    """vocal_jax modules that ``path`` imports anywhere (top level or inside functions)."""
    out: set[str] = set()
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path).rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            # ``from vocal_jax.data import cache`` imports the module vocal_jax.data.cache.
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in modules:  # ``import vocal_jax.data.cache`` → that module
                name = name.rpartition(".")[0]
            if name.startswith("vocal_jax"):
                out.add(name)
    out.discard(_module_name(path))
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, set(modules)) for name, path in modules.items()}


def _doc_layers() -> tuple[dict[str, int], dict[str, set[str]]]:
    """Parsed from docs/architecture.md: module → layer, and module → the modules of its own
    layer it may import (those before it along the arrows, transitively).

    Each row is ``N  a · b → c → d`` (``·`` separates the modules of one group, ``→`` leads to
    the group that may import the groups before it); a parenthesised remark ends the row; a
    row without a number continues the layer above with another chain of arrows.
    """
    text = (REPO / "docs" / "architecture.md").read_text()
    section = text.split("## Layering", 1)[1].split("\n## ", 1)[0]
    block = section.split("```", 2)[1]
    layers: dict[str, int] = {}
    before: dict[str, set[str]] = {}
    layer = None
    for line in block.splitlines():
        m = re.match(r"\s*(\d+)?\s+(\S.*)$", line)
        if not m:
            continue
        layer = int(m.group(1)) if m.group(1) else layer
        assert layer is not None, f"docs/architecture.md layering: a row without a layer number first: {line!r}"
        body = re.sub(r"\(.*?\)", "", m.group(2)).strip()
        seen: set[str] = set()
        for group in body.split("→"):
            names = []
            for item in group.split("·"):
                item = item.strip()
                assert re.fullmatch(r"[a-z_]+(/[a-z_]+)?", item), f"docs/architecture.md layering: cannot read {item!r} in {line!r}"
                name = "vocal_jax" if item == "vocal_jax/__init__" else "vocal_jax." + item.replace("/", ".")
                assert layers.setdefault(name, layer) == layer, f"docs/architecture.md layering: {item} is in two layers"
                before.setdefault(name, set()).update(seen)
                names.append(name)
            seen |= set(names)
    assert len(layers) > 20, "docs/architecture.md: the layering block was not found or not read"
    changed = True
    while changed:  # transitive: a → b and b → c let c import a
        changed = False
        for name, deps in before.items():
            more = set().union(*(before[d] for d in deps)) - deps if deps else set()
            if more:
                deps |= more
                changed = True
    return layers, before


PACKAGE_INITS = ("vocal_jax.data", "vocal_jax.synth")  # a docstring only
ANYONE_MAY_IMPORT = {"vocal_jax", "vocal_jax.paper"}


def _doc_table() -> dict[str, set[str]]:
    """docs/architecture.md's module table: module → the package modules it imports."""
    text = (REPO / "docs" / "architecture.md").read_text()
    section = text.split("## Modules", 1)[1].split("\n## ", 1)[0]
    table: dict[str, set[str]] = {}

    def name(cell: str) -> str:
        cell = cell.strip().strip("`")
        return "vocal_jax" if cell == "vocal_jax/__init__" else "vocal_jax." + cell.replace("/", ".")

    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        cells = line.strip().strip("|").split("|")
        module, imports = name(cells[0]), cells[-1].strip()
        assert module not in table, f"docs/architecture.md: {module} has two rows"
        table[module] = set() if imports == "nothing" else {name(c) for c in imports.split(",")}
    return table


def test_the_module_table_is_the_import_graph():
    """Each module has one row, and its last column is exactly what the code imports."""
    graph = {m: deps - ANYONE_MAY_IMPORT for m, deps in _graph().items() if m not in PACKAGE_INITS}
    table = _doc_table()
    assert sorted(table) == sorted(graph), f"rows without a module: {sorted(set(table) - set(graph))}; modules without a row: {sorted(set(graph) - set(table))}"
    wrong = {m: {"written": sorted(table[m]), "imported": sorted(graph[m])} for m in graph if table[m] != graph[m]}
    assert not wrong, f"docs/architecture.md's module table disagrees with the imports: {wrong}"


def test_the_import_graph_has_no_cycles():
    graph = _graph()
    assert graph["vocal_jax.loop"] >= {"vocal_jax.train", "vocal_jax.workdir", "vocal_jax.config"}  # the parser sees imports
    assert "vocal_jax.plots" in graph["vocal_jax.workdir"]  # … also those inside functions
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " → ".join(path[path.index(dep) :] + [dep]))
            if dep not in state:
                visit(dep, path + [dep])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])


def test_no_module_imports_a_higher_layer():
    layers, before = _doc_layers()
    for package in PACKAGE_INITS:
        layers.setdefault(package, layers["vocal_jax"])
    graph = _graph()
    missing = sorted(set(graph) - set(layers))
    assert not missing, f"docs/architecture.md's layering does not place {missing}"
    bad = []
    for module, deps in sorted(graph.items()):
        for dep in sorted(deps):
            if layers[dep] > layers[module]:
                bad.append(f"{module} (layer {layers[module]}) imports {dep} (layer {layers[dep]}, higher)")
            elif layers[dep] == layers[module] and dep not in before.get(module, set()):
                bad.append(f"{module} imports {dep}: both in layer {layers[module]}, and no arrow leads from {dep} to {module}")
    assert not bad, "imports against docs/architecture.md's layering:\n" + "\n".join(bad)


def test_no_spec_references_are_left():
    hits = [
        f"{p.relative_to(REPO)}:{k}"
        for folder in ("vocal_jax", "configs", "bin")
        for p in sorted((REPO / folder).rglob("*"))
        if p.is_file() and p.suffix in (".py", ".sh", ".md", ".txt", "")
        for k, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        if "SPEC §" in line
    ]
    assert not hits, f"'SPEC §' (cite docs/conventions.md instead) in: {hits}"


def test_every_test_the_docs_cite_exists():
    """docs/, the README and RESULTS.md cite tests as tests/test_X.py::name: each must exist."""
    missing = []
    for doc in ("docs/conventions.md", "docs/architecture.md", "README.md", "benchmarks/RESULTS.md"):
        for module, name in re.findall(r"tests/(test_\w+)\.py::(\w+)", (REPO / doc).read_text()):
            path = REPO / "tests" / f"{module}.py"
            if not path.is_file() or not re.search(rf"^def {name}\(", path.read_text(), re.M):
                missing.append(f"{doc}: tests/{module}.py::{name}")
    assert not missing, f"cited tests that do not exist: {missing}"
