"""Numerics of the fusion model: eq. 4 (GCN), graph packing, eq. 5/6 attention, eq. 7 loss, eq. 8 vote,
KPRNet's wiring, the MLP baseline, the training loops and the VAEs."""

from __future__ import annotations

import math

import networkx as nx
import pytest
import torch
from torch.nn import functional as F

from kprlang.ast import Op, Span, Var
from kprlang.lower import to_graph
from runtime.fusion.gcn import NormalisedGCNConv
from runtime.fusion.gmt import GraphMultisetPooling, MultiheadAttentionBlock
from runtime.fusion.graphs import KIND_OP, KIND_PAD, KIND_STATE, KIND_TASK, drop_state_node, pack_graphs
from runtime.fusion.kpr import KPRNet, fusion_loss
from runtime.fusion.mlp import MLPFusion
from runtime.fusion.train import FusionConfig, fit_fusion
from runtime.fusion.vae import MLPVAE, ConvVAE, VAEConfig, fit_vae, vae_quality
from runtime.fusion.vote import entropy, vote


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The models are tiny: intra-op threads only add contention (badly so on a busy 2-core box)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def formula_graph(tree, state: bool = True) -> nx.Graph:
    """The compiler's graph (`kprlang.lower.to_graph`) of a nested tuple ``(op, child, ...)`` with task
    names as leaves (built as syntax nodes, so that malformed operators can be tested too)."""
    span = Span(file="<test>", line=1, col=1, end_line=1, end_col=1)

    def node(t):
        return Var(span=span, name=t) if isinstance(t, str) else Op(span=span, op=t[0], args=tuple(map(node, t[1:])))

    return to_graph(node(tree), state_node=state)


def path_graph() -> nx.Graph:
    """Three task leaves 0 - 1 - 2 (the hand example of eq. 4)."""
    graph = nx.Graph()
    for v, name in enumerate(["T1", "T2", "T3"]):
        graph.add_node(v, kind="task", name=name)
    graph.add_edges_from([(0, 1), (1, 2)])
    return graph


# ---------------------------------------------------------------- eq. 4


def test_gcn_matches_hand_computed_path_graph() -> None:
    # A + I = [[1,1,0],[1,1,1],[0,1,1]]; degrees D = diag(2, 3, 2).
    s6 = 1.0 / math.sqrt(6.0)
    a_hat = torch.tensor([[1 / 2, s6, 0.0], [s6, 1 / 3, s6], [0.0, s6, 1 / 2]])
    packed = pack_graphs([path_graph()], ["TM", "T1", "T2", "T3"])
    torch.testing.assert_close(packed.adj[0], a_hat)

    conv = NormalisedGCNConv(2, 1)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([[1.0], [2.0]]))
        conv.bias.fill_(0.5)
    x = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])  # X W = [1, 2, 3]
    expected = torch.tensor(
        [
            [0.5 * 1 + s6 * 2 + 0.5],  # 1.8164966
            [s6 * 1 + 2 / 3 + s6 * 3 + 0.5],  # 2.7996599
            [s6 * 2 + 0.5 * 3 + 0.5],  # 2.8164966
        ]
    )
    out = conv(x, packed.adj[0])
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(out, torch.tensor([[1.8164966], [2.7996599], [2.8164966]]))


def test_gcn_padding_stays_zero_and_is_ignored() -> None:
    small = formula_graph(("implies", "TM", "T1"))
    big = formula_graph(("implies", "TM", ("and", "T1", "T2", "T3")))
    packed = pack_graphs([small, big], ["TM", "T1", "T2", "T3"])
    conv = NormalisedGCNConv(5, 7)
    with torch.no_grad():
        conv.bias.uniform_(1.0, 2.0)
    x = torch.randn(3, 2, packed.num_nodes, 5)
    out = conv(x, packed.adj, packed.mask)
    assert out.shape == (3, 2, packed.num_nodes, 7)
    assert torch.all(out[:, 0, small.number_of_nodes() :] == 0)
    x_alone = x[:, 0, : small.number_of_nodes()]
    alone = conv(x_alone, pack_graphs([small], ["TM", "T1"]).adj[0])
    torch.testing.assert_close(out[:, 0, : small.number_of_nodes()], alone)


