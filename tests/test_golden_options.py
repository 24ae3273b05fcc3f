"""Golden output of `kprc check` options: `--select`/`--ignore` by prefix, and the formats, on the files
of tests/golden/options.

Each case is one file, ``tests/golden/options/NAME.txt``: its first line is the command (``$ kprc check
...``, run in that directory), then the exit code, stdout and stderr. Regenerate after an intended change
with ``KPR_UPDATE_GOLDEN=1 pytest tests/test_golden_options.py`` and review the diff.
"""

import os
import shlex
from pathlib import Path

import pytest

from conftest import ROOT
from kprlang.cli import main

OPTIONS = ROOT / "tests" / "golden" / "options"
CASES = sorted(OPTIONS.glob("*.txt"))


def _run(argv: list[str], capsys) -> str:
    cwd = os.getcwd()
    os.chdir(OPTIONS)  # paths in the output are relative, as a user would type them
    try:
        rc = main(argv)
    finally:
        os.chdir(cwd)
    out, err = capsys.readouterr()
    return f"exit {rc}\n--- stdout\n{out}--- stderr\n{err}"


@pytest.mark.parametrize("case", CASES, ids=[c.stem for c in CASES])
def test_golden_option(case: Path, capsys):
    command, _, expected = case.read_text(encoding="utf-8").partition("\n")
    assert command.startswith("$ kprc "), f"{case.name}: the first line is the command, `$ kprc ...`"
    actual = _run(shlex.split(command)[2:], capsys)
    if os.environ.get("KPR_UPDATE_GOLDEN"):
        case.write_text(f"{command}\n{actual}", encoding="utf-8")
    assert actual == expected
