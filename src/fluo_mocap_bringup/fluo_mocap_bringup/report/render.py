"""The report dict (:func:`fluo_mocap_bringup.report.build.build_report`) as HTML, markdown and a terminal table.

The HTML is one self-contained file: the figures are embedded as base64 ``data:`` URIs when the PNG is
found under ``base_dir`` (else linked by their relative path), the style is inline, and a short inline
script marks, on the window's ``load`` event, every ``<img>`` with ``data-loaded="1"`` (decoded, non-zero
width) or ``"0"`` and sets ``data-images`` / ``data-images-loaded`` on ``<body>``, so that a headless
browser's DOM dump tells whether every figure loaded. Plain string building and :mod:`html` escaping only.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from pathlib import Path

from fluo_mocap_bringup.report.build import fmt_number

__all__ = ["render_html", "render_markdown", "terminal_table"]

_MARK = {"pass": "pass", "fail": "FAIL", "info": "—", "failed": "STEP FAILED", "missing": "not run",
         "no value": "no value"}

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;
color:#1b1f24;padding:0 1em}
h1{margin-bottom:.2em}h2{border-bottom:2px solid #d0d7de;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.8em 0;font-size:14px}
th,td{border:1px solid #d0d7de;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f3f5f7}td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.goal,td.mark{white-space:nowrap}
tr.pass td.mark{background:#dafbe1;color:#116329;font-weight:600}
tr.fail td.mark,tr.failed td.mark{background:#ffebe9;color:#a40e26;font-weight:700}
tr.missing td.mark,tr.novalue td.mark{background:#fff8c5}
figure{display:inline-block;margin:.5em 1em .5em 0;max-width:100%;vertical-align:top}
figure img{max-width:100%;border:1px solid #d0d7de}
figcaption{font-size:13px;color:#57606a}
pre.tail{background:#fff1f0;border:1px solid #ffcecb;padding:.6em;white-space:pre-wrap;font-size:12px}
.status{font-size:13px;color:#57606a}.small{font-size:12px;color:#57606a}
"""

