"""What the benchmarks read of a process from /proc (memory, descriptors, threads, CPU), and
their percentiles: shared by soak.py and hostile_clients.py (scripts that import it from their
own folder)."""

from __future__ import annotations

import os

import numpy as np


def proc_status(pid: int | str) -> dict[str, int]:
    """VmRSS (kB), open file descriptors and threads of a process, from /proc."""
    out = {"rss_kb": 0, "fds": 0, "threads": 0}
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                out["rss_kb"] = int(line.split()[1])
            elif line.startswith("Threads:"):
                out["threads"] = int(line.split()[1])
    out["fds"] = len(os.listdir(f"/proc/{pid}/fd"))
    return out


def cpu_s(pid: int | str) -> float:
    """User + system CPU seconds of the whole process (every thread)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")
