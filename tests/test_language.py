"""Parsing, precedence, lowering and the truth-table logic, on hand-checked examples."""

import itertools

import networkx as nx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import program_of
from kprlang import ast, compile_text, logic
from kprlang.lower import to_graph, to_text
from kprlang.parser import SourceError, parse_text

HEAD = 'env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\n'


def _expr(text: str) -> ast.Formula:
    return parse_text(f"rules h {{ f: {text} }}").decls[0].formulas[0].expr


def _shape(e) -> object:
    return e.name if isinstance(e, ast.Var) else (e.op, *map(_shape, e.args))


@pytest.mark.parametrize(
    "text, shape",
    [
        ("a -> b -> c", ("implies", "a", ("implies", "b", "c"))),  # right-associative
        ("a <-> b <-> c", ("iff", ("iff", "a", "b"), "c")),
        ("a | b & c", ("or", "a", ("and", "b", "c"))),  # & binds tighter than |
        ("!a & b", ("and", ("not", "a"), "b")),
        ("a & (b & c) & d", ("and", "a", "b", "c", "d")),  # n-ary flattening
        ("(a | b) | (c | d)", ("or", "a", "b", "c", "d")),
        ("a -> b <-> c", ("iff", ("implies", "a", "b"), "c")),  # <-> is loosest
        ("!!a", ("not", ("not", "a"))),
    ],
)
def test_precedence_and_associativity(text, shape):
    assert _shape(_expr(text)) == shape


@pytest.mark.parametrize("text", ["a -> b -> c", "(a -> b) -> c", "a <-> (b <-> c)", "!(a & b) | c",
                                  "TM -> (T2 | T3 | T4) & (T6 | T7 | T8)", "a & !(b -> c)"])
def test_to_text_round_trips(text):
    e = _expr(text)
    assert _shape(_expr(to_text(e))) == _shape(e)


def test_graph_of_tm_implies_t1_and_not_t2():
    g = to_graph(_expr("TM -> T1 & !T2"))
    nodes = [(d["kind"], d["name"]) for _, d in sorted(g.nodes(data=True))]
    assert nodes == [("op", "implies"), ("task", "TM"), ("op", "and"), ("task", "T1"), ("op", "not"),
                     ("task", "T2"), ("state", "state")]
    tree = {(0, 1), (0, 2), (2, 3), (2, 4), (4, 5)}
    assert set(g.edges()) == tree | {(v, 6) for v in range(6)}
    assert nx.number_of_nodes(to_graph(_expr("TM -> T1"), state_node=False)) == 3


def test_repeated_task_gets_one_leaf_per_occurrence():
    e = _expr("TM -> T1 | (T1 & T2)")
    tasks = 'task T1 "a" { reward = reach(shape=star) }\ntask T2 "b" { reward = reach(shape=star) }\n'
    (formula,) = program_of(HEAD + tasks + "rules h { r1: TM -> T1 | (T1 & T2) }").rule_sets["h"].formulas
    assert formula.tasks == ("TM", "T1", "T2")  # distinct, in order of first appearance
    assert [d["name"] for _, d in to_graph(e).nodes(data=True)].count("T1") == 2


def test_reward_terms_and_signs():
    p = program_of(HEAD + 'task T1 "x" { reward = -2.5 * reach(color=blue) + reach(shape=star) - 1 }\n'
                     'rules h { r: TM -> T1 }')
    terms = [(t.coef, t.event and t.event.args) for t in p.tasks["T1"].reward.terms]
    assert terms == [(-2.5, {"color": "blue"}), (1.0, {"shape": "star"}), (-1.0, None)]


def test_settings_defaults_and_overrides():
    p = program_of(HEAD + 'rules h { r: TM }\nexperiment { eps = 0.02, attacks = [pgd], episodes = 7 }')
    assert p.experiment.eps == 0.02 and p.experiment.attacks == ("pgd",) and p.experiment.episodes == 7
    assert p.experiment.eps_sweep == (0.005, 0.01, 0.02, 0.05) and p.experiment.levels == ("h",)
    assert p.main.policy.learner == "dqn"  # the env's default learner


