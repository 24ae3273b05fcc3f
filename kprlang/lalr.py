"""The parse loop behind `kprlang.parser.parse_text`: lark's LALR machine for the kpr grammar, driven
in one loop.

Lark's LALR parser with its contextual lexer sends each token through a lexer object per parser state,
a line counter and a chain of wrappers. `drive` runs the same machine in one loop: lark's own parse
table and rule callbacks (so the same `_ToAst` calls with the same children), and a lexer that follows
lark's rules for each parser state (the terminals that state accepts, ordered as lark orders them,
keywords recognised inside NAME as lark does), so that it yields lark's tokens and raises lark's
errors. tests/test_fuzz.py compares the two on generated and mutated text.

Measured (2026-12-25, lark 1.3.1, one run, the collector's full passes paused for both): 1.6-2.2x
faster than lark's loop on the knowledge files (a saving of 0.2 to 2.4 ms a file), 1.7x on a
1,000-line file (58 -> 35 ms, an editor's re-check), 1.3-2.3x on issue 8's sizes (a 20,000-task file
2.07 -> 1.21 s, 100,000 nested parentheses 2.41 -> 1.06 s). It is kept for those sizes and the
editor's re-check of a large file; a file of tens of tasks would not notice its absence.

It reads lark's parse table and lexer configuration through lark's internals (``Lark.parser.parser.parser``),
so ``pyproject.toml`` pins lark to the minor version it was written and tested against; `tables`
returns None, and lark's own parser runs, wherever those internals differ.
"""

from __future__ import annotations

import re
import sys

from lark import Lark, Token, Transformer
from lark.exceptions import UnexpectedCharacters, UnexpectedToken


class _Lexer:
    """What lark's lexer for one parser state does: one regex over the state's terminals (and the
    ignored ones) in lark's order; ``unless``: keyword values a regex terminal's match turns into."""

    __slots__ = ("regex", "unless", "allowed")

    def __init__(self, terminals, ignore: frozenset[str], flags: int, skip: str = ""):
        terminals = sorted(terminals, key=lambda t: (-t.priority, -t.pattern.max_width, -len(t.pattern.value), t.name))
        strings = [t for t in terminals if t.pattern.type == "str"]
        embedded: set[str] = set()
        self.unless: dict[str, dict[str, str]] = {}
        for rt in terminals:
            if rt.pattern.type != "re":
                continue
            words = {}
            for st in strings:
                if st.priority == rt.priority and re.fullmatch(rt.pattern.to_regexp(), st.pattern.value, flags):
                    words[str(st.pattern.value)] = str(st.name)
                    if st.pattern.flags <= rt.pattern.flags:
                        embedded.add(str(st.name))
            if words:
                self.unless[str(rt.name)] = words
        kept = [t for t in terminals if str(t.name) not in embedded]
        alternatives = "|".join(f"(?P<{t.name}>{t.pattern.to_regexp()})" for t in kept if str(t.name) != skip)
        prefix = "" if not skip else next(f"(?:{t.pattern.to_regexp()})?" for t in kept if str(t.name) == skip)
        self.regex = re.compile(f"{prefix}(?:{alternatives})", flags)
        self.allowed = {str(t.name) for t in kept} - ignore or {"<END-OF-FILE>"}


_PASS_THROUGH = "pass through"
"""The reducer of a rule whose value is its one child's (`drive` keeps that value on the stack)."""


class _Splice(list):
    """The children of an inlined rule (``_item``, ``_args``, a repetition), spliced into its
    parent's (lark builds a Tree whose children its parent's filter splices)."""

    __slots__ = ()


