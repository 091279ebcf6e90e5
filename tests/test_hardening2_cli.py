"""Issue 23, second round, the CLI's part: signals halt the robot and keep the run, writers
never follow links, and bad input is one line (real processes, real files, loopback robots)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import null_server

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SCALE = 0.2  # wall seconds per robot second


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    yield from null_server(SCALE)


def _cli(*argv: str, timeout: float = 120.0, python: str = PY) -> subprocess.CompletedProcess[str]:
    return subprocess.run([python, "-m", "livevln.cli.main", *argv], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("robot", ["http", "ros2"])
def test_a_robot_unreachable_at_the_start_is_one_line_and_exit_2(robot: str, server: str,
                                                                 tmp_path: Path) -> None:
    """As for an unreachable server: one line naming the robot, no tables of zeros, nothing
    written. No HTTP server on the port; no ROS 2 base on the domain (whose reset, halt and
    last odometry reading all failed with one sentence, said three times)."""
    where = (["--robot", "http", "--robot-url", "http://127.0.0.1:9"] if robot == "http" else
             ["--robot", "ros2", "--ros2-backend", "dds", "--ros2-domain", "97", "--motion",
              "continuous"])
    out = tmp_path / "run"
    done = _cli("run", "--server", server, *where, "--instruction", "walk", "--time-scale",
                str(SCALE), "--out", str(out))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith(
        f"livevln: error: the robot failed its first reset, before any episode (--robot {robot}"
    ), lines
    assert lines[0].count("Connection refused" if robot == "http" else "no odometry on") == 1
    assert done.stdout == ""  # no tables
    assert not out.exists() or not any(out.iterdir())


# ---- item 4: writers replace files atomically and never write through a link ----------------

MOTION_API = ROOT / "examples" / "motion_api_server.py"


def _motion_api(*options: str) -> tuple[subprocess.Popen[str], str]:
    """examples/motion_api_server.py on a free port (its request log on stderr)."""
    proc = subprocess.Popen([PY, str(MOTION_API), "--port", "0", "--time-scale", str(SCALE),
                             "--verbose", *options], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("listening on http://127.0.0.1:"):
        proc.kill()
        raise AssertionError(f"motion API did not start: {line!r}")
    return proc, line.split()[-1]


def _linked(folder: Path, names: tuple[str, ...], victims: Path) -> dict[Path, str]:
    """Each of ``names`` in ``folder`` a symbolic link to a file of ``victims`` (outside the
    run folder); returns those files and what they hold."""
    victims.mkdir(exist_ok=True)
    held = {}
    for name in names:
        target = victims / name.replace("/", "_")
        own = f"the victim's own {name}"  # JSON where a check reads it as a JSON file's
        target.write_text(json.dumps({"own": own}) if name.endswith(".json") else own)
        link = folder / name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.unlink(missing_ok=True)
        link.symlink_to(target)
        held[target] = target.read_text()
    return held


def _bench(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return _cli("bench", "--episodes", "1", "--runtimes", "livevln", "--profile", "navida-g1",
                "--out", str(out), *extra)


WRITERS = ("bench", "report", "simulate", "fleet", "run")


@pytest.mark.parametrize("writer", WRITERS)
def test_a_writer_replaces_links_in_its_folder_and_leaves_their_targets_alone(
        writer: str, server: str, tmp_path: Path) -> None:
    out, victims = tmp_path / "out", tmp_path / "victims"
    if writer == "bench":
        assert _bench(out).returncode == 0
        # manifest.json stays real: it is what lets bench --force write into the folder again
        held = _linked(out, ("report.html", "tables.md", "episodes.csv", "navida-g1.json",
                             "img/waiting_ratio.png"), victims)
        done = _bench(out, "--force")
    elif writer == "report":
        assert _bench(out).returncode == 0
        held = _linked(out, ("report.html", "tables.md", "img/waiting_ratio.png"), victims)
        done = _cli("report", str(out))
    elif writer in ("simulate", "fleet"):
        argv = (("simulate", "--episodes", "2", "--runtimes", "blocking,livevln")
                if writer == "simulate" else
                ("fleet", "--robots", "1", "--duration", "20", "--runtimes", "livevln"))
        assert _cli(*argv, "--report", str(out)).returncode == 0
        json_name = f"{writer}.json"
        figure = "img/pareto-navida-g1.png" if writer == "simulate" else \
            "img/capacity-fleet-7b.png"
        # the mark file stays real: it is what lets the command write into the folder again
        held = _linked(out, ("report.html", "tables.md", figure), victims)
        held.update(_linked(tmp_path, (json_name,), victims))
        done = _cli(*argv, "--report", str(out), "--json", str(tmp_path / json_name))
    else:
        out.mkdir()
        held = _linked(out, ("manifest.json", "tables.md", "navida-g1.json",
                             "logs/navida-g1_livevln_ep0.jsonl",
                             "logs/navida-g1_livevln_ep0.summary.json"), victims)
        api, url = _motion_api()
        try:
            done = _cli("run", "--server", server, "--robot", "http", "--robot-url", url,
                        "--instruction", "walk to the door", "--step-limit", "4",
                        "--time-scale", str(SCALE), "--out", str(out))
        finally:
            api.terminate()
            api.wait(timeout=10)
    assert done.returncode == 0, done.stderr
    for target, text in held.items():
        assert target.read_text() == text, f"{target} was written through a link"
    links = [p for p in out.rglob("*") if p.is_symlink()]
    assert links == [], f"links left in the run folder: {links}"
    assert not [p for p in out.rglob(".*.tmp")], "a temporary file was left behind"


@pytest.mark.parametrize("where", ["img", "out"])
def test_a_folder_linked_out_of_the_tree_is_refused_in_one_line(where: str, tmp_path: Path
                                                                ) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("keep")
    tree = tmp_path / "runs"
    tree.mkdir()
    if where == "img":  # a report folder whose img/ leads elsewhere
        out = tree / "sim"
        out.mkdir()
        (out / "img").symlink_to(elsewhere)
        done = _cli("simulate", "--episodes", "1", "--runtimes", "livevln", "--report", str(out))
    else:  # the run folder itself
        out = tree / "bench"
        out.symlink_to(elsewhere)
        done = _bench(out)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "symbolic link" in lines[0] and "refusing" in lines[0], lines
    assert sorted(p.name for p in elsewhere.iterdir()) == ["keep.txt"]
    # a link within the tree is followed: runs/latest -> runs/b1
    (tree / "b1").mkdir()
    (tree / "latest").symlink_to(tree / "b1")
    done = _cli("simulate", "--episodes", "1", "--runtimes", "livevln", "--report",
                str(tree / "latest"))
    assert done.returncode == 0, done.stderr
    assert (tree / "b1" / "report.html").is_file()


# ---- item 3: SIGTERM and SIGHUP stop `run` as Ctrl-C does -------------------------------------

# The CLI in a new session whose controlling terminal is the pty named in argv[1]: when the
# test closes the pty's master, the kernel hangs the terminal up and sends SIGHUP, as sshd
# does when an SSH session closes.
ON_A_TERMINAL = """
import os, sys
os.setsid()
fd = os.open(sys.argv[1], os.O_RDWR)  # a session leader opening a tty: its controlling one
for n in (0, 1, 2):
    os.dup2(fd, n)
