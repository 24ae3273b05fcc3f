"""`kprlang.recovery`: every syntax error of a file, then the checks of what parsed, and nothing the
skipped pieces would make the checker say. The golden cases E001_three and E001_unclosed_paren show
the output."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT
from kprlang import compile_text
from kprlang.parser import SourceError, parse_text
from kprlang import recovery
from kprlang.recovery import MAX_SYNTAX_ERRORS, parse_recovering
from tests.test_fuzz import KNOWLEDGE, _mutate

GOALGRID = (ROOT / "knowledge" / "goalgrid.kpr").read_text()


def _codes(text: str) -> list[tuple[str, int]]:
    return [(d.code, d.span.line) for d in compile_text(text, "t.kpr").diagnostics]


def test_each_broken_formula_is_its_own_error_and_the_others_are_still_checked():
    lines = GOALGRID.split("\n")
    r1 = next(i for i, line in enumerate(lines) if line.strip().startswith("r1:"))
    r5 = next(i for i, line in enumerate(lines) if line.strip().startswith("r5:"))
    lines[r1] = lines[r1].replace("->", "=>")
    lines[r5] = lines[r5] + " &"
    found = _codes("\n".join(lines))
    assert [c for c in found if c[0] == "E001"] == [("E001", r1 + 1), ("E001", r5 + 1)]
    assert all(code == "E001" or line not in (r1 + 1, r5 + 1) for code, line in found)


def test_a_subset_naming_a_skipped_formula_is_not_told_the_formula_is_missing():
    text = GOALGRID.replace("    r1: ", "    r1: TM => ", 1)
    assert [c for c, _ in _codes(text)] == ["E001"]  # low and moderate sample from `high`: no E103, no E117


def test_a_task_whose_reward_did_not_parse_is_still_declared():
    text = GOALGRID.replace("reward = 10 * reach(shape=star) - 1", "reward = 10 ** reach(shape=star) - 1", 1)
    assert text != GOALGRID
    assert [c for c, _ in _codes(text)] == ["E001"]  # no E110 "declares no reward", no E102 where it is used


def test_an_unclosed_brace_is_reported_once_and_the_next_declaration_is_read():
    text = ('env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1\n'
            'task T1 "a" { reward = reach(shape=sta) }\nrules h { r: TM -> T1 }\n')
    found = _codes(text)  # at `task`, which main's body cannot hold: main is skipped, T1 read and checked
    assert found == [("E001", 3), ("W206", 3)]  # and no E004 "no main task" for the main skipped


def test_no_more_than_the_limit_are_reported():
    text = GOALGRID + "".join(f"rules x{i} {{ r: TM => T1 }}\n" for i in range(MAX_SYNTAX_ERRORS + 5))
    assert len(parse_recovering(text, "t.kpr").errors) == MAX_SYNTAX_ERRORS


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KNOWLEDGE), st.data())
def test_recovery_starts_with_the_parsers_error_and_goes_forward(source, data):
    """On mutated knowledge files: the first error is the parser's own; each later one lies after the
    one before; nothing raises; a text the parser takes is not touched."""
    text = _mutate(source, data, cut=6, edits=4)
    recovered = parse_recovering(text, "t.kpr")
    try:
        parse_text(text, "t.kpr")
        first = None
    except SourceError as e:
        first = e.diagnostic
    if first is None:
        assert recovered.errors == [] and recovered.pieces == []
    else:
        assert recovered.errors[0] == first
    positions = [(d.span.line, d.span.col) for d in recovered.errors]
    assert positions == sorted(set(positions))
    compile_text(text, "t.kpr")  # the checker runs on what parsed without raising


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KNOWLEDGE), st.data())
def test_parsing_from_the_declaration_finds_what_parsing_the_whole_file_finds(source, data):
    """`recovery._window` (each parse starts at a declaration the parser got into, each trial stops two
    lines past its piece) changes nothing: with every parse one of the whole text, the same errors,
    pieces and tree come out."""
    text = _mutate(source, data, cut=6, edits=6)
    fast = parse_recovering(text, "t.kpr")
    with pytest.MonkeyPatch.context() as m:
        m.setattr(recovery, "_entered", lambda text, begin, at: [])  # no parse starts after the file's start
        m.setattr(recovery, "_window", lambda text, start, end: text)
        whole = parse_recovering(text, "t.kpr")
    assert (fast.errors, fast.pieces, fast.file) == (whole.errors, whole.pieces, whole.file)


def test_a_parse_from_a_declaration_does_not_start_at_a_keyword_read_as_a_name():
    """`main` on a line of its own inside a list, or after `=`, is a name: no trial starts there."""
    text = ('env goalgrid\nmain TM "m" { reward = reach(color=orange) - 1 }\ntask T1 "a" { reward = reach(shape=star) }\n'
            "rules h { r: TM -> T1 }\nexperiment {\n  targets = [\nmain\n  ]\n}\nrules s = h[r]\n"
            "rules bad { r: TM => T1 }\n")
    offsets = [0, *recovery._entered(text, 0, len(text))]
    assert [text[o:].split()[0] for o in offsets] == ["env", "main", "task", "rules", "experiment", "rules", "rules"]
    assert [d.span.line for d in parse_recovering(text, "t.kpr").errors] == [11]