def _reducer(rule, transformer: Transformer):
    """The callback of ``rule`` as lark's tree builder makes it for an LALR parser without
    placeholders: anonymous tokens dropped, inlined rules' children spliced in, a ``?rule`` with one
    child replaced by it, else the transformer's method; None where that is not all it would do."""
    options = rule.options
    if options.keep_all_tokens or any(getattr(options, "empty_indices", ()) or ()):
        return None
    plan = [(i, not sym.is_term and sym.name.startswith("_")) for i, sym in enumerate(rule.expansion)
            if not (sym.is_term and sym.filter_out)]
    filtered = len(plan) < len(rule.expansion) or any(expand for _, expand in plan)
    name = rule.origin.name
    splice = name.startswith("_")
    method = None if splice else getattr(transformer, rule.alias or options.template_source or name, None)
    one = bool(options.expand1) and not rule.alias
    if one and len(rule.expansion) == 1 and plan == [(0, False)]:
        return _PASS_THROUGH  # `?formula: implication`: never a node, its one child stays as it is
    if not splice and (method is None or getattr(method, "visit_wrapper", None) is not None):
        return None

    if not filtered and not splice and not one:
        return method  # the children as they are: no wrapper at all (most rules)
    keep = [i for i, _ in plan]
    if splice and len(plan) == 1 and not plan[0][1]:  # `_item: task_decl`, `_args: arg`, ...
        (k,) = keep
        return lambda children: _Splice((children[k],))
    if splice and len(plan) == 2 and plan[0][1] and not plan[1][1]:  # a repetition: `xs: xs x`
        k0, k1 = keep

        def grow(children: list):
            out = children[k0]
            out.append(children[k1])  # in place, as lark does: a left-recursive repetition stays linear
            return out
        return grow
    if filtered and not any(expand for _, expand in plan) and not splice and not one:
        if len(keep) == 1:
            (k,) = keep
            return lambda children: method([children[k]])
        return lambda children: method([children[i] for i in keep])

    def reduce(children: list):
        if filtered:
            out: list = []
            for i, expand in plan:
                if not expand:
                    out.append(children[i])
                elif out:
                    out += children[i]
                else:
                    out = children[i]  # reused, as lark does: a left-recursive repetition stays linear
            children = out
        if splice:
            return children if type(children) is _Splice else _Splice(children)
        if one and len(children) == 1:
            return children[0]
        return method(children)

    return reduce


class Tables:
    __slots__ = ("lark", "actions", "start", "end", "lexers", "root", "ignore", "newline", "lexer_callbacks",
                 "dropped", "skip", "skip_regex", "shortcuts")


_TABLES: Tables | None = None


def tables(parser: Lark, transformer_type: type) -> Tables | None:
    """What `drive` runs for ``parser``, built once per parser: its LALR table with each reduce action
    as (callback, number of symbols, rule name), a lexer per parser state; None when lark's internals
    are not those this was written against (lark then parses, slower, with the same results)."""
    global _TABLES
    t = _TABLES
    if t is not None and t.lark is parser:
        return t
    try:
        from lark.parsers.lalr_analysis import Shift

        inner = parser.parser.parser.parser  # ParsingFrontend -> LALR_Parser -> _Parser
        table, conf, transformer = inner.parse_table, parser.lexer_conf, parser.options.transformer
        if (parser.options.postlex is not None or any(term.pattern.flags for term in conf.terminals)
                or not isinstance(transformer, transformer_type)
                or any(isinstance(k, str) for k in inner.callbacks)):  # terminal callbacks: none here
            return None
        reducers = {}
        for rule in inner.callbacks:
            # plain str, not lark's Token names: a Token key costs a Python __eq__ on every lookup
            reducers[rule] = (_reducer(rule, transformer), len(rule.expansion), str(rule.origin.name))
            if reducers[rule][0] is None:
                return None
        t = Tables()
        t.lark = parser
        t.actions = {state: {str(sym): (True, arg) if action is Shift else (False, *reducers[arg])
                             for sym, (action, arg) in acts.items()}
                     for state, acts in table.states.items()}
        t.start, t.end = table.start_states["start"], table.end_states["start"]
        t.shortcuts = {}
        t.ignore = frozenset(map(str, conf.ignore))
        by_name = {str(term.name): term for term in conf.terminals}
        t.newline = frozenset(n for n, term in by_name.items() if _may_hold_newline(term.pattern.to_regexp()))
        t.lexer_callbacks = {str(k): f for k, f in conf.callbacks.items()}
        kept = {str(sym.name) for rule in inner.callbacks for sym in rule.expansion if sym.is_term and not sym.filter_out}
        t.dropped = frozenset(by_name) - kept - t.ignore - set(t.lexer_callbacks)
        flags = conf.g_regex_flags
        t.skip = _skippable(by_name, t.ignore, t.lexer_callbacks, flags)
        made: dict[frozenset, _Lexer] = {}
        t.lexers = {}
        for state, acts in table.states.items():
            key = frozenset(n for n in acts if n in by_name) | t.ignore
            if key not in made:
                made[key] = _Lexer([by_name[n] for n in key], t.ignore, flags, t.skip)
            t.lexers[state] = made[key]
        t.root = _Lexer(list(conf.terminals), t.ignore, flags)
        t.skip_regex = re.compile(by_name[t.skip].pattern.to_regexp(), flags) if t.skip else None
    except (AttributeError, KeyError, TypeError, ImportError, re.error):
        return None
    _TABLES = t
    return t


