"""`kprc`: check, format and explain .kpr files, export their formula graphs, run the KPR study.

Exit codes: 0 no error; 1 errors (shown or left out by ``--select``/``--ignore``: a file with an error
does not compile), or shown warnings with ``--strict``, or a failed run; 2 usage errors,
unreadable files (and a file the checker failed on: a bug, reported on stderr while the other files are
still checked); 141 when the reader of stdout goes away (`kprc graph f.kpr | head`), as for a process
that SIGPIPE ends, without a traceback. `fmt` exits 1 when a file has syntax errors or cannot be
formatted safely, and under ``--check``/``--diff`` when a file would change. `check` and `graph` import
no torch. More commands come from the ``kprlang.commands`` entry point group: `kprc run` is the
runtime's (`runtime.cli`), so this package never imports it.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import stat
import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import Collection, Sequence

from kprlang.compiler import Compiled, compile_file, full_collections_paused
from kprlang.diagnostics import (render_github, render_json, render_text, selected_codes, unmatched_selectors,
                                 use_color)
from kprlang.formulas import RunReadError, read_run, with_run
from kprlang.rules import RULES

ALL_CODES = frozenset(RULES)


def _print_diagnostics(results: Sequence[Compiled], fmt: str, shown: Collection[str] = ALL_CODES) -> None:
    """The diagnostics of the codes in ``shown``, in format ``fmt``, on stdout; for text and github, the
    counts on stderr, and how many errors were left out (they still fail the check: `_exit_code`)."""
    per_file = [(r, [d for d in r.diagnostics if d.code in shown]) for r in results]
    if fmt == "json":
        print(render_json(d for _, diags in per_file for d in diags))
        return
    if fmt == "sarif":
        from kprlang.sarif import render_sarif  # with the rules' explanations: kept off the other formats' path

        print(render_sarif(d for _, diags in per_file for d in diags))
        return
    if fmt == "github":
        if annotations := render_github(d for _, diags in per_file for d in diags):
            print(annotations)
    else:
        color = use_color(sys.stdout)
        for r, diags in per_file:
            lines = r.source.split("\n") if r.source and diags else None
            for d in diags:
                print(render_text(d, r.source, lines, color))
                print()
    errors = sum(d.severity == "error" for _, diags in per_file for d in diags)
    warnings = sum(d.severity == "warning" for _, diags in per_file for d in diags)
    hidden = sum(len(r.errors) for r in results) - errors
    files = len(results)
    print(f"{files} file{'s' * (files != 1)} checked: {errors} error{'s' * (errors != 1)}, "
          f"{warnings} warning{'s' * (warnings != 1)}"
          + (f"; {hidden} error{'s' * (hidden != 1)} not shown (deselected) still fail{'s' * (hidden == 1)} "
             "the check" if hidden else ""), file=sys.stderr)


def _compile(path: str) -> Compiled | None:
    """`compile_file`, or None after saying on stderr that the checker itself failed on ``path`` (a
    bug: every input is meant to give diagnostics), so that the other files are still checked."""
    try:
        return compile_file(path)
    except Exception as e:  # noqa: BLE001 - a safety net around a bug, reported and counted
        print(f"kprc: internal error while checking {path}: {type(e).__name__}: {e} "
              "(please report it with the file)", file=sys.stderr)
        return None


def _exit_code(results: Sequence[Compiled], strict: bool, shown: Collection[str] = ALL_CODES,
               failed: bool = False) -> int:
    """2 for an unreadable file or a checker failure, 1 for any error (shown or not: a file with an error
    does not compile, whatever the output shows) or, under ``strict``, a shown warning; else 0."""
    if failed or any(d.code == "E002" for r in results for d in r.diagnostics):
        return 2
    if any(r.errors for r in results) or (strict and any(d.code in shown for r in results for d in r.warnings)):
        return 1
    return 0


def _selectors(text: str | None) -> list[str]:
    """The comma-separated codes or prefixes of a --select/--ignore value, upper case."""
    return [c.strip().upper() for c in text.split(",") if c.strip()] if text else []


def cmd_check(args: argparse.Namespace) -> int:
    select, ignore = _selectors(args.select) or ["ALL"], _selectors(args.ignore)
    unknown = [f"--{option} {s}" for option, given in (("select", select), ("ignore", ignore))
               for s in unmatched_selectors(given)]
    if unknown:
        print(f"kprc check: {', '.join(unknown)} match{'es' * (len(unknown) == 1)} no rule code (see `kprc rules`)",
              file=sys.stderr)
        return 2
    shown = selected_codes(select, ignore)
    with full_collections_paused():
        compiled = [_compile(f) for f in args.files]
        results = [r for r in compiled if r is not None]
        if args.run is not None:
            try:
                results = _with_run(results, args.run, ignore)
            except RunReadError as e:
                print(f"kprc check: --run {args.run}: {e}", file=sys.stderr)
                return 2
        _print_diagnostics(results, args.format, shown)
        return _exit_code(results, args.strict, shown, failed=len(results) < len(compiled))


def _with_run(results: list[Compiled], run_dir: str, ignore: Sequence[str]) -> list[Compiled]:
    """``results`` with the formula diagnostics (W301-W303, `kprlang.formulas.with_run`) of the finished
    run in ``run_dir`` added to the file it ran; the formulas edited since the run are named on stderr.
    A RunReadError when the run cannot be read or ran none of the files."""
    run = read_run(run_dir)
    if not any(Path(r.path).resolve() == run.program for r in results):
        raise RunReadError(f"it is a run of {run.program}, not of {', '.join(r.path for r in results)}")
    out = []
    for r in results:
        checked, stale = with_run(r, run, ignore)
        if stale:
            print(f"kprc check: {r.path}: {', '.join(stale)} changed since the run in {run_dir}: not reported "
                  "(rerun `kprc run` for their figures)", file=sys.stderr)
        out.append(checked)
    return out


def cmd_rules(args: argparse.Namespace) -> int:
    if args.format == "json":
        print(json.dumps([{"code": r.code, "name": r.name, "severity": r.severity, "summary": r.summary}
                          for r in RULES.values()], indent=2))
    else:
        for r in RULES.values():
            print(f"{r.code}  {r.severity:<7}  {r.name:<22}  {r.summary}")
    return 0


def cmd_explain(args: argparse.Namespace) -> int:
    from kprlang import explanations  # the rules' long texts: read by this command and SARIF output only

    rule = explanations.find(args.code)
    if rule is None:
        near = ", ".join(f"{c} ({RULES[c].name})" for c in explanations.near(args.code))
        print(f"kprc explain: no rule code or name {args.code!r}" + (f"; did you mean {near}?" if near else "")
              + " (`kprc rules` lists them)", file=sys.stderr)
        return 2
    print(json.dumps(explanations.to_json(rule), indent=2) if args.format == "json" else explanations.to_markdown(rule))
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    from kprlang import export  # networkx/matplotlib only; kept out of `check`'s import path

    result = _compile(args.file)
    if result is None:
        return 2
    if result.program is None:
        _print_diagnostics([result], "text")
        return _exit_code([result], False) or 1
    program = result.program
    if args.rules is None:
        if not program.rule_sets:
            print(f"kprc graph: {args.file} declares no rule set", file=sys.stderr)
            return 1
        rule_set = max(program.rule_sets.values(), key=lambda rs: len(rs.formulas))
    elif args.rules in program.rule_sets:
        rule_set = program.rule_sets[args.rules]
    else:
        print(f"kprc graph: no rule set '{args.rules}' in {args.file}; it has "
              + ", ".join(program.rule_sets), file=sys.stderr)
        return 2
    if args.format == "png":
        out = Path(args.output or f"{Path(args.file).stem}.{rule_set.name}.png")
        try:
            export.write_png(rule_set, out)
        except ImportError as e:
            print(f"kprc graph: PNG output needs matplotlib ({e}); install `kprlang[run]` or use --format dot",
                  file=sys.stderr)
            return 2
        print(out)
        return 0
    text = export.to_dot(rule_set) if args.format == "dot" else json.dumps(export.to_json(rule_set), indent=2)
    if args.output:
        export.write_text_atomic(Path(args.output), text + "\n")
    else:
        print(text)
    return 0


def cmd_fmt(args: argparse.Namespace) -> int:
    """Format each file in place, atomically (``--check``, ``--diff``: write nothing). A file with syntax
    errors gets its diagnostics, as `check` prints them; one the formatter would change more than the
    layout of is left as it is, with the reason on stderr."""
    from kprlang.files import write_text_atomic
    from kprlang.fmt import FormatError, format_text
    from kprlang.parser import SourceError, read_source

    dry = args.check or args.diff
    changed = unchanged = failed = broken = 0
    for path in args.files:
        try:
            text = read_source(path)
        except SourceError as e:
            print(render_text(e.diagnostic, None, color=use_color(sys.stdout)))
            print()
            broken += 1
            continue
        try:
            new = format_text(text, path)
        except SourceError as e:
            print(render_text(e.diagnostic, text, color=use_color(sys.stdout)))
            print()
            failed += 1
            continue
        except FormatError as e:
            print(f"kprc fmt: {e}; {path} left as it is", file=sys.stderr)
            failed += 1
            continue
        except Exception as e:  # noqa: BLE001 - a safety net around a bug, reported and counted
            print(f"kprc fmt: internal error while formatting {path}: {type(e).__name__}: {e} "
                  "(please report it with the file); the file is left as it is", file=sys.stderr)
            broken += 1
            continue
        if new == text:
            unchanged += 1
            continue
        changed += 1
        if args.check:
            print(f"would reformat {path}")
        if args.diff:
            sys.stdout.write(_unified_diff(text, new, path))
        if not dry:
            target = Path(os.path.realpath(path))  # through a symlink: the file it names is rewritten
            write_text_atomic(target, new, mode=stat.S_IMODE(os.stat(target).st_mode))
    summary = (f"{changed} file{'s' * (changed != 1)} {'would be reformatted' if dry else 'reformatted'}, "
               f"{unchanged} {'already formatted' if dry else 'left unchanged'}")
    if failed + broken:
        summary += f", {failed + broken} not formatted"
    print(summary, file=sys.stderr)
    if broken:
        return 2
    return 1 if failed or (dry and changed) else 0


def _unified_diff(old: str, new: str, path: str) -> str:
    """``diff -u`` of the two texts, ``path`` on both sides (``patch -p0`` applies it)."""
    import difflib

    lines = difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True), fromfile=path, tofile=path)
    return "".join(line if line.endswith("\n") else line + "\n\\ No newline at end of file\n" for line in lines)


def cmd_lsp(args: argparse.Namespace) -> int:
    try:  # pygls only here: the `lsp` extra, never on `check`'s import path
        from kprlang import lsp
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] not in ("pygls", "lsprotocol"):
            raise
        print(f"kprc lsp: the language server needs pygls ({e}); install `kprlang[lsp]`", file=sys.stderr)
        return 2
    if args.run is not None:
        try:
            read_run(args.run)
        except RunReadError as e:
            print(f"kprc lsp: --run {args.run}: {e}", file=sys.stderr)
            return 2
    return lsp.serve((args.host, args.port) if args.tcp else None, args.run)


BUILTIN_COMMANDS = ("check", "rules", "explain", "graph", "fmt", "lsp")
"""The commands of this package; any other (`kprc run`) comes from the ``kprlang.commands`` entry points."""


def _version() -> str:
    """The installed distribution's version (``pyproject.toml``), or that it is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kprlang")
    except PackageNotFoundError:
        return "(kprlang not installed: run from a source tree)"


