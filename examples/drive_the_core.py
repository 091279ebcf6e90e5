"""Drive the LiveVLN runtime core from your own loop: a toy navigator, a toy robot, virtual time.

The core (``livevln.core.runtime.Runtime``) never reads a clock and does no I/O. Its contract:

- ``handle(event, now)`` feeds what happened: ``Start``, ``RequestSent(round)`` once the
  observation is sent, ``ReplyReceived(round, units)`` / ``ReplyFailed(round, why)``,
  ``UnitDone(seq)`` when a unit has finished, ``Abort(why)``. Times never go backwards.
- ``poll(now)`` returns the commands to carry out now: ``Sense(round, pending, progress)``
  (capture a frame, ask the navigator for what follows ``pending``), ``Execute(seq, unit, ...)``
  (start it; report ``UnitDone(seq)``), ``Halt`` (zero motion), ``End(outcome)`` (halt, done).
- ``next_deadline()``: the time at which to ``poll`` again if nothing happens before (a
  just-in-time sense, the time limit), or None.

Run: ``python examples/drive_the_core.py``.
"""

from __future__ import annotations

import heapq

from livevln.core import Runtime, make_config
from livevln.core.events import (
    End,
    Event,
    Execute,
    Halt,
    ReplyReceived,
    RequestSent,
    Sense,
    Start,
    UnitDone,
)
from livevln.core.metrics import continuity_metrics
from livevln.core.units import FORWARD, LEFT, RIGHT, STOP, ActionUnit, total_steps

ROUTE = [FORWARD] * 4 + [LEFT] * 2 + [FORWARD] * 5 + [RIGHT] + [FORWARD] * 4 + [STOP]
LATENCY_S = [0.8, 0.8, 0.8, 3.0, 0.8]  # per round (cycled); round 3 is late: a miss
STEP_S = 1.0  # seconds per primitive step


class ToyNavigator:
    """Answers from the route. ``pending`` are units that will still run (the one executing,
    then the released ones); the reply must be what comes *after* them."""

    def infer(self, steps_done: int, pending: tuple[ActionUnit, ...]) -> tuple[ActionUnit, ...]:
        start = min(steps_done + total_steps(pending), len(ROUTE) - 1)
        return tuple(ROUTE[start:start + 4])  # the streamvln preset: 4 units per call


class ToyRobot:
    """Counts finished steps; a unit takes effect when it is done (virtual time)."""

    steps_done = 0

    def finish(self, unit: ActionUnit) -> None:
        self.steps_done += unit.steps


def run(name: str, trace: bool) -> dict[str, float]:
    core, nav, robot = Runtime(make_config(name, "streamvln")), ToyNavigator(), ToyRobot()
    timeline: list[tuple[float, int, int, Event]] = []  # (t, rank, n, event): replies first
    running: dict[int, ActionUnit] = {}
    n = 0

    def schedule(t: float, rank: int, event: Event) -> None:
        nonlocal n
        heapq.heappush(timeline, (t, rank, n := n + 1, event))

    def show(now: float, what: str, detail: str) -> None:
        if trace:
            print(f"{now:6.2f}  {what:<8} {detail}")

    def step(event: Event | None, now: float) -> bool:
        """Hand one event (None: a deadline passed) to the core and carry out the commands it
        returns; False once the episode has ended."""
        if event is not None:
            core.handle(event, now)
        for command in core.poll(now):
            if isinstance(command, Sense):
                # ``pending``: the units the robot will still run after this frame was taken
                # (the executing one, ``progress`` of it done, then the released queue). The
                # navigator answers what comes after them. rtc-freeze sends only a frozen
                # prefix; skip mode (lerobot-async-adapted) sends none, and the core drops from the
                # reply the steps that ran meanwhile.
                assert command.pending == (*running.values(), *core.queue)  # force-prefix runtimes
                units = ", ".join(map(str, command.pending)) or "-"
                show(now, "Sense", f"round {command.round}, continue after [{units}]")
                reply = nav.infer(robot.steps_done, command.pending)
                core.handle(RequestSent(command.round), now)  # sent at once: no transport here
                latency = LATENCY_S[command.round % len(LATENCY_S)]
                schedule(now + latency, 0, ReplyReceived(command.round, reply))
            elif isinstance(command, Execute):
                running[command.seq] = command.unit
                show(now, "Execute", f"#{command.seq} {command.unit} "
                                     f"({command.role.value}, round {command.source_round})")
                schedule(now + STEP_S * command.unit.steps, 1, UnitDone(command.seq))
            elif isinstance(command, Halt):
                show(now, "Halt", command.reason)
            elif isinstance(command, End):
                show(now, "End", f"{command.outcome.value}: {command.reason}")
                return False
        return True

    alive = step(Start(), 0.0)
    while alive:
        deadline = core.next_deadline()  # poll then, unless an event comes first
        if timeline and (deadline is None or timeline[0][0] <= deadline):
            now, _, _, event = heapq.heappop(timeline)
            if isinstance(event, ReplyReceived):
                show(now, "reply", f"round {event.round}: {', '.join(map(str, event.units))}")
            if isinstance(event, UnitDone):
                robot.finish(running.pop(event.seq))
            alive = step(event, now)
        elif deadline is not None:
            alive = step(None, deadline)  # a just-in-time sense is due, or the time limit
        else:
            raise RuntimeError("the core waits for nothing: a driver bug")
    # ``executed``: every unit *issued* so far, in order, the one executing now included (mid-
    # episode its last unit is usually still running), backups included, and the final STOP
    # (it ends the episode as it is issued). ``committed``: what will run after the executing
    # unit whatever replies come. Here every issued unit finished, so the steps agree.
    assert total_steps(core.executed) == robot.steps_done
    if trace:
        short = {"forward": "F", "turn_left": "L", "turn_right": "R", "stop": "STOP"}
        roles = [u.role.value for u in core.record.units]  # "backup" marked with a *
        print("executed:", " ".join(short[u.kind.value] + "*" * (r == "backup")
                                    for u, r in zip(core.executed, roles, strict=True)))
        print("outcome:", core.record.outcome.value if core.record.outcome else None)
    return continuity_metrics(core.record)


if __name__ == "__main__":
    results = {name: run(name, trace=name == "livevln") for name in ("livevln", "blocking")}
    for name, m in results.items():
        print(f"metrics {name}: T_episode {m['t_episode']:.2f} s = T_execution "
              f"{m['t_execution']:.2f} s + T_wait {m['t_wait']:.2f} s; eta_wait "
              f"{m['eta_wait']:.1%}, rounds {m['n_round']:.0f}, misses {m['n_miss']:.0f}, "
              f"backups {m['n_backup']:.0f}, halts {m['n_halt']:.0f}")
