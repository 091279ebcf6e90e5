"""Virtual-time driver of a fleet: robots running episodes back to back on one shared server."""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from livevln.core.records import EpisodeRecord
from livevln.drivers.virtual import VirtualDriver
from livevln.ports.navigator import NavReply
from livevln.ports.timing import NetworkTiming, ServerJob, SharedServer

NextEpisode = Callable[[int], VirtualDriver | None]
"""A robot's next episode (its driver, routed through the fleet), or None when it is done."""


@dataclass(slots=True)
class FleetEpisode:
    """One episode of one robot: its record, on the fleet's clock from ``t_start``."""

    robot: int
    t_start: float
    record: EpisodeRecord


@dataclass(slots=True)
class FleetRun:
    """What a fleet did: every episode, how long it all took and how busy the server was."""

    episodes: list[FleetEpisode] = field(default_factory=list)
    makespan_s: float = 0.0
    requests: int = 0  # served (their replies delivered, or dropped once the episode ended)
    arrived: list[float] = field(default_factory=list)  # each served request's arrival
    queue_s: list[float] = field(default_factory=list)  # ... what the others cost it there
    batches: list[int] = field(default_factory=list)  # ... and its pass's size


@dataclass(slots=True)
class _Robot:
    index: int
    driver: VirtualDriver
    offset: float  # fleet time of the episode's time 0
    timing: NetworkTiming  # the driver's, checked once
    out: list[ServerJob] = field(default_factory=list)  # its requests not yet answered


@dataclass(slots=True)
class _Flight:
    robot: _Robot
    reply: NavReply
    back_s: float  # the reply's way back to the robot


class FleetDriver:
    """Runs one robot per entry of ``starts``, each through its episodes (``next_episode``),
    from fleet time ``starts[i]``, with their requests queued at ``server``.

    A request leaves the robot when its driver sends it, reaches the server half a network
    round trip later (drawn from the episode's timing), waits for a pass, and its reply takes
    the other half back. A reply whose episode has ended meanwhile is dropped. Deterministic:
    the same inputs give the same fleet, event for event; what happens at the same time goes
    arrivals first (one that arrives as a pass ends joins the next), then the server, then
    robots by index.
    """

    def __init__(self, server: SharedServer, next_episode: NextEpisode,
                 starts: Sequence[float], max_events: int = 50_000_000) -> None:
        self.server = server
        self.next_episode = next_episode
        self.starts = list(starts)
        self.max_events = max_events
        self._arrivals: list[tuple[float, int, ServerJob]] = []
        self._order = itertools.count()
        self._robots: dict[int, _Robot] = {}
        self._by_driver: dict[int, _Robot] = {}  # id(driver) -> its robot, while it runs
        self._now = 0.0
        self._run = FleetRun()

    @property
    def now(self) -> float:
        """The fleet's clock."""
        return self._now

    def running_starts(self) -> list[float]:
        """When the episodes running now started (fleet time)."""
        return [robot.offset for robot in self._robots.values()]

    def submit(self, driver: VirtualDriver, reply: NavReply, frames: int, steps: int,
               need_by: float | None, now: float) -> None:
        """The ReplyRoute of every driver: a request just sent at ``now`` (episode time)."""
        robot = self._by_driver[id(driver)]
        rtt = robot.timing.network_s()
        flight = _Flight(robot, reply, rtt / 2)
        deadline = math.inf if need_by is None else robot.offset + need_by
        job = ServerJob(flight, frames, self.server.images(frames, steps), len(reply.units),
                        robot.offset + now + rtt / 2, deadline)
        robot.out.append(job)
        heapq.heappush(self._arrivals, (job.t_arrive, next(self._order), job))

    def run(self) -> FleetRun:
        for i, t in enumerate(self.starts):
            self._start(i, t)
        for _ in range(self.max_events):
            if not self._robots:
                self._run.makespan_s = self._now
                return self._run
            self._step()
        raise RuntimeError(f"the fleet did not finish within {self.max_events} events")

    def _start(self, index: int, t: float) -> None:
        driver = self.next_episode(index)
        if driver is None:
            return
        if driver.route is not self:
            raise ValueError("a fleet's drivers must route their requests through it "
                             "(VirtualDriver(..., route=fleet))")
        if not isinstance(driver.timing, NetworkTiming):
            raise TypeError(f"a fleet needs timings that draw the network alone "
                            f"(network_s): {type(driver.timing).__name__} does not")
        robot = _Robot(index, driver, t, driver.timing)
        self._robots[index] = robot
        self._by_driver[id(driver)] = robot
        driver.begin()

    def _step(self) -> None:
        """Handle the earliest of: an arrival at the server, the server's next event, a
        robot's next event."""
        best: tuple[float, int] | None = None  # (time, which): -2 arrival, -1 server, i robot
        if self._arrivals:
            best = (self._arrivals[0][0], -2)
        t_server = self.server.next_time()
        if t_server is not None and (best is None or t_server < best[0]):
            best = (t_server, -1)
        for robot in self._robots.values():
            t_local = robot.driver.next_time()
            if t_local is not None and (best is None or robot.offset + t_local < best[0]):
                best = (robot.offset + t_local, robot.index)
        if best is None:
            raise RuntimeError("the fleet stalled: no robot, server or arrival has an event")
        t, which = best
        self._now = max(self._now, t)
        if which == -2:
            _, _, job = heapq.heappop(self._arrivals)
            self.server.arrive(job)
        elif which == -1:
            for job in self.server.advance(t):
                self._deliver(job, t)
            for job in self.server.take_streamed():
                self._stream(job, t)
        else:
            self._step_robot(self._robots[which])

    def _deliver(self, job: ServerJob, t: float) -> None:
        flight: _Flight = job.key
        self._run.requests += 1
        self._run.arrived.append(job.t_arrive)
        self._run.queue_s.append(job.queue_s)
        self._run.batches.append(job.batch)
        robot = flight.robot
        robot.out.remove(job)
        if self._robots.get(robot.index) is not robot:
            return  # its episode ended while the request was out: a stale reply
        timing = {**flight.reply.timing, "queue_s": job.queue_s, "batch": float(job.batch)}
        if job.itl_s is not None:
            timing["itl_s"] = job.itl_s
        reply = dataclasses.replace(flight.reply, timing=timing)
        robot.driver.deliver(reply, t + flight.back_s - robot.offset)

    def _stream(self, job: ServerJob, t: float) -> None:
        """The first ``job.streamed`` units of a request still being decoded go back ahead."""
        flight: _Flight = job.key
        robot = flight.robot
        if self._robots.get(robot.index) is robot:
            robot.driver.deliver_streamed(flight.reply.round, flight.reply.units[:job.streamed],
                                          t + flight.back_s - robot.offset)

    def _step_robot(self, robot: _Robot) -> None:
        robot.driver.step()
        if not robot.driver.ended:
            # A refresh becomes the request the robot needs when its held reply hands off.
            for job in robot.out:
                need_by = robot.driver.runtime.need_by(job.key.reply.round)
                if need_by is not None:
                    job.deadline = robot.offset + need_by
            return
        record = robot.driver.finish()
        del self._by_driver[id(robot.driver)]
        del self._robots[robot.index]
        self._run.episodes.append(FleetEpisode(robot.index, robot.offset, record))
        t_end = robot.offset + (record.t_end if record.t_end is not None else 0.0)
        self._start(robot.index, max(self._now, t_end))
