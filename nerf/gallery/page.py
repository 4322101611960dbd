"""Writing a gallery: each panel as a PNG, ``index.html`` and ``index.md`` laying them out with
captions and numbers, and ``gallery.json`` with the settings, seed, versions and timings.

Every file goes through the project's atomic writer (:func:`nerf.io.write_image`,
:func:`nerf.io.atomic_write_text`).
"""

from __future__ import annotations

import html
import re
from pathlib import Path
from typing import Any

from nerf.io import atomic_write_json, atomic_write_text, write_image

from .figure import Figure

__all__ = ["figure_record", "panel_file", "write_gallery"]

_STYLE = """
body { font-family: sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }
.panels { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0; width: 256px; }
figure img { width: 256px; image-rendering: pixelated; }
figcaption { font-size: 0.85em; }
table { border-collapse: collapse; font-size: 0.85em; margin-top: 1em; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
td:first-child, th:first-child { text-align: left; }
"""


def panel_file(figure: Figure, panel_name: str) -> str:
    """The PNG of a panel, relative to the gallery folder."""
    return f"{figure.name}-{panel_name}.png"


def _number(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    columns: list[str] = []
    for row in rows:
        columns += [key for key in row if key not in columns]
    return columns


def figure_record(figure: Figure) -> dict[str, Any]:
    """What ``gallery.json`` keeps of a figure (everything but the pixels)."""
    return {
        "name": figure.name,
        "title": figure.title,
        "caption": figure.caption,
        "seconds": round(figure.seconds, 3),
        "settings": figure.settings,
        "table": figure.table,
        "panels": [
            {"file": panel_file(figure, p.name), "label": p.label, "numbers": p.numbers}
            for p in figure.panels
        ],
    }


def _inline_code(text: str) -> str:
    """Escaped HTML with ```code``` spans."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(text))


def _html_table(rows: list[dict[str, Any]]) -> str:
    columns = _columns(rows)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        "<tr>"
        + "".join(f"<td>{html.escape(_number(r.get(c, '')))}</td>" for c in columns)
        + "</tr>"
        for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _html(figures: list[Figure], intro: str) -> str:
    sections = []
    for figure in figures:
        panels = "".join(
            f'<figure><img src="{html.escape(panel_file(figure, p.name))}" '
            f'alt="{html.escape(p.label)}"><figcaption>{html.escape(p.label)}</figcaption></figure>'
            for p in figure.panels
        )
        sections.append(
            f'<section id="{html.escape(figure.name)}"><h2>{html.escape(figure.title)}</h2>'
            f'<p>{_inline_code(figure.caption)}</p><div class="panels">{panels}</div>'
            f"{_html_table(figure.table)}<p>Figure wall time: {figure.seconds:.1f} s.</p></section>"
        )
    return (
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>The lecture's gallery</title><style>{_STYLE}</style></head><body>\n"
        f"<h1>The lecture's gallery</h1>\n<p>{_inline_code(intro)}</p>\n"
        + "\n".join(sections)
        + "\n</body></html>\n"
    )


def _markdown(figures: list[Figure], intro: str) -> str:
    lines = ["# The lecture's gallery", "", intro, ""]
    for figure in figures:
        lines += [f"## {figure.title}", "", figure.caption, ""]
        lines.append(" ".join(f"![{p.label}]({panel_file(figure, p.name)})" for p in figure.panels))
        lines.append("")
        lines += [f"* {p.label}" for p in figure.panels]
        columns = _columns(figure.table)
        lines += ["", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        for row in figure.table:
            lines.append("| " + " | ".join(_number(row.get(c, "")) for c in columns) + " |")
        lines += ["", f"Figure wall time: {figure.seconds:.1f} s.", ""]
    return "\n".join(lines)


def write_gallery(
    folder: Path, figures: list[Figure], record: dict[str, Any], intro: str
) -> list[str]:
    """Writes the panels' PNGs, ``index.html``, ``index.md`` and ``gallery.json`` into
    ``folder`` (which must exist).

    Args:
        folder: the destination.
        figures: the rendered figures, in page order.
        record: the run's metadata; ``gallery.json`` is it plus every :func:`figure_record`.
        intro: the paragraph under the page's title.

    Returns:
        The names of the files written.
    """
    written = []
    for figure in figures:
        for panel in figure.panels:
            write_image(folder / panel_file(figure, panel.name), panel.image)
            written.append(panel_file(figure, panel.name))
    atomic_write_text(folder / "index.html", _html(figures, intro))
    atomic_write_text(folder / "index.md", _markdown(figures, intro))
    atomic_write_json(
        folder / "gallery.json", {**record, "figures": [figure_record(f) for f in figures]}
    )
    return [*written, "index.html", "index.md", "gallery.json"]
