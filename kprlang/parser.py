"""Text -> `kprlang.ast.File`, with Lark's errors turned into positioned E001/E002 diagnostics.

The grammar (`grammars/kpr.lark`, shipped as package data) is the spec of the syntax; `_ToAst` is the
one place where the parse tree becomes typed AST nodes.

Reentrant: the LALR parser is made once per process (loaded from the user's cache directory when an
earlier process built it, `_cached_lark`) and shared by every call and thread; what one parse collects
(the file's name for spans, the comments the lexer met) lives in a `_Pass` that `parse_text` creates
and binds to the `_PASS` context variable for the duration of the call, so threads, and a parse
started while another is running, each see their own.
"""

from __future__ import annotations

import hashlib
import marshal
import math
import os
import re
import stat
import sys
import threading
import unicodedata
from contextvars import ContextVar
from dataclasses import replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import lark
from lark import Lark, Token, Transformer
from lark.exceptions import UnexpectedCharacters, UnexpectedInput, UnexpectedToken
from lark.grammar import Rule
from lark.lexer import PatternStr, TerminalDef

from kprlang import ast, lalr
from kprlang.ast import Span
from kprlang.diagnostics import Diagnostic, Label

MAX_BYTES = 16 * 1024 * 1024
"""Files larger than this are refused (E002) rather than parsed."""

MAX_FORMULA_NODES = 500_000
"""The tasks and operators all of a file's formulas may hold: past it the parse stops with E005.

A formula node costs about 1.6 KB once lowered (its graph node, its edges to its operand and to the
state node, its syntax node): a 16 MiB `&` chain (3.4 million tasks) took 5.3 GB and 44 s. This keeps
a file's formulas under about 0.8 GB, and is 2.5 times the largest sizes benchmarked (a 100,000-term
`->` chain is 200,000 nodes; 20,000 formulas of bench_compile, 180,000)."""

MAX_DECLARATIONS = 30_000
"""The declarations (env, tasks, rule sets, experiment) a file may hold: past it the parse stops with E006.

A task costs about 8 KB once parsed and checked (its syntax nodes, its reward, its diagnostics): a
16 MiB file of tasks (270,000) took 2.2 GB and 23 s. This keeps a file under about 0.25 GB and 3 s, and
is 1.5 times the largest size benchmarked (20,000 tasks); a KPR study holds tens of tasks."""


@lru_cache(maxsize=1)
def grammar_text() -> str:
    return resources.files("kprlang.grammars").joinpath("kpr.lark").read_text(encoding="utf-8")


class _Pass:
    """What one `parse_text` call needs and collects."""

    __slots__ = ("path", "comments", "formula_nodes", "declarations")

    def __init__(self, path: str):
        self.path = path
        self.comments: list[Token] = []
        self.formula_nodes = 0
        """Tasks and operators the file's formulas hold so far (`MAX_FORMULA_NODES`)."""
        self.declarations = 0
        """Declarations so far (`MAX_DECLARATIONS`)."""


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
    """The parser, made once per process (`_cached_lark`), with `_ToAst` applied during parsing (LALR
    builds no intermediate tree) and comments handed to `_on_comment`. Neither holds per-parse state."""
    global _LARK
    if _LARK is None:
        with _LARK_LOCK:  # two threads' first parses make it once
            if _LARK is None:
                _LARK = _cached_lark(grammar_text(), _runtime_options())
    return _LARK


def _runtime_options() -> dict:
    """The options of `_lark` that are objects of this process (never stored with the tables)."""
    return {"transformer": _ToAst(), "lexer_callbacks": {"COMMENT": _on_comment}}


# ---- the parser's tables, kept on disk between processes ----------------------------------------
#
# Building the parser (lark reads the grammar, then computes its LALR table) took 35 ms of the 0.24 s
# `kprc check` of the five knowledge files; loading what it built takes 5 ms. It is kept in the
# user's cache directory, not generated at build time: an editable install and an edited grammar
# would need a build step to stay in step, a cache keyed by the grammar's text cannot fall out of it.


