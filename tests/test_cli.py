"""`kprc` as a user runs it: exit codes, formats, graph export, and what `check` must never do."""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT
from kprlang.cli import main
from kprlang.fmt import format_text

KNOWLEDGE = sorted(str(p) for p in (ROOT / "knowledge").glob("*.kpr"))
OK = 'env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\ntask T1 "a" { reward = reach(shape=star) }\n'


def test_check_all_knowledge_files_exits_0(capsys):
    assert main(["check", *KNOWLEDGE]) == 0
    assert "5 files checked: 0 errors, 0 warnings" in capsys.readouterr().err


def test_exit_codes_and_strict(tmp_path, capsys):
    warn = tmp_path / "warn.kpr"
    warn.write_text(OK + "rules h { r: TM }\n")  # W205: T1 unused
    assert main(["check", str(warn)]) == 0
    assert main(["check", "--strict", str(warn)]) == 1
    assert main(["check", "--strict", "--ignore", "W205", str(warn)]) == 0
    err = tmp_path / "err.kpr"
    err.write_text(OK + "rules h { r: TM -> T2 }\n")
    assert main(["check", str(err)]) == 1
    assert main(["check", str(tmp_path / "missing.kpr")]) == 2
    assert main(["check", "--ignore", "W999", str(warn)]) == 2
    with pytest.raises(SystemExit) as e:
        main(["check"])
    assert e.value.code == 2


def test_json_format(tmp_path, capsys):
    f = tmp_path / "err.kpr"
    f.write_text(OK + "rules h { r: TM -> T1 & T2 }\n")
    main(["check", "--format", "json", str(f)])
    (d,) = json.loads(capsys.readouterr().out)
    assert d == {"file": str(f), "line": 4, "column": 25, "end_line": 4, "end_column": 27, "code": "E102",
                 "name": "undefined-task", "severity": "error", "message": "undefined task 'T2'",
                 "hint": "declared tasks: T1, TM", "labels": []}


def test_huge_and_binary_files_get_e002(tmp_path, capsys):
    from kprlang.parser import MAX_BYTES

    huge = tmp_path / "huge.kpr"
    with huge.open("wb") as fh:
        fh.truncate(MAX_BYTES + 1)
    binary = tmp_path / "bin.kpr"
    binary.write_bytes(bytes(range(256)))
    assert main(["check", "--format", "json", str(huge), str(binary), str(tmp_path)]) == 2
    codes = [d["code"] for d in json.loads(capsys.readouterr().out)]
    assert codes == ["E002", "E002", "E002"]