def build_parser(plugins: bool = True) -> argparse.ArgumentParser:
    """The ``kprc`` parser; ``plugins`` False leaves out the entry points' commands (not looked up)."""
    p = argparse.ArgumentParser(
        prog="kprc",
        description="Knowledge-based Policy Recycling: check .kpr knowledge files, export their formula "
        "graphs, and run the robustness study they describe.",
    )
    p.add_argument("--version", action="version", version=f"kprc {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    c = sub.add_parser("check", help="lint .kpr files (fast; imports no torch)",
                       description="Parse and check .kpr files. Diagnostics are printed as "
                       "`path:line:col: CODE message` with the source line, as JSON, as GitHub Actions annotations "
                       "or as a SARIF 2.1.0 log. Exit 0 without errors, "
                       "1 with errors (or warnings under --strict), 2 when a file cannot be read.")
    c.add_argument("files", nargs="+", metavar="FILE", help=".kpr files to check")
    c.add_argument("--format", choices=("text", "json", "github", "sarif"), default="text",
                   help="text (default), json, github (GitHub Actions annotations) or sarif (SARIF 2.1.0)")
    c.add_argument("--strict", action="store_true", help="exit 1 on warnings too")
    c.add_argument("--run", metavar="DIR",
                   help="also report what each formula did in the finished run in DIR (the --out of `kprc run` "
                   "on this file): W301-W303 at the formulas, from its results.json")
    c.add_argument("--select", metavar="CODES",
                   help="show only these codes: comma-separated codes or prefixes, e.g. W2 or E1,W204 (default: ALL)")
    c.add_argument("--ignore", metavar="CODES",
                   help="leave out these codes or prefixes, e.g. W204,W205 or W20; the longest matching "
                   "--select/--ignore prefix decides. Errors left out still exit 1")
    c.set_defaults(func=cmd_check)

    r = sub.add_parser("rules", help="list every diagnostic code", description="List every diagnostic code "
                       "with its name and meaning. Warnings can be silenced with `# noqa: CODE` at the end of "
                       "a line, `# kprc: allow CODE` on a line of its own, or `kprc check --ignore CODE`.")
    r.add_argument("--format", choices=("text", "json"), default="text")
    r.set_defaults(func=cmd_rules)

    x = sub.add_parser("explain", help="explain a diagnostic code, with an example and its fix",
                       description="Explain one diagnostic code (E102) or rule name (undefined-task): what it checks, "
                       "why it matters, a file that triggers it and the same file fixed, as Markdown or JSON. "
                       "Exit 2 for an unknown code, with the nearest ones.")
    x.add_argument("code", metavar="CODE", help="a code such as W204, or a rule name such as subsumed-formula")
    x.add_argument("--format", choices=("text", "json"), default="text", help="text (Markdown, default) or json")
    x.set_defaults(func=cmd_explain)

    g = sub.add_parser("graph", help="export the formula graphs of a rule set",
                       description="Export the logical graphs (paper section 3.1) of one rule set: DOT, "
                       "networkx node-link JSON keyed by formula name, or a PNG drawing.")
    g.add_argument("file", metavar="FILE")
    g.add_argument("--rules", metavar="NAME", help="rule set to export (default: the one with most formulas)")
    g.add_argument("--format", choices=("dot", "json", "png"), default="dot", help="default: dot")
    g.add_argument("-o", "--output", metavar="PATH",
                   help="write here (default: stdout; for png FILE-STEM.RULES.png in the current directory)")
    g.set_defaults(func=cmd_graph)

    f = sub.add_parser("fmt", help="format .kpr files in place (one canonical layout)",
                       description="Rewrite .kpr files in the one layout of the language (see kprlang/fmt.py), "
                       "atomically, keeping every comment. A file is written only when its formatted text "
                       "parses to the same program with the same comments. Exit 0 when every file is "
                       "formatted; 1 when a file has syntax errors (their diagnostics are printed), cannot be "
                       "formatted safely, or, under --check or --diff, would change; 2 when a file cannot be read.")
    f.add_argument("files", nargs="+", metavar="FILE", help=".kpr files to format")
    f.add_argument("--check", action="store_true", help="write nothing; list the files that would change")
    f.add_argument("--diff", action="store_true", help="write nothing; print a unified diff of each change")
    f.set_defaults(func=cmd_fmt)

    s = sub.add_parser("lsp", help="the language server for editors (stdio; needs the `lsp` extra)",
                       description="Serve the Language Server Protocol for .kpr files: diagnostics as you type, "
                       "hover, go to definition, completion, document symbols, formatting. On stdin/stdout, "
                       "as editors start it, or on TCP with --tcp.")
    s.add_argument("--tcp", action="store_true", help="listen on TCP instead of stdio")
    s.add_argument("--host", default="127.0.0.1", help="TCP address (default: 127.0.0.1)")
    s.add_argument("--port", type=int, default=2087, help="TCP port (default: 2087)")
    s.add_argument("--run", metavar="DIR", help="also show what each formula did in the finished run in DIR "
                   "(W301-W303 on the file it ran, as `kprc check --run`)")
    s.set_defaults(func=cmd_lsp)

    if plugins:
        commands = {e.name: e for e in entry_points(group="kprlang.commands")}  # one per name, whoever installed it
        for entry in commands.values():  # `kprc run` lives in the runtime package
            entry.load()(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    # `kprc check` and `kprc graph` neither look up nor import the entry points' commands (0.2 s)
    parser = build_parser(plugins=command not in BUILTIN_COMMANDS)
    args = parser.parse_args(argv)
    _escape_unencodable_output()
    try:
        rc = args.func(args)
        sys.stdout.flush()  # here, not at exit, where a closed pipe would print a traceback-like message
    except BrokenPipeError:
        _stdout_to_devnull()
        return 141
    except OSError as e:  # a file that cannot be read or written: one line naming it, never a traceback
        where = f"{e.filename}: " if e.filename else ""
        print(f"kprc {args.command}: {where}{e.strerror or e}", file=sys.stderr)
        return 1
    return rc


def _escape_unencodable_output() -> None:
    """Write the characters the console's encoding cannot show (``PYTHONIOENCODING=ascii``, a latin-1
    terminal) as backslash escapes instead of failing on them; files are written in UTF-8 regardless."""
    for stream in (sys.stdout, sys.stderr):
        if isinstance(stream, io.TextIOWrapper) and stream.errors == "strict":
            stream.reconfigure(errors="backslashreplace")


def _stdout_to_devnull() -> None:
    """After the reader of stdout went away: point stdout at /dev/null, so that flushing what is still
    buffered at exit raises nothing."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, io.UnsupportedOperation):  # stdout is not a file (a test's capture)
        pass


if __name__ == "__main__":
    sys.exit(main())
