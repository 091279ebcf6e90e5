"""Progress on stderr when it is not a terminal: plain lines, a few per task (at most one every
``EVERY_S`` seconds, and one when the task is done), never one per episode."""

from __future__ import annotations

import io
import re
import subprocess
import sys

from livevln.cli.progress import EVERY_S, PlainProgress


class _Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_lines_come_every_few_seconds_and_once_at_the_end() -> None:
    clock, out = _Clock(), io.StringIO()
    advance = PlainProgress(out, "bench", every_s=EVERY_S, clock=clock).task("navida-g1", 1000)
    for _ in range(1000):  # 1000 episodes over 40 s
        clock.now += 0.04
        advance(1)
    lines = out.getvalue().splitlines()
    assert 40 / EVERY_S - 1 <= len(lines) <= 40 / EVERY_S + 1
    assert lines[-1] == "livevln bench: navida-g1: 1000/1000 episodes (100%), 40 s"
    first = re.fullmatch(r"livevln bench: navida-g1: (\d+)/1000 episodes \((\d+)%\), (\d+) s, "
                         r"about (\d+) s left", lines[0])
    assert first is not None
    done, percent, elapsed, left = map(int, first.groups())
    assert percent == done // 10 and elapsed == EVERY_S and abs(elapsed + left - 40) <= 1
    counts = [int(re.search(r": (\d+)/", line).group(1)) for line in lines]  # type: ignore[union-attr]
    assert counts == sorted(counts) and len(set(counts)) == len(counts)


def test_a_quick_task_says_so_once_and_more_items_say_nothing_more() -> None:
    clock, out = _Clock(), io.StringIO()
    advance = PlainProgress(out, "fleet", "robot runs", clock=clock).task("fleet-7b", 10)
    advance(4)
    assert out.getvalue() == ""
    advance(6)
    advance(3)  # the refined fleet sizes beyond the total: no second final line
    assert out.getvalue() == "livevln fleet: fleet-7b: 10/10 robot runs (100%), 0 s\n"


def test_a_piped_simulate_prints_its_progress_on_stderr() -> None:
    done = subprocess.run([sys.executable, "-m", "livevln.cli.main", "simulate", "--episodes",
                           "30", "--runtimes", "livevln,blocking", "--profile",
                           "navida-g1,streamvln-g1"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("livevln simulate: ")]
    finals = [line for line in lines if "/90 episodes (100%)" in line]  # with the floor
    assert [f.split(":")[1].strip() for f in finals] == ["navida-g1", "streamvln-g1"]
    assert len(lines) < 10  # not one per episode
    assert "livevln simulate:" not in done.stdout
