"""The packages' imports run one way: the runtime's folders are layers, each importing only those
before it (`LAYERS`); no module of `runtime` or `kprlang` imports, directly or through
others (a function's lazy import included), a module that imports it back; `kprlang` never imports
torch nor the runtime."""

from __future__ import annotations

import ast

from conftest import ROOT


def _graph(package: str) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from a.b import c`` counts ``a.b.c`` when that is
    a module, else ``a.b``), for every ``.py`` file under ``package``."""
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
               for p in (ROOT / package).rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    target = full if full in modules else node.module
                    if target in modules:
                        graph[name].add(target)
            elif isinstance(node, ast.Import):
                graph[name].update(a.name for a in node.names if a.name in modules)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each a circle of imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph[v]:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return circles


def test_no_import_circles():
    assert _circles(_graph("runtime")) == []
    assert _circles(_graph("kprlang")) == []


LAYERS = ("errors", "results", "exec", "envs", "policy", "attacks", "learn", "fusion", "report", "study", "api",
          "cli")
"""The runtime's layers, lowest first: a module of one imports only its own layer's modules and those
of the layers before it (``runtime/__init__.py`` names the API lazily and is no layer)."""


def test_the_runtime_layers_import_downwards_only():
    layer = lambda module: module.split(".")[1] if "." in module else None  # noqa: E731
    graph = _graph("runtime")
    assert {layer(m) for m in graph} - {None} == set(LAYERS), "a runtime folder or module missing from LAYERS"
    upward = sorted(f"{m} imports {t}" for m, targets in graph.items() if layer(m) for t in targets
                    if layer(t) and LAYERS.index(layer(t)) > LAYERS.index(layer(m)))
    assert upward == []


def test_a_circle_is_found():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_kprlang_imports_neither_torch_nor_the_runtime():
    for path in (ROOT / "kprlang").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            for name in names:
                assert name.split(".")[0] not in ("torch", "runtime"), f"{path.relative_to(ROOT)} imports {name}"
