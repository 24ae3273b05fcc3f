"""Front-end speed: checking the five knowledge files, compiling synthetic files of 10k and 20k
formulas over 100 tasks (target: 10k formulas under 2 s, 20k/10k ratio near 2, i.e. linear), and the
sizes issue 8 named: 100,000-term chains of each operator, 100,000 nested parentheses and a
20,000-task file (target: each under 2 s).

    python benchmarks/bench_compile.py [--repeats 3]

Each figure is the median of the repeats, measured in this one run: `compile_text` in this process
(the cyclic collector paused, as `kprc check` runs it, and not), and `kprc check` end to end (a new
process: Python's start and the imports included).
"""

from __future__ import annotations

import argparse
import gc
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from kprlang import compile_file, compile_text

ROOT = Path(__file__).parent.parent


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    files = sorted((ROOT / "knowledge").glob("*.kpr"))
    compile_file(files[0])  # build the parser once, as every real run does

    def check_all():
        for f in files:
            assert not compile_file(f).errors

    t_files = timed(check_all, args.repeats)
    print(f"check the {len(files)} knowledge files: {t_files * 1000:.1f} ms")
    results = {}
    for n in (10_000, 20_000):
        text = synthetic(n)

        def run(text=text, n=n):
            r = compile_text(text, f"synthetic-{n}.kpr")
            assert r.program is not None and len(r.program.rule_sets["big"].formulas) == n

        results[n] = timed(run, args.repeats)
        print(f"compile {n:>6} formulas over 100 tasks ({len(text) / 1e6:.2f} MB): {results[n]:.2f} s"
              f"  ({results[n] / n * 1e6:.0f} us/formula)")
    ratio = results[20_000] / results[10_000]
    print(f"ratio 20k/10k: {ratio:.2f} (linear = 2.00)")
    print(f"target 10k < 2 s: {'met' if results[10_000] < 2 else 'NOT met'}")

    print("issue 8's sizes (target: each under 2 s): compile_text collector paused / running; kprc check")
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in hostile().items():
            def run(text=text):
                assert not compile_text(text, "hostile.kpr").errors
            t_paused, t_gc = timed(paused(run), args.repeats), timed(run, args.repeats)
            path = Path(tmp) / "hostile.kpr"
            path.write_text(text, encoding="utf-8")
            cmd = [sys.executable, "-m", "kprlang.cli", "check", "--format", "json", str(path)]
            t_cli = timed(lambda: subprocess.run(cmd, capture_output=True, check=False), args.repeats)
            worst = max(worst, t_paused, t_cli)
            print(f"  {name:24s} ({len(text) / 1e6:.2f} MB): {t_paused:.2f} s / {t_gc:.2f} s; kprc check {t_cli:.2f} s")
    print(f"target < 2 s (kprc check, paused compile): {'met' if worst < 2 else 'NOT met'} (worst {worst:.2f} s)")


if __name__ == "__main__":
    main()