def test_graph_json_dot_png(tmp_path, capsys):
    gg = str(ROOT / "knowledge" / "goalgrid.kpr")
    assert main(["graph", gg, "--rules", "high", "--format", "json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert list(data) == [f"r{i}" for i in range(1, 13)]
    r1 = data["r1"]
    assert [n["kind"] for n in r1["nodes"]] == ["op", "task", "op", "task", "task", "state"]
    assert len(r1["edges"]) == 4 + 5 and r1["graph"]["formula"] == "TM -> T1 & T5"
    assert main(["graph", gg, "--rules", "low", "--format", "json"]) == 0  # a sampled level: its draws' formulas
    assert list(json.loads(capsys.readouterr().out)) == ["r3", "r5", "r7", "r9"]
    assert main(["graph", gg, "--format", "dot"]) == 0
    dot = capsys.readouterr().out
    assert dot.startswith('graph "high"') and dot.count("subgraph") == 12
    png = tmp_path / "g.png"
    assert main(["graph", gg, "--rules", "moderate", "--format", "png", "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["graph", gg, "--rules", "nope"]) == 2


def test_help_is_complete(capsys):
    for argv in (["--help"], ["check", "--help"], ["graph", "--help"], ["run", "--help"], ["rules", "--help"],
                 ["explain", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
    out = capsys.readouterr().out
    for word in ("--strict", "--format", "--rules", "--budget", "--device", "--out", "--seed", "noqa"):
        assert word in out


def test_check_imports_no_torch_nor_the_runtime_runs_no_rule_and_loads_no_checkpoint(tmp_path):
    probe = tmp_path / "probe_rules.py"
    probe.write_text(f"open({str(tmp_path / 'IMPORTED')!r}, 'w').close()\ndef f(obs): return obs\n")
    (tmp_path / "t2.pt").write_bytes(b"not a checkpoint")
    kpr = tmp_path / "f.kpr"
    kpr.write_text(OK + 'task T2 "b" { policy = checkpoint("t2.pt") }\ntask T3 "c" { policy = rule("probe_rules:f") }\n'
                   "rules h { r: TM -> T1 & T2 & T3 }\n")
    code = ("import sys; from kprlang.cli import main; rc = main(['check', '--strict', sys.argv[1]]);"
            "assert 'torch' not in sys.modules, 'torch imported';"
            "assert not [m for m in sys.modules if m.split('.')[0] in ('runtime', 'networkx', 'pygments', 'pygls', 'lsprotocol')], 'runtime imported';"
            "sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(kpr)], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not (tmp_path / "IMPORTED").exists()


# ---- hostile inputs (issue 8): bounded reads, no traceback ---------------------------------------

_CHECK_JSON = [sys.executable, "-m", "kprlang.cli", "check", "--format", "json"]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_fifo_and_dev_zero_are_e002_without_reading_them(tmp_path):
    """A FIFO is refused before it is opened (opening one blocks until a writer comes) and a symlink
    to /dev/zero is refused without reading (st_size is 0 for both); the other files are still checked."""
    fifo = tmp_path / "pipe.kpr"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.kpr"
    zero.symlink_to("/dev/zero")
    bad = tmp_path / "bad.kpr"
    bad.write_text(OK + "rules h { r: TM -> T1 & T2 }\n")
    r = subprocess.run([*_CHECK_JSON, str(fifo), str(zero), str(bad)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    got = [(d["file"], d["code"], d["message"]) for d in json.loads(r.stdout)]
    assert got == [(str(fifo), "E002", "is a FIFO (named pipe), not a regular file"),
                   (str(zero), "E002", "is a character device, not a regular file"),
                   (str(bad), "E102", "undefined task 'T2'")]


def test_read_stops_after_the_limit_whatever_st_size_says(tmp_path, monkeypatch):
    """The guard reads at most MAX_BYTES + 1 bytes: a file that grows (or claims 0 bytes, as /proc files
    do) is still refused as too large."""
    from kprlang import parser

    f = tmp_path / "big.kpr"
    f.write_bytes(b"# " + b"x" * 200 + b"\n")
    monkeypatch.setattr(parser, "MAX_BYTES", 100)
    reads: list[int] = []
    real = parser._read_at_most
    monkeypatch.setattr(parser, "_read_at_most", lambda fh, n: reads.append(n) or real(fh, n))
    real_fstat = os.fstat
    monkeypatch.setattr(parser.os, "fstat", lambda fd: os.stat_result((*real_fstat(fd)[:6], 0, *real_fstat(fd)[7:])))
    with pytest.raises(parser.SourceError) as e:
        parser.read_source(f)
    assert reads == [101] and e.value.diagnostic.code == "E002" and "larger than" in e.value.diagnostic.message


def _many_formulas(tmp_path) -> Path:
    f = tmp_path / "many.kpr"
    f.write_text(OK + "rules h {\n" + "".join(f"  r{i}: TM -> T1 & !T1 | T1\n" for i in range(3000)) + "}\n")
    return f


def test_graph_into_a_closed_pipe_exits_without_a_traceback(tmp_path):
    f = _many_formulas(tmp_path)  # ~1 MB of DOT: more than a pipe holds
    for argv in (["graph", str(f)], ["check", "--format", "json", str(f)]):
        p = subprocess.Popen([sys.executable, "-m", "kprlang.cli", *argv], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE)
        first = p.stdout.readline()  # what `| head -1` reads, then it goes away
        p.stdout.close()
        err = p.stderr.read().decode()
        assert p.wait(timeout=60) == 141, err
        assert first and "Traceback" not in err and "BrokenPipeError" not in err and "Exception ignored" not in err


def test_head_1_in_a_shell_pipe(tmp_path):
    f = _many_formulas(tmp_path)
    r = subprocess.run(f"{shlex.quote(sys.executable)} -m kprlang.cli graph {shlex.quote(str(f))} | head -1",
                       shell=True, capture_output=True, text=True, timeout=60)
    assert r.stdout == 'graph "h" {\n' and r.stderr == ""


def test_a_checker_bug_on_one_file_loses_nothing_of_the_others(tmp_path, capsys, monkeypatch):
    from kprlang import cli

    real = cli.compile_file

    def compile_file(path, ignore=()):
        if path.endswith("boom.kpr"):
            raise RuntimeError("boom")
        return real(path, ignore)

    monkeypatch.setattr(cli, "compile_file", compile_file)
    bad = tmp_path / "bad.kpr"
    bad.write_text(OK + "rules h { r: TM -> T1 & T2 }\n")
    (tmp_path / "boom.kpr").write_text(OK)
    assert main(["check", "--format", "json", str(tmp_path / "boom.kpr"), str(bad)]) == 2
    out, err = capsys.readouterr()
    assert [d["code"] for d in json.loads(out)] == ["E102"]
    assert "internal error while checking" in err and "boom.kpr" in err and "RuntimeError: boom" in err


def test_check_leaves_the_garbage_collector_as_it_was(tmp_path, capsys):
    import gc

    f = tmp_path / "ok.kpr"
    f.write_text(OK + "rules h { r: TM -> T1 }\n")
    assert gc.isenabled()
    assert main(["check", str(f)]) == 0 and gc.isenabled()
    gc.disable()
    try:
        assert main(["check", str(f)]) == 0 and not gc.isenabled()
    finally:
        gc.enable()


def test_end_of_file_error_span_ends_on_its_line(tmp_path, capsys):
    f = tmp_path / "eof.kpr"
    f.write_text(OK + 'task T2 "b" { reward = 10 * reach(shape=star) - 1\n\n# trailing comment\n')
    assert main(["check", "--format", "json", str(f)]) == 1
    (d,) = json.loads(capsys.readouterr().out)
    line = (OK + 'task T2 "b" { reward = 10 * reach(shape=star) - 1').split("\n")[-1]
    assert (d["code"], d["line"], d["column"], d["end_line"], d["end_column"]) == ("E001", 4, len(line) + 1, 4,
                                                                                     len(line) + 1)


def test_json_output_is_what_json_dumps_writes():
    """render_json writes the text of json.dumps(indent=2) itself (the json module's indenting encoder
    is pure Python)."""
    from kprlang import compile_text
    from kprlang.diagnostics import render_json

    texts = [p.read_text(encoding="latin-1") for p in sorted((ROOT / "tests" / "golden").glob("*.kpr"))
             if p.stat().st_size < 10_000]
    texts += ["", 'env goalgrid "\\u00e9\\x"', 'task T "é\u2028\\\\" {', OK + "rules h { r: TM -> T9 }  # noqa: W204\n"]
    seen = 0
    for text in texts:
        diags = compile_text(text, 'dir ü/"x".kpr').diagnostics
        assert render_json(diags) == json.dumps([d.to_json() for d in diags], indent=2)
        seen += len(diags)
    assert seen > 40


def test_an_ascii_console_gets_backslash_escapes_never_a_traceback(tmp_path):
    """PYTHONIOENCODING=ascii (a console that cannot show the file's characters): every output format
    writes what it cannot encode as backslash escapes; `fmt` still writes its files in UTF-8."""
    bad = tmp_path / "é.kpr"
    bad.write_text('env goalgrid\nmain TM "Stern – é" { reward = 10 * reach(color=orange) - 1 }\n'
                   'task T1 "a" { reward = undefiné(shape=star) }\n', encoding="utf-8")
    messy = tmp_path / "ü.kpr"
    messy_text = OK.replace('"m"', '"Stern – é"').replace("{ reward", "{   reward")
    messy.write_text(messy_text, encoding="utf-8")
    env = {**os.environ, "PYTHONIOENCODING": "ascii"}
    for argv, rc in ((["check", str(bad)], 1), (["check", "--format", "github", str(bad)], 1),
                     (["check", "--format", "sarif", str(bad)], 1), (["fmt", str(bad)], 1),
                     (["fmt", "--diff", str(messy)], 1), (["fmt", "--check", str(messy)], 1), (["fmt", str(messy)], 0)):
        r = subprocess.run([sys.executable, "-m", "kprlang.cli", *argv], capture_output=True, env=env, timeout=60)
        out, err = r.stdout.decode("ascii"), r.stderr.decode("ascii")  # nothing but ASCII reaches the console
        assert r.returncode == rc and "Traceback" not in err, (argv, err)
        if argv[0] == "check" and argv[1] != "--format":
            assert "\\xe9.kpr:3:" in out and "undefin\\xe9(" in out
        if "--diff" in argv:
            assert '+main TM "Stern \\u2013 \\xe9" { reward' in out
        if "--check" in argv:
            assert "would reformat" in out and "\\xfc.kpr" in out
    assert messy.read_text(encoding="utf-8") == format_text(messy_text, str(messy))


def test_an_output_path_that_cannot_be_written_is_one_line_naming_it(tmp_path, capsys, monkeypatch):
    """`graph -o`, `fmt` and the plugin commands' outputs: exit 1 and the path with its cause, no
    traceback (a folder on the way that is a file was a FileExistsError naming only the folder)."""
    blocker = tmp_path / "notes"
    blocker.write_text("a file, not a folder\n")
    (tmp_path / "a.kpr").write_text(OK + "rules h { r1: TM -> T1 }\n")
    assert main(["graph", str(tmp_path / "a.kpr"), "-o", str(blocker / "g.dot")]) == 1
    err = capsys.readouterr().err
    assert err == f"kprc graph: {blocker}: is a file, not a directory\n"
    assert blocker.read_text() == "a file, not a folder\n"

    messy = tmp_path / "messy.kpr"
    messy.write_text(OK.replace("main TM", "main   TM"))

    def refuse(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr("kprlang.files.write_bytes_atomic", refuse)
    assert main(["fmt", str(messy)]) == 1
    assert capsys.readouterr().err == f"kprc fmt: {messy}: Permission denied\n"
    assert "main   TM" in messy.read_text()


def test_version_is_the_installed_distributions():
    from importlib.metadata import version

    done = subprocess.run([sys.executable, "-m", "kprlang.cli", "--version"], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == f"kprc {version('kprlang')}"


def test_colour_follows_no_color_force_color_and_the_terminal(tmp_path):
    import io
    import re

    from kprlang.compiler import compile_text
    from kprlang.diagnostics import render_text, use_color

    class Tty:
        def isatty(self) -> bool:
            return True

    assert use_color(Tty(), {}) and not use_color(Tty(), {"TERM": "dumb"})
    assert not use_color(Tty(), {"NO_COLOR": "1", "FORCE_COLOR": "1"})  # NO_COLOR wins
    assert use_color(Tty(), {"NO_COLOR": ""})  # an empty NO_COLOR is unset
    assert use_color(io.StringIO(), {"FORCE_COLOR": "1"}) and not use_color(io.StringIO(), {})
    text = 'env goalgrid "kpr/GoalGrid-v0" {}\nmain TM "x" { reward = bogus }\n'
    (d,) = compile_text(text, "t.kpr").errors
    plain, coloured = render_text(d, text), render_text(d, text, color=True)
    assert "\x1b[" not in plain and "\x1b[1;31mE105\x1b[0m" in coloured
    assert re.sub(r"\x1b\[[0-9;]*m", "", coloured) == plain  # the same text, only painted
    path = tmp_path / "t.kpr"
    path.write_text(text)
    env = {k: v for k, v in os.environ.items() if k not in ("NO_COLOR", "FORCE_COLOR")}
    check = [sys.executable, "-m", "kprlang.cli", "check", str(path)]
    assert "\x1b[1;31mE105" in subprocess.run(check, capture_output=True, text=True, env={**env, "FORCE_COLOR": "1"}).stdout
    assert "\x1b[" not in subprocess.run(check, capture_output=True, text=True, env={**env, "NO_COLOR": "1"}).stdout
    assert "\x1b[" not in subprocess.run(check, capture_output=True, text=True, env=env).stdout  # a pipe: no colour
