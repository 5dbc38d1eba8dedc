"""server/'s shape (issue 36): a transport-neutral core, the transports beside it, and no import circle among the
server's modules (TYPE_CHECKING imports included: a circle there is one a refactor turns real)."""

from __future__ import annotations

import ast
from pathlib import Path

SERVER = Path(__file__).resolve().parents[1] / "server"
TRANSPORTS = {"ws_app", "grpc_app", "http", "app"}


def server_imports() -> dict[str, set[str]]:
    """module -> the server modules it imports (`from .x import`, `from . import x`), anywhere in the file."""
    graph: dict[str, set[str]] = {}
    for path in SERVER.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                deps |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
        graph[path.stem] = deps & {p.stem for p in SERVER.glob("*.py")}
    return graph


def test_the_core_imports_no_transport():
    graph = server_imports()
    assert not graph["core"] & TRANSPORTS, graph["core"]
    assert "core" in graph["ws_app"] and "core" in graph["grpc_app"]


def test_no_import_circle_among_the_server_modules():
    graph = server_imports()
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, " -> ".join((*path, module))
        if module in done:
            return
        for dep in graph.get(module, ()):
            visit(dep, (*path, module))
        done.add(module)

    for module in graph:
        visit(module, ())
