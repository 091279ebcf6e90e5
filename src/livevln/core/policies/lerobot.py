"""LeRobot 0.4.4's async inference and RTC loop as they run (the literal peers), in the core's
terms: one LeRobot control tick is one unit, its timestep is the unit's seq.

Async (``lerobot/async_inference/robot_client.py`` and ``policy_server.py``): the client sends
an observation at every tick its queue is at or under the threshold, in flight or not; the
server keeps only the newest one that passes its filters and runs it the moment the running
inference returns. A chunk's unit i is for timestep label + i, the label being the last unit
issued when the observation was taken; units at or before the last unit issued are dropped and
the rest replaces the whole queue.

RTC (``examples/rtc/eval_with_real_robot.py``, ``lerobot/policies/rtc/action_queue.py``): one
inference after another while the queue holds at most an absolute count; the new chunk's first
ceil(latency / dt) units are dropped, whatever ran meanwhile, and the rest replaces the queue.
The running maximum of the latencies only sets how many queued units the request says will
still run (its guidance's ``inference_delay``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING

from livevln.core.budget import DurationEstimate
from livevln.core.policies.reply import ApplyPolicy, Pending, PrefixPolicy
from livevln.core.policies.sensing import SensePolicy
from livevln.core.state import Held, Queued
from livevln.core.units import ActionUnit, Kind, StepSizes, total_steps

if TYPE_CHECKING:
    from livevln.core.policies.guard import FrozenWindow
    from livevln.core.records import RoundRecord
    from livevln.core.runtime import Runtime

Pose = tuple[float, float, float]
"""x and y in metres, heading in radians: a base's state as LeRobot's server compares it."""


STEP_SIZES = StepSizes()
"""VLN-CE's steps: 0.25 m forward, 15 degree turns."""


def dead_reckoned(units: Sequence[ActionUnit], sizes: StepSizes = STEP_SIZES) -> Pose:
    """The pose after ``units``, from the origin facing +x."""
    x = y = yaw = 0.0
    turn = math.radians(sizes.turn_deg)
    for unit in units:
        if unit.kind is Kind.FORWARD:
            x += unit.steps * sizes.forward_m * math.cos(yaw)
            y += unit.steps * sizes.forward_m * math.sin(yaw)
        elif unit.kind is Kind.TURN_LEFT:
            yaw += unit.steps * turn
        elif unit.kind is Kind.TURN_RIGHT:
            yaw -= unit.steps * turn
    return x, y, yaw


def units_covering(units: Sequence[ActionUnit], durations: DurationEstimate,
                   latency_s: float) -> int:
    """ceil(latency / dt) for units of predicted durations: the fewest leading units whose
    durations add up to ``latency_s`` (0 for no latency; more than ``units`` hold: all)."""
    total, count = 0.0, 0
    for unit in units:
        if total >= latency_s:
            return count
        total += durations.tau(unit)
        count += 1
    return count


def last_label(rt: Runtime) -> int:
    """``TimedObservation.timestep`` = max(latest_action, 0): the seq of the last unit issued
    (0 before any)."""
    return max(rt._next_seq - 1, 0)


class AsyncServer:
    """What LeRobot's policy server and client flags hold between ticks: the one-slot
    ``observation_queue``, ``_predicted_timesteps``, ``last_processed_obs`` (its pose) and the
    client's ``must_go``; and every request's label, for the merge."""

    def __init__(self, horizon: int, threshold: float, state_atol: float | None) -> None:
        self.horizon = horizon
        self.threshold = threshold
        self.state_atol = state_atol
        self.queued = False  # an observation waits in the server's slot
        self.must_go = True  # set at the start and by every chunk received
        self.chunk_size = -1  # the longest chunk received (RobotClient.action_chunk_size)
        self.predicted: set[int] = set()
        self.last_pose: Pose | None = None
        self.labels: dict[int, int] = {}  # round -> its observation's timestep
        self.n_sent = 0  # observations the client sent
        self.n_filtered = 0  # ... that the server skipped (predicted already, or too similar)

    def ready(self, rt: Runtime) -> bool:
        """``RobotClient._ready_to_send_observation``: qsize / chunk size <= threshold (with
        no chunk yet the size is -1, and every tick sends)."""
        return len(rt._queue) / self.chunk_size <= self.threshold

    def pose(self, rt: Runtime) -> Pose:
        return dead_reckoned(rt._prims[:rt._steps_done])

    def passes(self, rt: Runtime, must_go: bool) -> bool:
        """``PolicyServer._enqueue_observation``: a must-go observation, the first, or one
        whose timestep was not predicted yet and whose state moved at least ``state_atol``
        (L2) from the last one run."""
        if must_go or self.last_pose is None:
            return True
        if last_label(rt) in self.predicted:
            return False
        if self.state_atol is None:
            return True
        return math.dist(self.pose(rt), self.last_pose) >= self.state_atol