CACHE_FORMAT = 1
"""The layout of a cache file (`_cached_lark`); a file of another layout is not read."""

BUILD_OPTIONS = {"parser": "lalr", "lexer": "contextual"}
"""The options `_lark`'s tables are built with: part of the cache file's name (`_cache_file`), so that
a parser built with other options is never loaded in their place."""


def _cache_file(grammar: str) -> Path | None:
    """Where the parser of ``grammar`` is kept: ``kprlang/`` in the user's cache directory
    (``$XDG_CACHE_HOME``, else ``~/.cache``; ``%LOCALAPPDATA%`` on Windows), named by a digest of the
    grammar's text, the build options, lark's version and the Python that marshals it. None without a
    home directory."""
    root = os.environ.get("XDG_CACHE_HOME") or (os.environ.get("LOCALAPPDATA") if os.name == "nt" else None)
    try:
        base = Path(root) if root else Path.home() / ".cache"
    except RuntimeError:  # no home directory to be found
        return None
    key = "\0".join((grammar, repr(sorted(BUILD_OPTIONS.items())), lark.__version__, sys.implementation.cache_tag,
                     str(marshal.version)))
    return base / "kprlang" / f"parser-{hashlib.sha256(key.encode()).hexdigest()[:32]}.marshal"


def _cached_lark(grammar: str, runtime: dict) -> Lark:
    """The LALR parser of ``grammar`` with the options ``runtime`` (`_runtime_options`): loaded from
    `_cache_file` when that holds this grammar built by this lark, else built, and then stored there
    for the next process.

    The file holds lark's own serialisation of the parser (`Lark.memo_serialize`: dicts, lists,
    strings and numbers) in `marshal`'s format, that of Python's bytecode caches: no pickle, loading it
    runs no code. It is loaded as lark's standalone parsers load theirs (`Lark._load_from_dict`), once
    the grammar text and lark version stored in it are this process's. It is written atomically (a
    concurrent `kprc check` reads the old file or the whole new one). Any failure to read, load or
    store it (a damaged file, a read-only or full disk, a lark whose serialisation changed) only
    means that the parser is built, as without a cache."""
    path = _cache_file(grammar)
    if path is not None:
        try:
            stored = marshal.loads(path.read_bytes())
            if stored[:3] == (CACHE_FORMAT, grammar, lark.__version__):
                return Lark._load_from_dict(stored[3], stored[4], **runtime)
        except Exception:  # noqa: BLE001 - no cache or an unusable one: built below
            pass
    parser = Lark(grammar, cache=False, **BUILD_OPTIONS, **runtime)
    if path is not None:
        try:
            from kprlang.files import write_bytes_atomic

            data, memo = parser.memo_serialize([TerminalDef, Rule])
            data["options"] = {k: v for k, v in data["options"].items() if k not in runtime}
            write_bytes_atomic(path, marshal.dumps((CACHE_FORMAT, grammar, lark.__version__, data, memo)))
        except Exception:  # noqa: BLE001 - not stored (unwritable, or unmarshallable): built next time
            pass
    return parser


class SourceError(Exception):
    """A file that yields no syntax tree; ``diagnostic`` says why."""

    def __init__(self, diagnostic: Diagnostic):
        super().__init__(diagnostic.message)
        self.diagnostic = diagnostic


# ---- reading ---------------------------------------------------------------------------------


