"""Training data for the learned navigator: a train split, the noiseless geodesic expert that labels
states, rolled-out episodes rendered small, and the .npz shards they are written to and read from.

A state is one rendered frame (RGB and quantized depth at ``FRAME_W`` x ``FRAME_H``), its
``bumped`` flag (the last primitive step before it hit something, as ``SimRobot`` reports it),
its place in its episode (for the history frames before it), the instruction, and the expert's
labels for
three conditionings: no prefix (skip mode), and a forced prefix of one and of two units (the
behaviour policy's own next units: the expert's in behaviour cloning, the learner's in DAgger),
each followed by the expert's ``horizon`` units from the pose that prefix leads to.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from livevln.adapters.navigators.learned import (
    PAD,
    planes,
    quantize_depth,
    unit_token,
    word_ids,
    words_of,
)
from livevln.adapters.navigators.oracle import OracleConfig, OracleNavigator
from livevln.core.units import ActionUnit, Kind
from livevln.core.variants import PRESETS
from livevln.ports.navigator import NavRequest, Observation
from livevln.world.episodes import SPLITS, Episode, generate_split
from livevln.world.navmesh import geodesic_field
from livevln.world.sim import Pose, World

TRAIN_SCENES = range(5000, 5700)
"""The train split's scene ids: generated like val_seen (0-19) and val_unseen (1000-1019), and
disjoint from both."""
assert all(set(TRAIN_SCENES).isdisjoint(s) for s in SPLITS.values())
BC_SCENES = TRAIN_SCENES[:400]
"""The scenes behaviour cloning rolls the expert out on; DAgger's rounds get fresh ones."""
DAGGER_ROUND_SCENES = 100


def dagger_scenes(round_: int) -> range:
    """The fresh train scenes of DAgger round ``round_`` (1, 2, 3): 100 each, after BC's."""
    first = len(BC_SCENES) + DAGGER_ROUND_SCENES * (round_ - 1)
    if round_ < 1 or first + DAGGER_ROUND_SCENES > len(TRAIN_SCENES):
        raise ValueError(f"DAgger round {round_} has no fresh train scenes (rounds 1 to "
                         f"{(len(TRAIN_SCENES) - len(BC_SCENES)) // DAGGER_ROUND_SCENES})")
    return TRAIN_SCENES[first:first + DAGGER_ROUND_SCENES]

PREFIXES = (0, 1, 2)  # forced-prefix lengths labelled at every state
HORIZON = PRESETS["navida"].horizon
WORDS = 48

NOISELESS = OracleConfig(pose_noise_m=0.0, yaw_noise_deg=0.0, goal_noise_m=0.0)


def train_episodes(scenes: Iterable[int] = TRAIN_SCENES, per_scene: int = 5) -> list[Episode]:
    """The train split's episodes (the same generator as the shipped val splits)."""
    return generate_split(list(scenes), per_scene=per_scene)


class Expert:
    """The world's oracle without noise (true pose, true goal): the geodesic planner labels
    what a navigator should answer from a pose, after a forced prefix."""

    def __init__(self, world: World, goal: tuple[float, float]) -> None:
        shortest = geodesic_field(world.grid, goal)
        clear = geodesic_field(world.grid, goal, keep_clear_m=0.35)
        self.oracle = OracleNavigator(world, shortest, PRESETS["navida"], NOISELESS, plan=clear)
        self.shortest = shortest

    def answer(self, pose: Pose, prefix: Sequence[ActionUnit] = (), bumped: bool = False
               ) -> tuple[ActionUnit, ...]:
        frame = {"pose": pose, "bumped": bumped}
        request = NavRequest(round=0, observation=Observation(0, 0.0, frame),
                             pending=tuple(prefix))
        return self.oracle.infer(request).units


# A behaviour policy: (state index in the episode, pose, rgb, depth, bumped) -> its next units.
Behaviour = Callable[[int, Pose, npt.NDArray[np.uint8], npt.NDArray[np.float32], bool],
                     tuple[ActionUnit, ...]]


@dataclass
class Rollout:
    """One episode's states, as arrays ready to be written."""

    episode_id: str
    instruction: str
    rgb: list[npt.NDArray[np.uint8]] = field(default_factory=list)
    depth: list[npt.NDArray[np.uint8]] = field(default_factory=list)
    prefix: list[npt.NDArray[np.int8]] = field(default_factory=list)  # [len(PREFIXES), 3]
    target: list[npt.NDArray[np.int8]] = field(default_factory=list)  # [len(PREFIXES), H]
    bumped: list[bool] = field(default_factory=list)
    stopped: bool = False
    success: bool = False
    steps: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: {"render": 0.0, "label": 0.0})