class ServerQueueSend(SensePolicy):
    """LeRobot async's sends: at every tick at or under the threshold, in flight or not."""

    def __init__(self, server: AsyncServer) -> None:
        self.server = server

    def at_tick(self, rt: Runtime, now: float) -> None:
        """``RobotClient.control_loop``: after the tick's action, send if ready."""
        server = self.server
        if not server.ready(rt):
            return
        must_go = server.must_go and not rt._queue
        if must_go:
            server.must_go = False
        server.n_sent += 1
        if not server.passes(rt, must_go):
            server.n_filtered += 1
            return
        if rt._inflight is None:
            rt._request(now)  # GetActions is waiting on the slot: the inference starts now
        else:
            server.queued = True  # replaces what waited there (Queue(maxsize=1))

    def on_request(self, rt: Runtime, now: float) -> None:
        """An inference starts: ``_predicted_timesteps`` gets its label and
        ``last_processed_obs`` its pose. A request with an empty queue went as must-go."""
        server = self.server
        server.queued = False
        label = last_label(rt)
        server.labels[rt._next_round - 1] = label
        server.predicted.add(label)
        server.last_pose = server.pose(rt)
        if not rt._queue:
            server.must_go = False

    def on_reply(self, rt: Runtime, units: tuple[ActionUnit, ...], now: float) -> None:
        """A chunk returns: the server takes the observation waiting in its slot at once
        (``GetActions`` is called again), then the client merges it and sets ``must_go``."""
        server = self.server
        server.chunk_size = max(server.chunk_size, len(units))
        if server.queued:
            rt._request(now)
        server.must_go = True

    def after_failure(self, rt: Runtime, rec: RoundRecord, now: float) -> None:
        if rt._inflight is None:
            if self.server.queued:
                rt._request(now)
            else:
                super().after_failure(rt, rec, now)


class LabelledMerge(ApplyPolicy):
    """``RobotClient._aggregate_action_queues`` (latest_only): unit i of a chunk is for
    timestep label + i; those at or before the last unit issued are dropped, and the rest
    replaces the whole queue."""

    keep_tail = False

    def __init__(self, server: AsyncServer) -> None:
        self.server = server

    def kept_at_request(self, rt: Runtime, n_queued: int, kept_until: int, deep: bool) -> int:
        return 0

    def committed(self, rt: Runtime) -> tuple[ActionUnit, ...]:
        return ()  # any reply replaces the whole queue

    def apply(self, rt: Runtime, held: Held, rec: RoundRecord, now: float) -> None:
        rt._failed_in_row = 0
        label = self.server.labels.pop(held.round, 0)
        latest = rt._next_seq - 1  # RobotClient.latest_action (-1 before any)
        n_drop = min(len(held.units), max(0, latest - label + 1))
        if any(u.is_stop for u in held.units[:n_drop]):
            n_drop = next(i for i, u in enumerate(held.units) if u.is_stop)
        dropped, units = held.units[:n_drop], held.units[n_drop:]
        ran = tuple(u.unit for u in rt.record.units[label:label + n_drop])
        rec.dropped_steps = total_steps(dropped)
        rec.agreed = None if not dropped else dropped == ran
        rec.guard, rec.tail, rec.applied = len(units), 0, bool(units)
        rt._queue = deque(Queued(u, held.round, held.t_obs) for u in units)
        if rt._current is None:
            rt._boundary(now)