def read_source(path: str | Path) -> str:
    """The file's text, or SourceError(E002) for a missing, unreadable, non-UTF-8 or huge file, or one
    that is not a regular file (a FIFO, a device such as /dev/zero, a socket, a directory).

    The cost is bounded whatever the file claims: the path is looked at (`os.stat`, following
    symlinks) before it is opened, so a FIFO is refused without opening it (opening one blocks until
    a writer comes); it is opened non-blocking and checked again on the descriptor (the path may have
    been replaced in between); and at most `MAX_BYTES` + 1 bytes are read, whatever ``st_size`` says
    (it is 0 for /proc files and devices)."""
    p = Path(path)
    where = Span(file=str(path), line=1, col=1, end_line=1, end_col=1)

    def fail(msg: str, hint: str | None = None) -> SourceError:
        return SourceError(Diagnostic(code="E002", message=msg, span=where, hint=hint))

    too_big = f"the limit is {MAX_BYTES // 2**20} MiB"
    try:
        _regular_or_fail(os.stat(p).st_mode, fail)
        fd = os.open(p, os.O_RDONLY | _O_NONBLOCK | _O_NOCTTY | _O_BINARY)
        with os.fdopen(fd, "rb", buffering=0) as fh:
            st = os.fstat(fh.fileno())
            _regular_or_fail(st.st_mode, fail)
            if st.st_size > MAX_BYTES:
                raise fail(f"file is {st.st_size / 2**20:.1f} MiB; {too_big}")
            data = _read_at_most(fh, MAX_BYTES + 1)
        if len(data) > MAX_BYTES:
            raise fail(f"file is larger than {MAX_BYTES // 2**20} MiB; {too_big}")
    except FileNotFoundError:
        raise fail("no such file") from None
    except PermissionError:
        raise fail("permission denied") from None
    except IsADirectoryError:
        raise fail("is a directory, not a .kpr file") from None
    except OSError as e:
        raise fail(f"cannot read file: {e.strerror or e}") from None
    except ValueError as e:  # a NUL in the path
        raise fail(f"cannot read file: {e}") from None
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


_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_O_NOCTTY = getattr(os, "O_NOCTTY", 0)
_O_BINARY = getattr(os, "O_BINARY", 0)
_NOT_REGULAR = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _regular_or_fail(mode: int, fail) -> None:
    if stat.S_ISREG(mode):
        return
    if stat.S_ISDIR(mode):
        raise fail("is a directory, not a .kpr file")
    what = next((name for test, name in _NOT_REGULAR if test(mode)), "not a regular file")
    raise fail(f"is {what}, not a regular file", "kprc reads only regular files (a symlink to one is fine)")


def _read_at_most(fh, n: int) -> bytes:
    """Up to ``n`` bytes (fewer only at the end of the file)."""
    chunks: list[bytes] = []
    while n > 0:
        chunk = fh.read(min(n, 1 << 20))
        if not chunk:
            break
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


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


def _may_come(tables: lalr.Tables | None, text: str, err: UnexpectedInput) -> set[str] | None:
    """The terminals that may really come where ``err`` was found (`lalr.accepts`, on the parser as it
    was before the offending token); None where lark's internals are not found (`lalr.tables`). The
    text up to there is parsed again: an error costs one more parse of what came before."""
    if tables is None:
        return None
    tok = getattr(err, "token", None)
    at = len(text) if tok is None or tok.type == "$END" else tok.start_pos
    if isinstance(err, UnexpectedCharacters):
        at = err.pos_in_stream
    token = _PASS.set(_Pass("<again>"))  # its counts start afresh
    try:
        return lalr.accepts(tables, lalr.drive(tables, text, stop_at=at))
    except UnexpectedInput:  # cannot happen: the text before the error parsed once already
        return None
    finally:
        _PASS.reset(token)


_DANGLING = re.compile(r"(<->|->|[&|!])[ \t]*(?:#[^\n]*)?\n\s*[A-Za-z_][A-Za-z0-9_]*[ \t]*\Z")
"""An operator that ends a line, then the name before the offending ``:``: a formula left unfinished
(`_syntax_diagnostic`)."""

_PAREN_OR_SKIPPED = re.compile(r'"(?:[^"\\\n]|\\.)*"|#[^\n]*|[()]')
"""A string or a comment (skipped whole), or a parenthesis: what `_unclosed_paren` reads."""


def _unclosed_paren(text: str, pos: int) -> int | None:
    """The offset of the innermost ``(`` before ``pos`` that no ``)`` closes there, or None."""
    opened: list[int] = []
    for m in _PAREN_OR_SKIPPED.finditer(text, 0, pos):
        if m.group() == "(":
            opened.append(m.start())
        elif m.group() == ")" and opened:
            opened.pop()
    return opened[-1] if opened else None


