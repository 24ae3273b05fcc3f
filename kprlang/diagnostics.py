"""Diagnostics: one stable code per rule, positioned, rendered like ruff/rustc or as JSON.

Text form::

    knowledge/goalgrid.kpr:12:9: E102 undefined task 'T99'
       |
    12 |     r1: TM -> T99 & T5
       |               ^^^
       = hint: declared tasks are TM, T1, T2, ...

JSON form: a list of objects with ``file, line, column, end_line, end_column, code, severity, message``
(1-based, ``end_column`` exclusive), plus ``hint``, ``name`` and ``labels`` (the secondary places,
`Label`: each a position, the same fields, and its message; in text, underlined with ``-``).

GitHub form: one workflow command a diagnostic, which GitHub Actions shows as an annotation on the
file (`render_github`). SARIF 2.1.0, for code-scanning tools, is `kprlang.sarif`.
"""

from __future__ import annotations

import json
import os
import re
from typing import Iterable, Sequence

from pydantic import BaseModel, ConfigDict

from kprlang.ast import Comment, Span
from kprlang.rules import RULES, Rule, Severity

def selected_codes(select: Iterable[str] = ("ALL",), ignore: Iterable[str] = ()) -> frozenset[str]:
    """The codes that ``kprc check --select ... --ignore ...`` shows, by ruff's rules: each selector is a
    prefix of codes (``W2``, ``W20``, ``W204``) or ``ALL`` (every code); for each code, the longest
    selector that matches it decides, and ``ignore`` wins between two of the same length, so
    ``--select W2 --ignore W204`` keeps W201-W209 but W204, and ``--ignore W2 --select W204`` keeps W204
    alone. Prefixes are upper case (`unmatched_selectors` finds those that match no code)."""
    select, ignore = list(select), list(ignore)

    def depth(selectors: list[str], code: str) -> int:
        """The length of the longest selector matching ``code`` (ALL: 0); -1 if none does."""
        return max((0 if s == "ALL" else len(s) for s in selectors if s == "ALL" or code.startswith(s)), default=-1)

    return frozenset(code for code in RULES if depth(select, code) > depth(ignore, code))


def unmatched_selectors(selectors: Iterable[str]) -> list[str]:
    """The selectors (upper case) that are neither ``ALL`` nor the prefix of any code."""
    return [s for s in selectors if s != "ALL" and not any(code.startswith(s) for code in RULES)]


class Label(BaseModel):
    """A secondary place a diagnostic points at, with what it is (the opening ``(`` an error never saw
    closed, a formula another conflicts with): rustc's secondary label, underlined with ``-``."""

    model_config = ConfigDict(frozen=True)

    span: Span
    message: str


class Diagnostic(BaseModel):
    model_config = ConfigDict(frozen=True)

    code: str
    message: str
    span: Span
    hint: str | None = None
    labels: tuple[Label, ...] = ()

    @property
    def rule(self) -> Rule:
        return RULES[self.code]

    @property
    def severity(self) -> Severity:
        return self.rule.severity

    def to_json(self) -> dict:
        s = self.span
        return {
            "file": s.file,
            "line": s.line,
            "column": s.col,
            "end_line": s.end_line,
            "end_column": s.end_col,
            "code": self.code,
            "name": self.rule.name,
            "severity": self.severity,
            "message": self.message,
            "hint": self.hint,
            "labels": [{"file": x.span.file, "line": x.span.line, "column": x.span.col, "end_line": x.span.end_line,
                        "end_column": x.span.end_col, "message": x.message} for x in self.labels],
        }


SHOWN_CHARS = 160
"""A source line longer than this is shown as a window around the span (``...`` where cut): the
output stays proportional to the number of diagnostics, not to it times the line's length."""


_SGR = {"bold": "1", "error": "1;31", "warning": "1;33", "info": "1;36", "caret": "1;31", "hint": "36"}
"""ANSI colours of `render_text` with ``color`` (ruff's scheme: a bold position, the code in its
severity's colour, red carets, a cyan hint)."""


def _paint(text: str, what: str, color: bool) -> str:
    return f"\x1b[{_SGR[what]}m{text}\x1b[0m" if color else text


def use_color(stream: object, environ: dict[str, str] | None = None) -> bool:
    """Whether to colour text written to ``stream``: never with ``NO_COLOR`` set (no-color.org), always with
    ``FORCE_COLOR`` set (both non-empty), else where the stream is a terminal that is not ``TERM=dumb``."""
    env = os.environ if environ is None else environ
    if env.get("NO_COLOR"):
        return False
    if env.get("FORCE_COLOR"):
        return True
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty()) and env.get("TERM") != "dumb"


