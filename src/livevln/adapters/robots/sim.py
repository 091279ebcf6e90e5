"""The simulated robot: the MuJoCo world's agent behind the Robot port."""

from __future__ import annotations

from typing import Any

from livevln.core.units import ActionUnit
from livevln.ports.robot import InProgress
from livevln.world.episodes import Episode
from livevln.world.sim import World


class SimRobot:
    """Moves the world's agent; senses its pose (part-way through a unit if one is running)
    and, with ``render``, an RGB frame and metric depth."""

    def __init__(self, world: World, episode: Episode, render: bool = False) -> None:
        self.world = world
        self.episode = episode
        self.render = render
        self.trajectory: list[tuple[float, float]] = []
        self.halts = 0
        self.frames_rendered = 0
        self.bumped = False

    def reset(self) -> None:
        self.world.place(self.episode.start)
        self.trajectory = [(self.episode.start.x, self.episode.start.y)]
        self.halts = 0
        self.bumped = False

    def sense(self, in_progress: InProgress | None = None) -> dict[str, Any]:
        pose = self.world.pose
        if in_progress is not None:
            pose = self.world.planned(pose, in_progress.unit, in_progress.fraction)
        frame: dict[str, Any] = {"pose": pose, "bumped": self.bumped}
        if self.render:
            frame["rgb"], frame["depth"] = self.world.render(pose)
            self.frames_rendered += 1
        return frame

    def execute(self, unit: ActionUnit) -> None:
        for prim in unit.primitives():
            before = self.world.collisions
            self.world.execute(prim)
            self.bumped = self.world.collisions > before
            self.trajectory.append((self.world.pose.x, self.world.pose.y))

    def halt(self) -> None:
        self.halts += 1
