"""`kprc fmt`: the one layout of a .kpr file, and the check that formatting changed nothing else.

``format_text(text, path)`` is a pure function (no I/O): the formatted text, or `SourceError` (the
parser's E001/E005/E006 diagnostic) for text that does not parse, or `FormatError` (positioned) when
the result would not be the same file. The command (`kprlang.cli`) and an editor's formatting request
both call it.

The layout, for every construct of ``grammars/kpr.lark``:

* Lines are at most `WIDTH` (100) characters where the layout can break them; indentation is
  `INDENT` (4) spaces; line endings are ``\\n``; the file ends with one newline; no trailing blanks.
* Declarations and block items keep the user's blank lines between them (a run of them becomes one),
  never after ``{``, before ``}`` or at the start of the file.
* ``env`` and ``experiment`` settings stay on one line, ``{ size = 7, max_steps = 30 }``, when they
  fit and hold no comment; otherwise one setting a line, without commas. An ``env`` block with
  ``event`` lines is always one item a line. ``key = value`` has spaces around ``=``; arguments in
  parentheses do not: ``reach(color=orange)``, ``train(dqn, init=bc)``, ``cart_in(zone=[a, b])``;
  ``n: int``, ``event e(...): value "doc"``.
* A task (or ``main``) body with one field stays on the line, ``{ reward = ... }``, when it fits;
  otherwise, and with two fields, one field a line. In a run of ``task``/``main`` declarations (no
  blank line between them) the names are padded to one width, and in consecutive one-line tasks the
  bodies start in one column, unless that column would be more than `ALIGN_SPREAD` (16) characters
  past a shorter description's end or push a line past the width (a new column starts there).
* In a ``rules`` block, one formula a line, the labels padded so that the formulas start in one
  column (``r1:  TM -> T1``, ``r10: TM -> T2``).
* Binary operators have one space each side, ``!`` none, parentheses none inside. The user's
  parentheses are kept, all of them (redundant ones too), and no others are added: the grammar's
  precedence (``<->`` loosest, then ``->``, ``|``, ``&``, ``!``) is never relied on to drop one, so the
  program is the same. A formula, a reward or a bracketed list that does not fit is broken at its
  outermost operators first: a chain ``a & b & c`` (likewise ``|``, ``->``, ``<->``, and a reward's
  ``+``/``-`` terms) is filled, as many operands on a line as fit, each continuation line starting with
  the operator in the column of the chain's first operand (a reward's: under its ``=``); a list or an
  argument list that does not fit holds one item a line, with a trailing comma. Newlines are
  whitespace to the grammar, so every break is between tokens and means nothing.
* Names, numbers and strings are written as they were (``0.10`` stays ``0.10``).

Comments: an end-of-line comment stays at the end of the line of the token it followed, two spaces
after the code; an own-line comment directly below one and in its column continues it and stays in
its column; every other own-line comment stays on its own line, above the token it preceded, at that
line's indentation. A line that ends in ``# noqa`` and holds a whole item (a declaration, a setting,
a field, an event, a formula) is never broken or joined, so the noqa silences the same code.

Safety: before anything is returned, the result is parsed again and must give the same syntax tree
(spans aside), the same comments in the same order (text up to trailing blanks, and whether each is on
its own line), and, on the line of every ``# noqa`` comment, the same syntax nodes starting there (a
warning is silenced when it starts on the noqa's line); otherwise `FormatError`, positioned in the
input.

Formulas of any depth are laid out with explicit stacks, never Python recursion, as the parser does.
"""

from __future__ import annotations

import bisect
import dataclasses
import threading
from typing import Iterator, Union

from lark import Lark, Token, Tree

from kprlang import ast
from kprlang.ast import Span
from kprlang.diagnostics import is_noqa
from kprlang.parser import SourceError, grammar_text, parse_text

__all__ = ["ALIGN_SPREAD", "INDENT", "WIDTH", "FormatError", "format_text"]

WIDTH = 100
"""The line width the layout breaks lines at."""

INDENT = 4
"""Spaces a block's items, and a broken list's items, are indented by."""

ALIGN_SPREAD = 16
"""In consecutive one-line tasks, the most spaces a description is padded with so that the bodies
start in one column; a task that would need more (or make another need more) starts a new column."""


class FormatError(Exception):
    """The formatter would change more than the layout; ``span`` is where, in the input."""

    def __init__(self, message: str, span: Span):
        super().__init__(message)
        self.message = message
        self.span = span

    def __str__(self) -> str:
        return f"{self.span.file}:{self.span.line}:{self.span.col}: {self.message}"


def format_text(text: str, path: str = "<input>") -> str:
    """``text`` in the canonical layout (see the module's docstring). Raises `SourceError` when
    ``text`` does not parse (its diagnostic, as `kprc check` gives it) and `FormatError` when the
    formatted text would not be the same program with the same comments. ``path`` only names the
    file in errors. Pure: reads and writes nothing."""
    file = parse_text(text, path)
    out = _layout(text, file)
    _verify(file, out, path)
    return out


