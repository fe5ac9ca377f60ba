"""The one writer of result tables: CSV for machines, a markdown pipe table for people.

``baselines.reproduce_paper`` (metrics, the control_dt and eps sweeps) and
``training.compare`` (``results.csv``/``results.md``) write their tables with it. It lives
here, at the bottom of the two script packages: ``training`` imports ``baselines``, never the
reverse, so both reach it without a cycle; it imports only the standard library.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

__all__ = ["format_cell", "markdown_table", "write_csv", "write_table"]


def format_cell(value) -> str:
    """A table cell: floats to 4 significant digits, anything else as ``str``.

    >>> format_cell(0.0042444), format_cell(1.0), format_cell(3), format_cell("set 1")
    ('0.004244', '1', '3', 'set 1')
    """
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown_table(
    title: str, header: Sequence[str], rows: Iterable[Sequence[str]], align: str | None = None
) -> str:
    """A markdown pipe table, first line ``<!-- title -->``, ending in a newline.

    ``header`` cells are markdown, written as given; a ``|`` in a body cell (a path in a
    label) is escaped so that it cannot split the row. ``align`` has one letter per column,
    ``l`` (left) or ``r`` (right); default all right.

    >>> print(markdown_table("demo", ["policy", "error"], [["a|b", "0.5"]], align="lr"), end="")
    <!-- demo -->
    | policy | error |
    |---|---:|
    | a\\|b | 0.5 |
    """
    align = "r" * len(header) if align is None else align
    if len(align) != len(header) or set(align) - {"l", "r"}:
        raise ValueError(f"align must be one of l/r per column ({len(header)}), got {align!r}")
    lines = [
        f"<!-- {title} -->",
        "| " + " | ".join(header) + " |",
        "|" + "".join("---|" if a == "l" else "---:|" for a in align),
    ]
    for row in rows:
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: Sequence[dict], path: Path, columns: Sequence[str]) -> None:
    """``rows`` (dicts) to the CSV file ``path``: a header line, then ``columns`` of each row."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in columns})


def write_table(rows: Sequence[dict], stem: Path, title: str) -> None:
    """``stem.csv`` and ``stem.md`` of ``rows`` (dicts with the same keys, the columns in the
    first row's order): the CSV holds the values as they are, the markdown table
    :func:`format_cell` of each, right-aligned, under ``<!-- title -->``."""
    stem = Path(stem)
    columns = list(rows[0])
    write_csv(rows, stem.with_suffix(".csv"), columns)
    cells = ([format_cell(r[k]) for k in columns] for r in rows)
    stem.with_suffix(".md").write_text(markdown_table(title, columns, cells))