def _syntax_diagnostic(err: UnexpectedInput, path: str, text: str, may_come: set[str] | None = None) -> Diagnostic:
    """E001 for lark's error, listing ``may_come`` where given (`_may_come`) rather than the terminals
    of the state lark stopped in, and pointing at the ``(`` left open where a ``)`` may come. Lines
    and columns are lark's (only ``\n`` ends a line, as in `render_text`; ``str.splitlines`` also
    splits at form feeds, U+2028, ``\x85``...)."""
    if isinstance(err, UnexpectedCharacters):
        line, col, pos = err.line, err.column, err.pos_in_stream
        found = text[pos] if pos < len(text) else ""
        two = text[pos: pos + 2]
        if two in ("=>", "&&", "||", "=="):
            found = two
        message = f"unexpected character '{found}'"
        expected = set(err.allowed or ())
        width = len(found)
    elif isinstance(err, UnexpectedToken) and err.token.type != "$END":
        tok = err.token
        line, col, pos, found = tok.line, tok.column, tok.start_pos, str(tok)
        kind = {"NAME": "name ", "NUMBER": "number ", "STRING": "string "}.get(tok.type, "")
        message = f"unexpected {kind}'{found}'"
        expected = set(err.expected)
        width = max(1, len(found))
        if found in ("&", "|") and text[tok.start_pos - 1: tok.start_pos] == found:
            found *= 2
    else:
        # The end of the file, shown where the last token ends (lark's $END token borrows its position;
        # a file of no token cannot end too early). A point, not a character: the span is empty.
        end = getattr(err, "token", None)
        if end is not None and end.end_line is not None and end.end_pos is not None:
            line, col, pos = end.end_line, end.end_column, end.end_pos
        else:
            line = text.count("\n") + 1
            pos = len(text)
            col = pos - (text.rfind("\n") + 1) + 1
        found = ""
        message = "unexpected end of file"
        expected = set(getattr(err, "expected", ()) or ())
        width = 0
    if may_come:
        expected = may_come
    if found == ":" and (dangling := _DANGLING.search(text, 0, pos)):
        # `r1: TM -> T1 &` then `r2: ...`: the next formula's name was read as the operand, and only its
        # colon showed the formula had ended: the error is the operator left without its right side.
        op = dangling.group(1)
        pos = dangling.start(1)
        line = text.count("\n", 0, pos) + 1
        col = pos - (text.rfind("\n", 0, pos) + 1) + 1
        return Diagnostic(code="E001", message=f"'{op}' at the end of the formula has no right-hand side",
                          span=Span(file=path, line=line, col=col, end_line=line, end_col=col + len(op)),
                          hint=f"a formula is one expression: give '{op}' its operand, or drop it")
    words = _expected_words(expected)
    if words:
        message += f"; expected {words}"
    span = Span(file=path, line=line, col=col, end_line=line, end_col=col + width)
    labels: tuple[Label, ...] = ()
    if "RPAR" in expected and (opened := _unclosed_paren(text, pos)) is not None:
        o_line = text.count("\n", 0, opened) + 1
        o_col = opened - (text.rfind("\n", 0, opened) + 1) + 1
        labels = (Label(span=Span(file=path, line=o_line, col=o_col, end_line=o_line, end_col=o_col + 1),
                        message="this `(` is not closed"),)
    hint = _hint_for(found, expected)
    if found == "*" and text[pos - 1: pos] == "*":
        hint = "a reward is a sum of `coefficient * event` terms: there is no `**`"
    before = _word_before(text, pos)
    if before.lower() in _OPERATOR_WORDS:
        # `TM -> T1 and T2` parses `and` as the next formula's name and fails one token later.
        hint = _hint_for(before, expected)
    return Diagnostic(code="E001", message=message, span=span, hint=hint, labels=labels)


_OPERATOR_WORDS = ("and", "or", "not", "implies", "iff")
_WORD_AT_END = re.compile(r"[A-Za-z_]{1,8}\Z")