# ---- documents and their printer ---------------------------------------------------------------
#
# The layout is a document (Wadler's "prettier printer", as prettier implements it): text, line
# breaks that are a space (or nothing) when their group fits on the line, groups, indentation, fills.
# A trailing comment is a line suffix: printed at the end of its line, before the next newline, and a
# group holding one that is followed by more of the group cannot be flat. Every node knows at
# construction whether it must break (``hard``) and whether it ends with a comment (``tail``), so no
# pass walks the document recursively; the printer and its fit test run on explicit stacks.

Doc = Union[str, "_Node"]


class _Node:
    """A document node; ``hard``: it holds a forced newline (so no group around it is flat); ``tail``:
    it ends with a trailing comment."""

    __slots__ = ("hard", "tail")

    def __init__(self, hard: bool = False, tail: bool = False):
        self.hard = hard
        self.tail = tail


def _hard(d: Doc) -> bool:
    return not isinstance(d, str) and d.hard


def _tail(d: Doc) -> bool:
    return not isinstance(d, str) and d.tail


class _Cat(_Node):
    """The parts one after the other."""

    __slots__ = ("parts",)

    def __init__(self, parts: tuple):
        hard = any(_hard(p) for p in parts) or any(_tail(p) for p in parts[:-1])
        super().__init__(hard, bool(parts) and _tail(parts[-1]))
        self.parts = parts


def cat(*parts: Doc) -> Doc:
    kept = tuple(p for p in parts if p != "")
    return kept[0] if len(kept) == 1 else _Cat(kept)


class _Line(_Node):
    """A space (``soft``: nothing) when its group is flat, else a newline; ``forced``: always a newline."""

    __slots__ = ("soft", "forced")

    def __init__(self, soft: bool = False, forced: bool = False):
        super().__init__(hard=forced)
        self.soft, self.forced = soft, forced


LINE, SOFT, HARD = _Line(), _Line(soft=True), _Line(forced=True)


class _Fresh(_Node):
    """A newline unless the line holds nothing yet (before an own-line comment)."""

    __slots__ = ()

    def __init__(self):
        super().__init__(hard=True)


FRESH = _Fresh()


class _Group(_Node):
    """``doc`` flat (its lines spaces) when it fits on the rest of the line, else broken."""

    __slots__ = ("doc",)

    def __init__(self, doc: Doc, broken: bool = False):
        super().__init__(broken or _hard(doc), _tail(doc))
        self.doc = doc


class _Nest(_Node):
    """``doc`` with its newlines indented ``n`` more than the enclosing ones."""

    __slots__ = ("n", "doc")

    def __init__(self, n: int, doc: Doc):
        super().__init__(_hard(doc), _tail(doc))
        self.n, self.doc = n, doc


class _Hang(_Node):
    """``doc`` with its newlines indented to the column it starts in."""

    __slots__ = ("doc",)

    def __init__(self, doc: Doc):
        super().__init__(_hard(doc), _tail(doc))
        self.doc = doc


class _Flat(_Node):
    """``doc`` on one line whatever its width: a task decided to be one line (`_Layout._tasks`), an
    item whose line ends in ``# noqa``."""

    __slots__ = ("doc",)

    def __init__(self, doc: Doc):
        super().__init__(_hard(doc), _tail(doc))
        self.doc = doc


class _IfBreak(_Node):
    """Text that depends on whether the enclosing group is broken (a block's or list's commas)."""

    __slots__ = ("broken", "flat")

    def __init__(self, broken: str, flat: str):
        super().__init__()
        self.broken, self.flat = broken, flat


class _Fill(_Node):
    """``parts``: content, separator, content, ...: each separator breaks only when the content after
    it does not fit on the line (or a comment ends the content before it)."""

    __slots__ = ("parts",)

    def __init__(self, parts: tuple):
        contents = parts[::2]
        super().__init__(any(_hard(p) for p in parts) or any(_tail(p) for p in contents[:-1]), _tail(parts[-1]))
        self.parts = parts


class _FillFrom:
    """The rest of a fill, from part ``i`` (a printer command, never built by the layout)."""

    __slots__ = ("parts", "i")

    def __init__(self, parts: tuple, i: int):
        self.parts, self.i = parts, i


class _Suffix(_Node):
    """A trailing comment, and the own-line comments that continue it in its column."""

    __slots__ = ("text", "more")

    def __init__(self, text: str, more: tuple[str, ...]):
        super().__init__(tail=True)
        self.text, self.more = text, more


def fill(contents: list[Doc], sep: Doc) -> Doc:
    if len(contents) == 1:
        return contents[0]
    parts: list[Doc] = []
    for k, c in enumerate(contents):
        if k:
            parts.append(sep)
        parts.append(c)
    return _Fill(tuple(parts))


