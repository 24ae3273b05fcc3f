"""Going on after a syntax error: every E001 of a file, then the checks of what parsed.

The parser stops at the first token the grammar cannot take. `parse_recovering` reports it, blanks the
smallest piece of text around it that lets the parse go past it, and parses again, as rustc and miniwdl
skip to the next statement or item:

1. the offending line, within the declaration's braces (a formula, a `reward =` line, a setting), or
   the line before the declaration's closing brace where the error is that brace (an unclosed `(`);
2. else what is between the declaration's outermost braces (the header, and so its name, stays);
3. else the whole declaration (the item), from its keyword to the next one. An error found at the
   keyword of a declaration that starts a line belongs to the one before it (an unclosed brace or
   parenthesis): that one is blanked.

A piece is accepted when the next parse gets past it and past where the last one stopped (or succeeds).
Blanking keeps every newline and offset, so each later error is reported where it is in the file. Past
`MAX_SYNTAX_ERRORS`, or where no piece gets the parse further, the rest goes unreported.

No parse reads the whole file again (`_window`): what lies before a declaration the parser got into
is whole declarations, which a parse from that declaration's keyword on needs not read (only its
newlines are kept, for the lines); and whether a piece lets the parse past it is known a line past
it, so a trial stops two lines after. Each error costs parses of its own declarations, not of the
file (`benchmarks/bench_compile.py`: a 1,026-line file with 19 errors is checked in under 3 times the
time of the same file without them).

What the checker then says about a declaration that had a syntax error would mislead (a task whose
`reward` line was blanked "declares no reward"), so `Recovered.misleads` says which diagnostics to drop:
any inside such a declaration; an undefined-name error (E102, E103) about a name whose declaration was
blanked whole; "no env" or "no main task" (E003, E004) when such a declaration was; and W205 (an
unused task), since a blanked formula may have used it.
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass, field

from kprlang import ast
from kprlang.diagnostics import Diagnostic
from kprlang.parser import SourceError, parse_part, parse_text

MAX_SYNTAX_ERRORS = 20
"""Syntax errors reported in one file at most."""

_ITEM = re.compile(r"^[ \t]*(env|main|task|rules|experiment)\b[ \t]*([A-Za-z_][A-Za-z0-9_]*)?", re.M)
"""A declaration that starts a line: its keyword and, where it has one, its name."""

_SKIPPED_OR_BRACE = re.compile(r'"(?:[^"\\\n]|\\.)*"|#[^\n]*|[{}]')
"""A string or a comment (skipped whole), or a brace."""


@dataclass
class Recovered:
    """The tree of what parsed, and what the syntax errors took away."""

    file: ast.File | None
    """The syntax tree of the text with the pieces blanked; None where the parse never got through."""
    errors: list[Diagnostic] = field(default_factory=list)
    """Every E001 found, in the order found (source order)."""
    pieces: list[tuple[int, int]] = field(default_factory=list)
    """The blanked pieces (offsets ``[start, end)``)."""
    headers: list[tuple[int, int]] = field(default_factory=list)
    """The first line of each declaration that held a syntax error, where the checker reports what
    the declaration as a whole lacks (no reward, no formula)."""
    lost: set[str] = field(default_factory=set)
    """The names declared in the blanked pieces: tasks, rule sets, formulas."""
    lost_keywords: set[str] = field(default_factory=set)
    """The keywords of the declarations blanked whole (``env``, ``main``, ...)."""
    damaged: set[str] = field(default_factory=set)
    """The names of the declarations that held a syntax error: which formulas a rule set has is not
    known, so "has no formula" about one is not said."""

    def misleads(self, d: Diagnostic, offset: int) -> bool:
        """Whether the checker's ``d`` (its span starting at ``offset`` in the text) is one to drop."""
        if not self.errors:
            return False
        if any(a <= offset < b for a, b in (*self.pieces, *self.headers)) or d.code == "W205":
            return True
        if d.code in ("E102", "E103", "E117"):
            return (d.code == "E117" and bool(self.lost) or any(f"'{name}'" in d.message for name in self.lost)
                    or d.code == "E103" and any(d.message.startswith(f"rule set '{name}' has no formula")
                                                for name in self.damaged))
        return (d.code == "E003" and "env" in self.lost_keywords) or (d.code == "E004" and "main" in self.lost_keywords)