def test_policy_sources(tmp_path):
    (tmp_path / "t1.pt").write_bytes(b"")
    text = HEAD + ('task T1 "x" { policy = checkpoint("t1.pt") }\n'
                   'task T2 "y" { policy = rule("pkg.mod:fn") }\n'
                   'task T3 "z" { reward = reach(letter=T) policy = train(dqn, steps=500, lr=0.001) }\n'
                   'rules h { r: TM -> T1 & T2 & T3 }')
    p = program_of(text, str(tmp_path / "f.kpr"))
    assert p.tasks["T1"].policy.path == (tmp_path / "t1.pt").resolve()
    assert (p.tasks["T2"].policy.module, p.tasks["T2"].policy.function) == ("pkg.mod", "fn")
    assert p.tasks["T3"].policy.options == {"steps": 500, "lr": 0.001}


def test_syntax_error_is_positioned():
    with pytest.raises(SourceError) as e:
        parse_text("env goalgrid\nmain TM { }", "f.kpr")
    d = e.value.diagnostic
    assert (d.code, d.span.line, d.span.col) == ("E001", 2, 9)
    assert "quoted string" in d.message


# ---- truth tables against brute force -------------------------------------------------------------

VARS = ("a", "b", "c", "d")
formulas = st.recursive(
    st.sampled_from(VARS),
    lambda sub: st.one_of(
        sub.map(lambda x: f"!{x}"),
        st.tuples(sub, st.sampled_from(["&", "|", "->", "<->"]), sub).map(lambda t: f"({t[0]} {t[1]} {t[2]})"),
    ),
    max_leaves=8,
)


def _brute(e, env) -> bool:
    if isinstance(e, ast.Var):
        return env[e.name]
    v = [_brute(a, env) for a in e.args]
    return {"not": lambda: not v[0], "and": lambda: all(v), "or": lambda: any(v),
            "implies": lambda: (not v[0]) or v[1], "iff": lambda: v[0] == v[1]}[e.op]()


@settings(max_examples=200, deadline=None)
@given(formulas)
def test_truth_table_matches_brute_force(text):
    e = _expr(text)
    t = logic.table(e, VARS)
    for row, values in enumerate(itertools.product([False, True], repeat=len(VARS))):
        env = dict(zip(VARS, reversed(values)))  # bit i of the row is variable i
        assert bool(t >> row & 1) == _brute(e, env)


_LINTED = HEAD + "".join(f'task {v} "x" {{ reward = reach(shape=star) }}\n' for v in VARS)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), formulas), min_size=1, max_size=7))
def test_logic_lints_read_the_same_from_shared_tables_as_from_each_formulas_own(drawn):
    """`lints.rule_set_logic` makes a rule set's tables once over all its tasks when W204 can afford
    them; every diagnostic (E111, W202, W203, W204, and W201 beside them) is the one that tables over
    each formula's own tasks give. ``True``: the formula is written `TM -> ...`."""
    from kprlang import lints

    body = "\n".join(f"  f{i}: {'TM -> ' if under else ''}{text}" for i, (under, text) in enumerate(drawn))
    text = _LINTED + f"rules h {{\n{body}\n}}\n"

    def diagnostics():
        return [(d.code, d.span.line, d.message) for d in compile_text(text).diagnostics]

    shared = diagnostics()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lints, "shared_variables", lambda formulas: None)
        assert diagnostics() == shared


def test_variable_columns_are_the_rows_where_the_variable_is_true():
    """`logic._column` (bytes repeated) against the definition, row by row, for every variable of up
    to 11: bit r is set exactly when bit i of r is, and no bit past the 2^k rows."""
    for k in range(12):
        for i in range(k):
            assert logic._column(i, k) == sum(1 << r for r in range(1 << k) if r >> i & 1), (i, k)


# ---- reentrancy: no per-parse state is shared between calls ------------------------------------------


def _spans(node):
    """Every Span inside an AST node (dataclasses all the way down)."""
    import dataclasses

    if isinstance(node, ast.Span):
        yield node
    elif isinstance(node, tuple):
        for item in node:
            yield from _spans(item)
    elif dataclasses.is_dataclass(node):
        for f in dataclasses.fields(node):
            yield from _spans(getattr(node, f.name))


def _threaded_source(tag: str, n: int) -> str:
    """A file whose warnings depend on ``tag``: W205 for its unused task, W204 for each repeat."""
    lines = [HEAD.rstrip("\n"), f'task {tag} "unused {tag}" {{ reward = reach(letter=T) }}  # {tag}',
             'task T1 "a" { reward = reach(shape=star) }', "rules h {", "  r0: TM -> T1 & T1"]
    lines += [f"  r{i}: TM -> T1" for i in range(1, n)]
    return "\n".join(lines + ["}", ""])


