"""`kprc lsp`: the language server of .kpr files (the Language Server Protocol over stdio, or TCP), on pygls.

Only `kprc lsp` imports this module (pygls and lsprotocol are the ``lsp`` extra); `kprc check` never does.
It answers from the compiler's own results (`kprlang.compiler.compile_text`: the diagnostics and the
syntax tree with its spans; `kprlang.check.vocabulary`: the environment's events), so an editor shows
what `kprc check` prints:

* diagnostics as you type (on open, change and save): the same codes, spans, severities and hints
  (the hint as related information where the client shows it, else on a second line of the message),
  ``source`` ``kprc``; ``# noqa`` and ``# kprc: allow`` comments are honoured as by `kprc check`;
* hover: a task (in its declaration or a formula) shows its description, its reward and its policy as
  written; an event or an event argument (in a reward or an `env` block) its documentation from the
  environment's vocabulary; a rule set or a formula reference its declaration;
* go to definition: of a task (from a formula), a rule set (from a subset, a ``sample(...)`` or the
  experiment's ``levels``), a formula (from a subset's members), and of an event the file declares;
* completion: task names inside a `rules` block, events inside a reward, and inside an event's
  parentheses its argument names and their values; it reads the text before the cursor (what is being
  typed seldom parses), and names from the last version of the file that parsed;
* document symbols: the env (its declared events as children), the tasks, the rule sets (their formulas
  as children) and the experiment;
* formatting: `kprlang.fmt`'s layout (what `kprc fmt` writes), as one edit of the lines that change;
  none for a text that does not parse, and none, with a message saying why, where the formatter refuses.

A burst of changes is checked once, `CHECK_DELAY` after its last change (a request about the document
checks its latest text at once). Every request gets a result or an error response: InvalidParams, naming
the field and its value, for params that do not fit the method's (a negative line, a ``textDocument``
that is no object), ServerNotInitialized before ``initialize``, InvalidRequest after ``shutdown``; no
error carries a traceback. The server reads the wire itself (`Frames`, not pygls' reader): a message it
cannot read (no or a bad ``Content-Length``, one over `MAX_MESSAGE`, a header over `MAX_HEADER`, a body
that is not JSON, a cut body) gets an error response of id null and a line on standard error, and the
reading goes on at the next ``Content-Length`` header; input that ends inside a message ends the server
(status 1) with a line saying so. A ``didChange`` of a document never opened opens it.

Positions: kprlang's spans are 1-based, columns counted in code points; LSP's are 0-based, columns in
the negotiated encoding (UTF-16 code units unless the client offers another), converted line by line
with pygls' position codec. Lines end at ``\\n``, ``\\r\\n`` or ``\\r``, as for LSP and the parser
(`compile_text` normalises them). Documents are synchronised whole (``TextDocumentSyncKind.Full``): a
.kpr file is small, and it keeps this server's lines the client's.

``kprc lsp --run DIR``: the file that the finished run in DIR ran also gets the run's formula
diagnostics (W301-W303, `kprlang.formulas`), read again from its results.json whenever that changes.
"""

from __future__ import annotations

import asyncio
import importlib.metadata
import json
import logging
import os
import re
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Awaitable, BinaryIO, Callable, Generator, Iterator, Literal
from urllib.parse import unquote

import attrs
from cattrs.errors import ClassValidationError, IterableValidationError, IterableValidationNote
from lsprotocol import types
from pygls.exceptions import (JsonRpcException, JsonRpcInvalidParams, JsonRpcInvalidRequest, JsonRpcParseError,
                              JsonRpcServerNotInitialized)
from pygls.io_ import StdoutWriter
from pygls.lsp.server import LanguageServer
from pygls.protocol import (JsonRPCNotification, JsonRPCProtocol, JsonRPCRequestMessage, LanguageServerProtocol,
                            lsp_method)
from pygls.uris import to_fs_path
from pygls.workspace import PositionCodec

from kprlang import ast
from kprlang.ast import Span
from kprlang.check import vocabulary
from kprlang.compiler import Compiled, compile_text
from kprlang.diagnostics import Diagnostic
from kprlang.fmt import FormatError, format_text
from kprlang.formulas import RunFigures, RunReadError, read_run, with_run
from kprlang.lower import walk
from kprlang.vocab import EnvVocab, EventArg, EventSig

SOURCE = "kprc"
"""The ``source`` of every diagnostic this server publishes."""

_UNNECESSARY = frozenset({"W205", "W209"})
"""Codes whose span is code that does nothing (an unused task, a noqa comment that silences nothing):
tagged so that editors fade it."""


# ---- a document as the compiler sees it ----------------------------------------------------------


@dataclass
class Document:
    """One open file: its compiled text, its lines, and the last syntax tree it had (for completion
    while the text being typed does not parse)."""

    compiled: Compiled
    known: ast.File | None
    """This text's tree, or the last one that parsed when this text does not."""
    lines: list[str] = field(init=False)

    def __post_init__(self) -> None:
        self.lines = (self.compiled.source or "").split("\n")

    @property
    def tree(self) -> ast.File | None:
        return self.compiled.tree

    @cached_property
    def vocab(self) -> EnvVocab | None:
        """The vocabulary of the known tree's environment (`kprlang.check.vocabulary`)."""
        return vocabulary(self.known) if self.known is not None else None

    def text(self, span: Span) -> str:
        """The source the span covers; its continuation lines dedented by the span's own column."""
        first, last = span.line - 1, span.end_line - 1
        if first == last:
            return self.lines[first][span.col - 1:span.end_col - 1]
        rest = [*self.lines[first + 1:last], self.lines[last][:span.end_col - 1]]
        return "\n".join([self.lines[first][span.col - 1:], *(_dedent(line, span.col - 1) for line in rest)])


