"""`kprc check` against generated hostile inputs: no traceback, no hang, no input over its time.

    python -m benchmarks.fuzz_check [--n 10000] [--batch 250] [--seed 0] [--timeout 60] [--overrun 2.0]
                                    [--memory-gib 4] [--keep DIR] [--only I]

Input ``i`` is a pure function of ``(seed, i)``: token soup, mutated knowledge files, string escapes,
numbers of every length, deep ``!``/``->``/``<->``/parenthesis nests, long ``&``/``|`` chains, files of
up to 20,000 tasks, stray line separators and control characters before the end of the file, invalid
UTF-8, huge names; and, once per run, a FIFO, a symlink to /dev/zero, a directory, a missing file and a
sparse file over the size limit. The issue-8 crash classes are among them.

Inputs run in batches, each in a fresh worker process (``--worker``) that calls `kprlang.cli.main`
(``check --format json``) on one file at a time and reports each result as it finishes; the parent
waits at most ``--timeout`` seconds for each, so a hang is detected (and the worker replaced). Then the
worker checks the whole batch in one call, which must report exactly what the single calls did.

* crash: an exception out of `main`, a traceback or "internal error" on stderr, output that is not a
  JSON list of diagnostics, an exit code other than 0/1/2, a worker that died, or the batch call
  disagreeing with the single ones;
* hang: no result within ``--timeout`` seconds;
* overrun: an input that took more than ``--overrun`` seconds of CPU (the worker's own time, so that
  other processes on the machine do not make an overrun), or a MemoryError under the worker's
  address-space limit (``--memory-gib``).

Prints the three counts (target 0/0/0), the slowest input's CPU and wall-clock time and the figures
per kind. Timings are of this machine, measured in this run; nothing is asserted on them.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import random
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
KNOWLEDGE = [p.read_text(encoding="utf-8") for p in sorted((ROOT / "knowledge").glob("*.kpr"))]
HEAD = 'env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\n'
TOKENS = ["env", "main", "task", "rules", "experiment", "reward", "policy", "goalgrid", "TM", "T1", "T2", "r1",
          "{", "}", "(", ")", "[", "]", "=", ":", ",", "->", "<->", "&", "|", "!", "+", "-", "*", "10", "0.5",
          '"x"', "reach", "color", "orange", "train", "dqn", "rule", '"a:b"', "checkpoint", "\n", "#c\n", "@", "é",
          "\t", '"', "low", "high", "=>", "&&", "||", "and", "not", "taskT1", "rewardx", ">", "<", "\\", "1e999",
          ".5e-3", '"\\x"', '"\\q"', '"café\\t"', "\f", "\v", "\u2028", "\x85", "\x00", "\ufeff", "# noqa: W204\n"]
ODD_CHARS = ["\f", "\v", "\x85", "\u2028", "\u2029", "\x1c", "\x1d", "\x1e", "\x00", "\ufeff", "\r", "\r\n", "\t",
             "\u00a0", "\u200b", "\U0001f600", "\ud7ff"]
ESCAPES = ["\\n", "\\t", "\\\\", '\\"', "\\x", "\\x4", "\\x41", "\\u", "\\u00e9", "\\U0001F600", "\\U00110000",
           "\\ud800", "\\N{BULLET}", "\\N{NOPE}", "\\N{", "\\q", "\\0", "\\777", "\\8", "\\ ", "\\é"]


def _soup(rng: random.Random) -> str:
    return " ".join(rng.choice(TOKENS) for _ in range(rng.randint(1, 200)))


def _mutate(rng: random.Random) -> str:
    text = rng.choice(KNOWLEDGE)
    for _ in range(rng.randint(1, 6)):
        pos = rng.randint(0, len(text))
        insert = rng.choice([rng.choice(TOKENS), rng.choice(ODD_CHARS), "", chr(rng.randint(1, 0x2FFF))])
        text = text[:pos] + insert + text[pos + rng.randint(0, 12):]
    return text


def _escape(rng: random.Random) -> str:
    inner = "".join(rng.choice(ESCAPES + ["é", "a", " ", "ü", "\u4e2d"]) for _ in range(rng.randint(1, 12)))
    where = rng.randrange(3)
    if where == 0:
        return f'main TM "{inner}" {{ reward = 1 }}'
    if where == 1:
        return f'env goalgrid "{inner}"\n' + HEAD.split("\n", 1)[1]
    return HEAD + f'task T1 "a" {{ policy = rule("{inner}") }}\nrules h {{ r: TM -> T1 }}\n'


def _number(rng: random.Random) -> str:
    digits = "9" * rng.choice([1, 5, 20, 99, 100, 101, 300, 309, 310, 4300, 4301, rng.randint(1, 6000)])
    number = rng.choice([digits, digits + ".5", "." + digits, "1e" + digits[:5], digits + "e-400", "0." + digits])
    where = rng.randrange(4)
    if where == 0:
        return HEAD + f"experiment {{ episodes = {number} }}"
    if where == 1:
        return HEAD + f'task T1 "a" {{ reward = {number} * reach(shape=star) - {number} }}'
    if where == 2:
        return HEAD + f"experiment {{ eps = -{number}, seed = {number} }}"
    return HEAD + f'task T1 "a" {{ reward = reach(shape=star) policy = train(dqn, steps={number}) }}'


def _deep(rng: random.Random) -> str:
    n = rng.choice([10, 500, 1000, 5000, rng.randint(1, 30000)])
    kind = rng.randrange(6)
    if kind == 0:
        body = "!" * n + "T1"
    elif kind == 1:
        body = " -> ".join(["T1"] * n)
    elif kind == 2:
        body = " <-> ".join(["T1", "TM"] * (n // 2 + 1))
    elif kind == 3:
        body = "(" * n + "T1" + rng.choice([" & T1)", " | TM)", ")", " -> T1)"]) * n
    elif kind == 4:
        body = "!(" * n + "T1" + ")" * n
    else:
        body = "T1 & (" * n + "TM" + ")" * n
    end = rng.choice([" }\n", " }", "", " ->", "\f", " # c\u2028\n"])
    return HEAD + 'task T1 "a" { reward = reach(shape=star) }\nrules h { r1: TM -> ' + body + end


def _chain(rng: random.Random) -> str:
    n = rng.choice([1000, 10000, 100000])
    op = rng.choice([" & ", " | "])
    return HEAD + 'task T1 "a" { reward = reach(shape=star) }\nrules h { r1: TM -> ' + op.join(["T1"] * n) + " }\n"


def _tasks(rng: random.Random) -> str:
    n = rng.choice([100, 2000, 20000])
    body = rng.choice(["{ reward = 10 * reach(color=orange) - 1 }", "{ reward = rech(x=1) }", "", "{ }",
                       '{ policy = rule("a.b:c") }'])
    tasks = "".join(f'task A{i} "aux {i}" {body}\n' for i in range(n))
    refs = " & ".join(f"{rng.choice('AB')}{i}" for i in range(0, n, rng.choice([1, 7])))
    return HEAD + tasks + f"rules r {{ f: TM -> {refs} }}\n"


def _odd_end(rng: random.Random) -> str:
    unfinished = rng.choice(['task X "a" {', "rules h { r: TM ->", 'task T1 "a" { reward = 10 *', "experiment {"])
    noise = "".join(rng.choice(ODD_CHARS + [" ", "\n", "# c"]) for _ in range(rng.randint(1, 8)))
    return HEAD + rng.choice(["", noise]) + unfinished + noise


def _names(rng: random.Random) -> str:
    name = rng.choice("AT_x") * rng.choice([65, 1000, 100000])
    kind = rng.randrange(3)
    if kind == 0:
        return HEAD + f'task {name} "a" {{ reward = reach(shape=star) }}\nrules h {{ r: TM -> {name}x & {name} }}\n'
    if kind == 1:
        return HEAD + f"env {name}\nexperiment {{ {name} = 1 }}"
    return "a" * rng.choice([1000, 100000]) + " b @"


def _rulesets(rng: random.Random) -> str:
    n = rng.choice([100, 5000])
    base = HEAD + 'task T1 "a" { reward = reach(shape=star) }\nrules r { ' + " ".join(
        f"f{i}: TM -> T1" for i in range(n)) + " }\n"
    subsets = "".join(f"rules s{i} = {rng.choice(['r', 'q'])}[f{i}, g{i}, f{i}]\n" for i in range(n))
    levels = "experiment { levels = [" + ", ".join(f"s{i}" for i in range(0, n, 3)) + ", nope] }\n"
    return base + subsets + levels


KINDS = [("soup", 30, _soup), ("mutate", 25, _mutate), ("escape", 10, _escape), ("number", 8, _number),
         ("deep", 8, _deep), ("odd-end", 8, _odd_end), ("names", 3, _names), ("rulesets", 2, _rulesets),
         ("tasks", 0.3, _tasks), ("chain", 0.3, _chain)]


def generate(seed: int, i: int) -> tuple[str, bytes]:
    """Input ``i`` of run ``seed``: its kind and its bytes."""
    rng = random.Random(seed * 1_000_003 + i)
    if rng.random() < 0.03:  # bytes that are not UTF-8, byte-order marks, CRLF
        raw = bytes(rng.randrange(256) for _ in range(rng.randint(1, 300)))
        return "bytes", rng.choice([raw, b"\xef\xbb\xbf" + HEAD.encode(), HEAD.replace("\n", "\r\n").encode() + raw])
    name, _, make = rng.choices(KINDS, weights=[w for _, w, _ in KINDS])[0]
    return name, make(rng).encode("utf-8", "surrogatepass")


def special_inputs(folder: Path) -> list[tuple[str, str]]:
    """Paths that are not ordinary files: each must be an E002, at once."""
    out = []
    if hasattr(os, "mkfifo"):
        os.mkfifo(folder / "fifo.kpr")
        out.append(("special", str(folder / "fifo.kpr")))
    if Path("/dev/zero").exists():
        (folder / "zero.kpr").symlink_to("/dev/zero")
        out.append(("special", str(folder / "zero.kpr")))
    (folder / "dir.kpr").mkdir()
    with open(folder / "huge.kpr", "wb") as fh:
        fh.truncate(16 * 2**20 + 1)
    out += [("special", str(folder / "dir.kpr")), ("special", str(folder / "missing.kpr")),
            ("special", str(folder / "huge.kpr"))]
    return out


# ---- the worker: one process per batch ----------------------------------------------------------


def _worker(paths: list[str], memory_gib: float) -> None:
    import contextlib
    import io
    import resource

    if memory_gib > 0:
        limit = int(memory_gib * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from kprlang import cli

    def check(argv: list[str]) -> tuple[int | None, str, str, str | None]:
        out, err = io.StringIO(), io.StringIO()
        problem = None
        rc = None
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = cli.main(["check", "--format", "json", *argv])
        except MemoryError:
            problem = "MemoryError"
        except BaseException as e:  # noqa: BLE001 - what the fuzzer looks for
            problem = f"{type(e).__name__}: {e}"[:300]
        return rc, out.getvalue(), err.getvalue(), problem

    with tempfile.NamedTemporaryFile("w", suffix=".kpr", delete=False) as warm:
        warm.write(HEAD)
    check([warm.name])  # build the parser once, as every real run does, outside the timings
    os.unlink(warm.name)
    single: list = []
    for i, path in enumerate(paths):
        t0, c0 = time.perf_counter(), time.process_time()
        rc, out, err, problem = check([path])
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        diags = None
        if problem is None:
            if rc not in (0, 1, 2):
                problem = f"exit code {rc}"
            elif "Traceback" in err or "internal error" in err:
                problem = "stderr: " + err.strip()[-300:]
            else:
                try:
                    diags = json.loads(out)
                    assert isinstance(diags, list) and all(isinstance(d, dict) and "code" in d for d in diags)
                except (ValueError, AssertionError):
                    problem = "stdout is not a JSON list of diagnostics: " + out[:200]
        single.extend(diags or [])
        print(json.dumps({"i": i, "s": seconds, "cpu": cpu, "problem": problem,
                          "n": None if diags is None else len(diags)}), flush=True)
    rc, out, err, problem = check(paths)
    if problem is None:
        try:
            if json.loads(out) != single:
                problem = "the batch call does not report what the single calls did"
        except ValueError:
            problem = "the batch call's stdout is not JSON"
    print(json.dumps({"batch": True, "problem": problem}), flush=True)


# ---- the parent ---------------------------------------------------------------------------------


def _run_batch(paths: list[str], timeout: float, memory_gib: float):
    """Yield (index in ``paths``, (wall, CPU seconds) or None, problem or None, "ok"|"crash"|"hang") for
    each path, then (None, None, batch problem, "batch"). A worker that hangs or dies is replaced."""
    start = 0
    while start < len(paths):
        rest = paths[start:]
        proc = subprocess.Popen([sys.executable, "-m", "benchmarks.fuzz_check", "--worker",
                                 "--memory-gib", str(memory_gib), *rest],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
        stderr: list[str] = []
        threading.Thread(target=lambda: stderr.append(proc.stderr.read()), daemon=True).start()
        done = 0
        while True:
            try:
                line = lines.get(timeout=timeout)
            except queue.Empty:
                _kill(proc)
                yield start + done, None, f"no result in {timeout:.0f} s", "hang"
                start += done + 1
                break
            if line is None:  # the worker is gone
                proc.wait()
                if done < len(rest):
                    yield start + done, None, f"worker died (exit {proc.returncode}): {''.join(stderr)[-300:]}", "crash"
                    start += done + 1
                    break
                yield None, None, "the worker ended before its batch call", "batch"
                return
            result = json.loads(line)
            if result.get("batch"):
                proc.wait()
                yield None, None, result["problem"], "batch"
                return
            yield (start + result["i"], (result["s"], result["cpu"]), result["problem"],
                   "crash" if result["problem"] else "ok")
            done += 1
    yield None, None, None, "batch"  # the batch call was lost with a replaced worker: not counted


def _pump(stream, lines: queue.Queue) -> None:
    """The worker's lines into ``lines``, then None when it closes its stdout."""
    for line in stream:
        lines.put(line)
    lines.put(None)


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, 9)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="generated inputs (default 10000)")
    ap.add_argument("--batch", type=int, default=250, help="inputs per worker process")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds an input may take before it is a hang")
    ap.add_argument("--overrun", type=float, default=2.0, help="seconds an input may take (default 2)")
    ap.add_argument("--memory-gib", type=float, default=4.0, help="address-space limit of a worker (0: none)")
    ap.add_argument("--keep", metavar="DIR", help="copy every failing input here")
    ap.add_argument("--only", type=int, metavar="I", help="run input I alone (to reproduce one)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("paths", nargs="*", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.paths, args.memory_gib)
        return

    t_start = time.perf_counter()
    indices = [args.only] if args.only is not None else list(range(args.n))
    crashes, hangs, overruns, batch_problems = [], [], [], []
    per_kind: dict[str, list[float]] = defaultdict(list)
    slowest = (0.0, 0.0, None, "")  # CPU, wall, input, what
    with tempfile.TemporaryDirectory(prefix="kpr-fuzz-") as tmp:
        folder = Path(tmp)
        inputs: list[tuple[str, str, int | None]] = []  # (kind, path, index)
        for i in indices:
            kind, data = generate(args.seed, i)
            path = folder / f"in{i:05d}.kpr"
            path.write_bytes(data)
            inputs.append((kind, str(path), i))
        if args.only is None:
            inputs += [(kind, path, None) for kind, path in special_inputs(folder)]
        n_batches = (len(inputs) + args.batch - 1) // args.batch
        for b in range(n_batches):
            batch = inputs[b * args.batch:(b + 1) * args.batch]
            for j, times, problem, status in _run_batch([p for _, p, _ in batch], args.timeout, args.memory_gib):
                if status == "batch":
                    if problem:
                        batch_problems.append((b, problem))
                    continue
                kind, path, index = batch[j]
                label = f"input {index}" if index is not None else path
                if status == "hang":
                    hangs.append((label, kind, problem))
                elif status == "crash" and "MemoryError" in (problem or ""):
                    overruns.append((label, kind, "MemoryError"))
                elif status == "crash":
                    crashes.append((label, kind, problem))
                if times is not None:
                    wall, cpu = times
                    per_kind[kind].append(cpu)
                    if cpu > args.overrun:
                        overruns.append((label, kind, f"{cpu:.2f} s of CPU ({wall:.2f} s wall)"))
                    if cpu > slowest[0]:
                        size = os.path.getsize(path) if os.path.isfile(path) else 0
                        slowest = (cpu, wall, label, f"{kind}, {size:,} bytes")
                over = times is not None and times[1] > args.overrun
                if args.keep and (status != "ok" or over) and os.path.isfile(path):
                    Path(args.keep).mkdir(parents=True, exist_ok=True)
                    Path(args.keep, Path(path).name).write_bytes(Path(path).read_bytes())
            print(f"  batch {b + 1}/{n_batches}: {len(crashes)} crashes, {len(hangs)} hangs, {len(overruns)} overruns "
                  f"so far ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)

    total = sum(len(v) for v in per_kind.values())
    print(f"kprc check on {total} inputs (seed {args.seed}, {n_batches} batches of up to {args.batch}, "
          f"{time.perf_counter() - t_start:.0f} s)")
    for what, found in (("crashes", crashes), ("hangs", hangs), ("overruns", overruns)):
        for label, kind, problem in found[:10]:
            print(f"  {what[:-1] if what != 'crashes' else 'crash'}: {label} ({kind}): {problem}")
    for b, problem in batch_problems[:10]:
        print(f"  batch call {b + 1}: {problem}")
    print(f"crashes/hangs/overruns: {len(crashes) + len(batch_problems)}/{len(hangs)}/{len(overruns)} "
          f"(overrun: over {args.overrun:g} s or out of memory under {args.memory_gib:g} GiB)")
    if slowest[2] is not None:
        print(f"slowest input: {slowest[0]:.2f} s of CPU, {slowest[1]:.2f} s wall ({slowest[2]}: {slowest[3]})")
    for kind in sorted(per_kind, key=lambda k: -len(per_kind[k])):
        times = sorted(per_kind[kind])
        print(f"  {kind:9s} {len(times):5d} inputs, CPU median {times[len(times) // 2] * 1000:7.1f} ms, "
              f"max {times[-1] * 1000:7.1f} ms")
    sys.exit(1 if crashes or hangs or overruns or batch_problems else 0)


if __name__ == "__main__":
    main()
