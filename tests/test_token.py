"""The token: from a file or the environment, never on a command line, in a manifest or a log."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from test_field import SCALE, _calls, _motion_api

from livevln.cli.deploy import start_server_process

SECRET = "s3cret-token-4f2a"


def test_the_token_travels_by_file_and_environment_only(tmp_path: Path) -> None:
    server, port = start_server_process("navida-g1", SCALE, token=SECRET, navigator="null")
    api, url = _motion_api()
    token_file = tmp_path / "token"
    token_file.write_text(SECRET + "\n")
    token_file.chmod(0o600)
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "livevln.cli.main", "run", "--server",
            f"ws://127.0.0.1:{port}", "--robot", "http", "--robot-url", url, "--instruction",
            "go", "--step-limit", "4", "--time-scale", str(SCALE), "--quiet"]
    env = {k: v for k, v in os.environ.items() if k != "LIVEVLN_TOKEN"}
    try:
        server_cmdline = Path(f"/proc/{server.pid}/cmdline").read_bytes()
        by_file = subprocess.run([*argv, "--token-file", str(token_file), "--out", str(out)],
                                 capture_output=True, text=True, timeout=60, env=env)
        by_env = subprocess.run([*argv, "--out", str(tmp_path / "env")], capture_output=True,
                                text=True, timeout=60, env={**env, "LIVEVLN_TOKEN": SECRET})
        wrong = subprocess.run([*argv, "--out", str(tmp_path / "wrong")], capture_output=True,
                               text=True, timeout=60, env={**env, "LIVEVLN_TOKEN": "nope"})
    finally:
        _calls(api)
        server.terminate()
        _, server_log = server.communicate(timeout=10)
    assert SECRET.encode() not in server_cmdline  # `ps` shows no token for the server
    assert by_file.returncode == 0, by_file.stderr
    assert by_env.returncode == 0, by_env.stderr
    assert wrong.returncode == 2 and "bad_token" in wrong.stderr, wrong.stderr
    assert "Traceback" not in wrong.stderr
    written = b"".join(p.read_bytes() for p in out.rglob("*") if p.is_file())
    assert written and SECRET.encode() not in written  # manifest, JSON, logs
    assert SECRET.encode() not in server_log


def test_a_token_on_the_command_line_is_warned_about_and_redacted(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "livevln.cli.main", "run", "--server",
                           "ws://127.0.0.1:9", "--robot", "http", "--robot-url",
                           "http://127.0.0.1:9", "--instruction", "go", "--token", SECRET,
                           "--out", str(tmp_path / "run")], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2
    assert "--token is visible to every user of this machine" in done.stderr
    assert SECRET not in done.stderr


def test_a_wss_run_end_to_end_through_the_commands(tmp_path: Path) -> None:
    """`serve --cert --key` and `run --server wss:// --ca`, the token by file: exit 0, and the
    token is in no command line, file or log."""
    import re
    import shutil
    import socket
    import time

    import pytest

    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command line")
    from helpers import make_certificate

    cert, key = make_certificate(tmp_path)
    token_file = tmp_path / "token"
    token_file.write_text(SECRET + "\n")
    token_file.chmod(0o600)  # as docs/deployment.md says: no warning about its mode
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k != "LIVEVLN_TOKEN"}
    server = subprocess.Popen([sys.executable, "-m", "livevln.cli.main", "serve", "--navigator",
                               "null", "--profile", "navida-g1", "--time-scale", str(SCALE),
                               "--port", str(port), "--cert", str(cert), "--key", str(key),
                               "--token-file", str(token_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              env=env)
    api, url = _motion_api()
    try:
        deadline = time.monotonic() + 60
        while True:  # listening: a TCP connect succeeds
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None, "no server"
                time.sleep(0.1)
        started = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "livevln.cli.main", "run", "--server",
                               f"wss://127.0.0.1:{port}", "--ca", str(cert), "--token-file",
                               str(token_file), "--robot", "http", "--robot-url", url,
                               "--instruction", "go", "--step-limit", "6", "--time-scale",
                               str(SCALE), "--quiet", "--out", str(tmp_path / "run")],
                              capture_output=True, text=True, timeout=60, env=env)
        took = time.monotonic() - started
        no_ca = subprocess.run([sys.executable, "-m", "livevln.cli.main", "run", "--server",
                                f"wss://127.0.0.1:{port}", "--token-file", str(token_file),
                                "--robot", "http", "--robot-url", url, "--instruction", "go",
                                "--quiet", "--out", str(tmp_path / "no-ca")],
                               capture_output=True, text=True, timeout=60, env=env)
    finally:
        _calls(api)
        server.terminate()
        _, server_log = server.communicate(timeout=10)
    assert done.returncode == 0, done.stderr
    doc = (tmp_path / "run" / "navida-g1.json").read_text()
    assert re.search(r'"server": "wss://127\.0\.0\.1:\d+"', doc)
    written = b"".join(p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file())
    assert SECRET.encode() not in written and SECRET not in server_log
    assert SECRET not in " ".join(server.args)  # type: ignore[arg-type]
    assert no_ca.returncode == 2 and "Traceback" not in no_ca.stderr
    assert len(no_ca.stderr.strip().splitlines()) == 1, no_ca.stderr
    print(f"\nwss:// run end to end: exit 0 in {took:.2f} s; without --ca: "
          f"{no_ca.stderr.strip()}")
