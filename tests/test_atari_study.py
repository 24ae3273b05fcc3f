"""`kprc run knowledge/{roadrunner,riverraid,spaceinvaders}.kpr --budget smoke` end to end: PPO policies
through the Atari adapter, the image VAE, every method under every attack and target (Road Runner; the
other two under FGSM on the main policy, conftest.SMOKE_CUTS), the report."""

from __future__ import annotations

import json
import math

import pytest


@pytest.mark.parametrize("game", ["roadrunner", "riverraid", "spaceinvaders"])
def test_atari_smoke_study(game, smoke_run):
    out = smoke_run(f"knowledge/{game}.kpr")
    results = json.loads((out / "results.json").read_text())
    rows = results["rows"]
    assert {r["method"] for r in rows} == {"main", "ensemble", "distillation", "adversarial", "mlp_fusion", "kpr",
                                           "kpr_no_state"}
    attacked = {(r["attack"], r["target"]) for r in rows if r["attack"] != "none"}
    every = game == "roadrunner"  # the others' smoke runs are cut to FGSM on the main policy (conftest.SMOKE_CUTS)
    assert attacked == ({(a, t) for a in ("fgsm", "pgd", "jitter", "square", "worst") for t in ("main", "self")}
                        if every else {("fgsm", "main")})  # the worst case over the attacks where there are two or more
    assert all(r["success_rate"] is None for r in rows)  # Atari episodes have no success, only returns
    assert all(r["budget"] == "smoke" and r["episodes"] == 2 for r in rows)
    training = results["training"]
    assert {"recon", "mean_image", "active_units"} <= training["vae"].keys()  # the image VAE's quality figures
    policies = {p for p in (out / "policies").iterdir() if p.suffix == ".pt"}
    assert not list((out / "policies").glob("*.resume"))  # PPO's resume files are gone once a policy is written
    n_aux = {"roadrunner": 2, "riverraid": 6, "spaceinvaders": 6}[game]
    assert len(policies) == n_aux + 3  # the aux tasks, main, the second ensemble seed, adversarial
    # the smoke budget selects the main policy among the main task's seeds, as `cpu` does, and says so
    (note,) = results["main_policy"]
    chosen = note.split(",")[0]
    assert chosen in {"TM", "TM-seed1"} and "TM-seed1 " in note
    adversarial = {n for n in training if n.endswith("-adversarial")}
    assert adversarial == {f"{chosen}-adversarial"}  # the adversarial copy trains with the chosen seed
    returns = {n: training[n]["train_return"] for n in ("TM", "TM-seed1")}
    finite = [r for r in returns.values() if math.isfinite(r)]  # NaN: no training episode finished
    assert returns[chosen] == max(finite) if finite else chosen == "TM"
    curves = sorted((out / "figures").glob("learning_curve_*.png"))
    assert len(curves) == len(policies)
    report = (out / "report.md").read_text()
    assert "success rate" not in report and "· 0%" not in report
    assert f"Main policy: {chosen}, the best final training return" in report
    assert "## Table: every attack at eps" in report and ("target = self" in report) == every
