"""Bench tasks as Ray remote tasks (``livevln bench --ray``): the only module that imports ray."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from livevln.adapters.extras import require
from livevln.adapters.ray_address import check_ray_address
from livevln.core.errors import ConfigError

T = TypeVar("T")
R = TypeVar("R")

LOCAL = "local"
"""The address that starts a new Ray instance on this machine (Ray's own meaning of it)."""


def slots(resources: dict[str, Any]) -> int:
    """How many one-CPU tasks a cluster with ``resources`` runs at once (at least 1)."""
    return max(1, int(resources.get("CPU", 1)))


@contextlib.contextmanager
def ray_map(fn: Callable[[T], R], items: Sequence[T], address: str,
            cpus: int | None = None) -> Iterator[tuple[Iterator[R], int]]:
    """``fn`` over ``items`` as Ray remote tasks of one CPU each, all submitted at once; yields
    the results in the order of ``items`` (as ``ProcessPoolExecutor.map`` does) and how many
    tasks the cluster runs at once.

    ``address`` is ``"local"`` (a new Ray instance on this machine with ``cpus`` CPUs, None:
    all of them; shut down on exit) or a running cluster's (``auto``, ``host:6379``,
    ``ray://host:10001``; ``cpus`` is ignored: the cluster's CPUs decide; this driver
    disconnects on exit, the cluster keeps running). When this process is already connected
    to Ray (``ray.init`` called by the caller), that connection is used and left open.
    ``fn`` must be importable by name on the cluster's workers (a module-level function of an
    installed package). A task's exception is raised here as itself, chained to Ray's error."""
    require("ray", "livevln bench --ray")
    import ray

    started = not ray.is_initialized()
    if started:
        check_ray_address(address)  # an unknown host says so, not as Ray's error for it
    if started:
        options: dict[str, Any] = {"logging_level": logging.WARNING}
        if address == LOCAL:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no report for our tasks
            options.update(num_cpus=cpus, include_dashboard=False)
        try:
            ray.init(address=address, **options)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            flag = "--ray" if address == LOCAL else f"--ray {address}"
            raise ConfigError(f"{flag}: cannot start or join a Ray cluster "
                              f"({type(exc).__name__}: {exc})") from None
    refs: list[Any] = []
    try:
        remote = ray.remote(num_cpus=1)(fn)
        refs = [remote.remote(item) for item in items]

        def gathered() -> Iterator[R]:
            for ref in refs:
                try:
                    yield ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    if isinstance(exc.cause, BaseException):
                        raise exc.cause from exc
                    raise

        yield gathered(), slots(ray.cluster_resources())
    except BaseException:
        for ref in refs:  # a failure or an interrupt: nothing left running on a joined cluster
            with contextlib.suppress(Exception):
                ray.cancel(ref)
        raise
    finally:
        if started:
            ray.shutdown()
