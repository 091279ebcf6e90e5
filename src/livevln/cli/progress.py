"""Progress of the long commands (``bench``, ``simulate``, ``fleet``) on stderr: a bar in a
terminal, plain lines when stderr is a pipe or a file (a CI log, ``2> log``, ``nohup``).

A plain line is printed at most every ``EVERY_S`` seconds, and once when a task is complete, so
that 1000 episodes make a few lines rather than 1000:

    livevln bench: navida-g1: 412/1000 episodes (41%), 30 s, about 43 s left
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import IO, Any, Protocol

EVERY_S = 5.0
"""Seconds between two plain progress lines of a task (its last line comes when it is done)."""


class Progress(Protocol):
    def task(self, name: str, total: int) -> Callable[[int], None]:
        """A task of ``total`` items: the function to call with each batch of items done."""
        ...


@dataclass(slots=True)
class _Task:
    name: str
    total: int
    started: float
    done: int = 0
    last_line: float = 0.0
    finished: bool = False


class PlainProgress:
    """Progress as plain lines on ``stream``: one every ``every_s`` seconds of a task at most,
    and one when it is done; ``clock`` gives seconds (``time.monotonic``)."""

    def __init__(self, stream: IO[str], command: str, unit: str = "episodes",
                 every_s: float = EVERY_S, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.stream, self.command, self.unit = stream, command, unit
        self.every_s, self.clock = every_s, clock

    def task(self, name: str, total: int) -> Callable[[int], None]:
        now = self.clock()
        state = _Task(name, max(1, total), now, last_line=now)

        def advance(n: int) -> None:
            self._advance(state, n)

        return advance

    def _advance(self, task: _Task, n: int) -> None:
        task.done += n
        now = self.clock()
        complete = task.done >= task.total
        if task.finished or not (complete or now - task.last_line >= self.every_s):
            return
        task.last_line, task.finished = now, complete
        elapsed = now - task.started
        shown = min(task.done, task.total)
        line = (f"livevln {self.command}: {task.name}: {shown}/{task.total} {self.unit} "
                f"({100 * shown // task.total}%), {elapsed:.0f} s")
        if not complete and task.done > 0:
            line += f", about {elapsed * (task.total - task.done) / task.done:.0f} s left"
        with contextlib.suppress(OSError, ValueError):  # a closed pipe stops no run
            print(line, file=self.stream, flush=True)


class _Bar:
    """rich's progress bar on stderr's terminal (gone once the command is done)."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def task(self, name: str, total: int) -> Callable[[int], None]:
        bar = self.bar
        task_id = bar.add_task(name, total=total)

        def advance(n: int) -> None:
            bar.advance(task_id, n)

        return advance


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError, OSError):
        return False


@contextlib.contextmanager
def progress(command: str, unit: str = "episodes") -> Iterator[Progress]:
    """``command``'s progress on stderr: rich's bar in a terminal, else ``PlainProgress``."""
    stream = sys.stderr
    if not _is_terminal(stream):
        yield PlainProgress(stream, command, unit)
        return
    from rich.progress import Progress as RichProgress

    from livevln.cli.console import make_console

    with RichProgress(console=make_console(stderr=True), transient=True) as bar:
        yield _Bar(bar)
