"""Procedural apartments: rooms, walls with door gaps, named coloured furniture, as MJCF."""

from __future__ import annotations

import random
from dataclasses import dataclass, field

WALL_T = 0.12  # wall thickness, m
WALL_H = 2.5
DOOR_W = 1.0

ROOM_NAMES = ("bedroom", "kitchen", "living room", "bathroom", "office", "dining room",
              "hallway", "study")
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.15, 0.15),
    "blue": (0.15, 0.30, 0.85),
    "green": (0.15, 0.65, 0.25),
    "yellow": (0.90, 0.80, 0.15),
    "white": (0.92, 0.92, 0.92),
    "black": (0.10, 0.10, 0.10),
    "wooden": (0.55, 0.35, 0.18),
    "grey": (0.50, 0.50, 0.52),
}
# name -> (shape, half sizes x, y, z) ; cylinders use (radius, radius, half height)
FURNITURE: dict[str, tuple[str, tuple[float, float, float]]] = {
    "sofa": ("box", (0.9, 0.4, 0.4)),
    "table": ("box", (0.6, 0.45, 0.38)),
    "bed": ("box", (1.0, 0.75, 0.3)),
    "cabinet": ("box", (0.45, 0.25, 0.9)),
    "desk": ("box", (0.6, 0.35, 0.38)),
    "armchair": ("box", (0.4, 0.4, 0.45)),
    "plant": ("cylinder", (0.22, 0.22, 0.6)),
    "lamp": ("cylinder", (0.15, 0.15, 0.8)),
    "bookshelf": ("box", (0.5, 0.18, 1.0)),
    "fridge": ("box", (0.35, 0.35, 0.9)),
}


@dataclass(frozen=True, slots=True)
class Room:
    name: str
    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)