def _word_before(text: str, pos: int) -> str:
    """The word (ASCII letters and underscores, whitespace after it skipped) that ends just before
    ``pos``, when it is short enough to be an operator word; "" otherwise. Only the 1,000 characters
    before ``pos`` are looked at (a regex searched up to ``pos`` was quadratic on a long run of
    letters)."""
    window = text[max(0, pos - 1000):pos].rstrip()
    m = _WORD_AT_END.search(window, max(0, len(window) - 9))
    if m is None or (m.start() > 0 and window[m.start() - 1] in _LETTERS):
        return ""  # no word, or longer than any operator word
    return m[0]


_LETTERS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_")


# ---- tree -> AST --------------------------------------------------------------------------------


_ESCAPE = re.compile(r"""\\(?:(?P<simple>[\\"'abfnrtv])|(?P<oct>[0-7]{1,3})|x(?P<x>[0-9A-Fa-f]{2})"""
                     r"|u(?P<u>[0-9A-Fa-f]{4})|U(?P<U>[0-9A-Fa-f]{8})|N\{(?P<N>[^}\"]{1,100})\}|(?P<bad>.?))")
_SIMPLE = {"\\": "\\", '"': '"', "'": "'", "a": "\a", "b": "\b", "f": "\f", "n": "\n", "r": "\r", "t": "\t",
           "v": "\v"}
_DIGITS = {"x": "2 hex digits", "u": "4 hex digits", "U": "8 hex digits", "N": "a name in braces, as in \\N{BULLET}"}
_ESCAPES_HINT = ('a backslash starts an escape: \\n, \\t, \\", \\\\, \\xe9, \\u00e9, \\N{...}; '
                 "write \\\\ for a backslash itself (or / in a path)")


def _unquote(tok: Token) -> str:
    """The text of a STRING token, its escapes (Python's: ``\\n \\t \\" \\\\ \\xhh \\uhhhh \\Uhhhhhhhh
    \\N{name} \\ooo``) applied; any other backslash is an E001 at that escape. (The text is already
    str: decoding it again as bytes garbled every non-ASCII character of a string with an escape.)"""
    s = str(tok)[1:-1]
    if "\\" not in s:
        return s
    return _ESCAPE.sub(lambda m: _escaped(m, tok), s)


def _escaped(m: re.Match, tok: Token) -> str:
    if m["simple"] is not None:
        return _SIMPLE[m["simple"]]
    if m["oct"] is not None:
        return chr(int(m["oct"], 8))
    if m["N"] is not None:
        try:
            return unicodedata.lookup(m["N"])
        except KeyError:
            return _bad_escape(m, tok, f"unknown character name in '{m[0]}'")
    if m["bad"] is not None:
        c = m["bad"]
        if c in _DIGITS:
            return _bad_escape(m, tok, f"incomplete escape '{m[0]}' in a string: \\{c} takes {_DIGITS[c]}",
                               _ESCAPES_HINT)
        return _bad_escape(m, tok, f"unknown escape '{m[0]}' in a string", _ESCAPES_HINT)
    code = int(m["x"] or m["u"] or m["U"], 16)
    if code > 0x10FFFF:
        return _bad_escape(m, tok, f"'{m[0]}' is beyond the last Unicode character (\\U0010ffff)")
    if 0xD800 <= code <= 0xDFFF:
        return _bad_escape(m, tok, f"'{m[0]}' is a surrogate, not a character")
    return chr(code)


def _bad_escape(m: re.Match, tok: Token, message: str, hint: str | None = None):
    col = tok.column + 1 + m.start()  # strings hold no newline: the escape is on the token's line
    span = _S(file=_PASS.get().path, line=tok.line, col=col, end_line=tok.line, end_col=col + len(m[0]))
    raise SourceError(Diagnostic(code="E001", message=message, span=span, hint=hint))


MAX_NUMBER_CHARS = 100
"""A number is at most this many characters long (an int of more digits is beyond every range a
setting has, and beyond what Python converts without a limit)."""


