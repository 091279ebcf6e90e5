"""Bad input, one case per command line: every one exits non-zero (2: bad input) with one line
on stderr that names the offending option or field, never a traceback, never a hang; and
``livevln report`` on a run cut at any point builds what it can and says what it could not.

The command lines run as subprocesses (a hang fails on the timeout), all at once in a few
threads; each case's test reads its result. No case writes outside ``tmp_path``: a file output
pointed at a file of another kind is a file made here, never a system file."""

from __future__ import annotations

import copy
import gzip
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("mujoco")

import livevln.eval.served  # noqa: F401  (registers the oracle with build_factory)
from livevln.adapters.navigators.served import build_factory
from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
from livevln.cli.main import main
from livevln.core.errors import EpisodeError
from livevln.world.episodes import load_episodes, to_vlnce

TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]  # {files} {file} {dir} {out} {ro} {run} {busy} {plain} filled in
    names: str  # what the error line must contain: the option or the field


BENCH = ("bench", "--runtimes", "blocking", "--profiles", "navida-g1", "--episodes", "1",
         "--out", "{out}")
RUN = ("run", "--server", "ws://127.0.0.1:9", "--out", "{out}", "--quiet")


def split(name: str) -> tuple[str, ...]:
    return (*BENCH, "--split", f"{{files}}/{name}")


