"""Which navigator a world run drives with: the oracle (the default) or a learned checkpoint
(``learned:PATH``), and the learned one built once per process from its path."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from livevln.adapters.navigators.learned import FRAME_H, FRAME_W, LearnedNavigator
from livevln.core.errors import ConfigError
from livevln.eval.world_runner import WorldConfig

ORACLE = "oracle"
LEARNED = "learned"
NAVIGATORS = (ORACLE, f"{LEARNED}[:PATH]")


def parse_navigator(text: str) -> str:
    """``oracle`` or ``learned:PATH`` (a checkpoint that exists), as given; anything else is a
    one-line error."""
    name, _, path = text.partition(":")
    if text == ORACLE:
        return text
    if name != LEARNED:
        raise ConfigError(f"unknown navigator {text!r}; known: {', '.join(NAVIGATORS)}")
    if not path:
        raise ConfigError("--navigator learned needs a checkpoint: learned:PATH (this version "
                          "ships no weights; `python -m livevln.learn.train fit` writes one)")
    if not Path(path).is_file():
        raise ConfigError(f"--navigator {text}: no checkpoint at {path}")
    return text


def checkpoint(spec: str) -> Path | None:
    """The checkpoint of a ``learned:PATH`` spec; None for the oracle."""
    name, _, path = spec.partition(":")
    return Path(path) if name == LEARNED and path else None


def world_for(spec: str, world: WorldConfig) -> WorldConfig:
    """The world config a navigator needs: a learned one reads frames rendered at the size it
    was trained on; the oracle reads poses (the config as it is)."""
    if checkpoint(spec) is None:
        return world
    return replace(world, render=True, width=FRAME_W, height=FRAME_H)


_BUILT: dict[str, LearnedNavigator] = {}


def navigator_for(spec: str) -> LearnedNavigator | None:
    """The learned navigator of ``spec``, loaded once in this process (a worker's episodes
    share it; the driver resets it at each episode's start); None: the oracle."""
    path = checkpoint(spec)
    if path is None:
        return None
    if spec not in _BUILT:
        _BUILT[spec] = LearnedNavigator.from_checkpoint(path)
    return _BUILT[spec]
