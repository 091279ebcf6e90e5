"""The embedded world: scenes, occupancy against MuJoCo's own collision, motion, RGB-D, episodes."""

from __future__ import annotations

import itertools
import math
import random
from pathlib import Path

import numpy as np
import pytest

import livevln.world  # noqa: F401  (chooses a headless GL platform before mujoco loads)

mujoco = pytest.importorskip("mujoco")

from livevln.core.errors import EpisodeError, SceneCompileError  # noqa: E402
from livevln.core.units import FORWARD, LEFT, RIGHT, ActionUnit, Kind  # noqa: E402
from livevln.world.episodes import (  # noqa: E402
    SPLITS,
    check_start,
    generate_split,
    load_episodes,
    save_episodes,
    to_vlnce,
)
from livevln.world.navmesh import AGENT_RADIUS, geodesic_field  # noqa: E402
from livevln.world.scene import Box, generate_scene, to_mjcf  # noqa: E402
from livevln.world.sim import Noise, Pose, World  # noqa: E402

QUIET = Noise(forward_rel=0.0, turn_deg=0.0, drift_deg=0.0)


@pytest.fixture(scope="module")
def world() -> World:
    w = World.from_seed(3, width=160, height=120, noise=QUIET)
    yield w
    w.close()


def test_scenes_are_seeded_and_sized() -> None:
    for seed in range(12):
        scene = generate_scene(seed)
        assert 2 <= len(scene.rooms) <= 6
        assert scene.items and all(it.room in {r.name for r in scene.rooms} for it in scene.items)
        assert generate_scene(seed) == scene
    assert generate_scene(1) != generate_scene(2)
    assert len(generate_scene(5, n_rooms=6).rooms) == 6


def test_occupancy_agrees_with_mujoco_collision_probes(world: World) -> None:
    # A probe sphere of the agent's radius, 0.3 m up: it touches a wall or a piece of furniture
    # exactly when the agent standing there would.
    xml = to_mjcf(world.scene, 64, 48).replace(
        '<body name="agent"',
        f'<body name="probe" pos="0 0 0.3"><freejoint/><geom type="sphere" '
        f'size="{AGENT_RADIUS}"/></body>\n    <body name="agent"')
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    rng = random.Random(0)
    x0, y0, x1, y1 = world.scene.bounds
    agree = checked = 0
    for _ in range(1500):
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        d.qpos[:3] = [x, y, 0.3]  # a free body: static-static pairs are never collided
        mujoco.mj_forward(m, d)
        touching = d.ncon > 0
        # Cells within one cell of the inflated boundary may go either way.
        near_edge = any(world.grid.is_free(x + dx, y + dy) != world.grid.is_free(x, y)
                        for dx, dy in ((0.06, 0), (-0.06, 0), (0, 0.06), (0, -0.06)))
        if near_edge:
            continue
        checked += 1
        agree += int(touching == (not world.grid.is_free(x, y)))
    assert checked > 1000 and agree == checked


def test_geodesic_distance_is_euclidean_in_the_open_and_longer_through_doors(world: World
                                                                             ) -> None:
    room = world.scene.rooms[0]
    cx, cy = room.centre
    goal = next((cx + dx, cy) for dx in (0.0, 0.3, -0.3, 0.6) if world.grid.is_free(cx + dx, cy))
    field = geodesic_field(world.grid, goal)
    for dx, dy in ((0.5, 0.0), (0.0, 0.5), (0.4, 0.3)):
        p = (goal[0] + dx, goal[1] + dy)
        if world.grid.is_free(*p) and room.contains(*p):
            assert field(*p) == pytest.approx(math.dist(p, goal), rel=0.08, abs=0.05)
    other = world.scene.rooms[1].centre
    far = next((other[0] + d, other[1]) for d in (0.0, 0.4, -0.4, 0.8, -0.8)
               if world.grid.is_free(other[0] + d, other[1]))
    assert field(*far) >= math.dist(far, goal) - 1e-6
    path = field.path_from(*far)
    assert all(world.grid.is_free(x, y) for x, y in path[:-1])
    length = sum(math.dist(a, b) for a, b in itertools.pairwise(path))
    assert length == pytest.approx(field(*far), rel=0.12)