def render_text(diag: Diagnostic, source: str | None, lines: Sequence[str] | None = None, color: bool = False) -> str:
    """``path:line:col: CODE message``, then the source line with carets under the span, each label's
    line with dashes under its span and its message, and the hint. ``lines``: ``source.split("\\n")``,
    when the caller renders many diagnostics of one file (splitting it for each was quadratic).
    ``color``: ANSI colours (`use_color` says when), the text otherwise the same."""
    s = diag.span
    out = [f"{_paint(f'{s.file}:{s.line}:{s.col}:', 'bold', color)} {_paint(diag.code, diag.severity, color)} {diag.message}"]
    src_lines = lines if lines is not None else source.split("\n") if source else []
    primary = _marked(s, src_lines)
    if primary is None:
        if diag.hint:
            out.append(f"  = {_paint('hint', 'hint', color)}: {diag.hint}")
        return "\n".join(out)
    labelled = [(label, _marked(label.span, src_lines)) for label in diag.labels if label.span.file == s.file]
    width = max(len(str(x.span.line)) for x in (diag, *(label for label, _ in labelled)))
    gutter = " " * width
    text, col, end = primary
    out += [f"{gutter} |", f"{s.line:>{width}} | {text}",
            f"{gutter} | {' ' * (col - 1)}{_paint('^' * max(1, end - col), 'caret', color)}"]
    for label, marked in labelled:
        if marked is None:
            continue
        text, col, end = marked
        out += [f"{gutter} |", f"{label.span.line:>{width}} | {text}",
                f"{gutter} | {' ' * (col - 1)}{_paint('-' * max(1, end - col), 'hint', color)} {label.message}"]
    if diag.hint:
        out.append(f"{gutter} = {_paint('hint', 'hint', color)}: {diag.hint}")
    return "\n".join(out)


def _marked(s: Span, src_lines: Sequence[str]) -> tuple[str, int, int] | None:
    """The line of ``s`` as shown (tabs as one space; a window of `SHOWN_CHARS` around the span on a long
    line) and the columns to mark on it, ``[col, end)``; None where the line is not in the source."""
    if not 1 <= s.line <= len(src_lines):
        return None
    text = src_lines[s.line - 1]
    end = s.end_col if s.end_line == s.line else len(text) + 1
    end = min(end, len(text) + 1)
    col = s.col
    if len(text) > SHOWN_CHARS:  # a window: 40 characters before the span, the rest after it
        lo = min(max(0, col - 1 - 40), max(0, len(text) - SHOWN_CHARS))
        hi = lo + SHOWN_CHARS
        head, tail = ("..." if lo > 0 else ""), ("..." if hi < len(text) else "")
        text = head + text[lo:hi] + tail
        col, end = col - lo + len(head), min(end, hi + 1) - lo + len(head)
    return text.expandtabs(1), col, end


def render_json(diags: Iterable[Diagnostic]) -> str:
    """``json.dumps([d.to_json() ...], indent=2)``, the same text, written here: with an indent the
    json module runs its pure-Python encoder (0.15 s for 10,000 diagnostics); each value here is one
    call of its C string encoder."""
    items = [d.to_json() for d in diags]
    if not items:
        return "[]"
    return "[\n" + ",\n".join(
        "  {\n" + ",\n".join(f"    {_enc(k)}: {_value(v)}" for k, v in item.items()) + "\n  }" for item in items
    ) + "\n]"


_enc = json.encoder.encode_basestring_ascii  # what json.dumps uses for a str (ensure_ascii)


def _value(v) -> str:
    if isinstance(v, str):
        return _enc(v)
    if v is None:
        return "null"
    if type(v) is int:
        return int.__repr__(v)
    return json.dumps(v, indent=2).replace("\n", "\n    ")  # a list (the labels), at the item's depth


def render_github(diags: Iterable[Diagnostic]) -> str:
    """GitHub Actions workflow commands, one line each:
    ``::error file=F,line=L,col=C,endLine=L2,endColumn=C2,title=CODE::message``, ``::warning ...`` for a
    warning; the hint follows the message on a line of its own. Columns as in the JSON form (1-based,
    ``endColumn`` exclusive), and left out for a span over several lines, which annotations cannot
    take. Escaped as GitHub's toolkit does: ``%``, CR and LF everywhere, ``:`` and ``,`` in properties."""
    lines = []
    for d in diags:
        s = d.span
        props: dict[str, object] = {"file": s.file, "line": s.line, "endLine": s.end_line}
        if s.end_line == s.line:
            props |= {"col": s.col, "endColumn": s.end_col}
        props["title"] = d.code
        listed = ",".join(f"{k}={_github_property(str(v))}" for k, v in props.items())
        lines.append(f"::{d.severity} {listed}::{_github_data(message_with_hint(d))}")
    return "\n".join(lines)


def message_with_hint(diag: Diagnostic) -> str:
    """The message, and the hint on a line of its own (for formats with one text per diagnostic)."""
    return f"{diag.message}\nhint: {diag.hint}" if diag.hint else diag.message


def _github_data(text: str) -> str:
    return text.replace("%", "%25").replace("\r", "%0D").replace("\n", "%0A")


def _github_property(text: str) -> str:
    return _github_data(text).replace(":", "%3A").replace(",", "%2C")


