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

A piece is accepted when the next parse gets past it and past where the last one stopped (or succeeds). Blanking keeps every newline and
offset, so each later error is reported where it is in the file. Past `MAX_SYNTAX_ERRORS`, or where no
piece gets the parse further, the rest goes unreported.

What the checker then says about a declaration that had a syntax error would mislead (a task whose
`reward` line was blanked "declares no reward"), so `Recovered.misleads` says which diagnostics to drop:
any inside such a declaration; an undefined-name error (E102, E103) about a name whose declaration was
blanked whole; "no env" or "no main task" (E003, E004) when such a declaration was; and W205 (an
unused task), since a blanked formula may have used it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from kprlang import ast
from kprlang.diagnostics import Diagnostic
from kprlang.parser import SourceError, parse_text

MAX_SYNTAX_ERRORS = 20
"""Syntax errors reported in one file at most; each costs up to four parses of it."""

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
    current = text
    starts: list[int] = []
    while True:
        try:
            out.file = parse_text(current, path)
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
        found = _skip(current, at, path)
        if found is None:
            return out
        current, (start, end), (a, b) = found
        out.pieces.append((a, b))
        header_end = text.find("\n", start)
        out.headers.append((start, len(text) if header_end < 0 else header_end))
        out.lost |= {m.group(1) or m.group(2) for m in _DECLARED.finditer(text, a, b)}
        if m := _ITEM.match(text, start):
            out.damaged |= {m.group(2)} if m.group(2) else set()
            if (a, b) == (start, end):
                out.lost_keywords.add(m.group(1))


def _skip(text: str, at: int, path: str) -> tuple[str, tuple[int, int], tuple[int, int]] | None:
    """The text with the first piece around the error at offset ``at`` blanked that the parse gets past,
    the declaration it lies in and the piece; None if none is."""
    found = list(_ITEM.finditer(text))
    starts = [m.start() for m in found]
    keyword = next((i for i, m in enumerate(found) if m.start(1) == at), None)
    if keyword:  # the error is a declaration's keyword: the one before it is left open
        start, end = starts[keyword - 1], starts[keyword]
    else:
        start = max((s for s in starts if s <= at), default=0)
        end = next((s for s in starts if s > at), len(text))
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
    for a, b in pieces:
        if b <= a:
            continue
        blanked = text[:a] + re.sub(r"[^\n]", " ", text[a:b]) + text[b:]
        if _gets_past(blanked, max(b, at + 1), path):  # past the piece, and never where it stopped before
            return blanked, (start, end), (a, b)
    return None


def _gets_past(text: str, end: int, path: str) -> bool:
    """Whether the parse of ``text`` succeeds or stops at or after offset ``end``."""
    try:
        parse_text(text, path)
        return True
    except SourceError as e:
        s = e.diagnostic.span
        return e.diagnostic.code != "E001" or _offset(text, s.line, s.col) >= end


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


def _offset(text: str, line: int, col: int) -> int:
    """The offset of 1-based ``line`` and ``col``."""
    start = 0
    for _ in range(line - 1):
        start = text.index("\n", start) + 1
    return start + col - 1
