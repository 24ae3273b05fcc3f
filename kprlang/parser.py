"""Text -> `kprlang.ast.File`, with Lark's errors turned into positioned E001/E002 diagnostics.

The grammar (`grammars/kpr.lark`, shipped as package data) is the spec of the syntax; `_ToAst` is the
one place where the parse tree becomes typed AST nodes.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

from lark import Lark, Token, Transformer, Tree, v_args
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken, VisitError
from lark.lexer import PatternStr

from kprlang import ast
from kprlang.ast import Span
from kprlang.diagnostics import Diagnostic

MAX_BYTES = 16 * 1024 * 1024
"""Files larger than this are refused (E002) rather than parsed."""


@lru_cache(maxsize=1)
def grammar_text() -> str:
    return resources.files("kprlang.grammars").joinpath("kpr.lark").read_text(encoding="utf-8")


@lru_cache(maxsize=1)
def _lark() -> Lark:
    return Lark(grammar_text(), parser="lalr", lexer="contextual", propagate_positions=True, cache=False)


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
    if found.lower() in ("and", "or", "not", "implies"):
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
        message = f"unexpected '{found}'" if tok.type not in ("NAME", "NUMBER", "STRING") else \
            f"unexpected {_describe(tok.type).split(' (')[0]} '{found}'"
        expected = set(err.expected)
        width = max(1, len(found))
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
    return Diagnostic(code="E001", message=message, span=span, hint=_hint_for(found, expected))


# ---- tree -> AST --------------------------------------------------------------------------------


def _span(path: str, meta_or_tok) -> Span:
    m = meta_or_tok
    return Span(file=path, line=m.line, col=m.column, end_line=m.end_line, end_col=m.end_column)


def _unquote(s: str) -> str:
    return bytes(s[1:-1], "utf-8").decode("unicode_escape") if "\\" in s else s[1:-1]


def _number(s: str) -> int | float:
    return int(s) if s.isdigit() else float(s)


def _no_tokens(children) -> list:
    return [c for c in children if not isinstance(c, Token)]


_C = ast.Op.model_construct  # the parser builds trusted nodes; validation would only cost time


@v_args(meta=True)
class _ToAst(Transformer):
    """The single place where Lark's tree becomes `kprlang.ast` nodes."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def _s(self, x) -> Span:
        return _span(self.path, x)

    def _name(self, tok: Token) -> ast.Name:
        return ast.Name.model_construct(span=self._s(tok), value=str(tok))

    # -- values and calls
    def value(self, meta, ch):
        if len(ch) == 2:  # MINUS NUMBER
            return ast.Value.model_construct(span=self._s(meta), kind="number", value=-_number(ch[1]))
        tok = ch[0]
        if tok.type == "STRING":
            return ast.Value.model_construct(span=self._s(tok), kind="string", value=_unquote(tok))
        if tok.type == "NUMBER":
            return ast.Value.model_construct(span=self._s(tok), kind="number", value=_number(tok))
        return ast.Value.model_construct(span=self._s(tok), kind="name", value=str(tok))

    def list(self, meta, ch):
        return ast.ListValue.model_construct(span=self._s(meta), items=tuple(ch))

    def named_arg(self, meta, ch):
        return ast.Arg.model_construct(span=self._s(meta), name=self._name(ch[0]), value=ch[1])

    def positional_arg(self, meta, ch):
        return ast.Arg.model_construct(span=self._s(meta), name=None, value=ch[0])

    def call(self, meta, ch):
        return ast.Call.model_construct(span=self._s(meta), func=self._name(ch[0]), args=tuple(ch[1:]))

    event = call

    def setting(self, meta, ch):
        return ast.Setting.model_construct(span=self._s(meta), key=self._name(ch[0]), value=ch[1])

    def settings(self, meta, ch):
        return tuple(ch)

    # -- rewards
    def scaled_event(self, meta, ch):
        return ast.RewardTerm.model_construct(span=self._s(meta), coef=float(ch[0]), event=ch[1])

    def unit_event(self, meta, ch):
        return ast.RewardTerm.model_construct(span=self._s(meta), coef=1.0, event=ch[0])

    def constant(self, meta, ch):
        return ast.RewardTerm.model_construct(span=self._s(meta), coef=float(ch[0]), event=None)

    def reward(self, meta, ch):
        terms, sign = [], 1.0
        for c in ch:
            if isinstance(c, Token):
                sign = -1.0 if c.type == "MINUS" else 1.0
            else:
                terms.append(c.model_copy(update={"coef": sign * c.coef}))
                sign = 1.0
        return ast.Reward.model_construct(span=self._s(meta), terms=tuple(terms))

    # -- tasks
    def reward_field(self, meta, ch):
        return ast.Field.model_construct(span=self._s(meta), key=self._name(ch[0]), value=ch[1])

    policy_field = reward_field

    def task_body(self, meta, ch):
        return tuple(ch)

    def _task(self, meta, ch, is_main: bool):
        fields = ch[3] if len(ch) > 3 else ()
        return ast.TaskDecl.model_construct(
            span=self._s(meta), is_main=is_main, name=self._name(ch[1]), description=_unquote(ch[2]), fields=fields
        )

    def main_decl(self, meta, ch):
        return self._task(meta, ch, True)

    def task_decl(self, meta, ch):
        return self._task(meta, ch, False)

    def env_decl(self, meta, ch):
        gym_id, settings = None, ()
        for c in ch[2:]:
            if isinstance(c, Token):
                gym_id = ast.Value.model_construct(span=self._s(c), kind="string", value=_unquote(c))
            else:
                settings = c
        return ast.EnvDecl.model_construct(span=self._s(meta), name=self._name(ch[1]), gym_id=gym_id, settings=settings)

    def experiment_decl(self, meta, ch):
        return ast.ExperimentDecl.model_construct(span=self._s(meta), settings=ch[1])

    # -- formulas
    def var(self, meta, ch):
        return ast.Var.model_construct(span=self._s(meta), name=str(ch[0]))

    def not_(self, meta, ch):
        return _C(span=self._s(meta), op="not", args=(ch[1],))

    def _nary(self, meta, ch, op: str):
        args: list = []
        for c in _no_tokens(ch):  # flatten a & (b & c) into one n-ary node
            args.extend(c.args if isinstance(c, ast.Op) and c.op == op else (c,))
        return _C(span=self._s(meta), op=op, args=tuple(args))

    def and_(self, meta, ch):
        return self._nary(meta, ch, "and")

    def or_(self, meta, ch):
        return self._nary(meta, ch, "or")

    def implies(self, meta, ch):
        return _C(span=self._s(meta), op="implies", args=tuple(_no_tokens(ch)))

    def iff(self, meta, ch):
        return _C(span=self._s(meta), op="iff", args=tuple(_no_tokens(ch)))

    def formula_decl(self, meta, ch):
        return ast.FormulaDecl.model_construct(span=self._s(meta), name=self._name(ch[0]), expr=ch[1])

    def rules_decl(self, meta, ch):
        return ast.RulesDecl.model_construct(span=self._s(meta), name=self._name(ch[1]), formulas=tuple(ch[2:]))

    def subset_decl(self, meta, ch):
        return ast.SubsetDecl.model_construct(
            span=self._s(meta), name=self._name(ch[1]), base=self._name(ch[2]),
            members=tuple(self._name(t) for t in ch[3:]),
        )

    def start(self, meta, ch):
        return ast.File.model_construct(path=self.path, decls=tuple(ch))


def parse_text(text: str, path: str = "<input>") -> ast.File:
    """Parse ``text``; raises SourceError(E001) on the first syntax error."""
    try:
        tree: Tree = _lark().parse(text)
    except UnexpectedInput as err:
        raise SourceError(_syntax_diagnostic(err, path, text)) from None
    if not tree.children:
        return ast.File.model_construct(path=path, decls=())
    try:
        return _ToAst(path).transform(tree)
    except VisitError as err:  # a bug in _ToAst, not in the user's file
        raise err.orig_exc from None


def parse_file(path: str | Path) -> tuple[str, ast.File]:
    """(source text, syntax tree) or SourceError(E001/E002)."""
    text = read_source(path)
    return text, parse_text(text, str(path))
