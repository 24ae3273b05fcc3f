"""`kprc check --format sarif`: diagnostics as a SARIF 2.1.0 log, for code-scanning tools (GitHub code
scanning, the SARIF viewers of VS Code and Visual Studio).

One run: ``tool.driver`` is kprc with every rule of `kprlang.rules.RULES` (its summary as the short
description, why it matters as the full one, and its explanation, with the example and fix, as help);
each diagnostic is a result with its rule's id and index, its level, its message (and hint), and one
physical location. A file under the current directory is named by a relative URI on the base id
``%SRCROOT%``, which ``originalUriBaseIds`` maps to that directory; any other by an absolute ``file:``
URI. Columns count Unicode code points (``columnKind``), as the text and JSON forms do; ``endColumn``
is the column after the span, as SARIF defines it. ``tests/test_formats.py`` validates the log against
the official OASIS schema.
"""

from __future__ import annotations

import json
import os
from importlib import metadata
from pathlib import Path
from typing import Iterable
from urllib.parse import quote

from kprlang.ast import Span
from kprlang.diagnostics import Diagnostic, message_with_hint
from kprlang.explanations import to_markdown
from kprlang.rules import RULES

SCHEMA = "https://docs.oasis-open.org/sarif/sarif/v2.1.0/errata01/os/schemas/sarif-schema-2.1.0.json"
SRCROOT = "%SRCROOT%"
_INDEX = {code: i for i, code in enumerate(RULES)}


def to_sarif(diags: Iterable[Diagnostic], base: Path | None = None) -> dict:
    """The SARIF log of ``diags``; relative URIs are relative to ``base`` (default: the current
    directory)."""
    base = Path(os.path.abspath(base or Path.cwd()))
    driver: dict = {"name": "kprc"}
    if version := _version():
        driver["version"] = version
    driver["rules"] = [_rule(code) for code in RULES]
    return {
        "$schema": SCHEMA,
        "version": "2.1.0",
        "runs": [{
            "tool": {"driver": driver},
            "originalUriBaseIds": {SRCROOT: {"uri": base.as_uri() + "/"}},
            "columnKind": "unicodeCodePoints",
            "results": [_result(d, base) for d in diags],
        }],
    }


def render_sarif(diags: Iterable[Diagnostic], base: Path | None = None) -> str:
    return json.dumps(to_sarif(diags, base), indent=2, ensure_ascii=False)


def _rule(code: str) -> dict:
    rule = RULES[code]
    return {
        "id": code,
        "name": rule.name,
        "shortDescription": {"text": rule.summary},
        "fullDescription": {"text": rule.why},
        "help": {"text": rule.fix, "markdown": to_markdown(rule)},
        "defaultConfiguration": {"level": rule.severity},
    }


def _result(d: Diagnostic, base: Path) -> dict:
    result = {
        "ruleId": d.code,
        "ruleIndex": _INDEX[d.code],
        "level": d.severity,
        "message": {"text": message_with_hint(d)},
        "locations": [{"physicalLocation": _physical(d.span, base)}],
    }
    if d.labels:  # SARIF's secondary places: relatedLocations, each with its message
        result["relatedLocations"] = [{"id": i, "physicalLocation": _physical(x.span, base),
                                       "message": {"text": x.message}} for i, x in enumerate(d.labels)]
    return result


def _physical(s: Span, base: Path) -> dict:
    return {"artifactLocation": _artifact(s.file, base),
            "region": {"startLine": s.line, "startColumn": s.col, "endLine": s.end_line, "endColumn": s.end_col}}


def _artifact(file: str, base: Path) -> dict:
    """A relative URI on `SRCROOT` for a file under ``base``, else an absolute ``file:`` URI."""
    path = Path(os.path.abspath(file))
    try:
        relative = path.relative_to(base)
    except ValueError:
        return {"uri": path.as_uri()}
    return {"uri": quote(relative.as_posix()), "uriBaseId": SRCROOT}


def _version() -> str | None:
    """kprlang's version, or None when it runs from a source tree that is not installed."""
    try:
        return metadata.version("kprlang")
    except metadata.PackageNotFoundError:
        return None
