"""`kprc fmt`: the layout of every construct (input -> output pairs), comments, idempotence, the
program kept, `--check`/`--diff`, and the refusal to write a file the formatter would change more
than the layout of."""

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT
from kprlang import compile_text, fmt
from kprlang.cli import main
from kprlang.fmt import FormatError, format_text
from kprlang.parser import SourceError, parse_text
from test_fuzz import KNOWLEDGE, TOKENS, _mutate

FORMATTED = sorted(str(p) for p in (*(ROOT / "knowledge").glob("*.kpr"), ROOT / "examples" / "cartpole" / "cartpole.kpr"))

# Each construct as written carelessly, and as `kprc fmt` writes it.
PAIRS = {
    "env_settings": (
        'env   goalgrid  "kpr/GoalGrid-v0"{size=7,max_steps=30,}\n',
        """\
env goalgrid "kpr/GoalGrid-v0" { size = 7, max_steps = 30 }
"""),
    "env_bare": (
        '\n'
        '\n'
        'env  goalgrid\n'
        '\n'
        '\n',
        """\
env goalgrid
"""),
    "env_long": (
        'env riverraid "ALE/Riverraid-v5" { frame_skip = 4, frame_stack = 4, screen_size = 84, repeat_action_probability = 0.25 }\n',
        """\
env riverraid "ALE/Riverraid-v5" {
    frame_skip = 4
    frame_stack = 4
    screen_size = 84
    repeat_action_probability = 0.25
}
"""),
    "env_declared": (
        'env cartpole { entry = "cartpole_events:EventCartPole", actions = [push_left,push_right], observation = vector, eps = 0.05\n'
        'event pole_upright "upright", event cart_in(zone = [center, left, right,]) "where", event speed(n : int, zone: str ,) : value\n'
        '}\n',
        """\
env cartpole {
    entry = "cartpole_events:EventCartPole"
    actions = [push_left, push_right]
    observation = vector
    eps = 0.05
    event pole_upright "upright"
    event cart_in(zone=[center, left, right]) "where"
    event speed(n: int, zone: str): value
}
"""),
    "task_bodies": (
        'main TM "m" { reward = 10 * reach(color=orange) - 1  policy = train(dqn) }\n'
        'task T1 "a"{reward=reach(shape=star)}\n'
        'task T2 "b" {}\n'
        'task T3 "c"\n',
        """\
main TM "m" {
    reward = 10 * reach(color=orange) - 1
    policy = train(dqn)
}
task T1 "a" { reward = reach(shape=star) }
task T2 "b" {}
task T3 "c"
"""),
    "task_alignment": (
        'task T1 "shoot enemy tankers" { reward = points(30) }\n'
        'task T2 "shoot enemy helicopters" { reward = points(60) }\n'
        'task T10 "get fuel" { reward = refuel }\n'
        'task T6 "avoid colliding with the riverbank or enemy craft" { reward = 0.01 - life_lost }\n'
        'task T7 "stay" { policy = rule("mypkg.rules:stay") }\n'
        '\n'
        'task LONGER "a new run after the blank line" { reward = score }\n',
        """\
task T1  "shoot enemy tankers"     { reward = points(30) }
task T2  "shoot enemy helicopters" { reward = points(60) }
task T10 "get fuel"                { reward = refuel }
task T6  "avoid colliding with the riverbank or enemy craft" { reward = 0.01 - life_lost }
task T7  "stay" { policy = rule("mypkg.rules:stay") }

task LONGER "a new run after the blank line" { reward = score }
"""),
    "reward_wrap": (
        'main TM "m" {\n'
        '  reward = 10 * pickup(item=food, place=stall) + 10 * putdown(item=food, place=table) + 10 * pickup(item=tray, place=table) + 20 * complete - 5 * invalid - 0.1\n'
        '  policy = train(dqn, init = bc)\n'
        '}\n'
        'task T9 "negative first" { reward = - 10 * reach(color=orange, shape=star, letter=T) - 10 * reach(color=blue) - 1 }\n',
        """\
main TM "m" {
    reward = 10 * pickup(item=food, place=stall) + 10 * putdown(item=food, place=table)
           + 10 * pickup(item=tray, place=table) + 20 * complete - 5 * invalid - 0.1
    policy = train(dqn, init=bc)
}
task T9 "negative first" {
    reward = -10 * reach(color=orange, shape=star, letter=T) - 10 * reach(color=blue) - 1
}
"""),
    "call_wrap": (
        'task T4 "a CleanRL state dict" { policy = checkpoint("policies/a_rather_long_directory_name/agent.cleanrl_model", arch = nature_cnn) }\n',
        """\
task T4 "a CleanRL state dict" {
    policy = checkpoint(
        "policies/a_rather_long_directory_name/agent.cleanrl_model",
        arch=nature_cnn,
    )
}
"""),
    "rules": (
        'rules high {\n'
        'r1: TM->T1&T5\n'
        '  r10 : TM -> (T2|T3|T4) & (T6 | T7 | T8)\n'
        '  long_label: TM -> !T17 & ! ( T9 | T10 )\n'
        '  r2: ((TM)) <-> T1 -> T2 -> T3\n'
        '}\n'
        'rules empty { }\n',
        """\
rules high {
    r1:         TM -> T1 & T5
    r10:        TM -> (T2 | T3 | T4) & (T6 | T7 | T8)
    long_label: TM -> !T17 & !(T9 | T10)
    r2:         ((TM)) <-> T1 -> T2 -> T3
}
rules empty {}
"""),
    "formula_wrap": (
        'rules big {\n'
        '  r1: TM -> T1 & T2 & T3 & T4 & T5 & T6 & T7 & T8 & T9 & T10 & T11 & T12 & T13 & T14 & T15 & T16 & T17 & T18 & T19 & T20 & T21 & T22 & T23 & T24 & T25 & T26 & T27 & T28 & T29 & T30\n'
        '  r2: TM -> (Task1 | Task2 | Task3 | Task4 | Task5 | Task6 | Task7 | Task8 | Task9 | Task10) & !(Task11 & Task12 & Task13 & Task14 & Task15)\n'
        '}\n',
        """\
rules big {
    r1: TM
        -> T1 & T2 & T3 & T4 & T5 & T6 & T7 & T8 & T9 & T10 & T11 & T12 & T13 & T14 & T15 & T16
           & T17 & T18 & T19 & T20 & T21 & T22 & T23 & T24 & T25 & T26 & T27 & T28 & T29 & T30
    r2: TM
        -> (Task1 | Task2 | Task3 | Task4 | Task5 | Task6 | Task7 | Task8 | Task9 | Task10)
           & !(Task11 & Task12 & Task13 & Task14 & Task15)
}
"""),
    "levels": (
        'rules low = high [ r1 , r9 , ]\n'
        'rules some = sample( high , formulas = 2, tasks = 4, draws = 5, seed = 0 )\n'
        'rules all = high[a_rather_long_formula_name_1, a_rather_long_formula_name_2, a_rather_long_formula_name_3]\n',
        """\
rules low = high[r1, r9]
rules some = sample(high, formulas=2, tasks=4, draws=5, seed=0)
rules all = high[
    a_rather_long_formula_name_1,
    a_rather_long_formula_name_2,
    a_rather_long_formula_name_3,
]
"""),
    "experiment": (
        'experiment { eps = 0.010, attacks = [ fgsm , pgd ], lr = .5, steps = 1e3, shift = - 2 }\n'
        'experiment {\n'
        '\n'
        '  levels = [low, moderate, high]\n'
        '  eps_sweep = [0.005, 0.01, 0.02, 0.05]\n'
        '\n'
        '\n'
        '  methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]\n'
        '\n'
        '}\n',
        """\
experiment { eps = 0.010, attacks = [fgsm, pgd], lr = .5, steps = 1e3, shift = -2 }
experiment {
    levels = [low, moderate, high]
    eps_sweep = [0.005, 0.01, 0.02, 0.05]

    methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]
}
"""),
    "comments": (
        '# A header comment.\n'
        '\n'
        '# Its second paragraph, kept apart.\n'
        'env goalgrid   # the gridworld\n'
        '\n'
        '# about TM\n'
        'main TM "m" {   # the main task\n'
        '    reward = 10 * reach(color=orange)  # found it\n'
        '           - 1                         # every step\n'
        '    # the policy:\n'
        '    policy = train(dqn)\n'
        '    # nothing after this\n'
        '}\n'
        'experiment { eps = 0.02,    # half the return\n'
        '             episodes = 500 }\n'
        '# the end\n',
        """\
# A header comment.

# Its second paragraph, kept apart.
env goalgrid  # the gridworld

# about TM
main TM "m" {  # the main task
    reward = 10 * reach(color=orange)  # found it
           - 1  # every step
    # the policy:
    policy = train(dqn)
    # nothing after this
}
experiment {
    eps = 0.02  # half the return
    episodes = 500
}
# the end
"""),
    "comment_continuation": (
        'env cartpole {\n'
        '    entry = "cartpole_events:EventCartPole"   # next to this file\n'
        '    eps = 0.05                                 # in [0, 1] units,\n'
        '                                               # not raw ones\n'
        '    # a comment of its own\n'
        '    attacks = [fgsm, # the fast one\n'
        '               pgd]\n'
        '}\n',
        """\
env cartpole {
    entry = "cartpole_events:EventCartPole"  # next to this file
    eps = 0.05  # in [0, 1] units,
                # not raw ones
    # a comment of its own
    attacks = [
        fgsm,  # the fast one
        pgd,
    ]
}
"""),
    "comments_in_formulas": (
        'rules h {\n'
        '    r1: TM -> (T1   # first\n'
        '       & T2) | !T3\n'
        '    r2: TM ->\n'
        '        # why T4\n'
        '        T4\n'
        '}\n',
        """\
rules h {
    r1: TM -> (T1  # first
               & T2) | !T3
    r2: TM ->
        # why T4
        T4
}
"""),
    "noqa": (
        '# kprc: allow W205\n'
        'rules h {\n'
        '  r1:  TM -> T1 & T2\n'
        '  r2: TM ->  T1    # noqa: W204\n'
        '}\n'
        'task T "a task whose one line is long, and silenced" { reward = 10 * reach(color=pink, shape=star, letter=T) }  # noqa: W206\n',
        """\
# kprc: allow W205
rules h {
    r1: TM -> T1 & T2
    r2: TM -> T1  # noqa: W204
}
task T "a task whose one line is long, and silenced" { reward = 10 * reach(color=pink, shape=star, letter=T) }  # noqa: W206
"""),
}


