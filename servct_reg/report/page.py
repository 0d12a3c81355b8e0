"""HTML pieces of the report page: one self-contained file, no scripts, every text escaped.

The functions return strings; every text that comes from the data (names, reasons,
numbers) goes through :func:`html.escape` here, so the writer never builds markup
from raw text.
"""

from __future__ import annotations

import html
import math

#: Marks a page this package wrote: ``write_report(..., force=True)`` replaces only such a folder.
GENERATOR = "servct-reg report"

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0; color: #222;
       background: #fafafa; line-height: 1.4; }
header, section { max-width: 1500px; margin: 0 auto; padding: 0.5em 1.5em; }
header { border-bottom: 1px solid #ccc; background: #fff; }
h1 { font-size: 1.6em; margin: 0.4em 0; }
h2 { font-size: 1.3em; margin: 1.2em 0 0.4em; border-bottom: 1px solid #ddd; }
h3 { font-size: 1.05em; margin: 1em 0 0.3em; }
nav a { margin-right: 0.8em; }
table { border-collapse: collapse; margin: 0.4em 0 0.8em; background: #fff; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; }
td { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #f0f0f0; }
tbody th { text-align: left; font-weight: normal; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(340px, 1fr)); gap: 0.8em;
        margin-bottom: 0.8em; }
figure.wide { grid-column: span 2; }
figure.scale { display: inline-block; }
figure { margin: 0; background: #fff; border: 1px solid #ddd; padding: 0.4em; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { font-size: 0.85em; color: #444; margin-top: 0.3em; }
.badge { display: inline-block; padding: 0.05em 0.6em; border-radius: 0.8em; font-size: 0.8em;
         vertical-align: middle; color: #fff; }
.badge.high { background: #2e7d32; }
.badge.low { background: #c62828; }
.badge.unknown { background: #757575; }
.absent { color: #8a6d00; background: #fff8e1; border: 1px solid #f0d98c; padding: 0.3em 0.6em; }
.swatch { display: inline-block; width: 0.9em; height: 0.9em; border: 1px solid #999; vertical-align: middle; }
.plots img { max-width: 100%; height: auto; margin-right: 1em; }
ul.reasons { margin: 0.2em 0 0.5em; }
"""


def esc(text) -> str:
    """``html.escape`` of ``str(text)`` (quotes too, so it is safe in attributes)."""
    return html.escape(str(text), quote=True)


def number(value, digits: int = 2, scale: float = 1.0) -> str:
    """A number for a table cell, ``"-"`` for None, NaN or a non-number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "-"
    value = float(value) * scale
    return f"{value:.{digits}f}" if math.isfinite(value) else "-"


def attrs(**values) -> str:
    """`` name="value"`` pairs (escaped); a trailing underscore is dropped (``class_``)."""
    return "".join(f' {k.rstrip("_").replace("_", "-")}="{esc(v)}"' for k, v in values.items() if v is not None)


def figure(src: str, size, caption: str, alt: str | None = None, link: bool = True, wide: bool = False,
           class_: str | None = None) -> str:
    """An image with its caption; ``size`` is the PNG's (width, height), given to the
    browser so that the page does not reflow as images load. The image links to itself
    (full size in a new view); a ``wide`` one spans the whole row of a grid."""
    w, h = size
    img = f'<img{attrs(src=src, alt=alt or caption, width=w, height=h)}>'
    if link:
        img = f'<a{attrs(href=src)}>{img}</a>'
    return f"<figure{attrs(class_='wide' if wide else class_)}>{img}<figcaption>{esc(caption)}</figcaption></figure>"


def table(head_rows, body_rows, **table_attrs) -> str:
    """A table. ``head_rows``: lists of (text, colspan, rowspan); ``body_rows``: lists
    of (cells, row_attrs) where the first cell is a row heading."""
    out = [f"<table{attrs(**table_attrs)}>", "<thead>"]
    for row in head_rows:
        cells = "".join(f"<th{attrs(colspan=c if c > 1 else None, rowspan=r if r > 1 else None)}>{esc(t)}</th>"
                        for t, c, r in row)
        out.append(f"<tr>{cells}</tr>")
    out.append("</thead>")
    out.append("<tbody>")
    for cells, row_attrs in body_rows:
        head, rest = cells[0], cells[1:]
        out.append(f"<tr{attrs(**row_attrs)}><th>{esc(head)}</th>" + "".join(f"<td>{esc(c)}</td>" for c in rest)
                   + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def absent(text: str) -> str:
    """A note that something the page would show is not in the inputs."""
    return f'<p class="absent">{esc(text)}</p>'


def paragraph(text: str, **p_attrs) -> str:
    return f"<p{attrs(**p_attrs)}>{esc(text)}</p>"


def bullet_list(items, class_: str | None = None) -> str:
    return f"<ul{attrs(class_=class_)}>" + "".join(f"<li>{esc(i)}</li>" for i in items) + "</ul>"


def swatch(bgr, label: str) -> str:
    """A colour square (BGR as the occlusion PNGs store it) and its meaning."""
    b, g, r = bgr
    return f'<span class="swatch" style="background: rgb({r}, {g}, {b})"></span> {esc(label)}'


def document(title: str, version: str, body) -> str:
    """The whole page. No date or path goes in, so the same inputs give the same bytes."""
    head = (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="generator" content="{esc(GENERATOR)} {esc(version)}">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{esc(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n")
    return head + "\n".join(body) + "\n</body>\n</html>\n"


__all__ = ["GENERATOR", "STYLE", "absent", "attrs", "bullet_list", "document", "esc", "figure", "number",
           "paragraph", "swatch", "table"]