CASES = [
    # outputs that are a file, under a file, a folder where a file goes, or not writable
    Case("bench-out-is-a-file", ("bench", "--out", "{file}"),
         "--out {file}: is a file, not a folder"),
    Case("bench-out-unwritable", ("bench", "--out", "{ro}/run"), "--out {ro}/run: cannot write"),
    Case("bench-out-under-a-file", ("bench", "--out", "{file}/run"), "--out {file}/run"),
    Case("demo-out-is-a-file", ("demo", "--out", "{file}"), "--out"),
    Case("run-out-is-a-file", ("run", "--server", "ws://127.0.0.1:9", "--out", "{file}"),
         "--out"),
    Case("loopback-out-is-a-file", ("loopback", "--out", "{file}"), "--out"),
    Case("render-out-is-a-file", ("render", "--out", "{file}"), "--out"),
    Case("tiny-model-out-is-a-file", ("tiny-model", "--out", "{file}"), "--out"),
    Case("simulate-json-is-a-folder", ("simulate", "--json", "{dir}"), "--json {dir}: is a folder"),
    Case("simulate-json-under-a-file", ("simulate", "--json", "{file}/x.json"), "--json"),
    Case("simulate-json-overwrites-another-file", ("simulate", "--json", "{file}"),
         "--json {file}: exists and is not a JSON file"),
    Case("episodes-out-is-a-folder", ("episodes", "--scenes", "0", "--out", "{dir}"),
         "--out {dir}: is a folder"),
    Case("episodes-out-overwrites-another-file", ("episodes", "--scenes", "0", "--out", "{file}"),
         "--out {file}: exists and is not a gzip episode file"),
    Case("report-run-dir-is-a-file", ("report", "{file}"), "RUN_DIR {file} is a file"),
    Case("report-run-dir-missing", ("report", "{dir}/nothing"), "does not exist"),
    Case("report-run-dir-empty", ("report", "{dir}"), "not a bench run folder"),
    # episode files: unreadable, malformed, wrong types, impossible values
    Case("split-bad-gzip", split("bad.json.gz"), "not a VLN-CE episode file"),
    Case("split-truncated-gzip", split("truncated.json.gz"), "(truncated gzip)"),
    Case("split-not-json", split("not.json"), "not a VLN-CE episode file"),
    Case("split-empty-episode-list", split("empty.json.gz"), "field 'episodes' is an empty list"),
    Case("split-start-position-text", split("start_text.json.gz"), "field 'start_position'"),
    Case("split-goal-radius-text", split("radius_text.json.gz"), "field 'goals[0].radius'"),
    Case("split-goal-radius-nan", split("radius_nan.json.gz"), "field 'goals[0].radius'"),
    Case("split-start-rotation-nan", split("rotation_nan.json.gz"), "field 'start_rotation'"),
    Case("split-start-rotation-zero", split("rotation_zero.json.gz"),
         "field 'start_rotation' must be a unit quaternion"),
    Case("split-start-in-a-wall", split("start_outside.json.gz"), "field 'start_position'"),
    Case("split-goal-in-a-wall", split("goal_outside.json.gz"), "field 'goals[0].position'"),
    Case("run-split-start-rotation-nan", (*RUN, "--split", "{files}/rotation_nan.json.gz"),
         "field 'start_rotation'"),
    Case("render-split-start-in-a-wall",
         ("render", "--split", "{files}/start_outside.json.gz", "--out", "{out}"),
         "field 'start_position'"),
    # non-finite and out-of-range numbers, every float option of every command
    Case("bench-noise-scale-nan", (*BENCH, "--noise-scale", "nan"), "--noise-scale"),
    Case("bench-noise-scale-inf", (*BENCH, "--noise-scale", "inf"), "--noise-scale"),
    Case("bench-noise-scale-negative", (*BENCH, "--noise-scale", "-1"), "--noise-scale"),
    Case("serve-time-scale-nan", ("serve", "--time-scale", "nan"), "--time-scale"),
    Case("serve-time-scale-zero", ("serve", "--time-scale", "0"), "--time-scale"),
    Case("run-time-scale-nan", (*RUN, "--time-scale", "nan"), "--time-scale"),
    Case("run-time-scale-inf", (*RUN, "--time-scale", "inf"), "--time-scale"),
    Case("run-time-scale-huge", (*RUN, "--time-scale", "1e300"), "--time-scale"),
    Case("loopback-time-scale-nan", ("loopback", "--time-scale", "nan"), "--time-scale"),
    Case("loopback-time-scale-negative", ("loopback", "--time-scale=-0.5"), "--time-scale"),
    # empty comma lists
    Case("simulate-runtimes-comma", ("simulate", "--runtimes", ","), "--runtimes"),
    Case("simulate-profile-comma", ("simulate", "--profile", ","), "--profile"),
    Case("bench-profiles-empty", ("bench", "--profiles", ""), "--profile"),
    Case("bench-runtimes-blank", ("bench", "--runtimes", " , "), "--runtimes"),
    Case("run-runtimes-empty", (*RUN, "--runtimes", ""), "--runtimes"),
    Case("simulate-unknown-profile", ("simulate", "--profile", "no-such-profile"),
         "unknown profile 'no-such-profile'"),
    # scene ranges
    Case("episodes-scenes-not-a-number", ("episodes", "--scenes", "3-x", "--out", "{out}/e.gz"),
         "--scenes"),
    Case("episodes-scenes-backwards", ("episodes", "--scenes", "5-2", "--out", "{out}/e.gz"),
         "--scenes: range '5-2' is empty"),
    Case("episodes-scenes-empty", ("episodes", "--scenes", "", "--out", "{out}/e.gz"),
         "--scenes"),
    Case("episodes-scenes-negative", ("episodes", "--scenes=-3", "--out", "{out}/e.gz"),
         "--scenes"),
    Case("episodes-scenes-too-many", ("episodes", "--scenes", "0-100000", "--out", "{out}/e.gz"),
         "--scenes"),
    # ports, addresses and servers
    Case("serve-port-too-big", ("serve", "--port", "70000"), "--port"),
    Case("serve-port-negative", ("serve", "--port", "-1"), "--port"),
    Case("serve-port-text", ("serve", "--port", "http"), "--port"),
    Case("serve-port-busy", ("serve", "--port", "{busy}"), "--port {busy}: cannot listen"),
    Case("serve-host-bad-ipv4", ("serve", "--host", "999.1.1.1"), "--host"),
    Case("serve-host-underscore", ("serve", "--host", "not_a_host"), "--host"),
    Case("serve-host-empty", ("serve", "--host", ""), "--host"),
    Case("serve-host-of-another-machine", ("serve", "--host", "192.0.2.1"),
         "--host 192.0.2.1 --port 8765: cannot listen there"),
    Case("run-server-port-text", ("run", "--server", "ws://127.0.0.1:notaport"), "--server"),
    Case("run-server-port-too-big", ("run", "--server", "ws://127.0.0.1:70000"), "--server"),
    Case("run-server-no-host", ("run", "--server", "ws://:8765"), "--server"),
    Case("run-server-scheme", ("run", "--server", "http://127.0.0.1:8765"), "--server"),
    Case("run-ros2-domain", ("run", "--server", "ws://127.0.0.1:9", "--robot", "ros2",
                             "--instruction", "go", "--ros2-domain", "999"), "--ros2-domain"),
    Case("run-connection-refused", RUN, "cannot reach ws://127.0.0.1:9: connection refused"),
    Case("run-wss-to-a-plain-server", ("run", "--server", "{plain}", "--out", "{out}", "--quiet"),
         "TLS failed"),
    # image sizes, episode indices and other counts
    Case("render-width-huge", ("render", "--width", "100000"), "--width"),
    Case("render-width-zero", ("render", "--width", "0"), "--width"),
    Case("render-height-negative", ("render", "--height", "-5"), "--height"),
    Case("render-episode-too-big", ("render", "--episode", "999", "--out", "{out}"),
         "--episode must be in 0..99"),
    Case("render-episode-negative", ("render", "--episode", "-1"), "--episode"),
    Case("report-episode-negative", ("report", "{run}", "--episode", "-5"), "--episode"),
    Case("report-episode-too-big", ("report", "{run}", "--episode", "9999"),
         "--episode must be one of the run's episodes (0..1)"),
    Case("report-runtimes-not-in-the-run", ("report", "{run}", "--runtimes", "rtc-freeze"),
         "--runtimes: none of rtc-freeze"),
    Case("bench-report-episode-too-big", (*BENCH, "--report-episode", "9999"),
         "--report-episode must be in 0..0"),
    Case("bench-report-episode-negative", (*BENCH, "--report-episode", "-1"),
         "--report-episode"),
    Case("bench-workers-zero", (*BENCH, "--workers", "0"), "--workers"),
    Case("bench-ray-address-with-workers", (*BENCH, "--ray", "auto", "--workers", "2"),
         "--workers 2 with --ray auto: the cluster's CPUs decide"),
    Case("bench-ray-empty-address", (*BENCH, "--ray", ""), "--ray: the address is empty"),
    Case("tiny-model-train-steps-negative",
         ("tiny-model", "--out", "{out}", "--train-steps", "-1"), "--train-steps"),
]