@pytest.mark.parametrize("name", list(PAIRS))
def test_layout(name):
    source, expected = PAIRS[name]
    assert format_text(source, f"{name}.kpr") == expected
    assert format_text(expected, f"{name}.kpr") == expected  # idempotent
    assert _tree(expected) == _tree(source) and _comments(expected) == _comments(source)


def _strip(x):
    """A syntax tree without its spans (recursive: the inputs here are small)."""
    if isinstance(x, tuple):
        return tuple(_strip(v) for v in x)
    if dataclasses.is_dataclass(x):
        return (type(x).__name__, *(_strip(getattr(x, f.name)) for f in dataclasses.fields(x)
                                     if f.name not in ("span", "comments", "path")))
    return x


def _tree(text: str):
    return _strip(parse_text(text, "t.kpr"))


def _comments(text: str) -> list[tuple[str, bool]]:
    return [(c.text.rstrip(), c.own_line) for c in parse_text(text, "t.kpr").comments]


def test_lines_fit_the_width_unless_a_noqa_keeps_them_whole():
    for name, (_, out) in PAIRS.items():
        for line in out.splitlines():
            assert len(line) <= fmt.WIDTH or line.endswith("# noqa: W206"), (name, line)


def test_parentheses_are_kept_and_never_added():
    text = "rules h {\n    r1: (TM -> T1) -> T2\n    r2: TM -> (T1 -> T2)\n    r3: TM & (T1 | T2) & ((T3))\n}\n"
    assert format_text(text) == text
    assert format_text("rules h { r1: TM -> T1 -> T2 | T3 & !T4 <-> T5 }") == (
        "rules h {\n    r1: TM -> T1 -> T2 | T3 & !T4 <-> T5\n}\n")