def _skippable(by_name: dict, ignore: frozenset[str], callbacks: dict, flags: int) -> str:
    """The whitespace terminal, when each state's regex may skip it before the token (one match per
    token, not two): lark's WS, ignored, with no callback, and no other terminal starting with its
    characters. "" when there is none such."""
    ws = by_name.get("WS")
    if ws is None or "WS" not in ignore or "WS" in callbacks or ws.pattern.to_regexp() != "(?:[ \t\f\r\n])+":
        return ""
    others = [re.compile(term.pattern.to_regexp(), flags) for name, term in by_name.items() if name != "WS"]
    probes = [c + tail for c in " \t\f\r\n" for tail in ("", "a", "1", '"', "#", "-", " ")]
    return "" if any(r.match(p) for r in others for p in probes) else "WS"


def _may_hold_newline(regexp: str) -> bool:
    """lark's test (``_regexp_has_newline``): which terminals' line counts must be updated."""
    return "\n" in regexp or "\\n" in regexp or "\\s" in regexp or "[^" in regexp or ("(?s" in regexp and "." in regexp)


def drive(t: Tables, text: str, stop_at: int = sys.maxsize):
    """Parse ``text`` as lark's LALR parser with its contextual lexer does, and raise the errors it
    raises. The loop is lark's `ParserState.feed_token` inlined, fed by the lexer of each state. A
    token that every rule drops (``=``, ``:``, ``,``, ``*``) is pushed as None, and made a Token only
    for an error message. ``stop_at``: the state stack as it is before the first token that starts at
    or after this offset (or before the end), for `accepts`."""
    actions, lexers, shortcuts = t.actions, t.lexers, t.shortcuts
    ignore, newline, lexer_callbacks, dropped = t.ignore, t.newline, t.lexer_callbacks, t.dropped
    new_token = Token._future_new if hasattr(Token, "_future_new") else Token
    state_stack = [t.start]
    value_stack: list = []
    pos, line, line_start, n = 0, 1, 0, len(text)
    last = None  # the last token (or, for a dropped one, its arguments to Token): for the end and errors
    skip = t.skip_regex
    top = t.start  # state_stack[-1]
    while True:
        lexer = lexers[top]
        m = lexer.regex.match(text, pos)
        if m is None:
            if skip is not None and (w := skip.match(text, pos)) is not None:  # whitespace, then no token
                line += text.count("\n", pos, w.end())
                line_start = max(line_start, text.rfind("\n", pos, w.end()) + 1)
                pos = w.end()
            if pos >= stop_at:
                return state_stack
            if pos >= n:
                break
            _lex_error(t, lexer, text, pos, line, line_start, _token(last))
        kind = m.lastgroup
        start = m.start(kind)
        if start >= stop_at and kind not in ignore:
            return state_stack
        if start != pos:  # skipped whitespace
            if (breaks := text.count("\n", pos, start)):
                line += breaks
                line_start = text.rindex("\n", pos, start) + 1
            pos = start
        value, end = m.group(kind), m.end()
        col = pos - line_start + 1
        if kind in newline and "\n" in value:
            end_line, end_line_start = line + value.count("\n"), pos + value.rindex("\n") + 1
        else:
            end_line, end_line_start = line, line_start
        if kind in ignore:
            if kind in lexer_callbacks:
                lexer_callbacks[kind](new_token(kind, value, pos, line, col, end_line, end - end_line_start + 1, end))
            pos, line, line_start = end, end_line, end_line_start
            continue
        words = lexer.unless.get(kind)
        if words is not None:
            kind = words.get(value, kind)
        if kind in dropped:
            tok = None
            last = (kind, value, pos, line, col, end_line, end - end_line_start + 1, end)
        else:
            tok = last = new_token(kind, value, pos, line, col, end_line, end - end_line_start + 1, end)
            if kind in lexer_callbacks:
                tok = last = lexer_callbacks[kind](tok)
        pos, line, line_start = end, end_line, end_line_start
        while True:  # feed the token: reduce as long as the table says so, then shift it
            acts = actions[top]
            try:
                action = acts[kind]
            except KeyError:
                raise UnexpectedToken(_token(last), {s for s in acts if s.isupper()}) from None
            if action[0]:
                top = action[1]
                state_stack.append(top)
                value_stack.append(tok)
                break
            _, reduce, size, origin = action
            if reduce is _PASS_THROUGH:  # and the pass-throughs after it, at once (a formula's operand)
                key = (state_stack[-2], top, kind)
                top = shortcuts.get(key)
                if top is None:
                    top = shortcuts[key] = _pass_through(actions, key)
                state_stack[-1] = top
                continue
            if size == 1:
                state_stack.pop()
                children = [value_stack.pop()]
            elif size:
                children = value_stack[-size:]
                del state_stack[-size:]
                del value_stack[-size:]
            else:
                children = []
            value_stack.append(reduce(children))
            top = actions[state_stack[-1]][origin][1]
            state_stack.append(top)
    if stop_at <= n:
        return state_stack
    end_tok = Token.new_borrow_pos("$END", "", _token(last)) if last is not None else Token("$END", "", 0, 1, 1)
    while True:
        acts = actions[state_stack[-1]]
        try:
            _, reduce, size, origin = acts["$END"]
        except KeyError:
            raise UnexpectedToken(end_tok, {s for s in acts if s.isupper()}) from None
        if reduce is _PASS_THROUGH:
            state_stack.pop()
        else:
            if size:
                children = value_stack[-size:]
                del state_stack[-size:]
                del value_stack[-size:]
            else:
                children = []
            value_stack.append(reduce(children))
        state_stack.append(actions[state_stack[-1]][origin][1])
        if state_stack[-1] == t.end:
            return value_stack[-1]


