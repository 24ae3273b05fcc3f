"""Front-end speed, every figure a median of repeats measured in this one run:

* `kprc check knowledge/*.kpr` (the five files) end to end in a new process, beside `python -c pass`
  and the imports alone (target: under 0.3 s), with the parser kept in the user's cache directory (every
  run but a first) and without it (a fresh cache directory each run);
* an editor's re-check: `compile_text` of a 1,000-line file like the knowledge files (`realistic`) in a
  warm process, what an editor server does on each keystroke (target: under 50 ms), and of the same
  file with 1, 5 and 19 syntax errors (`kprlang.recovery`; target: at most 3 times the file without);
* 10k and 20k synthetic formulas over 100 tasks (target: 10k under 1 s, 20k/10k at most 2.1);
* issue 8's sizes: 100,000-term chains of each operator, 100,000 nested parentheses and a 20,000-task
  file (target: each under 2 s), in process (the caller pausing the cyclic collector, and not: the
  same since `compile_text` pauses it itself) and through `kprc check`.

    python benchmarks/bench_compile.py [--repeats 5] [--runs 11] [--skip-sizes]

It measures the kprlang it imports (the first line says which), whose checkout's root is also where
the `kprc check` processes start: ``PYTHONPATH=../other-checkout python benchmarks/bench_compile.py``
measures that checkout's code on the same workloads (how the before/after figures of docs/benchmarks.md were taken). The processes run as
an installed package does, with bytecode caches (PYTHONDONTWRITEBYTECODE is dropped for them).
"""

from __future__ import annotations

import argparse
import gc
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import kprlang
from kprlang import compile_file, compile_text

ROOT = Path(__file__).parent.parent
KPRLANG_ROOT = Path(kprlang.__file__).parent.parent
"""The checkout whose kprlang is measured (this one unless PYTHONPATH names another)."""