def _dedent(line: str, n: int) -> str:
    """``line`` without up to ``n`` leading blanks."""
    return line[min(n, len(line) - len(line.lstrip(" \t"))):]


def analyse(text: str, path: str, previous: Document | None = None) -> Document:
    """Compile ``text``; ``previous`` (the document's last analysis) lends its tree when this text does
    not parse."""
    compiled = compile_text(text, path)
    known = compiled.tree if compiled.tree is not None else previous.known if previous else None
    return Document(compiled=compiled, known=known)


# ---- positions ------------------------------------------------------------------------------------


def _position(doc: Document, line: int, col: int, codec: PositionCodec) -> types.Position:
    """kprlang's 1-based line and code-point column as an LSP position (clamped to the document)."""
    if line > len(doc.lines):
        line, col = len(doc.lines), len(doc.lines[-1]) + 1
    text = doc.lines[max(line, 1) - 1]
    return types.Position(line=max(line, 1) - 1, character=codec.client_num_units(text[:max(col, 1) - 1]))


def to_range(doc: Document, span: Span, codec: PositionCodec) -> types.Range:
    return types.Range(start=_position(doc, span.line, span.col, codec),
                       end=_position(doc, span.end_line, span.end_col, codec))


def _point(doc: Document, pos: types.Position, codec: PositionCodec) -> tuple[int, int]:
    """An LSP position as kprlang's (line, column), both 1-based, the column in code points."""
    if pos.line >= len(doc.lines):
        return len(doc.lines), len(doc.lines[-1]) + 1
    at = codec.position_from_client_units([doc.lines[pos.line]], types.Position(line=0, character=pos.character))
    return pos.line + 1, at.character + 1


def _inside(span: Span, line: int, col: int) -> bool:
    """Whether (line, col) is in ``span`` or just after its end (where the cursor stands after a name)."""
    return (span.line, span.col) <= (line, col) <= (span.end_line, span.end_col)


# ---- diagnostics ----------------------------------------------------------------------------------


def diagnostics(doc: Document, uri: str, codec: PositionCodec, related: bool) -> list[types.Diagnostic]:
    """The document's diagnostics for the client; ``related``: whether it shows related information
    (the hint goes there, else onto the message's second line)."""
    return [_diagnostic(d, doc, uri, codec, related) for d in doc.compiled.diagnostics]


def _diagnostic(d: Diagnostic, doc: Document, uri: str, codec: PositionCodec, related: bool) -> types.Diagnostic:
    where = to_range(doc, d.span, codec)
    message, info = d.message, []
    if d.hint and related:
        info.append(types.DiagnosticRelatedInformation(location=types.Location(uri=uri, range=where),
                                                       message=f"hint: {d.hint}"))
    elif d.hint:
        message += f"\nhint: {d.hint}"
    for label in d.labels:  # a secondary place: related information, else a line of the message
        if related:
            info.append(types.DiagnosticRelatedInformation(
                location=types.Location(uri=uri, range=to_range(doc, label.span, codec)), message=label.message))
        else:
            message += f"\n{label.message} (line {label.span.line}, column {label.span.col})"
    return types.Diagnostic(
        range=where, message=message, code=d.code, source=SOURCE, related_information=info or None,
        severity=types.DiagnosticSeverity.Error if d.severity == "error" else types.DiagnosticSeverity.Warning,
        tags=[types.DiagnosticTag.Unnecessary] if d.code in _UNNECESSARY else None,
    )


# ---- what a name in the file refers to ------------------------------------------------------------


@dataclass(frozen=True)
class Ref:
    """A name in the file and what it names."""

    kind: Literal["task", "event", "argument", "rules", "formula"]
    name: str
    span: Span
    owner: str | None = None
    """The event of an argument; the rule set a formula is looked up in."""


def _refs(decl: ast.Decl) -> Iterator[Ref]:
    """Every name ``decl`` declares or refers to, in source order."""
    if isinstance(decl, ast.TaskDecl):
        yield Ref("task", decl.name.value, decl.name.span)
        for f in decl.fields:
            if isinstance(f.value, ast.Reward):
                for term in f.value.terms:
                    if term.event is not None:
                        yield from _event_refs(term.event.func, term.event.args)
    elif isinstance(decl, ast.EnvDecl):
        for e in decl.events:
            yield Ref("event", e.name.value, e.name.span)
            for p in e.params:
                yield Ref("argument", p.name.value, p.name.span, e.name.value)
    elif isinstance(decl, ast.RulesDecl):
        yield Ref("rules", decl.name.value, decl.name.span)
        for f in decl.formulas:
            yield Ref("formula", f.name.value, f.name.span, decl.name.value)
            for v in walk(f.expr):
                if isinstance(v, ast.Var):
                    yield Ref("task", v.name, v.span)
    elif isinstance(decl, ast.SubsetDecl):
        yield Ref("rules", decl.name.value, decl.name.span)
        yield Ref("rules", decl.base.value, decl.base.span)
        for m in decl.members:
            yield Ref("formula", m.value, m.span, decl.base.value)
    elif isinstance(decl, ast.SampleDecl):
        yield Ref("rules", decl.name.value, decl.name.span)
        for a in decl.call.args:
            if a.name is None and a.value.kind == "name":
                yield Ref("rules", str(a.value.value), a.value.span)
    elif isinstance(decl, ast.ExperimentDecl):
        for s in decl.settings:
            if s.key.value == "levels" and isinstance(s.value, ast.ListValue):
                for item in s.value.items:
                    if item.kind == "name":
                        yield Ref("rules", str(item.value), item.span)


