"""Highlighting: the Pygments lexer (`kprlang.highlight`) and the TextMate grammar
(`editors/kpr.tmLanguage.json`) against the grammar (`grammars/kpr.lark`) and each other.

The knowledge files and examples are lexed three ways: by lark with the parser's own contextual lexer
(the spec), by Pygments, and by `_TextMate` below, a small interpreter of the part of TextMate that
the grammar file uses (``match``/``begin``/``end`` with captures, ``patterns``, ``include``, applied
line by line with the earliest match winning, ``end`` first on a tie, as editors do). Every character
of a keyword, string, number, comment or operator token of lark's is in the same category in both
highlighters, and the two agree on every other non-blank character too (task names, formula names,
events, calls, keys).

The TextMate regexes are Oniguruma's; the file keeps to the subset that Python's `re` reads the same
way: each one compiles with `re`, and none uses what the two read differently or `re` lacks (named
groups ``(?<n>...)``, ``\\h``, ``\\G``, ``\\z``, ``\\A``, ``\\p{...}``, ``\\k<...>``, ``\\R``, ``\\X``,
``(?~...)``, ``\\K``); captures name only groups the regex has.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
from lark import Lark
from lark.lexer import PatternStr
from pygments.token import Comment, Error, Keyword, Name, Number, Operator, Punctuation, String, Whitespace

from conftest import ROOT
from kprlang.highlight import KprLexer
from kprlang.parser import grammar_text

SOURCES = sorted([*(ROOT / "knowledge").glob("*.kpr"), *(ROOT / "examples").glob("**/*.kpr")])
TEXTMATE = json.loads((ROOT / "editors" / "kpr.tmLanguage.json").read_text(encoding="utf-8"))
_IDS = [str(p.relative_to(ROOT)) for p in SOURCES]


def _grammar_terminals() -> list:
    return Lark(grammar_text(), parser="lalr", lexer="contextual").terminals


KEYWORDS = {t.pattern.value for t in _grammar_terminals()
            if isinstance(t.pattern, PatternStr) and t.pattern.value.isalpha()}
"""The grammar's keywords: its literal terminals made of letters."""


def _lark_categories(text: str) -> dict[int, str]:
    """Character offset -> category for the tokens lark's contextual lexer makes of ``text`` while the
    parser reads it (names left out: their role is not a terminal)."""
    terminals = _grammar_terminals()
    kinds: dict[str, str] = {"STRING": "string", "NUMBER": "number", "COMMENT": "comment"}
    for t in terminals:
        if isinstance(t.pattern, PatternStr):
            v = t.pattern.value
            kinds[t.name] = ("keyword" if v.isalpha() else "punct" if v in "{}[](),:" else "operator")
    found: dict[int, str] = {}

    def record(tok):
        for i in range(tok.start_pos, tok.end_pos):
            found[i] = kinds[tok.type]
        return tok

    Lark(grammar_text(), parser="lalr", lexer="contextual",
         lexer_callbacks={name: record for name in kinds}).parse(text)
    return found


_PYGMENTS = [(Comment, "comment"), (String, "string"), (Number, "number"), (Keyword, "keyword"),
             (Operator, "operator"), (Punctuation, "punct"), (Name.Class, "task"), (Name.Label, "label"),
             (Name.Function, "event"), (Name.Namespace, "namespace"), (Name.Builtin, "call"),
             (Name.Attribute, "key"), (Name, "name")]

_SCOPES = [("comment.", "comment"), ("string.", "string"), ("constant.character.escape.", "string"),
           ("constant.numeric.", "number"), ("keyword.other.", "keyword"), ("keyword.operator.", "operator"),
           ("punctuation.", "punct"), ("entity.name.type.task.", "task"), ("variable.other.task.", "task"),
           ("entity.name.label.", "label"), ("entity.name.function.event.", "event"),
           ("entity.name.namespace.", "namespace"), ("support.function.", "call"), ("variable.parameter.", "key"),
           ("variable.other.", "name")]