def test_threads_compiling_different_files_get_their_own_diagnostics_and_paths():
    import sys
    import threading

    jobs = {"a.kpr": _threaded_source("TA", 300), "b.kpr": _threaded_source("TB", 450)}
    expected = {}
    for path, text in jobs.items():
        r = compile_text(text, path)
        expected[path] = [(d.code, d.span.file, d.span.line, d.span.col, d.message) for d in r.diagnostics]
        assert {d.span.file for d in r.diagnostics} == {path}
    assert expected["a.kpr"][0][:4] == ("W205", "a.kpr", 3, 6) and len(expected["a.kpr"]) == 1 + 299
    assert expected["b.kpr"][0][:4] == ("W205", "b.kpr", 3, 6) and len(expected["b.kpr"]) == 1 + 449

    barrier = threading.Barrier(len(jobs))
    failures: list[str] = []

    def work(path: str, text: str) -> None:
        try:
            barrier.wait()
            for _ in range(4):
                r = compile_text(text, path)
                got = [(d.code, d.span.file, d.span.line, d.span.col, d.message) for d in r.diagnostics]
                if got != expected[path]:
                    failures.append(f"{path}: diagnostics differ")
                file = parse_text(text, path)
                if {s.file for s in _spans(file)} != {path} or file.path != path:
                    failures.append(f"{path}: a span names another file")
                if [c.text for c in file.comments] != [f"# T{path[0].upper()}"]:
                    failures.append(f"{path}: comments {[c.text for c in file.comments]}")
        except Exception as e:  # reported by the assert below
            failures.append(f"{path}: {e!r}")

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # switch threads often, so the two parses interleave
    try:
        threads = [threading.Thread(target=work, args=job) for job in jobs.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert failures == []


def test_compile_text_holds_off_full_collections_for_a_large_input_only_and_restores_the_thresholds(monkeypatch):
    import gc

    from kprlang import compiler

    seen: list[tuple[tuple[int, int, int], bool]] = []
    real = compiler.check
    def check(file):
        seen.append((gc.get_threshold(), gc.isenabled()))
        return real(file)

    monkeypatch.setattr(compiler, "check", check)
    small = HEAD + 'task T1 "a" { reward = reach(shape=star) }\nrules h { r1: TM -> T1 }\n'
    text = small + ("# " + "x" * 77 + "\n") * (compiler.PAUSE_COLLECTOR_ABOVE // 80 + 1)
    assert len(small) <= compiler.PAUSE_COLLECTOR_ABOVE < len(text)
    before = gc.get_threshold()
    assert compile_text(small).program is not None and seen == [(before, True)]  # left alone
    seen.clear()
    assert compile_text(text).program is not None and gc.get_threshold() == before
    gc.disable()
    try:
        assert compile_text(text).program is not None and not gc.isenabled()  # a collector that was off stays off
    finally:
        gc.enable()
    assert seen == [((*before[:2], compiler._NO_FULL_PASS), True), ((*before[:2], compiler._NO_FULL_PASS), False)]
    monkeypatch.setattr(compiler, "check", lambda file: 1 / 0)
    with pytest.raises(ZeroDivisionError):  # restored when the front end raises too
        compile_text(text)
    assert gc.get_threshold() == before and gc.isenabled()


def test_a_parse_inside_a_parse_keeps_both_files_apart(monkeypatch):
    """A parse started while another is running (here from the lexer's comment callback) has its
    own state, and the outer parse resumes with its own file name and comments."""
    from kprlang import parser

    inner: list[ast.File] = []
    real = parser._on_comment

    def nested(tok):
        if str(tok) == "# outer" and not inner:
            inner.append(parse_text("rules r { f: a }  # inner", "inner.kpr"))
        return real(tok)

    monkeypatch.setattr(parser, "_on_comment", nested)
    lark = parser._lark()
    monkeypatch.setattr(parser, "_LARK", None)  # a parser whose callback is the nested one
    try:
        outer = parse_text("# outer\nrules h { g: b & c }", "outer.kpr")
    finally:
        monkeypatch.setattr(parser, "_LARK", lark)
    assert {s.file for s in _spans(outer)} == {"outer.kpr"} and [c.text for c in outer.comments] == ["# outer"]
    assert {s.file for s in _spans(inner[0])} == {"inner.kpr"} and [c.text for c in inner[0].comments] == ["# inner"]


# ---- hostile inputs (issue 8): escapes, numbers, the end of the file, depth and size ---------------


def _diag(text: str):
    (d,) = [d for d in compile_text(text, "t.kpr").diagnostics if d.code == "E001"]
    return d


def test_escapes_keep_non_ascii_text():
    file = parse_text('task T "café\\t\\u00e9\\N{BULLET}\\x41\\101\\\\\\"" { policy = rule("a:b") }', "t.kpr")
    assert file.decls[0].description == 'café\té•AA\\"'


@pytest.mark.parametrize("escape, col, message", [
    ("\\x", 15, "incomplete escape '\\x' in a string: \\x takes 2 hex digits"),
    ("ab\\q", 17, "unknown escape '\\q' in a string"),
    ("\\u12", 15, "incomplete escape '\\u' in a string: \\u takes 4 hex digits"),
    ("\\ud800", 15, "'\\ud800' is a surrogate, not a character"),
    ("\\U00110000", 15, "'\\U00110000' is beyond the last Unicode character (\\U0010ffff)"),
    ("\\N{NOPE}", 15, "unknown character name in '\\N{NOPE}'"),
])
def test_a_bad_escape_is_an_e001_at_the_escape(escape, col, message):
    d = _diag(f'env goalgrid "{escape}"')
    assert (d.span.line, d.span.col, d.message) == (1, col, message)
    assert d.span.end_col > d.span.col


def test_a_number_too_long_or_too_large_is_an_e001():
    d = _diag(HEAD + "experiment { episodes = " + "9" * 5000 + " }")
    assert (d.span.line, d.span.col, d.span.end_col) == (3, 25, 5025)
    assert d.message == "number too long: 5000 characters (at most 100)"
    d = _diag(HEAD + 'task T1 "a" { reward = 1e999 * reach(shape=star) }')
    assert d.message.startswith("number too large: 1e999")
    p = compile_text(HEAD + "rules h { r: TM }\nexperiment { seed = " + "9" * 30 + " }", "t.kpr")
    (d,) = p.diagnostics  # 30 digits: a number, out of range
    assert d.code == "E107" and d.message.startswith(f"'seed' = {'9' * 30} is outside [0, ")


@pytest.mark.parametrize("tail", ["", "\n", "\n\n# a comment\n", "\f", " # c\u2028\n", "# x\x85 y\n"])
def test_end_of_file_is_a_point_after_the_last_token(tail):
    text = HEAD + 'task T1 "a" { reward = 10 * reach(shape=star) - 1' + tail
    d = _diag(text)
    assert (d.span.line, d.span.col, d.span.end_line, d.span.end_col) == (3, 50, 3, 50)
    assert text.split("\n")[2][49:] == tail.split("\n")[0] and d.message.startswith("unexpected end of file")


def _recursive_graph(e, nodes, edges):
    """The recursive walk `to_graph` replaced: its node and edge order is the reference."""
    node = len(nodes)
    nodes.append(e.name if isinstance(e, ast.Var) else e.op)
    for a in () if isinstance(e, ast.Var) else e.args:
        edges.append((node, _recursive_graph(a, nodes, edges)))
    return node


@settings(max_examples=200, deadline=None)
@given(formulas)
def test_iterative_graph_has_the_recursive_order(text):
    e = _expr(text)
    nodes, edges = [], []
    _recursive_graph(e, nodes, edges)
    g = to_graph(e, state_node=False)
    assert [d["name"] for _, d in g.nodes(data=True)] == nodes
    reference = nx.Graph()  # built through networkx's API (to_graph fills its dicts directly)
    reference.add_nodes_from(range(len(nodes)))
    reference.add_edges_from(edges)
    assert list(g.edges()) == list(reference.edges())
    s = len(nodes)
    reference.add_edges_from((v, s) for v in range(s))
    with_state = to_graph(e)
    assert list(with_state.edges()) == list(reference.edges()) and with_state.adj == reference.adj
    assert dict(with_state.nodes(data=True))[s] == {"kind": "state", "name": "state"}


@pytest.mark.parametrize("body, shape", [
    ("!" * 10000 + "T1", None),
    (" -> ".join(["T1"] * 10000), None),
    (" <-> ".join(["T1"] * 10000), None),
    ("(" * 10000 + "T1" + " & T1)" * 10000, ("and", 10001)),
    ("T1 | (" * 10000 + "T1" + ")" * 10000, ("or", 10001)),
])
@pytest.mark.slow
def test_deep_formulas_are_walked_without_recursion(body, shape):
    result = compile_text(HEAD + f'task T1 "a" {{ reward = reach(shape=star) }}\nrules h {{ r1: TM -> {body} }}', "t.kpr")
    assert not result.errors, result.errors
    (f,) = result.program.rule_sets["h"].formulas
    assert f.tasks == ("TM", "T1") and f.graph.number_of_nodes() > 10000
    e = _expr(f"TM -> {body}")
    assert _shape_top(_expr(to_text(e))) == _shape_top(e)
    if shape:
        assert (e.args[1].op, len(e.args[1].args)) == shape


def _shape_top(e):
    """The operators along the right spine (deep formulas cannot be compared recursively)."""
    out = []
    while not isinstance(e, ast.Var):
        out.append((e.op, len(e.args)))
        e = e.args[-1]
    return out


def test_the_logic_lints_stay_within_their_budget(monkeypatch):
    from kprlang import lints

    names = [f"T{i}" for i in range(12)]
    tasks = "".join(f'task {n} "x" {{ reward = reach(shape=star) }}\n' for n in names)
    big = " & ".join(names * 50) + " & !T0"  # a contradiction under the main task, over 13 tasks
    text = HEAD + tasks + f"rules h {{ r1: TM -> {big} }}"
    assert [d.code for d in compile_text(text).diagnostics] == ["E111"]
    monkeypatch.setattr(lints, "FORMULA_BUDGET", 600 << 13)  # below its cost: not linted
    assert [d.code for d in compile_text(text).diagnostics] == []


def test_many_undefined_tasks_among_many_declared_stay_linear():
    n = 3000
    tasks = "".join(f'task A{i} "x" {{ reward = reach(shape=star) }}\n' for i in range(n))
    refs = " & ".join(f"A{i}x" for i in range(n))
    diags = compile_text(HEAD + tasks + f"rules h {{ r1: TM -> {refs} }}").diagnostics
    hints = [d.hint for d in diags if d.code == "E102"]
    assert len(hints) == n and hints[0] == "did you mean 'A0'?"
    assert hints[-1].startswith("declared tasks: A0, A1, A10,")  # past the suggestion budget: a listing


def test_long_source_lines_are_shown_as_a_window():
    from kprlang.diagnostics import render_text

    text = HEAD + 'task T1 "a" { reward = reach(shape=star) }\nrules h { r1: TM -> ' + " & ".join(["T1"] * 200) + " & T9 }"
    (d,) = [d for d in compile_text(text, "t.kpr").diagnostics if d.code == "E102"]
    shown = render_text(d, text).split("\n")
    assert len(shown[2]) < 200 and shown[2].startswith("4 | ...") and "T9" in shown[2]
    assert shown[3].index("^") == shown[2].index("T9")


def test_formulas_past_the_node_limit_stop_the_parse_with_e005(monkeypatch):
    from kprlang import parser

    monkeypatch.setattr(parser, "MAX_FORMULA_NODES", 10)
    text = HEAD + "rules r {\n  f: TM -> T1 & !T2 <-> T3\n  g: TM & T1 & T2 & T4\n}\n"  # f: 7 nodes (& is n-ary, not counted), g: T4 is the 11th
    for fast in (True, False):
        with pytest.raises(SourceError) as e:
            parser._parse(text, "t.kpr", fast=fast)
        d = e.value.diagnostic
        assert (d.code, d.span.line, d.span.col, d.span.end_col) == ("E005", 5, 21, 23)
        assert d.message == "the formulas hold more than 10 tasks and operators (the limit)"
    monkeypatch.setattr(parser, "MAX_FORMULA_NODES", 11)
    assert parser.parse_text(text).decls[-1].formulas[1].expr.args[-1].name == "T4"


def test_declarations_past_the_limit_stop_the_parse_with_e006(monkeypatch):
    from kprlang import parser

    monkeypatch.setattr(parser, "MAX_DECLARATIONS", 3)
    text = HEAD + 'rules r { f: TM -> T1 }\nexperiment { eps = 0.1 }\n'  # HEAD: env and main
    for fast in (True, False):
        with pytest.raises(SourceError) as e:
            parser._parse(text, "t.kpr", fast=fast)
        d = e.value.diagnostic
        assert (d.code, d.span.line, d.span.col, d.span.end_col) == ("E006", 4, 1, 2)
        assert d.message == "the file holds more than 3 declarations (the limit)"
    monkeypatch.setattr(parser, "MAX_DECLARATIONS", 4)
    assert len(parser.parse_text(text).decls) == 4
