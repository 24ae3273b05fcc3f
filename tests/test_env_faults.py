"""A user's env that breaks (issue 25, item 3): its ``reset`` or ``step`` raising, or emitting an observation
of the wrong shape, of no numbers or not finite, stops the run with a message naming the .kpr file's env
declaration, the env and its entry, the value, and where (reset or step, the batch step, the instance),
when it is first seen: `kprc run` exits 1 without a traceback, and what the run wrote before stays.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import program_of

FAULTY_ENV = """\
import gymnasium
import numpy as np
from gymnasium import spaces


class Faulty(gymnasium.Env):
    \"\"\"A walk on 0..4 from 2 that breaks as `fault` says: at reset, or from its second step on.\"\"\"

    def __init__(self, fault="none"):
        self.fault = fault
        self.observation_space = spaces.Box(0.0, 4.0, shape=(1,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.t = 2, 0
        if self.fault == "reset":
            raise ValueError("the reset broke")
        if self.fault == "reset_pair":
            return np.array([2.0], np.float32)
        return np.array([2.0], np.float32), {}

    def step(self, action):
        self.t += 1
        self.pos = min(max(self.pos + (1 if action == 1 else -1), 0), 4)
        obs, info = np.array([self.pos], np.float32), {"events": [{"name": "moved"}]}
        if self.t >= 2:
            if self.fault == "step":
                raise RuntimeError("the step broke")
            if self.fault == "shape":
                obs = np.zeros(4, np.float32)
            if self.fault == "dtype":
                obs = np.array(["abc"])
            if self.fault == "ragged":
                obs = [[1.0], [2.0, 3.0]]
            if self.fault == "nan":
                obs = np.array([np.nan], np.float32)
            if self.fault == "inf":
                obs = np.array([-np.inf], np.float32)
            if self.fault == "info":
                info = None
        return obs, 0.0, False, False, info
"""

FAULTY_KPR = """\
env walk {
    entry = "faulty_env:Faulty"
    actions = 2
    fault = "%s"
    event moved
}
main TM "move" { reward = moved }
task T1 "move too" { reward = 2 * moved }
rules high { r1: TM -> T1 }
"""


def _write(tmp_path: Path, fault: str) -> Path:
    (tmp_path / "faulty_env.py").write_text(FAULTY_ENV)
    sys.modules.pop("faulty_env", None)  # another test's folder's
    kpr = tmp_path / "walk.kpr"
    kpr.write_text(FAULTY_KPR % fault)
    return kpr


S2 = "env walk, batch step 2, env 0, episode step 2: step of faulty_env:Faulty"
"""Where a step's fault is first seen: instance 0 of the batch, on its second step."""


@pytest.mark.parametrize("fault, words", [
    ("reset", ["env walk, batch step 0, env 0, reset: reset of faulty_env:Faulty raised ValueError: the reset broke",
               "faulty_env.py:18)"]),
    ("reset_pair", ["env walk, batch step 0, env 0, reset: reset of faulty_env:Faulty returned [2.], not a tuple "
                    "(observation, info)"]),
    ("step", [f"{S2} raised RuntimeError: the step broke", "faulty_env.py:29)"]),
    ("shape", [f"{S2} returned the observation [0. 0. 0. 0.] of shape (4,); its observation space's is (1,)"]),
    ("dtype", [f"{S2} returned the observation ['abc'] of dtype <U3, not numbers"]),
    ("ragged", [f"{S2} returned the observation [[1.0], [2.0, 3.0]], not an array"]),
    ("nan", [f"{S2} returned the observation [nan], not finite (nan at index (0,))"]),
    ("inf", [f"{S2} returned the observation [-inf], not finite (-inf at index (0,))"]),
    ("info", [f"{S2} returned info None, not a dict"]),
])
def test_a_faulty_env_stops_the_batch_naming_declaration_entry_value_and_step(tmp_path, monkeypatch, fault, words):
    from runtime.envs.user import EnvReportError, UserEnvAdapter
    from runtime.study import RunError

    monkeypatch.syspath_prepend(str(tmp_path))
    kpr = _write(tmp_path, fault)
    program = program_of(kpr)
    env = UserEnvAdapter.for_program(program).make(program.main.reward, 2, seed=0)
    with pytest.raises(EnvReportError) as e:
        env.reset()
        for _ in range(3):
            env.step(np.array([1, 1]))
    msg = str(e.value)
    assert isinstance(e.value, RunError)  # `kprc run` prints it, never a traceback
    assert msg.startswith(f"{kpr}:1:1: env walk, "), msg  # the .kpr file's env declaration
    assert all(w in msg for w in words), msg


def test_a_good_env_passes_the_checks_and_its_observations_are_stored_as_before(tmp_path, monkeypatch):
    from runtime.envs.user import UserEnvAdapter

    monkeypatch.syspath_prepend(str(tmp_path))
    program = program_of(_write(tmp_path, "none"))
    env = UserEnvAdapter.for_program(program).make(program.main.reward, 2, seed=0)
    assert env.reset()[0].tolist() == [[0.5], [0.5]]
    assert env.step(np.array([1, 0]))[0].tolist() == [[0.75], [0.25]]


def _kprc_run(tmp_path: Path, fault: str) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "kprlang.cli", "run", str(_write(tmp_path, fault)), "--budget", "smoke",
                        "--out", str(out), "--no-progress"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    return r, out


@pytest.mark.parametrize("fault, words", [
    ("reset", "env walk, batch step 0, env 0, reset: reset of faulty_env:Faulty raised ValueError: the reset broke"),
    ("nan", f"{S2} returned the observation [nan], not finite"),  # in a worker process
])
@pytest.mark.e2e
def test_kprc_run_on_a_faulty_env_exits_1_with_the_message_and_keeps_the_run_log(tmp_path, fault, words):
    r, out = _kprc_run(tmp_path, fault)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert f"kprc run: {tmp_path / 'walk.kpr'}:1:1: {words}" in r.stderr, r.stderr
    assert "stage policies: start" in (out / "run.log").read_text()  # what the run wrote before stays
