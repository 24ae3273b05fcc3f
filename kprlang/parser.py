"""Text -> `kprlang.ast.File`, with Lark's errors turned into positioned E001/E002 diagnostics.

The grammar (`grammars/kpr.lark`, shipped as package data) is the spec of the syntax; `_ToAst` is the
one place where the parse tree becomes typed AST nodes.

Reentrant: the LALR parser is built once per process and shared by every call and thread; what one
parse collects (the file's name for spans, the comments the lexer met) lives in a `_Pass` that
`parse_text` creates and binds to the `_PASS` context variable for the duration of the call, so
threads, and a parse started while another is running, each see their own.
"""

from __future__ import annotations

import re
import threading
from contextvars import ContextVar
from dataclasses import replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

from lark import Lark, Token, Transformer
from lark.exceptions import UnexpectedCharacters, UnexpectedInput, UnexpectedToken
from lark.lexer import PatternStr

from kprlang import ast
from kprlang.ast import Span
from kprlang.diagnostics import Diagnostic

MAX_BYTES = 16 * 1024 * 1024
"""Files larger than this are refused (E002) rather than parsed."""


@lru_cache(maxsize=1)
def grammar_text() -> str:
    return resources.files("kprlang.grammars").joinpath("kpr.lark").read_text(encoding="utf-8")


class _Pass:
    """What one `parse_text` call needs and collects."""

    __slots__ = ("path", "comments")

    def __init__(self, path: str):
        self.path = path
        self.comments: list[Token] = []


_PASS: ContextVar[_Pass] = ContextVar("kprlang.parser.pass")
"""The pass of the `parse_text` call running in this thread (context); set and reset by that call."""


def _on_comment(tok: Token) -> Token:
    """Lexer callback for the ignored COMMENT terminal: the token is dropped from the parse, kept here."""
    p = _PASS.get(None)
    if p is not None:
        p.comments.append(tok)
    return tok


_LARK: Lark | None = None
_LARK_LOCK = threading.Lock()


def _lark() -> Lark:
    """The parser, built once per process, with `_ToAst` applied during parsing (LALR builds no
    intermediate tree) and comments handed to `_on_comment`. Neither holds per-parse state."""
    global _LARK
    if _LARK is None:
        with _LARK_LOCK:  # two threads' first parses build it once
            if _LARK is None:
                _LARK = Lark(grammar_text(), parser="lalr", lexer="contextual", cache=False,
                             transformer=_ToAst(), lexer_callbacks={"COMMENT": _on_comment})
    return _LARK


class SourceError(Exception):
    """A file that yields no syntax tree; ``diagnostic`` says why."""

    def __init__(self, diagnostic: Diagnostic):
        super().__init__(diagnostic.message)
        self.diagnostic = diagnostic


# ---- reading ---------------------------------------------------------------------------------


