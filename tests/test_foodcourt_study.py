"""`kprc run knowledge/foodcourt.kpr --budget smoke` end to end: every policy cloned from the scripted
expert (with a DAgger round) and refined with DQN, the image VAE on the frames (64 px: the smoke
budget caps them), every method under every attack and target, the wrong-table failure counted, the
report."""

from __future__ import annotations

import json

import torch


def test_foodcourt_smoke_study(smoke_run):
    out = smoke_run("knowledge/foodcourt.kpr")
    results = json.loads((out / "results.json").read_text())
    rows = results["rows"]
    assert {r["method"] for r in rows} == {"main", "ensemble", "distillation", "adversarial", "mlp_fusion", "kpr",
                                           "kpr_no_state"}
    attacked = {(r["attack"], r["target"]) for r in rows if r["attack"] != "none"}
    assert attacked == {(a, t) for a in ("fgsm", "pgd", "square", "worst") for t in ("main", "self")}
    assert all(r["success_rate"] is not None and r["episodes"] == 2 for r in rows)
    assert all(set(r["failure_rates"]) == {"wrong_table"} for r in rows)
    assert all(0.0 <= r["failure_rates"]["wrong_table"] <= 1.0 for r in rows)
    policies = sorted(p for p in (out / "policies").iterdir() if p.suffix == ".pt")
    assert len(policies) == 12 + 3  # the aux tasks, main, the second ensemble seed, adversarial
    for path in policies:  # every policy was cloned from its expert (and a DAgger round) before DQN refined it
        meta = torch.load(path, weights_only=False, map_location="cpu")["meta"]
        assert meta["bc"]["expert_success"] == 1.0 and meta["bc"]["demos"] == 2, path.name
        assert 0.0 <= meta["bc"]["accuracy"] <= 1.0 and len(meta["bc"]["clone_success"]) == 1
        assert meta["bc"]["updates"] == 10 + 5
    report = (out / "report.md").read_text()
    assert "## Failure: wrong_table, target = main" in report and "## Table: every attack at eps" in report
    for name in ("TM", "T1"):  # the clone's figures beside the refined policy's in the training table
        figures = results["training"][name]
        assert set(figures) == {"train_return", "seconds", "clone_accuracy", "clone_success"}
        assert 0.0 <= figures["clone_accuracy"] <= 1.0 and 0.0 <= figures["clone_success"] <= 1.0
        assert f"| {name} | train_return " in report and "clone_accuracy" in report
