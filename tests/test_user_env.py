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

import pytest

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
    assert (exp.eps, exp.eps_sweep, exp.attacks) == (0.05, (0.025, 0.05, 0.1, 0.25), tuple(registry.ATTACKS))
    assert str(result.program.main.reward) == "+10*coin(color=gold) +1*score(n=7) +1*alive()"


def test_an_entry_instead_of_an_id_and_actions_by_count():
    text = DECLARED.replace('"MyGame-v0" {', '{\n    entry = "mygame.envs:Game"').replace(
        "actions = [left, right, jump]", "actions = 4")
    env = compile_text(text, "t.kpr").program.env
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
    assert compile_text(PACKAGED, "t.kpr").program.env.vocab.name == "mygame"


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