_BREAK, _FLAT = True, False


def _fits(todo: list, rest: list, width: int, must_be_flat: bool) -> bool:
    """Whether the commands ``todo`` (then ``rest``, as they will be printed, up to their first
    newline) fit in ``width`` columns."""
    stack = list(todo)
    r = len(rest)
    while width >= 0:
        if not stack:
            if r == 0:
                return True
            r -= 1
            stack.append(rest[r])
            continue
        ind, mode, d = stack.pop()
        if isinstance(d, str):
            width -= len(d)
        elif isinstance(d, _Cat):
            stack.extend((ind, mode, p) for p in reversed(d.parts))
        elif isinstance(d, _Line):
            if mode is _BREAK or d.forced:
                return True
            width -= 0 if d.soft else 1
        elif isinstance(d, _Fresh):
            return True
        elif isinstance(d, _Group):
            if must_be_flat and d.hard:
                return False
            stack.append((ind, _BREAK if d.hard else mode, d.doc))
        elif isinstance(d, (_Nest, _Hang)):
            stack.append((ind, mode, d.doc))
        elif isinstance(d, _Flat):
            stack.append((ind, _FLAT, d.doc))
        elif isinstance(d, _IfBreak):
            width -= len(d.broken if mode is _BREAK else d.flat)
        elif isinstance(d, _Fill):
            stack.extend((ind, mode, p) for p in reversed(d.parts))
        elif isinstance(d, _FillFrom):
            stack.extend((ind, mode, p) for p in reversed(d.parts[d.i:]))
    return False


def _measure(d: Doc) -> int | None:
    """The width of ``d`` on one line; None when it cannot be on one line."""
    if _hard(d):
        return None
    width, stack = 0, [d]
    while stack:
        d = stack.pop()
        if isinstance(d, str):
            width += len(d)
        elif isinstance(d, (_Cat, _Fill)):
            stack.extend(reversed(d.parts))
        elif isinstance(d, _Line):
            width += 0 if d.soft else 1
        elif isinstance(d, (_Group, _Nest, _Hang, _Flat)):
            stack.append(d.doc)
        elif isinstance(d, _IfBreak):
            width += len(d.flat)
    return width


def _print(doc: Doc, width: int) -> str:
    """The document as text, lines broken where it does not fit in ``width`` columns."""
    lines: list[str] = []
    cur: list[str] = []
    pos = 0
    empty = True  # nothing but indentation on the line yet
    suffixes: list[_Suffix] = []

    def newline(ind: int) -> None:
        nonlocal cur, pos, empty
        for s in suffixes:
            col = len("".join(cur).rstrip()) + 2
            cur = ["".join(cur).rstrip(), "  ", s.text]
            for more in s.more:
                lines.append("".join(cur))
                cur = [" " * col, more]
        suffixes.clear()
        lines.append("".join(cur).rstrip())
        cur, pos, empty = [" " * ind], ind, True

    cmds: list = [(0, _BREAK, doc)]
    while cmds:
        ind, mode, d = cmds.pop()
        if isinstance(d, str):
            if not d:
                continue
            if suffixes and d != ",":  # nothing but a comma follows a comment on its line
                newline(ind)
                if d.isspace():
                    continue
            cur.append(d)
            pos += len(d)
            empty = False
        elif isinstance(d, _Cat):
            cmds.extend((ind, mode, p) for p in reversed(d.parts))
        elif isinstance(d, _Line):
            if mode is _FLAT and not d.forced and not suffixes:
                if not d.soft:
                    cur.append(" ")
                    pos += 1
            else:
                newline(ind)
        elif isinstance(d, _Fresh):
            if not empty:
                newline(ind)
        elif isinstance(d, _Group):
            if mode is _FLAT and not d.hard:
                cmds.append((ind, _FLAT, d.doc))
            elif not d.hard and _fits([(ind, _FLAT, d.doc)], cmds, width - pos, False):
                cmds.append((ind, _FLAT, d.doc))
            else:
                cmds.append((ind, _BREAK, d.doc))
        elif isinstance(d, _Nest):
            cmds.append((ind + d.n, mode, d.doc))
        elif isinstance(d, _Hang):
            cmds.append((pos, mode, d.doc))
        elif isinstance(d, _Flat):
            cmds.append((ind, _FLAT, d.doc))
        elif isinstance(d, _IfBreak):
            cmds.append((ind, mode, d.broken if mode is _BREAK else d.flat))
        elif isinstance(d, _Suffix):
            suffixes.append(d)
        elif isinstance(d, (_Fill, _FillFrom)):
            parts, i = (d.parts, 0) if isinstance(d, _Fill) else (d.parts, d.i)
            rem = width - pos
            content = parts[i]
            fits = mode is _FLAT or _fits([(ind, _FLAT, content)], [], rem, True)
            content_cmd = (ind, _FLAT if fits else _BREAK, content)
            if i + 1 == len(parts):
                cmds.append(content_cmd)
                continue
            sep, following = parts[i + 1], parts[i + 2]
            last = i + 3 == len(parts)
            pair = [(ind, _FLAT, following), (ind, _FLAT, sep), (ind, _FLAT, content)]
            pair_fits = mode is _FLAT or _fits(pair, cmds if last else [], rem, not last)
            cmds.append((ind, mode, _FillFrom(parts, i + 2)))
            cmds.append((ind, _FLAT if pair_fits else _BREAK, sep))
            cmds.append(content_cmd)
    if suffixes or not empty:
        newline(0)
    while lines and not lines[-1]:
        lines.pop()
    return "\n".join(lines) + "\n" if lines else ""


