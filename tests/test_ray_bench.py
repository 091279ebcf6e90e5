"""``bench --ray``: the bench's tasks as Ray tasks write what a run here writes, byte for byte
(the manifest's timing, workers and ray aside); a task's error comes back as itself; a missing
ray names the extra. One local Ray instance for the whole module."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from helpers import local_ray

pytest.importorskip("ray")
pytest.importorskip("mujoco")
pytest.importorskip("matplotlib")

import ray

from livevln.cli.main import main
from livevln.core.errors import ConfigError
from livevln.eval.bench import BenchConfig, run_bench
from livevln.eval.ray_tasks import ray_map

TINY = ("bench", "--runtimes", "blocking,livevln-adaptive", "--profiles", "navida-g1",
        "--episodes", "3")  # livevln-adaptive carries its model: its 3 episodes are one task


@pytest.fixture(scope="module", autouse=True)
def ray_instance(ray_auth_token: Path) -> Iterator[None]:
    """One local Ray instance for the module (helpers.local_ray)."""
    with local_ray(ray_auth_token):
        yield


def _without_wall_times(value: Any) -> Any:
    """``value`` with every key that names a wall time left out, at any depth."""
    if isinstance(value, dict):
        return {k: _without_wall_times(v) for k, v in value.items() if "wall" not in k}
    if isinstance(value, list):
        return [_without_wall_times(v) for v in value]
    return value


def test_a_bench_on_ray_writes_what_a_bench_here_writes(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    here, on_ray = tmp_path / "here", tmp_path / "ray"
    assert main([*TINY, "--out", str(here)]) == 0
    assert main([*TINY, "--ray", "--out", str(on_ray)]) == 0  # the instance of this module
    assert "worker(s) on Ray" in capsys.readouterr().out
    doc_here = json.loads((here / "navida-g1.json").read_text())
    doc_ray = json.loads((on_ray / "navida-g1.json").read_text())
    assert _without_wall_times(doc_ray) == _without_wall_times(doc_here)
    assert len(doc_ray["runtimes"]["livevln-adaptive"]["episodes"]) == 3
    for name in ("navida-g1.json", "episodes.csv", "tables.md"):  # and no wall time in them
        assert (on_ray / name).read_bytes() == (here / name).read_bytes(), name
    m_here = json.loads((here / "manifest.json").read_text())
    m_ray = json.loads((on_ray / "manifest.json").read_text())
    assert m_ray["config"]["ray"] == "local" and m_here["config"]["ray"] is None
    assert m_ray["timing"]["workers"] == 2.0 and m_ray["timing"]["ray_startup_s"] >= 0
    assert m_ray["timing"]["episodes"] == m_here["timing"]["episodes"] == 9  # 2 runtimes + floor
    same = ("command", "timing")
    assert {k: v for k, v in m_ray.items() if k not in same} == {
        **{k: v for k, v in m_here.items() if k not in same},
        "config": {**m_here["config"], "workers": m_ray["config"]["workers"], "ray": "local"}}


def test_run_bench_on_ray_gives_the_documents_of_a_run_here() -> None:
    config = BenchConfig(runtimes=("livevln", "livevln-adaptive"), profiles=("navida-g1",),
                         episodes=2, seed=3)
    docs, _ = run_bench(config)
    on_ray, timing = run_bench(replace(config, ray="local"))
    # the episodes are spooled on disk: default=list reads them into the JSON
    assert json.dumps(_without_wall_times(on_ray), default=list) == \
        json.dumps(_without_wall_times(docs), default=list)
    assert timing["workers"] == 2.0  # the cluster's CPUs


def test_a_task_error_comes_back_as_itself_and_the_results_in_order() -> None:
    with ray_map(json.loads, ["3", "[-1]", "x"], "local") as (results, slots):
        assert slots == 2
        assert next(results) == 3 and next(results) == [-1]
        with pytest.raises(json.JSONDecodeError, match="Expecting value") as raised:
            next(results)
        assert isinstance(raised.value.__cause__, ray.exceptions.RayTaskError)


def test_without_ray_installed_the_extra_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    config = BenchConfig(runtimes=("blocking",), profiles=("navida-g1",), episodes=1,
                         ray="local")
    with pytest.raises(ConfigError, match=r"needs the ray package.*pip install '\.\[ray\]'"):
        run_bench(config)