def synthetic(n_formulas: int, n_tasks: int = 100, seed: int = 0) -> str:
    """A goalgrid program with ``n_tasks`` aux tasks and ``n_formulas`` random `TM -> ...` formulas."""
    rng = random.Random(seed)
    lines = ['env goalgrid "kpr/GoalGrid-v0" { size = 7, max_steps = 30 }',
             'main TM "main" { reward = 10 * reach(color=orange, shape=star, letter=T) - 1 }']
    colors, shapes = ["orange", "blue", "green", "purple"], ["star", "diamond", "circle", "square"]
    lines += [f'task T{i} "aux {i}" {{ reward = 10 * reach(color={rng.choice(colors)}, shape={rng.choice(shapes)}) - 1 }}'
              for i in range(n_tasks)]
    lines.append("rules big {")
    for j in range(n_formulas):
        t = [f"T{k}" for k in rng.sample(range(n_tasks), 5)]
        shape = rng.randrange(3)
        if shape == 0:
            body = f"{t[0]} & !{t[1]}"
        elif shape == 1:
            body = f"({t[0]} | {t[1]} | {t[2]}) & ({t[3]} | !{t[4]})"
        else:
            body = f"{t[0]} & {t[1]} & !{t[2]}"
        lines.append(f"  f{j}: TM -> {body}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def realistic(lines: int = 1000, seed: int = 0) -> str:
    """A goalgrid file of about ``lines`` lines written like the knowledge files: comments, tasks on one
    line or on four (reward, policy), and groups of 12 tasks, each with a rule set of 12 formulas over
    them and a level sampled from it, the formulas of a rule set true together under TM when a drawn half of
its tasks holds; checks without error (its warnings: W203, W204, W205, W211)."""
    rng = random.Random(seed)
    colors, shapes = ["orange", "blue", "green", "purple"], ["star", "diamond", "circle", "square"]
    letters = ["T", "O", "X"]
    out = ["# A goal-finding study written out at length: groups of auxiliary tasks, each with its",
           "# rule set and a knowledge level drawn from it.", "",
           'env goalgrid "kpr/GoalGrid-v0" { size = 7, max_steps = 30 }', "",
           'main TM "find the orange star T and avoid the blue diamond O" {',
           "    reward = 10 * reach(color=orange, shape=star, letter=T)",
           "           - 10 * reach(color=blue, shape=diamond, letter=O) - 1",
           "    policy = train(dqn)", "}"]
    levels: list[str] = []
    g = 0
    while len(out) < lines - 8:
        out += ["", f"# group {g}: auxiliary tasks over one part of the observation"]
        names = [f"G{g}T{i}" for i in range(1, 13)]
        for i, n in enumerate(names):
            c, s, t = rng.choice(colors), rng.choice(shapes), rng.choice(letters)
            if i % 3 == 0:
                out += [f'task {n} "find the {c} {s} {t} object (group {g})" {{',
                        f"    reward = 10 * reach(color={c}, shape={s}, letter={t}) - 1",
                        "    policy = train(dqn)    # the default learner, written out", "}"]
            else:
                out.append(f'task {n:<6} "avoid the {c} object" {{ reward = -10 * reach(color={c}) - 1 }}')
        out += ["", f"rules high{g} {{"]
        held = set(rng.sample(names, 6))  # the tasks that hold with TM: every formula agrees (no E123)
        for j in range(12):
            (a, c), (b, d) = rng.sample(sorted(held), 2), rng.sample(sorted(set(names) - held), 2)
            body = rng.choice([f"{a} & {c}", f"{a} & !{b}", f"({a} | {b} | {c}) & ({d} | !{b})", f"!{b} & !{d}",
                               f"{a} | {b} | {c}"])
            out.append(f"    r{j + 1}: TM -> {body}" + ("   # from appendix A.1" if j % 4 == 0 else ""))
        out += ["}", f"rules low{g} = sample(high{g}, formulas = 2, draws = 3, seed = {g})"]
        levels += [f"low{g}", f"high{g}"]
        g += 1
    out += ["", "experiment {", f"    levels = [{levels[0]}, {levels[1]}]", "    eps = 0.02",
            "    eps_sweep = [0.005, 0.01, 0.02, 0.05]", "    attacks = [fgsm, pgd, jitter, square]",
            "    targets = [main, self]", "}"]
    return "\n".join(out) + "\n"


def with_syntax_errors(text: str, k: int) -> str:
    """``text`` with ``k`` of its formulas, spread over the file, broken (``TM -> -> ...``)."""
    lines = text.split("\n")
    formulas = [i for i, line in enumerate(lines) if "TM ->" in line]
    for i in formulas[:: max(1, len(formulas) // k)][:k]:
        lines[i] = lines[i].replace("TM ->", "TM -> ->")
    return "\n".join(lines)


HEAD = ('env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\n'
        'task T1 "a" { reward = 10 * reach(shape=star) - 1 }\n')


def hostile(n: int = 100_000, tasks: int = 20_000) -> dict[str, str]:
    """Issue 8's sizes: a chain of ``n`` terms per operator, ``n`` nested ``!`` and parentheses, and a
    file of ``tasks`` tasks (half of them in one formula)."""
    def rules(body: str) -> str:
        return HEAD + f"rules h {{ r1: TM -> {body} }}\n"

    many = "".join(f'task A{i} "aux {i}" {{ reward = 10 * reach(color=orange) - 1 }}\n' for i in range(tasks))
    return {
        f"{n:,}-term & chain": rules(" & ".join(["T1"] * n)),
        f"{n:,}-term | chain": rules(" | ".join(["T1"] * n)),
        f"{n:,}-term -> chain": rules(" -> ".join(["T1"] * n)),
        f"{n:,}-term <-> chain": rules(" <-> ".join(["T1"] * n)),
        f"{n:,} nested !": rules("!" * n + "T1"),
        f"{n:,} nested ( & )": rules("(" * n + "T1" + " & T1)" * n),
        f"{tasks:,} tasks": HEAD + many + "rules r { f: TM -> " + " & ".join(f"A{i}" for i in range(0, tasks, 2)) + " }\n",
    }


def paused(fn):
    def run():
        enabled = gc.isenabled()
        gc.disable()
        try:
            fn()
        finally:
            if enabled:
                gc.enable()
    return run


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _process_env(**extra: str) -> dict[str, str]:
    """The environment of a `kprc check` process: the measured checkout importable, bytecode cached."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = os.pathsep.join([str(KPRLANG_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    return {**env, **extra}


def _process(cmd: list[str], runs: int, fresh_cache: bool = False) -> float:
    """Median wall time of ``cmd`` in a new process, started in the measured checkout; with
    ``fresh_cache`` each run gets an empty cache directory (no parser kept from a previous run)."""
    times = []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as cache:
            env = _process_env(XDG_CACHE_HOME=cache) if fresh_cache else _process_env()
            t0 = time.perf_counter()
            done = subprocess.run(cmd, cwd=KPRLANG_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            times.append(time.perf_counter() - t0)
        if done.returncode not in (0, 1):  # a process that failed would be timed as a fast one
            raise SystemExit(f"{' '.join(cmd)} exited {done.returncode}: {done.stderr.decode()[-500:]}")
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="repeats of each in-process figure (default 5)")
    ap.add_argument("--runs", type=int, default=11, help="new processes per end-to-end figure (default 11)")
    ap.add_argument("--skip-sizes", action="store_true", help="leave out issue 8's sizes (a minute or more)")
    args = ap.parse_args()
    print(f"measuring {KPRLANG_ROOT} (kprlang {kprlang.__file__})")
    files = sorted((ROOT / "knowledge").glob("*.kpr"))

    py = sys.executable
    check = [py, "-m", "kprlang.cli", "check", *map(str, files)]
    _process(check, 1)  # writes the bytecode and parser caches, as a first run after installing does
    t_pass = _process([py, "-c", "pass"], args.runs)
    t_import = _process([py, "-c", "import kprlang.cli"], args.runs)
    t_check = _process(check, args.runs)
    t_first = _process(check, args.runs, fresh_cache=True)
    print(f"kprc check knowledge/*.kpr, a new process: {t_check * 1000:.0f} ms (target < 300 ms: "
          f"{'met' if t_check < 0.3 else 'NOT met'}); python -c pass {t_pass * 1000:.0f} ms, "
          f"import kprlang.cli {t_import * 1000:.0f} ms; without the parser cache {t_first * 1000:.0f} ms; "
          f"check / pass {t_check / t_pass:.1f}")

    compile_file(files[0])  # the parser made once, as in every process after its first file

    def check_all():
        for f in files:
            assert not compile_file(f).errors

    print(f"check the {len(files)} knowledge files in process: {timed(check_all, max(args.repeats, 21)) * 1000:.1f} ms")
    text = realistic()
    assert compile_text(text, "realistic.kpr").program is not None
    t_edit = timed(lambda: compile_text(text, "realistic.kpr"), max(args.repeats, 21))
    print(f"editor re-check, compile_text of a {text.count(chr(10)):,}-line file (warm): {t_edit * 1000:.1f} ms "
          f"(target < 50 ms: {'met' if t_edit < 0.05 else 'NOT met'})")

    for k in (1, 5, 19):  # syntax errors, each checked past (`kprlang.recovery`): the checks of what parsed too
        broken = with_syntax_errors(text, k)
        assert sum(d.code == "E001" for d in compile_text(broken, "broken.kpr").diagnostics) == k
        t_broken = timed(lambda: compile_text(broken, "broken.kpr"), max(args.repeats, 21))
        print(f"editor re-check of the same file with {k:>2} syntax error(s): {t_broken * 1000:.1f} ms "
              f"({t_broken / t_edit:.1f} x without; target <= 3 x: {'met' if t_broken <= 3 * t_edit else 'NOT met'})")

    texts = {n: synthetic(n) for n in (10_000, 20_000)}

    def run(n: int) -> None:
        r = compile_text(texts[n], f"synthetic-{n}.kpr")
        assert r.program is not None and len(r.program.rule_sets["big"].formulas) == n

    for n in texts:
        run(n)  # the heap grown once to each size
    times: dict[int, list[float]] = {n: [] for n in texts}
    for _ in range(args.repeats):  # interleaved, so that a machine's drift between them does not skew the ratio
        for n in texts:
            times[n].append(timed(lambda n=n: run(n), 1))
    results = {n: statistics.median(ts) for n, ts in times.items()}
    for n, text in texts.items():
        print(f"compile {n:>6} formulas over 100 tasks ({len(text) / 1e6:.2f} MB): {results[n]:.2f} s"
              f"  ({results[n] / n * 1e6:.0f} us/formula)")
    ratio = results[20_000] / results[10_000]
    print(f"ratio 20k/10k: {ratio:.2f} (linear = 2.00; target <= 2.1: {'met' if ratio <= 2.1 else 'NOT met'})")
    print(f"target 10k < 1 s: {'met' if results[10_000] < 1 else 'NOT met'}")
    if args.skip_sizes:
        return

    print("issue 8's sizes (target: each under 2 s): compile_text collector paused / running; kprc check")
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in hostile().items():
            def run(text=text):
                assert not compile_text(text, "hostile.kpr").errors
            t_paused, t_gc = timed(paused(run), args.repeats), timed(run, args.repeats)
            path = Path(tmp) / "hostile.kpr"
            path.write_text(text, encoding="utf-8")
            t_cli = _process([py, "-m", "kprlang.cli", "check", "--format", "json", str(path)], args.repeats)
            worst = max(worst, t_paused, t_cli)
            print(f"  {name:24s} ({len(text) / 1e6:.2f} MB): {t_paused:.2f} s / {t_gc:.2f} s; kprc check {t_cli:.2f} s")
    print(f"target < 2 s (kprc check, paused compile): {'met' if worst < 2 else 'NOT met'} (worst {worst:.2f} s)")


if __name__ == "__main__":
    main()
