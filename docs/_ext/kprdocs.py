"""Pages generated from the code at build time: one page per diagnostic code (`kprlang.rules.RULES`: its example compiled here, with the output `kprc check` gives,
and its fixed file, which must check clean) and one page of the built-in environments' vocabularies
(`kprlang.vocab`). A code whose example does not report it, or whose fixed file does not check clean,
fails the build."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

from sphinx.application import Sphinx
from sphinx.errors import ExtensionError

from kprlang import registry
from kprlang.compiler import compile_text
from kprlang.diagnostics import render_text
from kprlang.rules import RULES
from kprlang.vocab import EnvVocab


def _write(path: Path, text: str) -> None:
    """Write only when the text changed, so an incremental build re-reads only what changed."""
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")


def _compiled(text: str, files: tuple[str, ...]) -> tuple[str, list[str]]:
    """``kprc check example.kpr`` of ``text`` as a user sees it (each diagnostic rendered) and the codes
    it reports, compiled in an empty folder holding only ``files`` (the checkpoints it expects)."""
    with tempfile.TemporaryDirectory() as folder, contextlib.chdir(folder):
        for name in files:
            (Path(folder) / name).parent.mkdir(parents=True, exist_ok=True)
            (Path(folder) / name).write_bytes(b"")
        diags = compile_text(text, "example.kpr").diagnostics
    return "\n\n".join(render_text(d, text) for d in diags), [d.code for d in diags]


def _language(text: str) -> str:
    """``kpr`` where the project's lexer reads ``text`` without an error token, else ``text`` (a
    syntax-error example, shown as it is)."""
    from pygments.token import Error

    from kprlang.highlight import KprLexer

    return "text" if any(kind is Error for kind, _ in KprLexer().get_tokens(text)) else "kpr"


def diagnostic_page(code: str) -> str:
    rule = RULES[code]
    lines = [f"# {code} {rule.name}", "", f"**{rule.severity}**: {rule.summary}.", "", "## Why", "", rule.why, "",
             "## How to fix it", "", rule.fix, ""]
    if rule.example is not None:
        output, found = _compiled(rule.example, rule.files)
        if code not in found:
            raise ExtensionError(f"the example of {code} reports {found}, not {code}")
        if _compiled(rule.fixed, rule.files)[1]:
            raise ExtensionError(f"the fixed file of {code} does not check clean: {_compiled(rule.fixed, rule.files)[0]}")
        lines += ["## Example", "", f"```{_language(rule.example)}", rule.example.rstrip("\n"), "```", "", "`kprc check example.kpr`:", "",
                  "```text", output, "```", "", "Fixed:", "", "```kpr", rule.fixed.rstrip("\n"), "```", ""]
    lines += [f"Suppress it on one line with `# noqa: {code}`, in a whole file with `# kprc: allow {code}`, "
              f"or everywhere with `kprc check --ignore {code}`; `kprc explain {code}` prints this page.", ""]
    return "\n".join(lines)


def diagnostics_index() -> str:
    lines = ["# Diagnostics", "", "Every code `kprc check` reports, its severity and what it checks. Errors (E) stop "
             "`kprc run`; warnings (W) do not. Each page says why the rule matters and how to fix it, with an "
             "example compiled when these pages were built.", "", "| code | name | what it checks |", "|---|---|---|"]
    lines += [f"| [{c}]({c}.md) | {r.name} | {r.summary} |" for c, r in RULES.items()]
    lines += ["", "```{toctree}", ":hidden:", "", *RULES, "```", ""]
    return "\n".join(lines)


def _cell(text: str) -> str:
    """Text for one cell of a Markdown table: one line, its pipes escaped."""
    return " ".join(text.split()).replace("|", "\\|")


def _vocabulary(v: EnvVocab) -> list[str]:
    lines = [f"## `env {v.name}`", "", " ".join(v.doc.split()), "", f"Gymnasium id `{v.gym_id}`; default learner "
             f"`{v.default_learner}`; the study's eps {v.eps:g}; attacks {', '.join(v.attacks)}.", "",
             "Actions: " + ", ".join(f"`{a}`" for a in v.action_meanings) + ".", "", "| event | arguments | kind | meaning |",
             "|---|---|---|---|"]
    for e in v.events:
        args = "; ".join(f"`{a.name}`: " + (", ".join(f"`{x}`" for x in a.values) if a.values else f"any {a.type}")
                         for a in e.args) or "none"
        lines.append(f"| `{e.name}` | {args} | {e.kind} | {_cell(e.doc)} |")
    lines += ["", "| setting | type | default | meaning |", "|---|---|---|---|"]
    for p in v.params:
        kind = p.type + (" list" if p.is_list else "") + (f" ({', '.join(map(str, p.values))})" if p.values else "")
        lines.append(f"| `{p.name}` | {kind} | `{p.default!r}` | {_cell(p.doc)} |")
    if v.failure_modes:
        lines += ["", "Failure modes the report counts: " + "; ".join(f"`{n}`: {d}" for n, d in v.failure_modes) + "."]
    return lines + [""]


def environments_page() -> str:
    lines = ["# Environment vocabularies", "", "What each built-in `env` accepts: its events (the terms of a "
             "reward), its settings, its actions. `kprc check` validates a file against these without importing "
             "the environment.", ""]
    for v in registry.ENVIRONMENTS.values():
        lines += _vocabulary(v)
    return "\n".join(lines)


def generate(app: Sphinx) -> None:
    src = Path(app.srcdir)
    for code in RULES:
        _write(src / "diagnostics" / f"{code}.md", diagnostic_page(code))
    _write(src / "diagnostics" / "index.md", diagnostics_index())
    _write(src / "reference" / "environments.md", environments_page())


def setup(app: Sphinx) -> dict:
    app.connect("builder-inited", generate)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