os.execv(sys.executable, [sys.executable, "-m", "livevln.cli.main", *sys.argv[2:]])
"""


class _Terminal:
    """A pty whose output is read (and dropped) until ``hang_up`` closes it."""

    def __init__(self) -> None:
        import os
        import threading

        self.master, self.slave = os.openpty()
        self.name = os.ttyname(self.slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        import os
        import select

        while not self._stop.is_set():
            if select.select([self.master], [], [], 0.05)[0]:
                try:
                    os.read(self.master, 65536)
                except OSError:
                    break
        os.close(self.master)  # here, so that no read holds it open: the hangup is now

    def hang_up(self) -> None:
        import os

        os.close(self.slave)
        self._stop.set()
        self._thread.join(timeout=5)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_signal_halts_the_robot_then_writes_what_was_measured(sig: str, server: str,
                                                                 tmp_path: Path) -> None:
    import signal
    import threading
    import time
    import urllib.request

    api, url = _motion_api()
    calls: list[tuple[float, str]] = []

    def pump() -> None:
        assert api.stderr is not None
        for line in api.stderr:
            calls.append((time.monotonic(), line))

    threading.Thread(target=pump, daemon=True).start()
    out = tmp_path / "run"
    argv = ["run", "--server", server, "--robot", "http", "--robot-url", url, "--instruction",
            "walk to the door", "--step-limit", "400", "--time-scale", str(SCALE), "--out",
            str(out)]
    terminal = _Terminal() if sig == "SIGHUP" else None
    try:
        if terminal is not None:  # a real hangup: the terminal goes, then SIGHUP comes
            client = subprocess.Popen([PY, "-c", ON_A_TERMINAL, terminal.name, *argv],
                                      cwd=ROOT, stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        else:
            client = subprocess.Popen([PY, "-m", "livevln.cli.main", *argv], cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True)
        deadline = time.monotonic() + 60
        while sum("POST /forward" in c for _, c in calls) < 3:  # the robot is on its way
            assert time.monotonic() < deadline and client.poll() is None, calls[-5:]
            time.sleep(0.02)
        signalled = time.monotonic()
        if terminal is not None:
            terminal.hang_up()
        else:
            client.send_signal(signal.SIGTERM)
        _, err = client.communicate(timeout=30)
        pose = []
        for _ in range(2):
            time.sleep(0.2)
            pose.append(urllib.request.urlopen(f"{url}/pose", timeout=2).read())
    finally:
        api.terminate()
        api.wait(timeout=10)
    code = 128 + int(signal.Signals[sig])
    assert client.returncode == code, (client.returncode, err)
    assert any("POST /stop" in c for t, c in calls if t >= signalled), "no stop after " + sig
    assert pose[0] == pose[1]  # the robot is at rest
    if err:
        assert "Traceback" not in err and f"interrupted by {sig}" in err, err
    doc = json.loads((out / "navida-g1.json").read_text())
    assert doc["interrupted"] == sig
    episode = doc["runtimes"]["livevln"]["episodes"][0]
    assert episode["outcome"] == "error" and sig in episode["reason"]
    assert episode["metrics"]["n_round"] >= 1 and episode["metrics"]["path_length"] > 0
    assert "Continuity" in (out / "tables.md").read_text()
    assert json.loads((out / "manifest.json").read_text())["profiles"] == ["navida-g1"]
    assert (out / "logs" / "navida-g1_livevln_ep0.summary.json").is_file()


# ---- item 9: what used to be a traceback is one line naming the field, exit 2 ---------------


def _episode_file(tmp_path: Path, field: str, value: object) -> Path:
    """val_unseen's first episode with ``field`` (a dotted path) set to ``value``."""
    import gzip
    from importlib import resources

    raw = (resources.files("livevln.world") / "data" / "val_unseen.json.gz").read_bytes()
    entry = json.loads(gzip.decompress(raw))["episodes"][0]
    *parents, last = field.split(".")
    inner = entry
    for name in parents:
        inner = inner[name]
    inner[last] = value
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps({"episodes": [entry]}))
    return path


