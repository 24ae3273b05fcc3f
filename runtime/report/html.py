"""report.html: the study's report as one self-contained page, what a researcher opens first.

The page is report.md rendered (markdown-it, CommonMark with tables), with a contents list linking
every section, every figure of ``figures/`` inlined as a PNG data URI (the file opens anywhere, mailed or
archived, without its folder), the run's settings, machine and package versions, and tables that sort
by a click on a column's header (a few lines of inline JavaScript; no file, font or script is fetched).
Once the page has loaded, its script marks its ``<body>`` with ``data-ready="1"`` and
``data-figures-ok="N/M"`` (figures with pixels, of those on the page), which tests/test_report_html.py reads from a headless
browser's DOM.
"""

from __future__ import annotations

import base64
import html
import re

from markdown_it import MarkdownIt

from runtime.results import Results

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 78rem; padding: 1rem 2rem; color: #222; }
nav { background: #f5f5f7; border: 1px solid #ddd; padding: .5rem 1rem; margin-bottom: 1rem; }
nav ol { columns: 2; margin: .3rem 0; }
table { border-collapse: collapse; margin: .6rem 0; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eee; cursor: pointer; user-select: none; }
td:first-child, th:first-child { text-align: left; }
th.sorted-asc::after { content: " \\25B2"; } th.sorted-desc::after { content: " \\25BC"; }
pre { background: #f7f7f7; padding: .5rem; overflow-x: auto; font-size: 12px; }
figure { margin: 1rem 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 13px; color: #555; }
"""

_SCRIPT = """
(function () {
  function key(text) {
    var m = text.replace(/[*,]/g, "").match(/^\\s*(-?\\d+(\\.\\d+)?(e-?\\d+)?)/i);
    return m ? parseFloat(m[1]) : text.trim().toLowerCase();
  }
  document.querySelectorAll("table").forEach(function (table) {
    var head = table.querySelectorAll("thead th");
    head.forEach(function (th, col) {
      th.title = "sort by this column";
      th.addEventListener("click", function () {
        var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
        var asc = !th.classList.contains("sorted-asc");
        head.forEach(function (h) { h.classList.remove("sorted-asc", "sorted-desc"); });
        th.classList.add(asc ? "sorted-asc" : "sorted-desc");
        rows.sort(function (a, b) {
          var x = key(a.cells[col].textContent), y = key(b.cells[col].textContent);
          if (typeof x !== typeof y) { x = String(x); y = String(y); }
          return (x < y ? -1 : x > y ? 1 : 0) * (asc ? 1 : -1);
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
  });
  window.addEventListener("load", function () {  // every image has loaded or failed by now
    var images = Array.prototype.slice.call(document.images);
    var ok = images.filter(function (img) { return img.complete && img.naturalWidth > 0; }).length;
    document.body.dataset.figuresOk = ok + "/" + images.length;
    document.body.dataset.ready = "1";
  });
})();
"""


def _slug(text: str, used: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "section"
    slug, k = base, 2
    while slug in used:
        slug, k = f"{base}-{k}", k + 1
    used.add(slug)
    return slug


def render_html(markdown: str, results: Results, figures: dict[str, bytes]) -> str:
    """The page of the module docstring: ``markdown`` (report.md's text) rendered, ``figures`` (name ->
    PNG bytes) inlined after it, and the settings table."""
    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    body = md.render(markdown)
    used: set[str] = set()
    contents: list[tuple[str, str]] = []

    def anchor(m: re.Match) -> str:
        title = re.sub(r"<[^>]+>", "", m.group(1))
        slug = _slug(html.unescape(title), used)
        contents.append((slug, title))
        return f'<h2 id="{slug}">{m.group(1)}</h2>'

    body = re.sub(r"<h2>(.*?)</h2>", anchor, body)
    settings = [("program", results.program), ("env", results.env), ("budget", results.budget),
                ("seeds", ", ".join(map(str, results.seeds))), ("device", results.device),
                ("episodes a cell", str(results.episodes)), ("fusion data", results.fusion_data),
                *((f"machine: {k}", v) for k, v in results.machine.items()),
                *([("commit", results.source.commit)] if results.source and results.source.commit else []),
                *((f"package: {k}", v) for k, v in results.packages.items())]
    figure_html = "".join(
        f'<figure id="figure-{html.escape(name)}"><img alt="{html.escape(name)}" '
        f'src="data:image/png;base64,{base64.b64encode(data).decode("ascii")}"><figcaption>figures/{html.escape(name)}'
        "</figcaption></figure>\n" for name, data in sorted(figures.items()))
    for slug, title in (("figures", "Figures"), ("run-settings", "Run settings")):
        contents.append((slug, title))
    nav = "".join(f'<li><a href="#{slug}">{title}</a></li>' for slug, title in contents)
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in settings)
    title = html.escape(f"KPR study: {results.program.rsplit('/', 1)[-1]} ({results.env}, {results.budget})")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{title}</title>'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{_STYLE}</style></head>\n'
            f'<body><nav><strong>Contents</strong><ol>{nav}</ol></nav>\n{body}\n'
            f'<h2 id="figures">Figures</h2>\n{figure_html}'
            f'<h2 id="run-settings">Run settings</h2>\n<table><thead><tr><th>setting</th><th>value</th></tr></thead>'
            f"<tbody>{rows}</tbody></table>\n<script>{_SCRIPT}</script></body></html>\n")