def _event_refs(func: ast.Name, args: tuple[ast.Arg, ...]) -> Iterator[Ref]:
    yield Ref("event", func.value, func.span)
    for a in args:
        if a.name is not None:
            yield Ref("argument", a.name.value, a.name.span, func.value)


def ref_at(tree: ast.File, line: int, col: int) -> Ref | None:
    """The name at (line, col), 1-based, if any."""
    for decl in tree.decls:
        if _inside(decl.span, line, col):
            return next((r for r in _refs(decl) if _inside(r.span, line, col)), None)
    return None


def _task(tree: ast.File, name: str) -> ast.TaskDecl | None:
    return next((d for d in tree.decls if isinstance(d, ast.TaskDecl) and d.name.value == name), None)


_RuleSetDecl = ast.RulesDecl | ast.SubsetDecl | ast.SampleDecl


def _rule_set(tree: ast.File, name: str) -> _RuleSetDecl | None:
    return next((d for d in tree.decls if isinstance(d, _RuleSetDecl) and d.name.value == name), None)


def _formula(tree: ast.File, rules: str, name: str) -> ast.FormulaDecl | None:
    """Formula ``name`` of rule set ``rules``, looked up through subsets and samples to the rule set
    that writes it out."""
    seen: set[str] = set()
    while rules not in seen:
        seen.add(rules)
        decl = _rule_set(tree, rules)
        if isinstance(decl, ast.RulesDecl):
            return next((f for f in decl.formulas if f.name.value == name), None)
        if isinstance(decl, ast.SubsetDecl):
            rules = decl.base.value
        elif isinstance(decl, ast.SampleDecl):
            rules = next((str(a.value.value) for a in decl.call.args if a.name is None), "")
        else:
            return None
    return None


def _declared_event(tree: ast.File, event: str) -> ast.EventDecl | None:
    env = next((d for d in tree.decls if isinstance(d, ast.EnvDecl)), None)
    return next((e for e in env.events if e.name.value == event), None) if env else None


def definition(tree: ast.File, ref: Ref) -> Span | None:
    """Where ``ref``'s name is declared (the declaration's name), None for a name declared nowhere in
    the file (an undefined one, or a built-in environment's event)."""
    if ref.kind == "task":
        decl = _task(tree, ref.name)
        return decl.name.span if decl else None
    if ref.kind == "rules":
        decl = _rule_set(tree, ref.name)
        return decl.name.span if decl else None
    if ref.kind == "formula":
        found = _formula(tree, ref.owner or "", ref.name)
        return found.name.span if found else None
    event = _declared_event(tree, ref.owner if ref.kind == "argument" else ref.name)
    if event is None:
        return None
    if ref.kind == "event":
        return event.name.span
    return next((p.name.span for p in event.params if p.name.value == ref.name), None)


# ---- hover ----------------------------------------------------------------------------------------


def hover_text(doc: Document, ref: Ref) -> str | None:
    """Markdown describing what ``ref`` names, None when it names nothing known."""
    tree = doc.tree
    if tree is None:
        return None
    if ref.kind == "task":
        decl = _task(tree, ref.name)
        return _task_hover(doc, decl) if decl else None
    if ref.kind == "rules":
        decl = _rule_set(tree, ref.name)
        if decl is None:
            return None
        if not isinstance(decl, ast.RulesDecl):
            return _code(doc.text(decl.span))
        shown = [doc.text(f.span) for f in decl.formulas[:_SHOWN_FORMULAS]]
        more = len(decl.formulas) - len(shown)
        return (f"**rules {decl.name.value}**: {len(decl.formulas)} formulas\n\n" + _code("\n".join(shown))
                + (f"\n\nand {more} more" if more > 0 else ""))
    if ref.kind == "formula":
        found = _formula(tree, ref.owner or "", ref.name)
        return _code(doc.text(found.span)) if found else None
    sig = doc.vocab.event(ref.owner if ref.kind == "argument" else ref.name) if doc.vocab else None
    if sig is None:
        return None
    if ref.kind == "event":
        return _event_hover(sig, doc.vocab)
    arg = sig.arg(ref.name)
    return f"argument `{arg.name}` of event `{sig.name}`: {_values(arg)}" if arg else None


_SHOWN_FORMULAS = 20
"""A rule set's hover shows its first formulas, this many."""


def _code(text: str) -> str:
    return f"```kpr\n{text}\n```"


def _task_hover(doc: Document, decl: ast.TaskDecl) -> str:
    kind = "main task" if decl.is_main else "task"
    fields = {f.key.value: doc.text(f.span) for f in reversed(decl.fields)}  # the first of each kind
    if "policy" not in fields and "reward" in fields:
        learner = doc.vocab.default_learner if doc.vocab else "dqn"
        fields["policy"] = f"policy = train({learner})   # the default: trained from its reward"
    body = "\n".join(fields[k] for k in ("reward", "policy") if k in fields) or "# no reward, no policy"
    return f"**{kind} {decl.name.value}**: {decl.description}\n\n{_code(body)}"


def _event_hover(sig: EventSig, env: EnvVocab) -> str:
    params = ", ".join(a.name for a in sig.args)
    kind = "a magnitude" if sig.kind == "value" else "a flag: 1 on the step it happens, else 0"
    lines = [f"**event {sig.name}**({params}) of env {env.name}: {kind}"]
    if sig.doc:
        lines += ["", sig.doc]
    if sig.args:
        lines.append("")
        lines += [f"- `{a.name}`: {_values(a)}" for a in sig.args]
    if sig.positional:
        lines += ["", f"its argument may be given without its name: `{sig.name}({_example(sig.args[0])})`"]
    return "\n".join(lines)


def _values(arg: EventArg) -> str:
    if arg.any_value or not arg.values:
        return f"any {arg.type}"
    return "one of " + ", ".join(map(str, arg.values))