def _tokens(units: Sequence[ActionUnit], length: int) -> npt.NDArray[np.int8]:
    row = [unit_token(u) for u in units][:length]
    return np.array(row + [PAD] * (length - len(row)), dtype=np.int8)


RANDOM_UNITS = (ActionUnit(Kind.TURN_LEFT, 2), ActionUnit(Kind.TURN_RIGHT, 2),
                ActionUnit(Kind.FORWARD, 1), ActionUnit(Kind.TURN_LEFT, 1),
                ActionUnit(Kind.TURN_RIGHT, 1))


def execute(world: World, unit: ActionUnit) -> bool:
    """Run ``unit`` a primitive at a time; whether its last primitive hit something (what
    ``SimRobot`` reports as ``bumped`` in the next frame)."""
    bumped = False
    for prim in unit.primitives():
        before = world.collisions
        world.execute(prim)
        bumped = world.collisions > before
    return bumped


def roll_out(world: World, episode: Episode, behaviour: Behaviour | None, rng: random.Random,
             *, explore: float = 0.0, lunge: float = 0.0, beta: float = 0.0,
             max_units: int = 150, max_stall: int = 6) -> Rollout:
    """Run one episode, one unit per state, labelling every state with the expert.

    ``behaviour`` None follows the expert; otherwise the expert still acts with probability
    ``beta`` (DAgger's mixture; the behaviour sees every frame either way). With probability
    ``explore`` the unit executed is a random one instead (the expert's labels still say how to
    recover: DART-style noise); with probability ``lunge`` the next units are forward steps until
    one hits something (at most 8), so that states against walls, ``bumped`` set, get labels (the
    expert keeps clear of walls and never reaches them itself). At half the bumped states the
    forced prefixes are forward units instead of the behaviour's (a runtime that commits units
    sends a stalled robot's pending forward steps: the expert's continuation says to turn
    away). The episode ends after
    ``max_stall`` bumped states in a row: a learner pushing into a wall adds nothing more."""
    expert = Expert(world, episode.goal)
    world.place(episode.start)
    world.reseed(rng.randrange(1 << 30))
    out = Rollout(episode.episode_id, episode.instruction)
    bumped, stall, lunging = False, 0, 0
    for index in range(max_units):
        pose = world.pose
        t0 = time.perf_counter()
        rgb, depth = world.render(pose)
        assert depth is not None
        t1 = time.perf_counter()
        own = expert.answer(pose, bumped=bumped)
        t2 = time.perf_counter()
        plan = own if behaviour is None else behaviour(index, pose, rgb, depth, bumped)
        if behaviour is not None and rng.random() < beta:
            plan = own
        t3 = time.perf_counter()
        moving = [u for u in plan if not u.is_stop]
        if bumped and rng.random() < 0.5:
            # what LiveVLN sends from a stall: its own committed forward units, still pending
            moving = [ActionUnit(Kind.FORWARD, rng.randint(1, 3)) for _ in PREFIXES]
        prefixes, targets = [], []
        for k in PREFIXES:
            forced = tuple(moving[:k])
            prefixes.append(_tokens(forced, max(PREFIXES) + 1))
            targets.append(_tokens(own if not forced else expert.answer(pose, forced, bumped),
                                   HORIZON))
        t4 = time.perf_counter()
        out.seconds["render"] += t1 - t0
        out.seconds["label"] += (t2 - t1) + (t4 - t3)
        out.rgb.append(rgb)
        out.depth.append(quantize_depth(depth))
        out.prefix.append(np.stack(prefixes))
        out.target.append(np.stack(targets))
        out.bumped.append(bumped)
        stall = stall + 1 if bumped else 0
        if stall >= max_stall:
            break
        unit = plan[0] if plan else own[0]
        if lunging == 0 and rng.random() < lunge:
            lunging = 8
        if lunging:
            unit, lunging = ActionUnit(Kind.FORWARD), lunging - 1
        elif rng.random() < explore:
            unit = rng.choice(RANDOM_UNITS)
        if unit.is_stop:
            out.stopped = True
            break
        bumped = execute(world, unit)
        if bumped:
            lunging = 0
        out.steps += unit.steps
    out.success = out.stopped and expert.shortest(world.pose.x, world.pose.y) <= episode.goal_radius
    return out


# ---- shards --------------------------------------------------------------------------------------


