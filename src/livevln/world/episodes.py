"""R2R-style episodes in the VLN-CE json.gz schema: generated with a seed, saved, loaded back."""

from __future__ import annotations

import gzip
import json
import math
import random
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from livevln.core.errors import EpisodeError
from livevln.files.bounded import read_bounded
from livevln.world.navmesh import geodesic_field
from livevln.world.scene import Scene, generate_scene, scene_id, seed_of
from livevln.world.sim import Pose, World, wrap

SUCCESS_DISTANCE = 3.0
SPLITS = {"val_seen": range(0, 20), "val_unseen": range(1000, 1020)}
PER_SCENE = 5


@dataclass(frozen=True, slots=True)
class Episode:
    """One episode, in our floor frame (x, y in metres, z up)."""

    episode_id: str
    scene_seed: int
    start: Pose
    goal: tuple[float, float]
    goal_radius: float
    geodesic_distance: float
    instruction: str
    reference_path: tuple[tuple[float, float], ...]

    @property
    def scene_id(self) -> str:
        return scene_id(self.scene_seed)


# Habitat is y-up; our floor is the x-y plane with z up. A point (x, y) is [x, 0, -y] there
# and a heading yaw is a rotation of yaw about habitat's up axis.
def to_habitat(x: float, y: float) -> list[float]:
    return [round(x, 4), 0.0, round(-y, 4)]


def from_habitat(p: list[float]) -> tuple[float, float]:
    return (float(p[0]), -float(p[2]))


def yaw_to_quat(yaw: float) -> list[float]:
    return [0.0, round(math.sin(yaw / 2), 6), 0.0, round(math.cos(yaw / 2), 6)]


def quat_to_yaw(q: list[float]) -> float:
    return wrap(2 * math.atan2(float(q[1]), float(q[3])))


# ---- generation ---------------------------------------------------------------------------


def _free_point(world: World, rng: random.Random, room_index: int, clearance: float = 0.3
                ) -> tuple[float, float] | None:
    room = world.scene.rooms[room_index]
    for _ in range(200):
        x = rng.uniform(room.x0 + 0.4, room.x1 - 0.4)
        y = rng.uniform(room.y0 + 0.4, room.y1 - 0.4)
        if all(world.grid.is_free(x + dx, y + dy) for dx, dy in
               ((0, 0), (clearance, 0), (-clearance, 0), (0, clearance), (0, -clearance))):
            return (x, y)
    return None


def _goal_near_item(world: World, rng: random.Random, room_index: int
                    ) -> tuple[tuple[float, float], str] | None:
    room = world.scene.rooms[room_index]
    items = [it for it in world.scene.items if it.room == room.name]
    rng.shuffle(items)
    for item in items:
        for _ in range(40):
            angle = rng.uniform(0, 2 * math.pi)
            reach = max(item.size[0], item.size[1]) + 0.45
            x, y = item.x + reach * math.cos(angle), item.y + reach * math.sin(angle)
            if room.contains(x, y) and world.grid.is_free(x, y):
                return (x, y), item.name
    return None


def generate_episode(world: World, index: int, rng: random.Random) -> Episode | None:
    scene = world.scene
    if len(scene.rooms) < 2:
        return None
    a, b = rng.sample(range(len(scene.rooms)), 2)
    start_xy = _free_point(world, rng, a)
    goal = _goal_near_item(world, rng, b)
    if start_xy is None or goal is None:
        return None
    goal_xy, goal_item = goal
    field = geodesic_field(world.grid, goal_xy)
    d = field(*start_xy)
    if not math.isfinite(d) or d < 5.0:  # R2R-like: well beyond the success distance
        return None
    yaw = math.radians(15 * rng.randrange(24))
    path = field.path_from(*start_xy, spacing=0.5)
    instruction = describe_route(scene, Pose(*start_xy, yaw), path, goal_item)
    return Episode(
        episode_id=f"{scene.scene_id}-{index}",
        scene_seed=scene.seed,
        start=Pose(start_xy[0], start_xy[1], yaw),
        goal=goal_xy,
        goal_radius=SUCCESS_DISTANCE,
        geodesic_distance=d,
        instruction=instruction,
        reference_path=tuple(path),
    )


