"""No import cycles inside ``fimp`` (function-level, lazy imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph(package: str) -> dict[str, set[str]]:
    """module -> the modules of ``package`` it imports anywhere in its body (resolved to modules)."""
    files = {_module_name(p): p for p in (SRC / package.replace(".", "/")).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps: set[str] = set()
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in node.names] + [base]
            else:
                continue
            for n in names:
                while n and n not in files:
                    n = n.rpartition(".")[0]
                if n and n != mod:
                    deps.add(n)
        graph[mod] = deps
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            # a module importing its own package's __init__ (or the reverse) is how packages work
            if m.startswith(d + ".") or d.startswith(m + "."):
                continue
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_fimp_data_has_no_import_cycles() -> None:
    graph = _graph("fimp.data")
    assert "fimp.data.sources.table" in graph and "fimp.data.errors" in graph["fimp.data.scene"]
    assert graph["fimp.data.errors"] == set()  # the leaf every adapter shares
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_fimp_has_no_import_cycles() -> None:
    """The whole package: evaluation/prediction/shipped models/export never loop back on each other."""
    graph = _graph("fimp")
    assert "fimp.pretrained" in graph and "fimp.model.fimp" in graph
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_evaluation_does_not_import_lightning() -> None:
    """fimp eval / predict stay light: no module they reach imports Lightning (lazy imports included)."""
    graph = _graph("fimp")
    seen, todo = set(), ["fimp.evaluate", "fimp.predict"]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo.extend(graph.get(m, ()))
    heavy = []
    for m in sorted(seen):
        path = SRC / (m.replace(".", "/") + ".py")
        if not path.is_file():
            path = SRC / m.replace(".", "/") / "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            heavy += [f"{m} imports {n}" for n in names if n.split(".")[0] in ("lightning", "pytorch_lightning")]
    assert not heavy, heavy


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