def write_shard(path: Path, rollouts: Sequence[Rollout], vocab: Sequence[str]) -> int:
    """One .npz shard of whole episodes (a state's history is the states before it in its
    episode); returns the states written."""
    starts, index = [], 0
    for r in rollouts:
        starts.append(index)
        index += len(r.rgb)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        rgb=np.stack([f for r in rollouts for f in r.rgb]),
        depth=np.stack([f for r in rollouts for f in r.depth]),
        prefix=np.stack([p for r in rollouts for p in r.prefix]),
        target=np.stack([t for r in rollouts for t in r.target]),
        bumped=np.array([b for r in rollouts for b in r.bumped], dtype=np.bool_),
        episode=np.array([i for i, r in enumerate(rollouts) for _ in r.rgb], dtype=np.int32),
        step=np.array([j for r in rollouts for j in range(len(r.rgb))], dtype=np.int32),
        words=np.stack([word_ids(r.instruction, vocab, WORDS) for r in rollouts]),
        episode_id=np.array([r.episode_id for r in rollouts]),
    )
    return index


@dataclass
class Dataset:
    """Shards loaded for training: model-sized planes (uint8, as stored: a quarter of the
    memory of floats), each state's history indices, bumped flags, words and labels, all in
    memory."""

    frames: npt.NDArray[np.uint8]  # [N, 4, h, w]
    history: npt.NDArray[np.int64]  # [N, T]: indices into frames, oldest first, current last
    words: npt.NDArray[np.int64]  # [N, WORDS]
    bumped: npt.NDArray[np.float32]  # [N]: 1 where the last step before the state hit something
    prefix: npt.NDArray[np.int64]  # [N, len(PREFIXES), 3]
    target: npt.NDArray[np.int64]  # [N, len(PREFIXES), H]

    def __len__(self) -> int:
        return len(self.frames)


def pooled(path: Path, shard: Any, width: int, height: int) -> npt.NDArray[np.uint8]:
    """A shard's frames as model-sized uint8 planes, kept beside it (``NAME.WxH.npy``, newer
    than the shard) so that the next fit on the same data does not pool them again."""
    cache = path.with_name(f"{path.stem}.{width}x{height}.npy")
    if cache.exists() and cache.stat().st_mtime >= path.stat().st_mtime:
        kept: npt.NDArray[np.uint8] = np.load(cache)
        if kept.shape == (len(shard["step"]), 4, height, width):
            return kept
    rgb, depth = shard["rgb"], shard["depth"]
    out = np.stack([np.round(planes(rgb[i], depth[i], width, height) * 255).astype(np.uint8)
                    for i in range(len(rgb))])
    tmp = cache.with_name(cache.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.save(fh, out)
    tmp.replace(cache)
    return out


def read_shards(paths: Sequence[Path], width: int, height: int, history: int) -> Dataset:
    frames, hist, words, bumped, prefix, target = [], [], [], [], [], []
    base = 0
    for path in paths:
        with np.load(path) as z:
            step = z["step"]
            frames.append(pooled(path, z, width, height))
            bumped.append(z["bumped"].astype(np.float32))
            offsets = np.arange(history, -1, -1)  # T-1 .. 0 states back
            back = np.minimum(step[:, None], offsets[None, :])
            hist.append(base + np.arange(len(step))[:, None] - back)
            words.append(z["words"][z["episode"]])
            prefix.append(z["prefix"].astype(np.int64))
            target.append(z["target"].astype(np.int64))
            base += len(step)
    return Dataset(np.concatenate(frames), np.concatenate(hist), np.concatenate(words),
                   np.concatenate(bumped), np.concatenate(prefix), np.concatenate(target))


def vocabulary(episodes: Iterable[Episode]) -> list[str]:
    """The instruction words of ``episodes`` (0: pad, 1: unknown), sorted: the same episodes
    give the same ids."""
    words = sorted({w for ep in episodes for w in words_of(ep.instruction)})
    return ["<pad>", "<unk>", *words]


def measure(rollouts: Sequence[Rollout]) -> dict[str, Any]:
    states = sum(len(r.rgb) for r in rollouts)
    render = sum(r.seconds["render"] for r in rollouts)
    label = sum(r.seconds["label"] for r in rollouts)
    return {"episodes": len(rollouts), "states": states,
            "render_fps": states / render if render else math.inf,
            "label_per_s": states / label if label else math.inf,
            "expert_sr": sum(r.success for r in rollouts) / max(1, len(rollouts)),
            "bumped_states": sum(sum(r.bumped) for r in rollouts)}
