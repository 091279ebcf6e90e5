"""The literal LeRobot peers against what LeRobot 0.4.4's own code does, tick by tick.

Read at tag v0.4.4 of huggingface/lerobot (commit 8fff0fde7c79f23a93d845d1a50e985de01f8b8a):
``src/lerobot/async_inference/robot_client.py`` (``RobotClient.control_loop``,
``_ready_to_send_observation``, ``control_loop_observation``, ``_aggregate_action_queues``,
``receive_actions``), ``src/lerobot/async_inference/policy_server.py`` (``_enqueue_observation``,
``_obs_sanity_checks``, ``GetActions``, ``_time_action_chunk``), ``helpers.observations_similar``
(atol 1), ``examples/rtc/eval_with_real_robot.py`` (``get_actions``, ``actor_control``) and
``src/lerobot/policies/rtc/action_queue.py`` (``merge``, ``_replace_actions_queue``,
``_check_delays``).

One LeRobot control tick (``environment_dt``) is one unit of 1 s; latencies are whole seconds,
so every reply lands on a tick. At a tie the receiving thread has merged before the tick's
action (the core's order: a reply before a unit boundary). The navigator answers four forwards
(0.25 m each) to every request, so the base's state is its distance along a line.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import pytest

from livevln.adapters.robots.route import RouteRobot
from livevln.core import Runtime, make_config
from livevln.core.config import DurationPrior
from livevln.core.policies.lerobot import AsyncServer, DropDelay, ServerQueueSend
from livevln.core.records import EpisodeRecord
from livevln.core.units import FORWARD, ActionUnit
from livevln.drivers.virtual import VirtualDriver
from livevln.ports.navigator import NavReply, NavRequest

H = 4
DT = 1.0
STEP_M = 0.25

Trace = tuple[list[int], list[tuple[int, int]]]
"""When each inference started (its observation's tick), and every tick's unit: (tick, the
round whose chunk it came from)."""


class Forwards:
    """Four forwards for every request."""

    def reset(self) -> None:
        pass

    def infer(self, request: NavRequest) -> NavReply:
        return NavReply(request.round, (FORWARD,) * H)


class Scripted:
    """Units of one tick each; each inference takes the next latency of the script."""

    def __init__(self, latencies: list[int]) -> None:
        self.latencies: Iterator[int] = iter(latencies)

    def sense_s(self) -> float:
        return 0.0

    def inference_s(self, *, frames: int, units: int, t: float, steps: int = 0) -> float:
        return float(next(self.latencies))

    def unit_s(self, unit: ActionUnit) -> float:
        return DT

    def duration_prior(self) -> DurationPrior:
        return DurationPrior(forward_per_step_s=DT, turn_per_step_s=DT, alpha=0.0)


def run_core(name: str, latencies: list[int], ticks: int, **overrides: object
             ) -> tuple[Runtime, EpisodeRecord]:
    config = make_config(name, "streamvln", DurationPrior(DT, DT, alpha=0.0),
                         time_limit_s=float(ticks), step_limit=10 * ticks, **overrides)
    rt = Runtime(config)
    record = VirtualDriver(rt, Forwards(), RouteRobot(), Scripted(latencies)).run()
    return rt, record


def core_trace(record: EpisodeRecord) -> Trace:
    starts = [round(r.t_sense) for r in record.rounds]
    for r in record.rounds:
        assert r.t_sense == round(r.t_sense)  # every inference starts on a tick
    units = [(round(u.t_issue), u.source_round) for u in record.units]
    return starts, units


# ---- LeRobot's async inference, as its code runs --------------------------------------------


def lerobot_async(latencies: list[int], ticks: int, threshold: float = 0.5,
                  atol: float = 1.0) -> Trace:
    """RobotClient and PolicyServer, tick by tick (environment_dt = 1 s)."""
    script = iter(latencies)
    queue: list[tuple[int, int]] = []  # (timestep, round): RobotClient.action_queue
    latest = -1  # RobotClient.latest_action
    chunk_size = -1  # RobotClient.action_chunk_size
    must_go = True  # RobotClient.must_go (set in __init__)
    slot: tuple[int, float] | None = None  # PolicyServer.observation_queue, Queue(maxsize=1)
    predicted: set[int] = set()  # PolicyServer._predicted_timesteps
    last_state: float | None = None  # PolicyServer.last_processed_obs's state
    running: tuple[int, int, int] | None = None  # (round, timestep, tick its chunk returns)
    starts: list[int] = []
    executed: list[tuple[int, int]] = []

    def infer(t: int, obs: tuple[int, float]) -> tuple[int, int, int]:
        # GetActions: takes the observation, records its timestep, and _predict_action_chunk
        # sets last_processed_obs before the policy runs.
        nonlocal last_state
        predicted.add(obs[0])
        last_state = obs[1]
        starts.append(t)
        return len(starts) - 1, obs[0], t + next(script)

    for t in range(ticks):
        if running is not None and running[2] == t:
            # receive_actions -> _aggregate_action_queues (latest_only): the chunk's action i
            # is timestep obs + i (_time_action_chunk); those <= latest_action are skipped and
            # the queue becomes the rest; then must_go.set(). GetActions is called again at
            # once and takes whatever waits in the slot.
            rnd, label, _ = running
            running = None
            chunk_size = max(chunk_size, H)
            queue = [(label + i, rnd) for i in range(H) if label + i > latest]
            must_go = True
            if slot is not None:
                running, slot = infer(t, slot), None
        # control_loop: (1) perform an action when available
        if queue:
            latest, rnd = queue.pop(0)
            executed.append((t, rnd))
        # (2) _ready_to_send_observation: qsize / chunk size <= threshold (size -1 at first)
        if len(queue) / chunk_size <= threshold:
            # control_loop_observation: timestep = max(latest_action, 0); the state is read
            # after send_action, before this tick's action moved the base.
            state = STEP_M * (len(executed) - (1 if executed and executed[-1][0] == t else 0))
            obs = (max(latest, 0), state)
            go = must_go and not queue
            if go:
                must_go = False
            # PolicyServer._enqueue_observation / _obs_sanity_checks / observations_similar
            if (go or last_state is None
                    or (obs[0] not in predicted and abs(state - last_state) >= atol)):
                if running is None:
                    running = infer(t, obs)  # GetActions was waiting on the empty slot
                else:
                    slot = obs  # a full slot loses its older observation
    return starts, executed


# Hand-derived from LeRobot's code (the function above re-states it), latencies 3, 1, 2, 5, 1 s,
# atol 1 m (the base moves 0.25 m a tick, so an observation passes the similarity check only
# 4 ticks after the last one run):
#   t=0     observation ts0, must_go (the first): inference 0 starts, back at 3
#   t=1,2   queue empty, chunk size -1: the client sends; ts0 predicted already: skipped
#   t=3     chunk 0 = ts0..3, latest -1: all kept. Pop ts0 (3 left: 3/4 > 0.5, no send)
#   t=4,5   pop ts1, ts2 (2, 1 left): sends at 0.25 and 0.5 m from 0 m: too similar, skipped
#   t=6     pop ts3, queue empty: must_go, enqueued whatever its state; the server is idle:
#           inference 1 starts on ts3 (state 0.75 m), back at 7
#   t=7     chunk 1 = ts3..6: ts3 <= latest 3 is dropped (its first action), 4..6 queued;
#           pop ts4 and (t=8) ts5: sends at 1.0 and 1.25 m from 0.75 m, skipped
#   t=9     pop ts6, empty: must_go: inference 2 on ts6 (1.5 m), back at 11
#   t=10    idle: ts6 predicted already, skipped
#   t=11-13 chunk 2 = ts6..9: pop 7, 8 (skipped sends), 9 (must_go): inference 3 at 13, 5 s
#   t=14-17 idle, ts9 predicted: skipped
#   t=18-20 chunk 3 = ts9..12: pop 10, 11, 12 (must_go): inference 4 starts at 20
# So with a state that moves 0.25 m a tick the server runs only must-go observations: one
# inference per chunk, after the queue ran dry (blocking, but for the last action's overlap).
HAND_ASYNC = (
    [0, 6, 9, 13, 20],
    [(3, 0), (4, 0), (5, 0), (6, 0), (7, 1), (8, 1), (9, 1), (11, 2), (12, 2), (13, 2),
     (18, 3), (19, 3), (20, 3)],
)


def test_the_reference_async_loop_is_the_hand_trace() -> None:
    starts, units = lerobot_async([3, 1, 2, 5, 1], ticks=21)
    assert (starts, units) == HAND_ASYNC


def test_lerobot_async_literal_follows_lerobot_tick_by_tick() -> None:
    latencies = [3, 1, 2, 5, 1, 1, 1, 3] + [2] * 200
    _, record = run_core("lerobot-async-literal", latencies, ticks=21)
    assert core_trace(record) == HAND_ASYNC
    for ticks in (60, 200):
        _, record = run_core("lerobot-async-literal", latencies, ticks=ticks)
        assert core_trace(record) == lerobot_async(latencies, ticks)


@pytest.mark.parametrize("seed", range(6))
def test_lerobot_async_literal_on_random_latencies(seed: int) -> None:
    rng = random.Random(seed)
    latencies = [rng.choice([1, 1, 2, 2, 3, 6]) for _ in range(400)]
    _, record = run_core("lerobot-async-literal", latencies, ticks=200)
    assert core_trace(record) == lerobot_async(latencies, 200)


# Hand-derived as above, the slot and the missing in-flight check at work: a state that moves
# at least atol every tick (atol 0, as joints read in degrees would), latencies 2, 3, 1, 2, 4, 1:
#   t=0     ts0 must_go: inference 0, back at 2; t=1 ts0 predicted already, skipped
#   t=2,3   chunk 0 = ts0..3; pop ts0, ts1 (2 left: send ts1; the server is idle: inference 1
#           starts at 3, back at 6)
#   t=4,5   pop ts2 (send ts2: in flight, it waits in the slot), ts3 (queue empty: must_go
#           ts3 replaces ts2 in the slot)
#   t=6     chunk 1 = ts1..4: only ts4 is new. The server takes ts3 at once (inference 2, back
#           at 7); pop ts4, empty: must_go ts4 waits in the slot
#   t=7     chunk 2 = ts3..6: 5, 6 queued; inference 3 on ts4 (back at 9); pop ts5, send ts5
#   t=8     pop ts6, must_go ts6 replaces ts5
#   t=9     chunk 3 = ts4..7: 7 queued; inference 4 on ts6 (4 s, back at 13); pop ts7, must_go
#   t=10-12 idle: ts7 is not predicted (4 runs ts6) and the state moved: ts7 waits again
#   t=13    chunk 4 = ts6..9: 8, 9 queued; inference 5 on ts7 (back at 14); pop ts8, send
#   t=14    chunk 5 = ts7..10 replaces [ts9] with 9, 10; inference 6 on ts8; pop ts9 (round 5)
#   t=15    pop ts10
HAND_ASYNC_NO_FILTER = (
    [0, 3, 6, 7, 9, 13, 14],
    [(2, 0), (3, 0), (4, 0), (5, 0), (6, 1), (7, 2), (8, 2), (9, 3), (13, 4), (14, 5), (15, 5)],
)
NO_FILTER_LATENCIES = [2, 3, 1, 2, 4, 1] + [9] * 10


def test_the_reference_async_loop_without_the_state_filter_is_the_hand_trace() -> None:
    assert lerobot_async(NO_FILTER_LATENCIES, ticks=16, atol=0.0) == HAND_ASYNC_NO_FILTER


def test_lerobot_async_literal_without_the_state_filter_follows_lerobot() -> None:
    _, record = run_core("lerobot-async-literal", NO_FILTER_LATENCIES, ticks=16,
                         state_atol=0.0)
    assert core_trace(record) == HAND_ASYNC_NO_FILTER
    rng = random.Random(7)
    latencies = [rng.choice([1, 2, 2, 3, 5]) for _ in range(400)]
    rt, record = run_core("lerobot-async-literal", latencies, ticks=200, state_atol=0.0)
    assert core_trace(record) == lerobot_async(latencies, 200, atol=0.0)
    server = rt.policies.apply.server  # type: ignore[attr-defined]
    assert isinstance(server, AsyncServer) and isinstance(rt.policies.sense, ServerQueueSend)
    assert server.n_filtered < server.n_sent


# ---- LeRobot's RTC loop, as its code runs ----------------------------------------------------


def lerobot_rtc(latencies: list[int], ticks: int, count: int = 30
                ) -> tuple[list[int], list[int], list[tuple[int, int]], int]:
    """get_actions and actor_control (fps = 1), ActionQueue with RTC on. Returns when each
    inference started, its pending units (the running one and the frozen ones), the ticks'
    units (tick, round) and the merges whose "Indexes diff is not equal to real delay"."""
    script = iter(latencies)
    queue: list[int] = []  # ActionQueue.queue[last_index:], each action's round
    pops = 0  # ActionQueue.last_index, counted over the whole run
    max_latency = 0.0  # LatencyTracker.max()
    starts: list[int] = []
    pending: list[int] = []
    executed: list[tuple[int, int]] = []
    mismatches = 0

    def request(t: int) -> tuple[int, int, int, int]:
        # get_actions: action_index_before_inference, inference_delay = ceil(max / dt); the
        # policy inpaints the leftover's first inference_delay actions.
        frozen = queue[:math.ceil(max_latency / DT)]
        running = 1 if executed and executed[-1][0] == t - 1 else 0
        starts.append(t)
        pending.append(running + len(frozen))
        return len(starts) - 1, t, t + next(script), pops

    flight: tuple[int, int, int, int] | None = request(0)
    for t in range(ticks):
        if flight is not None and flight[2] == t:
            rnd, t_start, _, before = flight
            latency = t - t_start
            max_latency = max(max_latency, latency)
            delay = math.ceil(latency / DT)  # new_delay, from this call's latency
            mismatches += pops - before != delay  # ActionQueue._check_delays
            queue = [rnd] * H
            queue = queue[delay:]  # _replace_actions_queue: whatever ran meanwhile
            flight = request(t) if len(queue) <= count else None
        if queue:  # actor_control: ActionQueue.get() every 1 / fps
            executed.append((t, queue.pop(0)))
            pops += 1
    return starts, pending, executed, mismatches


# Hand-derived from LeRobot's code (the function above re-states it), H = 4, the queue never
# holds more than 30, latencies 2, 1, 5, 1, 2, 3, 1 s (chunk i comes from inference i):
#   t=0   inference 0, nothing queued (max latency 0: nothing frozen), back at 2
#   t=2   merge: delay ceil(2 / 1) = 2 dropped though nothing ran (warning 1): 2 left;
#         inference 1 at once, its 2 leftover actions frozen (max 2 s); pop
#   t=3   merge: delay 1, 1 ran: 3 left; inference 2 (the running one and 2 frozen); pop
#   t=4,5 pop, pop: empty; t=6,7 idle
#   t=8   merge: delay 5 >= 4: the whole chunk is dropped, 3 ran (warning 2); inference 3
#   t=9   merge: delay 1, none ran (warning 3): 3 left; inference 4 (3 frozen, max 5 s); pop
#   t=10  pop; t=11 merge: delay 2, 2 ran: 2 left; inference 5 (running + 2 frozen); pop
#   t=12  pop, empty; t=13 idle
#   t=14  merge: delay 3, 2 ran (warning 4): 1 left; inference 6 (1 frozen); pop
#   t=15  merge: delay 1, 1 ran: 3 left; inference 7 (running + 3 frozen); pop
HAND_RTC = (
    [0, 2, 3, 8, 9, 11, 14, 15],
    [0, 2, 3, 0, 3, 3, 1, 4],
    [(2, 0), (3, 1), (4, 1), (5, 1), (9, 3), (10, 3), (11, 4), (12, 4), (14, 5), (15, 6)],
    4,
)
RTC_LATENCIES = [2, 1, 5, 1, 2, 3, 1] + [9] * 10


def test_the_reference_rtc_loop_is_the_hand_trace() -> None:
    assert lerobot_rtc(RTC_LATENCIES, ticks=16) == HAND_RTC


def rtc_core(latencies: list[int], ticks: int) -> tuple[list[int], list[int],
                                                          list[tuple[int, int]], int]:
    rt, record = run_core("lerobot-rtc-literal", latencies, ticks=ticks)
    starts, units = core_trace(record)
    merge = rt.policies.apply
    assert isinstance(merge, DropDelay)
    return starts, [r.pending for r in record.rounds], units, merge.mismatches


def test_lerobot_rtc_literal_follows_lerobot_tick_by_tick() -> None:
    assert rtc_core(RTC_LATENCIES, ticks=16) == HAND_RTC
    for seed in range(6):
        rng = random.Random(seed)
        latencies = [rng.choice([1, 1, 2, 2, 3, 6]) for _ in range(400)]
        assert rtc_core(latencies, 200) == lerobot_rtc(latencies, 200)
