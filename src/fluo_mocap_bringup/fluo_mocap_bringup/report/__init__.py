"""The report of ``fluo demo`` (``make run``): ``report.html``, ``report.json`` and ``report.md``.

:mod:`.build` turns the steps' JSON into the report dict (pure), :mod:`.render` turns that dict into HTML,
markdown and the terminal's summary table, :mod:`.thesis` holds the thesis numbers that no stage had a
constant for. :func:`write_report` writes the three files.

Example::

    from fluo_mocap_bringup.report import build_report, write_report
    report = build_report(steps, rate=0.25, wall_s=412.0)
    write_report(report, Path("runs/latest"))      # report.html, report.json, report.md
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from fluo_mocap_bringup.report.build import GOALS, STAGES, build_report, summary_rows
from fluo_mocap_bringup.report.render import render_html, render_markdown, terminal_table

__all__ = ["GOALS", "STAGES", "build_report", "render_html", "render_markdown", "summary_rows", "terminal_table",
           "write_report"]


def _plain(x):
    """JSON-safe: NaN and infinities become None (report.json is strict JSON)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def write_report(report: dict, out_dir: str | Path, *, embed: bool = True) -> dict[str, Path]:
    """Write ``report.json``, ``report.html`` (figures embedded from ``out_dir``) and ``report.md``.

    Parameters
    ----------
    report : dict
        :func:`build_report`'s dict; figure paths relative to ``out_dir``.
    out_dir : str or Path
    embed : bool
        Embed the figures in the HTML (else relative links).

    Returns
    -------
    dict
        ``{"json": path, "html": path, "md": path}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "report.json", "html": out / "report.html", "md": out / "report.md"}
    paths["json"].write_text(json.dumps(_plain(report), indent=2, default=str, allow_nan=False))
    paths["html"].write_text(render_html(report, base_dir=out, embed=embed), encoding="utf-8")
    paths["md"].write_text(render_markdown(report), encoding="utf-8")
    return paths
