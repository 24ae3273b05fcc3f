"""Property: whatever the text, the compiler returns diagnostics (never raises) and every span lies in
the file."""

import json
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT
from kprlang import compile_text

KNOWLEDGE = [p.read_text() for p in sorted((ROOT / "knowledge").glob("*.kpr"))]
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


def _mutate(source: str, data, cut: int, edits: int) -> str:
    """``source`` with up to ``edits`` drawn edits, each cutting up to ``cut`` characters at a drawn
    position and inserting a token there."""
    drawn = data.draw(st.lists(st.tuples(st.integers(0, len(source)), st.integers(0, cut),
                                         st.sampled_from(TOKENS + [""])), max_size=edits))
    text = source
    for pos, length, insert in drawn:
        pos = min(pos, len(text))
        text = text[:pos] + insert + text[pos + length:]
    return text


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KNOWLEDGE), st.data())
def test_mutated_knowledge_never_raises(source, data):
    text = _mutate(source, data, cut=12, edits=4)
    _assert_spans_inside(text)


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=200))
def test_arbitrary_unicode_never_raises(text):
    _assert_spans_inside(text)


# ---- the crash classes a hostile-user campaign found (issue 8), as explicit seeds -----------------

HEAD = 'env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\ntask T1 "a" { reward = reach(shape=star) }\n'

SEEDS = {
    "bad escape \\x": 'main TM "\\x" { reward = 1 }',
    "bad escape \\q": HEAD + 'task T2 "a\\q" { reward = 1 }',
    "truncated \\u": HEAD + 'task T2 "\\u12" { reward = 1 }',
    "surrogate escape": HEAD + 'task T2 "\\ud800" { policy = rule("a:b") }',
    "escape beyond unicode": 'env goalgrid "\\U00110000"',
    "unknown \\N name": 'env goalgrid "\\N{NO SUCH CHARACTER}"',
    "non-ascii with escape": HEAD + 'task T2 "café\\t" { reward = 1 }',
    "4,301-digit int": HEAD + "experiment { episodes = " + "9" * 4301 + " }",
    "300-digit int setting": HEAD + "experiment { episodes = " + "9" * 300 + " }",
    "long int coefficient": HEAD + 'task T2 "b" { reward = ' + "9" * 5000 + " * reach(shape=star) }",
    "1e999": HEAD + "experiment { eps = 1e999 }",
    "600 nots": HEAD + "rules h { r1: TM -> " + "!" * 600 + "T1 }",
    "600 nots in parens": HEAD + "rules h { r1: TM -> " + "!(" * 600 + "T1" + ")" * 600 + " }",
    "600-term -> chain": HEAD + "rules h { r1: " + " -> ".join(["TM"] * 600) + " }",
    "600-term <-> chain": HEAD + "rules h { r1: " + " <-> ".join(["TM", "T1"] * 300) + " }",
    "5,000 nested parentheses": HEAD + "rules h { r1: TM -> " + "(" * 5000 + "T1" + ")" * 5000 + " }",
    "3,000 nested & groups": HEAD + "rules h { r1: TM -> " + "(" * 3000 + "T1" + " & T1)" * 3000 + " }",
    "right-nested & groups": HEAD + "rules h { r1: TM -> " + "T1 & (" * 3000 + "T1" + ")" * 3000 + " }",
    "form feed before EOF": HEAD + '\f task X "a" {',
    "U+2028 before EOF": HEAD + 'task X "a" { # c\u2028\n',
    "\\x85 before EOF": HEAD + 'task X "a" { #\x85 x\n\n',
    "U+2028 outside a comment": HEAD + "\u2028",
    "vertical tab": HEAD + "\v",
    "NUL": HEAD + "\x00",
    "long letter run before an error": "a" * 20000 + " b @",
    "unterminated string": 'env goalgrid "abc',
    "keyword glued to a name": 'env goalgrid\ntaskT1 "x"\nrewardx',
    "huge name": HEAD + "rules h { r1: TM -> " + "X" * 20000 + " }",
    "lone EOF after arrow": HEAD + "rules h { r1: TM ->",
    "empty": "",
}


@pytest.mark.parametrize("name", list(SEEDS))
def test_crash_class_seeds_give_diagnostics(name):
    _assert_spans_inside(SEEDS[name])


def test_crash_class_seeds_in_one_kprc_check_call_give_json_for_every_file(tmp_path):
    """One `kprc check --format json` call over every seed (and a good file): exit 1, JSON that parses,
    no traceback, and the diagnostics of every file (one bad file loses nothing of the others)."""
    files = []
    for i, text in enumerate(SEEDS.values()):
        f = tmp_path / f"seed{i}.kpr"
        f.write_text(text, encoding="utf-8")
        files.append(str(f))
    good = tmp_path / "good.kpr"
    good.write_text(HEAD + "rules h { r1: TM -> !T1 }\n", encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "kprlang.cli", "check", "--format", "json", *files, str(good)],
                       capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr, r.stderr
    assert r.returncode == 1
    reported = {d["file"] for d in json.loads(r.stdout)}
    expected = {f for f, text in zip(files, SEEDS.values()) if compile_text(text, f).diagnostics}
    assert reported == expected and str(good) not in reported


