"""Occupancy grid from the compiled MuJoCo scene and geodesic distance fields on it (scikit-fmm)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

AGENT_RADIUS = 0.18
CELL = 0.05

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Grid:
    """Free space for the agent's centre: obstacles inflated by the agent radius."""

    free: BoolArray  # [iy, ix]
    x0: float
    y0: float
    cell: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.free.shape[0]), int(self.free.shape[1]))

    def index(self, x: float, y: float) -> tuple[int, int]:
        return (math.floor((y - self.y0) / self.cell), math.floor((x - self.x0) / self.cell))

    def centre(self, iy: int, ix: int) -> tuple[float, float]:
        return (self.x0 + (ix + 0.5) * self.cell, self.y0 + (iy + 0.5) * self.cell)

    def is_free(self, x: float, y: float) -> bool:
        iy, ix = self.index(x, y)
        ny, nx = self.shape
        return 0 <= iy < ny and 0 <= ix < nx and bool(self.free[iy, ix])


def occupancy_from_model(model: object, data: object, bounds: tuple[float, float, float, float],
                         radius: float = AGENT_RADIUS, cell: float = CELL) -> Grid:
    """Rasterise the compiled box and cylinder geoms (not the floor), inflated by ``radius``."""
    import mujoco

    x0, y0, x1, y1 = bounds
    x0, y0, x1, y1 = x0 - 0.5, y0 - 0.5, x1 + 0.5, y1 + 0.5
    nx = math.ceil((x1 - x0) / cell)
    ny = math.ceil((y1 - y0) / cell)
    xs = x0 + (np.arange(nx) + 0.5) * cell
    ys = y0 + (np.arange(ny) + 0.5) * cell
    px, py = np.meshgrid(xs, ys)
    occupied = np.zeros((ny, nx), dtype=bool)
    m = model
    d = data
    for g in range(m.ngeom):  # type: ignore[attr-defined]
        gtype = int(m.geom_type[g])  # type: ignore[attr-defined]
        if m.geom_bodyid[g] != 0:  # type: ignore[attr-defined]
            continue  # the agent's own body
        pos = d.geom_xpos[g]  # type: ignore[attr-defined]
        size = m.geom_size[g]  # type: ignore[attr-defined]
        if gtype == mujoco.mjtGeom.mjGEOM_BOX:
            rot = d.geom_xmat[g].reshape(3, 3)  # type: ignore[attr-defined]
            dx, dy = px - pos[0], py - pos[1]
            # Into the box frame (yaw only: boxes stand on the floor).
            lx = np.abs(rot[0, 0] * dx + rot[1, 0] * dy) - size[0]
            ly = np.abs(rot[0, 1] * dx + rot[1, 1] * dy) - size[1]
            dist = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
            occupied |= dist < radius
        elif gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
            occupied |= np.hypot(px - pos[0], py - pos[1]) < size[0] + radius
    return Grid(free=~occupied, x0=x0, y0=y0, cell=cell)