_DECLARED = re.compile(r"\b(?:env|main|task|rules)[ \t]+([A-Za-z_]\w*)|([A-Za-z_]\w*)[ \t]*:")
"""A name declared: a task, main task, env or rule set after its keyword, or a formula's label (an
event's typed argument, ``n: int``, reads as one too: at worst a diagnostic about it is dropped)."""


def parse_recovering(text: str, path: str) -> Recovered:
    """`kprlang.parser.parse_text` that goes on after each syntax error (the module docstring). Any
    other error of the parser (a file past a size limit, E005) is raised as it is."""
    out = Recovered(file=None)
    current, resume = text, 0  # `resume`: a declaration the parser got into (the module docstring)
    starts: list[int] = []
    entered = [0]  # where the parser is as it starts, in ``current`` (`_entered`), up to `resume`
    while True:
        try:
            tail, counted = parse_part(_window(current, resume, len(current)), path)
            if resume:  # the declarations before `resume` parse (the parser got past them): the whole tree
                head, _ = parse_part(current[:resume], path, counted)
                tail = ast.File(path=path, decls=head.decls + tail.decls, comments=head.comments + tail.comments)
            out.file = tail
            return out
        except SourceError as e:
            if e.diagnostic.code != "E001":
                if out.errors:  # found in a text already cut: report what was found
                    return out
                raise
            error = e.diagnostic
        out.errors.append(error)
        if len(out.errors) >= MAX_SYNTAX_ERRORS:
            return out
        starts = starts or _line_starts(text)  # only once there is an error: a clean file pays nothing
        at = starts[error.span.line - 1] + error.span.col - 1
        found = _skip(current, at, starts, entered, path)
        if found is None:
            return out
        current, (start, end), (a, b), resume = found
        entered = [s for s in entered if s <= resume]  # the text before the piece is as it was
        out.pieces.append((a, b))
        header_end = text.find("\n", start)
        out.headers.append((start, len(text) if header_end < 0 else header_end))
        out.lost |= {m.group(1) or m.group(2) for m in _DECLARED.finditer(text, a, b)}
        if m := _ITEM.match(text, start):
            out.damaged |= {m.group(2)} if m.group(2) else set()
            if (a, b) == (start, end):
                out.lost_keywords.add(m.group(1))


def _skip(text: str, at: int, starts: list[int], entered: list[int], path: str
          ) -> tuple[str, tuple[int, int], tuple[int, int], int] | None:
    """The text with the first piece around the error at offset ``at`` blanked that the parse gets past,
    the declaration it lies in, the piece, and the declaration a parse of the new text may start at
    (`_window`); None if no piece is. ``starts``: the offsets of the text's lines; ``entered``: the
    declarations the parser got into (`_entered`) known so far, in order, extended here up to ``at``."""
    found = list(_ITEM.finditer(text))
    starts_of_items = [m.start() for m in found]
    keyword = next((i for i, m in enumerate(found) if m.start(1) == at), None)
    if keyword:  # the error is a declaration's keyword: the one before it is left open
        start, end = starts_of_items[keyword - 1], starts_of_items[keyword]
    else:
        start = max((s for s in starts_of_items if s <= at), default=0)
        end = next((s for s in starts_of_items if s > at), len(text))
    line_start = text.rfind("\n", 0, at) + 1
    line_end = text.find("\n", at)
    line_end = len(text) if line_end < 0 else line_end
    pieces = []
    braces = _outer_braces(text, start, end)
    if braces is not None and at == braces[1] and line_start > braces[0] + 1:
        # at the block's `}`: the line before it was left unfinished (an unclosed `(`, a dangling operator)
        before = text.rfind("\n", 0, line_start - 1) + 1
        if before > braces[0]:
            pieces.append((before + len(text[before:line_start]) - len(text[before:line_start].lstrip()), line_start - 1))
    if braces is not None and braces[0] < line_start and at < braces[1]:
        first = max(line_start, braces[0] + 1)
        pieces.append((first + len(text[first:line_end]) - len(text[first:line_end].lstrip()), min(line_end, braces[1])))
    if braces is not None and braces[0] < at:
        pieces.append((braces[0] + 1, braces[1]))
    pieces.append((start, end))
    entered += _entered(text, entered[-1], at)
    for a, b in pieces:
        if b <= a:
            continue
        blanked = text[:a] + re.sub(r"[^\n]", " ", text[a:b]) + text[b:]
        past = max(b, at + 1)
        resume = max((s for s in entered if s <= a), default=0)
        line = bisect.bisect_right(starts, past)  # the line after the one `past` is on
        cut = starts[line + 1] if line + 1 < len(starts) else len(blanked)
        cut = len(blanked) if _BLANK.match(blanked, cut) else cut  # a window's end of file has a token after it
        if _gets_past(_window(blanked, resume, cut), past, cut < len(blanked), starts, path):  # past the piece, and where it stopped before
            return blanked, (start, end), (a, b), resume
    return None