def test_gcn_matches_torch_geometric() -> None:
    tg = pytest.importorskip("torch_geometric.nn")
    graph = formula_graph(("implies", "TM", ("and", ("not", "T1"), ("or", "T2", "T3"))))
    packed = pack_graphs([graph], ["TM", "T1", "T2", "T3"])
    edges = torch.tensor(list(graph.edges), dtype=torch.long).t()
    edge_index = torch.cat([edges, edges.flip(0)], dim=1)
    torch.manual_seed(0)
    reference = tg.GCNConv(6, 4)
    with torch.no_grad():
        reference.bias.uniform_(-1.0, 1.0)
    ours = NormalisedGCNConv(6, 4)
    with torch.no_grad():
        ours.weight.copy_(reference.lin.weight.t())
        ours.bias.copy_(reference.bias)
    x = torch.randn(graph.number_of_nodes(), 6)
    torch.testing.assert_close(ours(x, packed.adj[0]), reference(x, edge_index), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- packing


def test_pack_graphs_hand_made_formula() -> None:
    # TM -> T1 & T2: 0 implies, 1 TM, 2 and, 3 T1, 4 T2, 5 state.
    graph = formula_graph(("implies", "TM", ("and", "T1", "T2")))
    assert [graph.nodes[v]["name"] for v in graph] == ["implies", "TM", "and", "T1", "T2", "state"]
    small = formula_graph(("implies", "TM", ("not", "T2")))  # 5 nodes: padded by one slot
    packed = pack_graphs([graph, small], ["TM", "T1", "T2"])
    assert packed.adj.shape == (2, 6, 6) and packed.num_graphs == 2 and packed.num_nodes == 6

    a = torch.zeros(6, 6)
    for u, v in [(0, 1), (0, 2), (2, 3), (2, 4), (5, 0), (5, 1), (5, 2), (5, 3), (5, 4)]:
        a[u, v] = a[v, u] = 1.0
    a_tilde = a + torch.eye(6)
    degree = a_tilde.sum(dim=1)
    assert degree.tolist() == [4, 3, 5, 3, 3, 6]
    expected = a_tilde / torch.sqrt(degree[:, None] * degree[None, :])
    torch.testing.assert_close(packed.adj[0], expected)
    assert packed.adj[0, 0, 1].item() == pytest.approx(1 / math.sqrt(12))
    assert packed.adj[0, 5, 5].item() == pytest.approx(1 / 6)
    assert packed.adj[0, 1, 3].item() == 0.0
    torch.testing.assert_close(packed.adj, packed.adj.transpose(1, 2))

    assert packed.kind[0].tolist() == [KIND_OP, KIND_TASK, KIND_OP, KIND_TASK, KIND_TASK, KIND_STATE]
    assert packed.task_index[0].tolist() == [-1, 0, -1, 1, 2, -1]
    assert packed.op_index[0].tolist() == [3, -1, 1, -1, -1, -1]  # implies, and
    assert packed.mask.tolist() == [[True] * 6, [True] * 5 + [False]]
    assert packed.kind[1, 5].item() == KIND_PAD and packed.task_index[1, 5].item() == -1
    assert torch.all(packed.adj[1, 5] == 0) and torch.all(packed.adj[1, :, 5] == 0)
    # The smaller graph: implies(0)-TM(1), implies-not(2), not-T2(3), state(4) to all.
    assert packed.adj[1, 4, 4].item() == pytest.approx(1 / 5)
    assert packed.to("cpu").adj.shape == (2, 6, 6)


def test_pack_graphs_rejects_bad_graphs() -> None:
    graph = formula_graph(("implies", "TM", "T9"))
    with pytest.raises(ValueError, match="T9"):
        pack_graphs([graph], ["TM", "T1"])
    bad_op = formula_graph(("xor", "TM", "T1"))
    with pytest.raises(ValueError, match="xor"):
        pack_graphs([bad_op], ["TM", "T1"])
    state_first = nx.relabel_nodes(formula_graph(("implies", "TM", "T1")), {0: 3, 3: 0})
    with pytest.raises(ValueError, match="state node"):
        pack_graphs([state_first], ["TM", "T1"])
    with pytest.raises(ValueError):
        pack_graphs([], ["TM", "T1"])


def test_drop_state_node() -> None:
    graph = formula_graph(("implies", "TM", ("and", "T1", "T2")))
    dropped = drop_state_node(graph)
    assert sorted(dropped.nodes) == [0, 1, 2, 3, 4]
    assert all(kind != "state" for _, kind in dropped.nodes(data="kind"))
    assert graph.number_of_nodes() == 6  # the original is untouched


# ---------------------------------------------------------------- eq. 5, 6


def test_attention_block_matches_reference() -> None:
    torch.manual_seed(0)
    dim, heads = 8, 2
    block = MultiheadAttentionBlock(dim, heads)
    query, key, value = torch.randn(3, 2, dim), torch.randn(3, 5, dim), torch.randn(3, 5, dim)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False], [True, False, True, False, True]])
    q = block.lin_q(query)
    attn = torch.empty(3, 2, dim)
    dh = dim // heads
    for j in range(heads):
        sl = slice(j * dh, (j + 1) * dh)
        scores = q[..., sl] @ key[..., sl].transpose(1, 2) / math.sqrt(dh)
        scores = scores.masked_fill(~mask[:, None, :], float("-inf"))
        attn[..., sl] = scores.softmax(dim=-1) @ value[..., sl]
    h = q + attn
    expected = h + F.relu(block.lin_o(h))
    torch.testing.assert_close(block(query, key, value, mask), expected)


