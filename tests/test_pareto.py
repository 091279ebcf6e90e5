"""The Pareto frontier of runtimes (after-boot waiting vs staleness) and `simulate --report`."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

from livevln.cli.main import main
from livevln.eval.pareto import dominates, frontier, runtime_points


def test_frontier_in_x_order() -> None:
    points = [("d", 4.0, 1.0), ("a", 1.0, 5.0), ("c", 3.0, 3.0), ("b", 2.0, 3.0),
              ("e", 2.0, 4.0), ("f", 5.0, 6.0)]
    # c ties b on y and waits longer; e ties b on x and is staler; f is worse than all.
    assert frontier(points) == ["a", "b", "d"]


def test_ties_and_duplicates() -> None:
    # Exact duplicates do not dominate each other: both stay on the frontier, in input order.
    assert frontier([("late", 3.0, 0.5), ("twin-b", 1.0, 2.0), ("twin-a", 1.0, 2.0)]) == [
        "twin-b", "twin-a", "late"]
    # A duplicate that another point dominates is off the frontier, like its twin.
    points = [("best", 1.0, 1.0), ("dup1", 2.0, 2.0), ("dup2", 2.0, 2.0)]
    assert frontier(points) == ["best"]
    # Equal on one axis, better on the other: dominated.
    assert dominates(("a", 1.0, 1.0), ("b", 1.0, 2.0))
    assert not dominates(("a", 1.0, 1.0), ("b", 1.0, 1.0))
    assert frontier([("a", 0.0, 2.0), ("b", 0.0, 1.0), ("c", 1.0, 1.0)]) == ["b"]


def test_degenerate_inputs() -> None:
    assert frontier([]) == []
    assert frontier([("only", 7.0, 7.0)]) == ["only"]
    # A point that cannot be compared is never on it and dominates nothing.
    assert frontier([("nan", math.nan, 0.0), ("inf", -math.inf, 0.0), ("ok", 1.0, 1.0)]) == [
        "ok"]


def test_runtime_points_read_episode_means() -> None:
    doc = {"runtimes": {"a": {"episode_mean": {"t_wait_after_boot": 1.0, "staleness": 2.0}},
                        "b": {"episode_mean": {"t_wait_after_boot": 0.5}}}}
    assert runtime_points(doc) == [("a", 1.0, 2.0)]


# ---- simulate --report --------------------------------------------------------------------

ARGS = ["simulate", "--profile", "navida-g1,streamvln-g1", "--runtimes",
        "blocking,livevln,livevln-ours", "--episodes", "3", "--seed", "1"]


def test_simulate_report_writes_json_tables_figures_and_page(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    from PIL import Image

    out = tmp_path / "report"
    assert main([*ARGS, "--report", str(out)]) == 0
    assert "report.html" in capsys.readouterr().out
    assert main([*ARGS, "--json", str(tmp_path / "sim.json")]) == 0
    # The same document(s) as --json for the same arguments, byte for byte.
    written = (out / "simulate.json").read_text()
    assert written == (tmp_path / "sim.json").read_text()
    docs = json.loads(written)
    assert [d["config"]["profile"]["name"] for d in docs] == ["navida-g1", "streamvln-g1"]
    tables = (out / "tables.md").read_text()
    assert "staleness m" in tables and "staleness deg" in tables
    assert tables.count("### Continuity") == 2
    pngs = sorted((out / "img").glob("*.png"))
    assert [p.name for p in pngs] == ["pareto-navida-g1.png", "pareto-streamvln-g1.png"]
    for png in pngs:
        with Image.open(png) as image:
            image.verify()
        with Image.open(png) as image:
            assert image.format == "PNG" and image.size[0] > 0 and image.size[1] > 0
    html = (out / "report.html").read_text()
    for png in pngs:
        assert f"img/{png.name}" in html
    assert "simulated" in html and "staleness m" in html


def test_simulate_report_rewrites_its_own_folder_and_refuses_others(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "report"
    assert main([*ARGS, "--report", str(out)]) == 0
    # An earlier report is rewritten; a figure of a profile no longer run goes.
    assert main([*ARGS[:2], "navida-g1", *ARGS[3:], "--report", str(out)]) == 0
    assert [p.name for p in (out / "img").glob("*.png")] == ["pareto-navida-g1.png"]
    assert json.loads((out / "simulate.json").read_text())["config"]["profile"]["name"] == (
        "navida-g1")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*ARGS, "--episodes", "1", "--report", str(empty)]) == 0
    capsys.readouterr()
    # Anything else is refused before any episode runs, and left as it was.
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main([*ARGS, "--report", str(other)]) == 2
    err = capsys.readouterr().err
    assert "is not a simulate report" in err and "refusing to overwrite it" in err
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    (other / "simulate.json").write_text("not a document")
    assert main([*ARGS, "--report", str(other)]) == 2
    assert "refusing to overwrite it" in capsys.readouterr().err
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert main([*ARGS, "--report", str(a_file)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_simulate_report_without_matplotlib_names_the_extra(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # find_spec says: not installed
    out = tmp_path / "report"
    assert main([*ARGS, "--report", str(out)]) == 2
    err = capsys.readouterr().err
    assert "simulate --report needs the matplotlib package" in err
    assert "pip install '.[report]' in a livevln checkout" in err
    assert not out.exists()


def test_pareto_figure_draws_a_single_runtime_and_crowded_ones(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from PIL import Image

    from livevln.eval.plots import pareto_chart

    crowded = [("blocking", 10.0, 1.8), ("far", 15.0, 0.8),
               *((f"near-{i}", 0.001 * i, 2.0 + 0.01 * i) for i in range(6))]
    for name, points in (("one", [("only", 1.0, 1.0)]), ("crowded", crowded)):
        path = pareto_chart(points, frontier(points), tmp_path / f"{name}.png", "title",
                            "x (s)", "y (s)")
        with Image.open(path) as image:
            assert image.size[0] > 0
