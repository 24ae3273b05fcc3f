"""Golden diagnostics: `kprc check` text output for one small file per rule code.

Regenerate after an intended change with ``KPR_UPDATE_GOLDEN=1 pytest tests/test_golden_diagnostics.py``
and review the diff.
"""

import json
import os
from pathlib import Path

import pytest

from kprlang.cli import main
from kprlang.diagnostics import RULES

GOLDEN = Path(__file__).parent / "golden"
CASES = sorted(GOLDEN.glob("*.kpr"))


def _check_output(case: Path, capsys, fmt: str = "text") -> tuple[int, str]:
    cwd = os.getcwd()
    os.chdir(GOLDEN)  # paths in the output are relative, as a user would type them
    try:
        rc = main(["check", "--format", fmt, case.name])
    finally:
        os.chdir(cwd)
    return rc, capsys.readouterr().out


@pytest.mark.parametrize("case", CASES, ids=[c.stem for c in CASES])
def test_golden_text(case: Path, capsys):
    rc, out = _check_output(case, capsys)
    expected_file = case.with_suffix(".txt")
    actual = f"exit {rc}\n{out}"
    if os.environ.get("KPR_UPDATE_GOLDEN"):
        expected_file.write_text(actual, encoding="utf-8")
    assert actual == expected_file.read_text(encoding="utf-8")


@pytest.mark.parametrize("code", sorted(RULES))
def test_every_code_has_a_golden_case_that_reports_it(code: str, capsys):
    case = GOLDEN / f"{code}.kpr"
    assert case.exists(), f"add tests/golden/{code}.kpr"
    rc, out = _check_output(case, capsys, "json")
    diags = json.loads(out)
    assert code in {d["code"] for d in diags}
    for d in diags:
        assert set(d) >= {"file", "line", "column", "end_line", "end_column", "code", "severity", "message"}
        assert d["severity"] == ("error" if d["code"].startswith("E") else "warning")
    expected_rc = 2 if code == "E002" else (1 if code.startswith("E") else 0)
    assert rc == expected_rc


def test_suppression_comments_silence_only_the_named_warnings(capsys):
    rc, out = _check_output(GOLDEN / "suppressed.kpr", capsys, "json")
    assert rc == 0
    assert json.loads(out) == []
