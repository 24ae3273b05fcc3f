"""Formula graphs out: DOT, networkx node-link JSON, PNG (matplotlib, imported only here)."""

from __future__ import annotations

import io
from pathlib import Path

import networkx as nx

from kprlang.files import write_bytes_atomic, write_text_atomic
from kprlang.ir import RuleSet

__all__ = ["to_dot", "to_json", "write_png", "write_text_atomic"]

_OP_LABEL = {"not": "¬", "and": "∧", "or": "∨", "implies": "⟹", "iff": "⟺"}
_STYLE = {"task": 'shape=ellipse, style=filled, fillcolor="#dbe9f6"',
          "op": 'shape=box, style="rounded,filled", fillcolor="#fde2c4"',
          "state": 'shape=diamond, style=filled, fillcolor="#e2e2e2"'}


def _label(data: dict) -> str:
    return _OP_LABEL.get(data["name"], data["name"]) if data["kind"] == "op" else data["name"]


def to_dot(rule_set: RuleSet) -> str:
    """One undirected DOT graph with a cluster per formula."""
    lines = [f'graph "{rule_set.name}" {{', "  node [fontname=Helvetica];"]
    for f in rule_set.formulas:
        lines.append(f'  subgraph "cluster_{f.name}" {{')
        lines.append(f'    label="{f.name}: {f.text}";')
        for n, data in f.graph.nodes(data=True):
            lines.append(f'    "{f.name}.{n}" [label="{_label(data)}", {_STYLE[data["kind"]]}];')
        for u, v in f.graph.edges():
            lines.append(f'    "{f.name}.{u}" -- "{f.name}.{v}";')
        lines.append("  }")
    lines.append("}")
    return "\n".join(lines)


def to_json(rule_set: RuleSet) -> dict:
    """``{formula name: networkx node-link data}``; each graph also carries its formula text."""
    out = {}
    for f in rule_set.formulas:
        data = nx.node_link_data(f.graph, edges="edges")
        data["graph"] = {"formula": f.text, "name": f.name}
        out[f.name] = data
    return out


def write_png(rule_set: RuleSet, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rule_set.formulas)
    cols = min(4, max(1, n))
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), squeeze=False)
    colors = {"task": "#9ecae1", "op": "#fdae6b", "state": "#bdbdbd"}
    for ax in axes.flat:
        ax.axis("off")
    for ax, f in zip(axes.flat, rule_set.formulas):
        tree = f.graph.subgraph([v for v, d in f.graph.nodes(data=True) if d["kind"] != "state"])
        pos = _tree_layout(tree)
        state = [v for v, d in f.graph.nodes(data=True) if d["kind"] == "state"]
        for s in state:
            pos[s] = (max((p[0] for p in pos.values()), default=0) + 1.0, 0.5)
        nx.draw_networkx_edges(f.graph, pos, ax=ax, edgelist=[e for e in f.graph.edges() if not set(e) & set(state)])
        nx.draw_networkx_edges(f.graph, pos, ax=ax, style="dotted", alpha=0.35,
                               edgelist=[e for e in f.graph.edges() if set(e) & set(state)])
        nx.draw_networkx_nodes(f.graph, pos, ax=ax, node_size=520,
                               node_color=[colors[d["kind"]] for _, d in f.graph.nodes(data=True)])
        nx.draw_networkx_labels(f.graph, pos, ax=ax, font_size=8,
                                labels={v: _label(d) if d["kind"] != "state" else "s" for v, d in f.graph.nodes(data=True)})
        ax.set_title(f"{f.name}: {f.text}", fontsize=8)
    fig.suptitle(f"rule set {rule_set.name}", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())


def _tree_layout(tree: nx.Graph) -> dict:
    """Root (node 0) on top, children below, leaves spread evenly."""
    pos: dict = {}
    if tree.number_of_nodes() == 0:
        return pos
    order = nx.bfs_tree(tree, 0)
    leaves = [v for v in nx.dfs_preorder_nodes(order, 0) if order.out_degree(v) == 0]
    for i, leaf in enumerate(leaves):
        pos[leaf] = (float(i), 0.0)
    depth = nx.shortest_path_length(order, 0)
    for v in reversed(list(nx.dfs_preorder_nodes(order, 0))):
        kids = list(order.successors(v))
        if kids:
            pos[v] = (sum(pos[k][0] for k in kids) / len(kids), 0.0)
    height = max(depth.values())
    return {v: (x, float(height - depth[v])) for v, (x, _) in pos.items()}