_CODES = r"[A-Z]\d{3}(?:\s*,\s*[A-Z]\d{3})*"
_NOQA = re.compile(rf"#\s*noqa\b(?::\s*(?P<codes>{_CODES}))?", re.IGNORECASE)
_ALLOW = re.compile(rf"^#\s*kprc:\s*allow\s+(?P<codes>{_CODES})", re.IGNORECASE)


def is_noqa(comment: str) -> bool:
    """Whether a comment's text holds a ``# noqa`` (bare or with codes), which silences the warnings
    that start on its line."""
    return _NOQA.search(comment) is not None


def _codes(text: str) -> list[str]:
    return list(dict.fromkeys(c.strip().upper() for c in text.split(",")))


RUN_CODES = frozenset(c for c in RULES if c.startswith("W3"))
"""The codes a finished run reports (`kprlang.formulas`): a noqa naming one is never unused (W209), since
the text alone cannot tell whether the run flags its line."""


def suppressed(
    diags: Iterable[Diagnostic], comments: Iterable[Comment], ignore: Iterable[str] = (), report_unused: bool = True
) -> list[Diagnostic]:
    """Drop the warnings the user silenced and report the ``# noqa`` comments that silence nothing
    (W209); errors are never suppressed. Only real comments count (``comments``, as the lexer found
    them), never text inside a string.

    * ``# noqa: W204`` at the end of a line silences those codes for diagnostics starting on it
      (a bare ``# noqa`` silences every warning there but W209);
    * a comment line ``# kprc: allow W204, W205`` silences the codes in the whole file;
    * ``ignore`` (``kprc check --ignore W204``) silences them everywhere.

    A noqa code is used when a warning of that code starts on its line, whether or not an allow or
    ``ignore`` silences it too (so W209 does not depend on the command line); a bare ``# noqa`` when
    any warning starts there. W209 is silenced like any warning: ``--ignore W209``, ``# kprc: allow
    W209``, or W209 named in the noqa comment itself. A run's codes (`RUN_CODES`) are never unused;
    ``report_unused`` False: no W209 at all (a second pass over a run's diagnostics).
    """
    diags = list(diags)
    file_wide = {c.upper() for c in ignore}
    noqas: list[tuple[Comment, re.Match, list[str] | None]] = []
    for comment in comments:
        if comment.own_line and (m := _ALLOW.match(comment.text)):
            file_wide |= set(_codes(m["codes"]))
        elif m := _NOQA.search(comment.text):
            noqas.append((comment, m, _codes(m["codes"]) if m["codes"] else None))

    warned: dict[int, set[str]] = {}  # line -> codes of the warnings starting on it
    for d in diags:
        if d.severity == "warning":
            warned.setdefault(d.span.line, set()).add(d.code)
    per_line: dict[int, list[str] | None] = {}
    for comment, m, codes in noqas:
        line = comment.span.line
        per_line[line] = codes
        here = warned.get(line, set())
        if not report_unused:
            continue
        if codes is None:
            if not here:
                diags.append(_unused_noqa(comment, m[0], [], partial=False))
        else:
            named = [c for c in codes if c != "W209" and c not in RUN_CODES]
            if unused := [c for c in named if c not in here]:
                diags.append(_unused_noqa(comment, m[0], unused, partial=len(unused) < len(named)))

    def silenced(d: Diagnostic) -> bool:
        if d.severity == "error":
            return False
        if d.code in file_wide:
            return True
        if d.span.line in per_line:
            codes = per_line[d.span.line]
            return d.code in codes if codes is not None else d.code != "W209"
        return False

    return sorted((d for d in diags if not silenced(d)), key=lambda d: (d.span.line, d.span.col, d.code))


def _unused_noqa(comment: Comment, noqa: str, unused: list[str], partial: bool) -> Diagnostic:
    """W209 on ``comment``, whose ``noqa`` (the ``# noqa...`` text) silences none of the ``unused``
    codes (none at all for a bare noqa); ``partial``: its other codes do silence something."""
    noqa = " ".join(noqa.split())
    listed = ", ".join(unused)
    if partial:
        message = f"{listed} in `{noqa}` silences nothing on this line"
    else:
        message = f"`{noqa}` silences nothing on this line"
    remove = (f"remove {'it' if len(unused) == 1 else 'them'} from the comment" if partial
              else "remove the comment")
    unknown = [c for c in unused if c not in RULES]
    errors = [c for c in unused if c in RULES and RULES[c].severity == "error"]
    if unknown:
        hint = f"{', '.join(unknown)}: no such code (`kprc rules` lists them)"
    elif errors:
        hint = f"errors ({', '.join(errors)}) cannot be silenced: fix the error or {remove}"
    elif unused:
        hint = f"no {listed} warning starts on this line; {remove}"
    else:
        hint = f"no warning starts on this line; {remove}"
    return Diagnostic(code="W209", message=message, span=comment.span, hint=hint)