def _pygments_categories(text: str) -> list[str | None]:
    cats: list[str | None] = [None] * len(text)
    for start, ttype, value in KprLexer().get_tokens_unprocessed(text):
        cat = next((c for t, c in _PYGMENTS if ttype in t), None)
        cats[start:start + len(value)] = [cat] * len(value)
    return cats


class _TextMate:
    """The TextMate grammar applied to a text (see the module docstring for the subset)."""

    def __init__(self, grammar: dict):
        self.grammar = grammar
        self.repository = grammar["repository"]

    def _rules(self, patterns: list[dict]) -> list[dict]:
        out = []
        for p in patterns:
            if "include" in p:
                target = self.repository[p["include"].removeprefix("#")]
                out += self._rules([target]) if ("match" in target or "begin" in target) else \
                    self._rules(target["patterns"])
            else:
                out.append(p)
        return out

    def categories(self, text: str) -> list[str | None]:
        scopes: list[list[str]] = []
        stack: list[tuple[dict, list[str]]] = [(self.grammar, [])]  # rule, the scopes it puts on its text
        for line in text.split("\n"):
            row: list[list[str]] = [[] for _ in line]
            pos = 0
            while pos <= len(line):
                rule, outer = stack[-1]
                candidates = []
                if "end" in rule:
                    m = re.compile(rule["end"]).search(line, pos)
                    if m:
                        candidates.append((m.start(), 0, "end", rule, m))
                for order, r in enumerate(self._rules(rule.get("patterns", [])), 1):
                    m = re.compile(r.get("match", r.get("begin", ""))).search(line, pos)
                    if m:
                        candidates.append((m.start(), order, "begin" if "begin" in r else "match", r, m))
                if not candidates:
                    break
                _, _, kind, r, m = min(candidates, key=lambda c: c[:2])
                for i in range(pos, m.start()):
                    row[i] = list(outer)
                if kind == "end":
                    self._paint(row, m, outer, rule.get("endCaptures", {}))
                    stack.pop()
                elif kind == "match":
                    here = outer + ([r["name"]] if "name" in r else [])
                    self._paint(row, m, here, r.get("captures", {}))
                else:
                    here = outer + ([r["name"]] if "name" in r else [])
                    self._paint(row, m, here, r.get("beginCaptures", {}))
                    stack.append((r, here))
                if m.end() == pos and kind != "end":
                    raise AssertionError(f"empty match of {r} at {pos} in {line!r}")
                pos = m.end()
            for i in range(pos, len(line)):
                row[i] = list(stack[-1][1])
            scopes += row + [[]]  # the newline
        return [next((c for s in reversed(names) for p, c in _SCOPES if s.startswith(p)), None)
                for names in scopes[:len(text)]]

    @staticmethod
    def _paint(row, m: re.Match, scopes: list[str], captures: dict) -> None:
        for i in range(m.start(), m.end()):
            row[i] = list(scopes)
        for group, capture in captures.items():
            if m.start(int(group)) >= 0:
                for i in range(m.start(int(group)), m.end(int(group))):
                    row[i] = scopes + [capture["name"]]


@pytest.mark.parametrize("path", SOURCES, ids=_IDS)
def test_pygments_lexes_the_knowledge_files_without_errors_and_round_trips(path: Path):
    text = path.read_text(encoding="utf-8")
    tokens = list(KprLexer().get_tokens_unprocessed(text))
    assert [(i, v) for i, t, v in tokens if t in Error] == []
    assert "".join(v for _, _, v in tokens) == text
    assert [i for i, _, _ in tokens] == [sum(len(v) for _, _, v in tokens[:k]) for k in range(len(tokens))]


