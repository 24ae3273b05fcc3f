"""`runtime.api`: a finished run's methods, rebuilt from its artifacts alone, decide as the study's evaluation
did; a missing or stale artifact, an unknown name and an old run directory are typed errors; the loaded
policy deploys in a gymnasium env and attacks differentiate through it.

One smoke study (through `kprc run`, as a user runs it) serves the whole file: tests/data/tiny.kpr's
gridworld with a sampled level (2 draws) and `kpr_at`, so every kind of method the study evaluates is there.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torch.nn import functional as F

from conftest import ROOT, program_of
from kprlang.cli import main as kprc
from runtime import (LoadedPolicy, MissingArtifactError, PolicyRef, RunDirError, StudyEnv, UnknownPolicyError,
                     list_policies, load_policy, run_episode)
from runtime.attacks import make_attack
from runtime.envs import GoalGridEnv
from runtime.study.episodes import run_episodes
from runtime.study.data import collect, fit_state_encoder
from runtime.study.models import build_methods
from runtime.study.plan import make_plan
from runtime.study.policies import train_policies

EPISODES = 8
"""Evaluation episodes per cell (`--episodes`): the replay below plays them again."""

PROGRAM = (ROOT / "tests" / "data" / "tiny.kpr").read_text().replace(
    "rules one = two[r1]", "rules one = sample(two, formulas = 1, tasks = 2, draws = 2, seed = 0)").replace(
    "methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]",
    "methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr, kpr_at]\n    targets = [main]")

EVERY = {PolicyRef("main"), PolicyRef("ensemble"), PolicyRef("adversarial"), PolicyRef("distillation"),
         PolicyRef("mlp_fusion", "two"), PolicyRef("kpr", "one", 0), PolicyRef("kpr", "one", 1), PolicyRef("kpr", "two"),
         PolicyRef("kpr_no_state", "two"), PolicyRef("kpr_at", "one", 0), PolicyRef("kpr_at", "one", 1),
         PolicyRef("kpr_at", "two")}


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """The finished smoke run's directory (its .kpr file beside it)."""
    folder = tmp_path_factory.mktemp("api")
    assert PROGRAM.count("sample(") == 1 and "kpr_at" in PROGRAM
    (folder / "api.kpr").write_text(PROGRAM)
    out = folder / "run"
    assert kprc(["run", str(folder / "api.kpr"), "--budget", "smoke", "--out", str(out), "--episodes", str(EPISODES),
                 "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def loaded(run) -> dict[PolicyRef, LoadedPolicy]:
    """Every method of the run, loaded once."""
    return {ref: load_policy(run, ref.method, ref.level, draw=ref.draw) for ref in list_policies(run)}


@pytest.fixture(scope="module")
def study(run):
    """The study's own methods, built the study's way (every artifact reused: nothing is trained), and its
    fusion data: their observations as the env emits them (uint8 planes), and as the study feeds them to its
    networks (`FusionData.unit`, the evaluation's conversion)."""
    plan = make_plan(program_of(run.parent / "api.kpr"), out=run, budget="smoke", episodes=EPISODES)
    policies = train_policies(plan)
    data = collect(plan, policies)
    methods, _ = build_methods(plan, policies, data, fit_state_encoder(plan, data))
    return plan, {PolicyRef(m.method, m.level, m.draw): m for m in methods}, data.obs.numpy(), data.unit()


@pytest.mark.e2e
def test_every_evaluated_method_loads_and_runs_in_the_studys_evaluation_loop(run, loaded, study):
    """Every (method, level, draw) of results.json loads, and the study's own evaluation loop, driven by the
    loaded policy on the same seeded episodes, gives the benign mean return results.json holds for it. (At
    the smoke budget every episode runs to max_steps without reaching an object, so the returns check the
    plumbing; the decisions themselves are compared bit for bit in the next test.)"""
    plan, *_ = study
    assert set(loaded) == EVERY
    rows = {PolicyRef(r["method"], r["level"], r["draw"]): r for r in json.loads((run / "results.json").read_text())["rows"]
            if r["attack"] == "none"}

    class Via:  # run_episodes feeds the float input in [0, 1]; the policy takes it as the networks' input
        def __init__(self, policy: LoadedPolicy) -> None:
            self.policy = policy

        def act(self, x: torch.Tensor) -> torch.Tensor:
            return torch.from_numpy(self.policy.act(x))

    for ref, policy in loaded.items():
        env = plan.adapter.make(plan.program.main.reward, plan.n_eval, plan.seed_of("eval"), autoreset=False)
        stats = run_episodes(Via(policy), env, plan.adapter.success)
        assert stats.mean == rows[ref]["mean_return"], ref
        assert (policy.method, policy.level, policy.draw, policy.seed) == (ref.method, ref.level, ref.draw, 0)


@pytest.mark.e2e
def test_decisions_and_logits_equal_the_studys_methods_on_raw_observations(loaded, study):
    _, methods, raw, unit = study
    assert raw.dtype == np.uint8 and len(raw) > 100 and unit.dtype == torch.float32
    for ref, policy in loaded.items():
        mine, theirs = methods[ref], policy
        assert theirs.key == mine.key, ref
        assert np.array_equal(theirs.act(raw), mine.decider.act(unit).numpy()), ref
        # No tolerance: both are the same modules with the same weights on the same float input, in one
        # process on one device and thread count, so they compute the same bits.
        with torch.no_grad():
            assert torch.equal(theirs.logits(raw), mine.decider.logits(unit)), ref
    with torch.no_grad():  # and the comparison discriminates: no two methods' logits are alike
        logits = {ref: policy.logits(raw) for ref, policy in loaded.items()}
    refs = list(logits)
    assert not [(a, b) for i, a in enumerate(refs) for b in refs[i + 1:] if torch.allclose(logits[a], logits[b])]


@pytest.mark.e2e
def test_one_observation_a_batch_numpy_and_torch_agree(loaded, study):
    _, _, raw, _ = study
    policy = loaded[PolicyRef("kpr", "two")]
    batch = raw[:64]
    actions = policy.act(batch)
    assert actions.shape == (64,) and actions.dtype == np.int64
    single = [policy.act(o) for o in batch]
    assert all(isinstance(a, np.int64) for a in single) and np.array_equal(np.array(single), actions)
    assert np.array_equal(policy.act(torch.from_numpy(batch)), actions)  # a uint8 tensor: converted the same way
    assert np.array_equal(policy.act(batch.astype(np.float32)), actions)  # floats: already the input in [0, 1]
    assert np.array_equal(policy.predict(batch)[0], actions) and policy.predict(batch)[1] is None
    logits = policy.logits(batch)
    assert logits.shape == (64, 4) and policy.logits(batch[0]).shape == (4,)
    # A batch of one and of 64 run matmuls of different shapes, which may round differently: float32 rounding
    # of O(1) logits through a few layers stays far below 1e-5.
    assert torch.allclose(torch.stack([policy.logits(o) for o in batch[:8]]), logits[:8], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match=r"observations must be \(13, 5, 5\)"):
        policy.act(raw[:, :, :4])
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        policy.act(batch.astype(np.float32) * 255)


@pytest.mark.e2e
def test_kpr_logits_have_a_gradient_that_attacks_use(loaded, study):
    _, _, raw, _ = study
    for ref in (PolicyRef("kpr", "two"), PolicyRef("kpr", "one", 1), PolicyRef("kpr_at", "two")):
        policy = loaded[ref]
        x = policy.unit(raw[:32]).requires_grad_(True)
        loss = F.cross_entropy(policy.logits(x), torch.from_numpy(policy.act(x)))
        (grad,) = torch.autograd.grad(loss, x)
        assert grad.abs().sum() > 0, ref
    policy = loaded[PolicyRef("kpr", "two")]
    x = policy.unit(raw[:32])
    label = torch.from_numpy(policy.logits(x).argmax(dim=1).numpy())
    adv = make_attack("fgsm", 0.01, torch.Generator())(policy.logits, x)  # target = self, through the GNN and the VAE
    assert (adv - x).abs().max() <= 0.01 + 1e-6 and not torch.equal(adv, x)
    with torch.no_grad():  # a step this small is in the linear regime: the loss it ascends goes up
        assert F.cross_entropy(policy.logits(adv), label) > F.cross_entropy(policy.logits(x), label)


@pytest.mark.e2e
def test_the_study_env_and_run_episode(loaded):
    policy = loaded[PolicyRef("kpr", "two")]
    env = policy.make_env()
    assert isinstance(env, StudyEnv) and env.observation_space == policy.observation_space
    check_env(env, skip_render_check=True)
    first, again = run_episode(env, policy, seed=3), run_episode(env, policy, seed=3)
    assert first.total_reward == again.total_reward and np.array_equal(first.actions, again.actions)
    assert 1 <= first.length <= 12 and len(first.actions) == first.length and first.success is not None
    assert first.terminated != first.truncated and first.flips == 0
    obs, _ = env.reset(seed=3)  # the same episode by hand
    for action in first.actions:
        assert action == policy.act(obs)
        obs, *_ = env.step(action)
    cut = run_episode(env, policy, seed=3, max_steps=1)
    assert cut.length == 1 and (cut.truncated or cut.terminated)
    main = loaded[PolicyRef("main")]
    attacked = run_episode(env, policy, seed=3, attack=make_attack("fgsm", 0.25, torch.Generator()), target=main.logits)
    assert 0 <= attacked.flips <= attacked.length
    with pytest.raises(TypeError, match="single gymnasium Env"):
        run_episode(gymnasium.vector.SyncVectorEnv([policy.make_env]), policy)
    with pytest.raises(ValueError, match="do not fit the policy"):
        run_episode(GoalGridEnv(size=7), policy)  # the run's grid is 5x5
    from stable_baselines3.common.evaluation import evaluate_policy  # SB3: the test extra
    mean, _ = evaluate_policy(policy, policy.make_env(seed=0), n_eval_episodes=3, warn=False)
    assert np.isfinite(mean)


@pytest.mark.e2e
def test_unknown_names_list_the_valid_ones(run):
    cases = [(dict(method="kpr_tree"), "it has main, ensemble, adversarial, distillation, mlp_fusion, kpr, kpr_no_state, kpr_at"),
             (dict(method="kpr", level="three"), "kpr has the levels one, two"),
             (dict(method="kpr", level="one"), "pass draw= one of 0, 1"),
             (dict(method="kpr", level="one", draw=2), "its draws are 0, 1"),
             (dict(method="kpr", level="two", draw=0), "it is not sampled"),
             (dict(method="main", level="two"), "main has no level"),
             (dict(method="mlp_fusion", level="one"), "mlp_fusion has the levels two"),
             (dict(method="kpr", seed=7), "its seeds are 0")]
    for kwargs, expected in cases:
        with pytest.raises(UnknownPolicyError) as e:
            load_policy(run, **kwargs)
        assert expected in str(e.value), (kwargs, str(e.value))
        assert isinstance(e.value, RunDirError) and e.value.valid
    assert load_policy(run, "kpr").level == "two"  # no level: the study's last one


def _copy(run: Path, to: Path) -> Path:
    shutil.copytree(run, to, ignore=shutil.ignore_patterns("figures", "logs", "eval"))
    return to


def _artifact(run: Path, kind: str, name: str) -> Path:
    (path,) = [p for p in (run / kind).glob(f"{name}-*.pt") if p.name.rsplit("-", 1)[0] == name]
    return path


@pytest.mark.e2e
def test_a_deleted_or_damaged_artifact_is_a_typed_error_naming_the_file(run, tmp_path):
    copy = _copy(run, tmp_path / "run")
    kpr = _artifact(copy, "fusion", "kpr-two")
    kpr.unlink()
    with pytest.raises(MissingArtifactError) as e:
        load_policy(copy, "kpr", "two")
    assert e.value.path == kpr and str(kpr) in str(e.value) and "fusion network of kpr level='two'" in str(e.value)
    assert "rerun `kprc run" in str(e.value)
    load_policy(copy, "kpr_no_state")  # what does not read the file still loads

    vae = _artifact(copy, "fusion", "vae")
    vae.write_bytes(vae.read_bytes()[:100])  # truncated
    with pytest.raises(MissingArtifactError, match="the state VAE cannot be read back") as e:
        load_policy(copy, "kpr_at", "two")
    assert e.value.path == vae and vae.exists()  # reported, never moved aside nor rebuilt
    load_policy(copy, "mlp_fusion")  # no state node

    t6 = _artifact(copy, "policies", "T6")
    t6.unlink()
    with pytest.raises(MissingArtifactError, match="the trained policy 'T6' is missing") as e:
        load_policy(copy, "main")  # every policy of the study is bound, as the study binds them
    assert e.value.path == t6
    assert not list((copy / "policies").glob("T6-*.pt"))  # nothing was trained


@pytest.mark.e2e
def test_an_artifact_changed_since_the_run_is_a_typed_error(run, tmp_path):
    from test_store import flip_a_weight

    copy = _copy(run, tmp_path / "run")
    for name, kind, method in (("kpr-two", "fusion", "kpr"), ("T3", "policies", "main")):  # every load binds T3
        path = _artifact(copy, kind, name)
        flip_a_weight(path)  # still a valid checkpoint, not the one the run wrote
        with pytest.raises(MissingArtifactError, match="its SHA-256 .* is not the .* recorded") as e:
            load_policy(copy, method, "two" if method == "kpr" else None)
        assert e.value.path == path and "rerun `kprc run" in str(e.value) and path.exists()  # never moved aside


@pytest.mark.e2e
def test_a_changed_program_is_named_as_the_reason(run, tmp_path):
    changed = tmp_path / "api.kpr"
    changed.write_text(PROGRAM.replace('{ reward = 10 * reach(shape=star) - 1 }', '{ reward = 9 * reach(shape=star) - 1 }'))
    with pytest.raises(MissingArtifactError) as e:
        load_policy(run, "kpr", "two", program=changed)
    text = str(e.value)
    assert e.value.path.name.startswith("T3-") and "another key" in text and f"{changed} has changed since the run" in text


@pytest.mark.e2e
def test_a_run_directory_that_cannot_say_what_made_it(run, tmp_path):
    with pytest.raises(RunDirError, match="not a finished run"):
        load_policy(tmp_path, "kpr")
    copy = _copy(run, tmp_path / "old")
    results = json.loads((copy / "results.json").read_text())
    del results["source"]  # a results.json written before runs recorded their source
    (copy / "results.json").write_text(json.dumps(results))
    with pytest.raises(RunDirError, match="does not record which .kpr file made it") as e:
        load_policy(copy, "kpr")
    assert f"--out {copy}" in str(e.value) and not isinstance(e.value, MissingArtifactError)
    assert load_policy(copy, "kpr", program=run.parent / "api.kpr").level == "two"
    (copy / "results.json").write_text("{}")
    with pytest.raises(RunDirError, match="not a results file of this version"):
        load_policy(copy, "kpr")


def test_import_runtime_imports_no_torch_until_the_api_is_used():
    code = ("import sys, runtime; assert 'torch' not in sys.modules, 'torch imported';"
            "runtime.load_policy; assert 'torch' in sys.modules and 'runtime.api' in sys.modules;"
            "assert set(runtime.__all__) <= set(dir(runtime))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