def accepts(t: Tables, stack: list[int]) -> set[str]:
    """The terminals the parser with state ``stack`` (`drive`'s, with ``stop_at``) would shift next,
    after the reductions each calls for: what may really come there. The table's own actions for the
    state an error is found in are fewer (the reductions made for the wrong token have already moved
    the parser, as after an unclosed ``(``: only ``)`` or ``<->`` would be listed) or more (a
    terminal that reduces, then fails)."""
    out = set()
    for terminal in {k for acts in t.actions.values() for k in acts if k.isupper()}:
        states = list(stack)
        while (action := t.actions[states[-1]].get(terminal)) is not None:
            if action[0]:
                out.add(terminal)
                break
            _, _, size, origin = action
            if size:
                del states[-size:]
            states.append(t.actions[states[-1]][origin][1])
    return out


def _pass_through(actions: dict, key: tuple) -> int:
    """The state a run of pass-through reductions on lookahead ``kind`` ends in, from ``top`` above
    ``below``: each pops ``top`` and goes from ``below``, so the run depends on these three only
    (memoised by `drive`: a formula's every operand takes 4 of them)."""
    below, top, kind = key
    while True:
        action = actions[top].get(kind)
        if action is None or action[0] or action[1] is not _PASS_THROUGH:
            return top
        top = actions[below][action[3]][1]


def _token(last) -> Token | None:
    """`drive`'s ``last`` as a Token."""
    return Token(*last) if isinstance(last, tuple) else last


def _lex_error(t: Tables, lexer: _Lexer, text: str, pos: int, line: int, line_start: int, last: Token | None):
    """No terminal of this state matches at ``pos``. Like lark's contextual lexer: when one of the
    grammar's terminals does (it is just not expected here), an UnexpectedToken for it, with this
    state's terminals as expected; otherwise UnexpectedCharacters."""
    col = pos - line_start + 1
    m = t.root.regex.match(text, pos)
    if m is not None:
        kind, value = m.lastgroup, m.group()
        kind = t.root.unless.get(kind, {}).get(value, kind)
        tok = Token(kind, value, pos, line, col, line, col + len(value), m.end())
        raise UnexpectedToken(tok, lexer.allowed, token_history=last and [last])
    raise UnexpectedCharacters(text, pos, line, col, allowed=lexer.allowed, token_history=last and [last])
