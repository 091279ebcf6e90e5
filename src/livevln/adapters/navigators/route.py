"""A consistent navigator for timing-only runs: it answers with the next units of a known route."""

from __future__ import annotations

import math
from collections.abc import Sequence

from livevln.core.units import STOP, ActionUnit, drop_steps, total_steps
from livevln.ports.navigator import NavReply, NavRequest


class RouteNavigator:
    """Answers each request with the next ``horizon`` intended units after the pending prefix.

    ``route`` is the intended plan as units in the preset's grammar, ending with STOP. The
    observation's frame is the robot's position along the route in primitive steps (a float
    part-way through a unit). With a pending prefix the navigator plans from the pose after
    it; without one (skip mode) from the last step boundary it has passed.
    """

    concurrent = True  # stateless: a hedge need not wait for the request it hedges

    def __init__(self, route: Sequence[ActionUnit], horizon: int) -> None:
        if not route or not route[-1].is_stop:
            raise ValueError("a route must end with STOP")
        self.route = tuple(route)
        self.horizon = horizon
        self.n_steps = total_steps(self.route)

    def reset(self) -> None:
        pass

    def start_index(self, request: NavRequest) -> int:
        position = float(request.observation.frame)
        if request.pending:
            first = request.pending[0]
            base = round(position - request.progress * first.steps)
            return base + total_steps(request.pending)
        return math.floor(position + 1e-9)

    def infer(self, request: NavRequest) -> NavReply:
        start = min(self.start_index(request), self.n_steps)
        rest, _ = drop_steps(self.route, start)
        units = tuple(rest[: self.horizon]) or (STOP,)
        return NavReply(round=request.round, units=units)
