"""The report as a document: blocks (headings, paragraphs, tables, figures), number formatting,
and its two renderings, one self-contained HTML page (`to_html`) and Markdown (`to_markdown`)."""

from __future__ import annotations

import base64
import dataclasses
import datetime
import html
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax.app.statuses import STATUS_LEGEND

# --- blocks ------------------------------------------------------------------------------


@dataclasses.dataclass
class Heading:
    level: int
    text: str


@dataclasses.dataclass
class Para:
    text: str
    css: str = ""  # "note", "verdict-pass", "verdict-fail"


@dataclasses.dataclass
class Table:
    columns: list[str]
    rows: list[list[Any]]  # cells: str, or (str, css class)
    caption: str = ""


@dataclasses.dataclass
class Image:
    name: str  # file name under figures/
    png: bytes
    caption: str


@dataclasses.dataclass
class Report:
    title: str
    kind: str
    run_dir: str
    blocks: list[Any]

    def add(self, *blocks) -> None:
        self.blocks.extend(blocks)


# --- formatting --------------------------------------------------------------------------------


def fmt(v: Any, digits: int = 4) -> str:
    """A number with `digits` significant digits ("–" for None/NaN, "n/a" is the caller's)."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(x):
        return "–"
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def pct(new, old) -> str:
    if new is None or old is None or not np.isfinite(new) or not np.isfinite(old):
        return "–"
    if old == 0:
        return "–" if new == 0 else "new"
    return f"{100.0 * (new - old) / abs(old):+.1f}\u00a0%"  # no line break before %


def flags_cell(flags: Sequence[str]) -> tuple[str, str]:
    text = ", ".join(flags) if flags else "OK"
    return text, "ok" if text == "OK" else "flag"


LOWER_IS_BETTER = {
    "yaw_rms", "beta_peak", "torque_chatter", "energy", "time_to_75m", "braking_distance",
    "fallback_fraction", "path_error", "speed_error", "max_lateral_offset",
}  # fmt: skip
"""KPIs where a smaller value is the better one (the Δ column is coloured by it)."""
HIGHER_IS_BETTER = {"ay_peak", "ay_steady", "exit_speed", "reached_75m", "stopped"}
"""KPIs where a larger magnitude is the better one."""


DELTA_TOL = 1e-3
"""Relative difference below which two values count as equal (Δ shown as 0, not coloured):
float32 round-off and the 1e-6 rad/s floor of yaw_rms are not a change."""


def same(new, old) -> bool:
    return abs(new - old) <= DELTA_TOL * max(abs(new), abs(old)) or abs(new - old) < 1e-9


def delta_cell(name: str, new, old, percent: bool = False) -> tuple[str, str]:
    """Δ = new − old (or Δ % with `percent`), coloured "better"/"worse" by the KPI's direction."""
    if new is None or old is None:
        return "–", ""
    d = new - old
    if same(new, old):
        return ("0 %" if percent else "0"), ""
    text = pct(new, old) if percent else fmt(d, 3)
    if name not in LOWER_IS_BETTER and name not in HIGHER_IS_BETTER:
        return text, ""
    if name in HIGHER_IS_BETTER:
        better = abs(new) > abs(old)
    else:
        better = new < old
    return text, "better" if better else "worse"


def status_legend_table(counts: Mapping[str, Mapping[str, int]] | None = None) -> Table:
    """Every status flag with its meaning, and how many runs carry it per column of `counts`
    ({column label: {flag: count}})."""
    counts = counts or {}
    cols = ["flag", "meaning", *counts]
    rows = []
    for name, text in STATUS_LEGEND.items():
        rows.append([name, text, *(str(c.get(name, 0)) for c in counts.values())])
    return Table(cols, rows, "Status flags of a run (tvsjax.simulate.Status)")


def embed_pngs(d: Path, rep: Report, paths: Iterable[Path], prefix: str = "") -> None:
    """Add the PNG files `paths` (of run directory `d`) as figures, or say there are none."""
    paths = list(paths)
    if not paths:
        rep.add(Para("No figures in this run directory.", "note"))
    for p in paths:
        rep.add(Image(prefix + p.name, p.read_bytes(), str(p.relative_to(d))))


# --- rendering ---------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0;
 color:#1d2330;background:#fafbfc;line-height:1.4}
