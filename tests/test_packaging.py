"""A non-editable install works: the grammar ships inside the wheel and `kprc check` runs from it, and
pygments finds the `kpr` lexer through its entry point; the compiler alone (no `run` extra) installs and checks without torch."""

import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT


@pytest.mark.e2e
def test_wheel_ships_the_grammar_and_checks_from_it(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(ROOT),
                    "-w", str(tmp_path)], check=True, capture_output=True)
    (wheel,) = tmp_path.glob("kprlang-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "kprlang/grammars/kpr.lark" in names and "runtime/study/__init__.py" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import sys, kprlang; assert kprlang.__file__.startswith(sys.argv[1]), kprlang.__file__;"
            "from kprlang.cli import main; sys.exit(main(['check', sys.argv[2]]))")
    r = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}",
                        str(site), str(ROOT / "knowledge" / "goalgrid.kpr")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    # the `kpr` lexer is found by pygments through the wheel's entry point, from the wheel's files
    code = ("import sys; from pygments.lexers import get_lexer_by_name, get_lexer_for_filename as by_file;"
            "lexer = get_lexer_by_name('kpr'); assert type(lexer) is type(by_file('x.kpr')), by_file('x.kpr');"
            "assert sys.modules[type(lexer).__module__].__file__.startswith(sys.argv[1])")
    r = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}",
                        str(site)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.e2e
def test_the_compiler_installs_and_checks_without_the_runtime(tmp_path):
    """`pip install .` with no extra: lark, pydantic and networkx only; `kprc check` works, `kprc run`
    says which extra it needs."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", str(ROOT)], capture_output=True, text=True)
    assert pip.returncode == 0, pip.stderr[-2000:]
    py = str(venv / "bin" / "python")
    missing = subprocess.run([py, "-c", "import importlib.util as u; print([m for m in ('torch', 'numpy', 'gymnasium', "
                              "'matplotlib') if u.find_spec(m)])"], capture_output=True, text=True, check=True)
    assert missing.stdout.strip() == "[]"
    files = sorted(str(p) for p in (ROOT / "knowledge").glob("*.kpr"))
    check = subprocess.run([str(venv / "bin" / "kprc"), "check", *files], capture_output=True, text=True, cwd=tmp_path)
    assert check.returncode == 0, check.stdout + check.stderr
    run = subprocess.run([str(venv / "bin" / "kprc"), "run", files[0]], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 2 and "pip install 'kprlang[run]'" in run.stderr


def test_the_constraints_pin_every_requirement_within_its_range():
    """constraints.txt (a CI run's `pip freeze`) pins each distribution pyproject.toml names, in the range
    it allows: a dependency added or re-ranged without regenerating the file fails here."""
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = [Requirement(r) for r in (*project["dependencies"], *(r for extra in project["optional-dependencies"].values()
                                                                  for r in extra))]
    pinned = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not NAME==VERSION"
            pinned[canonicalize_name(name)] = version
    for r in wanted:
        if canonicalize_name(r.name) == "kprlang":  # the test extra's own `kprlang[run, ...]`
            continue
        version = pinned.get(canonicalize_name(r.name))
        assert version is not None, f"constraints.txt pins no {r.name}: regenerate it (its header says how)"
        assert r.specifier.contains(version, prereleases=True), f"constraints.txt: {r.name}=={version} is not {r}"