def test_graph_multiset_pooling_ignores_padding() -> None:
    torch.manual_seed(0)
    small = formula_graph(("implies", "TM", "T1"))
    big = formula_graph(("implies", "TM", ("and", "T1", "T2", "T3")))
    packed = pack_graphs([small, big], ["TM", "T1", "T2", "T3"])
    pool = GraphMultisetPooling(16, num_seeds_k=3, heads=4)
    x = torch.randn(2, 2, packed.num_nodes, 16)  # garbage in the padding slots too
    out = pool(x, packed.adj, packed.mask)
    assert out.shape == (2, 2, 16)
    n = small.number_of_nodes()
    alone = pool(x[:, 0, :n], pack_graphs([small], ["TM", "T1"]).adj[0])
    torch.testing.assert_close(out[:, 0], alone)


# ---------------------------------------------------------------- eq. 7


def test_fusion_loss_by_hand() -> None:
    ln2, ln3 = math.log(2.0), math.log(3.0)
    logits = torch.tensor(
        [
            [[0.0, 0.0, 0.0], [ln2, 0.0, 0.0]],  # target 0: CE = ln 3, ln(4/2)
            [[0.0, 0.0, 0.0], [0.0, 0.0, ln3]],  # target 2: CE = ln 3, ln(5/3)
        ]
    )
    targets = torch.tensor([0, 2])
    expected = ((ln3 + ln2) + (ln3 + math.log(5 / 3))) / 2  # summed over formulas, mean over states
    assert fusion_loss(logits, targets).item() == pytest.approx(expected, rel=1e-6)


# ---------------------------------------------------------------- eq. 8


def test_vote_by_hand() -> None:
    probs = torch.tensor(
        [
            [
                [0.7, 0.1, 0.1, 0.1],  # top 0, bottom 1 (1, 2, 3 tie: lowest index)
                [0.1, 0.6, 0.2, 0.1],  # top 1, bottom 0 (0, 3 tie)
                [0.05, 0.05, 0.2, 0.7],  # top 3, bottom 0 (0, 1 tie)
            ]
        ]
    )
    scores, actions = vote(probs)
    torch.testing.assert_close(scores, torch.tensor([[-1.0, 0.0, 0.0, 1.0]]) / 4)
    assert actions.tolist() == [3]


def test_vote_keeps_lowest_entropy_and_breaks_entropy_ties_by_index() -> None:
    sure = [0.97, 0.01, 0.01, 0.01]
    permuted_a = [0.1, 0.2, 0.3, 0.4]
    permuted_b = [0.4, 0.3, 0.2, 0.1]  # the same entropy as permuted_a, exactly (sorted before summing)
    vague = [0.25, 0.25, 0.25, 0.25]
    probs = torch.tensor([[vague, permuted_b, sure, permuted_a]])
    h = entropy(probs)
    assert h[0, 1] == h[0, 3]
    scores, actions = vote(probs, k=2)
    # Kept: 2 (sure), then of the tie 1 and 3 the lower index 1. Votes: sure +0 -1, permuted_b +0 -3.
    torch.testing.assert_close(scores, torch.tensor([[2.0, -1.0, 0.0, -1.0]]) / 4)
    assert actions.tolist() == [0]
    # With the two swapped, permuted_a is kept instead (+3 -0): the tie-break decides.
    _, other = vote(probs[:, [0, 3, 2, 1]], k=2)
    assert other.tolist() == [3]


