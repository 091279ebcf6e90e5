"""The runtime mechanism: a pure state machine over [executed | guard | tail] (events in,
commands out) that consults its policies (``livevln.core.policies``) at fixed points.

It never reads a clock and never does I/O. A driver feeds events with ``handle(event, now)``,
collects commands with ``poll(now)`` and calls ``poll`` again at ``next_deadline()``.

The paper's round, as it reads below: a reply is split into guard and tail as it arrives
(``_split``) and held; when the released guard is exhausted (``_boundary``) the held reply is
handed off (``_handoff``), else it is a miss: a backup from the tail, or HALT, until the reply
comes; a late reply drops the steps the backups filled (``_align``).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable

from livevln.core.budget import DurationEstimate, LatencyBudget
from livevln.core.config import Estimator, RuntimeConfig
from livevln.core.errors import LocalProtocolError
from livevln.core.events import (
    Abort,
    Command,
    End,
    Event,
    Execute,
    Halt,
    Outcome,
    ReplyFailed,
    ReplyReceived,
    ReplyStreamed,
    RequestSent,
    Role,
    Sense,
    Start,
    UnitDone,
    UnitStarted,
)
from livevln.core.latency_model import Sample
from livevln.core.policies import Policies, compose
from livevln.core.policies.backup import default_backup_check
from livevln.core.policies.economy import ECONOMY_MIN_REPLIES, ECONOMY_REPLIES, LoadReports
from livevln.core.policies.hedge import HEDGE_MAX_OUTSTANDING
from livevln.core.records import EpisodeRecord, RoundRecord, UnitRecord
from livevln.core.state import Held, InFlight, Queued
from livevln.core.units import ActionUnit, drop_steps, expand, total_steps, truncate_at_stop

__all__ = [
    "ECONOMY_MIN_REPLIES",
    "ECONOMY_REPLIES",
    "HEDGE_MAX_OUTSTANDING",
    "TRANSITIONS",
    "Phase",
    "Runtime",
    "Tick",
    "default_backup_check",
]


class Phase(enum.Enum):
    IDLE = "idle"  # not started
    BOOTSTRAP = "bootstrap"  # started, no unit issued yet (waiting for the first reply)
    RUNNING = "running"  # a released unit is executing
    BACKUP = "backup"  # a backup unit is executing after a miss
    WAITING = "waiting"  # nothing executing: halted until a reply arrives
    DONE = "done"


class Tick:
    """Pseudo-event for the transitions ``poll(now)`` makes when a deadline passes."""


_ANY_RUN = frozenset({Phase.RUNNING, Phase.BACKUP, Phase.WAITING, Phase.DONE})

# phase -> event type -> phases the core may be in after handling it. A missing entry is
# a LocalProtocolError; nothing but ``Runtime._check`` decides what is legal.
TRANSITIONS: dict[Phase, dict[type, frozenset[Phase]]] = {
    Phase.IDLE: {
        Start: frozenset({Phase.BOOTSTRAP}),
        Abort: frozenset({Phase.DONE}),
    },
    Phase.BOOTSTRAP: {
        RequestSent: frozenset({Phase.BOOTSTRAP}),
        ReplyReceived: frozenset({Phase.BOOTSTRAP, Phase.RUNNING, Phase.DONE}),
        ReplyStreamed: frozenset({Phase.BOOTSTRAP, Phase.RUNNING, Phase.DONE}),
        ReplyFailed: frozenset({Phase.BOOTSTRAP, Phase.DONE}),
        Abort: frozenset({Phase.DONE}),
        Tick: frozenset({Phase.BOOTSTRAP, Phase.DONE}),
    },
    Phase.RUNNING: {
        RequestSent: frozenset({Phase.RUNNING}),
        ReplyReceived: frozenset({Phase.RUNNING, Phase.DONE}),
        ReplyStreamed: frozenset({Phase.RUNNING}),
        ReplyFailed: frozenset({Phase.RUNNING, Phase.DONE}),
        UnitDone: _ANY_RUN,
        UnitStarted: frozenset({Phase.RUNNING}),
        Abort: frozenset({Phase.DONE}),
        Tick: frozenset({Phase.RUNNING, Phase.DONE}),
    },
    Phase.BACKUP: {
        RequestSent: frozenset({Phase.BACKUP}),
        ReplyReceived: frozenset({Phase.BACKUP, Phase.DONE}),
        ReplyStreamed: frozenset({Phase.BACKUP}),
        ReplyFailed: frozenset({Phase.BACKUP, Phase.DONE}),
        UnitDone: _ANY_RUN,
        UnitStarted: frozenset({Phase.BACKUP}),
        Abort: frozenset({Phase.DONE}),
        Tick: frozenset({Phase.BACKUP, Phase.DONE}),
    },
    Phase.WAITING: {
        RequestSent: frozenset({Phase.WAITING}),
        ReplyReceived: frozenset({Phase.WAITING, Phase.RUNNING, Phase.DONE}),
        ReplyStreamed: frozenset({Phase.WAITING, Phase.RUNNING, Phase.DONE}),
        ReplyFailed: frozenset({Phase.WAITING, Phase.DONE}),
        Abort: frozenset({Phase.DONE}),
        Tick: frozenset({Phase.WAITING, Phase.DONE}),
    },
    Phase.DONE: {
        # Messages still in flight when the episode ended are ignored, never applied.
        RequestSent: frozenset({Phase.DONE}),
        ReplyReceived: frozenset({Phase.DONE}),
        ReplyStreamed: frozenset({Phase.DONE}),
        ReplyFailed: frozenset({Phase.DONE}),
        UnitDone: frozenset({Phase.DONE}),
        UnitStarted: frozenset({Phase.DONE}),
        Abort: frozenset({Phase.DONE}),
        Tick: frozenset({Phase.DONE}),
    },
}


class Runtime:
    """One episode of a runtime variant (semantics: arXiv 2604.19536, and docs/metrics.md)."""

    def __init__(
        self,
        config: RuntimeConfig,
        backup_check: Callable[[ActionUnit], bool] = default_backup_check,
        budget: LatencyBudget | None = None,
        policies: Policies | None = None,
    ) -> None:
        """``budget``: a latency budget carried over from the session's earlier episodes
        (for a variant whose ``budget.carry`` is set); by default a fresh one.
        ``policies``: by default those ``config`` names."""
        self._config = config
        self.policies = compose(config) if policies is None else policies
        self.backup_check = backup_check
        self.budget = LatencyBudget(config.budget) if budget is None else budget
        self.budget.new_episode()
        self.durations = DurationEstimate(config.durations)
        self.load = LoadReports()
        self.record = EpisodeRecord(runtime=config.name)
        self._started = False
        self._done = False
        self._outbox: list[Command] = []
        self._queue: deque[Queued] = deque()  # the released guard, not yet started
        self._tail: list[Queued] = []  # the revisable tail: released only as backups
        self._current: UnitRecord | None = None
        self._inflight: InFlight | None = None
        self._held: Held | None = None
        self._rounds: dict[int, RoundRecord] = {}
        self._next_round = 0
        self._next_seq = 0
        self._started_steps = 0
        self._steps_done = 0  # primitive steps of finished units
        self._steps_at_sense = 0  # _steps_done at the last sense
        self._prims: list[ActionUnit] = []  # every issued unit, as primitive steps
        self._idle_since: float | None = None
        self._backups_in_row = 0
        self._failed_in_row = 0
        self._issued_since_send = 0
        self._sense_at: float | None = None
        self._promised_until = 0  # replacing runtimes: queued seqs below this are kept
        self._late_round: int | None = None  # the last round a miss found still in flight
        self._guard_end: float | None = None  # when the released guard is predicted to end
        self._amend: Sample | None = None  # ADAPTIVE: a covered sample awaiting its shift
        self._deadline_end: float | None = None
        self._need_by: dict[int, float] = {}
        self._hedge_at: float | None = None  # when the round in flight is hedged, if unanswered
        self._hedged: InFlight | None = None  # the round the hedge in flight asked again for
        self._retired: dict[int, InFlight] = {}  # one of a hedged pair, the other used: measured

    # ---- public API ----------------------------------------------------------------------

    @property
    def config(self) -> RuntimeConfig:
        return self._config

    @config.setter
    def config(self, config: RuntimeConfig) -> None:
        """A new configuration before the episode starts (a driver turning a policy off):
        the policies it names replace the current ones."""
        if self._started:
            raise LocalProtocolError("the configuration cannot change once the episode started")
        self._config = config
        self.policies = compose(config)

    @property
    def phase(self) -> Phase:
        if self._done:
            return Phase.DONE
        if not self._started:
            return Phase.IDLE
        if self._current is not None:
            return Phase.BACKUP if self._current.role is Role.BACKUP else Phase.RUNNING
        return Phase.WAITING if self.record.units else Phase.BOOTSTRAP

    @property
    def queue(self) -> tuple[ActionUnit, ...]:
        """Released units not yet started (the rest of the guard)."""
        return tuple(q.unit for q in self._queue)

    @property
    def held(self) -> tuple[ActionUnit, ...] | None:
        """The guard a reply that came before its handoff will release then, if one waits."""
        return None if self._held is None else self._held.guard

    @property
    def tail(self) -> tuple[ActionUnit, ...]:
        """The revisable tail: held, never released unless as a backup."""
        return tuple(q.unit for q in self._tail)

    @property
    def in_flight(self) -> int | None:
        """The newest request whose reply is awaited, if any (a hedge's, while it hedges a
        round: ``awaited`` has both)."""
        return None if self._inflight is None else self._inflight.round

    @property
    def executing(self) -> int | None:
        """The sequence number of the unit executing now, if any."""
        return None if self._current is None else self._current.seq

    @property
    def executed(self) -> tuple[ActionUnit, ...]:
        """Every unit issued so far, in order."""
        return tuple(u.unit for u in self.record.units)

    @property
    def committed(self) -> tuple[ActionUnit, ...]:
        """Units that will run after the executing one, whatever replies come: the released
        queue, then the guard a held reply releases at handoff (not with ``refresh``, where a
        newer reply may replace it). A controller that carries speed across unit boundaries
        may carry it into these, never past them. For replacing runtimes only the queued units
        the request in flight keeps (a reply replaces the rest)."""
        if self._done:
            return ()
        return self.policies.apply.committed(self)

    @property
    def open_rounds(self) -> frozenset[int]:
        """Rounds whose record may still change: in flight, held, or with units still to run
        (executing, released, or in the tail a backup may take from). The others are final."""
        if self._done:
            return frozenset()
        out = {q.source_round for q in (*self._queue, *self._tail)}
        if self._current is not None:
            out.add(self._current.source_round)
        out.update(self.outstanding)  # a reply still to come is still measured
        if self._held is not None:
            out.add(self._held.round)
        return frozenset(out)

    @property
    def awaited(self) -> frozenset[int]:
        """Rounds whose reply is awaited: the one in flight, and the round it hedges (a
        request asked again from a fresh observation; whichever reply comes first is used)."""
        return frozenset(f.round for f in (self._inflight, self._hedged) if f is not None)

    @property
    def outstanding(self) -> frozenset[int]:
        """Every request whose reply may still come: the awaited ones, and one of a hedged pair
        whose other reply was used (it is only measured)."""
        return self.awaited | frozenset(self._retired)

    def need_by(self, round: int) -> float | None:
        """When round ``round``'s reply is needed: when the robot would run out of released
        units (its sense time for a robot standing still; infinity for a refresh, which a held
        reply stands in for). A server may serve the most urgent requests first."""
        return self._need_by.get(round)

    @property
    def economy(self) -> bool:
        """Load-aware: the server reports enough queueing, or a decode slowed enough by the
        other requests, to spare it requests."""
        return self.policies.economy.active(self.load, self.budget)

    def handle(self, event: Event, now: float) -> None:
        before = self.phase
        allowed = TRANSITIONS[before].get(type(event))
        if allowed is None:
            raise LocalProtocolError(
                f"{type(event).__name__} is not allowed in phase {before.value}"
            )
        if before is Phase.DONE:
            if isinstance(event, ReplyReceived):
                self.record.n_stale += 1
            return
        if isinstance(event, Start):
            self._on_start(now)
        elif isinstance(event, RequestSent):
            self._on_sent(event, now)
        elif isinstance(event, ReplyReceived):
            self._on_reply(event, now)
        elif isinstance(event, ReplyStreamed):
            self.policies.streaming.on_streamed(self, event, now)
        elif isinstance(event, ReplyFailed):
            self._on_failed(event, now)
        elif isinstance(event, UnitDone):
            self._on_unit_done(event, now)
        elif isinstance(event, UnitStarted):
            self._on_unit_started(event, now)
        elif isinstance(event, Abort):
            self._end(Outcome.ERROR, event.reason, now)
        self._check(before, type(event))

    def poll(self, now: float) -> list[Command]:
        if self._started and not self._done:
            before = self.phase
            if self._deadline_end is not None and now >= self._deadline_end:
                self._end(Outcome.TIME_LIMIT, "wall-time limit reached", now)
            else:
                if self._sense_at is not None and now >= self._sense_at:
                    self._sense_at = None
                    if self._inflight is None and self._held is None:
                        self._request(now)
                if self._hedge_at is not None and now >= self._hedge_at:
                    self._hedge_at = None
                    self.policies.hedge.fire(self, now)
            self._check(before, Tick)
        out, self._outbox = self._outbox, []
        return out

    def next_deadline(self) -> float | None:
        if self._done or not self._started:
            return None
        times = [t for t in (self._sense_at, self._hedge_at, self._deadline_end)
                 if t is not None]
        return min(times) if times else None

    # ---- the round: reply, split, handoff, miss ------------------------------------------

    def _on_reply(self, event: ReplyReceived, now: float) -> None:
        flight, hedged = self._inflight, self._hedged
        if flight is not None and hedged is not None and hedged.round == event.round:
            # The hedged round's own reply came first: it is the round's; the hedge's reply
            # will only be measured (the next round is sensed just in time, as usual).
            self._retire(flight)
            flight, self._hedged = hedged, None
        elif flight is None or flight.round != event.round:
            self._on_stale(event, now)
            return
        if not flight.sent:
            raise LocalProtocolError(f"reply for round {event.round} before its RequestSent")
        self._inflight = None
        self._hedge_at = None
        rec = self._rounds[event.round]
        rec.t_recv = now
        self.load.observe(event, self.budget)
        if flight.covered:
            rec.late = self._late_round == flight.round
            self.budget.feedback(rec.late)
        sample = self._measure(flight, now - flight.t_sense)
        if flight.covered and flight.shift is None:
            self._amend = sample  # scored against its guard's actual end once that is known
        self.policies.sense.on_reply(self, event.units, now)
        units = truncate_at_stop(event.units)
        rec.n_units = len(units)
        held = Held(event.round, units, flight.t_sense, flight.obs_steps, flight.kept_until_seq)
        if self._held is not None or flight.deep:  # a refresh (a deep one may find none held)
            self.policies.refresh.on_reply(self, held, rec, now, flight.deep)
            return
        if not units:
            self._fail_round(rec, "empty continuation", now)
            return
        self.policies.apply.apply(self, held, rec, now)

    def _split(self, held: Held, rec: RoundRecord, now: float, fallback: bool = False,
               replace_queue: bool = False) -> bool:
        """Decide, as the reply arrives, what its handoff will release: drop the steps that
        other units fill before it (backups, the released queue in skip mode), then split guard
        and tail. Nothing else can run before the handoff, so the decision stands, and a motion
        controller may plan across the handoff (``committed``). False: the round failed.
        ``fallback``: a held reply stands in for this one (a refresh), so a reply that cannot
        be used is only recorded as failed."""
        # What runs before the handoff: the units started so far and the released queue (a
        # deep refresh replaces the queue: only the units started so far).
        n_kept = (max(0, held.kept_until_seq - self._next_seq) if replace_queue
                  else len(self._queue))
        kept = [q.unit for q in list(self._queue)[:n_kept]]
        units = self._align(held, rec, kept=kept)
        if fallback and (rec.agreed is False or not units):
            rec.failed = ("a refresh that disagreed with the steps run in its place"
                          if rec.agreed is False else "a refresh fully covered by units run")
            return False
        if rec.agreed is False:
            # The reply's first steps are not what the robot did in their place: the rest was
            # planned for another pose. Do not run it; ask again from where the robot is.
            self.record.n_disagree += 1
            self._tail = []  # the plan the backups followed is what the new reply contradicts
            self._fail_round(rec, f"disagreed with the {rec.dropped_steps} step(s) already run "
                                  "in its place", now, counts=False)
            return False
        if not units:
            self._fail_round(rec, "reply fully covered by units already run", now)
            return False
        # The next request senses after the running and released units finish (at least).
        ahead = sum(u.steps for u in (*self._running_units(), *kept))
        psi = self.budget.psi(self._frames_now() + ahead, now - self.record.t_start)
        rec.psi = psi
        k = self.policies.guard.length(units, self.durations, psi, self.economy)
        guard = units[:k]
        if any(u.is_stop for u in guard):
            k = next(i for i, u in enumerate(guard) if u.is_stop) + 1
            guard = guard[:k]
        held.guard = tuple(guard)
        held.tail = tuple(units[k:] if self.policies.apply.keep_tail else ())
        rec.guard, rec.tail = len(held.guard), len(held.tail)
        return True

    def _align(self, held: Held, rec: RoundRecord, kept: list[ActionUnit]) -> list[ActionUnit]:
        """Drop the reply's first steps that other units (backups, old plan) already filled."""
        committed_end = self._started_steps + total_steps(kept)
        n_drop = committed_end - held.obs_steps
        if n_drop <= 0:
            return list(held.units)
        units, dropped = drop_steps(held.units, n_drop)
        committed = (self._prims + expand(kept))[held.obs_steps : committed_end]
        rec.dropped_steps = total_steps(dropped)
        rec.agreed = expand(dropped) == committed[: len(expand(dropped))]
        return units

    def _boundary(self, now: float) -> None:
        """Nothing is executing: issue the next unit, hand off, back up, or halt."""
        if self._done:
            return
        if self._queue:
            self._issue_from_queue(now)
            return
        if self._guard_end is not None:
            self._guard_ran_out(self._guard_end - now)
            self._guard_end = None
        if self._held is not None:
            self._handoff(now)
            return
        streamed = self.policies.streaming.next_unit(self)
        last = self.record.units[-1] if self.record.units else None
        if streamed is not None and last is not None and last.source_round == streamed.source_round:
            self._issue_streamed(streamed, now)  # the next streamed unit: no new miss
            return
        # The released queue is exhausted and no reply is there: a miss.
        self.record.n_miss += 1
        awaited = self._hedged or self._inflight
        if awaited is not None:
            self._late_round = awaited.round
        if streamed is not None:
            self._issue_streamed(streamed, now)  # the awaited reply's first units, streamed
            return
        backup = self.policies.miss.backup(self, now)
        if backup is not None:
            self._backups_in_row += 1
            self._issue(backup, Role.BACKUP, now)
            if self._done:
                return
        if self._inflight is None:
            # Nothing asked yet (blocking, a JIT sense not yet due, a failed round): ask now,
            # after the backup was chosen so that the request's pending prefix includes it.
            self._sense_at = None
            self._request(now)
        if self._current is None and self._idle_since is None:
            self._idle_since = now
            self.record.n_halt += 1
            self._outbox.append(Halt("no unit available: waiting for a reply"))
            flight = self._inflight
            if flight is not None and flight.hedge_waited and self._hedge_at is not None:
                self._hedge_at = now  # the robot ran out sooner than its hedge waited for

    def _handoff(self, now: float) -> None:
        held = self._held
        assert held is not None
        self._held = None
        rec = self._rounds[held.round]
        rec.applied = True
        self._queue = deque(Queued(u, held.round, held.t_obs) for u in held.guard)
        self._tail = [Queued(u, held.round, held.t_obs) for u in held.tail]
        self._backups_in_row = 0
        t_guard = self.durations.total(held.guard)
        self._guard_end = now + t_guard
        self._issue_from_queue(now)
        if self._inflight is not None:
            # A refresh still in flight is the next round's request: this guard must hide it,
            # and its reply is needed when the guard runs out. Not behind a STOP, which ends
            # the episode unless the refresh's reply replaces it.
            if not self._stop_queued():
                flight = self._inflight
                flight.covered = True
                self._need_by[flight.round] = self._guard_end
                self.policies.hedge.arm(self, flight)
            return
        if self._done:
            return
        self.policies.sense.after_handoff(self, held, t_guard, now)

    def _issue_from_queue(self, now: float) -> None:
        item = self._queue.popleft()
        self._issue(item, Role.GUARD, now)
        if not self._done:
            self.policies.sense.at_tick(self, now)
            if self._inflight is None and self._held is None:
                self.policies.sense.at_issue(self, now)
            self._maybe_refresh(now)

    def _issue_streamed(self, item: Queued, now: float) -> None:
        """Run a streamed unit: the reply it starts supersedes the previous plan's tail, which
        no backup may take from any more."""
        self._tail = []
        self._issue(item, Role.GUARD, now)

    def _issue(self, item: Queued, role: Role, now: float) -> None:
        unit = item.unit
        rec = self._rounds[item.source_round]
        if not unit.is_stop and self._started_steps + unit.steps > self.config.step_limit:
            self._end(Outcome.STEP_LIMIT, f"step limit of {self.config.step_limit} reached", now)
            return
        if role is Role.GUARD and rec.t_issue is None:
            rec.t_issue = now
            rec.t_empty = self._idle_since if self._idle_since is not None else now
        self._close_idle(now)
        urec = UnitRecord(self._next_seq, unit, role, item.source_round, now, item.t_obs)
        self._next_seq += 1
        self.record.units.append(urec)
        self._issued_since_send += 1
        if unit.is_stop:
            urec.t_done = now
            rec.t_done = now
            self.record.stop_issued = True
            self._end(Outcome.STOPPED, "navigator reached STOP", now)
            return
        self._started_steps += unit.steps
        self._prims.extend(unit.primitives())
        self._current = urec
        self._outbox.append(Execute(urec.seq, unit, item.source_round, role))

    # ---- requests ------------------------------------------------------------------------

    def _request(self, now: float, frozen: int | None = None,
                 hedged: InFlight | None = None) -> None:
        """Sense now and ask for the continuation after the pending prefix of this mode
        (``frozen``: after the running unit and the first ``frozen`` queued units only, a
        refresh whose reply replaces the rest of the queue). ``hedged``: the round this
        request hedges (the hedge policy has set it aside): that round's guard hides it, that
        round is scored, and its reply is needed when that round's is."""
        deep = frozen is not None
        current = self._current
        progress = 0.0
        if current is not None:
            tau = self.durations.tau(current.unit)
            progress = min(0.99, max(0.0, (now - current.t_issue) / tau)) if tau > 0 else 0.0
        queued = [q.unit for q in self._queue]
        if frozen is not None:
            pending = (*self._running_units(), *queued[:frozen])
            obs_steps = self._started_steps + total_steps(queued[:frozen])
            kept_until = self._next_seq + frozen
        else:
            pending, obs_steps, kept_until = self.policies.prefix.pending(self, queued, progress)
        kept_until = self.policies.apply.promise(self, kept_until)
        # A STOP that runs whatever the reply says ends the episode before any of its units
        # (only a deep refresh, which replaces the queue, can still revise it).
        n_kept = self.policies.apply.kept_at_request(self, len(queued), kept_until, deep)
        if any(u.is_stop for u in queued[:n_kept]):
            return
        rnd = self._next_round
        self._next_round += 1
        rec = RoundRecord(round=rnd, t_sense=now, pending=len(pending),
                          hedge_of=None if hedged is None else hedged.round)
        self._rounds[rnd] = rec
        self.record.rounds.append(rec)
        # Covered: a guard was sized to hide this request (not a refresh, which a held reply,
        # or a released STOP, stands in for).
        refresh = self._held is not None or (deep and self._stop_queued())
        covered = (current is not None and current.role is Role.GUARD and not refresh
                   and hedged is None)
        if hedged is not None:
            self._need_by[rnd] = self._need_by.get(hedged.round, now)
        else:
            self._need_by[rnd] = math.inf if refresh else self._needed_by(now)
        self._inflight = InFlight(rnd, obs_steps, kept_until, now, self._frames_now(), covered,
                                  deep=deep)
        self._hedge_at = None  # whatever was armed was for a request no longer in flight
        if not refresh and hedged is None:
            self.policies.hedge.arm(self, self._inflight)
        self._steps_at_sense = self._steps_done
        self._issued_since_send = 0
        self._outbox.append(Sense(rnd, pending, progress if pending else 0.0))
        self.policies.sense.on_request(self, now)

    def _maybe_refresh(self, now: float) -> None:
        self.policies.refresh.maybe(self, now)

    def _fail_round(self, rec: RoundRecord, reason: str, now: float, counts: bool = True
                    ) -> None:
        """The round gives nothing to run: ask again, and halt if nothing is left to run.
        ``counts``: it counts toward ``max_failed_rounds`` (a navigator or link failure)."""
        rec.failed = reason
        self._failed_in_row += 1 if counts else 0
        if self._failed_in_row >= self.config.max_failed_rounds:
            why = f"{self._failed_in_row} rounds in a row failed: {reason}"
            self._end(Outcome.ERROR, why, now)
            return
        self.policies.sense.after_failure(self, rec, now)
        if self._current is None and not self._queue and self._idle_since is None:
            self._idle_since = now
            self.record.n_halt += 1
            self._outbox.append(Halt(f"round {rec.round} failed: {reason}"))

    def _ask_again(self, now: float, failed: int) -> None:
        """After round ``failed`` gave nothing to run: its hedge, retired when the round's own
        reply came first, is a newer request already out. It is awaited again, and hedged at
        once by a new request unless the robot has more to run than that takes."""
        if self._inflight is not None:
            return  # a request is already in flight: nothing to ask
        hedge = next((f for r, f in self._retired.items()
                      if self._rounds[r].hedge_of == failed), None)
        if hedge is None:
            self._request(now)
            return
        del self._retired[hedge.round]
        self._inflight = hedge
        self._need_by[hedge.round] = self._needed_by(now)
        self._hedge_at = now

    def _retire_hedged(self) -> None:
        """A hedge's reply was used: the hedged round is scored now (late if a miss found it
        in flight), and measured if its reply still comes."""
        flight, self._hedged = self._hedged, None
        if flight is None:
            return
        rec = self._rounds[flight.round]
        if flight.covered:
            rec.late = self._late_round == flight.round
            self.budget.feedback(rec.late)
        self._retire(flight)

    def _retire(self, flight: InFlight) -> None:
        """One of a hedged pair whose other reply was used: only measured from now on."""
        self._retired[flight.round] = flight
        self._need_by[flight.round] = math.inf

    # ---- the other events ----------------------------------------------------------------

    def _on_start(self, now: float) -> None:
        self._started = True
        self.record.t_start = now
        self._idle_since = now
        if self.config.time_limit_s is not None:
            self._deadline_end = now + self.config.time_limit_s
        self._request(now)

    def _on_sent(self, event: RequestSent, now: float) -> None:
        flight = self._inflight
        if self._hedged is not None and self._hedged.round == event.round:
            flight = self._hedged  # hedged before it was even sent
        elif event.round in self._retired:
            flight = self._retired[event.round]  # the other request answered before it was sent
        if flight is None or flight.round != event.round or flight.sent:
            raise LocalProtocolError(
                f"RequestSent for round {event.round}, which is not awaiting sending"
            )
        flight.sent = True
        self._rounds[event.round].t_send = now

    def _on_stale(self, event: ReplyReceived, now: float) -> None:
        """A reply for a round no longer awaited. One of a hedged pair that came second is
        still measured: the budget must see the latencies that made it hedge."""
        flight = self._retired.pop(event.round, None)
        if flight is None:
            self.record.n_stale += 1
            return
        self._rounds[event.round].t_recv = now
        self.load.observe(event, self.budget)
        self._measure(flight, now - flight.t_sense)

    def _on_failed(self, event: ReplyFailed, now: float) -> None:
        flight = self._inflight
        self._retired.pop(event.round, None)
        if event.fatal and event.round in {f.round for f in (flight, self._hedged) if f}:
            self._rounds[event.round].failed = event.reason
            self._end(Outcome.ERROR, f"the navigator stopped answering: {event.reason}", now)
            return
        if self._hedged is not None and self._hedged.round == event.round:
            self._rounds[event.round].failed = f"{event.reason} (hedged: the hedge goes on)"
            self._hedged = None
            return
        if flight is None or flight.round != event.round:
            return
        self._inflight = None
        if self._hedged is not None:  # the hedged round is awaited again
            self._rounds[event.round].failed = f"{event.reason} (a hedge)"
            self._inflight, self._hedged = self._hedged, None
            return
        if self._held is not None or (flight.deep and self._stop_queued()):
            # A refresh: the held reply still hands off, or the released STOP still runs.
            self._rounds[event.round].failed = f"{event.reason} (a refresh)"
            return
        self._fail_round(self._rounds[event.round], event.reason, now)

    def _on_unit_done(self, event: UnitDone, now: float) -> None:
        current = self._current
        if current is None or current.seq != event.seq:
            raise LocalProtocolError(f"UnitDone for seq {event.seq}, which is not executing")
        current.t_done = now
        self._steps_done += current.unit.steps
        self.durations.observe(current.unit, now - current.t_issue)
        self._rounds[current.source_round].t_done = now
        self._current = None
        self._boundary(now)

    def _on_unit_started(self, event: UnitStarted, now: float) -> None:
        """The running unit began only now: the time since its Execute was waiting."""
        current = self._current
        if current is None or current.seq != event.seq:
            raise LocalProtocolError(f"UnitStarted for seq {event.seq}, which is not executing")
        held = now - current.t_issue
        if held <= 0:
            return
        rec = self._rounds[current.source_round]
        if rec.t_issue == current.t_issue:
            rec.t_issue = now  # the round's gap runs until its first unit really started
        current.t_issue = now
        self.record.t_wait += held
        if self._guard_end is not None:
            self._guard_end += held  # the released guard ends that much later

    # ---- the budget's measurements -------------------------------------------------------

    def _measure(self, flight: InFlight, latency: float) -> Sample | None:
        """A request's latency into the budgets (the guard-sizing one scores it against its
        guard's actual end, when known): its reply's, or at the episode's end how long a
        request still out has waited so far. The ADAPTIVE model's sample of it."""
        adaptive = self.config.budget.estimator is Estimator.ADAPTIVE
        shift = (flight.shift or 0.0) if adaptive else 0.0
        sample = self.budget.update(latency + shift, flight.frames,
                                    flight.t_sense - self.record.t_start)
        self.policies.observe_latency(latency)
        return sample

    def _guard_ran_out(self, shift: float) -> None:
        """The released guard ended ``shift`` seconds before its predicted end: the round
        sensed under it is scored as if its latency were that much longer (a miss is a reply
        later than the guard's actual end, whatever the durations predicted)."""
        if self._amend is not None:
            self.budget.amend(self._amend, shift)
            self._amend = None
        else:
            awaited = self._hedged or self._inflight
            if awaited is not None and awaited.covered:
                awaited.shift = shift

    # ---- what the policies read ----------------------------------------------------------

    def _frames_now(self) -> int:
        """The frames a request sensed now would carry: steps finished since the last sense,
        plus the current frame."""
        return self._steps_done - self._steps_at_sense + 1

    def _running_units(self) -> tuple[ActionUnit, ...]:
        return () if self._current is None else (self._current.unit,)

    def _running_left(self, now: float) -> float:
        """The predicted rest of the running unit (0 when none runs)."""
        current = self._current
        if current is None:
            return 0.0
        return max(0.0, self.durations.tau(current.unit) - (now - current.t_issue))

    def _released_left(self, now: float) -> float:
        """The predicted time until the released units run out (the running unit's rest and
        the released queue)."""
        return self._running_left(now) + self.durations.total([q.unit for q in self._queue])

    def _needed_by(self, now: float) -> float:
        """When a reply asked for now is needed: when the released units run out."""
        return now + self._released_left(now)

    def _stop_queued(self) -> bool:
        """A STOP is released: the episode ends there unless a deep refresh replaces it."""
        return any(q.unit.is_stop for q in self._queue)

    # ---- ending --------------------------------------------------------------------------

    def _close_idle(self, now: float) -> None:
        if self._idle_since is not None:
            self.record.t_wait += now - self._idle_since
            self._idle_since = None

    def _end(self, outcome: Outcome, reason: str, now: float) -> None:
        if self._done:
            return
        if self._current is not None:
            # A limit cut the running unit short: it counts as executed up to now.
            self._current.t_done = now
            self._rounds[self._current.source_round].t_done = now
            self._current = None
        if self._idle_since is not None:
            self.record.t_wait_trailing += now - self._idle_since
        self._close_idle(now)
        for flight in [*self._retired.values(), *([self._hedged] if self._hedged else [])]:
            # A reply that will never come is at least this slow: the budget must not lose
            # the tail it belongs to (a short wait says nothing, and would pull it down).
            waited = now - flight.t_sense
            t = flight.t_sense - self.record.t_start
            if waited >= self.budget.hedge_budget(flight.frames, t):
                self._measure(flight, waited)
        self._retired.clear()
        self._done = True
        self._inflight = None
        self._hedged = None
        self._held = None
        self._sense_at = None
        self._hedge_at = None
        self.record.t_end = now
        self.record.outcome = outcome
        self.record.reason = reason
        if outcome is not Outcome.STOPPED:
            self._outbox.append(Halt(reason))
        self._outbox.append(End(outcome, reason))

    def _check(self, before: Phase, event_type: type) -> None:
        after = self.phase
        allowed = TRANSITIONS[before][event_type]
        if after not in allowed:  # pragma: no cover - a bug in the core, not in the caller
            raise AssertionError(
                f"core moved {before.value} -> {after.value} on {event_type.__name__}"
            )