# ---- the files and servers the cases point at -----------------------------------------------


def _episode_files(folder: Path) -> None:
    """Every bad episode file the cases name, each a mutation of two good episodes."""
    good = to_vlnce(load_episodes("val_unseen")[:2])
    raw = gzip.compress(json.dumps(good).encode())
    (folder / "bad.json.gz").write_bytes(b"\x1f\x8b" + b"garbage" * 10)
    (folder / "truncated.json.gz").write_bytes(raw[: len(raw) // 2])
    (folder / "not.json").write_text("this is not json {")

    def doc(name: str, value: Any) -> None:
        (folder / name).write_bytes(gzip.compress(json.dumps(value).encode()))

    doc("list.json.gz", [1, 2])
    doc("empty.json.gz", {"episodes": []})
    doc("entry_number.json.gz", {"episodes": [5]})
    mutations: dict[str, Callable[[dict[str, Any]], None]] = {
        "id_null": lambda e: e.__setitem__("episode_id", None),
        "scene_number": lambda e: e.__setitem__("scene_id", 5),
        "start_text": lambda e: e.__setitem__("start_position", "here"),
        "start_bool": lambda e: e.__setitem__("start_position", [True, 0.0, 1.0]),
        "goals_object": lambda e: e.__setitem__("goals", {"position": [0, 0, 0]}),
        "radius_text": lambda e: e["goals"][0].__setitem__("radius", "big"),
        "radius_nan": lambda e: e["goals"][0].__setitem__("radius", float("nan")),
        "radius_zero": lambda e: e["goals"][0].__setitem__("radius", 0),
        "geodesic_text": lambda e: e["info"].__setitem__("geodesic_distance", "far"),
        "instruction_number": lambda e: e["instruction"].__setitem__("instruction_text", 5),
        "path_short": lambda e: e.__setitem__("reference_path", e["reference_path"][:1]),
        "path_nan": lambda e: e["reference_path"][1].__setitem__(0, float("nan")),
        "rotation_nan": lambda e: e.__setitem__("start_rotation", [0, float("nan"), 0, 1]),
        "rotation_zero": lambda e: e.__setitem__("start_rotation", [0, 0, 0, 0]),
        "rotation_roll": lambda e: e.__setitem__("start_rotation", [1, 0, 0, 0]),
        "start_outside": lambda e: e.__setitem__("start_position", [-100.0, 0.0, 100.0]),
        "goal_outside": lambda e: e["goals"][0].__setitem__("position", [-100.0, 0.0, 100.0]),
    }
    for name, mutate in mutations.items():
        bad = copy.deepcopy(good)
        mutate(bad["episodes"][0])
        doc(f"{name}.json.gz", bad)


def _unwritable_folder(base: Path) -> Path | None:
    """A folder this process cannot write in: a read-only one, else (as root) /sys."""
    ro = base / "read-only"
    ro.mkdir()
    ro.chmod(0o555)
    for candidate in (ro, Path("/sys")):
        try:
            with tempfile.TemporaryFile(dir=candidate):
                pass
        except OSError:
            return candidate
    return None


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run folder: two profiles, two runtimes, two episodes."""
    out = tmp_path_factory.mktemp("bench") / "run"
    assert main(["bench", "--episodes", "2", "--runtimes", "blocking,livevln",
                 "--profiles", "navida-g1,streamvln-g1", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def plain_server() -> Iterator[str]:
    preset, factory = build_factory("oracle", "navida")
    with ServerThread(NavigatorServer(ServerConfig("oracle", preset, factory, port=0))) as srv:
        yield srv.url


@pytest.fixture(scope="module")
def fill(tmp_path_factory: pytest.TempPathFactory, bench_run: Path, plain_server: str
         ) -> dict[str, str]:
    """What the cases' placeholders stand for; ``{out}`` is one folder per case."""
    base = tmp_path_factory.mktemp("bad")
    files = base / "episodes"
    files.mkdir()
    _episode_files(files)
    (base / "a-file").write_text("not ours\n")
    (base / "a-folder").mkdir()
    ro = _unwritable_folder(base)
    return {"{files}": str(files), "{file}": str(base / "a-file"),
            "{dir}": str(base / "a-folder"), "{ro}": "" if ro is None else str(ro),
            "{run}": str(bench_run), "{busy}": plain_server.rsplit(":", 1)[1],
            "{plain}": "wss://" + plain_server.split("://", 1)[1], "{out}": str(base / "out")}


@pytest.fixture(scope="module")
def results(fill: dict[str, str]) -> dict[str, subprocess.CompletedProcess[str] | None]:
    """Every case's command line, run at once in four threads (None: it cannot run here)."""

    def run(case: Case) -> subprocess.CompletedProcess[str] | None:
        if "{ro}" in "".join(case.argv) and not fill["{ro}"]:
            return None
        out = Path(fill["{out}"]) / case.id
        argv = [_fill(a, {**fill, "{out}": str(out)}) for a in case.argv]
        try:
            return subprocess.run([sys.executable, "-m", "livevln.cli.main", *argv],
                                  capture_output=True, text=True, timeout=TIMEOUT_S,
                                  env={**os.environ, "COLUMNS": "100"}, check=False)
        except subprocess.TimeoutExpired as exc:
            return subprocess.CompletedProcess(argv, -1, "", f"HANG after {exc.timeout} s")

    with ThreadPoolExecutor(max_workers=4) as pool:
        done = dict(zip((c.id for c in CASES), pool.map(run, CASES), strict=True))
    listing = os.environ.get("LIVEVLN_BAD_INPUT_LIST")  # a file for the cases and their lines
    if listing:
        rows = [f"{c.id}\t{'-' if r is None else r.returncode}\t"
                f"{'cannot run here' if r is None else r.stderr.strip().splitlines()[-1:]}"
                for c, r in zip(CASES, done.values(), strict=True)]
        Path(listing).write_text("\n".join(rows) + "\n")
    return done


def _fill(text: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        text = text.replace(key, value)
    return text


ARGPARSE_ERROR = re.compile(r"^livevln [a-z-]+: error: ")


def error_line(stderr: str) -> str:
    """The one error line of ``stderr``: the whole of it, or argparse's usage then its line."""
    lines = stderr.strip().splitlines()
    assert lines, "nothing on stderr"
    if lines[0].startswith("usage:"):
        assert all(line.startswith(" ") for line in lines[1:-1]), stderr  # usage continues
        assert ARGPARSE_ERROR.match(lines[-1]), stderr
        return lines[-1]
    assert len(lines) == 1 and lines[0].startswith("livevln"), stderr
    return lines[0]


FIELD_CASES = [  # more episode files, checked in process (the command lines above cover the CLI)
    ("list.json.gz", "must be an object with field 'episodes'"),
    ("entry_number.json.gz", "episode #0: must be an object"),
    ("id_null.json.gz", "episode #0: field 'episode_id' must be"),
    ("scene_number.json.gz", "field 'scene_id' must name a generated apartment"),
    ("start_bool.json.gz", "field 'start_position' must be [x, y, z] finite numbers"),
    ("goals_object.json.gz", "field 'goals' must be a non-empty list"),
    ("radius_zero.json.gz", "field 'goals[0].radius' must be > 0, got 0"),
    ("geodesic_text.json.gz", "field 'info.geodesic_distance' must be a finite number"),
    ("instruction_number.json.gz", "field 'instruction.instruction_text' must be a non-empty"),
    ("path_short.json.gz", "field 'reference_path' must list at least 2 points"),
    ("path_nan.json.gz", "field 'reference_path[1]' must be [x, y, z] finite numbers"),
    ("rotation_roll.json.gz", "field 'start_rotation' [1, 0, 0, 0] is not a rotation about"),
    ("folder", "is a folder"),
    ("none.json.gz", "does not exist"),
]


@pytest.mark.parametrize(("name", "message"), FIELD_CASES, ids=[c[0] for c in FIELD_CASES])
def test_a_bad_episode_file_names_the_episode_and_the_field(tmp_path: Path, name: str,
                                                            message: str) -> None:
    _episode_files(tmp_path)
    (tmp_path / "folder").mkdir()
    with pytest.raises(EpisodeError) as err:
        load_episodes(tmp_path / name)
    assert message in str(err.value)
    if name.endswith(".json.gz") and name not in ("list.json.gz", "none.json.gz"):
        assert str(err.value).startswith(f"{tmp_path / name}: episode ")


def test_there_is_a_case_for_every_class_of_bad_input() -> None:
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)
    prefixes = {c.id.split("-")[0] for c in CASES}
    assert {"bench", "demo", "run", "loopback", "render", "tiny", "simulate", "episodes",
            "report", "serve", "split"} <= prefixes


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_bad_command_line_gives_one_line_and_a_nonzero_exit(
        case: Case, results: dict[str, subprocess.CompletedProcess[str] | None],
        fill: dict[str, str]) -> None:
    done = results[case.id]
    if done is None:
        pytest.skip("no folder here that this process cannot write in")
    assert not done.stderr.startswith("HANG"), done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert done.returncode == 2, done.stderr
    line = error_line(done.stderr)
    assert _fill(case.names, fill) in line


# ---- livevln report on a run cut anywhere ----------------------------------------------------


def _report(run: Path, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["report", str(run), *args])
    return code, capsys.readouterr().err


def _task_metrics_removed(run: Path) -> None:
    path = run / "navida-g1.json"
    doc = json.loads(path.read_text())
    task = ("ne", "os", "sr", "spl", "ndtw", "sdtw", "path_length")
    for entry in doc["runtimes"].values():
        for ep in entry["episodes"]:
            for key in task:
                ep["metrics"].pop(key)
    for key in task:
        doc["runtimes"]["livevln"]["episode_mean"].pop(key)
    path.write_text(json.dumps(doc))


def _cut(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


BENCH_CUTS: list[tuple[str, Callable[[Path], None], int, str]] = [
    ("a-profile-json-missing", lambda r: (r / "navida-g1.json").unlink(), 0,
     "navida-g1.json: missing; left out"),
    ("a-profile-json-truncated", lambda r: _cut(r / "navida-g1.json"), 0,
     "navida-g1.json: cut or not JSON"),
    ("episodes-lack-task-metrics", _task_metrics_removed, 0,
     "navida-g1.json: task metrics missing for livevln; the task table is left out"),
    ("manifest-missing", lambda r: (r / "manifest.json").unlink(), 0, "no manifest.json"),
    ("manifest-truncated", lambda r: _cut(r / "manifest.json"), 0, "manifest.json: cut"),
    ("another-json-without-manifest",
     lambda r: ((r / "manifest.json").unlink(), (r / "other.json").write_text('{"a": 1}')), 0,
     "other.json: not a bench document"),
    ("every-profile-json-truncated",
     lambda r: (_cut(r / "navida-g1.json"), _cut(r / "streamvln-g1.json")), 2,
     "nothing of it can be read"),
    ("emptied", lambda r: [p.unlink() for p in r.iterdir() if p.is_file()], 2,
     "not a bench run folder"),
]
TABLES = {  # what tables.md has and has not after a cut
    "a-profile-json-truncated": (["Continuity (Table II layout), profile streamvln-g1"],
                                 ["profile navida-g1"]),
    "episodes-lack-task-metrics": (["Task metrics (Table I layout), profile streamvln-g1",
                                    "Continuity (Table II layout), profile navida-g1"],
                                   ["Task metrics (Table I layout), profile navida-g1"]),
}


@pytest.mark.parametrize(("cut", "expected_code", "says"), [c[1:] for c in BENCH_CUTS],
                         ids=[c[0] for c in BENCH_CUTS])
def test_report_reads_a_bench_run_cut_in_any_way(
        bench_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        request: pytest.FixtureRequest, cut: Callable[[Path], None], expected_code: int,
        says: str) -> None:
    run = tmp_path / "run"
    shutil.copytree(bench_run, run)
    (run / "report.html").unlink()
    (run / "tables.md").unlink()
    cut(run)
    code, err = _report(run, capsys)
    assert code == expected_code and says in err and "Traceback" not in err
    if expected_code == 0:
        assert (run / "report.html").is_file()
        assert all(line.startswith("livevln report: note: ") for line in err.splitlines())
        tables = (run / "tables.md").read_text()
        has, lacks = TABLES.get(request.node.callspec.id, ([], []))
        assert all(t in tables for t in has) and not any(t in tables for t in lacks)
    else:
        assert not (run / "report.html").exists()
        assert len(err.strip().splitlines()) == 1 and err.startswith("livevln: error: ")


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory: pytest.TempPathFactory, plain_server: str) -> Path:
    """A finished real-time run: two runtimes, two episodes each, with its event logs."""
    out = tmp_path_factory.mktemp("realtime") / "run"
    assert main(["run", "--server", plain_server, "--runtimes", "blocking,livevln",
                 "--episodes", "2", "--time-scale", "0.02", "--quiet", "--out", str(out)]) == 0
    return out


def _killed(run: Path, logs_left: list[str], cut: str | None) -> None:
    """Make ``run`` look killed: only the bench-schema JSON, tables and manifest written at the
    end are gone, the logs after ``logs_left`` never started and ``cut`` is cut half-way."""
    for name in ("navida-g1.json", "manifest.json", "tables.md", "report.html"):
        (run / name).unlink(missing_ok=True)
    for path in (run / "logs").iterdir():
        stem = path.name.split(".")[0]
        if stem not in logs_left and stem != cut:
            path.unlink()
    if cut is not None:
        (run / "logs" / f"{cut}.summary.json").unlink()
        _cut(run / "logs" / f"{cut}.jsonl")


KILLS = [
    # killed after its first complete episode, in the second: the 3-in-5 KeyError 'ne'
    ("after-the-first-episode", ["navida-g1_blocking_ep0"], "navida-g1_blocking_ep1",
     "Task metrics", "navida-g1_blocking_ep1.jsonl: incomplete"),
    # killed in its first episode: continuity metrics up to the kill
    ("in-the-first-episode", [], "navida-g1_blocking_ep0", "Continuity",
     "navida-g1_blocking_ep0.jsonl: incomplete"),
    # one runtime has a complete episode, the next only a cut one: no half-made task means
    ("in-the-second-runtime", ["navida-g1_blocking_ep0", "navida-g1_blocking_ep1"],
     "navida-g1_livevln_ep0", "Continuity", "task metrics left out"),
    # killed after the last log, before the JSON: every episode complete
    ("before-the-json", ["navida-g1_blocking_ep0", "navida-g1_blocking_ep1",
                         "navida-g1_livevln_ep0", "navida-g1_livevln_ep1"], None,
     "Task metrics", "no manifest.json"),
]


@pytest.mark.parametrize(("logs_left", "cut", "table", "says"), [k[1:] for k in KILLS],
                         ids=[k[0] for k in KILLS])
def test_report_reads_a_killed_realtime_run(
        realtime_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        logs_left: list[str], cut: str | None, table: str, says: str) -> None:
    run = tmp_path / "run"
    shutil.copytree(realtime_run, run)
    _killed(run, logs_left, cut)
    code, err = _report(run, capsys)
    assert code == 0 and says in err and "Traceback" not in err
    assert table in (run / "tables.md").read_text()
    assert (run / "report.html").is_file()


def test_report_on_logs_that_hold_nothing_is_an_error(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "navida-g1_blocking_ep0.jsonl").write_text("")
    (tmp_path / "logs" / "navida-g1_blocking_ep1.jsonl").write_bytes(b'{"line": "epi\xff')
    code, err = _report(tmp_path, capsys)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "navida-g1_blocking_ep0.jsonl" in err and "navida-g1_blocking_ep1.jsonl" in err
