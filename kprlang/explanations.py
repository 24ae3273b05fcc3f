"""Looking up and rendering a diagnostic code's explanation (`kprlang.rules.RULES`): `kprc explain CODE`
(`find`, `near` for a code that names none, `to_markdown`, `to_json`) and SARIF's rule help."""

from __future__ import annotations

import difflib
import textwrap

from kprlang.rules import RULES, Rule


def find(query: str) -> Rule | None:
    """The rule a code (any case) or a name (``undefined-task``) names; None if none does."""
    q = query.strip()
    return RULES.get(q.upper()) or next((r for r in RULES.values() if r.name == q.lower()), None)


_LOOKALIKES = str.maketrans("OIL", "011")


def near(query: str, n: int = 5) -> list[str]:
    """The codes nearest ``query``: the code it spells with a letter for a digit (``E1O2``), those it
    starts (``E1`` -> E101, ...), else the closest codes and names."""
    q = query.strip().upper()
    if (digits := q[:1] + q[1:].translate(_LOOKALIKES)) in RULES:
        return [digits]
    if q and (started := [c for c in RULES if c.startswith(q)]):
        return started[:n]
    by_name = {r.name.upper(): r.code for r in RULES.values()}
    close = difflib.get_close_matches(q, [*RULES, *by_name], n=n, cutoff=0.5)
    return list(dict.fromkeys(by_name.get(c, c) for c in close))


def to_markdown(rule: Rule) -> str:
    """The explanation as Markdown (what `kprc explain` prints): what the rule checks, why it matters, an
    example and its fix."""
    out = [f"# {rule.code} {rule.name} ({rule.severity})", "", _para(_capital(rule.summary) + "."),
           "", "## Why it matters", "", _para(rule.why)]
    if rule.example is not None:
        out += ["", "## Example", ""]
        if rule.files:
            out += [_para(f"Next to {', '.join(f'`{f}`' for f in rule.files)}:"), ""]
        out += ["```kpr", rule.example.rstrip("\n"), "```"]
    out += ["", "## Fix", "", _para(rule.fix)]
    if rule.fixed is not None:
        out += ["", "```kpr", rule.fixed.rstrip("\n"), "```"]
    return "\n".join(out)


def to_json(rule: Rule) -> dict:
    """The explanation for machines (`kprc explain --format json`)."""
    return {"code": rule.code, "name": rule.name, "severity": rule.severity, "summary": rule.summary,
            "why": rule.why, "fix": rule.fix, "example": rule.example, "fixed": rule.fixed, "files": list(rule.files)}


def _capital(text: str) -> str:
    return text[:1].upper() + text[1:]


def _para(text: str) -> str:
    return textwrap.fill(text, width=100, break_on_hyphens=False, break_long_words=False)
