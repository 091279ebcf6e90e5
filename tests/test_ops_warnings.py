"""What the commands say about how exposed they are: a token file others can read, a server
listening beyond loopback (with or without token and TLS), and a Ray address whose host does
not exist or where nothing listens."""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from livevln.adapters.ray_address import check_ray_address, host_and_port
from livevln.cli.deploy import exposure
from livevln.cli.options import _token
from livevln.core.errors import ConfigError

CLI = [sys.executable, "-m", "livevln.cli.main"]


def _token_args(path: Path) -> argparse.Namespace:
    return argparse.Namespace(token_file=path, token="")


@pytest.mark.parametrize(("mode", "warned"), [(0o644, True), (0o640, True), (0o604, True),
                                              (0o600, False), (0o400, False)])
def test_a_token_file_others_may_read_is_warned_about_in_one_line(
        mode: int, warned: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "token"
    path.write_text("s3cret\n")
    path.chmod(mode)
    assert _token(_token_args(path)) == "s3cret"
    err = capsys.readouterr().err
    if warned:
        assert err == (f"livevln: warning: {path} is mode {mode:03o}: other users of this "
                       f"machine may read the token in it; chmod 600 {path}\n")
        assert "s3cret" not in err
    else:
        assert err == ""


def test_what_listening_beyond_loopback_exposes() -> None:
    bare, token_only, both = (exposure("0.0.0.0", t, s) for t, s in
                              ((False, False), (True, False), (True, True)))
    assert bare.startswith("warning:") and "every host that reaches it can drive" in bare
    assert token_only.startswith("warning:") and "need the token" in token_only
    assert "unencrypted" in token_only and "every host" not in token_only
    assert not both.startswith("warning") and "can drive" not in both
    assert "only clients that send the token" in both and "TLS" in both


def test_serve_with_token_and_tls_on_every_interface_says_what_is_true(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command line")
    from helpers import make_certificate

    cert, key = make_certificate(tmp_path)
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    token.chmod(0o600)
    server = subprocess.Popen([*CLI, "serve", "--navigator", "null", "--host", "0.0.0.0",
                               "--port", "0", "--token-file", str(token), "--cert", str(cert),
                               "--key", str(key)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert server.stderr is not None
        deadline = time.monotonic() + 60
        lines = []
        while time.monotonic() < deadline:  # up to the "serving" line
            line = server.stderr.readline()
            lines.append(line)
            if not line or "serving" in line:
                break
    finally:
        server.terminate()
        server.communicate(timeout=20)
    said = "".join(lines)
    assert "listening on 0.0.0.0 with TLS (wss://): only clients that send the token" in said
    assert "can drive the navigator" not in said and "warning" not in said


def test_a_ray_address_is_parsed_as_ray_reads_it() -> None:
    assert host_and_port("ray://head:10001") == ("head", 10001)
    assert host_and_port("ray://head") == ("head", 10001)
    assert host_and_port("10.0.0.5:6379") == ("10.0.0.5", 6379)
    assert host_and_port("auto") is None and host_and_port("local") is None
    with pytest.raises(ConfigError, match=r"--ray http://head:1: expected auto"):
        host_and_port("http://head:1")


def test_an_unknown_ray_host_or_a_closed_port_is_said_as_such() -> None:
    with pytest.raises(ConfigError, match=r"unknown host 'no-such-host\.invalid'"):
        check_ray_address("ray://no-such-host.invalid:10001")
    with socket.socket() as s:  # a port of this machine where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConfigError, match=rf"cannot connect to 127\.0\.0\.1:{port} \(nothing "
                                          r"listens there.*Ray Client port"):
        check_ray_address(f"ray://127.0.0.1:{port}")


def test_bench_on_an_unknown_ray_host_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    done = subprocess.run([*CLI, "bench", "--ray", "ray://no-such-host.invalid:10001",
                           "--episodes", "1", "--runtimes", "livevln", "--profile", "navida-g1",
                           "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.startswith("livevln: error")]
    assert len(lines) == 1 and "unknown host 'no-such-host.invalid'" in lines[0]
    assert "AuthenticationError" not in done.stderr and "Traceback" not in done.stderr
