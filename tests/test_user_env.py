"""Environments from outside the package (issue 13, item 1): a vocabulary declared in the .kpr file's own
`env` block, or given by an installed package's `kprlang.environments` entry point, checked by `kprc check`
as the built-in ones are, without importing the environment (nor torch, nor the runtime).

The positioned diagnostics of malformed declarations are golden cases (tests/golden/E121*.kpr, E122.kpr,
E105_declared.kpr, E106_declared.kpr, E104_entry.kpr, declared_ok.kpr); this file tests what they cannot:
the vocabulary the checker builds, and entry points (a throw-away distribution on ``sys.path``).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, program_of
from kprlang import compile_text, registry, vocab

DECLARED = """\
env mygame "MyGame-v0" {
    actions = [left, right, jump]
    observation = vector
    eps = 0.05
    size = 9
    speed = 1.5
    hard = true
    mode = "easy"
    event coin(color = [gold, silver]) "a coin is picked up"
    event level(n = [1, 2, 3])
    event score(n: int): value
    event alive
}
main TM "m" { reward = 10 * coin(color=gold) + score(7) + alive }
task T1 "a" { reward = coin(silver) + level(n=2) - 1 }
rules high { r1: TM -> T1 }
"""


def _codes(text: str) -> list[tuple[str, int, int]]:
    return [(d.code, d.span.line, d.span.col) for d in compile_text(text, "t.kpr").diagnostics]


def test_a_declared_env_becomes_a_vocabulary_in_the_ir():
    result = compile_text(DECLARED, "t.kpr")
    assert list(result.diagnostics) == []
    env = result.program.env
    assert (env.name, env.gym_id, env.source, env.n_actions) == ("mygame", "MyGame-v0", "file", 3)
    assert env.action_meanings == ("left", "right", "jump")
    assert env.params == {"size": 9, "speed": 1.5, "hard": True, "mode": "easy"}
    v = env.vocab
    assert isinstance(v, vocab.EnvVocab) and v.observation == "vector" and v.entry is None
    coin, level, score, alive = v.events
    assert (coin.args[0].values, coin.args[0].type, coin.positional, coin.doc) == (
        ("gold", "silver"), "str", True, "a coin is picked up")
    assert (level.args[0].values, level.args[0].type) == ((1, 2, 3), "int")
    assert (score.kind, score.args[0].any_value, score.args[0].type) == ("value", True, "int")
    assert (alive.kind, alive.args) == ("flag", ())
    assert [p.type for p in v.params] == ["int", "float", "bool", "str"]
    # the experiment's defaults are the declaration's
    exp = result.program.experiment
    assert (exp.eps, exp.eps_sweep, exp.attacks) == (0.05, (0.025, 0.05, 0.1, 0.25), registry.PAPER_ATTACKS)
    assert str(result.program.main.reward) == "+10*coin(color=gold) +1*score(n=7) +1*alive()"


def test_an_entry_instead_of_an_id_and_actions_by_count():
    text = DECLARED.replace('"MyGame-v0" {', '{\n    entry = "mygame.envs:Game"').replace(
        "actions = [left, right, jump]", "actions = 4")
    env = program_of(text, "t.kpr").env
    assert (env.gym_id, env.vocab.entry, env.action_meanings) == ("", "mygame.envs:Game",
                                                                  ("ACTION_0", "ACTION_1", "ACTION_2", "ACTION_3"))
    bad = DECLARED.replace('"MyGame-v0" {', '{\n    entry = "not a reference"')
    assert _codes(bad) == [("E121", 2, 13)]  # at the value
    assert _codes(DECLARED.replace('"MyGame-v0" ', "")) == [("E121", 1, 5)]  # neither an id nor an entry: at the name


def test_declared_event_errors_do_not_cascade_into_the_rewards_using_them():
    text = DECLARED.replace("event alive", "event alive: often")
    assert _codes(text) == [("E121", 12, 18)]  # not also E105 at `alive` in the main task's reward


def test_settings_of_a_declaration_are_typed_and_not_repeated():
    text = DECLARED.replace("eps = 0.05", "eps = 2\n    eps = 0.1\n    observation = pixels")
    codes = _codes(text)
    assert ("E107", 4, 11) in codes  # eps outside [0, 1]
    assert ("E101", 5, 5) in codes  # eps set twice
    assert ("E101", 6, 5) in codes  # observation set twice (first on line 3)


# ---- entry points ---------------------------------------------------------------------------------


def _install(root: Path, module: str, body: str, entry: str = "mygame = mygame_vocab:VOCAB") -> None:
    """A distribution `mygame-kpr` with one `kprlang.environments` entry point, importable from ``root``."""
    (root / f"{module}.py").write_text(textwrap.dedent(body))
    info = root / "mygame_kpr-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mygame-kpr\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[kprlang.environments]\n{entry}\n")


VOCAB_MODULE = """\
from kprlang.vocab import EnvVocab, EventArg, EventSig, Param