@pytest.mark.parametrize("path", SOURCES, ids=_IDS)
def test_both_highlighters_agree_with_the_grammar_and_each_other(path: Path):
    text = path.read_text(encoding="utf-8")
    lark = _lark_categories(text)
    pyg = _pygments_categories(text)
    tm = _TextMate(TEXTMATE).categories(text)
    lines = text.split("\n")

    def where(i: int) -> str:
        line = text.count("\n", 0, i)
        return f"{path.name}:{line + 1}:{i - (text.rfind(chr(10), 0, i) + 1) + 1} in {lines[line]!r}"

    for i, cat in lark.items():
        assert pyg[i] == cat, f"pygments says {pyg[i]}, the grammar {cat}: {where(i)}"
        assert tm[i] == cat, f"textmate says {tm[i]}, the grammar {cat}: {where(i)}"
    for i, c in enumerate(text):
        if not c.isspace():
            assert pyg[i] == tm[i], f"pygments says {pyg[i]}, textmate {tm[i]}: {where(i)}"


def test_every_keyword_of_the_grammar_is_highlighted_and_only_where_it_is_one():
    assert KEYWORDS == {"env", "event", "main", "task", "rules", "experiment", "reward", "policy"}
    seen = set()
    for path in SOURCES:
        text = path.read_text(encoding="utf-8")
        seen |= {v for _, t, v in KprLexer().get_tokens_unprocessed(text) if t in Keyword}
    assert seen == KEYWORDS  # the files use every keyword: the tests above compare each occurrence
    text = 'experiment { targets = [main, self], methods = [main, kpr] }\n'
    assert [(t, v) for _, t, v in KprLexer().get_tokens_unprocessed(text) if v == "main"] == [(Name, "main")] * 2
    assert _TextMate(TEXTMATE).categories(text)[text.index("main")] == "name"


def test_operators_and_punctuation_of_the_grammar_are_known_to_both():
    literals = {t.pattern.value for t in _grammar_terminals()
                if isinstance(t.pattern, PatternStr) and not t.pattern.value.isalpha()}
    assert literals >= {"<->", "->", "|", "&", "!", "+", "-", "*", "=", "{", "}", "(", ")", "[", "]", ",", ":"}
    for lit in sorted(literals):
        (token,) = [(t, v) for _, t, v in KprLexer().get_tokens_unprocessed(lit) if t not in Whitespace]
        assert token[1] == lit and (token[0] in Operator or token[0] in Punctuation), (lit, token)
        assert set(_TextMate(TEXTMATE).categories(lit)) <= {"operator", "punct"}, lit


def test_the_lexer_is_registered_for_pygments():
    """Declared here; tests/test_packaging.py finds it through pygments in the built wheel."""
    assert KprLexer.aliases == ["kpr"] and KprLexer.filenames == ["*.kpr"]
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert project["entry-points"]["pygments.lexers"] == {"kpr": "kprlang.highlight:KprLexer"}


_ONIGURUMA_ONLY = re.compile(r"\(\?<[A-Za-z]|\\[hGzAKRX]|\\[pP]\{|\\k<|\(\?~")


def _regexes(node, where="$"):
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("match", "begin", "end"):
                yield f"{where}.{key}", value, node
            yield from _regexes(value, f"{where}.{key}")
    elif isinstance(node, list):
        for i, item in enumerate(node):
            yield from _regexes(item, f"{where}[{i}]")


def test_textmate_grammar_is_valid_json_with_regexes_python_reads_alike():
    assert TEXTMATE["scopeName"] == "source.kpr" and TEXTMATE["fileTypes"] == ["kpr"]
    found = list(_regexes(TEXTMATE))
    assert len(found) > 20
    for where, regex, node in found:
        assert not _ONIGURUMA_ONLY.search(regex), f"{where}: {regex!r} uses an Oniguruma-only construct"
        compiled = re.compile(regex)
        key = {"match": "captures", "begin": "beginCaptures", "end": "endCaptures"}[where.rsplit(".", 1)[1]]
        assert all(0 <= int(g) <= compiled.groups for g in node.get(key, {})), f"{where}: no such group"
    includes = re.findall(r'"include": "#([^"]+)"', json.dumps(TEXTMATE))
    assert includes and set(includes) <= set(TEXTMATE["repository"])
    unused = set(TEXTMATE["repository"]) - set(includes)
    assert not unused, f"repository entries no pattern includes: {unused}"
