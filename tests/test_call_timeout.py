"""`rule(...)` and `module(...)` calls that never return (issue 25, item 7): each call of the user's code runs
under a time limit (`kprc run --call-timeout SECONDS`, default 60 s), and one that runs past it ends the run
with a message naming the task, its position in the .kpr file and where the call was stopped; `kprc run`
exits 1 without a traceback, in this process or in a worker process, and keeps what it wrote before.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, program_of

STUCK = """\
import multiprocessing
import time

import numpy as np
import torch


def stuck(obs):
    time.sleep(3600)  # a call blocked on something that never comes


def spin(obs):
    while True:  # and one that swallows what it can
        try:
            time.sleep(3600)
        except Exception:
            pass


def in_workers(obs):
    if multiprocessing.parent_process() is not None:  # a worker process of the run: the evaluation
        time.sleep(3600)
    return np.full((len(obs), 4), 0.25)


class Stuck(torch.nn.Module):
    def forward(self, obs):
        time.sleep(3600)


def make_stuck():
    time.sleep(3600)


def make_stuck_forward():
    return Stuck()
"""

KPR = """\
env goalgrid "kpr/GoalGrid-v0" { size = 5, max_steps = 12 }
main TM "find the orange star" {
    reward = 10 * reach(color=orange, shape=star, letter=T) - 1
    policy = checkpoint("tm.pt")
}
task T2 "stuck" {
    policy = %s
}
rules one { r1: TM -> T2 }
experiment { methods = [main, kpr], attacks = [fgsm], eps_sweep = [0.02], episodes = 8 }
"""


def _write(tmp_path: Path, policy: str) -> Path:
    """The study of `KPR` with T2's ``policy``, its code, and an untrained main policy (nothing to train)."""
    from runtime.policy.checkpoint import build_network, save_checkpoint

    spec = {"arch": "mlp", "in_shape": [13, 5, 5], "hidden": [8], "n_actions": 4}
    save_checkpoint(tmp_path / "tm.pt", build_network(spec), spec)
    (tmp_path / "stuckcode.py").write_text(STUCK)
    sys.modules.pop("stuckcode", None)
    kpr = tmp_path / "stuck.kpr"
    kpr.write_text(KPR % policy)
    return kpr


def _kprc_run(kpr: Path, out: Path, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kprlang.cli", "run", str(kpr), "--budget", "smoke", "--out", str(out),
                           "--no-progress", *flags], capture_output=True, text=True, cwd=kpr.parent, timeout=600)


@pytest.mark.e2e
def test_a_rule_that_never_returns_ends_kprc_run_naming_task_position_and_where_it_stopped(tmp_path):
    kpr = _write(tmp_path, 'rule("stuckcode:stuck")')
    r = _kprc_run(kpr, tmp_path / "run", "--call-timeout", "1")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert (f"kprc run: {kpr}:6:1: task T2: rule 'stuckcode:stuck' did not return within 1 s on a batch of 8 "
            f"observations (stopped at {tmp_path / 'stuckcode.py'}:9); `kprc run --call-timeout SECONDS` sets the "
            "limit") in r.stderr, r.stderr


@pytest.mark.parametrize("policy, words", [
    ('rule("stuckcode:spin")', "task T2: rule 'stuckcode:spin' did not return within 0.5 s on a batch of 8"),
    ('module("stuckcode:make_stuck")', "task T2: module factory 'stuckcode:make_stuck' did not return within 0.5 s"),
    ('module("stuckcode:make_stuck_forward")',
     "task T2: module 'stuckcode:make_stuck_forward' did not return within 0.5 s on a batch of 8 observations"),
])
def test_rules_module_factories_and_modules_that_never_return_are_run_errors(tmp_path, monkeypatch, policy, words):
    from runtime.study import RunError, run_study

    monkeypatch.syspath_prepend(str(tmp_path))
    kpr = _write(tmp_path, policy)
    with pytest.raises(RunError) as e:
        run_study(program_of(kpr), out=tmp_path / "run", budget="smoke", progress=False, call_timeout=0.5)
    assert f"{kpr}:6:1: {words}" in str(e.value), str(e.value)
    assert f"(stopped at {tmp_path / 'stuckcode.py'}:" in str(e.value)
    assert not (tmp_path / "run" / "fusion").exists()  # refused before anything is built


def test_the_limit_holds_in_a_thread_of_the_callers_own():
    """Off the main thread (an API caller's thread) there is no SIGALRM: the watchdog stops the call, and
    nothing is raised in the thread after calls that returned in time."""
    from runtime.policy.bind import RuleError, RulePolicy

    def busy(obs):
        while True:
            pass

    stuck = RulePolicy(busy, 4, "t.kpr:3:1: task T2: rule 'x:busy'", limit=0.3)
    quick = RulePolicy(lambda obs: np.full((len(obs), 4), 0.25), 4, "w", limit=0.3)
    ended: list[BaseException | str] = []

    def calls() -> None:
        try:
            try:
                stuck.probabilities(np.zeros((2, 3), np.float32))
            except RuleError as e:
                ended.append(e)
            for _ in range(100):
                quick.probabilities(np.zeros((2, 3), np.float32))
            time.sleep(0.6)  # past the quick calls' limits
            ended.append("clean")
        except BaseException as e:  # noqa: BLE001 - whatever reached the thread, for the test
            ended.append(e)

    thread = threading.Thread(target=calls, daemon=True)
    thread.start()
    thread.join(60)
    assert not thread.is_alive()
    assert len(ended) == 2 and ended[1] == "clean", ended
    assert "t.kpr:3:1: task T2: rule 'x:busy' did not return within 0.3 s on a batch of 2" in str(ended[0])


def test_a_call_that_returns_in_time_leaves_no_timer_behind():
    import signal

    from runtime.policy.bind import RulePolicy

    policy = RulePolicy(lambda obs: np.full((len(obs), 2), 0.5), 2, "w", limit=5)
    before = signal.getsignal(signal.SIGALRM)
    assert policy.probabilities(np.zeros((3, 1), np.float32)).shape == (3, 2)
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) is before


@pytest.mark.e2e
def test_a_rule_stuck_in_a_worker_process_ends_the_run_and_keeps_what_was_built(tmp_path):
    kpr = _write(tmp_path, 'rule("stuckcode:in_workers")')
    out = tmp_path / "run"
    r = _kprc_run(kpr, out, "--call-timeout", "2")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert f"{kpr}:6:1: task T2: rule 'stuckcode:in_workers' did not return within 2 s" in r.stderr, r.stderr
    assert f"(stopped at {tmp_path / 'stuckcode.py'}:22)" in r.stderr
    # what the run built before stays, readable, with nothing half-written beside it
    from runtime.policy.checkpoint import read_checkpoint

    fitted = sorted((out / "fusion").glob("kpr-*.pt"))
    assert fitted and all(read_checkpoint(p)["state_dict"] for p in fitted)
    assert not list(out.rglob("*.tmp"))  # no temporary file of an atomic write left behind


@pytest.mark.e2e
@pytest.mark.parametrize("value", ["-1", "nan", "inf", "1e300"])
def test_the_limit_is_a_number_of_seconds_up_to_a_week(tmp_path, value):
    r = subprocess.run([sys.executable, "-m", "kprlang.cli", "run", str(ROOT / "tests" / "data" / "tiny.kpr"),
                        "--call-timeout", value, "--out", str(tmp_path / "run")], capture_output=True, text=True,
                       cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"kprc run: --call-timeout must be in [0, 604800] seconds (0: no limit), got {float(value)}" in r.stderr
    assert not (tmp_path / "run").exists()  # refused before the run starts
