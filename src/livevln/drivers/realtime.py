"""Real-time driver: the same core on a monotonic clock, an execution and inference threads."""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from livevln.core.events import (
    Abort,
    End,
    Execute,
    Halt,
    ReplyStreamed,
    RequestSent,
    Sense,
    Start,
    UnitDone,
    UnitStarted,
)
from livevln.core.records import EpisodeRecord
from livevln.core.runtime import HEDGE_MAX_OUTSTANDING, Runtime
from livevln.core.units import ActionUnit
from livevln.drivers.eventlog import EventLog
from livevln.drivers.replies import (
    RANK_DONE,
    RANK_REPLY,
    RANK_SENT,
    order_key,
    reply_event,
    wall_need_by,
)
from livevln.drivers.status import CONNECTION_STATES, Status, snapshot
from livevln.ports.navigator import (
    Navigator,
    NavReply,
    NavRequest,
    Observation,
    answers_concurrently,
    supports_streaming,
)
from livevln.ports.robot import CommitAware, Robot

_log = logging.getLogger("livevln.realtime")


@dataclass(frozen=True, slots=True)
class _Done:
    seq: int
    t: float
    error: str | None = None


@dataclass(frozen=True, slots=True)
class _Started:
    """``robot.execute`` was entered for unit ``seq``: the Execute reached the robot."""

    seq: int
    t: float


@dataclass(frozen=True, slots=True)
class _Sent:
    round: int
    t: float


@dataclass(frozen=True, slots=True)
class _Replied:
    reply: NavReply
    t: float


@dataclass(frozen=True, slots=True)
class _Streamed:
    round: int
    units: tuple[ActionUnit, ...]
    t: float


@dataclass(frozen=True, slots=True)
class _Fault:
    """The robot failed outside a unit (sensing): the episode ends, the robot halted."""

    reason: str
    t: float


_STOP = object()
_RANKS = {_Fault: RANK_SENT, _Sent: RANK_SENT, _Started: RANK_SENT, _Replied: RANK_REPLY,
          _Streamed: RANK_REPLY, _Done: RANK_DONE}


def interrupt_signal(exc: BaseException) -> signal.Signals:
    """The signal behind a ``KeyboardInterrupt``: the one it names (the CLI raises
    ``KeyboardInterrupt("SIGTERM")`` on SIGTERM, ``"SIGHUP"`` on SIGHUP), else SIGINT (Ctrl-C)."""
    name = str(exc)
    return signal.Signals[name] if name in signal.Signals.__members__ else signal.SIGINT


INTERRUPT_JOIN_S = 0.5
"""After an interrupt, how long the threads get to end: a request in flight is not waited for
(the navigator is not used again), the robot is halted before."""


def arrival_order(items: list[Any]) -> list[Any]:
    """Items that are already queued, in the order their stamps say they happened (at equal
    stamps a reply before a unit boundary), not in the order the threads queued them."""
    return sorted(items, key=lambda item: order_key(item.t, _RANKS[type(item)]))


