"""The run report: ``report.md`` and a self-contained ``report.html`` (PNGs embedded).

The report is assembled from :class:`Section` objects that the run builds from its own
output files; nothing in it is typed in by hand.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from scenes.io import atomic_write_text

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{border-bottom:2px solid #444}h2{border-bottom:1px solid #bbb;margin-top:2em}
table{border-collapse:collapse;margin:0.8em 0;font-size:0.92em}
th,td{border:1px solid #ccc;padding:4px 9px;text-align:right}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}
caption{caption-side:top;text-align:left;font-weight:600;padding-bottom:4px}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:0.6em 1em}
.fail{background:#fdecea;border-left:4px solid #d93025;padding:0.6em 1em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#555}
pre{background:#f6f6f6;padding:0.8em;overflow-x:auto;font-size:0.85em}
"""


@dataclass
class Table:
    """A table of the report: ``frame`` holds the cells; ``markdown`` (when given) is used
    verbatim in report.md; ``bold`` holds (row, col) cells to emphasise in HTML."""

    caption: str
    frame: pd.DataFrame
    notes: str = ""
    markdown: str | None = None
    bold: frozenset[tuple[int, int]] = frozenset()


@dataclass
class Section:
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    images: list[tuple[str, Path]] = field(default_factory=list)
    code: str | None = None
    kind: str = ""  # "", "note" or "fail": how the first paragraph is highlighted


def _md_table(df: pd.DataFrame) -> str:
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] * len(cols)) + "|"]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_fmt(v) for v in row.tolist()) + " |")
    return "\n".join(lines)


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-2 and v != 0 else f"{v:.2f}"
    return str(v)


def render_markdown(title: str, sections: list[Section], out_dir: Path) -> str:
    parts = [f"# {title}", ""]
    for sec in sections:
        parts += [f"## {sec.title}", ""]
        for i, p in enumerate(sec.paragraphs):
            parts += [("> " + p) if (i == 0 and sec.kind) else p, ""]
        for t in sec.tables:
            if t.markdown is not None:
                parts += [t.markdown, ""]
                continue
            parts += [f"**{t.caption}**", "", _md_table(t.frame), ""]
            if t.notes:
                parts += ["<sub>" + t.notes.replace("\n", " · ") + "</sub>", ""]
        for cap, img in sec.images:
            rel = Path(img).resolve().relative_to(out_dir.resolve()) if Path(img).resolve().is_relative_to(out_dir.resolve()) else img
            parts += [f"![{cap}]({rel})", f"*{cap}*", ""]
        if sec.code:
            parts += ["```", sec.code.rstrip(), "```", ""]
    return "\n".join(parts)


def _img_tag(path: Path, caption: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def render_html(title: str, sections: list[Section]) -> str:
    body = [f"<h1>{html.escape(title)}</h1>"]
    for sec in sections:
        body.append(f"<h2>{html.escape(sec.title)}</h2>")
        for i, p in enumerate(sec.paragraphs):
            cls = f' class="{sec.kind}"' if (i == 0 and sec.kind) else ""
            body.append(f"<p{cls}>{html.escape(p)}</p>")
        for t in sec.tables:
            frame = t.frame.copy()
            for c in frame.columns:
                if frame[c].dtype.kind == "f":
                    frame[c] = frame[c].map(_fmt)
            frame = frame.astype(str).map(html.escape)
            for i, j in t.bold:
                if i < len(frame) and j < frame.shape[1]:
                    frame.iat[i, j] = f"<b>{frame.iat[i, j]}</b>"
            tbl = frame.to_html(index=False, escape=False, border=0)
            # insert the caption right after the opening <table ...> tag
            end = tbl.index(">") + 1
            tbl = tbl[:end] + f"<caption>{html.escape(t.caption)}</caption>" + tbl[end:]
            body.append(tbl)
            if t.notes:
                body.append(f"<p><small>{html.escape(t.notes)}</small></p>")
        for cap, img in sec.images:
            if Path(img).is_file():
                body.append(_img_tag(Path(img), cap))
        if sec.code:
            body.append(f"<pre>{html.escape(sec.code)}</pre>")
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(body) + "</body></html>\n")


def write_report(out_dir: Path, title: str, sections: list[Section]) -> tuple[Path, Path]:
    md = atomic_write_text(out_dir / "report.md", render_markdown(title, sections, out_dir))
    htm = atomic_write_text(out_dir / "report.html", render_html(title, sections))
    return md, htm