def test_vote_score_ties() -> None:
    # Equal best scores (0 and 1 get +1 each): the higher mean probability wins, even at a higher index.
    probs = torch.tensor([[[0.6, 0.3, 0.1, 0.0], [0.1, 0.6, 0.3, 0.0]]])
    scores, actions = vote(probs)
    torch.testing.assert_close(scores, torch.tensor([[1.0, 1.0, 0.0, -2.0]]) / 4)
    assert actions.tolist() == [1]  # mean probs 0.35 vs 0.45
    # Equal scores and equal mean probabilities: the lowest index.
    probs = torch.tensor([[[0.6, 0.3, 0.1, 0.0], [0.3, 0.6, 0.1, 0.0]]])
    assert vote(probs)[1].tolist() == [0]


def test_vote_within_formula_ties_and_fewer_formulas_than_k() -> None:
    scores, actions = vote(torch.tensor([[[0.4, 0.4, 0.1, 0.1]]]))  # F = 1 < k
    torch.testing.assert_close(scores, torch.tensor([[1.0, 0.0, -1.0, 0.0]]) / 4)
    assert actions.tolist() == [0]
    scores, actions = vote(torch.full((2, 2, 4), 0.25))  # uniform: top = bottom = 0, votes cancel
    assert torch.all(scores == 0) and actions.tolist() == [0, 0]
    with pytest.raises(ValueError):
        vote(torch.full((2, 4), 0.25))


# ---------------------------------------------------------------- KPRNet

TASKS = ["TM", "T1", "T2", "T3"]


def kpr_graphs() -> list[nx.Graph]:
    return [
        formula_graph(("implies", "TM", ("and", "T1", "T2"))),
        formula_graph(("implies", "TM", ("not", "T3"))),
        formula_graph(("implies", "TM", ("or", "T1", "T2", "T3"))),
    ]


def test_kprnet_shapes_and_gradients() -> None:
    net = KPRNet(4, TASKS, kpr_graphs(), latent_dim=8)
    aux = torch.rand(5, 3, 4).softmax(dim=-1).requires_grad_(True)
    z = torch.randn(5, 8, requires_grad=True)
    logits = net(aux, z)
    assert logits.shape == (5, 3, 4)
    fusion_loss(logits, torch.tensor([0, 1, 2, 3, 0])).backward()
    assert aux.grad is not None and aux.grad.abs().sum() > 0
    assert z.grad is not None and z.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError):
        net(aux.detach(), None)  # a state node needs z
    with pytest.raises(ValueError):
        net(torch.rand(5, 4, 4), z)  # no distribution for the main task


def test_kprnet_without_state_node() -> None:
    graphs = kpr_graphs()
    net = KPRNet(4, TASKS, graphs, latent_dim=None, use_state_node=False)
    assert net.mask.shape == (3, max(g.number_of_nodes() for g in graphs) - 1)
    assert net.mask.sum().item() == sum(g.number_of_nodes() - 1 for g in graphs)
    assert net.state_proj is None and not any("state_proj" in k for k in net.state_dict())
    torch.testing.assert_close(net.adj[0, :5, :5], pack_graphs([drop_state_node(graphs[0])], TASKS).adj[0])
    aux = torch.rand(2, 3, 4).softmax(dim=-1)
    assert net(aux).shape == (2, 3, 4)
    torch.testing.assert_close(net(aux, None), net(aux, torch.randn(2, 8)))  # z is ignored
    with_state = KPRNet(4, TASKS, graphs, latent_dim=8)
    assert not torch.allclose(with_state(aux, torch.randn(2, 8)), with_state(aux, torch.randn(2, 8)))


def test_kprnet_main_leaf_reads_no_distribution() -> None:
    net = KPRNet(4, TASKS, kpr_graphs(), latent_dim=8)
    z = torch.randn(2, 8)
    a, b = torch.rand(2, 3, 4).softmax(-1), torch.rand(2, 3, 4).softmax(-1)
    fa, fb = net.node_features(a, z), net.node_features(b, z)
    packed = pack_graphs(kpr_graphs(), TASKS)
    is_main = packed.task_index == 0
    torch.testing.assert_close(fa[:, is_main], fb[:, is_main])
    torch.testing.assert_close(fa[0, is_main], net.main_embedding.expand(int(is_main.sum()), -1))
    # An aux leaf carries [its policy's distribution ; its one-hot]: T1 is node 3 of formula 0.
    torch.testing.assert_close(fa[:, 0, 3], torch.cat([a[:, 0], torch.eye(4)[1].expand(2, -1)], dim=-1))
    assert torch.all(fa[:, 1, 5:] == 0)  # padding slots of the 5-node formula


