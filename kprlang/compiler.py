"""The front end in one call: read, parse, check, lower. Imports no torch."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from pydantic import BaseModel, ConfigDict

from kprlang.ast import File
from kprlang.check import check
from kprlang.diagnostics import Diagnostic, suppressed
from kprlang.ir import Program
from kprlang.parser import SourceError, parse_text, read_source


class Compiled(BaseModel):
    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)

    path: str
    source: str | None
    """The text, or None when the file could not be read (E002)."""
    program: Program | None
    """None when there is any error."""
    diagnostics: tuple[Diagnostic, ...]
    tree: File | None = None
    """The syntax tree, with its spans (what an editor navigates); None when the text does not parse."""

    @property
    def errors(self) -> tuple[Diagnostic, ...]:
        return tuple(d for d in self.diagnostics if d.severity == "error")

    @property
    def warnings(self) -> tuple[Diagnostic, ...]:
        return tuple(d for d in self.diagnostics if d.severity == "warning")


def compile_text(text: str, path: str = "<input>", ignore: Iterable[str] = ()) -> Compiled:
    """Compile source text; ``path`` names it in diagnostics and anchors relative checkpoint paths."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # lines as the parser counts them
    try:
        file = parse_text(text, path)
        program, diags = check(file)
    except SourceError as e:
        return Compiled(path=path, source=text, program=None, diagnostics=(e.diagnostic,))
    return Compiled(path=path, source=text, program=program,
                    diagnostics=tuple(suppressed(diags, file.comments, ignore)), tree=file)


def compile_file(path: str | Path, ignore: Iterable[str] = ()) -> Compiled:
    try:
        text = read_source(path)
    except SourceError as e:
        return Compiled(path=str(path), source=None, program=None, diagnostics=(e.diagnostic,))
    return compile_text(text, str(path), ignore)