# ---- comments: which token each one belongs to ---------------------------------------------------


@dataclasses.dataclass
class _Comment:
    text: str
    offset: int
    line: int
    col: int
    own_line: bool
    blank_before: bool
    """A blank line between it and the token or comment before it."""


def _offsets(text: str) -> list[int]:
    """The offset of each line's start (lines end at ``\\n`` only, as the parser counts them)."""
    starts = [0]
    i = text.find("\n")
    while i >= 0:
        starts.append(i + 1)
        i = text.find("\n", i + 1)
    return starts


_CST: Lark | None = None
_CST_LOCK = threading.Lock()


def _concrete(text: str) -> Tree:
    """The concrete syntax tree: every token kept (parentheses, commas, braces), comments skipped.
    Built lazily: `kprc check` never pays for this second parser."""
    global _CST
    if _CST is None:
        with _CST_LOCK:
            if _CST is None:
                _CST = Lark(grammar_text(), parser="lalr", lexer="contextual", keep_all_tokens=True, cache=False)
    return _CST.parse(text)


def _tokens(tree: Tree) -> Iterator[Token]:
    """The tree's tokens in order, without recursion."""
    stack = [tree]
    while stack:
        x = stack.pop()
        if isinstance(x, Token):
            yield x
        else:
            stack.extend(reversed(x.children))


def _edge(tree: Tree | Token, last: bool) -> Token:
    """The first (``last``: final) token of ``tree``."""
    while not isinstance(tree, Token):
        tree = tree.children[-1 if last else 0]
    return tree


def _trees(tree: Tree) -> list[Tree]:
    return [c for c in tree.children if isinstance(c, Tree)]


# ---- the layout ----------------------------------------------------------------------------------


def _layout(text: str, file: ast.File) -> str:
    """The formatted text (unchecked: `format_text` checks it)."""
    return _Layout(text, file).render()