def test_units_move_exactly_and_never_into_obstacles(world: World) -> None:
    start = Pose(*world.scene.rooms[0].centre, 0.0)
    if not world.grid.is_free(start.x, start.y):
        start = Pose(start.x + 0.5, start.y, 0.0)
    world.place(start)
    world.execute(LEFT)
    assert world.pose.yaw == pytest.approx(math.radians(15))
    world.place(start)
    moved = world.planned(start, ActionUnit(Kind.FORWARD, 3), 0.5)  # part-way through a unit
    assert math.dist((moved.x, moved.y), (start.x, start.y)) == pytest.approx(0.375, abs=0.02)
    rng = random.Random(1)
    noisy = World(world.scene, width=64, height=48, seed=7)
    noisy.place(start)
    for _ in range(400):
        noisy.execute(rng.choice([FORWARD, FORWARD, FORWARD, LEFT, RIGHT]))
        assert noisy.grid.is_free(noisy.pose.x, noisy.pose.y)
    assert noisy.collisions > 0  # it did run into things, and slid instead of passing through


def test_rgb_and_metric_depth_from_one_renderer(world: World) -> None:
    # Face the nearest wall of the first room from 1.2 m: depth at the image centre is that far.
    room = world.scene.rooms[0]
    _, cy = room.centre
    pose = Pose(room.x1 - 1.2 - 0.06, cy, 0.0)  # wall centre-line at x1, half thickness 0.06
    rgb, depth = world.render(pose)
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
    assert depth is not None and depth.shape == (120, 160)
    assert rgb.std() > 5  # not a blank frame
    centre = float(np.median(depth[55:65, 75:85]))
    # Something (the wall, or furniture standing against it) is ahead, no further than the wall.
    assert 0.3 < centre <= 1.2 + 0.05
    # Turning changes the view: the camera follows the agent.
    rgb2, _ = world.render(Pose(pose.x, pose.y, math.pi))
    assert np.abs(rgb2.astype(int) - rgb.astype(int)).mean() > 3


def test_scene_that_fails_to_compile_reports_its_seed() -> None:
    scene = generate_scene(11)
    scene.walls.append(Box(1.0, 1.0, -0.5, 0.1))
    with pytest.raises(SceneCompileError, match="seed 11"):
        World(scene, width=32, height=24)


def test_episodes_round_trip_in_the_vlnce_schema(tmp_path: Path) -> None:
    episodes = generate_split([7], per_scene=3)
    assert len(episodes) == 3
    doc = to_vlnce(episodes)
    entry = doc["episodes"][0]
    assert {"episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation",
            "info", "goals", "instruction", "reference_path"} <= set(entry)
    assert entry["start_position"][1] == 0.0  # habitat is y-up
    assert entry["instruction"]["instruction_tokens"]
    path = tmp_path / "eps.json.gz"
    save_episodes(episodes, path)
    back = load_episodes(path)
    for a, b in zip(episodes, back, strict=True):
        assert a.episode_id == b.episode_id and a.instruction == b.instruction
        assert a.start.x == pytest.approx(b.start.x, abs=1e-3)
        assert a.start.yaw == pytest.approx(b.start.yaw, abs=1e-4)
        assert a.goal == pytest.approx(b.goal, abs=1e-3)
    first = episodes[0]
    assert "stop next to the" in first.instruction and first.geodesic_distance >= 5.0


def test_shipped_splits_load_and_use_different_scenes() -> None:
    seen, unseen = load_episodes("val_seen"), load_episodes("val_unseen")
    assert len(seen) == len(unseen) == 100
    assert {e.scene_seed for e in seen} <= set(SPLITS["val_seen"])
    assert not {e.scene_seed for e in seen} & {e.scene_seed for e in unseen}


