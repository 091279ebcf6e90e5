"""Command-line options the simulated bases' servers share (HTTP, DDS): timing, limits, trace."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from livevln.ports.velocity import VelocityLimits


def number(text: str, *, positive: bool = True) -> float:
    """An argparse type: a finite number, > 0 (or >= 0 when not ``positive``)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and (value > 0 if positive else value >= 0)):
        bound = "> 0" if positive else ">= 0"
        raise argparse.ArgumentTypeError(f"expected a finite number {bound}, got {text}")
    return value


def positive(text: str) -> float:
    return number(text)


def non_negative(text: str) -> float:
    return number(text, positive=False)


def add_base_options(parser: argparse.ArgumentParser) -> None:
    """--time-scale, --cmd-timeout, the base's limits and emergency decelerations, --trace."""
    defaults = VelocityLimits()
    parser.add_argument("--time-scale", type=positive, default=1.0, metavar="S",
                        help="wall seconds per robot second; below 1 runs faster than real "
                             "time (default: 1.0)")
    parser.add_argument("--cmd-timeout", type=positive, default=0.5, metavar="SECONDS",
                        help="robot seconds without a command after which the base brings "
                             "itself to rest (default: 0.5, the ROS cmd_vel_timeout)")
    for flag, field, unit, what in (
            ("--max-v", "max_v", "M_S", "top forward speed, m/s"),
            ("--max-omega", "max_omega", "RAD_S", "top yaw rate, rad/s"),
            ("--max-accel", "max_accel", "M_S2", "forward acceleration limit, m/s^2"),
            ("--max-alpha", "max_alpha", "RAD_S2", "yaw acceleration limit, rad/s^2"),
            ("--estop-accel", "estop_accel", "M_S2",
             "forward deceleration of a watchdog stop, m/s^2, at least --max-accel"),
            ("--estop-alpha", "estop_alpha", "RAD_S2",
             "yaw deceleration of a watchdog stop, rad/s^2, at least --max-alpha")):
        default = getattr(defaults, field)
        parser.add_argument(flag, type=positive, default=default, metavar=unit,
                            help=f"{what} (default: {default})")
    parser.add_argument("--trace", type=Path, default=None, metavar="PATH",
                        help="append the robot's state every 0.1 s of robot time to PATH "
                             "(JSON lines; see below)")


def limits_from(args: Any) -> VelocityLimits:
    """The limits ``add_base_options`` parsed (``ConfigError`` when they disagree)."""
    return VelocityLimits(args.max_v, args.max_omega, args.max_accel, args.max_alpha,
                          args.estop_accel, args.estop_alpha)