class _Layout:
    """The document of one file. Comments are anchored to tokens once (`_anchor`); a token's doc
    (`tok`) carries its own-line comments before it and its end-of-line comment after it."""

    def __init__(self, text: str, file: ast.File):
        self.text = text
        self.cst = _concrete(text)
        self.leading: dict[int, list[_Comment]] = {}
        """Own-line comments by the offset of the token they precede (-1: the end of the file)."""
        self.trailing: dict[int, _Comment] = {}
        self.continued: dict[int, list[_Comment]] = {}
        """By the offset of a trailing comment: the own-line comments that continue it."""
        self.blank: dict[int, bool] = {}
        """By a token's offset: a blank line between it and what is before it."""
        self.statement_starts: set[int] = set()
        """Tokens whose own-line comments the block lays out as items of their own."""
        self._anchor(file)

    # -- comments

    def _anchor(self, file: ast.File) -> None:
        starts = _offsets(self.text)
        tokens = list(_tokens(self.cst))
        comments = []
        for c in file.comments:
            offset = starts[c.span.line - 1] + c.span.col - 1
            comments.append(_Comment(c.text.rstrip(), offset, c.span.line, c.span.col, c.own_line, False))
        # blank lines: between each token or comment and the one before it
        things = sorted([(t.start_pos, t.end_pos, None) for t in tokens]
                        + [(c.offset, c.offset + len(c.text), c) for c in comments], key=lambda x: x[0])
        end = 0
        for start, stop, comment in things:
            blank = self.text.count("\n", end, start) >= 2
            if comment is None:
                self.blank[start] = blank
            else:
                comment.blank_before = blank
            end = stop
        anchors = [t for t in tokens if t.type != "COMMA"]  # commas are the layout's, not the user's
        anchor_starts = [t.start_pos for t in anchors]
        trailing: _Comment | None = None  # the last end-of-line comment, while own-line ones continue it
        chain_line = 0
        for c in comments:
            i = bisect.bisect_left(anchor_starts, c.offset)
            if c.own_line and trailing is not None and c.line == chain_line + 1 and c.col == trailing.col:
                self.continued.setdefault(trailing.offset, []).append(c)
                chain_line = c.line
            elif not c.own_line and i > 0:
                self.trailing[anchor_starts[i - 1]] = trailing = c
                chain_line = c.line
            else:
                self.leading.setdefault(anchor_starts[i] if i < len(anchors) else -1, []).append(c)
                trailing = None

    def _suffix(self, c: _Comment) -> _Suffix:
        return _Suffix(c.text, tuple(m.text for m in self.continued.get(c.offset, ())))

    def tok(self, t: Token) -> Doc:
        """The token, with the comments it carries."""
        parts: list[Doc] = []
        if t.start_pos not in self.statement_starts:
            for c in self.leading.get(t.start_pos, ()):
                parts += [FRESH, c.text, HARD]
        parts.append(str(t))
        if (c := self.trailing.get(t.start_pos)) is not None:
            parts.append(self._suffix(c))
        return cat(*parts)

    def _pinned(self, tree: Tree) -> bool:
        """A one-line item whose line ends in ``# noqa``: it stays one line."""
        first, last = _edge(tree, False), _edge(tree, True)
        c = self.trailing.get(last.start_pos)
        return first.line == last.end_line and c is not None and is_noqa(c.text)

    # -- statements: declarations, and a block's items, each on its own line

    def _entries(self, items: list[tuple[Token, Tree | None]]) -> list[tuple[bool, bool, Tree | str]]:
        """(is a comment, blank line before, item or comment text) for each item and the own-line
        comments before it; an item None stands for a closing token, whose comments are the block's."""
        out = []
        for first, item in items:
            self.statement_starts.add(first.start_pos)
            for c in self.leading.get(first.start_pos, ()):
                out.append((True, c.blank_before, c.text))
            if item is not None:
                out.append((False, self.blank[first.start_pos], item))
        return out

    def _join(self, entries: list[tuple[bool, bool, Doc]], sep: Doc) -> Doc:
        """The entries, ``sep`` between two items, a newline around a comment, a blank line where the
        source had one (never before the first)."""
        parts: list[Doc] = []
        prev_comment = False
        for k, (is_comment, blank, doc) in enumerate(entries):
            if k:
                parts.append(HARD if is_comment or prev_comment else sep)
                if blank:
                    parts.append(HARD)
            parts.append(doc)
            prev_comment = is_comment
        return cat(*parts)

    def _item(self, tree: Tree) -> Doc:
        """A declaration or block item; one line whatever its width when its line ends in ``# noqa``."""
        if not self._pinned(tree):
            return self.node(tree)
        owner = _BLOCK_OWNERS.get(tree.data)
        return _Flat(getattr(self, owner)(tree, one_line=True) if owner else self.node(tree))

    def block(self, lbrace: Token, items: list[Tree], rbrace: Token, broken: bool, commas: bool,
              build=None) -> Doc:
        """``{ items }``: one line when it fits (``broken``: never), with commas between the items if
        ``commas``; else one item a line. ``build``: an item's doc (default: `_item`)."""
        entries = self._entries([(_edge(i, False), i) for i in items] + [(rbrace, None)])
        if not entries:
            return cat(self.tok(lbrace), self.tok(rbrace))
        build = build or self._item
        docs = [(is_c, blank, x if is_c else build(x)) for is_c, blank, x in entries]
        if broken:
            body = self._join(docs, HARD)
            return cat(self.tok(lbrace), _Nest(INDENT, cat(HARD, body)), HARD, self.tok(rbrace))
        sep = cat(_IfBreak("", ","), LINE) if commas else LINE
        body = self._join(docs, sep)
        return _Group(cat(self.tok(lbrace), _Nest(INDENT, cat(LINE, body)), LINE, self.tok(rbrace)))

    def bracketed(self, open_: Token, items: list[Doc], close: Token) -> Doc:
        """``(a, b)`` or ``[a, b]`` on one line when it fits, else one item a line with a trailing comma."""
        if not items:
            return cat(self.tok(open_), self.tok(close))
        parts: list[Doc] = []
        for k, item in enumerate(items):
            if k:
                parts += [",", LINE]
            parts.append(item)
        inner = cat(SOFT, *parts, _IfBreak(",", ""))
        return _Group(cat(self.tok(open_), _Nest(INDENT, inner), SOFT, self.tok(close)))

    def render(self) -> str:
        decls = _trees(self.cst)
        entries = self._entries([(_edge(d, False), d) for d in decls])
        entries += [(True, c.blank_before, c.text) for c in self.leading.get(-1, ())]
        tasks = self._tasks(entries)
        docs = [(is_c, blank, x if is_c else tasks[id(x)] if id(x) in tasks else self._item(x))
                for is_c, blank, x in entries]
        return _print(self._join(docs, HARD), WIDTH)

    # -- task runs: names padded to one width, one-line bodies in one column

    @staticmethod
    def _runs(entries: list) -> Iterator[list[Tree]]:
        """The runs of `task` and `main` declarations with no blank line between them."""
        run: list[Tree] = []
        blank_since = False
        for is_comment, blank, x in entries:
            blank_since |= blank
            if is_comment:
                continue
            is_task = x.data in ("task_decl", "main_decl")
            if run and (blank_since or not is_task):
                yield run
                run = []
            if is_task:
                run.append(x)
            blank_since = False
        if run:
            yield run

    def _tasks(self, entries: list) -> dict[int, Doc]:
        """The docs of the file's task and main declarations, by the id of their tree."""
        out: dict[int, Doc] = {}
        for run in self._runs(entries):
            name_width = max(len(d.children[1]) for d in run)
            column = _Column()
            for row in [self._row(d, name_width - len(d.children[1])) for d in run] + [None]:
                if row is not None and row.aligned and column.admits(row):
                    column.add(row)
                    continue
                for r in column.rows:
                    out[id(r.tree)] = self._task_doc(r, column.top - r.desc)
                column = _Column()
                if row is not None and row.aligned:
                    column.add(row)
                elif row is not None:
                    out[id(row.tree)] = self._task_doc(row, 0)
        return out

    def _row(self, tree: Tree, name_pad: int) -> _Row:
        """What `_tasks` needs to know of a declaration: on one line when it fits with at most one field
        (or ends in ``# noqa``), and how wide it is there."""
        has_body = len(tree.children) > 3
        fields = len(_trees(tree.children[3])) if has_body else 0
        width = _measure(self.task(tree, name_pad, 0, one_line=True))
        pinned = self._pinned(tree)
        one_line = pinned or (width is not None and width <= WIDTH and fields <= 1)
        return _Row(tree, name_pad, one_line, one_line and has_body, pinned, width or 0, len(tree.children[2]))

    def _task_doc(self, row: _Row, desc_pad: int) -> Doc:
        doc = self.task(row.tree, row.name_pad, desc_pad, row.one_line)
        return _Flat(doc) if row.one_line else doc

    def task(self, tree: Tree, name_pad: int, desc_pad: int, one_line: bool) -> Doc:
        """``task NAME "description" { fields }`` (``main`` likewise), padded after the name and the
        description; ``one_line``: the body on the line."""
        kw, name, desc, *body = tree.children
        head = cat(self.tok(kw), " ", self.tok(name), " " * name_pad, " ", self.tok(desc))
        if not body:
            return head
        (b,) = body
        return cat(head, " " * desc_pad, " ",
                   self.block(b.children[0], _trees(b), b.children[-1], broken=not one_line, commas=False))

    # -- every other construct

    def node(self, tree: Tree) -> Doc:
        """The doc of a declaration, block item, value or call (formulas: `formula`)."""
        return getattr(self, "_" + tree.data)(tree)

    def _env_decl(self, tree: Tree, one_line: bool = False) -> Doc:
        parts: list[Doc] = [self.tok(tree.children[0]), " ", self.tok(tree.children[1])]
        for c in tree.children[2:]:
            parts.append(" ")
            if isinstance(c, Token):
                parts.append(self.tok(c))
            else:
                items = _trees(c)
                events = any(i.data == "event_sig" for i in items)
                parts.append(self.block(c.children[0], items, c.children[-1], broken=events and not one_line,
                                        commas=True))
        return cat(*parts)

    def _experiment_decl(self, tree: Tree) -> Doc:
        kw, settings = tree.children
        return cat(self.tok(kw), " ", self.block(settings.children[0], _trees(settings), settings.children[-1],
                                                 broken=False, commas=True))

    def _rules_decl(self, tree: Tree, one_line: bool = False) -> Doc:
        kw, name, lbrace, *formulas, rbrace = tree.children
        labels = max((len(f.children[0]) for f in formulas), default=0)

        def formula_decl(f: Tree) -> Doc:
            label, colon, expr = f.children
            doc = cat(self.tok(label), self.tok(colon), " " * (labels - len(label) + 1), self.formula(expr))
            return _Flat(doc) if self._pinned(f) else doc

        return cat(self.tok(kw), " ", self.tok(name), " ",
                   self.block(lbrace, formulas, rbrace, broken=not one_line, commas=False, build=formula_decl))

    def _subset_decl(self, tree: Tree) -> Doc:
        kw, name, eq, base, lsqb, *members, rsqb = tree.children
        names = [self.tok(m) for m in members if m.type != "COMMA"]
        return cat(self.tok(kw), " ", self.tok(name), " ", self.tok(eq), " ", self.tok(base),
                   self.bracketed(lsqb, names, rsqb))

    def _sample_decl(self, tree: Tree) -> Doc:
        kw, name, eq, call = tree.children
        return cat(self.tok(kw), " ", self.tok(name), " ", self.tok(eq), " ", self.node(call))

    def _setting(self, tree: Tree) -> Doc:
        key, eq, value = tree.children
        return cat(self.tok(key), " ", self.tok(eq), " ", self.node(value))

    def _event_sig(self, tree: Tree) -> Doc:
        kw, name, *rest = tree.children
        parts: list[Doc] = [self.tok(kw), " ", self.tok(name)]
        for c in rest:
            if isinstance(c, Tree):  # the parameters
                params = [self.node(p) for p in _trees(c)]
                parts.append(self.bracketed(c.children[0], params, c.children[-1]))
            elif c.type == "COLON":
                parts.append(self.tok(c))
            else:  # the kind after the colon, or the description
                parts += [" ", self.tok(c)]
        return cat(*parts)

    def _event_param_values(self, tree: Tree) -> Doc:
        name, eq, values = tree.children
        return cat(self.tok(name), self.tok(eq), self.node(values))

    def _event_param_type(self, tree: Tree) -> Doc:
        name, colon, kind = tree.children
        return cat(self.tok(name), self.tok(colon), " ", self.tok(kind))

    def _reward_field(self, tree: Tree) -> Doc:
        key, eq, reward = tree.children
        ch = reward.children
        i = 0
        first: list[Doc] = []
        if isinstance(ch[0], Token):  # a leading minus: `-10 * x`
            first.append(self.tok(ch[0]))
            i = 1
        first.append(self.node(ch[i]))
        terms = [cat(*first)]
        for k in range(i + 1, len(ch), 2):
            terms.append(cat(self.tok(ch[k]), " ", self.node(ch[k + 1])))
        return cat(self.tok(key), " ", _Hang(cat(self.tok(eq), " ", fill(terms, LINE))))

    def _policy_field(self, tree: Tree) -> Doc:
        key, eq, call = tree.children
        return cat(self.tok(key), " ", self.tok(eq), " ", self.node(call))

    def _scaled_event(self, tree: Tree) -> Doc:
        coef, star, event = tree.children
        return cat(self.tok(coef), " ", self.tok(star), " ", self.node(event))

    def _unit_event(self, tree: Tree) -> Doc:
        return self.node(tree.children[0])

    def _constant(self, tree: Tree) -> Doc:
        return self.tok(tree.children[0])

    def _call(self, tree: Tree) -> Doc:
        name, *rest = tree.children
        if not rest:  # an event without parentheses
            return self.tok(name)
        lpar, *args, rpar = rest
        return cat(self.tok(name), self.bracketed(lpar, [self.node(a) for a in args if isinstance(a, Tree)], rpar))

    _event = _call

    def _named_arg(self, tree: Tree) -> Doc:
        name, eq, value = tree.children
        return cat(self.tok(name), self.tok(eq), self.node(value))

    def _positional_arg(self, tree: Tree) -> Doc:
        return self.node(tree.children[0])

    def _value(self, tree: Tree) -> Doc:
        return cat(*(self.tok(t) for t in tree.children))  # `-1`: no space after the minus

    def _list(self, tree: Tree) -> Doc:
        lsqb, *items, rsqb = tree.children
        return self.bracketed(lsqb, [self.node(i) for i in items if isinstance(i, Tree)], rsqb)

    # -- formulas, bottom-up on an explicit stack

    _CHAIN_SPINE = {"implies": 2, "iff": 0}
    """The child that continues a chain of this operator without parentheses: `a -> (b -> c)` is the
    chain `a -> b -> c` (right-associative), `(a <-> b) <-> c` the chain `a <-> b <-> c`."""

    def formula(self, root: Tree) -> Doc:
        docs: dict[int, Doc] = {}
        stack = [(root, False, False)]
        while stack:
            node, absorbed, done = stack.pop()
            if done:
                if not absorbed:
                    docs[id(node)] = self._formula_node(node, docs)
                continue
            stack.append((node, absorbed, True))
            spine = self._CHAIN_SPINE.get(node.data)
            for k in range(len(node.children) - 1, -1, -1):
                c = node.children[k]
                if isinstance(c, Tree):
                    stack.append((c, k == spine and c.data == node.data, False))
        return docs[id(root)]

    def _formula_node(self, node: Tree, docs: dict[int, Doc]) -> Doc:
        ch = node.children
        kind = node.data
        if kind == "var":
            return self.tok(ch[0])
        if kind == "group":
            return cat(self.tok(ch[0]), _Hang(docs[id(ch[1])]), self.tok(ch[2]))
        if kind == "not_":
            return cat(self.tok(ch[0]), docs[id(ch[1])])
        if kind in ("and_", "or_"):
            operands, ops = ch[0::2], ch[1::2]
        else:  # a chain of -> or <->, along its spine
            spine = self._CHAIN_SPINE[kind]
            operands, ops = [], []
            n = node
            while isinstance(n, Tree) and n.data == kind:
                operands.append(n.children[2 - spine])
                ops.append(n.children[1])
                n = n.children[spine]
            operands.append(n)
            if spine == 0:
                operands.reverse()
                ops.reverse()
        contents = [docs[id(operands[0])]]
        for op, operand in zip(ops, operands[1:]):
            contents.append(cat(self.tok(op), " ", docs[id(operand)]))
        return _Hang(fill(contents, LINE))


