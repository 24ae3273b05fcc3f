"""`runtime.exec.executor`: worker processes do not outlive a study killed by a signal its pool cannot see."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT

SCRIPT = """
import sys, time, os
from runtime.exec.local import LOCAL

def job(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    folder = sys.argv[1]
    LOCAL.run(job, [f"{folder}/a", f"{folder}/b"], 2, lambda j, r: None)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie waiting for its reaper has exited too
        return f.read().split()[2] != "Z"


@pytest.mark.e2e
def test_workers_exit_when_the_parent_is_killed(tmp_path: Path):
    script = tmp_path / "study.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env)
    deadline = time.time() + 60
    while time.time() < deadline and not ((tmp_path / "a").exists() and (tmp_path / "b").exists()):
        time.sleep(0.2)
    workers = [int((tmp_path / n).read_text()) for n in "ab"]
    assert all(_alive(w) for w in workers)
    os.kill(parent.pid, signal.SIGKILL)  # the parent alone: its workers are not signalled
    parent.wait()
    deadline = time.time() + 15
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)


TENSORS = """
import sys, threading
import torch
from runtime.exec.local import LOCAL

def scaled(job):
    weights, factor = job
    return {"w": weights * factor}

if __name__ == "__main__":
    got = {}
    LOCAL.run(scaled, [(torch.ones(1000), 2.0), (torch.ones(1000), 3.0)], 2, lambda j, r: got.update({j[1]: r}))
    assert got[2.0]["w"].sum().item() == 2000.0 and got[3.0]["w"].sum().item() == 3000.0, got
    servers = [t.name for t in threading.enumerate() if "_serve" in t.name]
    print("servers:", servers)
"""


@pytest.mark.e2e
def test_tensors_cross_to_and_from_workers_as_copies_without_a_descriptor_server(tmp_path: Path):
    """Jobs and results holding tensors arrive whole, and no process of the run serves file descriptors:
    torch's sharing reductions start a socket server thread whose handshake with a worker ended by
    Ctrl-C printed a ConnectionResetError traceback on the run's console."""
    script = tmp_path / "tensors.py"
    script.write_text(TENSORS)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    assert "servers: []" in done.stdout
