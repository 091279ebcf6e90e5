"""A Ray cluster's address (``--ray``) checked before Ray is asked to join it: an unknown host or
a port where nothing listens is one line saying so, not the error Ray raises for it (an
``AuthenticationError`` or a long wait for ``ray://`` addresses)."""

from __future__ import annotations

import socket
import urllib.parse

from livevln.core.errors import ConfigError

CONNECT_TIMEOUT_S = 5.0
"""How long the check waits for the cluster's port to accept a connection."""

DEFAULT_PORTS = {"ray": 10001, "": 6379}
"""The port of an address without one: Ray Client's (``ray://``), else the head's GCS."""


def host_and_port(address: str) -> tuple[str, int] | None:
    """The host and port of a cluster's address (``ray://host:10001``, ``host:6379``); None for
    ``local`` and ``auto``, which name no host."""
    if address in ("local", "auto"):
        return None
    parts = urllib.parse.urlsplit(address if "://" in address else f"//{address}")
    if parts.scheme not in DEFAULT_PORTS:
        raise ConfigError(f"--ray {address}: expected auto, host:6379 or ray://host:10001")
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"--ray {address}: the port must be a number in 0..65535") from None
    if not parts.hostname:
        raise ConfigError(f"--ray {address}: no host")
    return parts.hostname, port or DEFAULT_PORTS[parts.scheme]


def check_ray_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Resolve the address's host and connect to its port once: an unknown host, a refused or
    unanswered connection is a ``ConfigError`` naming it (``local`` and ``auto`` pass)."""
    found = host_and_port(address)
    if found is None:
        return
    host, port = found
    try:
        socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--ray {address}: unknown host {host!r} ({exc.strerror}): no Ray "
                          "cluster can be joined there") from None
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except TimeoutError:
        raise ConfigError(f"--ray {address}: {host}:{port} did not answer in "
                          f"{timeout_s:g} s (a firewall, or the wrong host?)") from None
    except OSError as exc:
        what = ("nothing listens there: is the cluster's head running, and is this its "
                + ("Ray Client port (10001 by default)?" if address.startswith("ray://")
                   else "GCS port (6379 by default)?"))
        if not isinstance(exc, ConnectionRefusedError):
            what = exc.strerror or str(exc)
        raise ConfigError(f"--ray {address}: cannot connect to {host}:{port} ({what})") from None