def test_kprnet_main_leaf_reads_the_first_distribution_and_drops_it_only_while_training() -> None:
    net = KPRNet(4, TASKS, kpr_graphs(), latent_dim=None, use_state_node=False, main_leaf=True, leaf_dropout=0.5,
                 seed=2)
    leaves = torch.rand(64, 4, 4).softmax(-1)  # TM's distribution first, then T1..T3's
    packed = pack_graphs([drop_state_node(g) for g in kpr_graphs()], TASKS)
    is_main = packed.task_index == 0
    net.eval()
    x = net.node_features(leaves, None)
    # TM is node 1 of formula 0, T1 node 3: each carries [its distribution ; its one-hot]
    torch.testing.assert_close(x[:, 0, 1], torch.cat([leaves[:, 0], torch.eye(4)[0].expand(64, -1)], dim=-1))
    torch.testing.assert_close(x[:, 0, 3], torch.cat([leaves[:, 1], torch.eye(4)[1].expand(64, -1)], dim=-1))
    net.train()
    main_rows = net.node_features(leaves, None)[:, is_main]  # (64, 3 formulas' TM nodes, C0)
    dropped = (main_rows == net.main_embedding).all(dim=-1)
    assert torch.equal(dropped, dropped[:, :1].expand_as(dropped))  # one draw per state, for every formula
    assert 16 < int(dropped[:, 0].sum()) < 48  # about half of 64 states (binomial sd 4)
    kept = ~dropped[:, 0]
    torch.testing.assert_close(main_rows[kept, 0, :4], leaves[kept, 0])
    again = KPRNet(4, TASKS, kpr_graphs(), latent_dim=None, use_state_node=False, main_leaf=True, leaf_dropout=0.5,
                   seed=2).train()
    assert torch.equal((again.node_features(leaves, None)[:, is_main] == again.main_embedding).all(-1), dropped)
    assert net(leaves).shape == (64, 3, 4)
    with pytest.raises(ValueError, match=r"\(B, 4, 4\)"):
        net(leaves[:, 1:])  # no distribution for the main leaf
    with pytest.raises(ValueError, match="main_leaf"):
        KPRNet(4, TASKS, kpr_graphs(), latent_dim=8, leaf_dropout=0.5)


def test_kprnet_operator_vectors_are_saved_and_seeded() -> None:
    net = KPRNet(4, TASKS, kpr_graphs(), latent_dim=8, seed=3)
    state = net.state_dict()
    assert "op_features" in state and state["op_features"].shape == (5, 4 + len(TASKS))
    assert "adj" not in state  # derived from the graphs, rebuilt by the constructor
    again = KPRNet(4, TASKS, kpr_graphs(), latent_dim=8, seed=3)
    torch.testing.assert_close(again.op_features, net.op_features)
    other = KPRNet(4, TASKS, kpr_graphs(), latent_dim=8, seed=4)
    assert not torch.equal(other.op_features, net.op_features)
    other.load_state_dict(state)
    aux, z = torch.rand(2, 3, 4).softmax(-1), torch.randn(2, 8)
    torch.testing.assert_close(other(aux, z), net(aux, z))


def test_kprnet_padding_does_not_change_a_formula_and_rng_is_untouched() -> None:
    graphs = kpr_graphs()
    rng = torch.get_rng_state()
    alone = KPRNet(4, TASKS, graphs[1:2], latent_dim=8, seed=1)
    together = KPRNet(4, TASKS, graphs, latent_dim=8, seed=1)
    assert torch.equal(torch.get_rng_state(), rng)
    aux, z = torch.rand(3, 3, 4).softmax(-1), torch.randn(3, 8)
    torch.testing.assert_close(together(aux, z)[:, 1], alone(aux, z)[:, 0])


def test_mlp_fusion_shapes() -> None:
    aux = torch.rand(6, 3, 4).softmax(-1)
    assert MLPFusion(3, 4)(aux).shape == (6, 4)
    with_z = MLPFusion(3, 4, hidden=(64, 64), latent_dim=8)
    assert with_z(aux, torch.randn(6, 8)).shape == (6, 4)
    with pytest.raises(ValueError):
        with_z(aux)


