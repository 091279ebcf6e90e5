"""Shared test helpers: build a runtime of a variant with StreamVLN-like unit durations."""

from __future__ import annotations

from typing import Any

from livevln.core import Runtime, make_config
from livevln.core.config import DurationPrior

STREAM_PRIOR = DurationPrior(forward_per_step_s=1.14, turn_per_step_s=1.14)


def runtime(name: str = "livevln", preset: str = "streamvln", **overrides: Any) -> Runtime:
    return Runtime(make_config(name, preset, STREAM_PRIOR, **overrides))


def kinds(commands: list[Any]) -> list[str]:
    return [type(c).__name__ for c in commands]