def describe_route(scene: Scene, start: Pose, path: list[tuple[float, float]], goal_item: str
                   ) -> str:
    """A templated instruction from the rooms the route crosses and the furniture along it."""
    rooms: list[str] = []
    for x, y in path:
        room = scene.room_at(x, y)
        if room is not None and (not rooms or rooms[-1] != room.name):
            rooms.append(room.name)
    look = path[min(3, len(path) - 1)]
    turn = wrap(math.atan2(look[1] - start.y, look[0] - start.x) - start.yaw)
    if abs(turn) < math.radians(30):
        opening = "Walk straight ahead"
    elif abs(turn) > math.radians(135):
        opening = "Turn around"
    else:
        opening = "Turn left" if turn > 0 else "Turn right"
    parts = [f"{opening} and leave the {rooms[0]}" if len(rooms) > 1 else opening]
    for name in rooms[1:-1]:
        landmark = _landmark(scene, path, name)
        parts.append(f"go through the {name}" + (f" past the {landmark}" if landmark else ""))
    if len(rooms) > 1:
        parts.append(f"enter the {rooms[-1]}")
    text = ", ".join(parts)
    return f"{text[0].upper()}{text[1:]} and stop next to the {goal_item}."


def _landmark(scene: Scene, path: list[tuple[float, float]], room: str) -> str | None:
    best: tuple[float, str] | None = None
    for item in scene.items:
        if item.room != room:
            continue
        d = min(math.hypot(item.x - x, item.y - y) for x, y in path)
        if best is None or d < best[0]:
            best = (d, item.name)
    return best[1] if best else None


def generate_split(seeds: range | list[int], per_scene: int = PER_SCENE, seed: int = 0
                   ) -> list[Episode]:
    episodes: list[Episode] = []
    for s in seeds:
        world = World(generate_scene(s), width=64, height=48)
        rng = random.Random(f"episodes:{s}:{seed}")
        made = 0
        for _attempt in range(per_scene * 10):
            ep = generate_episode(world, made, rng)
            if ep is not None:
                episodes.append(ep)
                made += 1
                if made == per_scene:
                    break
        world.close()
    return episodes


# ---- the VLN-CE json.gz schema ------------------------------------------------------------


def _tokens(text: str, vocab: dict[str, int]) -> list[int]:
    words = text.lower().replace(",", " ,").replace(".", " .").split()
    return [vocab.setdefault(w, len(vocab)) for w in words]


def to_vlnce(episodes: list[Episode]) -> dict[str, Any]:
    vocab: dict[str, int] = {"<PAD>": 0, "<UNK>": 1}
    out = []
    for i, ep in enumerate(episodes):
        out.append({
            "episode_id": ep.episode_id,
            "trajectory_id": i,
            "scene_id": ep.scene_id,
            "start_position": to_habitat(ep.start.x, ep.start.y),
            "start_rotation": yaw_to_quat(ep.start.yaw),
            "info": {"geodesic_distance": round(ep.geodesic_distance, 4)},
            "goals": [{"position": to_habitat(*ep.goal), "radius": ep.goal_radius}],
            "instruction": {"instruction_text": ep.instruction,
                            "instruction_tokens": _tokens(ep.instruction, vocab)},
            "reference_path": [to_habitat(x, y) for x, y in ep.reference_path],
        })
    words = sorted(vocab, key=vocab.__getitem__)
    return {"episodes": out, "instruction_vocab": {"word_list": words,
                                                   "num_vocab": len(words)}}