VOCAB = EnvVocab(
    name="mygame", gym_id="MyGame-v0", action_meanings=("left", "right"),
    events=(EventSig(name="coin", args=(EventArg(name="color", values=("gold", "silver")),), positional=True),),
    params=(Param(name="size", type="int", default=7, min=3, max=20),),
    default_learner="dqn", eps=0.02, eps_sweep=(0.01, 0.02), attacks=("fgsm",), paper_episodes=50,
    observation="vector",
)


def make():
    return VOCAB
"""

PACKAGED = 'env mygame { size = 9 }\nmain TM "m" { reward = 10 * coin(gold) - 1 }\n'


def test_an_entry_point_gives_the_vocabulary(tmp_path, monkeypatch):
    _install(tmp_path, "mygame_vocab", VOCAB_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "mygame" in registry.entry_point_names()
    result = compile_text(PACKAGED, "t.kpr")
    assert list(result.diagnostics) == []
    env = result.program.env
    assert (env.source, env.gym_id, env.params, env.vocab.name) == ("package", "MyGame-v0", {"size": 9}, "mygame")
    assert result.program.experiment.eps == 0.02
    # its settings and events are checked as a built-in env's
    assert _codes(PACKAGED.replace("size = 9", "size = 99").replace("coin(gold)", "coins(gold)")) == [
        ("E107", 1, 21), ("E105", 2, 29)]
    assert _codes('env mygame "Other-v0"\nmain TM "m" { reward = coin(gold) }\n') == [("E116", 1, 12)]


def test_an_entry_point_may_be_a_function_returning_the_vocabulary(tmp_path, monkeypatch):
    _install(tmp_path, "mygame_vocab", VOCAB_MODULE, "mygame = mygame_vocab:make")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert program_of(PACKAGED, "t.kpr").env.vocab.name == "mygame"


@pytest.mark.parametrize("body, entry, words", [
    ("raise ImportError('no module named mygame_sim')\n", "mygame = mygame_vocab:VOCAB",
     "fails: ImportError: no module named mygame_sim"),
    ("VOCAB = {'name': 'mygame'}\n", "mygame = mygame_vocab:VOCAB", "gives a dict, not a kprlang.vocab.EnvVocab"),
    (VOCAB_MODULE, "mygame = mygame_vocab:MISSING", "fails: AttributeError"),
    (VOCAB_MODULE.replace('name="mygame"', 'name="other"'), "mygame = mygame_vocab:VOCAB",
     "gives the vocabulary of env 'other', not 'mygame'"),
])
def test_a_broken_entry_point_is_e121_at_the_env_naming_it(tmp_path, monkeypatch, body, entry, words):
    _install(tmp_path, "mygame_vocab", body, entry)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("mygame_vocab", None)
    (d,) = [d for d in compile_text(PACKAGED, "t.kpr").diagnostics if d.code != "W207"]
    assert (d.code, d.span.line, d.span.col, d.span.end_col) == ("E121", 1, 5, 11)
    assert f"'{entry}' (package mygame-kpr)" in d.message and words in d.message
    sys.modules.pop("mygame_vocab", None)


def test_check_imports_no_torch_nor_the_runtime_for_a_declared_or_packaged_env(tmp_path):
    _install(tmp_path, "mygame_vocab", VOCAB_MODULE)
    (tmp_path / "declared.kpr").write_text(DECLARED)
    (tmp_path / "packaged.kpr").write_text(PACKAGED + 'task T1 "a" { reward = coin(silver) }\nrules h { r: TM -> T1 }\n')
    code = ("import sys; from kprlang.cli import main; rc = main(['check', '--strict', *sys.argv[1:]]);"
            "assert 'torch' not in sys.modules, 'torch imported';"
            "assert not [m for m in sys.modules if m.split('.')[0] in ('runtime', 'gymnasium')], 'runtime imported';"
            "sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, "declared.kpr", "packaged.kpr"], cwd=tmp_path,
                       capture_output=True, text=True, env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stdout + r.stderr


# ---- the runtime: info["events"], the batch, check_env (runtime.envs.user) -------------------------

CARTPOLE = ROOT / "examples" / "cartpole" / "cartpole.kpr"

LINE_ENV = """\
import gymnasium
import numpy as np
from gymnasium import spaces