def test_suppressions_keep_working():
    """The formatted file gives the same diagnostics: `# noqa` silences what it silenced, on its line,
    and `# kprc: allow` stays a line of its own."""
    head = 'env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\n'
    text = head + PAIRS["noqa"][0] + 'task T1 "a" { reward = 1 }\ntask T2 "b" { reward = reach(shape=star) }\n'
    before = compile_text(text, "t.kpr")
    after = compile_text(format_text(text, "t.kpr"), "t.kpr")
    assert [(d.code, d.message) for d in after.diagnostics] == [(d.code, d.message) for d in before.diagnostics]
    assert {d.code for d in before.diagnostics} == {"W207"}  # W204, W205, W206 silenced, before and after


def test_a_noqa_whose_line_would_change_is_refused():
    text = 'task T "x" { reward = 10 * reach(color=orange)  # noqa: W206\n  - 1 }\n'
    with pytest.raises(FormatError) as e:
        format_text(text, "t.kpr")
    assert (e.value.span.line, e.value.span.col) == (1, 49) and "noqa" in e.value.message
    assert str(e.value).startswith("t.kpr:1:49: the layout would move code onto or off the line")


def test_syntax_errors_raise_the_parsers_diagnostic():
    with pytest.raises(SourceError) as e:
        format_text('env g\ntask T "x" {', "bad.kpr")
    assert e.value.diagnostic.code == "E001" and e.value.diagnostic.span.line == 2