def _example(arg: EventArg) -> str:
    return str(arg.values[0]) if arg.values else "1" if arg.type == "int" else "name"


# ---- completion -----------------------------------------------------------------------------------

_OPAQUE = re.compile(r'"(?:[^"\\\n]|\\.)*"?|#[^\n]*')
"""Strings (one still being typed runs to the end of its line) and comments: blanked before scanning."""
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*|[{}()=,]")
_WORD_END = re.compile(r"[A-Za-z0-9_]*\Z")
_DECLARATIONS = frozenset({"env", "main", "task", "rules", "experiment"})


def _is_name(token: str) -> bool:
    return token[0].isalpha() or token[0] == "_"


@dataclass(frozen=True)
class Context:
    """Where the cursor stands, for completion."""

    kind: Literal["formula", "event", "argument", "value"]
    event: str | None = None
    argument: str | None = None
    given: tuple[str, ...] = ()
    """The arguments the event's call already names."""


def context(before: str) -> Context | None:
    """The completion context of a cursor after the text ``before`` (the word being typed included);
    None where nothing is completed. A scan of the tokens, strings and comments blanked: the declaration
    open at the top level, the braces, the task field (``reward``) and the open event call."""
    before = _OPAQUE.sub(lambda m: " " * len(m[0]), before)
    before = before[:len(before) - len(_WORD_END.search(before)[0])]
    decl: str | None = None
    field_: str | None = None
    depth = 0
    calls: list[tuple[str | None, list[str]]] = []  # open parentheses: the name before each, its named args
    since: list[str] = []  # the tokens since the innermost call's `(` or last `,`
    prev: str | None = None
    for m in _TOKEN.finditer(before):
        t = m[0]
        if t == "{":
            depth += 1
        elif t == "}":
            depth = max(0, depth - 1)
            if depth == 0:
                decl, field_, calls = None, None, []
        elif t == "(":
            calls.append((prev, []))
            since = []
        elif t == ")":
            if calls:
                calls.pop()
            since = []
        elif t == ",":
            since = []
        elif depth == 0 and t in _DECLARATIONS:
            decl, field_, calls = t, None, []
        elif depth == 1 and not calls and t in ("reward", "policy"):
            field_ = t
        else:
            since.append(t)
            if t == "=" and calls and prev is not None and _is_name(prev):
                calls[-1][1].append(prev)
        prev = t
    if decl == "rules" and depth == 1:
        return Context("formula")
    if decl not in ("main", "task") or depth != 1 or field_ != "reward":
        return None
    if not calls:
        return Context("event")
    event, given = calls[-1]
    if event is None:
        return None
    if len(since) == 2 and since[1] == "=":
        return Context("value", event, since[0])
    return Context("argument", event, None, tuple(given)) if not since else None


def completions(doc: Document, ctx: Context) -> list[types.CompletionItem]:
    """What may be written at ``ctx``: the known tree's task names, the vocabulary's events, an event's
    arguments (those not given yet) and their values."""
    if ctx.kind == "formula":
        tasks = [d for d in (doc.known.decls if doc.known else ()) if isinstance(d, ast.TaskDecl)]
        return [types.CompletionItem(label=d.name.value, kind=types.CompletionItemKind.Class,
                                     detail=f"{'main: ' if d.is_main else ''}{d.description}") for d in tasks]
    env = doc.vocab
    if env is None:
        return []
    if ctx.kind == "event":
        return [types.CompletionItem(label=e.name, kind=types.CompletionItemKind.Event,
                                     detail=f"{e.name}({', '.join(a.name for a in e.args)})",
                                     documentation=e.doc or None) for e in env.events]
    sig = env.event(ctx.event or "")
    if sig is None:
        return []
    if ctx.kind == "argument":
        items = [types.CompletionItem(label=a.name, kind=types.CompletionItemKind.Field, insert_text=f"{a.name}=",
                                      detail=_values(a)) for a in sig.args if a.name not in ctx.given]
        if sig.positional and not ctx.given:
            items += _value_items(sig.args[0])
        return items
    arg = sig.arg(ctx.argument or "")
    return _value_items(arg) if arg else []


def _value_items(arg: EventArg) -> list[types.CompletionItem]:
    return [types.CompletionItem(label=str(v), kind=types.CompletionItemKind.EnumMember, detail=f"{arg.name}")
            for v in arg.values]


# ---- document symbols -----------------------------------------------------------------------------


def symbols(doc: Document, codec: PositionCodec) -> list[types.DocumentSymbol]:
    """The outline: env (its declared events), tasks, rule sets (their formulas), experiment."""
    out: list[types.DocumentSymbol] = []
    for decl in doc.tree.decls if doc.tree else ():
        if isinstance(decl, ast.EnvDecl):
            events = [_symbol(doc, e.name.value, types.SymbolKind.Event, e, e.name.span, codec, e.doc)
                      for e in decl.events]
            out.append(_symbol(doc, decl.name.value, types.SymbolKind.Module, decl, decl.name.span, codec, "env",
                               events))
        elif isinstance(decl, ast.TaskDecl):
            out.append(_symbol(doc, decl.name.value, types.SymbolKind.Function, decl, decl.name.span, codec,
                               f"{'main: ' if decl.is_main else ''}{decl.description}"))
        elif isinstance(decl, ast.RulesDecl):
            formulas = [_symbol(doc, f.name.value, types.SymbolKind.Boolean, f, f.name.span, codec,
                                " ".join(doc.text(f.expr.span).split())) for f in decl.formulas]
            out.append(_symbol(doc, decl.name.value, types.SymbolKind.Namespace, decl, decl.name.span, codec,
                               f"{len(decl.formulas)} formulas", formulas))
        elif isinstance(decl, (ast.SubsetDecl, ast.SampleDecl)):
            start = decl.base.span if isinstance(decl, ast.SubsetDecl) else decl.call.span
            source = Span(start.file, start.line, start.col, decl.span.end_line, decl.span.end_col)
            out.append(_symbol(doc, decl.name.value, types.SymbolKind.Namespace, decl, decl.name.span, codec,
                               "= " + " ".join(doc.text(source).split())))
        elif isinstance(decl, ast.ExperimentDecl):
            s = decl.span
            keyword = Span(s.file, s.line, s.col, s.line, s.col + len("experiment"))
            out.append(_symbol(doc, "experiment", types.SymbolKind.Object, decl, keyword, codec))
    return out


