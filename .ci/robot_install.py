"""The light robot install, checked: a venv with only ``livevln[robot]`` drives a real-time episode.

Usage: ``python .ci/robot_install.py ROBOT_VENV`` (``make robot-install`` builds the venv from
``locks/robot.txt``, the ``[robot]`` extra's lock, and runs this with the full venv's Python). The
navigator server (``livevln serve --navigator null``) and the robot's own processes run from the
full install; the robot client runs from ROBOT_VENV alone, against a robot that is not the
simulator (examples/motion_api_server.py, a unicycle behind the HTTP motion API) and, when the full
install has the DDS node, against the simulated base over ROS 2 / DDS. Prints the venv's size,
the client's import time and every third-party module it imported; exits 1 on any failure.
"""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCALE = 0.2
HEAVY = {"mujoco", "skfmm", "matplotlib", "torch", "transformers", "scipy"}

CLIENT = """
import json, sys, time
started = time.perf_counter()
from livevln.cli.main import main
imported_s = time.perf_counter() - started
code = main(sys.argv[1:])
stdlib = set(sys.stdlib_module_names)
third = sorted({n.split(".")[0] for n in sys.modules} - stdlib - {"livevln", "__main__"}
               - {"cython_runtime"})
third = [n for n in third if not n.startswith("_")]
print("CLIENT " + json.dumps({"import_s": imported_s, "third_party": third}))
sys.exit(code)
"""


def _motion_api(python: Path) -> tuple[subprocess.Popen[str], str]:
    """examples/motion_api_server.py from ``python``, once it says where it listens (a
    deadline on the wait: a child that never prints must not hang ``make test``)."""
    proc = subprocess.Popen([str(python), str(ROOT / "examples" / "motion_api_server.py"),
                             "--port", "0", "--time-scale", str(SCALE)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    stdout = proc.stdout
    threading.Thread(target=lambda: lines.put(stdout.readline()), daemon=True).start()
    try:
        found = re.search(r"listening on (http://\S+)", lines.get(timeout=60))
    except queue.Empty:
        found = None
    if not found:
        proc.kill()
        raise SystemExit("the motion API server did not start")
    return proc, found.group(1)


def _client(venv: Path, argv: list[str], out: Path, env: dict[str, str] | None = None
            ) -> dict[str, object]:
    python = str(venv / "bin" / "python")
    started = time.monotonic()
    done = subprocess.run([python, "-c", CLIENT, *argv, "--out", str(out)],
                          capture_output=True, text=True, timeout=180, env=env)
    wall = time.monotonic() - started
    line = next((x for x in done.stdout.splitlines() if x.startswith("CLIENT ")), None)
    if done.returncode != 0 or line is None:
        raise SystemExit(f"the robot client failed (exit {done.returncode}):\n{done.stdout}\n"
                         f"{done.stderr}")
    report: dict[str, object] = json.loads(line[len("CLIENT "):])
    heavy = HEAVY & set(report["third_party"])  # type: ignore[arg-type]
    if heavy:
        raise SystemExit(f"the robot client imported {sorted(heavy)}")
    doc = json.loads((out / "navida-g1.json").read_text())
    episode = doc["runtimes"]["livevln"]["episodes"][0]
    report.update(wall_s=wall, outcome=episode["outcome"], n_round=episode["metrics"]["n_round"],
                  t_episode=episode["metrics"]["t_episode"],
                  path_length=episode["metrics"]["path_length"])
    return report


def main() -> int:
    venv = Path(sys.argv[1]).resolve()
    size = subprocess.run(["du", "-sm", str(venv)], capture_output=True, text=True).stdout
    print(f"robot venv {venv.name}: {size.split()[0]} MB (locks/robot.txt)")
    from livevln.cli.deploy import start_server_process

    server, port = start_server_process("navida-g1", SCALE, navigator="null")
    procs: list[subprocess.Popen[str]] = []
    try:
        common = ["run", "--server", f"ws://127.0.0.1:{port}", "--instruction",
                  "go down the corridor and stop", "--step-limit", "8", "--time-scale",
                  str(SCALE)]
        api, url = _motion_api(venv / "bin" / "python")
        procs.append(api)
        with tempfile.TemporaryDirectory() as tmp:
            http = _client(venv, [*common, "--robot", "http", "--robot-url", url],
                           Path(tmp) / "http")
        print(f"HTTP motion API: {json.dumps(http)}")
        if os.environ.get("LIVEVLN_SKIP_DDS") != "1" and _has_dds_node():
            from livevln.adapters.robots.ros2 import loopback_dds_config
            from livevln.adapters.robots.ros2_node import NodeProcess

            domain = 100 + os.getpid() % 100
            uri = loopback_dds_config()
            with NodeProcess(["--time-scale", str(SCALE), "--domain-id", str(domain),
                              "--images"], env={"CYCLONEDDS_URI": uri}), \
                    tempfile.TemporaryDirectory() as tmp:
                dds = _client(venv, [*common, "--robot", "ros2", "--ros2-domain", str(domain),
                                     "--motion", "continuous"], Path(tmp) / "dds",
                              env={**os.environ, "CYCLONEDDS_URI": uri})
            print(f"ROS 2 over DDS: {json.dumps(dds)}")
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(timeout=10)
        server.terminate()
        server.wait(timeout=10)
    print("robot install: ok")
    return 0


def _has_dds_node() -> bool:
    import importlib.util

    return (importlib.util.find_spec("livevln.adapters.robots.ros2_node") is not None
            and importlib.util.find_spec("cyclonedds") is not None)


if __name__ == "__main__":
    raise SystemExit(main())
