"""Behaviour cloning and DAgger for the learned navigator, and its evaluation on the world bench's
episodes; ``python -m livevln.learn.train {data,fit,dagger,eval}`` (one thread: the machine is
shared).

Every sample is one state under one of its labelled conditionings, drawn at random: no prefix
(skip mode), or a forced prefix of one or two units followed by the expert's continuation, so
that forced decoding at run time is in distribution. The loss is cross-entropy on the target
units only (the prefix is fed, never scored).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from livevln.adapters.navigators.learned import BOS, FRAME_H, FRAME_W, PAD, LearnedNavigator
from livevln.core.units import ActionUnit
from livevln.learn.data import (
    BC_SCENES,
    PREFIXES,
    Dataset,
    Rollout,
    dagger_scenes,
    measure,
    read_shards,
    roll_out,
    train_episodes,
    vocabulary,
    write_shard,
)
from livevln.ports.navigator import NavRequest, Observation
from livevln.world.episodes import Episode, load_episodes
from livevln.world.sim import Pose, World


def collect(episodes: Sequence[Episode], out: Path, name: str, vocab: Sequence[str], *,
            seed: int = 0, explore: float = 0.1, lunge: float = 0.0,
            navigator: LearnedNavigator | None = None,
            beta: float = 0.0, shard_episodes: int = 100) -> dict[str, Any]:
    """Roll ``episodes`` out (the expert, or ``navigator`` mixed with the expert by ``beta``),
    label every state and write shards ``out/name-NNN.npz``."""
    rng = random.Random(f"collect:{name}:{seed}")
    rollouts: list[Rollout] = []
    batch: list[Rollout] = []
    shard = 0
    world: World | None = None
    started = time.perf_counter()
    for episode in episodes:
        if world is None or world.scene.seed != episode.scene_seed:
            if world is not None:
                world.close()
            world = World.from_seed(episode.scene_seed, width=FRAME_W, height=FRAME_H)
        behaviour = None if navigator is None else _behaviour(navigator, episode)
        rollout = roll_out(world, episode, behaviour, rng, explore=explore, lunge=lunge,
                           beta=beta)
        rollouts.append(rollout)
        batch.append(rollout)
        if len(batch) == shard_episodes:
            write_shard(out / f"{name}-{shard:03d}.npz", batch, vocab)
            batch, shard = [], shard + 1
    if batch:
        write_shard(out / f"{name}-{shard:03d}.npz", batch, vocab)
    if world is not None:
        world.close()
    stats = measure(rollouts)
    stats["wall_s"] = time.perf_counter() - started
    return stats


def _behaviour(navigator: LearnedNavigator, episode: Episode) -> Any:
    """The learner as a behaviour policy: skip mode, one frame per state."""
    navigator.reset()

    def act(index: int, pose: Pose, rgb: Any, depth: Any, bumped: bool
            ) -> tuple[ActionUnit, ...]:
        frame = {"rgb": rgb, "depth": depth, "bumped": bumped}
        request = NavRequest(index, Observation(index, float(index), frame),
                             instruction=episode.instruction)
        reply = navigator.infer(request)
        return reply.units

    return act


def batch_tensors(data: Dataset, rows: npt.NDArray[np.int64], rng: np.random.Generator,
                  skip_only: bool = False) -> tuple[Any, Any, Any, Any, Any]:
    """frames [B, T, 4, h, w] (0..1), words, bumped, decoder inputs and targets (PAD where
    not scored)."""
    import torch

    k = np.zeros(len(rows), dtype=np.int64) if skip_only else rng.integers(
        0, len(PREFIXES), len(rows))
    width = 1 + max(PREFIXES) + data.target.shape[2]
    inputs = np.full((len(rows), width), PAD, dtype=np.int64)
    labels = np.full((len(rows), width), PAD, dtype=np.int64)
    for i, (row, kk) in enumerate(zip(rows, k, strict=True)):
        prefix = [t for t in data.prefix[row, kk] if t != PAD]
        target = [t for t in data.target[row, kk] if t != PAD]
        seq = [BOS, *prefix, *target]
        inputs[i, :len(seq) - 1] = seq[:-1]
        start = len(prefix)  # logits at position j predict seq[j + 1]
        labels[i, start:start + len(target)] = target
    frames = torch.from_numpy(data.frames[data.history[rows]]).float().div_(255.0)
    return (frames, torch.from_numpy(data.words[rows]), torch.from_numpy(data.bumped[rows]),
            torch.from_numpy(inputs), torch.from_numpy(labels))


def fit(data: Dataset, vocab: Sequence[str], *, steps: int, batch: int = 64, lr: float = 2e-3,
        seed: int = 0, model: Any = None, history: int = 3, log_every: int = 100,
        time_limit_s: float | None = None) -> tuple[Any, dict[str, Any]]:
    """Train (or go on training ``model``) for ``steps`` batches, or until ``time_limit_s`` has
    passed, whichever comes first; returns it and its log. The learning rate follows one
    cycle (30% warm-up, cosine down to 1/100) over whichever of the two budgets is further
    along, so that a run cut by its time limit (a busy machine) still ends annealed."""
    import torch

    from livevln.adapters.navigators.learned_model import PolicyConfig, build

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if model is None:
        h, w = data.frames.shape[2:]
        model = build(PolicyConfig(width=w, height=h, history=history, vocab=len(vocab)))
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=PAD)
    model.train()
    log: list[dict[str, float]] = []
    started = time.perf_counter()
    running, correct, scored, taken = 0.0, 0, 0, 0
    for step in range(steps):
        spent = time.perf_counter() - started
        done = max(step / steps, spent / time_limit_s if time_limit_s else 0.0)
        if done >= 1.0:
            break
        for group in optimiser.param_groups:
            group["lr"] = one_cycle(lr, done)
        rows = rng.integers(0, len(data), batch)
        frames, words, bumped, inputs, labels = batch_tensors(data, rows, rng)
        logits = model(frames, words, bumped, inputs)
        loss = loss_fn(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        running += float(loss.detach())
        mask = labels != PAD
        correct += int((logits.argmax(-1)[mask] == labels[mask]).sum())
        scored += int(mask.sum())
        taken += 1
        if taken % log_every == 0:
            _log(log, taken, running / log_every, correct / scored, started)
            running, correct, scored = 0.0, 0, 0
    if scored:
        _log(log, taken, running / (taken % log_every), correct / scored, started)
    model.eval()
    return model, {"log": log, "wall_s": time.perf_counter() - started, "steps": taken}


def _log(log: list[dict[str, float]], step: int, loss: float, acc: float, started: float
         ) -> None:
    log.append({"step": step, "loss": loss, "unit_acc": acc,
                "wall_s": time.perf_counter() - started})
    print(json.dumps(log[-1]), flush=True)


def one_cycle(peak: float, done: float) -> float:
    """The learning rate at fraction ``done`` of training: linear warm-up from peak/25 over
    the first 30%, then cosine down to peak/100."""
    if done < 0.3:
        return peak / 25 + (peak - peak / 25) * done / 0.3
    return peak / 100 + (peak - peak / 100) * 0.5 * (1 + math.cos(math.pi * (done - 0.3) / 0.7))


def evaluate_loss(model: Any, data: Dataset, batch: int = 256, seed: int = 1) -> dict[str, float]:
    """Held-out loss and unit accuracy, over every conditioning drawn at random."""
    import torch

    rng = np.random.default_rng(seed)
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=PAD, reduction="sum")
    total, correct, scored = 0.0, 0, 0
    with torch.no_grad():
        for start in range(0, len(data), batch):
            rows = np.arange(start, min(len(data), start + batch))
            frames, words, bumped, inputs, labels = batch_tensors(data, rows, rng)
            logits = model(frames, words, bumped, inputs)
            total += float(loss_fn(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1)))
            mask = labels != PAD
            correct += int((logits.argmax(-1)[mask] == labels[mask]).sum())
            scored += int(mask.sum())
    return {"loss": total / max(1, scored), "unit_acc": correct / max(1, scored)}


def success_rate(navigator: LearnedNavigator, episodes: Sequence[Episode],
                 runtime: str = "blocking", profile_name: str = "navida-g1", seed: int = 0
                 ) -> dict[str, Any]:
    """The world bench's episode runner with the learned navigator in the oracle's place."""
    from livevln.adapters.timemodel import load_profile
    from livevln.eval.world_runner import WorldCache, WorldConfig, run_world_episode

    profile = load_profile(profile_name)
    cache = WorldCache(WorldConfig(render=True, width=FRAME_W, height=FRAME_H))
    rows = []
    started = time.perf_counter()
    try:
        for index, episode in enumerate(episodes):
            entry = run_world_episode(runtime, profile, episode, index, seed, cache,
                                      navigator=navigator)
            m = entry["metrics"]
            rows.append({"episode_id": episode.episode_id, "outcome": entry["outcome"],
                         **{k: round(float(m[k]), 3) for k in ("sr", "spl", "ne", "os")},
                         "collisions": m["collisions"]})
    finally:
        cache.close()
    mean = {k: sum(r[k] for r in rows) / len(rows) for k in ("sr", "spl", "ne", "os",
                                                           "collisions")}
    return {"runtime": runtime, "episodes": len(rows), "mean": mean, "rows": rows,
            "wall_s": time.perf_counter() - started}


# ---- command line ---------------------------------------------------------------------------


def _shards(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.npz"))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m livevln.learn.train")
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("data", help="expert roll-outs on the train split, as shards")
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--scenes", type=int, default=100, help="the first N train scenes")
    d.add_argument("--per-scene", type=int, default=5)
    d.add_argument("--explore", type=float, default=0.1,
                   help="chance that a unit is a random one (DART-style noise)")
    d.add_argument("--lunge", type=float, default=0.03,
                   help="chance of driving forward until something is hit (wall states)")
    f = sub.add_parser("fit", help="behaviour cloning on every shard of --data")
    f.add_argument("--data", type=Path, required=True)
    f.add_argument("--out", type=Path, required=True, help="checkpoint (.pt)")
    f.add_argument("--steps", type=int, default=2000)
    f.add_argument("--batch", type=int, default=64)
    f.add_argument("--lr", type=float, default=2e-3)
    f.add_argument("--init", type=Path, help="go on from this checkpoint")
    f.add_argument("--minutes", type=float, default=None,
                   help="stop after this many minutes of training if --steps are not done "
                        "(the learning-rate cycle follows whichever is further along)")
    g = sub.add_parser("dagger", help="one DAgger round: roll the checkpoint out, label, add")
    g.add_argument("--data", type=Path, required=True)
    g.add_argument("--model", type=Path, required=True)
    g.add_argument("--round", type=int, required=True)
    g.add_argument("--scenes", type=int, default=60)
    g.add_argument("--per-scene", type=int, default=5)
    g.add_argument("--beta", type=float, default=0.3)
    g.add_argument("--lunge", type=float, default=0.03,
                   help="chance of driving forward until something is hit (wall states)")
    e = sub.add_parser("eval", help="SR on the world bench's episodes")
    e.add_argument("--model", type=Path, required=True)
    e.add_argument("--split", default="val_unseen")
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--runtime", default="blocking")
    e.add_argument("--skip", action="store_true", help="skip mode (no forced prefix)")
    args = parser.parse_args(argv)

    import torch

    from livevln.adapters.navigators import learned_model

    torch.set_num_threads(1)
    if args.command == "data":
        episodes = train_episodes(BC_SCENES[:args.scenes], args.per_scene)
        vocab = vocabulary(episodes)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "vocab.json").write_text(json.dumps(vocab))
        stats = collect(episodes, args.out, "bc", vocab, explore=args.explore,
                        lunge=args.lunge)
        print(json.dumps(stats))
    elif args.command == "fit":
        vocab = json.loads((args.data / "vocab.json").read_text())
        t0 = time.perf_counter()
        paths = _shards(args.data)
        held = [p for p in paths if p.name.endswith("-000.npz") and p.name.startswith("bc")]
        train = [p for p in paths if p not in held] or held
        data = read_shards(train, 64, 48, 3)
        val = read_shards(held, 64, 48, 3)
        print(json.dumps({"states": len(data), "held_out": len(val),
                          "load_s": time.perf_counter() - t0}), flush=True)
        init = learned_model.load(args.init)[0] if args.init else None
        model, info = fit(data, vocab, steps=args.steps, batch=args.batch, lr=args.lr,
                          model=init, time_limit_s=None if args.minutes is None
                          else 60 * args.minutes)
        info["held_out"] = evaluate_loss(model, val)
        info["states"] = len(data)
        print(json.dumps({"held_out": info["held_out"], "wall_s": info["wall_s"]}))
        learned_model.save(model, args.out, vocab, {"states": len(data), "steps": info["steps"],
                                                    "held_out": info["held_out"],
                                                    "train_s": info["wall_s"]})
    elif args.command == "dagger":
        vocab = json.loads((args.data / "vocab.json").read_text())
        navigator = LearnedNavigator.from_checkpoint(args.model, prefix=False)
        episodes = train_episodes(dagger_scenes(args.round)[:args.scenes], args.per_scene)
        stats = collect(episodes, args.data, f"dagger{args.round}", vocab, explore=0.0,
                        lunge=args.lunge, navigator=navigator, beta=args.beta)
        print(json.dumps(stats))
    elif args.command == "eval":
        navigator = LearnedNavigator.from_checkpoint(args.model, prefix=not args.skip)
        every = load_episodes(args.split)
        episodes = every[::max(1, len(every) // args.episodes)][:args.episodes]  # many scenes
        result = success_rate(navigator, episodes, runtime=args.runtime)
        print(json.dumps({k: v for k, v in result.items() if k != "rows"}))
        for row in result["rows"]:
            print(json.dumps(row))


if __name__ == "__main__":
    main()
