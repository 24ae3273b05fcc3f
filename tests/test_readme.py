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
