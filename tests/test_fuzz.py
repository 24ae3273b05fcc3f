"""Property: whatever the text, the compiler returns diagnostics (never raises) and every span lies in
the file."""

from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kprlang import compile_text

KNOWLEDGE = [p.read_text() for p in sorted((Path(__file__).parent.parent / "knowledge").glob("*.kpr"))]
TOKENS = ["env", "main", "task", "rules", "experiment", "reward", "policy", "goalgrid", "TM", "T1", "T2", "r1",
          "{", "}", "(", ")", "[", "]", "=", ":", ",", "->", "<->", "&", "|", "!", "+", "-", "*", "10", "0.5",
          '"x"', "reach", "color", "orange", "train", "dqn", "rule", '"a:b"', "checkpoint", "\n", "#c\n", "@",
          "é", "\t", '"', "low", "high"]


def _assert_spans_inside(text: str) -> None:
    result = compile_text(text, "fuzz.kpr")
    lines = result.source.split("\n")
    for d in result.diagnostics:
        s = d.span
        assert 1 <= s.line <= max(len(lines), 1) + 1, d
        assert s.line <= s.end_line
        if s.line <= len(lines):
            assert 1 <= s.col <= len(lines[s.line - 1]) + 1, d
        assert d.message


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(TOKENS), max_size=60).map(" ".join))
def test_token_soup_never_raises(text):
    _assert_spans_inside(text)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KNOWLEDGE), st.data())
def test_mutated_knowledge_never_raises(source, data):
    n = len(source)
    edits = data.draw(st.lists(st.tuples(st.integers(0, n), st.integers(0, 12), st.sampled_from(TOKENS + [""])),
                               max_size=4))
    text = source
    for pos, length, insert in edits:
        pos = min(pos, len(text))
        text = text[:pos] + insert + text[pos + length:]
    _assert_spans_inside(text)


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=200))
def test_arbitrary_unicode_never_raises(text):
    _assert_spans_inside(text)
