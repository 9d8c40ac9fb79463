"""The committed reports held to the main job's output: the table comparison of
``geocbf report --check`` (``train/tables.py``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from geocbf_gym.train import cli
from geocbf_gym.train.tables import is_timing_column, markdown_tables, table_differences

RESULTS = Path(__file__).resolve().parents[1] / "results"
PAPER = (RESULTS / "paper" / "README.md").read_text()


def _replace_cell(text: str, table: int, row: int, column: int, value: str) -> str:
    """``text`` with one cell of one table replaced (tables, rows and columns counted from 0)."""
    lines = text.splitlines()
    starts = [
        i for i, line in enumerate(lines) if line.startswith("|") and (i == 0 or not lines[i - 1].startswith("|"))
    ]
    index = starts[table] + 2 + row  # past the header and the |---| rule
    cells = lines[index].split("|")
    cells[column + 1] = f" {value} "
    lines[index] = "|".join(cells)
    return "\n".join(lines) + "\n"


def test_the_committed_reports_have_tables_and_their_timing_columns_are_named():
    tables = markdown_tables(PAPER)
    assert len(tables) == 3 and all(rows for _, rows in tables)
    timing = [column for header, _ in tables for column in header if is_timing_column(column)]
    assert timing == ["seconds", "median QP solve (µs)"]
    # The inspection's sensitivity table holds results only: --check compares all of it.
    assert "torque flips" in tables[2][0] and len(tables[2][1]) == 6
    agents = markdown_tables((RESULTS / "agents" / "README.md").read_text())
    timing = {column for header, _ in agents for column in header if is_timing_column(column)}
    assert {"wall per seed (s)", "steps/s"} <= timing
    assert not {"violating steps (all seeds)", "return", "min g_i over all substeps"} & timing
    # The escaped pipes of "max \|u\|" stay in their cell.
    assert "max \\|u\\|" in tables[1][0]


def test_a_changed_result_is_named_and_a_changed_timing_is_not():
    assert table_differences(PAPER, PAPER) == []
    timing = _replace_cell(PAPER, 1, 0, 6, "999")  # median QP solve (µs)
    assert table_differences(PAPER, timing) == []
    changed = _replace_cell(PAPER, 1, 0, 2, "+1.440, -0.690")  # min g of the first row
    (difference,) = table_differences(PAPER, changed)
    assert "table 2" in difference and "R3 paper-static | CLF min-norm" in difference
    assert "min g_i over all substeps" in difference and "-0.690" in difference
    fewer_rows = "\n".join(line for line in PAPER.splitlines() if "SO3 paper-moving | CBF-CLF-QP" not in line)
    assert table_differences(PAPER, fewer_rows) == ["table 2: 21 rows became 20"]


@pytest.mark.parametrize("changed", [False, True])
def test_report_check_compares_the_main_jobs_tables_with_the_committed_ones(monkeypatch, tmp_path, capsys, changed):
    # The main job itself (12 minutes) is replaced by copies of the committed reports, one cell
    # changed or none: what is tested is the comparison the command makes and its exit code.
    monkeypatch.chdir(RESULTS.parent)

    def main_job(results: Path, args) -> int:
        for name in ("paper", "agents"):
            (results / name).mkdir(parents=True)
            shutil.copy(RESULTS / name / "README.md", results / name / "README.md")
        if changed:
            (results / "paper" / "README.md").write_text(_replace_cell(PAPER, 1, 2, 5, "7"))  # infeasible QPs
        return 0

    monkeypatch.setattr(cli, "_main_job", main_job)
    code = cli.main(["report", "--check"])
    captured = capsys.readouterr()
    if changed:
        assert code == 1 and "results/paper/README.md: table 2" in captured.err and "0 became 7" in captured.err
    else:
        assert code == 0 and "what the main job writes" in captured.out
