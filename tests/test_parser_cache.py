"""The parser kept on disk between processes (`kprlang.parser._cached_lark`): the first process builds
and stores it, the next loads it; a damaged or foreign file, or a cache directory that cannot be
written, only means building. (That a loaded parser parses as a built one: tests/test_fuzz.py.)"""

import marshal
import os

import pytest

from kprlang import parser
from kprlang.parser import _cache_file, _cached_lark, _runtime_options, grammar_text

TEXT = '# a comment\nenv goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\nrules h { r1: TM -> !TM }\n'


@pytest.fixture
def cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    return tmp_path


class _Unbuildable(parser.Lark):
    """lark's parser class, refusing to build from a grammar (loading goes through `_load_from_dict`)."""

    def __init__(self, *args, **kwargs):
        raise AssertionError("built from the grammar, not loaded")


def _parses(p) -> bool:
    """Whether parser ``p`` (lark's own loop) gives TEXT's tree with its comment, as the process's does."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(parser, "_LARK", p)
        tree = parser._parse(TEXT, "t.kpr", fast=False)
    return tree == parser._parse(TEXT, "t.kpr", fast=True) and [c.text for c in tree.comments] == ["# a comment"]


def test_the_first_process_stores_the_parser_and_the_next_loads_it(cache_home, monkeypatch):
    grammar = grammar_text()
    built = _cached_lark(grammar, _runtime_options())
    stored = _cache_file(grammar)
    assert stored.parent == cache_home / "kprlang" and os.listdir(stored.parent) == [stored.name]  # no temp file
    monkeypatch.setattr(parser, "Lark", _Unbuildable)
    loaded = _cached_lark(grammar, _runtime_options())
    assert isinstance(loaded, _Unbuildable) and _parses(loaded) and _parses(built)


def test_the_file_is_named_by_the_grammar_and_lark_version(cache_home, monkeypatch):
    grammar = grammar_text()
    first = _cache_file(grammar)
    assert _cache_file(grammar + "\n// edited\n") != first
    monkeypatch.setattr(parser.lark, "__version__", "0.0.0")
    assert _cache_file(grammar) != first


def test_a_parser_built_with_other_options_has_another_file(cache_home, monkeypatch):
    first = _cache_file(grammar_text())
    monkeypatch.setattr(parser, "BUILD_OPTIONS", {**parser.BUILD_OPTIONS, "lexer": "basic"})
    assert _cache_file(grammar_text()) != first


@pytest.mark.parametrize("content", [b"", b"garbage", b"\xe9" * 1000, "ok"])
def test_a_damaged_or_foreign_file_is_rebuilt_and_replaced(cache_home, content):
    grammar = grammar_text()
    path = _cache_file(grammar)
    path.parent.mkdir(parents=True)
    if content == "ok":  # a well-formed file from another grammar that has the same name
        _cached_lark(grammar, _runtime_options())
        fmt, _, version, data, memo = marshal.loads(path.read_bytes())
        content = marshal.dumps((fmt, "start: NAME", version, data, memo))
    path.write_bytes(content)
    assert _parses(_cached_lark(grammar, _runtime_options()))
    assert path.read_bytes() != content  # stored again, whole


def _no_home():
    raise RuntimeError("Could not determine home directory.")  # what pathlib raises without HOME


def test_an_unwritable_cache_directory_only_means_building(tmp_path, monkeypatch):
    (tmp_path / "kprlang").write_text("a file where the directory would be")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert _parses(_cached_lark(grammar_text(), _runtime_options()))
    monkeypatch.setattr(parser.Path, "home", _no_home)
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert _cache_file(grammar_text()) is None and _parses(_cached_lark(grammar_text(), _runtime_options()))
