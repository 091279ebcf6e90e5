"""The physical motion model of a profile: controller, limits, command path and settling."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from livevln.core.errors import ConfigError
from livevln.core.units import ActionUnit, Kind, StepSizes
from livevln.core.validation import require_finite
from livevln.motion.profile import rest_to_rest_s


class Controller(enum.Enum):
    """How the robot's own controller executes one unit in the native (discrete) loop."""

    GOAL_POSE = "goal_pose"  # track a goal pose; done once the error is under the tolerance
    VELOCITY = "velocity"  # hold a velocity for magnitude / velocity seconds (NaVILA)


def capped(speed_factor: float) -> float:
    """A run's factor on its velocity limit, as the base can follow it: in (0, 1]. Actuation
    noise may slow a base (tracking, load, floor), never speed it past its cap."""
    if not speed_factor > 0:
        raise ConfigError(f"motion: a speed factor must be > 0, got {speed_factor}")
    return min(1.0, speed_factor)


@dataclass(frozen=True, slots=True)
class AxisLimits:
    """Speed and acceleration limits of one axis (m and m/s, or rad and rad/s)."""

    max_velocity: float
    max_acceleration: float

    def __post_init__(self) -> None:
        require_finite(self, "motion.axis")
        for name in ("max_velocity", "max_acceleration"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"motion.axis.{name} must be > 0, got {getattr(self, name)}")

    @property
    def braking_s(self) -> float:
        """Time to brake from full speed to rest."""
        return self.max_velocity / self.max_acceleration


@dataclass(frozen=True, slots=True)
class MotionModel:
    """How long units take when the base really moves.

    A unit issued to a robot at rest starts moving ``dispatch_s`` later (the command path:
    client, motion API, the robot's controller loop), follows the fastest profile its axis
    limits allow, and, for a goal-pose controller, needs ``settle_s`` to settle into the
    tolerance once it stops. A robot that crosses a unit boundary at speed pays neither.

    At a handoff (the first unit of a newly released continuation) the controller also sits
    ``handoff_s`` idle before that unit starts: the client hands the new continuation through
    the motion-control API and the controller accepts it. It is waiting, not execution (the
    unit's ``t_issue`` is when it starts), and a continuous base whose reference was extended
    before the boundary (the next guard committed ahead) crosses it without paying it.
    """

    controller: Controller
    control_hz: float
    dispatch_s: float
    settle_s: float
    forward: AxisLimits
    turn: AxisLimits
    steps: StepSizes = field(default_factory=StepSizes)
    # Continuous motion: a forward run followed by a committed turn ends as it starts braking,
    # so the turn starts while the base brakes (a corner cut of at most the braking distance).
    blend_turns: bool = False
    # The dead time of a handoff: the controller idle between the end of one release and the
    # start of the next (motion-control API, the controller accepting the new goal).
    handoff_s: float = 0.0

    def __post_init__(self) -> None:
        require_finite(self, "motion")
        if not 0 < self.control_hz <= 1000:
            raise ConfigError(f"motion.control_hz must be in (0, 1000], got {self.control_hz}")
        for name in ("dispatch_s", "settle_s", "handoff_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"motion.{name} must be >= 0, got {getattr(self, name)}")

    def limits(self, kind: Kind) -> AxisLimits:
        return self.forward if kind is Kind.FORWARD else self.turn

    def magnitude(self, unit: ActionUnit) -> float:
        """Metres for a forward unit, radians for a turn, 0 for STOP."""
        if unit.kind is Kind.FORWARD:
            return unit.magnitude(self.steps)
        return math.radians(unit.magnitude(self.steps))

    @property
    def stop_settle_s(self) -> float:
        """Settling at a stop: a goal-pose tracker settles, a timed velocity command does not."""
        return self.settle_s if self.controller is Controller.GOAL_POSE else 0.0

    def discrete_s(self, unit: ActionUnit, speed_factor: float = 1.0) -> float:
        """A unit from rest to rest, as the native loop runs it; ``speed_factor`` (actuation
        noise) scales the velocity the run reaches, capped at 1: noise never takes a base
        past its limit."""
        if unit.is_stop:
            return 0.0
        axis = self.limits(unit.kind)
        move = rest_to_rest_s(self.magnitude(unit), axis.max_velocity * capped(speed_factor),
                              axis.max_acceleration)
        return self.dispatch_s + move + self.stop_settle_s

    def cruise_s(self, unit: ActionUnit) -> float:
        """A unit crossed at full speed: what it costs in the middle of a continuous run."""
        if unit.is_stop:
            return 0.0
        return self.magnitude(unit) / self.limits(unit.kind).max_velocity

    @property
    def corner_cut_m(self) -> float:
        """The most a blended corner cuts: the forward braking distance from full speed."""
        if not self.blend_turns:
            return 0.0
        return self.forward.max_velocity ** 2 / (2 * self.forward.max_acceleration)

    @property
    def braking_s(self) -> float:
        """The longest time either axis needs to brake to rest."""
        return max(self.forward.braking_s, self.turn.braking_s)
