"""The packages' modules import each other without circles (the project's rule; docs/interfaces.md)."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2]


def _imports(pkg: str) -> dict[str, set[str]]:
    """module -> the modules of the same package it imports (at any depth of its code)."""
    root = SRC / pkg / pkg
    mods = {p.stem for p in root.glob("*.py")}
    graph = {}
    for path in root.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1:
                    deps |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
                elif node.module and node.module.startswith(pkg + "."):
                    deps.add(node.module.split(".")[1])
                elif node.module == pkg:
                    deps |= {a.name for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name.split(".")[1] for a in node.names if a.name.startswith(pkg + ".")}
        graph[path.stem] = (deps & mods) - {path.stem}
    return graph


def _circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of the graph, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


@pytest.mark.parametrize("pkg", ["aqm_bringup", "aqm_tuner", "aqm_plant", "aqm_pid_controller"])
def test_no_import_circle(pkg):
    graph = _imports(pkg)
    assert len(graph) > 5
    assert _circle(graph) is None, " -> ".join(_circle(graph))


def test_the_check_finds_a_circle():
    assert _circle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _circle({"a": {"b"}, "b": set()}) is None
