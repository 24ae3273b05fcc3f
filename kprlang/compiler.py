"""The front end in one call: read, parse, check, lower. Imports no torch.

`compile_text` holds off the cyclic garbage collector's full passes (`full_collections_paused`). The
front end makes some 50 objects per task and no cyclic garbage, so the collector frees nothing, and
its full passes over a growing heap (one each time the heap grows by a quarter) made compiling
superlinear: by `benchmarks/bench_compile.py`, 20,000 formulas took 2.3 to 3 times as long as 10,000,
and an editor's re-check of a 1,000-line file paid them too. Its young collections still run: with
the collector off altogether, its first pass afterwards went over all that the compile had made at
once (31 ms after 10,000 formulas, 83 ms after 20,000), more than the young passes cost on the way.
"""

from __future__ import annotations

import gc
import threading
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Iterable, Iterator

from pydantic import BaseModel, ConfigDict

from kprlang.ast import File
from kprlang.check import check
from kprlang.diagnostics import Diagnostic, suppressed
from kprlang.ir import Program
from kprlang.parser import SourceError, read_source
from kprlang.recovery import parse_recovering


class Compiled(BaseModel):
    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)

    path: str
    source: str | None
    """The text, or None when the file could not be read (E002)."""
    program: Program | None
    """None when there is any error."""
    diagnostics: tuple[Diagnostic, ...]
    tree: File | None = None
    """The syntax tree, with its spans (what an editor navigates): after a syntax error, of what parsed
    (`kprlang.recovery`: the pieces skipped are missing, every other span is where it is); None when
    nothing parses or the file cannot be read."""

    @property
    def errors(self) -> tuple[Diagnostic, ...]:
        return tuple(d for d in self.diagnostics if d.severity == "error")

    @property
    def warnings(self) -> tuple[Diagnostic, ...]:
        return tuple(d for d in self.diagnostics if d.severity == "warning")


_GC_LOCK = threading.Lock()
_gc_holders = 0
_gc_thresholds = gc.get_threshold()
_NO_FULL_PASS = 1 << 30
"""The oldest generation's threshold while `full_collections_paused` holds: never reached."""
PAUSE_COLLECTOR_ABOVE = 64 * 1024
"""Characters above which `compile_text` pauses the collector's full passes (process-wide, for the
call): a 10,000-formula file (355 kB) parses 2.4x faster so, while a 1,000-line file (49 kB, an
editor's re-check) gains nothing measurable; smaller inputs leave the collector alone."""


@contextmanager
def full_collections_paused() -> Iterator[None]:
    """The cyclic garbage collector's full passes (of its oldest generation) held off for the duration:
    `compile_text` of an input above `PAUSE_COLLECTOR_ABOVE`, and `kprc check` (a process of its own)
    around all its files and their diagnostics. Nested and concurrent
    uses are counted across threads; the last one out restores the thresholds as they were. Whether
    the collector is enabled is left alone."""
    global _gc_holders, _gc_thresholds
    with _GC_LOCK:
        if _gc_holders == 0:
            _gc_thresholds = gc.get_threshold()
            gc.set_threshold(*_gc_thresholds[:2], _NO_FULL_PASS)
        _gc_holders += 1
    try:
        yield
    finally:
        with _GC_LOCK:
            _gc_holders -= 1
            if _gc_holders == 0:
                gc.set_threshold(*_gc_thresholds)


def compile_text(text: str, path: str = "<input>", ignore: Iterable[str] = ()) -> Compiled:
    """Compile source text; ``path`` names it in diagnostics and anchors relative checkpoint paths."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # lines as the parser counts them
    with full_collections_paused() if len(text) > PAUSE_COLLECTOR_ABOVE else nullcontext():
        try:
            parsed = parse_recovering(text, path)
            if parsed.file is None:
                return Compiled(path=path, source=text, program=None, diagnostics=tuple(parsed.errors))
            file = parsed.file
            program, diags = check(file)
        except SourceError as e:
            return Compiled(path=path, source=text, program=None, diagnostics=(e.diagnostic,))
        if parsed.errors:  # the checks of what parsed, less what the cut pieces would make them say
            starts = [0] + [i + 1 for i, c in enumerate(text) if c == "\n"]
            diags = sorted([*parsed.errors, *(d for d in diags if not parsed.misleads(
                d, starts[d.span.line - 1] + d.span.col - 1 if d.span.line <= len(starts) else len(text)))],
                key=lambda d: (d.span.line, d.span.col, d.code))
            program = None
        return Compiled(path=path, source=text, program=program,
                        diagnostics=tuple(suppressed(diags, file.comments, ignore)), tree=file)


def compile_file(path: str | Path, ignore: Iterable[str] = ()) -> Compiled:
    try:
        text = read_source(path)
    except SourceError as e:
        return Compiled(path=str(path), source=None, program=None, diagnostics=(e.diagnostic,))
    return compile_text(text, str(path), ignore)
