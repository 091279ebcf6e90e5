"""The learned navigator: its tokens and frames, its data, and a tiny one trained in seconds that
beats a random policy."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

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


def test_lunges_reach_walls_and_the_expert_labels_them_without_pushing_on() -> None:
    """The expert keeps clear of walls; lunges drive into them, the next frame says ``bumped``,
    and the expert's label there is never another forward step (nor with a forced prefix
    into the wall)."""
    from livevln.adapters.navigators.learned import FRAME_H, FRAME_W, PAD
    from livevln.core.units import Kind
    from livevln.learn.data import TRAIN_SCENES, roll_out, train_episodes
    from livevln.world.sim import World

    episodes = train_episodes(TRAIN_SCENES[:1], per_scene=3)
    world = World.from_seed(episodes[0].scene_seed, width=FRAME_W, height=FRAME_H)
    rng = random.Random(3)
    try:
        plain = [roll_out(world, ep, None, rng) for ep in episodes]
        lunged = [roll_out(world, ep, None, rng, lunge=0.2) for ep in episodes]
    finally:
        world.close()
    assert sum(sum(r.bumped) for r in plain) == 0
    assert sum(sum(r.bumped) for r in lunged) > 0
    for r in lunged:
        for bumped, target in zip(r.bumped, r.target, strict=True):
            if bumped and target[0, 0] != PAD:
                assert token_unit(int(target[0, 0])).kind is not Kind.FORWARD


def test_a_tiny_navigator_trains_in_seconds_and_beats_a_random_policy(tmp_path: Path) -> None:
    """Expert roll-outs on 2 train scenes, 200 steps of behaviour cloning; then, on the states
    of episodes it was not trained on, its units (each predicted after the expert's previous
    ones, under every conditioning) agree with the expert's far more often than a random
    policy's do (1 in 10 unit tokens) and more often than the best constant answer does (the
    train labels' most common unit), so it reads its frames. How far it gets in the world is
    the bench's to measure, at full size."""
    pytest.importorskip("torch")
    from livevln.adapters.navigators.learned import FRAME_H, FRAME_W, N_TOKENS, PAD
    from livevln.learn.data import (
        TRAIN_SCENES,
        read_shards,
        roll_out,
        train_episodes,
        vocabulary,
        write_shard,
    )
    from livevln.learn.train import evaluate_loss, fit
    from livevln.world.sim import World

    per_scene = 6
    episodes = train_episodes(TRAIN_SCENES[:2], per_scene=per_scene)
    seen = [ep for i, ep in enumerate(episodes) if i % per_scene < 4]
    unseen = [ep for i, ep in enumerate(episodes) if i % per_scene >= 4]
    vocab = vocabulary(seen)
    worlds = {ep.scene_seed: World.from_seed(ep.scene_seed, width=FRAME_W, height=FRAME_H)
              for ep in episodes}
    try:
        rng = random.Random(0)
        train = [roll_out(worlds[ep.scene_seed], ep, None, rng, explore=0.1) for ep in seen]
        held = [roll_out(worlds[ep.scene_seed], ep, None, rng) for ep in unseen]
    finally:
        for world in worlds.values():
            world.close()
    write_shard(tmp_path / "train.npz", train, vocab)
    write_shard(tmp_path / "held.npz", held, vocab)
    data = read_shards([tmp_path / "train.npz"], 32, 24, 1)
    held_data = read_shards([tmp_path / "held.npz"], 32, 24, 1)
    model, _ = fit(data, vocab, steps=200, batch=32, lr=3e-3, history=1, log_every=1000)
    held_out = evaluate_loss(model, held_data)

    counts = np.bincount(data.target[data.target != PAD], minlength=N_TOKENS)
    labels = held_data.target[held_data.target != PAD]
    constant = float((labels == counts.argmax()).mean())
    assert held_out["unit_acc"] > 0.3, held_out  # random: 0.1
    assert held_out["unit_acc"] > constant + 0.05, (held_out, constant)


# ---- the bench drives with a learned checkpoint --------------------------------------------------


def _untrained_checkpoint(path: Path) -> Path:
    """A checkpoint of a network as built (seeded weights, never trained): what the bench's
    wiring needs, at no training cost."""
    import torch

    from livevln.adapters.navigators.learned_model import PolicyConfig, build, save
    from livevln.learn.data import TRAIN_SCENES, train_episodes, vocabulary

    torch.manual_seed(0)
    vocab = vocabulary(train_episodes(TRAIN_SCENES[:1], per_scene=2))
    save(build(PolicyConfig(vocab=len(vocab))), path, vocab, {})
    return path


def test_the_bench_runs_a_learned_checkpoint_in_each_worker(tmp_path: Path) -> None:
    """``navigator="learned:PATH"``: each worker loads the checkpoint and drives from rendered
    frames; the units differ from the oracle's, the run is the same with one worker or two,
    and the document says which navigator drove."""
    pytest.importorskip("torch")
    from livevln.eval.bench import BenchConfig, run_bench

    spec = f"learned:{_untrained_checkpoint(tmp_path / 'net.pt')}"

    def units(config: BenchConfig) -> tuple[list[list[list[Any]]], dict[str, Any]]:
        docs, _ = run_bench(config)
        doc = docs["navida-g1"]
        episodes = list(doc["runtimes"]["blocking"]["episodes"])
        return [[u[3:] for u in ep["units"]] for ep in episodes], doc["config"]

    base = {"runtimes": ("blocking",), "profiles": ("navida-g1",), "episodes": 2}
    one, settings = units(BenchConfig(**base, navigator=spec))
    two, _ = units(BenchConfig(**base, navigator=spec, workers=2))
    oracle, plain = units(BenchConfig(**base))
    assert one == two
    assert one != oracle
    assert settings["navigator"] == spec and settings["world"]["render"] is True
    assert (settings["world"]["width"], settings["world"]["height"]) == (128, 96)
    assert plain["navigator"] == "oracle" and plain["world"]["render"] is False


@pytest.mark.parametrize(("given", "says"), [
    ("learned", "needs a checkpoint: learned:PATH"),
    ("learned-skip", "needs a checkpoint: learned-skip:PATH"),
    ("learned:/nonexistent/net.pt", "no checkpoint at /nonexistent/net.pt"),
    ("planner", "unknown navigator 'planner'"),
])
def test_bench_refuses_a_bad_navigator_in_one_line(
        given: str, says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from livevln.cli.main import main

    with pytest.raises(SystemExit) as exit_:
        main(["bench", "--navigator", given, "--out", str(tmp_path / "o")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_learned_skip_is_the_same_checkpoint_told_no_prefix(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from livevln.eval.navigators import navigator_for
    from livevln.ports.navigator import supports_prefix

    path = _untrained_checkpoint(tmp_path / "net.pt")
    forced, skip = navigator_for(f"learned:{path}"), navigator_for(f"learned-skip:{path}")
    assert supports_prefix(forced) and not supports_prefix(skip)
    assert navigator_for(f"learned:{path}") is forced  # loaded once per process
    assert navigator_for("oracle") is None


def test_a_file_that_is_not_a_checkpoint_is_a_one_line_error(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from livevln.core.errors import ConfigError
    from livevln.eval.navigators import navigator_for

    bad = tmp_path / "net.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a learned navigator checkpoint"):
        navigator_for(f"learned:{bad}")