@dataclass(frozen=True, slots=True)
class Item:
    """A piece of furniture: an axis-aligned box or a cylinder standing on the floor."""

    name: str  # e.g. "blue sofa"
    room: str
    shape: str
    x: float
    y: float
    size: tuple[float, float, float]
    rgb: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned wall segment (centre and half sizes)."""

    x: float
    y: float
    hx: float
    hy: float


@dataclass(slots=True)
class Scene:
    """One apartment, reproducible from ``seed``; ``scene_id`` is what episodes refer to."""

    seed: int
    rooms: list[Room]
    walls: list[Box]
    items: list[Item]
    doors: list[tuple[float, float]] = field(default_factory=list)  # door centres

    @property
    def scene_id(self) -> str:
        return scene_id(self.seed)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (min(r.x0 for r in self.rooms), min(r.y0 for r in self.rooms),
                max(r.x1 for r in self.rooms), max(r.y1 for r in self.rooms))

    def room_at(self, x: float, y: float) -> Room | None:
        for room in self.rooms:
            if room.contains(x, y):
                return room
        return None


def scene_id(seed: int) -> str:
    return f"apt-{seed:05d}"


def seed_of(scene_id_text: str) -> int:
    if not scene_id_text.startswith("apt-"):
        raise ValueError(f"scene_id {scene_id_text!r} is not a generated apartment (apt-NNNNN)")
    return int(scene_id_text[4:])


def generate_scene(seed: int, n_rooms: int | None = None) -> Scene:
    """An apartment of 2-6 rooms on a grid, every neighbour pair joined by a door gap."""
    rng = random.Random(f"scene:{seed}")
    n = n_rooms if n_rooms is not None else rng.randint(2, 6)
    if not 2 <= n <= 6:
        raise ValueError(f"an apartment has 2 to 6 rooms, got {n}")
    rows = 1 if n <= 3 and rng.random() < 0.5 else 2
    cols = -(-n // rows)
    widths = [rng.uniform(3.2, 5.0) for _ in range(cols)]
    depths = [rng.uniform(3.2, 4.6) for _ in range(rows)]
    xs = [0.0]
    for w in widths:
        xs.append(xs[-1] + w)
    ys = [0.0]
    for d in depths:
        ys.append(ys[-1] + d)
    names = list(ROOM_NAMES)
    rng.shuffle(names)
    cells = [(r, c) for r in range(rows) for c in range(cols)][:n]
    rooms = {cell: Room(names[i], xs[cell[1]], ys[cell[0]], xs[cell[1] + 1], ys[cell[0] + 1])
             for i, cell in enumerate(cells)}
    walls: list[Box] = []
    doors: list[tuple[float, float]] = []

    def wall_x(x: float, y0: float, y1: float, door: bool) -> None:
        """A wall along y at x, from y0 to y1, optionally with a door gap."""
        if door:
            centre = rng.uniform(y0 + 0.4 + DOOR_W / 2, y1 - 0.4 - DOOR_W / 2)
            doors.append((x, centre))
            for a, b in ((y0, centre - DOOR_W / 2), (centre + DOOR_W / 2, y1)):
                walls.append(Box(x, (a + b) / 2, WALL_T / 2, (b - a) / 2))
        else:
            walls.append(Box(x, (y0 + y1) / 2, WALL_T / 2, (y1 - y0) / 2 + WALL_T / 2))

    def wall_y(y: float, x0: float, x1: float, door: bool) -> None:
        if door:
            centre = rng.uniform(x0 + 0.4 + DOOR_W / 2, x1 - 0.4 - DOOR_W / 2)
            doors.append((centre, y))
            for a, b in ((x0, centre - DOOR_W / 2), (centre + DOOR_W / 2, x1)):
                walls.append(Box((a + b) / 2, y, (b - a) / 2, WALL_T / 2))
        else:
            walls.append(Box((x0 + x1) / 2, y, (x1 - x0) / 2 + WALL_T / 2, WALL_T / 2))

    for (r, c), room in rooms.items():
        # Outer walls where there is no neighbour; an interior wall once per neighbour pair.
        if (r, c - 1) not in rooms:
            wall_x(room.x0, room.y0, room.y1, door=False)
        if (r, c + 1) in rooms:
            wall_x(room.x1, room.y0, room.y1, door=True)
        else:
            wall_x(room.x1, room.y0, room.y1, door=False)
        if (r - 1, c) not in rooms:
            wall_y(room.y0, room.x0, room.x1, door=False)
        if (r + 1, c) in rooms:
            wall_y(room.y1, room.x0, room.x1, door=True)
        else:
            wall_y(room.y1, room.x0, room.x1, door=False)
    items = _furnish(rng, list(rooms.values()), doors)
    return Scene(seed=seed, rooms=list(rooms.values()), walls=walls, items=items, doors=doors)


def _furnish(rng: random.Random, rooms: list[Room], doors: list[tuple[float, float]]
             ) -> list[Item]:
    items: list[Item] = []
    used_names: set[str] = set()
    for room in rooms:
        placed: list[tuple[float, float, float, float]] = []
        for _ in range(rng.randint(2, 4)):
            for _attempt in range(20):
                kind = rng.choice(list(FURNITURE))
                colour = rng.choice(list(COLOURS))
                name = f"{colour} {kind}"
                shape, size = FURNITURE[kind]
                hx, hy = size[0], size[1]
                if shape == "box" and rng.random() < 0.5:
                    hx, hy = hy, hx
                # Against a wall, clear of doors and of other items, leaving the middle free.
                side = rng.choice(("w", "e", "s", "n"))
                m = WALL_T / 2 + 0.02
                if side in ("w", "e"):
                    x = room.x0 + m + hx if side == "w" else room.x1 - m - hx
                    y = rng.uniform(room.y0 + m + hy, room.y1 - m - hy)
                else:
                    y = room.y0 + m + hy if side == "s" else room.y1 - m - hy
                    x = rng.uniform(room.x0 + m + hx, room.x1 - m - hx)
                box = (x - hx - 0.5, y - hy - 0.5, x + hx + 0.5, y + hy + 0.5)
                near_door = any(
                    box[0] - 0.4 < dx < box[2] + 0.4 and box[1] - 0.4 < dy < box[3] + 0.4
                    for dx, dy in doors)
                overlaps = any(
                    not (box[2] < p[0] or p[2] < box[0] or box[3] < p[1] or p[3] < box[1])
                    for p in placed)
                if near_door or overlaps or name in used_names:
                    continue
                placed.append(box)
                used_names.add(name)
                items.append(Item(name, room.name, shape, x, y, (hx, hy, size[2]),
                                  COLOURS[colour]))
                break
    return items


def to_mjcf(scene: Scene, width: int = 640, height: int = 480, fovy: float = 79.0) -> str:
    """The scene as an MJCF model with a mocap agent carrying an RGB-D camera at 1.25 m."""
    x0, y0, x1, y1 = scene.bounds
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hw, hh = (x1 - x0) / 2 + 1, (y1 - y0) / 2 + 1
    geoms = [
        f'<geom name="floor" type="plane" pos="{cx:.3f} {cy:.3f} 0" size="{hw:.3f} {hh:.3f} 0.1" '
        'rgba="0.75 0.72 0.68 1"/>'
    ]
    for i, w in enumerate(scene.walls):
        geoms.append(
            f'<geom name="wall{i}" type="box" pos="{w.x:.3f} {w.y:.3f} {WALL_H / 2}" '
            f'size="{w.hx:.3f} {w.hy:.3f} {WALL_H / 2}" rgba="0.93 0.91 0.86 1"/>'
        )
    for i, it in enumerate(scene.items):
        r, g, b = it.rgb
        label = it.name.replace(" ", "_")
        if it.shape == "box":
            size = f"{it.size[0]:.3f} {it.size[1]:.3f} {it.size[2]:.3f}"
        else:
            size = f"{it.size[0]:.3f} {it.size[2]:.3f}"
        geoms.append(
            f'<geom name="item{i}_{label}" type="{it.shape}" '
            f'pos="{it.x:.3f} {it.y:.3f} {it.size[2]:.3f}" size="{size}" '
            f'rgba="{r:.2f} {g:.2f} {b:.2f} 1"/>'
        )
    body = "\n    ".join(geoms)
    return f"""<mujoco model="{scene.scene_id}">
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{width}" offheight="{height}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <worldbody>
    <light pos="{cx:.3f} {cy:.3f} 6" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4"
           castshadow="false"/>
    {body}
    <body name="agent" mocap="true" pos="{cx:.3f} {cy:.3f} 0">
      <camera name="eye" pos="0 0 1.25" xyaxes="0 -1 0 0 0 1" fovy="{fovy}"/>
    </body>
  </worldbody>
</mujoco>
"""
