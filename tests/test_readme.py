"""README.md's `kpr` code blocks are whole files that check clean: an example a reader copies works as
it is (a fragment would be marked ```text instead)."""

from __future__ import annotations

import re

from conftest import ROOT
from kprlang.compiler import compile_text

README = ROOT / "README.md"


def test_every_kpr_block_of_the_readme_checks_without_errors():
    text = README.read_text(encoding="utf-8")
    blocks = re.findall(r"^```kpr\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)
    assert blocks, "README.md has no ```kpr block any more: update this test"
    for i, block in enumerate(blocks):
        result = compile_text(block, f"README.md kpr block {i + 1}")
        assert not result.diagnostics, [f"{d.code} {d.message}" for d in result.diagnostics]


def test_the_tours_check_output_is_what_kprc_check_prints():
    """The tour's ```text block is `kprc check` of its file with the two mistakes it names (`shape=sta`,
    `r2: TM -> T3`): a change to a message or a hint shows here."""
    from kprlang.diagnostics import render_text

    text = README.read_text(encoding="utf-8")
    tour = re.findall(r"^```kpr\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)[0]
    shown = re.search(r"it says:\n\n```text\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL).group(1)
    broken = tour.replace("shape=star", "shape=sta").replace("    r1: TM -> T1 & !T2\n", "    r1: TM -> T1 & !T2\n    r2: TM -> T3\n")
    result = compile_text(broken, "tour.kpr")
    assert "\n\n".join(render_text(d, broken) for d in result.diagnostics) + "\n" == shown
