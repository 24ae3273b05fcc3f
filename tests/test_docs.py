"""The documentation site (docs/, Sphinx + MyST) builds without a warning, its generated pages cover
every diagnostic code and environment, and every hand-written ``kpr`` block in it checks clean."""

from __future__ import annotations

import re

import pytest

from conftest import ROOT
from kprlang import compile_text
from kprlang.rules import RULES
from kprlang.registry import ENVIRONMENTS

DOCS = ROOT / "docs"
GENERATED = ("diagnostics", "reference/environments.md")
"""What docs/_ext/kprdocs.py writes at build time (git ignores it)."""


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # Sphinx 9's notices to MyST, not ours
def test_the_site_builds_without_a_warning(tmp_path):
    from sphinx.cmd.build import build_main

    out = tmp_path / "html"
    assert build_main(["-W", "-q", "-b", "html", "-d", str(tmp_path / "doctrees"), str(DOCS), str(out)]) == 0
    assert {p.stem for p in (out / "diagnostics").glob("*.html")} == {*RULES, "index"}
    environments = (out / "reference" / "environments.html").read_text(encoding="utf-8")
    assert all(f'id="env-{name}"' in environments for name in ENVIRONMENTS)
    assert "E111 formula 'r1' cannot hold while TM holds" in (out / "diagnostics" / "E111.html").read_text(encoding="utf-8")


def test_every_hand_written_kpr_block_checks_clean():
    pages = [p for p in DOCS.rglob("*.md") if not any(p.relative_to(DOCS).as_posix().startswith(g) for g in GENERATED)]
    blocks = [(p, b) for p in pages for b in re.findall(r"```kpr\n(.*?)```", p.read_text(encoding="utf-8"), re.S)]
    assert blocks, "the docs have no kpr block any more: update this test"
    for page, block in blocks:
        diags = compile_text(block, str(page)).diagnostics
        assert diags == (), f"{page.relative_to(ROOT)}: {[d.code for d in diags]}"
