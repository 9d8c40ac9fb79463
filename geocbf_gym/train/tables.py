"""Holding committed reports to what the main job writes: the Markdown tables, timing aside.

``geocbf report --check`` runs the main job into a temporary folder and compares the tables of
each report it writes (``results/paper/README.md``, ``results/agents/README.md``) with the
committed ones (docs/guides/reproducing.md).  A table is a run of lines starting with ``|``;
its first line names the columns.  Cells of *timing columns* are not compared: wall-clock
seconds, microseconds and rates differ from machine to machine and from run to run, while
every other cell (violations, returns, g, Ψ, counts) is a function of the code and the seeds
and must be the same.
"""

from __future__ import annotations

import re

__all__ = ["is_timing_column", "markdown_tables", "table_differences"]

# Column headers that hold a wall-clock measurement: "seconds", "wall per seed (s)", "(µs)",
# "steps/s", "median QP solve (µs)".
_TIMING = re.compile(r"seconds|\bwall\b|\(s\)|µs|\bms\b|/s\b")


def is_timing_column(header: str) -> bool:
    """Whether a column named ``header`` holds a wall-clock measurement (module docstring)."""
    return bool(_TIMING.search(header))


def _cells(line: str) -> list[str]:
    # Split on the pipes that separate cells, not on escaped ones (``\\|u\\|`` in a header).
    return [cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def markdown_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """The tables of a Markdown text, in order: each its column headers and its rows of cells
    (the ``|---|`` rule left out)."""
    tables, block = [], []
    for line in [*text.splitlines(), ""]:
        if line.lstrip().startswith("|"):
            block.append(_cells(line))
            continue
        if block:
            header, *rows = block
            tables.append((header, [row for row in rows if not all(set(cell) <= set("-:") for cell in row)]))
            block = []
    return tables


def table_differences(committed: str, fresh: str) -> list[str]:
    """Every difference between the tables of two reports outside the timing columns, each
    named by table, row and column; empty if they agree."""
    old, new = markdown_tables(committed), markdown_tables(fresh)
    if len(old) != len(new):
        return [f"the committed report has {len(old)} tables, the main job wrote {len(new)}"]
    differences = []
    for number, ((header, rows), (new_header, new_rows)) in enumerate(zip(old, new), start=1):
        if header != new_header:
            differences.append(f"table {number}: columns {header} became {new_header}")
            continue
        if len(rows) != len(new_rows):
            differences.append(f"table {number}: {len(rows)} rows became {len(new_rows)}")
            continue
        for row, new_row in zip(rows, new_rows):
            for column, cell, new_cell in zip(header, row, new_row):
                if cell != new_cell and not is_timing_column(column):
                    where = f"table {number}, row {' | '.join(row[:2])!r}, column {column!r}"
                    differences.append(f"{where}: {cell} became {new_cell}")
    return differences