def _symbol(doc: Document, name: str, kind: types.SymbolKind, node: ast.Node, selection: Span,
            codec: PositionCodec, detail: str | None = None,
            children: list[types.DocumentSymbol] | None = None) -> types.DocumentSymbol:
    return types.DocumentSymbol(name=name, kind=kind, range=to_range(doc, node.span, codec),
                                selection_range=to_range(doc, selection, codec), detail=detail or None,
                                children=children or None)


# ---- formatting -----------------------------------------------------------------------------------


def format_edits(doc: Document, codec: PositionCodec) -> list[types.TextEdit]:
    """`kprlang.fmt.format_text`'s layout of the document as at most one edit, which replaces the lines
    from the first that changes to the last; none when the text does not parse or is formatted already.
    Raises `FormatError` where the formatter refuses."""
    if doc.tree is None or any(d.code == "E001" for d in doc.compiled.diagnostics):  # a tree of what parsed only
        return []
    old, new = doc.lines, format_text(doc.compiled.source or "", doc.compiled.path).split("\n")
    if old == new:
        return []
    n = min(len(old), len(new))
    head = next((i for i in range(n) if old[i] != new[i]), n)
    tail = next((i for i in range(n - head) if old[-1 - i] != new[-1 - i]), n - head)
    start = types.Position(line=head, character=0)
    if tail:  # whole lines, up to the first of the unchanged end
        end = types.Position(line=len(old) - tail, character=0)
        text = "".join(line + "\n" for line in new[head:len(new) - tail])
    else:  # to the end of the text
        end = _position(doc, len(old), len(old[-1]) + 1, codec)
        text = "\n".join(new[head:])
    return [types.TextEdit(range=types.Range(start=start, end=end), new_text=text)]


# ---- the wire: LSP's framing, read by this server -------------------------------------------------

MAX_MESSAGE = 16 * 2**20
"""The largest message body read (``Content-Length``, in bytes): a longer one is refused, and skipped."""

MAX_HEADER = 4096
"""The longest header section read (bytes before the blank line that ends it)."""

_CHUNK = 65536
_CONTENT_LENGTH = re.compile(rb"content-length:", re.IGNORECASE)


def _log(message: str) -> None:
    """A line on the server's standard error (where editors show a server's log)."""
    print(f"kprc lsp: {message}", file=sys.stderr, flush=True)


class _RequestErrors(logging.Filter):
    """Where pygls answers a request with an error of the request's own (a `JsonRpcException`: the
    document cannot be read, ...), it logs it with its traceback: the error's message is enough."""

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        if isinstance(error, JsonRpcException):
            record.msg, record.args = f"{record.getMessage()}: {error.message}", ()
            record.exc_info = record.exc_text = None
        return True


def content_length(header: bytes) -> int:
    """The body length that a header section (its lines, without the blank line) gives; raises
    `JsonRpcParseError` naming the header where there is none, it is no number, or it exceeds
    `MAX_MESSAGE`."""
    values = [value.strip() for name, _, value in (line.partition(b":") for line in header.split(b"\r\n"))
              if name.strip().lower() == b"content-length"]
    if not values:
        raise JsonRpcParseError(f"a message header without Content-Length: {_shown(header)}")
    value = values[-1]
    if not value.isdigit():
        raise JsonRpcParseError(f"Content-Length {_shown(value)} is not a number of bytes")
    if int(value) > MAX_MESSAGE:
        raise JsonRpcParseError(f"Content-Length {int(value)} is over the maximum message size, {MAX_MESSAGE} bytes")
    return int(value)


def _shown(data: bytes, limit: int = 80) -> str:
    """Bytes of a broken message, quoted for a log line (their start only)."""
    text = repr(data[:limit])[2:-1]
    return f"'{text}...'" if len(data) > limit else f"'{text}'"


