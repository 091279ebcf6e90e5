"""Issue 23, second round, the CLI's part: signals halt the robot and keep the run, writers
never follow links, and bad input is one line (real processes, real files, loopback robots)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from livevln.cli.deploy import start_server_process

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SCALE = 0.2  # wall seconds per robot second


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    proc, port = start_server_process("navida-g1", SCALE, navigator="null")
    try:
        yield f"ws://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _cli(*argv: str, timeout: float = 120.0, python: str = PY) -> subprocess.CompletedProcess[str]:
    return subprocess.run([python, "-m", "livevln.cli.main", *argv], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_a_ros2_base_without_odometry_is_said_once(server: str, tmp_path: Path) -> None:
    """No base on the domain: the reset, the halt and the last odometry reading all fail with
    the same sentence, which the operator reads once."""
    done = _cli("run", "--server", server, "--robot", "ros2", "--ros2-backend",
                "dds", "--ros2-domain", "97", "--motion", "continuous", "--instruction", "walk",
                "--time-scale", str(SCALE), "--out", str(tmp_path / "run"), "--format", "csv")
    assert "Traceback" not in done.stderr, done.stderr
    final = [line for line in done.stderr.splitlines() if line.startswith("livevln run: ep")]
    assert len(final) == 1 and final[0].count("no odometry on") == 1, done.stderr
