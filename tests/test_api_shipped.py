"""`runtime.api` on every study the repository ships: each policy of its smoke run loads and acts, from
another working directory than the run's; the artifacts' keys and the imported modules do not depend
on how the ``.kpr`` file's path was spelled or on what else is on the import path.

The smoke runs are conftest's `smoke_run`, which the shipped studies' own tests (test_run.py,
test_user_env.py, test_foodcourt_study.py, test_atari_study.py) read too: the loading is all this file adds.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SHIPPED, program_of
from runtime import list_policies, load_policy
from runtime.policy.bind import bind
from runtime.study.plan import make_plan
from runtime.study.policies import train_job


@pytest.mark.parametrize("relative", SHIPPED)
def test_every_policy_of_every_shipped_study_loads_and_acts(relative, smoke_run, tmp_path, monkeypatch):
    run = smoke_run(relative)  # `kprc run <relative> --budget smoke`, typed from the repository root
    monkeypatch.chdir(tmp_path)
    refs = list_policies(run)
    assert refs and {r.method for r in refs} >= {"main", "kpr"}
    obs = None
    for ref in refs:
        policy = load_policy(run, ref.method, ref.level, draw=ref.draw)
        if obs is None:  # an observation of the env, as the env emits it
            env = policy.make_env()
            obs = env.reset(seed=0)[0]
            env.close()
        action = policy.act(obs)
        assert 0 <= int(action) < policy.n_actions, ref
        assert tuple(policy.logits(obs).shape) == (policy.n_actions,), ref


def test_the_keys_do_not_depend_on_how_the_kpr_path_is_spelled(tmp_path, monkeypatch):
    """A user env's keys carried its vocabulary's description, ``declared in <the path as typed>``:
    `load_policy`, which compiles the absolute path the run recorded, found none of a run typed with a
    relative one, and the same file run from its own folder retrained everything."""
    def key(spelled, cwd) -> str:
        monkeypatch.chdir(cwd)
        program = program_of(Path(spelled))
        plan = make_plan(program, out=tmp_path, budget="smoke")
        return train_job(plan, program.main).artifact.path.name

    relative = "examples/cartpole/cartpole.kpr"
    keys = {key(relative, ROOT), key(ROOT / relative, tmp_path), key("cartpole.kpr", ROOT / "examples" / "cartpole")}
    assert len(keys) == 1, keys


def test_a_rule_module_is_imported_from_the_kpr_files_folder_before_the_rest_of_the_path(tmp_path, monkeypatch):
    """As a user env's entry module is: a Python session whose path holds another module of that name
    first (a notebook in a folder with its own rules file) binds the run's rule, not that one."""
    ours, theirs = tmp_path / "study", tmp_path / "elsewhere"
    for folder, action in ((ours, 0), (theirs, 3)):
        folder.mkdir()
        (folder / "shadowed_rules.py").write_text(
            f"import numpy as np\n\ndef act(obs):\n    return np.eye(4)[np.full(len(obs), {action})]\n")
    monkeypatch.syspath_prepend(str(theirs))  # sys.path is restored afterwards
    monkeypatch.delitem(sys.modules, "shadowed_rules", raising=False)
    text = (ROOT / "tests" / "data" / "tiny.kpr").read_text().replace(
        "{ reward = 10 * reach(color=orange) - 1 }",
        '{\n    reward = 10 * reach(color=orange) - 1\n    policy = rule("shadowed_rules:act")\n}')
    program = program_of(text, str(ours / "study.kpr"))
    try:
        bound = bind(program, program.tasks["T2"], np.zeros((2, 13, 5, 5), np.float32))
        assert bound.net.probabilities(np.zeros((2, 13, 5, 5), np.float32)).argmax(axis=1).tolist() == [0, 0]
    finally:
        sys.modules.pop("shadowed_rules", None)


def test_an_edited_rule_module_gets_a_new_key(tmp_path, monkeypatch):
    """A rule's key holds its module's source digest: an edited rule is evaluated again (its old
    evaluation cells were reused, and `load_policy` used the new rule beside the old results)."""
    rules = tmp_path / "edited_rules.py"
    text = (ROOT / "tests" / "data" / "tiny.kpr").read_text().replace(
        "{ reward = 10 * reach(color=orange) - 1 }",
        '{\n    reward = 10 * reach(color=orange) - 1\n    policy = rule("edited_rules:act")\n}')
    program = program_of(text, str(tmp_path / "study.kpr"))
    probe = np.zeros((2, 13, 5, 5), np.float32)

    def key(action: int) -> str:
        rules.write_text(f"import numpy as np\n\ndef act(obs):\n    return np.eye(4)[np.full(len(obs), {action})]\n")
        monkeypatch.delitem(sys.modules, "edited_rules", raising=False)  # a new run imports it afresh
        return bind(program, program.tasks["T2"], probe).key

    try:
        assert key(0) == key(0) != key(3)
    finally:
        sys.modules.pop("edited_rules", None)