def save_episodes(episodes: list[Episode], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_vlnce(episodes)).encode("utf-8")
    with path.open("wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as fh:
        fh.write(text)  # mtime=0: the same episodes give the same bytes


def _need(entry: Any, key: str, where: str) -> Any:
    if not isinstance(entry, dict):
        raise EpisodeError(f"{where}: must be an object with field '{key}', got {entry!r:.60}")
    if key not in entry:
        raise EpisodeError(f"{where}: field '{key}' is missing")
    return entry[key]


def _finite(value: Any) -> bool:
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def _number(value: Any, where: str, name: str, *, above: float | None = None,
            least: float | None = None) -> float:
    """A finite number (a bool is not one), above ``above`` or at least ``least``."""
    if not _finite(value):
        raise EpisodeError(f"{where}: field '{name}' must be a finite number, got {value!r:.60}")
    if above is not None and not value > above:
        raise EpisodeError(f"{where}: field '{name}' must be > {above:g}, got {value!r}")
    if least is not None and not value >= least:
        raise EpisodeError(f"{where}: field '{name}' must be >= {least:g}, got {value!r}")
    return float(value)


MAX_COORDINATE_M = 1e6
"""A point's coordinates are within +-1e6 m: an apartment is metres across, and a coordinate
near 1e308 overflows the occupancy grid's cell index."""
MAX_SCENE_DIGITS = 9
"""apt-NNNNN: a scene id's seed has at most 9 digits (5,000 would overflow int())."""


def _point(value: Any, where: str, name: str) -> list[float]:
    if not isinstance(value, list) or len(value) != 3 or not all(map(_finite, value)):
        raise EpisodeError(f"{where}: field '{name}' must be [x, y, z] finite numbers, got "
                           f"{value!r:.60}")
    if any(abs(v) > MAX_COORDINATE_M for v in value):
        raise EpisodeError(f"{where}: field '{name}' must lie within +-{MAX_COORDINATE_M:g} m, "
                           f"got {value!r:.60}")
    return [float(v) for v in value]


def _rotation(value: Any, where: str) -> float:
    """The heading of a ``start_rotation`` quaternion [x, y, z, w], which must turn about the
    vertical (habitat's y) axis only: another quaternion has no heading of its own."""
    if not isinstance(value, list) or len(value) != 4 or not all(map(_finite, value)):
        raise EpisodeError(f"{where}: field 'start_rotation' must be [x, y, z, w] finite "
                           f"numbers, got {value!r:.60}")
    if math.hypot(*value) < 1e-6:
        raise EpisodeError(f"{where}: field 'start_rotation' must be a unit quaternion, got "
                           f"{value!r} (norm 0)")
    if math.hypot(value[1], value[3]) < 1e-6:
        raise EpisodeError(f"{where}: field 'start_rotation' {value!r} is not a rotation "
                           "about the vertical axis")
    return quat_to_yaw(value)


def _text(value: Any, where: str, name: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise EpisodeError(f"{where}: field '{name}' must be a non-empty string, got "
                           f"{value!r:.60}")
    return value


def parse_episode(entry: Any, source: str, index: int) -> Episode:
    """One VLN-CE episode entry, every field checked: a bad one is an ``EpisodeError`` naming
    the episode and the field (free space is checked against the scene by ``check_start``)."""
    where = f"{source}: episode #{index}"
    if not isinstance(entry, dict):
        raise EpisodeError(f"{where}: must be an object, got {entry!r:.60}")
    episode_id = _need(entry, "episode_id", where)
    if isinstance(episode_id, bool) or not isinstance(episode_id, str | int) \
            or not str(episode_id).strip():
        raise EpisodeError(f"{where}: field 'episode_id' must be a non-empty string or a "
                           f"whole number, got {episode_id!r:.60}")
    where = f"{source}: episode {str(episode_id)!r}"
    sid = _need(entry, "scene_id", where)
    if not isinstance(sid, str) or not sid.startswith("apt-") or not sid[4:].isdigit() \
            or not sid[4:].isascii() or len(sid) - 4 > MAX_SCENE_DIGITS:
        raise EpisodeError(f"{where}: field 'scene_id' must name a generated apartment "
                           f"(apt-NNNNN, at most {MAX_SCENE_DIGITS} digits), got {sid!r:.60}")
    scene_seed = seed_of(sid)
    start = _point(_need(entry, "start_position", where), where, "start_position")
    yaw = _rotation(_need(entry, "start_rotation", where), where)
    goals = _need(entry, "goals", where)
    if not isinstance(goals, list) or not goals:
        raise EpisodeError(f"{where}: field 'goals' must be a non-empty list")
    goal = _point(_need(goals[0], "position", f"{where} goals[0]"), where, "goals[0].position")
    radius = _number(goals[0].get("radius", SUCCESS_DISTANCE), where, "goals[0].radius",
                     above=0.0)
    info = _need(entry, "info", where)
    geo = _number(_need(info, "geodesic_distance", f"{where} info"), where,
                  "info.geodesic_distance", least=0.0)
    instr = _need(entry, "instruction", where)
    text = _text(_need(instr, "instruction_text", f"{where} instruction"), where,
                 "instruction.instruction_text")
    ref = _need(entry, "reference_path", where)
    if not isinstance(ref, list) or len(ref) < 2:
        raise EpisodeError(f"{where}: field 'reference_path' must list at least 2 points")
    path = tuple(from_habitat(_point(p, where, f"reference_path[{i}]"))
                 for i, p in enumerate(ref))
    sx, sy = from_habitat(start)
    return Episode(
        episode_id=str(episode_id),
        scene_seed=scene_seed,
        start=Pose(sx, sy, yaw),
        goal=from_habitat(goal),
        goal_radius=radius,
        geodesic_distance=geo,
        instruction=text,
        reference_path=path,
    )


def load_episodes(path_or_split: str | Path) -> list[Episode]:
    """Load a shipped split (``val_seen``, ``val_unseen``) or a VLN-CE json.gz (or .json)
    file; a file that cannot be read, is not one, holds no episode or has a bad field is an
    ``EpisodeError`` naming the file, the episode and the field. A file is read up to
    ``files.max_file_bytes()`` once decompressed (64 MiB; over it, an ``EpisodeError`` that
    says how to raise it)."""
    name = str(path_or_split)
    if name in SPLITS:
        res = resources.files("livevln.world") / "data" / f"{name}.json.gz"
        raw: bytes | bytearray = gzip.decompress(res.read_bytes())  # shipped: a few KiB
        source = f"{name}.json.gz"
    else:
        path = Path(name)
        if path.is_dir():
            raise EpisodeError(f"episode file {name!r} is a folder")
        if not path.is_file():
            raise EpisodeError(f"episode file {name!r} does not exist (shipped splits: "
                               f"{', '.join(SPLITS)})")
        source = str(path)
        try:
            raw = read_bounded(path, EpisodeError)
        except (gzip.BadGzipFile, EOFError, zlib.error) as exc:
            why = "truncated gzip" if isinstance(exc, EOFError) else str(exc)
            raise EpisodeError(f"{source}: not a VLN-CE episode file ({why})") from None
        except OSError as exc:
            raise EpisodeError(f"episode file {name!r}: cannot read it "
                               f"({exc.strerror or exc})") from None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        why = "JSON nested too deep" if isinstance(exc, RecursionError) else str(exc)
        raise EpisodeError(f"{source}: not a VLN-CE episode file ({why})") from None
    entries = _need(doc, "episodes", source)
    if not isinstance(entries, list):
        raise EpisodeError(f"{source}: field 'episodes' must be a list")
    if not entries:
        raise EpisodeError(f"{source}: field 'episodes' is an empty list: no episode to run")
    return [parse_episode(e, source, i) for i, e in enumerate(entries)]


def check_start(episode: Episode, world: World) -> None:
    """The start and the goal of an episode must lie in the free space of its scene (``world``
    is that scene): a point inside a wall or furniture, or outside the apartment, is an error
    naming the episode and the field."""
    points = (("start_position", (episode.start.x, episode.start.y)),
              ("goals[0].position", episode.goal))
    for name, (x, y) in points:
        if not world.grid.is_free(x, y):
            raise EpisodeError(
                f"episode {episode.episode_id!r}: field '{name}' ({x:.2f}, {y:.2f}) is inside "
                f"an obstacle of {episode.scene_id} or outside it"
            )


def check_episodes(episodes: Sequence[Episode]) -> None:
    """``check_start`` for every episode, before any runs: one small world per scene."""
    for seed in sorted({ep.scene_seed for ep in episodes}):
        world = World.from_seed(seed, width=16, height=12)
        try:
            for episode in episodes:
                if episode.scene_seed == seed:
                    check_start(episode, world)
        finally:
            world.close()
