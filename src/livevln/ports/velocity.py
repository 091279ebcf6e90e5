"""The VelocityRobot port: stream (v, omega) commands, read odometry, rest when commands stop."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from livevln.core.errors import ConfigError
from livevln.core.validation import require_finite


@dataclass(frozen=True, slots=True)
class Odometry:
    """The base's state on its own clock.

    ``t`` in seconds of the robot's clock, ``x``, ``y`` in metres, ``yaw`` in radians (positive
    = left, counter-clockwise), ``v`` the forward speed in m/s, ``omega`` the yaw rate in rad/s.
    """

    t: float
    x: float
    y: float
    yaw: float
    v: float
    omega: float


@dataclass(frozen=True, slots=True)
class VelocityLimits:
    """What the base can do: speeds (m/s, rad/s) and accelerations (m/s^2, rad/s^2).

    ``estop_accel`` and ``estop_alpha`` are the decelerations of a watchdog stop (the base's
    emergency stop, harder than its driving limits): the defaults bring the default top speeds
    to rest in 0.05 s, half a 10 Hz control period. Commanded stops use the driving limits.
    """

    max_v: float = 0.5
    max_omega: float = 1.2
    max_accel: float = 2.5
    max_alpha: float = 3.2
    estop_accel: float = 10.0
    estop_alpha: float = 24.0

    def __post_init__(self) -> None:
        require_finite(self, "velocity")
        for name in ("max_v", "max_omega", "max_accel", "max_alpha"):
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"velocity.{name} must be > 0, got {value}")
        for estop, drive in (("estop_accel", "max_accel"), ("estop_alpha", "max_alpha")):
            if getattr(self, estop) < getattr(self, drive):
                raise ConfigError(f"velocity.{estop} must be >= velocity.{drive} (an emergency "
                                  f"stop brakes at least as hard as driving), got "
                                  f"{getattr(self, estop)} < {getattr(self, drive)}")


@runtime_checkable
class VelocityRobot(Protocol):
    """A base driven by streamed velocity commands (ROS 2 ``cmd_vel``, Unitree sport ``Move``).

    Threads: every call may come from any thread (a planner, a controller loop, a watchdog or
    an interrupt handler), concurrently with the others and with the robot's own control loop,
    so implementations are thread-safe. ``command``, ``stop`` and ``odometry`` return within one
    control period; ``sense`` returns the latest frame (an adapter that has to capture one says
    how long that takes). ``reset`` may block until the base is in its start state.

    Safety: a base comes to rest by itself when commands go stale: if no ``command`` arrives
    for ``cmd_timeout_s`` the commanded velocity becomes zero and the base brakes to rest
    (ROS convention: ``cmd_vel_timeout`` 0.5 s; the simulated base brakes at its emergency
    deceleration, ``VelocityLimits.estop_accel``). A controller therefore re-sends its
    command faster than that, typically at 10 Hz or more.
    """

    @property
    def cmd_timeout_s(self) -> float:
        """Seconds without a command after which the base brings itself to rest."""
        ...

    def reset(self) -> None:
        """Back to the start state, at rest, with no command in force."""
        ...

    def command(self, v: float, omega: float) -> None:
        """Command forward speed ``v`` (m/s) and yaw rate ``omega`` (rad/s); non-blocking.

        The latest command wins. Values outside the limits are clipped; a non-finite value
        raises ``ValueError`` and the base stops (as ``stop``).
        """
        ...

    def odometry(self) -> Odometry:
        """The latest measured state, stamped with the robot's clock."""
        ...

    def stop(self) -> None:
        """Command zero velocity now; the base decelerates at its limits."""
        ...

    def sense(self) -> Any:
        """Return the current frame."""
        ...
