"""`kprc explain CODE`: every rule explained, and every example true: it reports its code, and its fixed
file checks clean."""

import json

import pytest

from conftest import ROOT
from kprlang import compile_text
from kprlang.cli import main
from kprlang.rules import RULES

GOLDEN = ROOT / "tests" / "golden"
WITH_EXAMPLE = sorted(c for c, rule in RULES.items() if rule.example is not None)


def test_every_code_is_explained():
    assert all(rule.why and rule.fix for rule in RULES.values())
    # no short file shows these: an unreadable file, and files past the size limits (their golden cases
    # make them: tests/golden/E002.kpr, E005.kpr, E006.kpr)
    # nor these: a finished run reports them (their golden cases pair a file with a run's results.json)
    assert sorted(set(RULES) - set(WITH_EXAMPLE)) == ["E002", "E005", "E006", "W301", "W302", "W303"]
    assert all((GOLDEN / f"{c}.kpr").exists() for c in ("E002", "E005", "E006"))


@pytest.mark.parametrize("code", WITH_EXAMPLE)
def test_the_example_reports_its_code_and_the_fix_checks_clean(code: str, tmp_path, monkeypatch):
    e = RULES[code]
    monkeypatch.chdir(tmp_path)  # checkpoint paths are relative to the file: only `files` exist here
    for name in e.files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    found = [d.code for d in compile_text(e.example, "example.kpr").diagnostics]
    assert code in found, f"the {code} example reports {found}"
    fixed = [(d.code, d.message) for d in compile_text(e.fixed, "example.kpr").diagnostics]
    assert fixed == [], f"the fixed {code} example reports {fixed}"


@pytest.mark.parametrize("code", sorted(RULES))
def test_explain_prints_the_rule_its_reasons_example_and_fix(code: str, capsys):
    assert main(["explain", code]) == 0
    out = capsys.readouterr().out
    rule = RULES[code]
    assert out.startswith(f"# {code} {rule.name} ({rule.severity})\n")
    assert "## Why it matters" in out and "## Fix" in out
    for text in (rule.example, rule.fixed):
        if text is not None:
            assert f"```kpr\n{text}```" in out  # the tested files, verbatim
    assert ("## Example" in out) == (rule.example is not None)


def test_explain_takes_any_case_and_rule_names_and_json(capsys):
    assert main(["explain", "w204"]) == 0
    by_code = capsys.readouterr().out
    assert main(["explain", "subsumed-formula"]) == 0
    assert capsys.readouterr().out == by_code
    assert main(["explain", "--format", "json", "E109"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["code"] == "E109" and data["name"] == "missing-checkpoint" and data["severity"] == "error"
    assert set(data) == {"code", "name", "severity", "summary", "why", "fix", "example", "fixed", "files"}
    assert data["example"] == RULES["E109"].example


@pytest.mark.parametrize(("query", "suggested"), [
    ("E1O2", ["E102 (undefined-task)"]),              # a letter O for the zero
    ("E00", ["E001", "E002", "E003", "E004", "E005"]),  # codes it starts
    ("undefined-tsk", ["E102 (undefined-task)"]),    # a misspelt name
])
def test_an_unknown_code_exits_2_with_the_nearest(query, suggested, capsys):
    assert main(["explain", query]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and f"no rule code or name '{query}'" in captured.err
    assert "did you mean " + suggested[0] in captured.err
    assert all(s in captured.err for s in suggested)
    assert main(["explain", "zzz"]) == 2
    assert "did you mean" not in capsys.readouterr().err
