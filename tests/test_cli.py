"""`kprc` as a user runs it: exit codes, formats, graph export, and what `check` must never do."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kprlang.cli import main

ROOT = Path(__file__).parent.parent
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
                 "hint": "declared tasks: T1, TM"}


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
    assert main(["graph", gg, "--rules", "low", "--format", "json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert list(data) == ["r1", "r9"]
    r1 = data["r1"]
    assert [n["kind"] for n in r1["nodes"]] == ["op", "task", "op", "task", "task", "state"]
    assert len(r1["edges"]) == 4 + 5 and r1["graph"]["formula"] == "TM -> T1 & T5"
    assert main(["graph", gg, "--format", "dot"]) == 0
    dot = capsys.readouterr().out
    assert dot.startswith('graph "high"') and dot.count("subgraph") == 12
    png = tmp_path / "g.png"
    assert main(["graph", gg, "--rules", "moderate", "--format", "png", "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["graph", gg, "--rules", "nope"]) == 2


def test_help_is_complete(capsys):
    for argv in (["--help"], ["check", "--help"], ["graph", "--help"], ["run", "--help"], ["rules", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
    out = capsys.readouterr().out
    for word in ("--strict", "--format", "--rules", "--budget", "--device", "--out", "--seed", "noqa"):
        assert word in out


def test_check_imports_no_torch_runs_no_rule_and_loads_no_checkpoint(tmp_path):
    probe = tmp_path / "probe_rules.py"
    probe.write_text(f"open({str(tmp_path / 'IMPORTED')!r}, 'w').close()\ndef f(obs): return obs\n")
    (tmp_path / "t2.pt").write_bytes(b"not a checkpoint")
    kpr = tmp_path / "f.kpr"
    kpr.write_text(OK + 'task T2 "b" { policy = checkpoint("t2.pt") }\ntask T3 "c" { policy = rule("probe_rules:f") }\n'
                   "rules h { r: TM -> T1 & T2 & T3 }\n")
    code = ("import sys; from kprlang.cli import main; rc = main(['check', '--strict', sys.argv[1]]);"
            "assert 'torch' not in sys.modules, 'torch imported'; sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(kpr)], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not (tmp_path / "IMPORTED").exists()