def _number(tok: Token) -> int | float:
    """The value of a NUMBER token; E001 for one longer than `MAX_NUMBER_CHARS` or beyond the float
    range (``1e999``)."""
    s = str(tok)
    if len(s) > MAX_NUMBER_CHARS:
        _bad_number(tok, f"number too long: {len(s)} characters (at most {MAX_NUMBER_CHARS})")
    value = int(s) if s.isdigit() else float(s)
    if not math.isfinite(value):
        _bad_number(tok, f"number too large: {s} is beyond the float range (about 1.8e308)")
    return value


def _bad_number(tok: Token, message: str):
    span = _S(file=_PASS.get().path, line=tok.line, col=tok.column, end_line=tok.end_line, end_col=tok.end_column)
    raise SourceError(Diagnostic(code="E001", message=message, span=span))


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


def _count_formula_node(tok: Token) -> None:
    """One more task or operator; E005 at ``tok`` past `MAX_FORMULA_NODES` (``&`` and ``|`` chains
    are n-ary: their operands are counted, as tasks or operators)."""
    p = _PASS.get()
    p.formula_nodes += 1
    if p.formula_nodes > MAX_FORMULA_NODES:
        span = _S(p.path, tok.line, tok.column, tok.end_line, tok.end_column)
        raise SourceError(Diagnostic(
            code="E005", span=span,
            message=f"the formulas hold more than {MAX_FORMULA_NODES:,} tasks and operators (the limit)",
            hint="a KPR formula relates a few tasks to the main one; split the knowledge into smaller files"))


def _declared(span: Span) -> Span:
    """One more declaration, spanning ``span``; E006 at its start past `MAX_DECLARATIONS`."""
    p = _PASS.get()
    p.declarations += 1
    if p.declarations > MAX_DECLARATIONS:
        raise SourceError(Diagnostic(
            code="E006", span=_S(span.file, span.line, span.col, span.line, span.col + 1),
            message=f"the file holds more than {MAX_DECLARATIONS:,} declarations (the limit)",
            hint="a KPR study relates tens of tasks; split the knowledge into smaller files"))
    return span


class _Chain:
    """An `&` or `|` chain not yet made an `ast.Op`: its parts are formulas and chains of the same
    operator (parenthesised inside it), flattened once, by `_op`, when something else takes it."""

    __slots__ = ("span", "op", "parts")

    def __init__(self, span: Span, op: str, parts: list):
        self.span, self.op, self.parts = span, op, parts