# Marks every image loaded or not once the page has loaded (read back by the headless-browser test).
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.getElementsByTagName('img'), ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    var loaded = imgs[i].complete && imgs[i].naturalWidth > 0;
    imgs[i].setAttribute('data-loaded', loaded ? '1' : '0');
    if (loaded) { ok++; }
  }
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-images-loaded', String(ok));
});
"""


def _e(x) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def _value(v, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, float)):
        return fmt_number(v) + (f" {unit}" if unit else "")
    return str(v)


def _img_src(path: str, base_dir: Path | None, embed: bool) -> str:
    if embed and base_dir is not None:
        f = base_dir / path
        if f.is_file():
            return "data:image/png;base64," + base64.b64encode(f.read_bytes()).decode("ascii")
    return Path(path).as_posix()


def _summary_html(rows: Sequence[Mapping]) -> str:
    out = ['<table id="summary"><thead><tr><th>stage</th><th>quantity</th><th>ours</th><th>thesis</th>'
           "<th>goal</th><th>pass / fail</th><th>note</th></tr></thead><tbody>"]
    for r in rows:
        cls = str(r["status"]).replace(" ", "")
        note = r.get("note") or ""
        if r.get("goal_source"):
            note = f"{note}{'; ' if note else ''}goal: {r['goal_source']}"
        out.append(f'<tr class="{cls}" data-stage="{_e(r["stage"])}" data-status="{_e(r["status"])}">'
                   f"<td>{_e(r['stage'])}</td><td>{_e(r['quantity'])}</td>"
                   f'<td class="num">{_e(_value(r["ours"], r["unit"]))}</td>'
                   f'<td class="num">{_e(_value(r["thesis"], r["unit"]))}</td>'
                   f"<td class=\"goal\">{_e(r.get('goal') or '—')}</td><td class=\"mark\">{_e(_MARK[r['status']])}</td>"
                   f'<td class="small">{_e(note)}</td></tr>')
    out.append("</tbody></table>")
    return "\n".join(out)


def _table_html(t: Mapping) -> str:
    head = "".join(f"<th>{_e(c)}</th>" for c in t["columns"])
    body = []
    for row in t["rows"]:
        cells = []
        for v in row:
            num = isinstance(v, (int, float)) and not isinstance(v, bool)
            cells.append(f'<td class="num">{_e(_value(v))}</td>' if num else f"<td>{_e(_value(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<h3>{_e(t['title'])}</h3><table><thead><tr>{head}</tr></thead><tbody>" + "\n".join(body)
            + "</tbody></table>")


def render_html(report: Mapping, *, base_dir: str | Path | None = None, embed: bool = True) -> str:
    """The report as one HTML page.

    Parameters
    ----------
    report : dict
        :func:`~fluo_mocap_bringup.report.build.build_report`'s dict.
    base_dir : str or Path, optional
        The folder the figures' relative paths start from (the report's folder).
    embed : bool
        Embed the PNGs found there as ``data:`` URIs (a self-contained page); False links them.

    Returns
    -------
    str
    """
    base = None if base_dir is None else Path(base_dir)
    counts = report.get("counts") or {}
    head = (f"{counts.get('pass', 0)} pass, {counts.get('fail', 0)} fail, {counts.get('failed', 0)} failed steps, "
            f"{counts.get('missing', 0)} not run")
    wall = report.get("wall_s")
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{_e(report.get('title'))}</title><style>{_CSS}</style><script>{_SCRIPT}</script></head>",
             "<body>", f"<h1>{_e(report.get('title'))}</h1>",
             f'<p class="status">{_e(head)}' + (f"; wall time {_e(fmt_number(wall))} s" if wall is not None else "")
             + (f"; replay rate {_e(fmt_number(report.get('rate')))}" if report.get("rate") else "") + "</p>",
             "<h2>Summary</h2>",
             '<p class="small">ours: this run on the phantom; thesis: the number the thesis reports for the same '
             "quantity (— where it reports none); goal: the issue's where it states one, else the project's.</p>",
             _summary_html(report.get("summary") or [])]
    nav = " · ".join(f'<a href="#{_e(s["id"])}">{_e(s["title"])}</a>' for s in report.get("sections") or [])
    parts.append(f'<p class="small">{nav}</p>')
    for s in report.get("sections") or []:
        parts.append(f'<section id="{_e(s["id"])}" data-status="{_e(s["status"])}">')
        parts.append(f"<h2>{_e(s['title'])} <span class=\"status\">({_e(s['thesis_ref'])})</span></h2>")
        parts.append(f'<p class="status">status: {_e(s["status"])}'
                     + (f"; <code>{_e(s['command'])}</code>" if s.get("command") else "") + "</p>")
        if s.get("error_tail"):
            parts.append(f'<pre class="tail">{_e(s["error_tail"])}</pre>')
        parts += [f"<p>{_e(t)}</p>" for t in s.get("text") or []]
        parts += [_table_html(t) for t in s.get("tables") or []]
        for f in s.get("figures") or []:
            cap = f["caption"] + (f" (cf. thesis {f['thesis_figure']})" if f.get("thesis_figure") else "")
            parts.append(f'<figure><img src="{_e(_img_src(f["path"], base, embed))}" alt="{_e(f["caption"])}">'
                         f"<figcaption>{_e(cap)}<br><span class=\"small\">{_e(f['path'])}</span></figcaption></figure>")
        parts.append("</section>")
    steps = report.get("steps") or []
    parts.append("<h2>Steps</h2><table id=\"steps\"><thead><tr><th>step</th><th>exit</th><th>seconds</th>"
                 "<th>command</th></tr></thead><tbody>")
    parts += [f"<tr><td>{_e(st.get('name'))}</td><td class=\"num\">{_e(st.get('returncode'))}</td>"
              f"<td class=\"num\">{_e(fmt_number(st.get('seconds'), 1))}</td>"
              f"<td><code>{_e(st.get('command'))}</code></td></tr>"
              for st in steps]
    parts += ["</tbody></table>", "<p class=\"small\">Every number of this page, machine-readable: report.json.</p>",
              "</body></html>"]
    return "\n".join(parts) + "\n"


def render_markdown(report: Mapping) -> str:
    """A short markdown version: the summary table, each section's tables, the figures linked."""
    lines = [f"# {report.get('title')}", ""]
    if report.get("wall_s") is not None:
        lines += [f"Wall time {fmt_number(report['wall_s'])} s.", ""]
    lines += ["| stage | quantity | ours | thesis | goal | pass/fail |", "|---|---|---|---|---|---|"]
    for r in report.get("summary") or []:
        lines.append(f"| {r['stage']} | {r['quantity']} | {_value(r['ours'], r['unit'])} | "
                     f"{_value(r['thesis'], r['unit'])} | {r.get('goal') or '—'} | {_MARK[r['status']]} |")
    for s in report.get("sections") or []:
        lines += ["", f"## {s['title']} ({s['thesis_ref']})", "", f"Status: {s['status']}."]
        if s.get("error_tail"):
            lines += ["", "```", s["error_tail"], "```"]
        lines += ["", *[str(t) for t in s.get("text") or []]]
        for t in s.get("tables") or []:
            lines += ["", f"**{t['title']}**", "", "| " + " | ".join(t["columns"]) + " |",
                      "|" + "---|" * len(t["columns"])]
            lines += ["| " + " | ".join(_value(v) for v in row) + " |" for row in t["rows"]]
        lines += [""] + [f"![{f['caption']}]({f['path']})" for f in s.get("figures") or []]
    return "\n".join(lines) + "\n"


def terminal_table(report: Mapping, *, width: int = 46) -> str:
    """The summary as a fixed-width text table (stage, quantity, ours, thesis, goal, pass/fail)."""
    head = ("stage", "quantity", "ours", "thesis", "goal", "pass/fail")
    rows = [(r["stage"], r["quantity"][:width], _value(r["ours"], r["unit"]), _value(r["thesis"], r["unit"]),
             r.get("goal") or "—", _MARK[r["status"]] + (f": {r['note'][:60]}" if r["status"] == "failed" else ""))
            for r in report.get("summary") or []]
    w = [max(len(str(x[i])) for x in [head, *rows]) for i in range(len(head) - 1)]
    fmt = "  ".join(f"{{:<{n}}}" for n in w) + "  {}"
    out = [fmt.format(*head), "  ".join("-" * n for n in w) + "  " + "-" * 9]
    out += [fmt.format(*r) for r in rows]
    return "\n".join(out)
