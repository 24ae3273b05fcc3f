"""``kpr_members`` (beyond the paper): KPR's network whose main task node is a leaf carrying the ensemble's
mean action distribution, on tests/test_fusion_data.py's small gridworld of seeded random policies."""

import pytest
import torch

from benchmarks import surrogate_check
from runtime.api import load_policy
from runtime.fusion.methods import MeanPolicy
from runtime.study import models, run_study
from tests.test_fusion_data import _tiny_on_checkpoints


def test_mean_policy_is_the_members_mean_distribution_and_differentiable():
    torch.manual_seed(0)
    members = [torch.nn.Linear(3, 4) for _ in range(3)]
    x = torch.randn(5, 3, requires_grad=True)
    mean = MeanPolicy(members)(x)
    expected = torch.stack([m(x).softmax(-1) for m in members]).mean(0)
    torch.testing.assert_close(mean.softmax(-1), expected)
    mean.sum().backward()
    assert x.grad is not None and all(m.weight.grad is not None for m in members)


@pytest.mark.e2e
def test_kpr_members_is_its_own_row_keyed_by_the_ensemble_and_its_dropout(tmp_path, monkeypatch, capsys):
    program = _tiny_on_checkpoints(tmp_path, "greedy", "main, kpr_members")
    out = tmp_path / "run"
    results = run_study(program, out=out, budget="smoke", episodes=8, progress=False)
    assert {(r.method, r.level) for r in results.rows} == {("main", None), ("kpr_members", "one"),
                                                           ("kpr_members", "two")}
    assert "| KPR (two, the ensemble as TM's leaf) [beyond the paper] |" in (out / "report.md").read_text()
    assert len(list((out / "policies").glob("TM-seed*.pt"))) == results.ensemble_size - 1  # trained for it
    info = results.training["kpr_members-two"]
    assert 0.0 <= info["held_out_agreement"] <= 1.0 and len(info["formula_agreement"]["held_out"]) == 2
    assert info["seconds"] > 0  # the fit's wall time, for its cost beside KPR's
    first = {p.name for p in (out / "fusion").glob("kpr_members-*.pt")}
    assert len(first) == 2
    policy = load_policy(out, "kpr_members", "two")  # rebuilt from the artifacts: the ensemble leaf included
    leaves = policy.decider.aux
    assert isinstance(leaves[0], MeanPolicy) and len(leaves[0].members) == results.ensemble_size
    obs = torch.zeros(3, 13, 5, 5)
    assert policy.act(obs).shape == (3,)
    surrogate_check.main([str(out), "--method", "kpr_members", "--level", "two", "--episodes", "4"])
    printed = capsys.readouterr().out
    for victim in ("self", "main", "leaves", "formulas"):
        assert f"fgsm {victim:>9}: " in printed
    surrogate_check.main([str(out), "--method", "kpr_members", "--level", "two", "--episodes", "4", "--leaf-only",
                          "--seed", str(results.seeds[0])])
    printed = capsys.readouterr().out
    assert "(its main leaf alone)" in printed and "fgsm    leaves: " in printed and "formulas" not in printed
    with pytest.raises(SystemExit, match="surrogate_check: .*kpr_tree"):  # said, not a traceback
        surrogate_check.main([str(out), "--method", "kpr_tree"])

    monkeypatch.setattr(models, "MEMBERS_DROPOUT", 0.25)
    run_study(program, out=out, budget="smoke", episodes=8, progress=False)
    again = {p.name for p in (out / "fusion").glob("kpr_members-*.pt")}
    assert len(again - first) == 2  # a new dropout: new models, the old ones kept beside them
