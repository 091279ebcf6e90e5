"""Live status on the terminal during a real-time run: one rewritten line, and permanent lines.

While an episode runs, a daemon thread rewrites one line (never wider than the terminal, so it
never wraps) about four times a second from the driver's latest ``Status``. A lost and a
recovered server and the end of each episode get a permanent line of their own. When the stream
is not a terminal only the permanent lines are written, one per event; ``quiet`` keeps only the
end of episodes that ended in error (and, through ``log_handler``, error log records).
Times are the core's seconds (profile seconds: ``--time-scale`` makes them run faster).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import TextIO

from livevln.core.config import SenseTrigger
from livevln.core.events import Outcome
from livevln.core.records import EpisodeRecord
from livevln.core.text import printable
from livevln.core.variants import PRESETS, VARIANTS
from livevln.drivers.status import Status, StatusSource

BACK_SHOWN_S = 3.0
"""How long (wall seconds) the live line says the server is back after it came back."""

_CLEAR = "\r\x1b[K"  # to the start of the line, and erase it


def separator(stream: TextIO) -> str:
    """" · " on a UTF-8 stream, " | " on one that cannot encode it."""
    encoding = getattr(stream, "encoding", None)
    return " | " if encoding and "utf" not in encoding.lower() else " · "


def live_line(status: Status | None, width: int = 80, *, label: str = "",
              connection: str = "", sep: str = " · ") -> str:
    """The live line for ``status``, at most ``width - 1`` columns (the last column of a
    terminal makes the cursor wrap). Less useful fields are dropped first (halts and backups,
    psi, guard, misses, waiting); what cannot be dropped (the label, clock, round, phase and a
    lost server) is kept and the label shortened if it must be.
    ``connection``: "lost" or "back" to show the server's state; "" for the status's own."""
    limit = max(8, width - 1)
    if status is None:
        return _shorten(f"{label or 'livevln'} starting", limit)
    name = label or status.label
    state = connection or status.connection
    rnd = "-" if status.round is None else str(status.round)
    # (priority, text) in display order; 0 is never dropped, higher numbers go first.
    fields: list[tuple[int, str]] = [
        (0, f"r{rnd} {status.phase}"),
        (5, f"guard {status.guard}"),
        (6, f"psi {status.psi_s:.2f}s"),
        (3, f"miss {status.n_miss}"),
        (7, f"bk {status.n_backup} halt {status.n_halt}"),
        (2, f"wait {status.t_wait_s:.2f}s"),
    ]
    if state == "lost":  # first, so that it is the last thing a tiny terminal cuts
        fields.insert(0, (0, "SERVER LOST"))
    elif state == "back":
        fields.insert(0, (1, "server back"))
    head = f" {status.elapsed_s:.1f}s"
    while True:
        line = name + head + "".join(sep + text for _, text in fields)
        droppable = [i for i, (priority, _) in enumerate(fields) if priority > 0]
        if len(line) <= limit or not droppable:
            break
        worst = max(droppable, key=lambda i: (fields[i][0], i))
        del fields[worst]
    excess = len(line) - limit
    if excess > 0:  # only the label can give
        name = _shorten(name, max(1, len(name) - excess))
        line = name + head + "".join(sep + text for _, text in fields)
    return line[:limit]


def _shorten(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: max(0, limit - 1)] + "~"


def senses_when_empty(runtime: str) -> bool:
    """Whether ``runtime`` senses only once its released units are used up (the native
    blocking loops): each of its rounds starts with a wait by design, which ``n_miss`` counts
    (docs/metrics.md), but no reply computed in the background came late."""
    options = VARIANTS.get(runtime)
    return options is not None and options(PRESETS["navida"]).get("sense") is SenseTrigger.EMPTY


def episode_line(label: str, record: EpisodeRecord) -> str:
    """The permanent line that ends an episode: outcome, T_episode, T_wait, rounds, misses
    (none for a blocking runtime, whose every round waits by design: its rounds are said to
    be stop-and-go instead)."""
    t_episode = (record.t_end or record.t_start) - record.t_start
    share = f" ({100 * record.t_wait / t_episode:.0f}%)" if t_episode > 0 else ""
    outcome = "unfinished" if record.outcome is None else record.outcome.value
    n_round = sum(1 for r in record.rounds if r.applied)
    rounds = f"{n_round} round{'s' * (n_round != 1)}"
    if senses_when_empty(record.runtime):  # no miss: nothing ran while it inferred
        rounds = f"{n_round} stop-and-go round{'s' * (n_round != 1)}"
    else:
        rounds += f", {record.n_miss} miss{'es' * (record.n_miss != 1)}"
    line = (f"{label}: {outcome} in {t_episode:.1f}s, waited {record.t_wait:.2f}s{share}, "
            f"{rounds}")
    if record.outcome is not Outcome.STOPPED and record.reason:
        line += f": {record.reason}"
    return line


def connection_line(label: str, state: str, detail: str, status: Status | None) -> str:
    """The permanent line of a lost or recovered server."""
    at = "" if status is None else f" at {status.elapsed_s:.1f}s"
    return f"{label}: server {state}{at}: {detail}"


def terminal_width(stream: TextIO, default: int = 80) -> int:
    """Columns of the terminal behind ``stream``, or ``default``."""
    try:
        return os.get_terminal_size(stream.fileno()).columns or default
    except (AttributeError, OSError, ValueError):
        return default


class LiveStatus:
    """Prints the live status of real-time episodes (see the module docstring).

    ``stream``: where to write (default ``sys.stderr``); ``live``: rewrite a live line
    (default: whether the stream is a terminal); ``width``: columns (default: the terminal's,
    asked at every redraw). Every method is thread-safe; ``connection`` has the signature of
    ``RemoteNavigator``'s ``on_connection`` listener and may be passed as it.
    """

    def __init__(self, stream: TextIO | None = None, *, quiet: bool = False,
                 live: bool | None = None, width: int | None = None,
                 interval_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        if live is None:
            isatty = getattr(self.stream, "isatty", None)
            live = bool(isatty and isatty())
        self.live = live and not quiet
        self.width = width
        self.interval_s = interval_s
        self.clock = clock
        self.sep = separator(self.stream)
        self._lock = threading.RLock()
        self._label = "livevln"
        self._source: StatusSource | None = None
        self._shown = False  # a live line is on screen (the cursor is at its end)
        self._lost = False
        self._back_at: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._broken = False  # the stream failed: write nothing more

    # ---- the wiring's API ------------------------------------------------------------------

    def start_episode(self, label: str, source: StatusSource) -> None:
        """Show ``source``'s status under ``label`` (e.g. "livevln ep 2/3") until
        ``end_episode``. The server's state carries over: it is the link's, not the
        episode's."""
        with self._lock:
            self._label, self._source = label, source
            if self.live and self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="livevln-status",
                                                daemon=True)
                self._thread.start()
            self._draw()

    def connection(self, state: str, detail: str) -> None:
        """A lost ("lost") or recovered ("back") server: one permanent line per change."""
        with self._lock:
            if state == "lost" and not self._lost:
                self._lost, self._back_at = True, None
            elif state == "back" and self._lost:
                self._lost, self._back_at = False, self.clock()
            else:
                return  # not a change: already lost, or back without a loss
            if not self.quiet:
                status = None if self._source is None else self._source.status()
                self._permanent(connection_line(self._label, state, detail, status))

    def end_episode(self, record: EpisodeRecord) -> None:
        """The episode is over: the live line gives way to its final line."""
        with self._lock:
            self._source = None
            if not self.quiet or record.outcome is Outcome.ERROR:
                self._permanent(episode_line(self._label, record))
            else:
                self._clear()

    def log_handler(self, level: int = logging.WARNING) -> logging.Handler:
        """A logging handler that prints records as permanent lines, so that log output does
        not garble the live line (under ``quiet``, errors only)."""
        handler = _LineHandler(self)
        handler.setLevel(max(level, logging.ERROR) if self.quiet else level)
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        return handler

    def close(self) -> None:
        """Stop redrawing and clear the live line (idempotent)."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        with self._lock:
            self._source = None
            self._clear()

    def __enter__(self) -> LiveStatus:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ---- drawing ---------------------------------------------------------------------------

    def line(self) -> str | None:
        """The live line as it would be drawn now, or None when no episode runs."""
        with self._lock:
            if self._source is None:
                return None
            if self._lost:
                state = "lost"
            elif self._back_at is not None and self.clock() - self._back_at < BACK_SHOWN_S:
                state = "back"
            else:
                state = ""
            width = self.width if self.width is not None else terminal_width(self.stream)
            return live_line(self._source.status(), width, label=self._label,
                             connection=state, sep=self.sep)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            with self._lock:
                self._draw()

    def _draw(self) -> None:
        if not self.live or self._stop.is_set():
            return
        line = self.line()
        if line is not None:
            self._write("\r" + line + "\x1b[K")
            self._shown = True

    def _clear(self) -> None:
        if self._shown:
            self._write(_CLEAR)
            self._shown = False

    def _permanent(self, text: str) -> None:
        # Its words may come from outside (a server's reason, a robot's error, a log record):
        # control characters are escaped, so none of them drives the terminal; lines kept.
        shown = "\n".join(printable(line) for line in text.split("\n"))
        with self._lock:
            self._clear()
            self._write(shown + "\n")
            self._draw()  # the live line comes back under it at once

    def _write(self, text: str) -> None:
        if self._broken:
            return
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed pipe or file: the run goes on without us
            self._broken = True


class _LineHandler(logging.Handler):
    def __init__(self, live: LiveStatus) -> None:
        super().__init__()
        self.live = live

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.live._permanent(self.format(record))
        except Exception:
            self.handleError(record)