def test_deep_formulas_are_formatted_without_recursion():
    deep = "rules h { r1: TM -> " + "(" * 1500 + "T1" + " & T1)" * 1500 + " }"
    out = format_text(deep)
    assert format_text(out) == out and out.count("(") == 1500
    chain = "rules h { r1: " + " -> ".join(["TM"] * 1500) + " }"
    assert format_text(format_text(chain)) == format_text(chain)


# ---- the command -------------------------------------------------------------------------------

def test_the_committed_kpr_files_are_formatted(capsys):
    assert main(["fmt", "--check", *FORMATTED]) == 0
    assert capsys.readouterr().out == ""


def test_check_diff_and_in_place(tmp_path, capsys):
    messy = tmp_path / "messy.kpr"
    messy.write_text(PAIRS["rules"][0])
    neat = tmp_path / "neat.kpr"
    neat.write_text(PAIRS["rules"][1])
    assert main(["fmt", "--check", str(messy), str(neat)]) == 1
    out, err = capsys.readouterr()
    assert out == f"would reformat {messy}\n" and "1 file would be reformatted, 1 already formatted" in err
    assert main(["fmt", "--diff", str(messy)]) == 1
    out = capsys.readouterr().out
    assert out.startswith(f"--- {messy}\n+++ {messy}\n@@ ") and "-r1: TM->T1&T5\n" in out
    assert "+    r1:         TM -> T1 & T5\n" in out
    assert messy.read_text() == PAIRS["rules"][0]  # --check and --diff write nothing
    messy.chmod(0o600)
    assert main(["fmt", str(messy), str(neat)]) == 0
    assert messy.read_text() == PAIRS["rules"][1] and (messy.stat().st_mode & 0o777) == 0o600
    assert "1 file reformatted, 1 left unchanged" in capsys.readouterr().err
    assert main(["fmt", "--check", str(messy)]) == 0


def test_a_symlink_keeps_pointing_at_the_formatted_file(tmp_path):
    real = tmp_path / "real.kpr"
    real.write_text("env   goalgrid")
    link = tmp_path / "link.kpr"
    link.symlink_to(real)
    assert main(["fmt", str(link)]) == 0
    assert link.is_symlink() and real.read_text() == "env goalgrid\n"


def test_syntax_errors_are_printed_as_check_prints_them(tmp_path, capsys):
    bad = tmp_path / "bad.kpr"
    bad.write_text('env g\ntask T "x" {')
    assert main(["fmt", str(bad), str(tmp_path / "missing.kpr")]) == 2
    out = capsys.readouterr().out
    assert f"{bad}:2:13: E001 unexpected end of file" in out and "2 | task T \"x\" {" in out
    assert f"{tmp_path / 'missing.kpr'}:1:1: E002 no such file" in out
    assert main(["fmt", str(bad)]) == 1
    assert bad.read_text() == 'env g\ntask T "x" {'