@dataclass(frozen=True, slots=True)
class GeodesicField:
    """Shortest navigable distance to one goal, for every free cell (inf where unreachable)."""

    grid: Grid
    distance: FloatArray
    goal: tuple[float, float]

    def __call__(self, x: float, y: float) -> float:
        """d_geo from (x, y): the nearest free cell's value plus the offset to it."""
        iy, ix = self.grid.index(x, y)
        ny, nx = self.grid.shape
        if 0 <= iy < ny and 0 <= ix < nx and math.isfinite(self.distance[iy, ix]):
            cx, cy = self.grid.centre(iy, ix)
            return float(self.distance[iy, ix]) + math.hypot(cx - x, cy - y)
        best = math.inf
        for r in range(1, 4):
            for jy in range(iy - r, iy + r + 1):
                for jx in range(ix - r, ix + r + 1):
                    if 0 <= jy < ny and 0 <= jx < nx and self.grid.free[jy, jx]:
                        value = float(self.distance[jy, jx])
                        if math.isfinite(value):
                            cx, cy = self.grid.centre(jy, jx)
                            best = min(best, value + math.hypot(cx - x, cy - y))
            if math.isfinite(best):
                return best
        return best

    def gradient_step(self, x: float, y: float, step: float) -> tuple[float, float]:
        """One step of length ``step`` downhill along the field from (x, y)."""
        iy, ix = self.grid.index(x, y)
        best = (math.inf, x, y)
        ny, nx = self.grid.shape
        here = self(x, y)
        for jy in range(iy - 2, iy + 3):
            for jx in range(ix - 2, ix + 3):
                if 0 <= jy < ny and 0 <= jx < nx and self.grid.free[jy, jx]:
                    value = float(self.distance[jy, jx])
                    if value < best[0]:
                        cx, cy = self.grid.centre(jy, jx)
                        best = (value, cx, cy)
        if not math.isfinite(best[0]) or best[0] >= here:
            return (x, y)
        dx, dy = best[1] - x, best[2] - y
        norm = math.hypot(dx, dy)
        if norm < 1e-9:
            return (x, y)
        scale = min(step, norm) / norm
        return (x + dx * scale, y + dy * scale)

    def path_from(self, x: float, y: float, spacing: float = 0.25, max_len: float = 200.0
                  ) -> list[tuple[float, float]]:
        """The shortest path from (x, y) to the goal, sampled every ``spacing`` metres."""
        points = [(x, y)]
        travelled = 0.0
        last = (x, y)
        acc = 0.0
        while self(x, y) > self.grid.cell and travelled < max_len:
            nxt = self.gradient_step(x, y, self.grid.cell)
            if nxt == (x, y):
                break
            seg = math.hypot(nxt[0] - x, nxt[1] - y)
            travelled += seg
            acc += seg
            x, y = nxt
            if acc >= spacing:
                points.append((x, y))
                last = (x, y)
                acc = 0.0
        if last != (x, y):
            points.append((x, y))
        points.append(self.goal)
        return points


def clearance(grid: Grid) -> FloatArray:
    """Distance (m) from each free cell to the nearest blocked cell."""
    import skfmm

    phi = np.where(grid.free, 1.0, -1.0)
    return np.asarray(np.maximum(skfmm.distance(phi, dx=grid.cell), 0.0), dtype=float)


def geodesic_field(grid: Grid, goal: tuple[float, float], keep_clear_m: float = 0.0
                   ) -> GeodesicField:
    """Fast-marching distance from ``goal`` through free space.

    With ``keep_clear_m`` > 0 the field is a travel time that is slower close to obstacles,
    so its downhill path keeps that much clearance where it can (for planning; the task
    metrics use the plain shortest distance).
    """
    import skfmm

    iy, ix = grid.index(*goal)
    ny, nx = grid.shape
    if not (0 <= iy < ny and 0 <= ix < nx and grid.free[iy, ix]):
        raise ValueError(f"goal {goal} is not in free space")
    phi = np.ones(grid.shape)
    phi[iy, ix] = -1.0
    masked = np.ma.MaskedArray(phi, mask=~grid.free)
    if keep_clear_m > 0:
        speed = np.clip(clearance(grid) / keep_clear_m, 0.15, 1.0)
        dist = skfmm.travel_time(masked, speed, dx=grid.cell)
    else:
        dist = skfmm.distance(masked, dx=grid.cell)
    values = np.ma.filled(dist.astype(float), np.inf)
    values = np.where(grid.free, np.abs(values), np.inf)
    # fmm measures from the zero contour around the goal cell; add the half cell back
    values = values + grid.cell / 2
    values[iy, ix] = 0.0
    # Cells not connected to the goal come back masked or as garbage: mark them unreachable.
    values[~np.isfinite(values)] = np.inf
    return GeodesicField(grid=grid, distance=values, goal=goal)