class Frames:
    """The messages of a byte stream in LSP's framing (``Content-Length: N``, a blank line, N bytes of
    JSON). A message that cannot be read (its header, its length, its JSON) is reported, and the reading
    goes on at the next ``Content-Length`` header, which is where the next message starts when a client
    sends a wrong length or a cut body."""

    def __init__(self, read: Callable[[], Awaitable[bytes]]) -> None:
        """``read``: the stream's next bytes (some; none at its end)."""
        self._read = read
        self._buffer = bytearray()
        self._lost = False
        """Whether the last message could not be read: the next one starts at the next header."""

    async def _more(self) -> bool:
        """Read more of the stream into the buffer; False at its end."""
        chunk = await self._read()
        self._buffer += chunk
        return bool(chunk)

    async def _skip_to_header(self) -> bool:
        """Drop the buffer's bytes before the next ``Content-Length``; False where the stream ends first."""
        while (m := _CONTENT_LENGTH.search(self._buffer)) is None:
            del self._buffer[:max(0, len(self._buffer) - len("content-length:") + 1)]
            if not await self._more():
                return False
        del self._buffer[:m.start()]
        self._lost = False
        return True

    async def next(self) -> Any:
        """The next message, decoded JSON; None at the end of the stream. Raises `JsonRpcParseError` for
        one that cannot be read (call again for the next), and `EOFError` where the stream ends inside a
        message."""
        if self._lost and not await self._skip_to_header():
            return None
        while (end := self._buffer.find(b"\r\n\r\n", 0, MAX_HEADER + 4)) < 0:
            if len(self._buffer) >= MAX_HEADER + 4:
                error = JsonRpcParseError(f"a message header over {MAX_HEADER} bytes: {_shown(bytes(self._buffer))}")
                self._lost = True
                del self._buffer[:1]  # the next header is after this one's start
                raise error
            if not await self._more():
                if self._buffer.strip():
                    raise EOFError(f"the input ended inside a message header: {_shown(bytes(self._buffer))}")
                return None
        body = end + 4
        try:
            length = content_length(bytes(self._buffer[:end]))
        except JsonRpcParseError:
            self._lost = True
            del self._buffer[:body]
            raise
        while len(self._buffer) < body + length:
            if not await self._more():
                raise EOFError(f"the input ended inside a message ({len(self._buffer) - body} of its {length} bytes)")
        data = bytes(self._buffer[body:body + length])
        try:
            message = json.loads(data)
        except ValueError as e:  # not JSON, or not UTF-8: keep the body, the next header may be inside it
            self._lost = True
            del self._buffer[:body]
            raise JsonRpcParseError(f"a message that is not JSON ({e}): {_shown(data)}") from None
        del self._buffer[:body + length]
        return message


def _problems(exc: BaseException, data: Any, path: tuple[str | int, ...] = (), expected: Any = None) -> Iterator[str]:
    """What does not fit its type in a message (``exc``: cattrs' error structuring ``data``), one line
    a place: its path in the message (``params.position``), its value and what is wrong; ``expected``:
    the type of the value at ``path``."""
    if isinstance(exc, (ClassValidationError, IterableValidationError)):
        noted, others = exc.group_exceptions()
        for e, note in noted:
            step = note.index if isinstance(note, IterableValidationNote) else _camel(note.name)
            yield from _problems(e, data, (*path, step), note.type)
        for e in others:
            yield from _problems(e, data, path, expected)
        return
    value, where = data, "the message"
    for n, step in enumerate(path):
        if not isinstance(value, dict if isinstance(step, str) else list):
            yield f"{where}: expected {'an object' if isinstance(step, str) else 'a list'}, got {_json(value)}"
            return
        where = (step if n == 0 else f"{where}.{step}") if isinstance(step, str) else f"{where}[{step}]"
        if isinstance(step, str) and step not in value:
            yield f"{where}: missing"
            return
        value = value[step]
    if attrs.has(expected) and not isinstance(value, dict):
        yield f"{where}: expected an object, got {_json(value)}"
    else:
        yield f"{where}: {_json(value)}: {exc}"


def _camel(name: str) -> str:
    """A field's name on the wire (lsprotocol's ``text_document`` is ``textDocument``)."""
    return re.sub(r"_([a-z])", lambda m: m[1].upper(), name.rstrip("_"))


def _json(value: Any) -> str:
    """A JSON value for a message (its start only)."""
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


class KprProtocol(LanguageServerProtocol):
    """pygls' protocol, answering what pygls leaves unanswered: every request gets a result or an error
    response (InvalidParams for params that do not fit the method's, naming what is wrong;
    ServerNotInitialized before ``initialize``, InvalidRequest after ``shutdown``), and no response
    carries a traceback."""

    def receive(self, data: Any) -> None:
        """Handle one decoded message: a request that cannot be handled gets an error response, a
        notification is ignored (and logged)."""
        if isinstance(data, dict) and "method" not in data and ("result" in data or "error" in data):
            self._receive_response(data)
            return
        request = not isinstance(data, dict) or "id" in data
        ident = data.get("id") if isinstance(data, dict) else None
        if not isinstance(ident, (int, str)) or isinstance(ident, bool):
            ident = None
        method = data.get("method") if isinstance(data, dict) else None
        try:
            if not isinstance(data, dict) or data.get("jsonrpc") != "2.0" or not isinstance(method, str):
                raise JsonRpcInvalidRequest(f"not a JSON-RPC 2.0 request or notification: {_json(data)}")
            if request and ident is None:
                raise JsonRpcInvalidRequest(f"{method}: its id {_json(data['id'])} is no number or string")
            if self._workspace is None and method not in (types.INITIALIZE, types.EXIT):  # pygls' initialize makes it
                raise JsonRpcServerNotInitialized(f"{method}: the server is not initialized yet")
            if self._shutdown and method != types.EXIT:
                raise JsonRpcInvalidRequest(f"{method}: the server is shut down (only exit may follow)")
            kind = self.get_message_type(method) or (JsonRPCRequestMessage if request else JsonRPCNotification)
            try:
                message = self._converter.structure(data, kind)
            except (ClassValidationError, IterableValidationError) as e:
                raise JsonRpcInvalidParams(f"{method}: " + "; ".join(dict.fromkeys(_problems(e, data)))) from None
        except JsonRpcException as e:
            if request:
                self.reply_error(ident, e)
                _log(f"request {_json(ident)}: {e.message}")
            else:
                _log(f"{e.message} (a notification: ignored)")
            return
        self.handle_message(message)

    def _receive_response(self, data: dict) -> None:
        """A response to a request of the server's, as pygls reads it (logged where it cannot)."""
        try:
            message = self.structure_message(data)
        except JsonRpcException as e:
            _log(f"a response that does not fit its request's result ({e.message}): ignored")
            return
        self.handle_message(message)

    def reply_error(self, ident: int | str | None, error: JsonRpcException) -> None:
        """An error response (id null where the request's id is not known, as JSON-RPC says)."""
        self._send_data({"jsonrpc": "2.0", "id": ident, "error": {"code": error.code, "message": error.message}})

    def _send_response(self, msg_id: Any, result: Any = None, error: types.ResponseError | None = None) -> None:
        """pygls' response, less an error's ``data``: where a handler fails pygls puts its traceback
        there; it goes to the log (standard error), never to the client."""
        if error is not None and error.data is not None:
            error = types.ResponseError(code=error.code, message=error.message)
        super()._send_response(msg_id, result, error)

    @lsp_method(types.TEXT_DOCUMENT_DID_CHANGE)
    def lsp_text_document__did_change(self, params: types.DidChangeTextDocumentParams) -> Generator[Any, Any, None]:
        """pygls' update of the document, which a change opens when the client sent no didOpen (with
        whole-document sync a change is the whole text)."""
        uri = params.text_document.uri
        if unquote(uri) not in self.workspace.text_documents:
            _log(f"{uri}: changed but never opened: opened with the change's text")
            self.workspace.put_text_document(types.TextDocumentItem(
                uri=uri, language_id="kpr", version=params.text_document.version, text=""))
        return (yield from super().lsp_text_document__did_change(params))


