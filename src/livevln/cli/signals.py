"""SIGTERM and SIGHUP handled as Ctrl-C: the robot halted, what was measured written, exit 128+N.

systemd, ``docker stop`` and Kubernetes end a process with SIGTERM, a closed SSH session with
SIGHUP. While ``stop_signals`` lasts, either raises ``KeyboardInterrupt("SIGTERM")`` (or
``"SIGHUP"``) in the main thread, where Ctrl-C raises ``KeyboardInterrupt``, so that every
command stops the way it stops on Ctrl-C (``livevln run``: the driver halts the robot, then the
run's JSON, tables and manifest are written). A repeat of either while the first is being
handled is ignored, so that it cannot cut the halt or the writing short (SIGKILL still ends the
process at once); Ctrl-C keeps Python's own handler. ``exit_code`` is the conventional 128 + the
signal's number: 130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

from livevln.drivers.realtime import interrupt_signal

HANDLED = (signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """SIGTERM and SIGHUP raise ``KeyboardInterrupt(<name>)`` while this lasts (the main
    thread only: elsewhere, nothing is changed); the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised: list[int] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if raised:  # already stopping: let the halt and the writing finish
            return
        raised.append(signum)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, on_signal) for sig in HANDLED}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def exit_code(exc: BaseException) -> int:
    """128 + the number of the signal that raised ``exc`` (SIGINT for a plain Ctrl-C)."""
    return 128 + int(interrupt_signal(exc))