main{max-width:1400px;margin:0 auto;padding:1.2em 2em 4em}
header{background:#1d2b45;color:#fff;padding:1em 2em}
header h1{margin:0;font-size:1.5em} header p{margin:.3em 0 0;color:#c9d3e6;font-size:.9em}
nav{background:#eef1f6;padding:.6em 2em;font-size:.88em;border-bottom:1px solid #d8dde6}
nav a{margin-right:1.1em;color:#1d4fa0;text-decoration:none}
h2{border-bottom:2px solid #1d2b45;padding-bottom:.2em;margin-top:1.8em}
h3{margin-top:1.5em;color:#1d2b45}
table{border-collapse:collapse;margin:.6em 0 1em;font-size:.8em;background:#fff;
 display:block;overflow-x:auto;max-width:100%}
th,td{border:1px solid #d5dae3;padding:.2em .4em;text-align:left;vertical-align:top}
th{background:#e8ecf3;position:sticky;top:0}
tr:nth-child(even) td{background:#f6f8fb}
td.ok{color:#17692b;font-weight:600} td.flag{color:#a34a00;font-weight:600}
td.better{color:#17692b;background:#e7f6ea!important}
td.worse{color:#9b1c1c;background:#fbeaea!important}
caption{caption-side:bottom;text-align:left;color:#5a6478;font-size:.85em;padding-top:.3em}
figure{margin:1em 0;background:#fff;border:1px solid #e0e4ea;padding:.5em;
 display:inline-block;max-width:100%;box-sizing:border-box}
div.figs figure{margin:0;display:block}
div.figs{display:grid;grid-template-columns:repeat(auto-fill,minmax(540px,1fr));gap:1em;
 margin:1em 0 1.6em}
figure img{max-width:100%;height:auto;display:block}
figcaption{color:#5a6478;font-size:.85em;margin-top:.3em}
p.note{color:#5a6478;font-style:italic}
p.verdict-pass{background:#e7f6ea;border-left:5px solid #17692b;padding:.6em 1em;font-weight:600}
p.verdict-fail{background:#fbeaea;border-left:5px solid #9b1c1c;padding:.6em 1em;font-weight:600}
"""


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def cell(c) -> tuple[str, str]:
    if isinstance(c, tuple):
        return str(c[0]), str(c[1])
    return ("–" if c is None else str(c)), ""


def to_html(rep: Report) -> str:
    """The report as ONE self-contained HTML page (inline CSS, figures as base64 PNG)."""
    e = html.escape
    created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    from tvsjax._version import __version__

    toc = [b for b in rep.blocks if isinstance(b, Heading) and b.level == 2]
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{e(rep.title)}</title><style>{_CSS}</style></head><body>",
        f"<header><h1>{e(rep.title)}</h1><p>{e(rep.run_dir)} · written by tvsjax "
        f"{e(__version__)} on {e(created)}</p></header>",
        "<nav>" + "".join(f'<a href="#{_slug(h.text)}">{e(h.text)}</a>' for h in toc) + "</nav>",
        "<main>",
    ]
    blocks = list(rep.blocks)
    i = 0
    while i < len(blocks):
        b = blocks[i]
        if isinstance(b, Image):
            j = i
            while j < len(blocks) and isinstance(blocks[j], Image):
                j += 1
            group = blocks[i:j]
            if len(group) > 1:  # consecutive figures share a grid of columns
                out.append('<div class="figs">')
            for im in group:
                data = base64.b64encode(im.png).decode("ascii")
                out.append(f'<figure><img alt="{e(im.caption)}" '
                           f'src="data:image/png;base64,{data}">'
                           f"<figcaption>{e(im.caption)}</figcaption></figure>")  # fmt: skip
            if len(group) > 1:
                out.append("</div>")
            i = j
            continue
        i += 1
        if isinstance(b, Heading):
            out.append(f'<h{b.level} id="{_slug(b.text)}">{e(b.text)}</h{b.level}>')
        elif isinstance(b, Para):
            cls = f' class="{b.css}"' if b.css else ""
            out.append(f"<p{cls}>{e(b.text)}</p>")
        elif isinstance(b, Table):
            out.append("<table>")
            if b.caption:
                out.append(f"<caption>{e(b.caption)}</caption>")
            out.append("<thead><tr>" + "".join(f"<th>{e(c)}</th>" for c in b.columns)
                       + "</tr></thead><tbody>")  # fmt: skip
            for row in b.rows:
                cells = []
                for c in row:
                    text, css = cell(c)
                    cells.append(f'<td class="{css}">{e(text)}</td>' if css else
                                 f"<td>{e(text)}</td>")  # fmt: skip
                out.append("<tr>" + "".join(cells) + "</tr>")
            out.append("</tbody></table>")
    out.append("</main></body></html>")
    return "\n".join(out) + "\n"


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def to_markdown(rep: Report, figure_dir: str = "figures") -> str:
    """The report as Markdown; figures are linked as `figure_dir/<name>`."""
    out = [f"# {rep.title}", "", f"Run directory: `{rep.run_dir}`", ""]
    for b in rep.blocks:
        if isinstance(b, Heading):
            out += ["#" * b.level + " " + b.text, ""]
        elif isinstance(b, Para):
            text = f"**{b.text}**" if b.css.startswith("verdict") else b.text
            out += [f"*{text}*" if b.css == "note" else text, ""]
        elif isinstance(b, Table):
            out.append("| " + " | ".join(_md_escape(c) for c in b.columns) + " |")
            out.append("|" + "---|" * len(b.columns))
            for row in b.rows:
                out.append("| " + " | ".join(_md_escape(cell(c)[0]) for c in row) + " |")
            if b.caption:
                out += ["", f"*{_md_escape(b.caption)}*"]
            out.append("")
        elif isinstance(b, Image):
            out += [f"![{_md_escape(b.caption)}]({figure_dir}/{b.name})", ""]
    return "\n".join(out)
