"""`kprc run` stopped by its run directory (a file in the way, a read-only file system, a full disk) or by
Ctrl-C: one line on stderr naming the path and the cause, never a traceback (not even a worker's), and
nothing written before lost."""

import errno
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kprlang.cli import main as kprc

RULES = """import numpy as np

def up(obs):
    p = np.full((len(obs), 4), 0.1)
    p[:, 0] = 0.7
    return p

def right(obs):
    p = np.full((len(obs), 4), 0.1)
    p[:, 3] = 0.7
    return p
"""

STUDY = """env goalgrid "kpr/GoalGrid-v0" { size = 5, max_steps = 12 }

main TM "find the orange star T" {
    reward = 10 * reach(color=orange, shape=star, letter=T) - 1
    policy = rule("failrules:right")
}
task T2 "find the orange object" { reward = 10 * reach(color=orange) - 1  policy = rule("failrules:up") }
task T3 "find the star object"   { reward = 10 * reach(shape=star) - 1  policy = rule("failrules:right") }

rules one { r1: TM -> T2 & T3 }

experiment {
    levels = [one]
    attacks = [square]
    methods = [main, kpr]
}
"""
"""A study with nothing to train (its policies are rules): it reaches the fusion stage in seconds, and
its two fusion models are fitted in worker processes."""


def _study(tmp_path: Path) -> Path:
    (tmp_path / "failrules.py").write_text(RULES)
    path = tmp_path / "study.kpr"
    path.write_text(STUDY)
    return path


def _run(tmp_path: Path, out: Path, capsys) -> tuple[int, str]:
    rc = kprc(["run", str(_study(tmp_path)), "--budget", "smoke", "--out", str(out), "--no-progress"])
    return rc, capsys.readouterr().err


def _one_line(err: str) -> str:
    assert "Traceback" not in err and "Logging error" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_out_naming_a_file_or_a_path_under_a_file(tmp_path, capsys):
    afile = tmp_path / "notes.txt"
    afile.write_text("mine\n")
    for out in (afile, afile / "run"):
        rc, err = _run(tmp_path, out, capsys)
        assert rc == 1
        blocker = "" if out == afile else f": {afile}"
        assert _one_line(err) == f"kprc run: --out {out}{blocker} is a file, not a directory"
        assert afile.read_text() == "mine\n"


def test_a_read_only_file_system(tmp_path, capsys, monkeypatch):
    mount = tmp_path / "ro"  # as if a read-only file system were mounted there
    mount.mkdir()
    out = mount / "runs" / "study"
    real_mkdir = os.mkdir

    def read_only(path, *args, **kwargs):
        if Path(path).parent.is_dir() and Path(path).is_relative_to(mount):  # else ENOENT, as the system says
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", read_only)
    rc, err = _run(tmp_path, out, capsys)
    assert rc == 1
    assert _one_line(err) == f"kprc run: {mount / 'runs'}: cannot make the run directory {out} (Read-only file system)"


