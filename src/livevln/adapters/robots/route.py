"""A robot for timing-only runs: its state is its position along a route, in primitive steps."""

from __future__ import annotations

from livevln.core.units import ActionUnit
from livevln.ports.robot import InProgress


class RouteRobot:
    """Records every executed primitive; senses its (fractional) position along the route."""

    def __init__(self) -> None:
        self.executed: list[ActionUnit] = []
        self.position = 0
        self.halts = 0

    def reset(self) -> None:
        self.executed.clear()
        self.position = 0
        self.halts = 0

    def sense(self, in_progress: InProgress | None = None) -> float:
        if in_progress is None:
            return float(self.position)
        return self.position + in_progress.fraction * in_progress.unit.steps

    def execute(self, unit: ActionUnit) -> None:
        self.executed.extend(unit.primitives())
        self.position += unit.steps

    def halt(self) -> None:
        self.halts += 1