_BLOCK_OWNERS = {"env_decl": "_env_decl", "rules_decl": "_rules_decl"}
"""The declarations whose block is one item a line even when it would fit on one (tasks aside:
`_Layout._tasks`): their builder's ``one_line`` keeps it on its line when that ends in ``# noqa``."""


@dataclasses.dataclass
class _Row:
    """A task or main declaration in its run."""

    tree: Tree
    name_pad: int
    one_line: bool
    aligned: bool
    """On one line with a body: its body starts in its column's column."""
    pinned: bool
    width: int
    """On one line, without padding after the description."""
    desc: int


class _Column:
    """Consecutive one-line tasks whose bodies start in one column: after the widest description."""

    def __init__(self):
        self.rows: list[_Row] = []
        self.top = 0
        self.low = 0
        self.reach = -WIDTH
        """The widest unpinned row's width less its description's (its width is this plus `top`)."""

    def admits(self, row: _Row) -> bool:
        """Whether ``row`` joins: no description padded by more than `ALIGN_SPREAD`, and no unpinned
        line made wider than `WIDTH`."""
        if not self.rows:
            return True
        top, low = max(self.top, row.desc), min(self.low, row.desc)
        reach = self.reach if row.pinned else max(self.reach, row.width - row.desc)
        return top - low <= ALIGN_SPREAD and top + reach <= WIDTH

    def add(self, row: _Row) -> None:
        self.top = max(self.top, row.desc) if self.rows else row.desc
        self.low = min(self.low, row.desc) if self.rows else row.desc
        if not row.pinned:
            self.reach = max(self.reach, row.width - row.desc)
        self.rows.append(row)