# ---------------------------------------------------------------- training


def toy_fusion_data(n: int = 96) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    aux = (3 * torch.randn(n, 3, 4, generator=g)).softmax(-1)
    z = torch.randn(n, 8, generator=g)
    return aux, z, aux[:, 0].argmax(dim=-1)  # the main policy acts like T1


def test_fit_fusion_decreases_loss() -> None:
    aux, z, targets = toy_fusion_data()
    net = KPRNet(4, TASKS, kpr_graphs(), latent_dim=8)
    with torch.no_grad():
        before = fusion_loss(net(aux, z), targets).item()
    losses: list[float] = []
    config = FusionConfig(epochs=40, batch_size=32, lr=5e-3)
    result = fit_fusion(net, aux, z, targets, config, fusion_loss, lambda epoch, loss: losses.append(loss))
    assert len(losses) == 40 and losses[-1] < losses[0]
    assert result.loss < 0.85 * before
    assert 0.3 < result.accuracy <= 1.0  # over (state, formula) pairs; chance is about 0.25
    mlp = MLPFusion(3, 4)
    with torch.no_grad():
        before = F.cross_entropy(mlp(aux), targets).item()
    result = fit_fusion(mlp, aux, None, targets, config, F.cross_entropy)
    assert result.loss < 0.85 * before


def test_vae_loss_decreases_and_embed_is_deterministic() -> None:
    g = torch.Generator().manual_seed(0)
    obs = (torch.rand(32, 2, 3, 3, generator=g) < 0.3).float()
    vae = MLPVAE((2, 3, 3), latent_dim=4, hidden=32).eval()
    with torch.no_grad():
        before = vae.loss(obs).item()
    info = fit_vae(vae, obs, VAEConfig(max_epochs=100, patience=100, val_fraction=0.0, batch_size=16, lr=1e-2, beta=1.0),
                   torch.Generator().manual_seed(1))
    assert info["epochs"] == 100
    assert not vae.training  # mode restored
    with torch.no_grad():
        assert vae.loss(obs).item() < 0.85 * before
        torch.testing.assert_close(vae.embed(obs), vae.embed(obs))
    recon, mu, logvar = vae(obs)
    assert recon.shape == obs.shape and mu.shape == logvar.shape == (32, 4)


