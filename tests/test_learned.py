"""The learned navigator: its tokens and frames, its data, and a tiny one trained in seconds that
beats a random policy."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from livevln.adapters.navigators.learned import (
    FIRST_UNIT,
    N_TOKENS,
    UNITS,
    planes,
    quantize_depth,
    token_unit,
    unit_token,
    word_ids,
)
from livevln.world.episodes import SPLITS


def test_unit_tokens_round_trip() -> None:
    assert [token_unit(unit_token(u)) for u in UNITS] == list(UNITS)
    assert sorted(unit_token(u) for u in UNITS) == list(range(FIRST_UNIT, N_TOKENS))


def test_frames_become_model_planes() -> None:
    rgb = np.full((96, 128, 3), 255, dtype=np.uint8)
    depth = np.full((96, 128), 5.0, dtype=np.float32)
    out = planes(rgb, quantize_depth(depth), 64, 48)
    assert out.shape == (4, 48, 64) and out.dtype == np.float32
    assert np.allclose(out[:3], 1.0) and np.allclose(out[3], 128 / 255)
    assert planes(rgb, quantize_depth(depth), 50, 30).shape == (4, 30, 50)  # not a multiple


def test_words_pad_and_mark_unknown() -> None:
    ids = word_ids("Enter the kitchen.", ["<pad>", "<unk>", "the", "kitchen", "."], length=6)
    assert ids.tolist() == [1, 2, 3, 4, 0, 0]


def test_train_split_is_disjoint_from_the_val_splits() -> None:
    from livevln.learn.data import TRAIN_SCENES

    for scenes in SPLITS.values():
        assert set(TRAIN_SCENES).isdisjoint(scenes)


def test_a_tiny_navigator_trains_in_seconds_and_beats_a_random_policy(tmp_path: Path) -> None:
    """Expert roll-outs on 2 train scenes, 150 steps of behaviour cloning: the held-out units
    agree with the expert far more often than chance, and in the world the policy gets closer
    to the goal than a random one does."""
    pytest.importorskip("torch")
    from livevln.adapters.navigators.learned import LearnedNavigator
    from livevln.learn.data import (
        FRAME_H,
        FRAME_W,
        TRAIN_SCENES,
        Expert,
        read_shards,
        roll_out,
        train_episodes,
        vocabulary,
        write_shard,
    )
    from livevln.learn.train import evaluate_loss, fit
    from livevln.world.sim import World

    episodes = train_episodes(TRAIN_SCENES[:2], per_scene=5)
    vocab = vocabulary(episodes)
    rng = random.Random(0)
    train, held = [], []
    for i, episode in enumerate(episodes):
        world = World.from_seed(episode.scene_seed, width=FRAME_W, height=FRAME_H)
        (held if i % 5 == 4 else train).append(roll_out(world, episode, None, rng, explore=0.1))
        world.close()
    write_shard(tmp_path / "train.npz", train, vocab)
    write_shard(tmp_path / "held.npz", held, vocab)
    data = read_shards([tmp_path / "train.npz"], 32, 24, 1)
    model, _ = fit(data, vocab, steps=150, batch=32, lr=3e-3, history=1, log_every=1000)
    held_out = evaluate_loss(model, read_shards([tmp_path / "held.npz"], 32, 24, 1))
    assert held_out["unit_acc"] > 0.3, held_out  # chance: 1 in 10 unit tokens

    def progress(act: str) -> float:
        """Mean fraction of the geodesic distance covered in 40 units, over the episodes."""
        navigator = LearnedNavigator(model, vocab, prefix=False)
        from livevln.ports.navigator import NavRequest, Observation

        covered = []
        pick = random.Random(1)
        for episode in episodes[:6]:
            world = World.from_seed(episode.scene_seed, width=FRAME_W, height=FRAME_H)
            world.place(episode.start)
            expert = Expert(world, episode.goal)
            start = expert.shortest(episode.start.x, episode.start.y)
            navigator.reset()
            for index in range(40):
                if act == "learned":
                    rgb, depth = world.render()
                    request = NavRequest(index, Observation(index, 0.0, {"rgb": rgb,
                                                                         "depth": depth}),
                                         instruction=episode.instruction)
                    units = navigator.infer(request).units
                    unit = units[0] if units else UNITS[0]
                else:
                    unit = pick.choice(UNITS[:-1])
                if unit.is_stop:
                    break
                world.execute(unit)
            covered.append(1 - expert.shortest(world.pose.x, world.pose.y) / start)
            world.close()
        return sum(covered) / len(covered)

    learned, randomly = progress("learned"), progress("random")
    assert learned > randomly + 0.1, (learned, randomly)