GOOD = 'env goalgrid\n# about TM\nmain TM "m" { reward = 1 }\nrules h { r1: TM -> TM & TM }  # noqa: W202\n'


@pytest.mark.parametrize("broken, message, where", [
    ('env goalgrid\nmain TM "m" { reward = 1 }\nrules h { r1: TM -> TM & TM }  # noqa: W202\n',
     "would drop, change or move this comment", ":2:1:"),
    ('env goalgrid\n# about TM\nmain TM "m" { reward = 1 }\nrules h { r1: (TM -> TM) & TM }  # noqa: W202\n',
     "would not be the same program here", ":4:15:"),
    ('env goalgrid\n# about TM\nmain TM "m" { reward = 1 }\nrules h { r1: TM -> TM & TM  # noqa: W202\n',
     "would not parse", ":1:1:"),
    ('env goalgrid\n# about TM\nmain TM "m" { reward = 1 } rules h { r1: TM -> TM & TM }  # noqa: W202\n',
     "would move code onto or off the line of this `# noqa` comment", ":4:32:"),
])
def test_a_wrong_result_is_refused_and_the_file_left_untouched(tmp_path, capsys, monkeypatch, broken, message, where):
    f = tmp_path / "f.kpr"
    f.write_text(GOOD.replace("main TM", "main  TM"))
    before = (f.read_bytes(), f.stat().st_mtime_ns)
    monkeypatch.setattr(fmt, "_layout", lambda text, file: broken)
    assert main(["fmt", str(f)]) == 1
    err = capsys.readouterr().err
    assert f"kprc fmt: {f}{where}" in err and message in err and f"{f} left as it is" in err, err
    assert (f.read_bytes(), f.stat().st_mtime_ns) == before
    assert list(tmp_path.iterdir()) == [f]  # no temporary file left behind


# ---- properties: idempotent and program-preserving on generated text --------------------------

NOQA_REFUSAL = "the layout would move code onto or off the line of this `# noqa` comment"


def _check_round_trip(text: str) -> None:
    """Formatting is idempotent and keeps the program and its comments, or refuses for the one
    documented reason: it would move code onto or off a trailing ``# noqa`` comment's line."""
    try:
        out = format_text(text, "fuzz.kpr")
    except SourceError:
        return  # only text that parses is formatted
    except FormatError as e:
        assert e.message.startswith(NOQA_REFUSAL) and "# noqa" in text, e
        return
    assert format_text(out, "fuzz.kpr") == out
    assert _tree(out) == _tree(text) and _comments(out) == _comments(text)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KNOWLEDGE), st.data())
def test_mutated_knowledge_round_trips(source, data):
    _check_round_trip(_mutate(source, data, cut=4, edits=3))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(TOKENS + ["# noqa\n", "\n\n", "r1", ":"]), max_size=40).map(" ".join))
def test_token_soup_round_trips(text):
    _check_round_trip(text)


_NAMES = st.sampled_from(["TM", "T1", "T2", "a_long_task_name", "T10"])
_GAPS = st.sampled_from([" ", "", "\n", "  # c\n", "\n# own\n", "\n\n"])


def _formula(depth: int):
    """Formula text over every operator, with parentheses where the draw puts them."""
    if depth == 0:
        return _NAMES
    sub = _formula(depth - 1)
    return st.one_of(
        _NAMES,
        st.tuples(st.sampled_from(["!", "! "]), sub).map("".join),
        st.tuples(sub, st.sampled_from(["&", "|", "->", "<->"]), sub, _GAPS).map(lambda t: f"{t[0]} {t[3]}{t[1]} {t[2]}"),
        st.tuples(sub, _GAPS).map(lambda t: f"({t[1]}{t[0]})"),
    )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(_formula(4), _GAPS), min_size=1, max_size=4))
def test_generated_formulas_round_trip(formulas):
    body = "".join(f"r{i}:{gap}{f}\n" for i, (f, gap) in enumerate(formulas))
    text = "rules h {\n" + body + "}\n"
    parse_text(text)  # every generated formula parses
    _check_round_trip(text)
