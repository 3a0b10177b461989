"""The package's import graph: no module of twin/ or controllers/ imports, directly or through
others, a module that imports it back (imports inside functions count too: a cycle hidden in a
function is still a cycle of the design)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("twin", "controllers")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = f
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``name`` imports: ``from a.b import c`` is a.b.c when that is a
    module, else a.b; relative imports are resolved against the module's package."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[:len(up) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:      # import a.b.c of a module a.b: a.b
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports_of(m, p, set(mods)) for m, p in mods.items()}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``g`` as a path [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, int] = {}    # 1 on the current path, 2 finished
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for n in sorted(g.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_no_import_cycle_among_the_packages_modules():
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_graph_sees_the_imports_that_matter():
    # guards the test above against a parser that sees nothing: known edges must be found,
    # function-level and relative imports included
    g = graph()
    assert "twin.outputs.files" in g["twin.cli"]                    # module level
    assert "twin.studies.sweep" in g["twin.cli"]                 # inside cmd_sweep
    assert "controllers.base" in g["controllers.fsmc"]   # relative: from .base import ...
    assert "twin.outputs.output_set" in g["twin.studies.sweep"]
    assert not {"twin.cli", "twin.studies.bench"} & g["twin.studies.sweep"]


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"a"}}) == ["a", "a"]


LAYERS = ("twin.core", "twin.outputs", "twin.faces", "twin.studies")   # lowest first


def test_each_folder_imports_only_the_folders_below_it():
    # core <- outputs <- faces <- studies <- cli: a face never imports a study, the core
    # nothing of what runs it (imports inside functions count)
    g = graph()
    wrong = []
    for m, targets in g.items():
        layer = next((i for i, p in enumerate(LAYERS) if m.startswith(p + ".")), None)
        if layer is None:
            continue
        for t in targets:
            up = next((i for i, p in enumerate(LAYERS) if t.startswith(p + ".")), None)
            if up is not None and up > layer or t == "twin.cli":
                wrong.append(f"{m} -> {t}")
    assert not wrong, "imports against the layers: " + ", ".join(sorted(wrong))