# ---- the safety check ----------------------------------------------------------------------------


def _shape(file: ast.File) -> tuple[list, list[ast.Node]]:
    """The syntax tree without spans, as a pre-order list (a node's type, then its fields' values or
    lengths), and its nodes in the same order. Two trees are equal, spans aside, when their lists are."""
    shape: list = []
    nodes: list[ast.Node] = []
    stack: list = list(reversed(file.decls))
    while stack:
        x = stack.pop()
        if isinstance(x, tuple):
            shape.append(("tuple", len(x)))
            stack.extend(reversed(x))
        elif isinstance(x, ast.Node):
            nodes.append(x)
            shape.append(("node", type(x).__name__))
            stack.extend(reversed([getattr(x, f.name) for f in dataclasses.fields(x) if f.name != "span"]))
        else:  # None, a name, a number, a flag
            shape.append(("value", type(x).__name__, x))
    return shape, nodes


def _verify(file: ast.File, out: str, path: str) -> None:
    """`FormatError` unless ``out`` parses to the program of ``file``, with the same comments, each
    noqa comment's line starting the same syntax nodes."""
    start = Span(path, 1, 1, 1, 1)
    bug = "; this is a bug in kprc fmt, please report it with the file"
    try:
        new = parse_text(out, path)
    except SourceError as e:
        raise FormatError(f"the formatted text would not parse ({e.diagnostic.message}){bug}", start) from None
    old_shape, old_nodes = _shape(file)
    new_shape, new_nodes = _shape(new)
    if old_shape != new_shape:
        k = next((i for i, (a, b) in enumerate(zip(old_shape, new_shape)) if a != b), len(old_shape) - 1)
        nodes_before = sum(1 for x in old_shape[:k + 1] if x[0] == "node")
        where = old_nodes[nodes_before - 1].span if nodes_before else start
        raise FormatError(f"the formatted text would not be the same program here{bug}", where)
    old_c, new_c = file.comments, new.comments
    for k, c in enumerate(old_c):
        if k >= len(new_c) or (c.text.rstrip(), c.own_line) != (new_c[k].text.rstrip(), new_c[k].own_line):
            raise FormatError(f"the formatted text would drop, change or move this comment{bug}", c.span)
    if len(new_c) > len(old_c):
        raise FormatError(f"the formatted text would add a comment{bug}", new_c[len(old_c)].span)
    old_lines, new_lines = _starts_by_line(old_nodes), _starts_by_line(new_nodes)
    for c, n in zip(old_c, new_c):
        if not c.own_line and is_noqa(c.text) and old_lines.get(c.span.line) != new_lines.get(n.span.line):
            raise FormatError("the layout would move code onto or off the line of this `# noqa` comment, so that "
                              "it would silence other warnings; end with it a line that holds a whole item (a "
                              "declaration, a setting, a field, a formula)", c.span)


def _starts_by_line(nodes: list[ast.Node]) -> dict[int, list[int]]:
    """For each line, the pre-order indices of the nodes starting on it."""
    out: dict[int, list[int]] = {}
    for i, n in enumerate(nodes):
        out.setdefault(n.span.line, []).append(i)
    return out