def read_source(path: str | Path) -> str:
    """The file's text, or SourceError(E002) for a missing, unreadable, non-UTF-8 or huge file."""
    p = Path(path)
    where = Span(file=str(path), line=1, col=1, end_line=1, end_col=1)

    def fail(msg: str, hint: str | None = None) -> SourceError:
        return SourceError(Diagnostic(code="E002", message=msg, span=where, hint=hint))

    try:
        size = p.stat().st_size
        if p.is_dir():
            raise fail("is a directory, not a .kpr file")
        if size > MAX_BYTES:
            raise fail(f"file is {size / 2**20:.1f} MiB; the limit is {MAX_BYTES // 2**20} MiB")
        data = p.read_bytes()
    except FileNotFoundError:
        raise fail("no such file") from None
    except PermissionError:
        raise fail("permission denied") from None
    except OSError as e:
        raise fail(f"cannot read file: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        span = Span(file=str(path), line=line, col=col, end_line=line, end_col=col + 1)
        raise SourceError(
            Diagnostic(code="E002", message=f"not valid UTF-8 (byte 0x{data[e.start]:02x})", span=span,
                       hint="save the file as UTF-8")
        ) from None
    return text.removeprefix("\ufeff")


# ---- syntax errors in a domain expert's words --------------------------------------------------

_WORDS = {
    "NAME": "a name",
    "NUMBER": "a number",
    "STRING": 'a quoted string ("...")',
    "$END": "the end of the file",
}


def _describe(terminal: str) -> str:
    if terminal in _WORDS:
        return _WORDS[terminal]
    try:
        pattern = _lark().get_terminal(terminal).pattern
    except KeyError:
        return terminal.lower()
    return f"'{pattern.value}'" if isinstance(pattern, PatternStr) else terminal.lower()


def _expected_words(expected: set[str]) -> str:
    words = sorted({_describe(t) for t in expected if not t.startswith("__")}, key=lambda w: (w[0] != "'", w))
    if not words:
        return ""
    if len(words) == 1:
        return words[0]
    return ", ".join(words[:-1]) + " or " + words[-1]


def _hint_for(found: str, expected: set[str]) -> str | None:
    if found in ("=>", "=", "==") and {"ARROW", "IFF"} & expected:
        return "implication is written `->`, equivalence `<->`"
    if found.lower() in _OPERATOR_WORDS:
        return "the operators are `!` (not), `&` (and), `|` (or), `->` (implies), `<->` (iff)"
    if found in ("~", "¬"):
        return "negation is written `!`"
    if found in ("&&", "||"):
        return "write a single `&` or `|`"
    if "COLON" in expected:
        return "each formula starts with its name and a colon, as in `r1: TM -> T1 & T2`"
    if "STRING" in expected and found.isidentifier():
        return "descriptions, paths and rule references are quoted"
    return None


def _syntax_diagnostic(err: UnexpectedInput, path: str, text: str) -> Diagnostic:
    if isinstance(err, UnexpectedCharacters):
        line, col = err.line, err.column
        found = text[err.pos_in_stream] if err.pos_in_stream < len(text) else ""
        two = text[err.pos_in_stream: err.pos_in_stream + 2]
        if two in ("=>", "&&", "||", "=="):
            found = two
        message = f"unexpected character '{found}'"
        expected = set(err.allowed or ())
        width = len(found)
    elif isinstance(err, UnexpectedToken) and err.token.type != "$END":
        tok = err.token
        line, col, found = tok.line, tok.column, str(tok)
        kind = {"NAME": "name ", "NUMBER": "number ", "STRING": "string "}.get(tok.type, "")
        message = f"unexpected {kind}'{found}'"
        expected = set(err.expected)
        width = max(1, len(found))
        if found in ("&", "|") and text[tok.start_pos - 1: tok.start_pos] == found:
            found *= 2
    else:
        lines = text.splitlines() or [""]
        line, col, found = len(lines), len(lines[-1]) + 1, ""
        message = "unexpected end of file"
        expected = set(getattr(err, "expected", ()) or ())
        width = 1
    words = _expected_words(expected)
    if words:
        message += f"; expected {words}"
    span = Span(file=path, line=line, col=col, end_line=line, end_col=col + width)
    hint = _hint_for(found, expected)
    before = _WORD_BEFORE.search(text, 0, _offset(text, line, col))
    if before and before["word"].lower() in _OPERATOR_WORDS:
        # `TM -> T1 and T2` parses `and` as the next formula's name and fails one token later.
        hint = _hint_for(before["word"], expected)
    return Diagnostic(code="E001", message=message, span=span, hint=hint)


_OPERATOR_WORDS = ("and", "or", "not", "implies", "iff")
_WORD_BEFORE = re.compile(r"(?P<word>[A-Za-z_]+)\s*$")


def _offset(text: str, line: int, col: int) -> int:
    """0-based offset of a 1-based (line, col)."""
    start = 0
    for _ in range(line - 1):
        start = text.index("\n", start) + 1
    return start + col - 1


# ---- tree -> AST --------------------------------------------------------------------------------


def _unquote(s: str) -> str:
    return bytes(s[1:-1], "utf-8").decode("unicode_escape") if "\\" in s else s[1:-1]


def _number(s: str) -> int | float:
    return int(s) if s.isdigit() else float(s)


def _nodes(children) -> list:
    """The children that are AST nodes (tokens dropped)."""
    return [c for c in children if not isinstance(c, Token)]


def _tokens(children) -> list[Token]:
    return [c for c in children if isinstance(c, Token)]


def _first_last(x, last: bool):
    """The first (or last) positioned thing inside a child: a token, a node, or a tuple of them."""
    if isinstance(x, tuple):
        for item in reversed(x) if last else x:
            found = _first_last(item, last)
            if found is not None:
                return found
        return None
    return x


_C = ast.Op
_S = Span


class _ToAst(Transformer):
    """The single place where parse results become `kprlang.ast` nodes.

    It runs inside the LALR parser (no intermediate tree), so a rule's span is computed from its
    children: from the start of the first to the end of the last (brackets are named tokens so that
    they count). One instance serves every parse: it keeps no state, and reads the file's name from
    the running call's `_Pass`.
    """

    @property
    def path(self) -> str:
        return _PASS.get().path

    def _tok(self, tok: Token) -> Span:
        return _S(file=self.path, line=tok.line, col=tok.column, end_line=tok.end_line, end_col=tok.end_column)

    def _s(self, children) -> Span:
        children = tuple(children)
        a, b = _first_last(children, False), _first_last(children, True)
        if isinstance(a, Token):
            line, col = a.line, a.column
        else:
            line, col = a.span.line, a.span.col
        if isinstance(b, Token):
            end_line, end_col = b.end_line, b.end_column
        else:
            end_line, end_col = b.span.end_line, b.span.end_col
        return _S(file=self.path, line=line, col=col, end_line=end_line, end_col=end_col)

    def _name(self, tok: Token) -> ast.Name:
        return ast.Name(span=self._tok(tok), value=str(tok))

    # -- values and calls
    def value(self, ch):
        if len(ch) == 2:  # MINUS NUMBER
            return ast.Value(span=self._s(ch), kind="number", value=-_number(ch[1]))
        tok = ch[0]
        kind = {"STRING": "string", "NUMBER": "number"}.get(tok.type, "name")
        value = _unquote(tok) if kind == "string" else _number(tok) if kind == "number" else str(tok)
        return ast.Value(span=self._tok(tok), kind=kind, value=value)

    def list(self, ch):
        return ast.ListValue(span=self._s(ch), items=tuple(_nodes(ch)))

    def named_arg(self, ch):
        return ast.Arg(span=self._s(ch), name=self._name(ch[0]), value=ch[1])

    def positional_arg(self, ch):
        return ast.Arg(span=self._s(ch), name=None, value=ch[0])

    def call(self, ch):
        return ast.Call(span=self._s(ch), func=self._name(ch[0]), args=tuple(_nodes(ch[1:])))

    event = call

    def setting(self, ch):
        return ast.Setting(span=self._s(ch), key=self._name(ch[0]), value=ch[1])

    def settings(self, ch):
        return tuple(_nodes(ch))

    # -- rewards
    def scaled_event(self, ch):
        return ast.RewardTerm(span=self._s(ch), coef=float(ch[0]), event=ch[1])

    def unit_event(self, ch):
        return ast.RewardTerm(span=self._s(ch), coef=1.0, event=ch[0])

    def constant(self, ch):
        return ast.RewardTerm(span=self._s(ch), coef=float(ch[0]), event=None)

    def reward(self, ch):
        terms, sign = [], 1.0
        for c in ch:
            if isinstance(c, Token):
                sign = -1.0 if c.type == "MINUS" else 1.0
            else:
                terms.append(replace(c, coef=sign * c.coef))
                sign = 1.0
        return ast.Reward(span=self._s(ch), terms=tuple(terms))

    # -- tasks
    def reward_field(self, ch):
        return ast.Field(span=self._s(ch), key=self._name(ch[0]), value=ch[1])

    policy_field = reward_field

    def task_body(self, ch):
        return tuple(ch)  # braces kept: the declaration's span ends at its '}'

    def _task(self, ch, is_main: bool):
        fields = tuple(_nodes(ch[3])) if len(ch) > 3 else ()
        return ast.TaskDecl(
            span=self._s(ch), is_main=is_main, name=self._name(ch[1]), description=_unquote(ch[2]), fields=fields
        )

    def main_decl(self, ch):
        return self._task(ch, True)

    def task_decl(self, ch):
        return self._task(ch, False)

    def env_decl(self, ch):
        gym_id, settings = None, ()
        for c in ch[2:]:
            if isinstance(c, Token):
                gym_id = ast.Value(span=self._tok(c), kind="string", value=_unquote(c))
            else:
                settings = c
        return ast.EnvDecl(span=self._s(ch), name=self._name(ch[1]), gym_id=gym_id, settings=settings)

    def experiment_decl(self, ch):
        return ast.ExperimentDecl(span=self._s(ch), settings=ch[1])

    # -- formulas
    def var(self, ch):
        return ast.Var(span=self._tok(ch[0]), name=str(ch[0]))

    def group(self, ch):
        return ch[1]  # the parenthesised formula; the parentheses only group

    def not_(self, ch):
        return _C(span=self._s(ch), op="not", args=(ch[1],))

    def _nary(self, ch, op: str):
        # The grammar gives a chain `a & b & c` as one flat list of children (not nested binary
        # nodes, which made a long chain quadratic: each level copied its left side's arguments).
        args: list = []
        for c in _nodes(ch):  # flatten a & (b & c) into one n-ary node
            args.extend(c.args if isinstance(c, ast.Op) and c.op == op else (c,))
        return _C(span=self._s(ch), op=op, args=tuple(args))

    def and_(self, ch):
        return self._nary(ch, "and")

    def or_(self, ch):
        return self._nary(ch, "or")

    def implies(self, ch):
        return _C(span=self._s(ch), op="implies", args=tuple(_nodes(ch)))

    def iff(self, ch):
        return _C(span=self._s(ch), op="iff", args=tuple(_nodes(ch)))

    def formula_decl(self, ch):
        return ast.FormulaDecl(span=self._s(ch), name=self._name(ch[0]), expr=ch[1])

    def rules_decl(self, ch):
        return ast.RulesDecl(span=self._s(ch), name=self._name(ch[1]), formulas=tuple(_nodes(ch[2:])))

    def subset_decl(self, ch):
        names = [t for t in _tokens(ch) if t.type == "NAME"]
        return ast.SubsetDecl(
            span=self._s(ch), name=self._name(names[0]), base=self._name(names[1]),
            members=tuple(self._name(t) for t in names[2:]),
        )

    def start(self, ch):
        return ast.File(path=self.path, decls=tuple(ch))


def _comment(tok: Token, text: str, path: str) -> ast.Comment:
    line_start = text.rfind("\n", 0, tok.start_pos) + 1
    span = _S(file=path, line=tok.line, col=tok.column, end_line=tok.end_line, end_col=tok.end_column)
    return ast.Comment(span=span, text=str(tok), own_line=not text[line_start:tok.start_pos].strip())


def parse_text(text: str, path: str = "<input>") -> ast.File:
    """Parse ``text`` (its comments in ``File.comments``); raises SourceError(E001) on the first
    syntax error. Safe to call from several threads at once."""
    parser = _lark()
    state = _Pass(path)
    token = _PASS.set(state)
    try:
        file = parser.parse(text)
    except UnexpectedInput as err:
        raise SourceError(_syntax_diagnostic(err, path, text)) from None
    finally:
        _PASS.reset(token)
    return replace(file, comments=tuple(_comment(t, text, path) for t in state.comments))


def parse_file(path: str | Path) -> tuple[str, ast.File]:
    """(source text, syntax tree) or SourceError(E001/E002)."""
    text = read_source(path)
    return text, parse_text(text, str(path))
