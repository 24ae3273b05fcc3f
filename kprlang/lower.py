"""Formulas -> logical graphs (paper section 3.1).

A formula becomes an undirected graph: every occurrence of a task is a leaf node (``kind="task"``),
every operator a node (``kind="op"``, n-ary ``and``/``or`` already flattened by the parser) linked to
its operands, and one state node (``kind="state"``, last) linked to every other node. Nodes are numbered
in pre-order, so the numbering is a pure function of the formula.
"""

from __future__ import annotations

import networkx as nx

from kprlang.ast import Formula, Var

PRECEDENCE = {"iff": 0, "implies": 1, "or": 2, "and": 3, "not": 4}
SYMBOL = {"iff": "<->", "implies": "->", "or": "|", "and": "&", "not": "!"}


# The recursive helpers are module functions, not closures: a nested function that calls itself is a
# reference cycle (function -> cell -> function), garbage that only the cyclic collector frees, made
# once per formula.


def _visit(e: Formula, nodes: list[tuple[int, dict]], edges: list[tuple[int, int]]) -> int:
    node = len(nodes)
    if isinstance(e, Var):
        nodes.append((node, {"kind": "task", "name": e.name}))
        return node
    nodes.append((node, {"kind": "op", "name": e.op}))
    for arg in e.args:
        edges.append((node, _visit(arg, nodes, edges)))
    return node


def to_graph(expr: Formula, state_node: bool = True) -> nx.Graph:
    nodes: list[tuple[int, dict]] = []
    edges: list[tuple[int, int]] = []
    _visit(expr, nodes, edges)
    if state_node:
        s = len(nodes)
        nodes.append((s, {"kind": "state", "name": "state"}))
        edges.extend((v, s) for v in range(s))
    g = nx.Graph()
    g.add_nodes_from(nodes)
    g.add_edges_from(edges)
    return g


def task_names(expr: Formula) -> tuple[str, ...]:
    """Distinct task names in order of first appearance."""
    seen: dict[str, None] = {}
    _names(expr, seen)
    return tuple(seen)


def _names(e: Formula, seen: dict[str, None]) -> None:
    if isinstance(e, Var):
        seen.setdefault(e.name)
    else:
        for a in e.args:
            _names(a, seen)


def to_text(expr: Formula) -> str:
    """The formula in .kpr syntax with the fewest parentheses that keep its structure."""
    return _show(expr, -1)


def _show(e: Formula, parent: int, right_of_arrow: bool = False) -> str:
    if isinstance(e, Var):
        return e.name
    prec = PRECEDENCE[e.op]
    if e.op == "not":
        text = "!" + _show(e.args[0], prec)
    elif e.op == "implies":
        text = f"{_show(e.args[0], prec + 1)} -> {_show(e.args[1], prec, True)}"
    elif e.op == "iff":
        text = f"{_show(e.args[0], prec)} <-> {_show(e.args[1], prec + 1)}"
    else:
        text = f" {SYMBOL[e.op]} ".join([_show(a, prec + 1) for a in e.args])
    needs = prec < parent or (prec == parent and e.op in ("implies", "iff") and not right_of_arrow)
    return f"({text})" if needs else text
