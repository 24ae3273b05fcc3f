"""A non-editable install works: the grammar ships inside the wheel and `kprc check` runs from it."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).parent.parent


def test_wheel_ships_the_grammar_and_checks_from_it(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(ROOT),
                    "-w", str(tmp_path)], check=True, capture_output=True)
    (wheel,) = tmp_path.glob("kprlang-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "kprlang/grammars/kpr.lark" in names and "runtime/experiment.py" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import sys, kprlang; assert kprlang.__file__.startswith(sys.argv[1]), kprlang.__file__;"
            "from kprlang.cli import main; sys.exit(main(['check', sys.argv[2]]))")
    r = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}",
                        str(site), str(ROOT / "knowledge" / "goalgrid.kpr")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