def test_conv_vae_shapes() -> None:
    for shape in [(4, 84, 84), (3, 21, 30)]:
        vae = ConvVAE(shape, latent_dim=6).eval()
        x = torch.rand(2, *shape)
        recon, mu, logvar = vae(x)
        assert recon.shape == (2, *shape) and mu.shape == (2, 6) and logvar.shape == (2, 6)
        assert vae.embed(x).shape == (2, 6)
    convs = [m for m in vae.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [m.out_channels for m in convs] == [32, 64, 128, 256, 512]
    ups = [m for m in vae.decoder if isinstance(m, torch.nn.ConvTranspose2d)]
    assert [m.out_channels for m in ups] == [256, 128, 64, 32, 32]
    assert vae.loss(torch.rand(2, 3, 21, 30)).ndim == 0


def test_vae_stops_early_keeps_its_best_epoch_and_reports_collapse() -> None:
    """16 states: 4 independent bits, each painted on 6 pixels. Encoding a bit costs the KL of about one
    bit (~0.7 nats) and saves 6 ln 2 = 4.2 nats of reconstruction, so a VAE that learns keeps them all and
    decodes far better than the mean image (24 ln 2 = 16.6 nats); an untrained one is flagged as collapsed."""
    bits = torch.tensor([[(i >> k) & 1 for k in range(4)] for i in range(16)], dtype=torch.float32)
    obs = bits.repeat_interleave(6, dim=1).reshape(16, 1, 4, 6).repeat(8, 1, 1, 1)
    untrained = MLPVAE((1, 4, 6), latent_dim=4, hidden=64, seed=0)
    quality = vae_quality(untrained, obs, obs)
    assert quality["collapsed"] == 1.0 and quality["recon"] > quality["mean_image"]
    vae = MLPVAE((1, 4, 6), latent_dim=4, hidden=64, seed=0)
    config = VAEConfig(max_epochs=400, patience=15, batch_size=32, lr=3e-3, seed=2)
    info = fit_vae(vae, obs, config)
    assert info["collapsed"] == 0.0 and info["active_units"] >= 2
    assert abs(info["mean_image"] - 24 * math.log(2)) < 1.5  # the held-out states' mean image: ~ln 2 per pixel
    assert info["recon"] < 0.5 * info["mean_image"]
    assert info["epochs"] < config.max_epochs  # the held-out loss stopped improving
    patient = fit_vae(MLPVAE((1, 4, 6), latent_dim=4, hidden=64, seed=0), obs,
                      VAEConfig(max_epochs=400, min_epochs=150, patience=1, batch_size=32, lr=3e-3, seed=2))
    assert 150 <= patient["epochs"] < 400  # no stop before min_epochs, then the first non-improving epoch
    with torch.no_grad():
        z = vae.embed(obs)  # standardised over the training states
        torch.testing.assert_close(z.mean(dim=0), torch.zeros(4), atol=0.35, rtol=0)
    collapsed = MLPVAE((1, 4, 6), latent_dim=4, hidden=64, seed=0)
    with torch.no_grad():  # units 0 and 1 read nothing: their posterior means are constant
        collapsed.encoder[-1].weight[:2].zero_()
    fit_vae(collapsed, obs, VAEConfig(max_epochs=1, batch_size=32, lr=1e-9, seed=2))
    with torch.no_grad():  # an inactive unit is centred, never divided by its tiny spread
        mu = collapsed.encode(obs)[0]
        inactive = mu.var(dim=0) <= 0.01
        assert inactive.any() and bool((collapsed.z_scale[inactive] == 1.0).all())
        assert collapsed.embed(obs).std(dim=0)[inactive].max() < 0.1


def test_vae_kl_warmup_schedule_and_best_epoch(monkeypatch) -> None:
    """KL warm-up: epoch e < w trains with beta e / w (an autoencoder first), later epochs with beta; the held-out loss
    is always the full-beta ELBO, and the kept weights are the best epoch after the warm-up."""
    obs = (torch.rand(64, 1, 3, 3, generator=torch.Generator().manual_seed(0)) < 0.5).float()
    seen: list[tuple[bool, float]] = []
    original = MLPVAE.loss

    def recording(self, x, beta=1.0, generator=None):
        seen.append((self.training, beta))
        return original(self, x, beta, generator)

    monkeypatch.setattr(MLPVAE, "loss", recording)
    held_out: list[float] = []
    config = VAEConfig(max_epochs=6, patience=100, batch_size=64, val_fraction=0.25, lr=1e-2, beta=2.0,
                       kl_warmup_epochs=3, seed=1)
    info = fit_vae(MLPVAE((1, 3, 3), latent_dim=2, hidden=16), obs, config, progress=lambda e, loss: held_out.append(loss))
    train_betas = [b for training, b in seen if training]  # 48 training states: one batch per epoch
    assert train_betas == pytest.approx([0.0, 2 / 3, 4 / 3, 2.0, 2.0, 2.0])
    assert all(b == 2.0 for training, b in seen if not training)
    assert info["loss"] == pytest.approx(min(held_out[3:]))


def test_vae_mean_image_centring() -> None:
    """After `fit_vae` the encoder reads x - mean_image and a decoder that outputs zeros reconstructs the
    training states' mean image (clamped to MEAN_CLAMP), by hand."""
    vae = MLPVAE((1, 2, 2), latent_dim=2, hidden=8).eval()
    x = torch.tensor([[[[1.0, 0.0], [0.0, 1.0]]], [[[1.0, 1.0], [0.0, 0.0]]]])
    fit_vae(vae, x, VAEConfig(max_epochs=1, val_fraction=0.0, batch_size=2, lr=1e-9))
    torch.testing.assert_close(vae.mean_image, x.mean(dim=0))
    with torch.no_grad():
        vae.decoder[-2].weight.zero_()
        vae.decoder[-2].bias.zero_()
        recon = vae(x)[0]
        mean = x.mean(dim=0).clamp(1e-3, 1 - 1e-3)  # MEAN_CLAMP
        torch.testing.assert_close(torch.sigmoid(recon), mean.expand_as(x), rtol=1e-5, atol=1e-6)
        shifted = MLPVAE((1, 2, 2), latent_dim=2, hidden=8).eval()
        shifted.load_state_dict(vae.state_dict())
        shifted.mean_image.add_(0.25)  # the encoder reads x - mean_image: the same input shifted reads the same
        torch.testing.assert_close(shifted.encode(x + 0.25)[0], vae.encode(x)[0], rtol=1e-5, atol=1e-6)