def _op(e):
    """``e`` as a formula: a `_Chain` flattened (iteratively, left to right) into one n-ary Op."""
    if not isinstance(e, _Chain):
        return e
    args: list = []
    stack = [iter(e.parts)]
    while stack:
        for part in stack[-1]:
            if isinstance(part, _Chain):
                stack.append(iter(part.parts))
                break
            args.append(part)
        else:
            stack.pop()
    return _C(span=e.span, op=e.op, args=tuple(args))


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
        return _S(_PASS.get().path, tok.line, tok.column, tok.end_line, tok.end_column)

    def _s(self, children) -> Span:
        a, b = children[0], children[-1]
        if type(a) is tuple or type(b) is tuple:  # a task body or settings: a tuple of tokens and nodes
            a, b = _first_last(tuple(children), False), _first_last(tuple(children), True)
        if isinstance(a, Token):
            line, col = a.line, a.column
        else:
            line, col = a.span.line, a.span.col
        if isinstance(b, Token):
            end_line, end_col = b.end_line, b.end_column
        else:
            end_line, end_col = b.span.end_line, b.span.end_col
        return _S(_PASS.get().path, line, col, end_line, end_col)

    def _name(self, tok: Token) -> ast.Name:
        return ast.Name(self._tok(tok), tok.value)

    # -- values and calls
    def value(self, ch):
        if len(ch) == 2:  # MINUS NUMBER
            return ast.Value(span=self._s(ch), kind="number", value=-_number(ch[1]))
        tok = ch[0]
        kind = {"STRING": "string", "NUMBER": "number"}.get(tok.type, "name")
        value = _unquote(tok) if kind == "string" else _number(tok) if kind == "number" else str(tok)
        return ast.Value(self._tok(tok), kind, value)

    def list(self, ch):
        return ast.ListValue(span=self._s(ch), items=tuple(_nodes(ch)))

    def named_arg(self, ch):
        return ast.Arg(span=self._s(ch), name=self._name(ch[0]), value=ch[1])

    def positional_arg(self, ch):
        return ast.Arg(ch[0].span, None, ch[0])

    def call(self, ch):
        return ast.Call(span=self._s(ch), func=self._name(ch[0]), args=tuple(_nodes(ch[1:])))

    event = call

    def setting(self, ch):
        return ast.Setting(span=self._s(ch), key=self._name(ch[0]), value=ch[1])

    def settings(self, ch):
        return tuple(_nodes(ch))

    # -- rewards
    def scaled_event(self, ch):
        return ast.RewardTerm(span=self._s(ch), coef=float(_number(ch[0])), event=ch[1])

    def unit_event(self, ch):
        return ast.RewardTerm(ch[0].span, 1.0, ch[0])

    def constant(self, ch):
        return ast.RewardTerm(self._tok(ch[0]), float(_number(ch[0])), None)

    def reward(self, ch):
        terms, sign = [], 1.0
        for c in ch:
            if isinstance(c, Token):
                sign = -1.0 if c.type == "MINUS" else 1.0
            else:
                terms.append(c if sign == 1.0 else ast.RewardTerm(c.span, sign * c.coef, c.event))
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
            span=_declared(self._s(ch)), is_main=is_main, name=self._name(ch[1]), description=_unquote(ch[2]), fields=fields
        )

    def main_decl(self, ch):
        return self._task(ch, True)

    def task_decl(self, ch):
        return self._task(ch, False)

    def env_decl(self, ch):
        gym_id, body = None, ()
        for c in ch[2:]:
            if isinstance(c, Token):
                gym_id = ast.Value(span=self._tok(c), kind="string", value=_unquote(c))
            else:
                body = c
        nodes = _nodes(body)
        return ast.EnvDecl(span=_declared(self._s(ch)), name=self._name(ch[1]), gym_id=gym_id,
                           settings=tuple(n for n in nodes if isinstance(n, ast.Setting)),
                           events=tuple(n for n in nodes if isinstance(n, ast.EventDecl)))

    def env_body(self, ch):
        return tuple(ch)  # braces kept: the declaration's span ends at its '}'

    def event_param_values(self, ch):
        return ast.EventParam(span=self._s(ch), name=self._name(ch[0]), type=None, values=ch[1])

    def event_param_type(self, ch):
        names = _tokens(ch)
        return ast.EventParam(span=self._s(ch), name=self._name(names[0]), type=self._name(names[1]), values=None)

    def event_params(self, ch):
        return tuple(_nodes(ch))

    def event_sig(self, ch):
        params: tuple = ()
        kind, doc = None, None
        for c in ch[2:]:
            if isinstance(c, tuple):
                params = c
            elif isinstance(c, Token) and c.type == "NAME":
                kind = self._name(c)
            elif isinstance(c, Token) and c.type == "STRING":
                doc = _unquote(c)
        return ast.EventDecl(span=self._s(ch), name=self._name(ch[1]), params=params, kind=kind, doc=doc)

    def experiment_decl(self, ch):
        return ast.ExperimentDecl(span=_declared(self._s(ch)), settings=ch[1])

    # -- formulas
    def var(self, ch):
        _count_formula_node(ch[0])
        return ast.Var(self._tok(ch[0]), ch[0].value)

    def group(self, ch):
        return ch[1]  # the parenthesised formula; the parentheses only group

    def not_(self, ch):
        _count_formula_node(ch[0])
        return _C(span=self._s(ch), op="not", args=(_op(ch[1]),))

    def _nary(self, ch, op: str):
        # The grammar gives a chain `a & b & c` as one flat list of children (not nested binary
        # nodes, which made a long chain quadratic: each level copied its left side's arguments).
        # A chain inside it, `a & (b & c)`, is flattened into it; chains are kept as `_Chain`s until
        # an other operator or the formula takes them, so a deep nest of parentheses stays linear.
        return _Chain(self._s(ch), op, [c if isinstance(c, _Chain) and c.op == op else _op(c) for c in _nodes(ch)])

    def and_(self, ch):
        return self._nary(ch, "and")

    def or_(self, ch):
        return self._nary(ch, "or")

    def implies(self, ch):
        _count_formula_node(ch[1])
        return _C(span=self._s(ch), op="implies", args=tuple(map(_op, _nodes(ch))))

    def iff(self, ch):
        _count_formula_node(ch[1])
        return _C(span=self._s(ch), op="iff", args=tuple(map(_op, _nodes(ch))))

    def formula_decl(self, ch):
        return ast.FormulaDecl(span=self._s(ch), name=self._name(ch[0]), expr=_op(ch[1]))

    def rules_decl(self, ch):
        return ast.RulesDecl(span=_declared(self._s(ch)), name=self._name(ch[1]), formulas=tuple(_nodes(ch[2:])))

    def subset_decl(self, ch):
        names = [t for t in _tokens(ch) if t.type == "NAME"]
        return ast.SubsetDecl(
            span=_declared(self._s(ch)), name=self._name(names[0]), base=self._name(names[1]),
            members=tuple(self._name(t) for t in names[2:]),
        )

    def sample_decl(self, ch):
        return ast.SampleDecl(span=_declared(self._s(ch)), name=self._name(ch[1]), call=ch[2])

    def start(self, ch):
        return ast.File(path=self.path, decls=tuple(ch))


