"""Tables at any width (80 columns included, runtime names never cut), COLUMNS when piped, and the
json, csv and markdown formats read back."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

import pytest
from rich.console import Console

from livevln.cli.console import PIPED_WIDTH, console_width
from livevln.cli.main import main
from livevln.core.errors import ConfigError
from livevln.core.variants import VARIANTS
from livevln.eval.tables import (
    TABLE_FORMATS,
    TableData,
    format_tables,
    layout,
    render_tables,
    tables_for,
)

RUNTIMES = tuple(VARIANTS)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A real `livevln simulate` document: every runtime, two episodes."""
    path = tmp_path_factory.mktemp("sim") / "sim.json"
    assert main(["simulate", "--profile", "navida-g1", "--runtimes", "all", "--episodes", "2",
                 "--json", str(path)]) == 0
    doc: dict[str, Any] = json.loads(path.read_text())
    return doc


def first_cells(text: str) -> list[str]:
    """The first cell of every body or header line of the rich tables in ``text``."""
    return [line.split("│")[1].strip() if line.startswith("│") else line.split("┃")[1].strip()
            for line in text.splitlines() if line.startswith(("│", "┃"))]


def rendered(tables: list[TableData], width: int) -> str:
    return format_tables(tables, "table", width=width)


def test_simulate_tables_fit_80_columns_and_keep_every_runtime_name(
        simulated: dict[str, Any]) -> None:
    tables = tables_for(simulated)
    text = rendered(tables, 80)
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 80
    assert "…" not in text
    n_parts = sum(1 for line in lines if line.startswith("┏"))
    assert n_parts > len(tables)  # the wide ones were split
    cells = first_cells(text)
    for name in RUNTIMES:
        # In every part of Tables II and the waiting table: once per part that lists runtimes.
        assert cells.count(name) >= 2, name
    for table in tables:
        # Read back from the parts: each row's cells, whole and in order, after its name.
        body = [line.split("│")[1:-1] for line in rendered([table], 80).splitlines()
                if line.startswith("│")]
        for row in table.rows:
            cells = [c.strip() for line in body if line[0].strip() == row[0] for c in line[1:]]
            assert cells == row[1:], (table.title, row[0])


def test_piped_output_honours_columns(monkeypatch: pytest.MonkeyPatch,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["simulate", "--profile", "navida-g1", "--runtimes", "blocking,livevln-step-backup",
                 "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines()) <= 80
    assert "livevln-step-backup" in first_cells(out) and "…" not in out


def test_console_width_rules() -> None:
    assert console_width({"COLUMNS": "80"}, isatty=True) is None  # rich measures a terminal
    assert console_width({"COLUMNS": "80"}, isatty=False) == 80
    assert console_width({"COLUMNS": " 132 "}, isatty=False) == 132
    for bad in ({}, {"COLUMNS": ""}, {"COLUMNS": "0"}, {"COLUMNS": "wide"}, {"COLUMNS": "-5"}):
        assert console_width(bad, isatty=False) == PIPED_WIDTH


def test_wide_output_keeps_one_table(simulated: dict[str, Any]) -> None:
    text = rendered(tables_for(simulated), PIPED_WIDTH)
    assert "part 1 of" not in text
    assert max(len(line) for line in text.splitlines()) <= PIPED_WIDTH
    assert sum(1 for line in text.splitlines() if line.startswith("┏")) == len(
        tables_for(simulated))


def test_world_tables_fit_80_columns() -> None:
    pytest.importorskip("mujoco")
    from livevln.eval.bench import BenchConfig, run_bench
    from livevln.eval.verdict import verdict_tables

    names = ("blocking", "livevln", "livevln-no-tail", "livevln-step-backup")
    docs, _ = run_bench(BenchConfig(runtimes=names, profiles=("navida-g1",), episodes=1))
    tables = tables_for(docs["navida-g1"])
    titles = [t.title.split(" (")[0].split(",")[0] for t in tables]
    verdicts = len(verdict_tables(docs["navida-g1"]))
    assert titles[:verdicts] == ["Verdict"] * verdicts and 1 <= verdicts <= 2
    assert titles[verdicts:] == [
        "Task metrics", "Continuity", "Waiting after the bootstrap round",
        "Freshness at each unit's start: observation age and the commanded motion since it",
        "Motion of the base: stops", "Ablation"]
    text = rendered(tables, 80)
    assert max(len(line) for line in text.splitlines()) <= 80 and "…" not in text
    cells = first_cells(text)
    for name in names:
        assert cells.count(name) >= len(tables), name


@pytest.mark.parametrize("width", [40, 60, 80, 100, 120, 180, 240])
def test_layout_keeps_every_column_once_and_fits(simulated: dict[str, Any], width: int) -> None:
    for table in tables_for(simulated):
        parts = layout(table, width)
        assert all(part[0] == (0, parts[0][0][1]) for part in parts)  # the key column, whole
        rest = [index for part in parts for index, _ in part[1:]]
        assert rest == list(range(1, len(table.headers)))
        names = max(len(row[0]) for row in table.rows)
        assert parts[0][0][1] >= max(names, len(table.headers[0]))
        for part in parts:
            if len(part) > 2:  # a part with a single other column may have to overflow
                assert 1 + sum(w + 3 for _, w in part) <= width


def test_json_round_trip(simulated: dict[str, Any]) -> None:
    tables = tables_for(simulated)
    loaded = json.loads(format_tables(tables, "json"))
    assert [(t["title"], t["columns"], t["rows"]) for t in loaded] == [
        (t.title, t.headers, t.rows) for t in tables]
    # The paper's rows are marked: the continuity table of a calibrated profile has them.
    continuity = next(t for t in loaded if t["title"].startswith("Continuity"))
    assert continuity["reference_rows"] and all(
        continuity["rows"][i][0].startswith("paper ") for i in continuity["reference_rows"])


def test_csv_round_trip(simulated: dict[str, Any]) -> None:
    tables = tables_for(simulated)
    blocks = format_tables(tables, "csv").strip("\n").split("\n\n")
    assert len(blocks) == len(tables)
    for block, table in zip(blocks, tables, strict=True):
        title, _, body = block.partition("\n")
        assert title == f"# {table.title}"
        rows = list(csv.reader(io.StringIO(body)))
        assert rows[0] == table.headers and rows[1:] == table.rows


def test_markdown_has_every_table() -> None:
    table = TableData("A | title", ["runtime", "x"], [["paper a", "1"], ["b", "2"]], {0})
    text = format_tables([table, table], "markdown")
    assert text.count("### A | title") == 2
    assert "| *paper a* | *1* |" in text and "| b | 2 |" in text


def test_render_tables_writes_formats_unwrapped(simulated: dict[str, Any]) -> None:
    tables = tables_for(simulated)
    for fmt in TABLE_FORMATS:
        buf = io.StringIO()
        render_tables(tables, fmt, Console(file=buf, width=80, color_system=None))
        text = buf.getvalue()
        if fmt == "table":
            assert max(len(line) for line in text.splitlines()) <= 80
        elif fmt == "json":
            assert json.loads(text)[0]["title"] == tables[0].title  # not wrapped at 80
        elif fmt == "csv":
            assert text.splitlines()[0] == f"# {tables[0].title}"
        else:
            assert text.startswith(f"### {tables[0].title}\n")
    with pytest.raises(ConfigError, match="unknown table format 'xml'"):
        render_tables(tables, "xml", Console(file=io.StringIO()))