@pytest.mark.parametrize(("case", "field"), [
    ("profile nested 5,000 deep", "latency"),
    ("start_position 1e308", "start_position"),
    ("a scene id of 5,000 digits", "scene_id"),
])
def test_a_former_traceback_is_one_line_naming_the_field(case: str, field: str,
                                                         tmp_path: Path) -> None:
    if case.startswith("profile"):
        path = tmp_path / "deep.toml"
        path.write_text('version = 1\nname = "deep"\nnavigator = "navida"\n'
                        f'latency = {"[" * 5000}{"]" * 5000}\n')
        done = _cli("simulate", "--profile", str(path), "--episodes", "1")
    else:
        value = [1e308, 0.0, 0.0] if field == "start_position" else "apt-" + "1" * 5000
        done = _cli("bench", "--split", str(_episode_file(tmp_path, field, value)),
                    "--episodes", "1", "--runtimes", "livevln", "--profile", "navida-g1",
                    "--out", str(tmp_path / "out"))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("livevln: error: "), lines[-3:]
    assert f"field '{field}'" in lines[0], lines[0]


def test_a_300_kb_instruction_is_cut_where_a_figure_draws_it(tmp_path: Path) -> None:
    """The report's trajectory figure is titled with the instruction: 300 KB of it took 23 s
    to lay out (1 MB kept bench busy past 120 s). Cut, the bench takes what a short one does
    (the same episode, the same figures)."""
    import time

    took = {}
    for name, text in (("short", "walk past the sofa and stop"),
                       ("long", ("walk past the sofa and stop " * 11_000)[:300_000])):
        folder = tmp_path / name
        folder.mkdir()
        split = _episode_file(folder, "instruction.instruction_text", text)
        started = time.monotonic()
        done = _cli("bench", "--split", str(split), "--episodes", "1", "--runtimes", "livevln",
                    "--profile", "navida-g1", "--out", str(folder / "out"))
        took[name] = time.monotonic() - started
        assert done.returncode == 0, done.stderr[-2000:]
        assert (folder / "out" / "img" / "trajectory_navida-g1_ep0.png").stat().st_size > 1000
    print(f"\nbench, 1 episode: {took['short']:.2f} s with a short instruction, "
          f"{took['long']:.2f} s with 300 KB")
    assert took["long"] < 3 * took["short"], took