class Line(gymnasium.Env):
    \"\"\"A walk on 0..4 from 2: action 1 right, 0 left; `at(pos)` every step, `edge` at 0 or 4 (the end).\"\"\"

    def __init__(self, report="good", length=4):
        self.report, self.length = report, length
        self.observation_space = spaces.Box(0.0, float(length), shape=(1,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = 2
        return np.array([self.pos], np.float32), {}

    def step(self, action):
        self.pos += 1 if action == 1 else -1
        end = self.pos in (0, self.length)
        events = [{"name": "at", "args": {"pos": self.pos}}] + ([{"name": "edge", "value": 1}] if end else [])
        info = {"events": events}
        if self.report == "undeclared":
            info = {"events": [{"name": "teleport"}]}
        elif self.report == "none":
            info = {}
        return np.array([self.pos], np.float32), 0.0, end, False, info


class Outside(Line):
    \"\"\"Observations outside its own space: what check_env complains about.\"\"\"

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        return obs + 10.0, info
"""

LINE_KPR = """\
env line {
    entry = "line_env:%s"
    actions = 2
    report = "%s"
    event at(pos = [0, 1, 2, 3, 4])
    event edge
}
main TM "reach an edge" { reward = 10 * edge - 1 }
task T1 "stay right" { reward = at(pos=3) + at(4) }
rules high { r1: TM -> T1 }
"""


def _line_program(tmp_path: Path, cls: str = "Line", report: str = "good"):
    (tmp_path / "line_env.py").write_text(LINE_ENV)
    sys.modules.pop("line_env", None)  # another test's folder's
    kpr = tmp_path / "line.kpr"
    kpr.write_text(LINE_KPR % (cls, report))
    from kprlang import compile_file

    result = compile_file(kpr)
    assert result.program is not None, result.diagnostics
    return result.program


def _sig_vocab() -> vocab.EnvVocab:
    return program_of(DECLARED, "t.kpr").env.vocab


@pytest.mark.parametrize("info, words", [
    ({}, "info has no 'events'"),
    ({"events": {"coin": 1}}, "info['events'] is a dict, not a list"),
    ({"events": [{"name": "teleport"}]}, "reports event 'teleport', which the declaration does not list"),
    ({"events": [{"name": "coin"}]}, "event 'coin' lacks argument(s) color"),
    ({"events": [{"name": "coin", "args": {"color": "gold", "size": 2}}]}, "reports argument(s) size, which it does not"),
    ({"events": [{"name": "coin", "args": {"color": "bronze"}}]}, "argument 'color' is 'bronze', not one of the declared"),
    ({"events": [{"name": "level", "args": {"n": "2"}}]}, "argument 'n' is '2', not an int"),
    ({"events": [{"name": "score", "args": {"n": 1}}]}, "event 'score' is a value event and gives no 'value'"),
    ({"events": [{"name": "alive", "value": 2.5}]}, "event 'alive' is a flag and has value 2.5"),
    ({"events": [{"name": "alive", "when": 3}]}, "event 'alive' has key(s) when"),
])
def test_info_events_that_break_the_declaration_are_errors_naming_env_event_and_step(info, words):
    from runtime.envs.user import EnvReportError, parse_events
    from runtime.study import RunError

    with pytest.raises(EnvReportError) as e:
        parse_events(info, _sig_vocab(), "batch step 7, env 1, episode step 3")
    assert isinstance(e.value, RunError)  # `kprc run` prints it, never a traceback
    assert str(e.value).startswith("env mygame, batch step 7, env 1, episode step 3")
    assert words in str(e.value)


def test_info_events_read_as_the_rewards_say():
    from runtime.envs.user import compile_user_reward, parse_events

    v = _sig_vocab()
    report = [parse_events({"events": [{"name": "coin", "args": {"color": "gold"}}, {"name": "alive", "value": True},
                                       {"name": "score", "args": {"n": 7}, "value": 2.5},
                                       {"name": "score", "args": {"n": 3}, "value": 4.0}]}, v, "s"),
              parse_events({"events": []}, v, "s")]
    main = program_of(DECLARED, "t.kpr").main.reward  # 10 coin(gold) + score(7) + alive
    assert compile_user_reward(main, v)(report).tolist() == [13.5, 0.0]


def test_the_batch_computes_task_rewards_from_events_and_autoresets(tmp_path, monkeypatch):
    from runtime.envs.user import UserEnvAdapter

    monkeypatch.syspath_prepend(str(tmp_path))
    program = _line_program(tmp_path)
    adapter = UserEnvAdapter.for_program(program)
    assert (adapter.observation_space.low.tolist(), adapter.observation_space.high.tolist()) == ([0.0], [1.0])
    env = adapter.make(program.tasks["T1"].reward, 2, seed=0)
    obs, _ = env.reset()
    assert obs.tolist() == [[0.5], [0.5]]  # pos 2 of [0, 4], mapped into [0, 1]
    obs, r, term, trunc, info = env.step(np.array([1, 0]))
    assert r.tolist() == [1.0, 0.0] and obs.tolist() == [[0.75], [0.25]]
    obs, r, term, trunc, info = env.step(np.array([1, 0]))  # env 0 at 4, env 1 at 0: both end
    assert r.tolist() == [1.0, 0.0] and term.tolist() == [True, True]
    assert info["final_obs"].tolist() == [[1.0], [0.0]] and obs.tolist() == [[0.5], [0.5]]  # restarted
    main = adapter.make(program.main.reward, 1, seed=0, autoreset=False)
    main.reset()
    assert [main.step(np.array([0]))[1].tolist() for _ in range(3)] == [[-1.0], [9.0], [0.0]]  # done: 0 after
    assert main.done.tolist() == [True]


@pytest.mark.parametrize("report, words", [
    ("undeclared", "env line, batch step 1, env 0, episode step 1: info['events'] reports event 'teleport'"),
    ("none", "env line, batch step 1, env 0, episode step 1: info has no 'events'"),
])
def test_a_batch_step_whose_events_break_the_declaration_stops_with_the_step(tmp_path, monkeypatch, report, words):
    from runtime.envs.user import EnvReportError, UserEnvAdapter

    monkeypatch.syspath_prepend(str(tmp_path))
    program = _line_program(tmp_path, report=report)
    env = UserEnvAdapter.for_program(program).make(program.main.reward, 2, seed=0)
    env.reset()
    with pytest.raises(EnvReportError, match=words.replace("[", r"\[").replace("]", r"\]").replace("'", "'")):
        env.step(np.array([0, 0]))


def test_an_env_that_cannot_be_made_or_has_other_actions_is_a_run_error(tmp_path, monkeypatch):
    from runtime.envs.user import EnvReportError, UserEnvAdapter

    monkeypatch.syspath_prepend(str(tmp_path))
    program = _line_program(tmp_path, cls="Nowhere")
    with pytest.raises(EnvReportError, match="env line: cannot make line_env:Nowhere .*AttributeError"):
        UserEnvAdapter.for_program(program).observation_space
    program = _line_program(tmp_path)
    wrong = program.env.vocab.model_copy(update={"action_meanings": ("a", "b", "c")})
    with pytest.raises(EnvReportError, match="its action space is Discrete\\(2\\), the declaration says 3"):
        UserEnvAdapter(dict(program.env.params), wrong, tmp_path).make_one()


def test_check_env_complaints_become_run_log_notes_not_a_crash(tmp_path, monkeypatch):
    from runtime.envs.user import UserEnvAdapter

    monkeypatch.syspath_prepend(str(tmp_path))
    good = UserEnvAdapter.for_program(_line_program(tmp_path)).notes()
    assert not [n for n in good if "error" in n]
    notes = UserEnvAdapter.for_program(_line_program(tmp_path, cls="Outside")).notes()
    assert notes and all(n.startswith("env line: gymnasium check_env ") for n in notes)
    assert any("not within the observation space" in n for n in notes), notes
    assert not any("\x1b[" in n for n in notes)


def test_cartpole_example_checks_without_torch():
    code = ("import sys; from kprlang.cli import main; rc = main(['check', '--strict', sys.argv[1]]);"
            "assert 'torch' not in sys.modules, 'torch imported';"
            "assert not [m for m in sys.modules if m.split('.')[0] in ('runtime', 'gymnasium')], 'runtime imported';"
            "sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(CARTPOLE)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_cartpole_example_runs_end_to_end_at_smoke_budget(smoke_run):
    out = smoke_run("examples/cartpole/cartpole.kpr")  # from the repository root: its env module is not there
    report = (out / "report.md").read_text()
    assert "Environment `cartpole`, budget `smoke`" in report and "| KPR (high) |" in report and "| PGD |" in report
    log = (out / "run.log").read_text()
    assert "env cartpole: gymnasium check_env warning: A Box observation space minimum value is -infinity" in log
    import json

    results = json.loads((out / "results.json").read_text())
    assert results["env"] == "cartpole"
    assert {row["method"] for row in results["rows"]} >= {"main", "kpr"}
    # Deployed from Python on the env's own observations: raw ones are refused, mapped ones act.
    import gymnasium

    from runtime import load_policy
    from runtime.envs.user import to_unit_box

    policy = load_policy(out, "kpr")
    raw = np.array([0.01, -0.4, -0.02, 0.3], np.float32)  # the cart's position/velocity, the pole's angle/velocity
    with pytest.raises(ValueError, match=r"policy.from_native\(obs\)"):
        policy.act(raw)
    native = gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    native.low[[0, 2]], native.high[[0, 2]] = [-4.8, -0.41887903], [4.8, 0.41887903]  # CartPole's own bounds
    np.testing.assert_allclose(policy.from_native(raw), to_unit_box(raw, native), rtol=0, atol=1e-6)
    assert policy.act(policy.from_native(raw)) in (0, 1)


def test_every_observation_kind_has_a_budget_family_with_every_budget():
    """Every budget but those the registry keeps for other families (``long``: Atari's)."""
    from runtime.study.budgets import FAMILIES
    from runtime.envs.user import budget_family

    for kind in ("vector", "image", "grid"):
        family = budget_family(_sig_vocab().model_copy(update={"observation": kind}))
        assert set(FAMILIES[family]) == {n for n in registry.BUDGETS if family in registry.BUDGET_FAMILIES.get(n, (family,))}


def test_a_registered_gymnasium_id_is_made_and_must_report_its_events():
    from runtime.envs.user import EnvReportError, UserEnvAdapter

    text = ('env cp "CartPole-v1" {\n    actions = 2\n    max_episode_steps = 20\n    event alive\n}\n'
            'main TM "m" { reward = alive }\n')
    program = program_of(text, "t.kpr")
    adapter = UserEnvAdapter.for_program(program)
    assert adapter.observation_space.shape == (4,) and adapter.max_episode_steps == 20  # the setting: the cap
    env = adapter.make(program.main.reward, 1, seed=0)
    env.reset()
    with pytest.raises(EnvReportError, match="env cp, batch step 1, env 0, episode step 1: info has no 'events'"):
        env.step(np.array([0]))  # gymnasium's own CartPole reports no events
    import hashlib
    import inspect

    from gymnasium.envs.classic_control import cartpole

    source = hashlib.sha256(Path(inspect.getfile(cartpole)).read_bytes()).hexdigest()
    assert adapter.cache_key()["entry_source"] == source  # the registered entry point's module


def test_the_vector_family_trains_mlps_on_the_tasks_own_rewards():
    from runtime.study.budgets import VECTOR_BUDGETS

    for b in VECTOR_BUDGETS.values():
        assert (b.dqn.arch, b.ppo.arch) == ("mlp", "mlp")
        assert not b.ppo.clip_rewards and not b.ppo.episodic_life  # a task reward, no lives
    assert VECTOR_BUDGETS["smoke"].env_caps == {"max_episode_steps": 64}


def test_a_packaged_env_runs_through_the_same_adapter(tmp_path, monkeypatch):
    """A package's entry point gives the vocabulary (with its ``entry`` class); the .kpr names it only."""
    from runtime.envs.user import UserEnvAdapter

    (tmp_path / "line_env.py").write_text(LINE_ENV)
    sys.modules.pop("line_env", None)
    _install(tmp_path, "line_vocab", """\
        from kprlang.vocab import EnvVocab, EventArg, EventSig

        VOCAB = EnvVocab(name="line", gym_id="", entry="line_env:Line", action_meanings=("left", "right"),
                         events=(EventSig(name="at", args=(EventArg(name="pos", values=(0, 1, 2, 3, 4), type="int"),),
                                          positional=True), EventSig(name="edge")),
                         params=(), default_learner="dqn", eps=0.05, eps_sweep=(0.05,), attacks=("fgsm",),
                         paper_episodes=10, observation="vector")
        """, "line = line_vocab:VOCAB")
    monkeypatch.syspath_prepend(str(tmp_path))
    program = program_of('env line\nmain TM "m" { reward = 10 * edge - 1 }\n', str(tmp_path / "p.kpr"))
    assert program.env.source == "package"
    env = UserEnvAdapter.for_program(program).make(program.main.reward, 1, seed=0, autoreset=False)
    env.reset()
    assert [env.step(np.array([1]))[1].tolist() for _ in range(2)] == [[-1.0], [9.0]]


def test_the_parser_builds_env_blocks_as_lark_does():
    from kprlang.parser import _parse, parse_text

    for text in (DECLARED, PACKAGED, 'env e { actions = 1, event a, event b(x: int): value "d", event c(y = [1, 2],) }'):
        assert parse_text(text, "t.kpr") == _parse(text, "t.kpr", fast=False)


def test_the_cache_key_follows_the_entry_modules_source(tmp_path, monkeypatch):
    from runtime.envs.user import UserEnvAdapter

    monkeypatch.syspath_prepend(str(tmp_path))
    program = _line_program(tmp_path)
    before = UserEnvAdapter.for_program(program).cache_key()
    assert before["entry_source"] is not None and before["vocab"]["name"] == "line"
    (tmp_path / "line_env.py").write_text(LINE_ENV + "\n# an edit\n")
    assert UserEnvAdapter.for_program(program).cache_key()["entry_source"] != before["entry_source"]


DOT_ENV = """\"\"\"A dot on a 64x64 RGB canvas: move it left/right/up/down to the green goal cell.\"\"\"
import gymnasium
import numpy as np
from gymnasium import spaces


class Dot(gymnasium.Env):
    def __init__(self, size: int = 8, max_steps: int = 40):
        self.size, self.max_steps = size, max_steps
        self.observation_space = spaces.Box(0, 255, (3, 64, 64), np.uint8)
        self.action_space = spaces.Discrete(4)

    def _obs(self):
        img = np.zeros((3, 64, 64), np.uint8)
        c = 64 // self.size
        gy, gx = self.goal
        img[1, gy * c:(gy + 1) * c, gx * c:(gx + 1) * c] = 255
        y, x = self.pos
        img[0, y * c:(y + 1) * c, x * c:(x + 1) * c] = 255
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = tuple(self.np_random.integers(0, self.size, 2))
        self.goal = tuple(self.np_random.integers(0, self.size, 2))
        self.t = 0
        return self._obs(), {"events": []}

    def step(self, action):
        dy, dx = [(0, -1), (0, 1), (-1, 0), (1, 0)][int(action)]
        y, x = self.pos
        self.pos = (min(max(y + dy, 0), self.size - 1), min(max(x + dx, 0), self.size - 1))
        self.t += 1
        events = [{"name": "moved", "args": {"way": ["left", "right", "up", "down"][int(action)]}}]
        done = self.pos == self.goal
        if done:
            events.append({"name": "reached"})
        return self._obs(), 0.0, done, self.t >= self.max_steps, {"events": events}
"""

DOT_KPR = """env dot {
    entry = "dot_env:Dot"
    actions = [left, right, up, down]
    observation = image
    event moved(way = [left, right, up, down]) "the dot moved"
    event reached "the dot is on the goal"
}
main TM "reach the goal" { reward = 10 * reached - 0.1 }
task L "go left" { reward = moved(way=left) }
task R "go right" { reward = moved(way=right) }
rules r { r1: TM -> L | R }
experiment { methods = [main, kpr], attacks = [fgsm] }
"""


@pytest.mark.e2e
def test_an_image_env_of_your_own_runs_end_to_end_with_the_conv_networks(tmp_path):
    """uint8 frames: stored as they are, Nature CNN policies, the image VAE as the state node, and a
    deployed policy that acts on the env's own frames."""
    (tmp_path / "dot_env.py").write_text(DOT_ENV)
    (tmp_path / "dot.kpr").write_text(DOT_KPR)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "kprlang.cli", "run", str(tmp_path / "dot.kpr"), "--budget", "smoke",
                        "--out", str(out), "--no-progress"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "| KPR (r) |" in (out / "report.md").read_text()
    assert "of 32 units active" in (out / "run.log").read_text()  # latent_dim 32: the image VAE
    from runtime import load_policy

    sys.path.insert(0, str(tmp_path))
    try:
        policy = load_policy(out, "kpr")
        assert policy.observation_space.shape == (3, 64, 64) and policy.observation_space.dtype == np.uint8
        frame, _ = policy.make_env().reset(seed=0)
        assert frame.dtype == np.uint8 and policy.act(frame) in range(4)
        import torch
        from runtime.fusion.vae import ConvVAE

        assert all(any(isinstance(m, torch.nn.Conv2d) for m in aux.modules()) for aux in policy.decider.aux)
        assert isinstance(policy.decider.encoder, ConvVAE)
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("dot_env", None)