# ---- the fast parse loop is lark's parser --------------------------------------------------------

def _reference(text: str):
    """What lark's own LALR parser (contextual lexer, `_ToAst` inline) makes of ``text``: the tree, or
    the diagnostic."""
    from kprlang.parser import SourceError, _parse

    try:
        return _parse(text, "t.kpr", fast=False)
    except SourceError as e:
        return e.diagnostic


def _same(a, b) -> bool:
    """``a == b`` for syntax trees and diagnostics, without recursion (a seed nests 600 deep)."""
    import dataclasses

    todo = [(a, b)]
    while todo:
        x, y = todo.pop()
        if type(x) is not type(y):
            return False
        if isinstance(x, tuple):
            if len(x) != len(y):
                return False
            todo.extend(zip(x, y))
        elif dataclasses.is_dataclass(x):
            todo.extend((getattr(x, f.name), getattr(y, f.name)) for f in dataclasses.fields(x))
        elif x != y:
            return False
    return True


def _fast(text: str):
    from kprlang.parser import SourceError, _parse

    try:
        return _parse(text, "t.kpr", fast=True)
    except SourceError as e:
        return e.diagnostic


CONTEXTUAL = ['env goalgrid\ntaskT1 "x"', 'task T "x" { rewardx = 1 }', 'task T "x" { reward = 10 -> 1 }',
              "rules r { f: a - b }", "rules r { f: a <- b }", 'task reward "x" { reward = reward }',
              "rules rules { task: env & main }", "experiment { env = [task, rules] }", 'env env "x" { a = -.5e3 }',
              "rules h { r: !a }  # c\n# d", "rules r { f: a } rules s = r[f, g,]", "task T 'x'", "rules r { f: (a }",
              'main M "m" { reward = - 2 * x(y=-1) + 3 policy = train(dqn, steps=1e3, lr=.5,) }']


@pytest.mark.parametrize("text", [*CONTEXTUAL, *KNOWLEDGE, *(t for t in SEEDS.values() if len(t) < 2000)])
def test_fast_parse_matches_lark_on_examples(text):
    assert _same(_fast(text), _reference(text))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(TOKENS + ["taskx", "rewardy", "-", ">", "<", "->-", "!!", "\\", '"\\t"', "1e5", ".5",
                                          "main", "policy", "=", "\f", "\u2028", "# noqa\n", '"é\\n"', '"\\x"']),
                max_size=40).map(" ".join))
def test_fast_parse_matches_lark_on_token_soup(text):
    assert _same(_fast(text), _reference(text))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KNOWLEDGE), st.data())
def test_fast_parse_matches_lark_on_mutated_knowledge(source, data):
    text = _mutate(source, data, cut=6, edits=3)
    assert _same(_fast(text), _reference(text))


@pytest.fixture(scope="module")
def built_and_loaded(tmp_path_factory):
    """A parser built from the grammar, and the one a next process loads from what it stored."""
    from kprlang import parser

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))
        built = parser._cached_lark(parser.grammar_text(), parser._runtime_options())
        loaded = parser._cached_lark(parser.grammar_text(), parser._runtime_options())
    assert parser._cache_file(parser.grammar_text()) is not None and loaded is not built
    return built, loaded


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_a_parser_loaded_from_the_cache_parses_as_a_built_one(built_and_loaded, data):
    """Both ways (`kprlang.lalr.drive` on its tables, lark's own loop), on mutated knowledge files: up to 15 per
    example, since switching parsers rebuilds its tables."""
    from kprlang import parser

    n = data.draw(st.integers(1, 15))
    texts = [_mutate(data.draw(st.sampled_from(KNOWLEDGE)), data, cut=6, edits=3) for _ in range(n)]
    results = []
    for p in built_and_loaded:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(parser, "_LARK", p)
            results.append([(_fast(t), _reference(t)) for t in texts])
    built, loaded = results
    assert all(_same(a[0], b[0]) and _same(a[1], b[1]) and _same(a[0], a[1]) for a, b in zip(built, loaded))


def test_the_loop_runs_on_the_pinned_lark():
    """`kprlang.lalr.tables` reads lark's internals; on the lark that pyproject.toml pins it must find
    them (else every parse would silently fall back to lark's slower loop)."""
    from kprlang import lalr, parser

    assert lalr.tables(parser._lark(), parser._ToAst) is not None