class CountSend(SensePolicy):
    """LeRobot's RTC loop (``get_actions``): another inference as soon as one returns while
    the queue holds at most ``count`` units (else it polls every 0.1 s: here, every unit)."""

    def __init__(self, count: int) -> None:
        self.count = count

    def due(self, rt: Runtime) -> bool:
        return rt._inflight is None and len(rt._queue) <= self.count

    def at_issue(self, rt: Runtime, now: float) -> None:
        if self.due(rt):
            rt._request(now)

    def after_failure(self, rt: Runtime, rec: RoundRecord, now: float) -> None:
        if self.due(rt):
            rt._request(now)


class DelayPrefix(PrefixPolicy):
    """``inference_delay = ceil(latency_tracker.max() / dt)``: the request says the running
    unit and that many queued units will still run (RTC's guidance target); nothing is kept
    when its reply comes."""

    def __init__(self, window: FrozenWindow) -> None:
        self.window = window
        self.frozen: dict[int, tuple[ActionUnit, ...]] = {}  # round -> its frozen units

    def pending(self, rt: Runtime, queued: list[ActionUnit], progress: float) -> Pending:
        d = units_covering(queued, rt.durations, self.window.psi())
        frozen = tuple(queued[:d])
        self.frozen[rt._next_round] = frozen
        return ((*rt._running_units(), *frozen), rt._started_steps + total_steps(frozen),
                rt._next_seq)


class DropDelay(ApplyPolicy):
    """``ActionQueue.merge`` with RTC on: the chunk (the frozen units, then the reply) loses
    its first ``ceil(latency / dt)`` units, for this call's latency, whatever ran meanwhile;
    the rest replaces the queue. ``mismatches`` counts its warning "Indexes diff is not equal
    to real delay" (units issued during the inference != units dropped)."""

    keep_tail = False

    def __init__(self, window: FrozenWindow, count: int,
                 prefix: DelayPrefix | None = None) -> None:
        self.window = window
        self.count = count
        self.prefix = prefix  # None: a navigator that cannot continue a prefix (pending [])
        self.issued_at: dict[int, int] = {}  # round -> the seq issued next when it was sent
        self.mismatches = 0
        self.merges = 0

    def kept_at_request(self, rt: Runtime, n_queued: int, kept_until: int, deep: bool) -> int:
        self.issued_at[rt._next_round] = rt._next_seq  # action_index_before_inference
        return 0

    def committed(self, rt: Runtime) -> tuple[ActionUnit, ...]:
        return ()  # any reply replaces the whole queue

    def apply(self, rt: Runtime, held: Held, rec: RoundRecord, now: float) -> None:
        rt._failed_in_row = 0
        frozen = () if self.prefix is None else self.prefix.frozen.pop(held.round, ())
        # The policy's chunk is H actions from the observation, the frozen ones inpainted.
        chunk = (*frozen, *held.units)[:rt.config.horizon]
        latency = now - held.t_obs
        d = min(units_covering(chunk, rt.durations, latency), len(chunk))
        if any(u.is_stop for u in chunk[:d]):
            d = next(i for i, u in enumerate(chunk) if u.is_stop)
        start = self.issued_at.pop(held.round, rt._next_seq)
        ran = tuple(u.unit for u in rt.record.units[start:])
        self.merges += 1
        self.mismatches += len(ran) != d
        rec.psi = self.window.psi()
        rec.dropped_steps = total_steps(chunk[:d])
        rec.agreed = None if d == 0 and not ran else chunk[:d] == ran
        units = chunk[d:]
        rec.guard, rec.tail, rec.applied = len(units), 0, bool(units)
        rt._queue = deque(Queued(u, held.round, held.t_obs) for u in units)
        if len(rt._queue) <= self.count:
            rt._request(now)  # the loop goes round again at once, before the actor's next pop
        if rt._current is None:
            rt._boundary(now)