async def _serve_stream(protocol: KprProtocol, read: Callable[[], Awaitable[bytes]]) -> None:
    """Read and handle messages until the stream ends or the client says exit."""
    frames = Frames(read)
    while True:
        try:
            message = await frames.next()
        except JsonRpcParseError as e:
            _log(f"{e.message}; skipped to the next message")
            protocol.reply_error(None, e)
            continue
        except EOFError as e:
            _log(str(e))
            return
        if message is None:
            return
        try:
            protocol.receive(message)
        except SystemExit:  # pygls' answer to exit, once it has closed the output
            return


async def _serve_stdio(protocol: KprProtocol, stdin: BinaryIO) -> None:
    """Serve the client on the other end of ``stdin`` (the protocol's writer set already)."""
    loop = asyncio.get_running_loop()
    await _serve_stream(protocol, lambda: loop.run_in_executor(None, stdin.read1, _CHUNK))


async def _serve_tcp(protocol: KprProtocol, host: str, port: int) -> None:
    """Serve the first client that connects, until it goes away."""
    done = asyncio.Event()

    async def connection(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        protocol.set_writer(writer)
        await _serve_stream(protocol, lambda: reader.read(_CHUNK))
        done.set()

    async with await asyncio.start_server(connection, host, port):
        await done.wait()


# ---- the server -----------------------------------------------------------------------------------

CHECK_DELAY = 0.05
"""Seconds without a change after which a changed document is checked (a burst of changes is checked
once, at its end); a request about the document checks it at once."""


class KprLanguageServer(LanguageServer):
    """pygls' server with the analysis of every open document."""

    protocol: KprProtocol

    def __init__(self, run_dir: str | None = None) -> None:
        try:
            version = importlib.metadata.version("kprlang")
        except importlib.metadata.PackageNotFoundError:  # run from a checkout, not installed
            version = "unknown"
        super().__init__("kprc", version, text_document_sync_kind=types.TextDocumentSyncKind.Full,
                         protocol_cls=KprProtocol)
        self.documents: dict[str, Document] = {}
        self.pending: dict[str, asyncio.TimerHandle] = {}
        """The documents changed since their last check: the timer of their next."""
        self.shut_down = False
        """Whether the client asked for a shutdown (before its exit, as LSP wants)."""
        self.run_dir = run_dir
        """``kprc lsp --run DIR``: the finished run whose formula diagnostics (W301-W303) join the file's."""
        self._run: tuple[float, RunFigures | None] | None = None

    def run_figures(self) -> RunFigures | None:
        """The run's figures, read again when its results.json has changed (a rerun finished); None
        without a run, or while it cannot be read (said once in the server's log)."""
        if self.run_dir is None:
            return None
        path = Path(self.run_dir) / "results.json"
        try:
            mtime = path.stat().st_mtime
        except OSError:
            mtime = -1.0
        if self._run is None or self._run[0] != mtime:
            try:
                figures = read_run(self.run_dir)
            except RunReadError as e:
                _log(f"--run {self.run_dir}: {e}")
                figures = None
            self._run = (mtime, figures)
        return self._run[1]

    @property
    def codec(self) -> PositionCodec:
        return self.workspace.position_codec

    def _unschedule(self, uri: str) -> None:
        """Cancel the document's pending check, if any."""
        if (timer := self.pending.pop(uri, None)) is not None:
            timer.cancel()

    def refresh(self, uri: str) -> None:
        """Analyse the document's current text and publish its diagnostics."""
        self._unschedule(uri)
        text = self.workspace.get_text_document(uri)
        doc = analyse(text.source, to_fs_path(uri) or uri, self.documents.get(uri))
        if (run := self.run_figures()) is not None:
            doc = Document(compiled=with_run(doc.compiled, run)[0], known=doc.known)
        self.documents[uri] = doc
        caps = self.client_capabilities.text_document
        related = bool(caps and caps.publish_diagnostics and caps.publish_diagnostics.related_information)
        self.text_document_publish_diagnostics(types.PublishDiagnosticsParams(
            uri=uri, version=text.version, diagnostics=diagnostics(doc, uri, self.codec, related)))

    def changed(self, uri: str) -> None:
        """Check the document `CHECK_DELAY` after its last change."""
        self._unschedule(uri)
        self.pending[uri] = asyncio.get_running_loop().call_later(CHECK_DELAY, self.refresh, uri)

    def closed(self, uri: str) -> None:
        """Forget the document; its diagnostics cleared."""
        self._unschedule(uri)
        self.documents.pop(uri, None)
        self.text_document_publish_diagnostics(types.PublishDiagnosticsParams(uri=uri, diagnostics=[]))

    def document(self, uri: str) -> Document:
        """The analysis of the document's latest text (made now for one the client did not open, from
        its file; InvalidParams where there is none to read)."""
        if uri in self.pending:
            self.refresh(uri)
        if uri not in self.documents:
            try:
                source = self.workspace.get_text_document(uri).source
            except (OSError, UnicodeDecodeError) as e:
                raise JsonRpcInvalidParams(f"{uri}: not open, and not readable ({e})") from None
            self.documents[uri] = analyse(source, to_fs_path(uri) or uri)
        return self.documents[uri]

    def ref(self, params: types.TextDocumentPositionParams) -> tuple[Document, Ref | None]:
        doc = self.document(params.text_document.uri)
        if doc.tree is None:
            return doc, None
        return doc, ref_at(doc.tree, *_point(doc, params.position, self.codec))


def make_server(run_dir: str | None = None) -> KprLanguageServer:
    """The server with its features registered; ``run_dir``: a finished run whose formula diagnostics
    the documents of the file it ran also get (`kprlang.formulas.with_run`)."""
    server = KprLanguageServer(run_dir)

    @server.feature(types.SHUTDOWN)
    def shutdown(ls: KprLanguageServer, params: None) -> None:
        ls.shut_down = True

    @server.feature(types.TEXT_DOCUMENT_DID_OPEN)
    def did_open(ls: KprLanguageServer, params: types.DidOpenTextDocumentParams) -> None:
        ls.refresh(params.text_document.uri)

    @server.feature(types.TEXT_DOCUMENT_DID_CHANGE)
    def did_change(ls: KprLanguageServer, params: types.DidChangeTextDocumentParams) -> None:
        ls.changed(params.text_document.uri)

    @server.feature(types.TEXT_DOCUMENT_DID_SAVE)
    def did_save(ls: KprLanguageServer, params: types.DidSaveTextDocumentParams) -> None:
        ls.refresh(params.text_document.uri)

    @server.feature(types.TEXT_DOCUMENT_DID_CLOSE)
    def did_close(ls: KprLanguageServer, params: types.DidCloseTextDocumentParams) -> None:
        ls.closed(params.text_document.uri)

    @server.feature(types.TEXT_DOCUMENT_HOVER)
    def hover(ls: KprLanguageServer, params: types.HoverParams) -> types.Hover | None:
        doc, ref = ls.ref(params)
        text = hover_text(doc, ref) if ref else None
        if text is None:
            return None
        return types.Hover(contents=types.MarkupContent(kind=types.MarkupKind.Markdown, value=text),
                           range=to_range(doc, ref.span, ls.codec))

    @server.feature(types.TEXT_DOCUMENT_DEFINITION)
    def goto_definition(ls: KprLanguageServer, params: types.DefinitionParams) -> types.Location | None:
        doc, ref = ls.ref(params)
        span = definition(doc.tree, ref) if ref else None
        if span is None:
            return None
        return types.Location(uri=params.text_document.uri, range=to_range(doc, span, ls.codec))

    @server.feature(types.TEXT_DOCUMENT_COMPLETION,
                    types.CompletionOptions(trigger_characters=["(", ",", "="]))
    def complete(ls: KprLanguageServer, params: types.CompletionParams) -> types.CompletionList:
        doc = ls.document(params.text_document.uri)
        line, col = _point(doc, params.position, ls.codec)
        before = "\n".join([*doc.lines[:line - 1], doc.lines[line - 1][:col - 1]])
        ctx = context(before)
        return types.CompletionList(is_incomplete=False, items=completions(doc, ctx) if ctx else [])

    @server.feature(types.TEXT_DOCUMENT_DOCUMENT_SYMBOL)
    def document_symbols(ls: KprLanguageServer, params: types.DocumentSymbolParams) -> list[types.DocumentSymbol]:
        return symbols(ls.document(params.text_document.uri), ls.codec)

    @server.feature(types.TEXT_DOCUMENT_FORMATTING)
    def formatting(ls: KprLanguageServer, params: types.DocumentFormattingParams) -> list[types.TextEdit]:
        try:
            return format_edits(ls.document(params.text_document.uri), ls.codec)
        except FormatError as e:
            ls.window_show_message(types.ShowMessageParams(type=types.MessageType.Warning,
                                                           message=f"kprc: not formatted: {e}"))
            return []

    return server


def serve(tcp: tuple[str, int] | None = None, run_dir: str | None = None) -> int:
    """Run the server on stdio, or on TCP at ``(host, port)``, until the client says exit (or goes away);
    the exit status LSP asks for: 0 after a shutdown request, else 1.

    On stdio the protocol gets its own handle on the standard output, and ``sys.stdout`` becomes the
    standard error: a stray ``print`` cannot corrupt the protocol, and closing the protocol's stream at
    exit leaves ``sys.stdout`` usable."""
    server = make_server(run_dir)
    logging.getLogger(JsonRPCProtocol.__module__).addFilter(_RequestErrors())
    try:
        if tcp is not None:
            asyncio.run(_serve_tcp(server.protocol, *tcp))
        else:
            protocol_out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
            sys.stdout = sys.stderr
            server.protocol.set_writer(StdoutWriter(protocol_out))
            asyncio.run(_serve_stdio(server.protocol, sys.stdin.buffer))
    except (BrokenPipeError, ConnectionResetError):
        _log("the client went away")
    return 0 if server.shut_down else 1
