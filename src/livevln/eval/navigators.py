"""Which navigator a world run drives with: the oracle (the default) or a learned checkpoint
(``learned:PATH``; ``learned-skip:PATH`` runs it in skip mode, no forced prefix), and the
learned one built once per process from its path."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from livevln.adapters.navigators.learned import FRAME_H, FRAME_W, LearnedNavigator
from livevln.core.errors import ConfigError
from livevln.eval.world_runner import WorldConfig

ORACLE = "oracle"
LEARNED = "learned"
LEARNED_SKIP = "learned-skip"  # the same network, told no prefix: the runtime's skip mode
NAVIGATORS = (ORACLE, f"{LEARNED}:PATH", f"{LEARNED_SKIP}:PATH")


def parse_navigator(text: str) -> str:
    """``oracle``, ``learned:PATH`` or ``learned-skip:PATH`` (a checkpoint that exists), as
    given; anything else is a one-line error."""
    name, _, path = text.partition(":")
    if text == ORACLE:
        return text
    if name not in (LEARNED, LEARNED_SKIP):
        raise ConfigError(f"unknown navigator {text!r}; known: {', '.join(NAVIGATORS)}")
    if not path:
        raise ConfigError(f"--navigator {name} needs a checkpoint: {name}:PATH (this version "
                          "ships no weights; `python -m livevln.learn.train fit` writes one)")
    if not Path(path).is_file():
        raise ConfigError(f"--navigator {text}: no checkpoint at {path}")
    return text


def checkpoint(spec: str) -> Path | None:
    """The checkpoint of a ``learned:PATH`` or ``learned-skip:PATH`` spec; None for the
    oracle."""
    name, _, path = spec.partition(":")
    return Path(path) if name in (LEARNED, LEARNED_SKIP) and path else None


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
        skip = spec.partition(":")[0] == LEARNED_SKIP
        _BUILT[spec] = LearnedNavigator.from_checkpoint(path, prefix=not skip)
    return _BUILT[spec]