def test_shipped_split_regenerates_byte_for_byte(tmp_path: Path) -> None:
    from importlib import resources

    out = tmp_path / "val_unseen.json.gz"
    save_episodes(generate_split(SPLITS["val_unseen"]), out)
    shipped = (resources.files("livevln.world") / "data" / "val_unseen.json.gz").read_bytes()
    assert out.read_bytes() == shipped


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda e: e.pop("goals"), "field 'goals' is missing"),
        (lambda e: e.__setitem__("start_position", [1, 2]), "field 'start_position' must be"),
        (lambda e: e["instruction"].pop("instruction_text"), "field 'instruction_text' is missing"),
        (lambda e: e.__setitem__("scene_id", "mp3d/xyz"), "field 'scene_id'"),
        (lambda e: e.__setitem__("reference_path", [[0, 0, 0]]), "field 'reference_path'"),
    ],
)
def test_a_bad_episode_names_the_episode_and_the_field(tmp_path: Path, mutate, message) -> None:
    import gzip
    import json

    doc = to_vlnce(generate_split([7], per_scene=2))
    mutate(doc["episodes"][1])
    path = tmp_path / "bad.json.gz"
    path.write_bytes(gzip.compress(json.dumps(doc).encode()))
    with pytest.raises(EpisodeError) as err:
        load_episodes(path)
    assert "episode 'apt-00007-1'" in str(err.value) and message in str(err.value)


def test_a_start_inside_a_wall_is_refused() -> None:
    import dataclasses

    episode = generate_split([7], per_scene=1)[0]
    world = World.from_seed(7, width=32, height=24)
    wall = world.scene.walls[0]
    bad = dataclasses.replace(episode, start=Pose(wall.x, wall.y, 0.0))
    with pytest.raises(EpisodeError, match=r"field 'start_position'.*inside an obstacle"):
        check_start(bad, world)
    with pytest.raises(EpisodeError, match="does not exist"):
        load_episodes("nowhere.json.gz")


def test_the_oracle_does_not_push_on_after_a_bump_even_with_units_pending() -> None:
    """A bump is a fact about now: a plan asked while units are still to run must not start
    with a forward step either (it did once, and in continuous motion every request has units
    pending, so a robot pushed along walls)."""
    from livevln.adapters.navigators.oracle import OracleConfig, OracleNavigator
    from livevln.core.variants import PRESETS
    from livevln.eval.world_runner import WorldCache, WorldConfig
    from livevln.ports.navigator import NavRequest, Observation

    cache = WorldCache(WorldConfig())
    quiet = OracleConfig(pose_noise_m=0, yaw_noise_deg=0, goal_noise_m=0)
    there_and_back = (ActionUnit(Kind.TURN_LEFT), ActionUnit(Kind.TURN_RIGHT))  # ends as it is

    def first(oracle: OracleNavigator, pose: Pose, bumped: bool) -> Kind:
        frame = {"pose": pose, "bumped": bumped}
        request = NavRequest(1, Observation(1, 0.0, frame), pending=there_and_back)
        return oracle.infer(request).units[0].kind

    checked = 0
    for episode in load_episodes("val_unseen")[:4]:
        world = cache.world(episode)
        field = geodesic_field(world.grid, episode.goal)
        for (x0, y0), (x1, y1) in itertools.pairwise(episode.reference_path[:-3]):
            pose = Pose(x0, y0, math.atan2(y1 - y0, x1 - x0))  # on the route, facing along it
            if first(OracleNavigator(world, field, PRESETS["navida"], quiet), pose,
                     False) is Kind.FORWARD:
                checked += 1
                bumped = first(OracleNavigator(world, field, PRESETS["navida"], quiet), pose,
                               True)
                assert bumped is not Kind.FORWARD, (episode.episode_id, pose)
    assert checked >= 2  # cases where, without the bump, the plan would have stepped forward