def _comment(tok: Token, text: str, path: str) -> ast.Comment:
    line_start = text.rfind("\n", 0, tok.start_pos) + 1
    span = _S(file=path, line=tok.line, col=tok.column, end_line=tok.end_line, end_col=tok.end_column)
    return ast.Comment(span=span, text=str(tok), own_line=not text[line_start:tok.start_pos].strip())


def parse_text(text: str, path: str = "<input>") -> ast.File:
    """Parse ``text`` (its comments in ``File.comments``); raises SourceError(E001) on the first
    syntax error. Safe to call from several threads at once."""
    return _parse(text, path, fast=True)


Counted = tuple[int, int]
"""What the limits count, formula nodes and declarations (`MAX_FORMULA_NODES`, `MAX_DECLARATIONS`)."""


def parse_part(text: str, path: str, counted: Counted = (0, 0)) -> tuple[ast.File, Counted]:
    """`parse_text` of one part of a file, made of whole declarations where it is in the file (what is
    before it only as its newlines: `kprlang.recovery`), the limits counting the ``counted`` of the
    file's parts parsed before; the tree and what is counted with this part."""
    state = _Pass(path)
    state.formula_nodes, state.declarations = counted
    return _parse(text, path, fast=True, state=state), (state.formula_nodes, state.declarations)


def _parse(text: str, path: str, fast: bool, state: _Pass | None = None) -> ast.File:
    """``fast``: `kprlang.lalr.drive` (lark's tables, callbacks and lexing rules, driven in one loop);
    otherwise lark's own parser, the reference it is tested against. ``state``: the pass's counts to
    start from (`parse_part`)."""
    parser = _lark()
    tables = lalr.tables(parser, _ToAst) if fast else None
    state = state or _Pass(path)
    token = _PASS.set(state)
    try:
        file = lalr.drive(tables, text) if tables is not None else parser.parse(text)
    except UnexpectedInput as err:
        may_come = _may_come(tables or lalr.tables(parser, _ToAst), text, err)  # the same for either loop
        raise SourceError(_syntax_diagnostic(err, path, text, may_come)) from None
    finally:
        _PASS.reset(token)
    return replace(file, comments=tuple(_comment(t, text, path) for t in state.comments))