def test_a_full_disk_under_the_run_log(tmp_path, capsys, monkeypatch):
    """run.log cannot be appended to: the run stops naming it, without logging's own traceback, and
    what the log said before is still there."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.log").write_text("an earlier run\n")
    real_flush = logging.StreamHandler.flush

    def full(handler):
        if isinstance(handler, logging.FileHandler) and Path(handler.baseFilename).is_relative_to(out):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a write's error: no file named
        real_flush(handler)

    monkeypatch.setattr(logging.StreamHandler, "flush", full)
    rc, err = _run(tmp_path, out, capsys)
    assert rc == 1
    assert _one_line(err).startswith(f"kprc run: {out / 'run.log'}: No space left on device; ")
    assert (out / "run.log").read_text().startswith("an earlier run\n")


def test_a_full_disk_under_an_artifact(tmp_path, capsys, monkeypatch):
    """The first artifact the run writes (the state VAE's) meets a full disk: one line naming it, no
    temporary file left behind, the run log kept, and it says why the run stopped."""
    out = tmp_path / "run"

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    rc, err = _run(tmp_path, out, capsys)
    assert rc == 1
    line = _one_line(err)
    assert line.startswith(f"kprc run: {out / 'fusion' / 'vae-'}") and ": No space left on device; " in line
    assert "rerun the same command to resume" in line
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    log = (out / "run.log").read_text()
    assert "stage fusion: start" in log and "stopped: " in log and "No space left on device" in log


def _worker_importing_torch(pid: int) -> bool:
    """Whether a multiprocessing worker among the children of ``pid`` (not its resource tracker) is
    importing torch (has mapped libtorch, and is still starting: Python code runs for a while after)."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return False
    for child in children:
        try:
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes() and \
                    "libtorch" in Path(f"/proc/{child}/maps").read_text():
                return True
        except OSError:
            pass
    return False


def _as_from_a_terminal() -> None:
    """In the child before exec: SIGINT at its default disposition, as a command typed at a terminal has
    it. A shell without job control starts a background command (`pytest &`, a CI runner) with SIGINT
    ignored, which its children inherit; Python then installs no KeyboardInterrupt handler and the
    run, rightly, ignores Ctrl-C (a clean CI run saw exit 0 here)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt(cmd: list[str], run_log: Path, ready) -> tuple[int, str, str]:
    """Start ``cmd`` in a process group of its own, as from a terminal (`_as_from_a_terminal`), press
    Ctrl-C (SIGINT to the whole group, as a terminal does) once ``ready(pid, new_log)`` holds; its exit
    status, stderr and what it added to run.log."""
    before = run_log.read_text() if run_log.exists() else ""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_as_from_a_terminal,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 240
        while not ready(proc.pid, run_log.read_text()[len(before):] if run_log.exists() else ""):
            assert proc.poll() is None and time.monotonic() < deadline, "the run ended before it was interrupted"
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, err, run_log.read_text()[len(before):]


@pytest.mark.e2e
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the workers through /proc")
def test_ctrl_c_while_workers_start_ends_the_run_in_one_line_and_a_resume_says_what_it_reuses(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "kprlang.cli", "run", str(_study(tmp_path)), "--budget", "smoke", "--out", str(out),
           "--no-progress"]
    # Ctrl-C as the fusion models' workers start (importing torch: where a worker printed its traceback)
    rc, err, log = _interrupt(cmd, out / "run.log", lambda pid, log: "state VAE:" in log and _worker_importing_torch(pid))
    assert rc == 130, err
    assert _one_line(err) == "kprc run: interrupted; rerun the same command to resume from the cached artifacts"
    assert "interrupted" in log.splitlines()[-1]
    vae = [p.name for p in (out / "fusion").glob("vae-*.pt")]
    assert vae
    # the resume says which artifacts it reuses (Ctrl-C again once it has: in this process, no worker)
    rc, err, log = _interrupt(cmd, out / "run.log", lambda pid, log: f"reused fusion/{vae[0]}" in log)
    assert rc == 130 and "Traceback" not in err
    assert "interrupted" in log.splitlines()[-1]


def test_a_resume_file_left_by_another_version_stops_the_run_in_one_line_and_is_kept(tmp_path, capsys):
    """A policy's resume file of an older format (what an upgrade leaves in a long study's run directory):
    the worker's refusal reached the console as two tracebacks, the worker's and the CLI's."""
    import torch

    from conftest import program_of
    from runtime.learn.common import RESUME_FORMAT
    from runtime.study.plan import make_plan
    from runtime.study.policies import train_job

    _study(tmp_path)
    study = tmp_path / "trained.kpr"
    study.write_text(STUDY.replace('policy = rule("failrules:right")\n}', "policy = train(dqn)\n}", 1))
    out = tmp_path / "run"
    program = program_of(study, study)
    resume = train_job(make_plan(program, out=out, budget="smoke"), program.main).resume_path
    resume.parent.mkdir(parents=True)
    torch.save({"format": 2, "learner": "dqn"}, resume)
    rc = kprc(["run", str(study), "--budget", "smoke", "--out", str(out), "--no-progress"])
    assert rc == 1
    assert _one_line(capsys.readouterr().err) == (f"kprc run: resume file {resume} is a dqn file of format 2; this version reads dqn "
                              f"files of format {RESUME_FORMAT}: delete it to train from the start")
    assert torch.load(resume, weights_only=True) == {"format": 2, "learner": "dqn"}
