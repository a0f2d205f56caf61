"""Where a suite's results go: its table to the console and, given an output folder, the same table
as Markdown (``<suite>.md``) beside the suite's plot (``<suite>.png``).

Plots are drawn on a bare ``matplotlib.figure.Figure`` (the Agg canvas, no pyplot and no display).
"""

from __future__ import annotations

import io
from pathlib import Path

from rich import box
from rich.console import Console
from rich.table import Table


def show(table: Table, out: Path | None, suite: str, notes: list[str] | tuple[str, ...] = ()) -> None:
    """Print ``table`` (and the note lines under it); with ``out``, also write them to ``out/<suite>.md``."""
    console = Console()
    if not console.is_terminal:  # a pipe or a file: rich would wrap the table at 80 columns
        console = Console(width=200)
    console.print(table)
    for note in notes:
        console.print(note)
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    title, table.title, table.box = table.title, None, box.MARKDOWN
    text = io.StringIO()
    Console(file=text, width=1000, color_system=None).print(table)
    table.title, table.box = title, box.HEAVY_HEAD
    rows = [line.rstrip() for line in text.getvalue().splitlines() if line.strip()]
    parts = [str(title)] if title else []
    parts += ["\n".join(rows), *notes]
    (out / f"{suite}.md").write_text("\n\n".join(parts) + "\n")


def png_path(out: Path | None, suite: str) -> Path | None:
    """``out/<suite>.png`` (the folder made), or None without an output folder."""
    if out is None:
        return None
    out.mkdir(parents=True, exist_ok=True)
    return out / f"{suite}.png"