ROBOT_VENV = Path(os.environ.get("LIVEVLN_ROBOT_VENV", ROOT / ".venv-robot"))
ROBOT_PYTHON = ROBOT_VENV / "bin" / "python"


@pytest.mark.skipif(not ROBOT_PYTHON.exists() and "LIVEVLN_ROBOT_VENV" not in os.environ,
                    reason=f"no robot venv at {ROBOT_VENV} (make robot-install)")
def test_report_on_the_robot_install_writes_the_tables_and_says_how_to_get_figures(
        server: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    api, url = _motion_api()
    try:
        ran = _cli("run", "--server", server, "--robot", "http", "--robot-url", url,
                   "--instruction", "walk to the door", "--step-limit", "4", "--time-scale",
                   str(SCALE), "--out", str(out), python=str(ROBOT_PYTHON))
    finally:
        api.terminate()
        api.wait(timeout=10)
    assert ran.returncode == 0, ran.stderr
    (out / "tables.md").unlink()
    done = _cli("report", str(out), python=str(ROBOT_PYTHON))  # no matplotlib there
    assert done.returncode == 0, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("livevln report: note: no figures"), lines
    assert "pip install '.[report]'" in lines[0]
    assert "Continuity" in (out / "tables.md").read_text()
    assert "Continuity" in (out / "report.html").read_text()
    assert not (out / "img").exists()


def test_report_reads_a_manifest_of_other_types_without_a_traceback(tmp_path: Path) -> None:
    """A run folder may come from anywhere: manifest fields of the wrong type are left out and
    said, a note that is not a string is shown as its JSON."""
    out = tmp_path / "bench"
    assert _bench(out).returncode == 0
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.update(notes=[{"x": 1}, "a plain note"], command={"rm": "-rf"}, timing="fast",
                    livevln_version=7)
    (out / "manifest.json").write_text(json.dumps(manifest))
    done = _cli("report", str(out))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    for said in ("'command' is not a string", "'livevln_version' is not a string",
                 "'timing' is not an object of numbers", '{"x": 1}', "a plain note"):
        assert said in done.stderr
    page = (out / "report.html").read_text()
    assert "{&quot;x&quot;: 1}" in page and "a plain note" in page
