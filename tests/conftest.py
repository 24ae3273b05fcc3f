"""Fixtures shared by the test files: the smoke study of each shipped ``.kpr`` file, run once a session
and read by every test about it (tests/test_run.py, test_user_env.py, test_foodcourt_study.py,
test_atari_study.py, test_api_shipped.py).

The tiers: a test that reads a smoke study (`smoke_run`) is marked ``e2e`` here; the others that run a
whole study, a process or an install carry ``@pytest.mark.e2e`` themselves, learning runs and scale
inputs of several seconds ``@pytest.mark.slow``. The fast tier, a developer's inner loop::

    .venv/bin/python -m pytest -m "not e2e and not slow"

CI runs every test, on every core (`pytest -n auto --dist loadgroup`, pytest-xdist): the tests of a smoke
study are one group (``xdist_group("smoke")``), so one worker makes each study once, and each worker's
torch gets its share of the cores."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Callable

import pytest

from kprlang import compile_file, compile_text, ir
from kprlang.cli import main as kprc
from kprlang.diagnostics import render_text

ROOT = Path(__file__).parent.parent
"""The repository's root: every test names files from here."""
TINY = ROOT / "tests" / "data" / "tiny.kpr"
"""The smallest complete gridworld study (5x5, six tasks, every method, attack and target)."""

SAME_STUDY = {"examples/harsh-protocol/goalgrid.kpr": "knowledge/goalgrid.kpr"}
"""Shipped files whose env, tasks, knowledge and methods are another's, only the experiment differing
(tests/test_knowledge.py holds them equal): their smoke run would train and load the same policies
again, and their experiment's attacks run on tests/data/tiny.kpr in test_run.py."""

SHIPPED = tuple(sorted(rel for folder in ("knowledge", "examples") for p in (ROOT / folder).rglob("*.kpr")
                       if (rel := str(p.relative_to(ROOT))) not in SAME_STUDY))
"""Every ``.kpr`` study the repository ships, relative to its root (but the `SAME_STUDY` copies)."""

_ONE_ATTACK = (("attacks = [fgsm, pgd, jitter, square]", "attacks = [fgsm]"), ("targets = [main, self]", "targets = [main]"))
SMOKE_CUTS = {"knowledge/goalgrid.kpr": (("targets = [main, self]", "targets = [main]"),
                                         ("eps_sweep = [0.005, 0.01, 0.02, 0.05]", "eps_sweep = [0.01, 0.02]")),
              "knowledge/riverraid.kpr": _ONE_ATTACK, "knowledge/spaceinvaders.kpr": _ONE_ATTACK}
"""What the smoke run of a shipped file changes in it, for CI time: the gridworld's attacks computed on
the main policy only (its 297-cell grid is for the cpu budget; every attack x target runs on
tests/data/tiny.kpr in test_run.py); River Raid and Space Invaders under FGSM on the main policy only
(every attack x target runs on Road Runner, through the same networks: 55 s of River Raid's 115 s were
its 59 evaluation cells). No cut changes a policy or a method."""


def program_of(source: str | Path, path: str | Path = "<input>") -> ir.Program:
    """The program of a ``.kpr`` file (a `Path`) or of text (compiled as the file ``path``, which anchors
    its relative paths); the test fails on an error, listing the diagnostics."""
    result = compile_file(source) if isinstance(source, Path) else compile_text(source, str(path))
    assert result.program is not None, "\n".join(render_text(d, None) for d in result.diagnostics)
    return result.program


def pytest_configure(config: pytest.Config) -> None:
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))  # set in each xdist worker
    if workers > 1:
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "smoke_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.e2e)
            item.add_marker(pytest.mark.xdist_group("smoke"))  # `-n 2 --dist loadgroup`: one worker makes them


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Path]:
    """``smoke_run("knowledge/x.kpr")``: the run directory of ``kprc run knowledge/x.kpr --budget smoke``,
    made once a session as a user types it: from the repository root, the path relative (a file with
    `SMOKE_CUTS`: cut, from the folder it is written to). Tests read it and never change it."""
    runs: dict[str, Path] = {}

    def run(relative: str) -> Path:
        if relative not in runs:
            out = tmp_path_factory.mktemp("smoke") / "run"
            folder, path = ROOT, relative
            if relative in SMOKE_CUTS:
                text = (ROOT / relative).read_text()
                for old, new in SMOKE_CUTS[relative]:
                    assert text.count(old) == 1, f"{relative} no longer has {old!r}: update SMOKE_CUTS"
                    text = text.replace(old, new)
                folder, path = out.parent, Path(relative).name
                (folder / path).write_text(text)
            with contextlib.chdir(folder):
                assert kprc(["run", path, "--budget", "smoke", "--out", str(out), "--no-progress"]) == 0
            runs[relative] = out
        return runs[relative]

    return run
