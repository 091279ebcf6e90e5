"""A world episode's timed poses and camera frames, rebuilt after the fact by replaying its
units in the world it ran in (same scene, same actuation noise stream), checked against the
trajectory the run kept."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from livevln.core.units import ActionUnit, Kind
from livevln.deploy.timeline import Tape, timed_points
from livevln.eval.world_runner import episode_seed
from livevln.world.episodes import Episode, load_episodes
from livevln.world.sim import Noise, Pose, World, wrap

TOLERANCE_M = 0.002
"""How far a replayed point may lie from the kept one (the bench document rounds to 1 mm)."""


@dataclass(frozen=True, slots=True)
class Replayed:
    poses: list[tuple[float, float, float, float]]  # (t, x, y, yaw) at every primitive step
    world: World


def find_episode(split: str, episode_id: str, index: int) -> Episode:
    """The episode ``episode_id`` of ``split`` (the ``index``-th, as bench and run number
    them)."""
    episodes = load_episodes(split)
    if index < len(episodes) and episodes[index].episode_id == episode_id:
        return episodes[index]
    for episode in episodes:
        if episode.episode_id == episode_id:
            return episode
    raise LookupError(f"episode {episode_id} is not in {split}")


def replay(config: dict[str, Any], entry: dict[str, Any], units: list[dict[str, Any]]
           ) -> Replayed | None:
    """Replay a bench document's episode (``config``: the document's, ``entry``: the
    episode's): the pose after every primitive step, timed by its unit. None when the episode
    cannot be replayed (a velocity base, whose path comes from its physics) or the replay
    strays from the kept trajectory (then it is not the same episode)."""
    if config.get("base", "units") != "units" or config.get("robot", "sim") != "sim":
        return None
    try:
        episode = find_episode(str(config.get("split", "val_unseen")), entry["episode_id"],
                               int(entry["episode"]))
    except LookupError:
        return None
    world_config = config.get("world", {})
    noise = Noise(**world_config.get("actuation", {}))
    world = World.from_seed(episode.scene_seed, width=int(world_config.get("width", 640)),
                            height=int(world_config.get("height", 480)), noise=noise)
    poses = replay_poses(world, episode, episode_seed(int(config.get("seed", 0)),
                                                      int(entry["episode"])),
                         units, entry.get("trajectory", []))
    if poses is None:
        world.close()
        return None
    return Replayed(poses, world)


def replay_poses(world: World, episode: Episode, noise_seed: int, units: list[dict[str, Any]],
                 kept: list[Any]) -> list[tuple[float, float, float, float]] | None:
    """The episode's units replayed in ``world`` (its scene) from the start, on the
    actuation noise stream ``noise_seed``: (t, x, y, yaw) after every primitive step, or None
    when a point strays from the ``kept`` trajectory's."""
    world.reseed(noise_seed)
    world.place(episode.start)
    points = [world.pose]
    for u in units:
        if u["kind"] == Kind.STOP.value:  # the episode ends there: nothing moves
            continue
        for prim in ActionUnit(Kind(u["kind"]), int(u["steps"])).primitives():
            world.execute(prim)
            points.append(world.pose)
    times = timed_points(units, points)
    if not times or len(kept) != len(points) or any(
            math.hypot(p.x - k[0], p.y - k[1]) > TOLERANCE_M for p, k in zip(points, kept,
                                                                               strict=True)):
        return None
    return [(t, points[i].x, points[i].y, points[i].yaw) for t, i in times]


def pose_at(poses: list[tuple[float, float, float, float]], t: float) -> Pose:
    """The pose at ``t``, between the two timed poses around it (the last one after)."""
    before = poses[0]
    for after in poses:
        if after[0] >= t:
            span = after[0] - before[0]
            f = 0.0 if span <= 0 else (t - before[0]) / span
            yaw = before[3] + f * wrap(after[3] - before[3])
            return Pose(before[1] + f * (after[1] - before[1]),
                        before[2] + f * (after[2] - before[2]), wrap(yaw))
        before = after
    return Pose(before[1], before[2], before[3])


def add_world(tape: Tape, config: dict[str, Any], entry: dict[str, Any], frames: bool
              ) -> bool:
    """The replayed poses (and, with ``frames``, the camera frame each round sensed, rendered
    where the robot was) into ``tape``; False when the episode cannot be replayed."""
    replayed = replay(config, entry, tape.units)
    if replayed is None:
        return False
    tape.poses = replayed.poses
    tape.path = [(x, y, yaw) for _, x, y, yaw in replayed.poses]
    try:
        if frames:
            from livevln.adapters.transport.codec import jpeg_encode

            for r in tape.rounds:
                t = r.get("t_sense")
                if t is None:
                    continue
                rgb, _ = replayed.world.render(pose_at(replayed.poses, float(t)), depth=False)
                tape.frames.append((float(t), jpeg_encode(rgb)))
    finally:
        replayed.world.close()
    return True
