"""The world bench end to end: oracle quality, files written, the report rebuilt from them."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("matplotlib")

from livevln.adapters.navigators.oracle import OracleConfig
from livevln.adapters.timemodel import load_profile
from livevln.cli.main import main
from livevln.eval.world_runner import (
    WorldCache,
    WorldConfig,
    run_world_episode,
)
from livevln.world.episodes import load_episodes
from livevln.world.sim import Noise


def test_a_noiseless_oracle_follows_the_shortest_path() -> None:
    quiet = WorldConfig(oracle=OracleConfig(pose_noise_m=0.0, yaw_noise_deg=0.0,
                                            goal_noise_m=0.0),
                        actuation=Noise(0.0, 0.0, 0.0))
    cache = WorldCache(quiet)
    profile = load_profile("navida-g1")
    results = [run_world_episode("blocking", profile, ep, i, 0, cache)
               for i, ep in enumerate(load_episodes("val_seen")[:6])]
    assert all(r["metrics"]["sr"] == 1.0 for r in results)
    assert sum(r["metrics"]["spl"] for r in results) / len(results) > 0.9


def test_noise_makes_the_task_harder_but_not_hopeless() -> None:
    cache = WorldCache(WorldConfig())
    profile = load_profile("navida-g1")
    results = [run_world_episode("livevln", profile, ep, i, 0, cache)
               for i, ep in enumerate(load_episodes("val_unseen")[:20])]
    sr = sum(r["metrics"]["sr"] for r in results) / len(results)
    assert 0.5 <= sr < 1.0


def test_bench_writes_results_and_report_rebuilds_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["bench", "--runtimes", "blocking,livevln", "--profiles", "navida-g1",
                 "--episodes", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Task metrics (Table I layout)" in printed and "report:" in printed
    doc = json.loads((out / "navida-g1.json").read_text())
    live = doc["runtimes"]["livevln"]
    assert {"sr", "spl", "ndtw", "ne", "os", "sdtw", "t_wait", "eta_wait"} <= set(
        live["episode_mean"])
    assert len(live["episodes"]) == 3 and live["episodes"][0]["trajectory"]
    assert "paired_vs_blocking" in live
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    # the floor (livevln, every latency zero) runs beside the runtimes asked for
    assert len(rows) == 9 and {"sr", "t_wait", "runtime", "staleness_m", "staleness_deg"} <= set(
        rows[0])
    assert {r["runtime"] for r in rows} == {"blocking", "livevln", "floor"}
    assert "/ floor" in (out / "tables.md").read_text()
    html = (out / "report.html").read_text()
    for image in ("waiting_ratio.png", "timeline_navida-g1_ep0.png",
                  "trajectory_navida-g1_ep0.png", "pareto-navida-g1.png"):
        assert image in html and (out / "img" / image).stat().st_size > 1000
    (out / "report.html").unlink()
    (out / "tables.md").unlink()
    assert main(["report", str(out), "--episode", "2"]) == 0
    assert "timeline_navida-g1_ep2.png" in (out / "report.html").read_text()
    assert "Ablation" in (out / "tables.md").read_text() or "Task metrics" in (
        out / "tables.md").read_text()


def test_report_on_a_folder_that_is_not_a_run(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert "not a bench run folder" in capsys.readouterr().err


def test_bench_refuses_a_bad_episode_file(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json.gz"
    bad.write_bytes(b"not gzip, not json")
    assert main(["bench", "--split", str(bad), "--runtimes", "blocking",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not a VLN-CE episode file" in err and "Traceback" not in err


def test_render_writes_rgb_and_depth(tmp_path: Path) -> None:
    from PIL import Image

    assert main(["render", "--episode", "1", "--width", "96", "--height", "72",
                 "--out", str(tmp_path)]) == 0
    assert Image.open(tmp_path / "rgb.png").size == (96, 72)
    assert Image.open(tmp_path / "depth.png").size == (96, 72)


def test_bench_refuses_a_folder_it_did_not_write(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("my own work")
    assert main(["bench", "--runtimes", "livevln", "--profiles", "navida-g1", "--episodes",
                 "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a bench run" in err and "refusing" in err
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_bench_replaces_its_own_run_only_with_force(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    common = ["bench", "--runtimes", "blocking,livevln", "--profiles", "navida-g1", "--out",
              str(out)]
    assert main([*common, "--episodes", "2", "--report-episode", "1"]) == 0
    first = sorted(p.name for p in (out / "img").iterdir())
    assert "timeline_navida-g1_ep1.png" in first
    (out / "notes.txt").write_text("kept")
    capsys.readouterr()
    assert main([*common, "--episodes", "1"]) == 2  # an earlier run: only with --force
    err = capsys.readouterr().err
    assert "holds an earlier bench run; pass --force" in err
    assert sorted(p.name for p in (out / "img").iterdir()) == first
    assert main([*common, "--episodes", "1", "--force"]) == 0
    images = sorted(p.name for p in (out / "img").iterdir())
    assert "timeline_navida-g1_ep0.png" in images
    assert not [name for name in images if "_ep1" in name]  # no old episode's figure left
    assert (out / "notes.txt").read_text() == "kept"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["episodes"] == 1
