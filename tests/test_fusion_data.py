"""The fusion data modes (`experiment { fusion_data = greedy | epsilon | noise }`) and the ``kpr_at`` method,
on a small gridworld whose policies are seeded random networks (checkpoints: no training, seconds)."""

from pathlib import Path

import pytest
import torch

from conftest import program_of
from kprlang import registry
from runtime.policy.checkpoint import build_network, save_checkpoint
from runtime.study import run_study
from runtime.study.data import collect, held_out_episodes, majority_agreement
from runtime.study.plan import make_plan
from runtime.study.policies import train_policies

TASKS = ("TM", "T2", "T6", "T3")


def _tiny_on_checkpoints(folder: Path, fusion_data: str = "greedy", methods: str = "main, kpr", eps: float = 0.1):
    """tests/data/tiny.kpr's study with every policy a checkpoint of a seeded random MLP without biases
    (on these sparse one-hot observations a random bias would pick the same action everywhere; without,
    the argmax follows the observation, and noise of radius eps changes some decisions)."""
    for i, name in enumerate(TASKS):
        path = folder / f"{name}.pt"
        if not path.exists():
            torch.manual_seed(i)
            spec = {"arch": "mlp", "in_shape": [13, 5, 5], "hidden": [16], "n_actions": 4}
            net = build_network(spec)
            with torch.no_grad():
                for param_name, param in net.named_parameters():
                    if param_name.endswith("bias"):
                        param.zero_()
            save_checkpoint(path, net, spec)
    text = f"""
env goalgrid "kpr/GoalGrid-v0" {{ size = 5, max_steps = 12 }}
main TM "find the orange star T and avoid the blue diamond O" {{
    reward = 10 * reach(color=orange, shape=star, letter=T) - 10 * reach(color=blue, shape=diamond, letter=O) - 1
    policy = checkpoint("TM.pt")
}}
task T2 "find the orange object" {{ reward = 10 * reach(color=orange) - 1  policy = checkpoint("T2.pt") }}
task T6 "avoid the blue object"  {{ reward = -10 * reach(color=blue) - 1  policy = checkpoint("T6.pt") }}
task T3 "find the star object"   {{ reward = 10 * reach(shape=star) - 1  policy = checkpoint("T3.pt") }}
rules two {{
    r1: TM -> T2 & T6
    r2: TM -> T3 & T6
}}
rules one = two[r1]
experiment {{
    levels = [one, two]
    eps = {eps}
    attacks = [fgsm]
    methods = [{methods}]
    fusion_data = {fusion_data}
}}
"""
    path = folder / f"study-{fusion_data}.kpr"
    path.write_text(text)  # what a finished run's policies are rebuilt from (`runtime.api.load_policy`)
    return program_of(text, path)


def _data(tmp_path: Path, mode: str):
    plan = make_plan(_tiny_on_checkpoints(tmp_path, mode), out=tmp_path / "run", budget="smoke")
    policies = train_policies(plan)
    return collect(plan, policies), policies


@pytest.mark.parametrize("mode", list(registry.FUSION_DATA))
def test_every_mode_labels_its_clean_states_with_the_main_policys_argmax(tmp_path, mode):
    data, policies = _data(tmp_path, mode)
    with torch.no_grad():
        assert torch.equal(data.targets, policies.main.net(data.unit()).argmax(dim=1))
        aux = torch.stack([torch.softmax(policies.aux[n].net(data.unit()), -1) for n in ("T2", "T6", "T3")], dim=1)
    assert torch.equal(data.aux_probs, aux)
    # the stored states are the env's clean observations, stored as the env stores them: uint8 one-hot planes
    assert data.obs.dtype == torch.uint8 and set(data.obs.unique().tolist()) <= {0, 1}
    assert data.info["mode"] == mode and data.info["states"] == len(data.obs)
    # the main policy's most frequent label, by the vocabulary's name, and its share (the report's caveat)
    counts = torch.bincount(data.targets, minlength=4)
    assert data.info["main_top_action"] == ("UP", "DOWN", "LEFT", "RIGHT")[int(counts.argmax())]
    assert data.info["main_top_action_share"] == round(float(counts.max()) / len(data.targets), 4)
    # the prior a fitted model must beat: the training states' most frequent label, on the held-out states
    held = torch.isin(data.episode, torch.tensor(held_out_episodes(data.info["episodes"])))
    prior = int(torch.bincount(data.targets[~held], minlength=4).argmax())
    assert data.info["prior_action"] == ("UP", "DOWN", "LEFT", "RIGHT")[prior]
    assert data.info["prior_agreement"] == round(float((data.targets[held] == prior).float().mean()), 4)


def test_majority_agreement_by_hand():
    targets = torch.tensor([2, 2, 1, 2, 0, 1, 1, 3])
    held = torch.tensor([False, False, False, False, True, True, True, True])
    # training labels 2, 2, 1, 2: the prior takes 2, the label of none of the held-out states 0, 1, 1, 3
    assert majority_agreement(targets, held, 4) == (2, 0.0)
    assert majority_agreement(targets, ~held, 4) == (1, 0.25)  # training 0, 1, 1, 3; held out 2, 2, 1, 2
    assert majority_agreement(targets, torch.zeros(8, dtype=torch.bool), 4) is None
    assert majority_agreement(targets, torch.ones(8, dtype=torch.bool), 4) is None


def test_epsilon_and_noise_visit_states_the_greedy_episodes_do_not(tmp_path):
    states = {}
    keys = {}
    for mode in registry.FUSION_DATA:
        data, _ = _data(tmp_path, mode)
        states[mode] = {tuple(s.tolist()) for s in data.obs.flatten(1).to(torch.uint8)}
        keys[mode] = repr(data.key)
    for mode in ("epsilon", "noise"):
        assert states[mode] - states["greedy"], mode
    assert len(set(keys.values())) == 3  # the mode is part of what every fusion model's key covers
    again, _ = _data(tmp_path, "noise")  # seeded: the same episodes again
    assert {tuple(s.tolist()) for s in again.obs.flatten(1).to(torch.uint8)} == states["noise"]


@pytest.mark.e2e
def test_kpr_at_is_its_own_row_beside_kpr_with_its_own_key(tmp_path):
    program = _tiny_on_checkpoints(tmp_path, "greedy", "main, kpr, kpr_at")
    out = tmp_path / "run"
    results = run_study(program, out=out, budget="smoke", episodes=8, progress=False)
    levels = {(r.method, r.level) for r in results.rows}
    assert {("kpr", "one"), ("kpr", "two"), ("kpr_at", "one"), ("kpr_at", "two")} <= levels
    report = (out / "report.md").read_text()
    assert "| KPR (two) |" in report and "| KPR (two, adversarially trained fusion) [beyond the paper] |" in report
    assert results.training["fusion_data"]["mode"] == "greedy"
    assert {"kpr-two", "kpr_at-two"} <= results.training.keys()
    fitted = {p.name.rsplit("-", 1)[0]: p.name for p in (out / "fusion").glob("kpr*.pt")}
    assert fitted["kpr-two"] != fitted["kpr_at-two"].replace("kpr_at", "kpr")  # different keys, not only names
    assert "kpr_at: " in (out / "run.log").read_text()

    # kpr alone does not fit kpr_at; kpr_at alone does not fit kpr
    only = run_study(_tiny_on_checkpoints(tmp_path, "greedy", "main, kpr_at"), out=tmp_path / "only", budget="smoke",
                     episodes=8, progress=False)
    assert {r.method for r in only.rows} == {"main", "kpr_at"}
