"""Golden diagnostics: `kprc check` text output for one small file per rule code.

Regenerate after an intended change with ``KPR_UPDATE_GOLDEN=1 pytest tests/test_golden_diagnostics.py``
and review the diff.
"""

import json
import os
from pathlib import Path

import pytest

from conftest import ROOT
from kprlang.cli import main
from kprlang.rules import RULES

GOLDEN = ROOT / "tests" / "golden"
CASES = sorted(GOLDEN.glob("*.kpr"))


def _check_output(case: Path, capsys, fmt: str = "text") -> tuple[int, str]:
    """`kprc check` on ``case``; with the finished run ``<case>.run/`` beside it (a run's codes, W30x:
    its results.json, hand-written), ``--run`` that directory."""
    cwd = os.getcwd()
    os.chdir(GOLDEN)  # paths in the output are relative, as a user would type them
    run = ["--run", case.with_suffix(".run").name] if case.with_suffix(".run").is_dir() else []
    try:
        rc = main(["check", "--format", fmt, *run, case.name])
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


# ---- suppression reads the lexer's comments; unused noqa (W209) -----------------------------------

HEAD = ('env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\n'
        'task T1 "a" { reward = 10 * reach(shape=star) - 1 }\ntask T2 "b" { reward = -10 * reach(letter=O) - 1 }\n')
"""Lines 1-4; in the cases below `rules h {` is line 5, r1 line 6, r2 line 7."""


def _found(text: str, ignore=()) -> list[tuple[str, int, int]]:
    from kprlang import compile_text

    return [(d.code, d.span.line, d.span.col) for d in compile_text(text, "t.kpr", ignore).diagnostics]


def test_comments_come_from_the_lexer_with_their_positions():
    from kprlang.parser import parse_text

    file = parse_text('# head\nenv goalgrid "x#y" { size = 7 }  # tail: W204\ntask T "a # b"\n  # last', "c.kpr")
    got = [(c.span.line, c.span.col, c.span.end_line, c.span.end_col, c.text, c.own_line) for c in file.comments]
    assert got == [(1, 1, 1, 7, "# head", True), (2, 34, 2, 46, "# tail: W204", False), (4, 3, 4, 9, "# last", True)]
    assert {c.span.file for c in file.comments} == {"c.kpr"}


def test_noqa_inside_a_string_silences_nothing():
    text = HEAD + 'task T3 "see # noqa" { reward = 10 * reach(letter=T) - 1 }\nrules h { r1: TM -> T1 & T2 }\n'
    assert _found(text) == [("W205", 5, 6)]  # T3 is unused, and the string is not a comment
    text = HEAD + 'task T3 "c # noqa: W205" { reward = reach(letter=T) }  # noqa: W205\nrules h { r1: TM -> T1 & T2 }\n'
    assert _found(text) == []  # the real comment after it does


def test_allow_inside_a_string_is_not_file_wide():
    text = HEAD + 'task T3 "c" { reward = reach(letter=T) }\nrules h { r1: TM -> T1 & T2 }\n'
    assert _found(text) == [("W205", 5, 6)]
    assert _found(text + "# kprc: allow W205\n") == []
    assert _found(text + "rules g { r2: TM -> T1 }  # kprc: allow W205\n") == [("W205", 5, 6)]  # not on its own line
    assert _found(HEAD + 'task T3 "# kprc: allow W205" { reward = reach(letter=T) }\n'
                  'rules h { r1: TM -> T1 & T2 }\n') == [("W205", 5, 6)]


def test_noqa_codes_bare_and_errors():
    rules = "rules h {\n  r1: TM -> T1 & T2\n  r2: TM -> T1%s\n}\n"
    assert _found(HEAD + rules % "") == [("W204", 7, 7)]
    assert _found(HEAD + rules % "  # noqa: W204") == []
    assert _found(HEAD + rules % "  # NOQA:w204, W205") == [("W209", 7, 17)]  # W205 named, nothing to silence
    assert _found(HEAD + rules % "  # noqa") == []
    assert _found(HEAD + rules % "  # noqa: W201") == [("W204", 7, 7), ("W209", 7, 17)]
    err = HEAD + "rules h { r1: TM -> T1 & T2 & T9 }  # noqa%s\n"
    assert _found(err % "") == [("E102", 5, 31), ("W209", 5, 37)]  # errors are never silenced
    assert _found(err % ": E102") == [("E102", 5, 31), ("W209", 5, 37)]


def test_unused_noqa_w209():
    from kprlang import compile_text

    text = HEAD + "rules h {\n  r1: TM -> T1 & T2  # noqa: W204\n  r2: TM -> T1  # noqa\n}\n# noqa\n"
    result = compile_text(text, "t.kpr")
    got = [(d.code, d.span.line, d.span.col, d.span.end_line, d.span.end_col, d.message) for d in result.diagnostics]
    assert got == [
        ("W209", 6, 22, 6, 34, "`# noqa: W204` silences nothing on this line"),
        ("W209", 9, 1, 9, 7, "`# noqa` silences nothing on this line"),
    ]
    assert all(d.hint for d in result.diagnostics)
    partial = HEAD + "rules h {\n  r1: TM -> T1 & T2\n  r2: TM -> T1  # noqa: W204, W202\n}\n"
    (d,) = compile_text(partial, "t.kpr").diagnostics
    assert (d.code, d.span.line, d.span.col, d.message) == (
        "W209", 7, 17, "W202 in `# noqa: W204, W202` silences nothing on this line")


def test_w209_is_silenced_like_any_warning():
    text = HEAD + "rules h { r1: TM -> T1 & T2 }  # noqa: W204\n"
    assert _found(text) == [("W209", 5, 32)]
    assert _found(text, ignore=["W209"]) == []
    assert _found("# kprc: allow W209\n" + text) == []
    assert _found(HEAD + "rules h { r1: TM -> T1 & T2 }  # noqa: W204, W209\n") == []
    # a noqa counts as used when its warning starts on its line, even if --ignore silences it too
    used = HEAD + "rules h {\n  r1: TM -> T1 & T2\n  r2: TM -> T1  # noqa: W204\n}\n"
    assert _found(used, ignore=["W204"]) == []
