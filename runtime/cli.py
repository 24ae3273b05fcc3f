"""`kprc run` and `kprc table`, registered with `kprlang.cli` through the ``kprlang.commands`` entry point group, so the
compiler package never imports the runtime. Importing this module imports no torch: the study is
imported when the command runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from kprlang.compiler import compile_file
from kprlang.diagnostics import render_text, use_color
from runtime.exec.usercode import DEFAULT_CALL_TIMEOUT


def cmd_run(args: argparse.Namespace) -> int:
    if args.ray_address is not None and args.executor != "ray":
        print("kprc run: --ray-address names a Ray cluster; it needs --executor ray", file=sys.stderr)
        return 2
    result = compile_file(args.file)
    if result.program is None:
        for d in result.diagnostics:
            print(render_text(d, result.source, color=use_color(sys.stderr)), file=sys.stderr)
        return 2 if any(d.code == "E002" for d in result.diagnostics) else 1
    for d in result.warnings:
        print(render_text(d, result.source, color=use_color(sys.stderr)), file=sys.stderr)
    try:
        from runtime.study import RunError, run_study  # the torch import happens here
    except ImportError as e:
        print(f"kprc run: the runtime's dependencies are not installed ({e}); install them with "
              "`pip install 'kprlang[run]'`", file=sys.stderr)
        return 2
    if args.executor == "ray":
        try:
            from runtime.exec.ray_cluster import RayCluster  # Ray is imported only by a run that asks for it
        except ImportError:
            print("kprc run: --executor ray: Ray is not installed; install it with `pip install 'kprlang[ray]'`",
                  file=sys.stderr)
            return 2
        executor = RayCluster(address=args.ray_address)
    else:
        from runtime.exec.local import LOCAL as executor
    try:
        results = run_study(result.program, out=args.out, budget=args.budget, seed=args.seed, device=args.device,
                  episodes=args.episodes, progress=not args.no_progress, seeds=args.seeds,
                  executor=executor, call_timeout=args.call_timeout)
    except RunError as e:
        print(f"kprc run: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("kprc run: interrupted; rerun the same command to resume from the cached artifacts", file=sys.stderr)
        return 130
    from runtime.report.headline import console
    from runtime.study.plan import default_run_dir

    for line in console(results, result.program, Path(args.out) if args.out else default_run_dir(result.program, results.budget)):
        print(f"kprc run: {line}" if not line.startswith("  ") else line)
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    """The paper's table 1 layout over finished runs (one per game), from their results.json."""
    from pydantic import ValidationError

    from runtime.report.write import RETENTION_NOTE, table1
    from runtime.results import Results

    runs = []
    for folder in args.runs:
        path = Path(folder) / "results.json"
        try:
            runs.append(Results.model_validate_json(path.read_text(encoding="utf-8")))
        except OSError as e:
            print(f"kprc table: {path}: cannot read it ({e.strerror}); is {folder} a finished run?", file=sys.stderr)
            return 2
        except ValidationError as e:
            print(f"kprc table: {path}: not a results file of this version ({e.error_count()} errors)", file=sys.stderr)
            return 2
    budgets = ", ".join(f"{r.env} {r.budget} (seeds {','.join(map(str, r.seeds))}, {r.episodes} episodes)" for r in runs)
    text = "\n".join([f"# Table 1: {len(runs)} studies", "", budgets + ".", "", RETENTION_NOTE, "",
                      *(part for target in args.targets or ("main", "self") for part in
                        (f"## target = {target}", "", table1(runs, target), "")), ])
    if args.out:
        from kprlang.files import write_text_atomic
        write_text_atomic(Path(args.out), text)
    else:
        print(text)
    return 0


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of seeds, as in 0,1,2") from None
    return seeds


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``kprc run`` to the ``kprc`` argument parser."""
    from kprlang.registry import BUDGETS

    u = sub.add_parser("run", help="train what is missing, fit KPR, evaluate it under attack",
                       description="Train the policies the file asks for (cached under the run directory and "
                       "reused on rerun), fit the fusion models, evaluate every method under every attack, and "
                       "write results.json, results.csv, report.md, run.log and figures/*.png. Interrupt it at "
                       "any point and rerun the same command to resume.")
    u.add_argument("file", metavar="FILE")
    u.add_argument("--budget", choices=tuple(BUDGETS), default=None,
                   help="training and evaluation scale (default: the file's experiment budget, else cpu)")
    u.add_argument("--out", metavar="DIR", default=None, help="run directory (default: runs/<file stem>-<budget>)")
    u.add_argument("--seed", type=int, default=None, help="master seed (default: the file's, else 0)")
    u.add_argument("--seeds", type=_seed_list, default=None, metavar="S,S,...",
                   help="study seeds, each a whole replicate, e.g. 0,1,2 (default: the file's `seeds`, else the "
                   "budget's count from --seed)")
    u.add_argument("--device", default="auto", help="torch device: auto (cuda when present), cpu, cuda, cuda:1 ...")
    u.add_argument("--episodes", type=int, default=None, help="evaluation episodes per condition (override)")
    u.add_argument("--no-progress", action="store_true", help="no progress output on the console")
    u.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where the jobs run: local processes (default), or one Ray task per job (`pip install "
                   "'kprlang[ray]'`)")
    u.add_argument("--ray-address", metavar="ADDR", default=None,
                   help="with --executor ray: the cluster to join (auto, ray://HOST:10001, HOST:6379; default: "
                   "start a local one)")
    u.add_argument("--call-timeout", type=float, default=DEFAULT_CALL_TIMEOUT, metavar="SECONDS",
                   help="the longest one call of a rule(...) or module(...) policy may take, then the run ends "
                   f"naming it (default: {DEFAULT_CALL_TIMEOUT:g}; 0: no limit)")
    u.set_defaults(func=cmd_run)

    t = sub.add_parser("table", help="the paper's table 1 over finished runs (one per game)",
                       description="Render the paper's table 1 layout (methods x games, benign and every attack at "
                       "each study's eps, raw returns with retention) from the results.json of finished runs.")
    t.add_argument("runs", metavar="RUN_DIR", nargs="+")
    t.add_argument("--target", dest="targets", action="append", choices=("main", "self"), default=None,
                   help="attack target (repeatable; default: main and self)")
    t.add_argument("--out", metavar="FILE", default=None, help="write the markdown here (default: stdout)")
    t.set_defaults(func=cmd_table)