def _window(text: str, start: int, end: int) -> str:
    """``text[start:end]`` where it is in ``text``: what comes before it only as its newlines.

    ``start`` is a declaration the parser got into (`_entered`), so what is before it is whole
    declarations, which leave the parser as it starts; a parse of the window therefore finds the
    errors of ``text`` from ``start`` to ``end`` where a parse of ``text`` does, at the same lines
    and columns (``start`` begins a line). ``end`` begins a line: no token spans it, and a parse that
    reaches it without an error reports the window's end of file (`_gets_past`)."""
    if start == 0 and end == len(text):
        return text
    return "\n" * text.count("\n", 0, start) + text[start:end]


def _entered(text: str, begin: int, at: int) -> list[int]:
    """The offsets after ``begin``, itself one, of the lines that begin a declaration the parse stopping
    at ``at`` got into: where the parser is as it starts. Its keyword, outside every bracket, was read
    before ``at`` where a keyword may come (not after `=` or after a declaration's keyword, where a name
    comes and `main` is read as one)."""
    out, depth, previous = [], 0, ""
    for m in _TOKEN.finditer(text, begin, at):
        token = m.group()
        if m.group("item"):
            if depth == 0 and previous not in _NAME_COMES_AFTER and m.start() > begin:
                out.append(m.start())
            token = m.group("item").lstrip()
        elif token in _OPENING:
            depth += 1
        elif token in _CLOSING:
            depth = max(0, depth - 1)
        if token[0] != "#":
            previous = token
    return out


_TOKEN = re.compile(r'(?P<item>^[ \t]*(?:env|main|task|rules|experiment)\b)|"(?:[^"\\\n]|\\.)*"|#[^\n]*'
                    r"|[A-Za-z_]\w*|[^\s\w]", re.M)
"""What `_entered` reads: a keyword that starts a line, a string or a comment whole, a word, a
character of punctuation."""

_BLANK = re.compile(r"(?:\s|#[^\n]*)*\Z")
"""Nothing but whitespace and comments to the end."""

_OPENING, _CLOSING = frozenset("{[("), frozenset("}])")

_NAME_COMES_AFTER = frozenset({"=", "env", "main", "task", "rules", "experiment"})
"""The tokens after which a word is a name, even `main` (`targets = [main]`, `rules low = main[r1]`)."""


def _gets_past(window: str, end: int, truncated: bool, starts: list[int], path: str) -> bool:
    """Whether the parse of ``window`` (a `_window` of a text whose lines begin at ``starts``)
    succeeds, stops at or after offset ``end`` of the text, or, ``truncated`` (the window ends before
    the text does), stops at the window's end."""
    try:
        parse_text(window, path)
        return True
    except SourceError as e:
        d = e.diagnostic
        return (d.code != "E001" or truncated and d.message.startswith("unexpected end of file")
                or starts[d.span.line - 1] + d.span.col - 1 >= end)


def _outer_braces(text: str, start: int, end: int) -> tuple[int, int] | None:
    """The offsets of the first ``{`` of ``text[start:end]`` and of the ``}`` that closes it (strings
    and comments skipped), or of the end when none does."""
    depth, opened = 0, None
    for m in _SKIPPED_OR_BRACE.finditer(text, start, end):
        if m.group() == "{":
            opened = m.start() if opened is None else opened
            depth += 1
        elif m.group() == "}" and depth:
            depth -= 1
            if depth == 0:
                return opened, m.start()
    return (opened, end) if opened is not None else None


def _line_starts(text: str) -> list[int]:
    return [0] + [m.end() for m in re.finditer("\n", text)]