class RealtimeDriver:
    """Runs one episode in real time.

    The core lives on the calling thread; an execution thread runs ``robot.execute`` (blocking,
    one unit at a time) and an inference thread senses, sends and waits for the navigator (one
    per request out, for a runtime that hedges on a navigator that answers concurrently; on one
    that does not, the runtime's hedges are turned off: a hedge would wait behind its round).
    Every timestamp is taken where it happens and divided by ``time_scale``, so the core and its
    metrics see profile seconds while the episode runs ``1 / time_scale`` times faster.
    Whatever happens (an exception, an interrupt), the robot is halted before ``run`` returns.
    An interrupt (Ctrl-C, or the CLI's SIGTERM and SIGHUP: ``interrupt_signal``) ends the
    episode in ``error`` with "interrupted by the operator (SIGINT)" and is raised again once the
    robot is halted, without waiting for a request in flight.

    After every step the core's thread publishes a ``Status`` snapshot (labelled ``label``):
    ``status()`` returns the latest from any thread, and ``on_status``, if given, is called
    with it on the core's thread (it must be quick). The navigator's ``connection`` attribute,
    when it has one (``RemoteNavigator``), is copied into it.
    """

    def __init__(
        self,
        runtime: Runtime,
        navigator: Navigator,
        robot: Robot,
        *,
        time_scale: float = 1.0,
        instruction: str = "",
        log: EventLog | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_reply_timing: Callable[[int, dict[str, float]], None] | None = None,
        join_timeout_s: float = 30.0,
        label: str = "",
        on_status: Callable[[Status], None] | None = None,
    ) -> None:
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        if runtime.config.hedge and not answers_concurrently(navigator):
            # A hedge would wait behind the request it hedges: one request at a time.
            _log.info("%s: hedges off, %r answers one request at a time",
                      runtime.config.name, navigator)
            runtime.config = dataclasses.replace(runtime.config, hedge=False)
        self.runtime = runtime
        self.navigator = navigator
        # A runtime that starts on streamed units, on a navigator that streams them.
        self._streams = runtime.config.use_streamed and supports_streaming(navigator)
        self.robot = robot
        self._commit_aware = robot if isinstance(robot, CommitAware) else None
        self.time_scale = time_scale
        self.instruction = instruction
        self.log = log
        self.clock = clock
        self.on_reply_timing = on_reply_timing
        self.join_timeout_s = join_timeout_s
        self.reply_timing: dict[int, dict[str, float]] = {}
        self.halt_failures: list[str] = []
        self._commit_failed = False
        self._events: queue.Queue[Any] = queue.Queue()
        self._exec_q: queue.Queue[Any] = queue.Queue()
        self._sense_q: queue.Queue[Any] = queue.Queue()
        self._sense_lock = threading.Lock()  # a hedge's thread senses beside the other's
        self._t0 = 0.0
        self._last = 0.0
        self._steps_done = 0
        self._steps_at_sense = 0
        self._ended = False
        self.label = label
        self.on_status = on_status
        self._status: Status | None = None
        self._status_lock = threading.Lock()

    def now(self) -> float:
        return (self.clock() - self._t0) / self.time_scale

    @property
    def started_at(self) -> float:
        """The clock's reading at the episode's time 0 (set when ``run`` starts it)."""
        return self._t0

    def status(self) -> Status | None:
        """The latest snapshot, its clock and open wait advanced to now (thread-safe); None
        before the episode starts."""
        with self._status_lock:
            latest = self._status
        return None if latest is None else latest.at(self.now())

    # ---- worker threads ------------------------------------------------------------------

    def _execution(self) -> None:
        while True:
            item = self._exec_q.get()
            if item is _STOP:
                return
            seq, unit = item
            if self._ended:  # queued before the episode ended: never started
                continue
            # The Execute reaches the robot here, after the core issued it: the core learns
            # when, and counts the hop as waiting (the robot stood still through it).
            self._events.put(_Started(seq, self.now()))
            try:
                self.robot.execute(unit)
            except Exception as exc:  # a robot fault ends the episode, it does not hang it
                self._events.put(_Done(seq, self.now(), f"{type(exc).__name__}: {exc}"))
                continue
            self._events.put(_Done(seq, self.now()))

    def _inference(self) -> None:
        while True:
            item = self._sense_q.get()
            if item is _STOP:
                return
            if self._ended:  # queued before the episode ended: never sensed
                continue
            command, steps, need_by = item
            try:
                with self._sense_lock:
                    frame = self.robot.sense()
            except Exception as exc:  # a camera fault ends the episode; it must not hang it
                self._events.put(_Fault(f"sensing failed: {type(exc).__name__}: {exc}",
                                        self.now()))
                continue
            t_obs = self.now()
            request = NavRequest(
                round=command.round,
                observation=Observation(command.round, t_obs, frame, steps),
                pending=command.pending,
                progress=command.progress,
                instruction=self.instruction,
                need_by_s=wall_need_by(need_by, t_obs, self.time_scale),
            )
            self._events.put(_Sent(command.round, self.now()))
            try:
                if self._streams:
                    def on_units(units: tuple[ActionUnit, ...], r: int = command.round) -> None:
                        self._events.put(_Streamed(r, units, self.now()))

                    reply = self.navigator.infer_streaming(  # type: ignore[attr-defined]
                        request, on_units)
                else:
                    reply = self.navigator.infer(request)
            except Exception as exc:  # the port must not raise; if it does, it is a miss
                reply = NavReply(command.round, (), False, f"{type(exc).__name__}: {exc}")
            self._events.put(_Replied(reply, self.now()))

    # ---- the core's thread ---------------------------------------------------------------

    def run(self) -> EpisodeRecord:
        try:
            self.navigator.reset()
            self.robot.reset()
        except Exception as exc:  # the episode ends before it starts, the robot halted
            self._t0 = self.clock()
            self._feed(Abort(f"robot fault: reset failed: {type(exc).__name__}: {exc}"), 0.0)
            return self.runtime.record  # the End it caused halted the robot
        # A runtime that hedges has several requests out at times: a thread for each.
        n_infer = HEDGE_MAX_OUTSTANDING if self.runtime.config.hedge else 1
        threads = [threading.Thread(target=self._execution, name="livevln-exec", daemon=True),
                   *(threading.Thread(target=self._inference, name=f"livevln-infer-{i}",
                                      daemon=True) for i in range(n_infer))]
        for thread in threads:
            thread.start()
        self._t0 = self.clock()
        join_s = self.join_timeout_s
        try:
            self._feed(Start(), 0.0)
            while not self._ended:
                deadline = self.runtime.next_deadline()
                timeout = None if deadline is None else max(0.0, deadline - self.now())
                try:
                    item = self._events.get(timeout=None if timeout is None
                                            else timeout * self.time_scale)
                except queue.Empty:
                    self._poll(self._stamp(self.now()))
                    continue
                # Whatever else has arrived meanwhile is merged in before each item is handled.
                pending = [item]
                while pending and not self._ended:
                    pending = arrival_order([*pending, *self._drain()])
                    self._on_item(pending.pop(0))
        except BaseException as exc:  # an interrupt or a bug: record why, and halt (its End)
            if isinstance(exc, KeyboardInterrupt):
                join_s = min(join_s, INTERRUPT_JOIN_S)
                self._abort(f"interrupted by the operator ({interrupt_signal(exc).name})")
            else:
                self._abort(f"driver error: {type(exc).__name__}: {exc}")
            raise
        finally:
            self._ended = True
            self._drain_queue(self._exec_q)  # units released but not started never start
            self._halt()
            self._exec_q.put(_STOP)
            self._drain_queue(self._sense_q)  # requests not yet sensed are never sent
            for _ in threads[1:]:
                self._sense_q.put(_STOP)
            threads[0].join(timeout=0.1)
            if threads[0].is_alive():  # it may have started a unit just as the episode ended
                self._halt()
            # A request still in flight finishes (or meets its deadline) before the navigator
            # is used again for the next episode; its reply is dropped.
            deadline = time.monotonic() + join_s
            for thread in threads:
                thread.join(timeout=max(0.0, deadline - time.monotonic()))
            self._sync()
            self._publish(self._last)
        return self.runtime.record

    def _drain(self) -> list[Any]:
        items = []
        while True:
            try:
                items.append(self._events.get_nowait())
            except queue.Empty:
                return items

    def _halt(self) -> None:
        """Halt the robot; a halt that fails is kept in ``halt_failures`` and, the first time
        while the episode runs, ends it (the robot may still be moving: the operator must
        know)."""
        try:
            self.robot.halt()
        except Exception as exc:
            reason = f"halt failed: {type(exc).__name__}: {exc}"
            first = not self.halt_failures
            self.halt_failures.append(reason)
            if first:
                self._abort(f"robot fault: {reason}")

    @staticmethod
    def _drain_queue(items: queue.Queue[Any]) -> None:
        while True:
            try:
                items.get_nowait()
            except queue.Empty:
                return

    def _abort(self, reason: str) -> None:
        if not self._ended:
            self._feed(Abort(reason), self.now())

    def _stamp(self, t: float) -> float:
        # Events reach the core in arrival order; keep its clock monotonic.
        self._last = max(self._last, t)
        return self._last

    def _feed(self, event: Any, t: float) -> None:
        now = self._stamp(t)
        if self.log is not None:
            self.log.event(now, event)
        self.runtime.handle(event, now)
        self._poll(now)

    def _poll(self, now: float) -> None:
        commands = self.runtime.poll(now)
        if self._commit_aware is not None and not self._commit_failed:
            # Before the commands go out: a unit reaches the robot after what follows it.
            try:
                self._commit_aware.commit(self.runtime.committed)
            except Exception as exc:  # the robot failed (its odometry, say): end the episode
                self._commit_failed = True
                self._abort(f"robot fault: {type(exc).__name__}: {exc}")
                # Nothing of this step starts on a failed robot; its halts and End still go.
                commands = [c for c in commands if isinstance(c, Halt | End)]
        self._dispatch(commands)
        self._sync()
        self._publish(now)

    def _sync(self) -> None:
        if self.log is not None:
            self.log.sync(self.runtime.record, self.runtime.open_rounds)

    def _publish(self, now: float) -> None:
        connection = getattr(self.navigator, "connection", "ok")
        status = snapshot(self.runtime, now, label=self.label,
                          connection=connection if connection in CONNECTION_STATES else "ok")
        with self._status_lock:
            self._status = status
        if self.on_status is not None:
            self.on_status(status)

    def _on_item(self, item: Any) -> None:
        if isinstance(item, _Fault):
            self._feed(Abort(f"robot fault: {item.reason}"), item.t)
        elif isinstance(item, _Done):
            if self.runtime.executing != item.seq:
                return  # cut short by the end of the episode
            if item.error is not None:
                self._feed(Abort(f"robot fault: {item.error}"), item.t)
                return
            self._steps_done += self.runtime.record.units[item.seq].unit.steps
            self._feed(UnitDone(item.seq), item.t)
        elif isinstance(item, _Started):
            if self.runtime.executing == item.seq:  # not cut short by the episode's end
                self._feed(UnitStarted(item.seq), item.t)
        elif isinstance(item, _Sent):
            if item.round in self.runtime.outstanding:
                self._feed(RequestSent(item.round), item.t)
        elif isinstance(item, _Streamed):
            if self.runtime.in_flight == item.round:
                self._feed(ReplyStreamed(item.round, item.units), item.t)
        elif isinstance(item, _Replied):
            reply = item.reply
            self.reply_timing[reply.round] = dict(reply.timing)
            if self.on_reply_timing is not None:
                self.on_reply_timing(reply.round, dict(reply.timing))
            # A reply for a round no longer in flight is counted as stale by the core.
            self._feed(reply_event(reply, self.time_scale), item.t)

    def _dispatch(self, commands: list[Any]) -> None:
        now = self.now()
        for command in commands:
            if self.log is not None:
                self.log.command(now, command)
            if isinstance(command, Sense):
                steps = self._steps_done - self._steps_at_sense
                self._steps_at_sense = self._steps_done
                self._sense_q.put((command, steps, self.runtime.need_by(command.round)))
            elif isinstance(command, Execute):
                self._exec_q.put((command.seq, command.unit))
            elif isinstance(command, Halt):
                self._halt()
            elif isinstance(command, End):
                self._ended = True
                self._halt()
