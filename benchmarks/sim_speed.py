"""Simulator speed on this machine: primitive steps per second with and without rendering."""

from __future__ import annotations

import argparse
import random
import time

import livevln.world  # noqa: F401  (headless GL before mujoco loads)
from livevln.core.units import FORWARD, LEFT, RIGHT
from livevln.world.episodes import load_episodes
from livevln.world.navmesh import geodesic_field
from livevln.world.scene import generate_scene
from livevln.world.sim import World


def steps_per_second(world: World, n: int, render: str) -> float:
    rng = random.Random(0)
    world.place(load_episodes("val_unseen")[0].start)
    started = time.perf_counter()
    for _ in range(n):
        world.execute(rng.choice((FORWARD, FORWARD, LEFT, RIGHT)))
        if render != "none":
            world.render(depth=render == "rgbd")
    return n / (time.perf_counter() - started)


QUICK = {"steps": 10}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=300,
                        help="steps per rendering mode, ten times as many without rendering "
                             "(default: 300)")
    parser.add_argument("--quick", action="store_true",
                        help=f"a smoke run in a second or two: --steps {QUICK['steps']} (a "
                             f"--steps given as well wins); tests/test_benchmarks.py runs it")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args(argv)
    seed = load_episodes("val_unseen")[0].scene_seed
    World(generate_scene(seed + 1), width=64, height=48).close()  # import and GL warm-up
    t0 = time.perf_counter()
    scene = generate_scene(seed)
    world = World(scene, width=640, height=480)
    t1 = time.perf_counter()
    field = geodesic_field(world.grid, load_episodes("val_unseen")[0].goal)
    t2 = time.perf_counter()
    print(f"scene {scene.scene_id}: generate + compile + occupancy grid {1e3 * (t1 - t0):.1f} ms, "
          f"geodesic field {1e3 * (t2 - t1):.1f} ms ({field.distance.size} cells)")
    print(f"{'mode':28s} {'steps/s':>10s}")
    print(f"{'no rendering':28s} {steps_per_second(world, args.steps * 10, 'none'):10.0f}")
    for w, h in ((640, 480), (128, 128)):
        sized = World(scene, width=w, height=h)
        for mode in ("rgb", "rgbd"):
            rate = steps_per_second(sized, args.steps, mode)
            print(f"{f'{mode} {w}x{h} every step':28s} {rate:10.1f}")
        sized.close()
    world.close()


if __name__ == "__main__":
    main()
