"""Formulas -> logical graphs (paper section 3.1).

A formula becomes an undirected graph: every occurrence of a task is a leaf node (``kind="task"``),
every operator a node (``kind="op"``, n-ary ``and``/``or`` already flattened by the parser) linked to
its operands, and one state node (``kind="state"``, last) linked to every other node. Nodes are numbered
in pre-order, so the numbering is a pure function of the formula.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

from kprlang.ast import Formula, Var

if TYPE_CHECKING:
    import networkx as nx

PRECEDENCE = {"iff": 0, "implies": 1, "or": 2, "and": 3, "not": 4}
SYMBOL = {"iff": "<->", "implies": "->", "or": "|", "and": "&", "not": "!"}


# Every walk below is iterative (an explicit stack, not Python recursion): a formula may nest as deep
# as its file is long (`!!!...!T`, a 100,000-term `->` chain), and each walk is linear in its size.


def _visit(root: Formula, nodes: list[tuple[int, dict]], edges: list[tuple[int, int]]) -> int:
    """Number ``root``'s nodes in pre-order; an edge (op, operand) is added once the operand's subtree
    is done (the order of a recursive walk, which fixes the graphs' edge order)."""
    if isinstance(root, Var):
        nodes.append((len(nodes), {"kind": "task", "name": root.name}))
        return nodes[-1][0]
    top = len(nodes)
    nodes.append((top, {"kind": "op", "name": root.op}))
    stack: list[list] = [[root, top, 0]]  # [op, its node, next operand]
    while stack:
        frame = stack[-1]
        e, node, i = frame
        if i == len(e.args):
            stack.pop()
            if stack:
                edges.append((stack[-1][1], node))
            continue
        frame[2] = i + 1
        arg = e.args[i]
        child = len(nodes)
        if isinstance(arg, Var):
            nodes.append((child, {"kind": "task", "name": arg.name}))
            edges.append((node, child))
        else:
            nodes.append((child, {"kind": "op", "name": arg.op}))
            stack.append([arg, child, 0])
    return top


def to_graph(expr: Formula, state_node: bool = True) -> nx.Graph:
    import networkx as nx  # here, not at the top: `kprc check` never lowers a graph

    nodes: list[tuple[int, dict]] = []
    edges: list[tuple[int, int]] = []
    _visit(expr, nodes, edges)
    if state_node:
        s = len(nodes)
        nodes.append((s, {"kind": "state", "name": "state"}))
        edges.extend((v, s) for v in range(s))
    g = nx.Graph()
    if _plain_dicts():
        # networkx's documented layout (dict of dicts, one edge-data dict shared by both directions),
        # filled in add_edges_from's order: 3.5x faster than add_*_from, a third of the time of a
        # 100,000-term formula. Any other Graph class goes through the API.
        node = g._node
        adj = g._adj
        for v, data in nodes:
            node[v] = data
            adj[v] = {}
        for u, v in edges:
            data = {}
            adj[u][v] = data
            adj[v][u] = data
    else:
        g.add_nodes_from(nodes)
        g.add_edges_from(edges)
    return g


@functools.cache
def _plain_dicts() -> bool:
    """Whether this networkx's Graph is the documented dict-of-dicts (to_graph's fast path)."""
    import networkx as nx

    return all(getattr(nx.Graph, f, None) is dict for f in (
        "node_dict_factory", "node_attr_dict_factory", "adjlist_outer_dict_factory", "adjlist_inner_dict_factory",
        "edge_attr_dict_factory")) and isinstance(getattr(nx.Graph(), "_adj", None), dict)


def walk(expr: Formula):
    """Every node of ``expr``, in pre-order (iterative)."""
    stack = [expr]
    while stack:
        e = stack.pop()
        yield e
        if not isinstance(e, Var):
            stack.extend(reversed(e.args))


def to_text(expr: Formula) -> str:
    """The formula in .kpr syntax with the fewest parentheses that keep its structure."""
    out: list[str] = []
    todo: list = [(expr, -1, False)]  # a str to write, or (formula, parent precedence, right of an arrow)
    while todo:
        item = todo.pop()
        if isinstance(item, str):
            out.append(item)
            continue
        e, parent, right_of_arrow = item
        if isinstance(e, Var):
            out.append(e.name)
            continue
        prec = PRECEDENCE[e.op]
        needs = prec < parent or (prec == parent and e.op in ("implies", "iff") and not right_of_arrow)
        parts: list = ["("] if needs else []
        if e.op == "not":
            parts += ["!", (e.args[0], prec, False)]
        elif e.op == "implies":
            parts += [(e.args[0], prec + 1, False), " -> ", (e.args[1], prec, True)]
        elif e.op == "iff":
            parts += [(e.args[0], prec, False), " <-> ", (e.args[1], prec + 1, False)]
        else:
            sep = f" {SYMBOL[e.op]} "
            for j, a in enumerate(e.args):
                if j:
                    parts.append(sep)
                parts.append((a, prec + 1, False))
        if needs:
            parts.append(")")
        todo.extend(reversed(parts))
    return "".join(out)
