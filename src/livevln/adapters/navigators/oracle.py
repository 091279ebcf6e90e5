"""The embedded navigator: an oracle that follows the geodesic field from the pose it observes."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from livevln.core.units import STOP, ActionUnit, Kind, merge_runs
from livevln.core.validation import require_finite
from livevln.core.variants import NavigatorPreset
from livevln.ports.navigator import NavReply, NavRequest
from livevln.world.navmesh import GeodesicField, clearance
from livevln.world.sim import Pose, World, wrap


@dataclass(frozen=True, slots=True)
class OracleConfig:
    """Perception noise on the observed pose, and how the oracle plans and stops."""

    pose_noise_m: float = 0.12  # standard deviation of the position estimate
    yaw_noise_deg: float = 4.0  # standard deviation of the heading estimate
    goal_noise_m: float = 1.2  # per-episode error in where it believes the goal is (grounding)
    noise_time_s: float = 4.0  # the estimate's error decorrelates over this time
    stop_radius_m: float = 1.0  # STOP once the predicted pose is this close (geodesic) to goal
    lookahead_m: float = 0.75  # aim at the point this far along the shortest path

    def __post_init__(self) -> None:
        require_finite(self, "oracle")


class OracleNavigator:
    """Emits ``horizon`` units per call in the preset's grammar, planned from the pose it
    observes (with noise) advanced by ``pending``: a stale plan costs what it costs a robot."""

    def __init__(self, world: World, field: GeodesicField, preset: NavigatorPreset,
                 config: OracleConfig = OracleConfig(), seed: int = 0,
                 plan: GeodesicField | None = None) -> None:
        self.world = world
        self.field = field  # shortest distance to the goal: when to stop
        self.plan = plan or field  # the field it follows (may keep clear of walls)
        self.preset = preset
        self.config = config
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self._rng = random.Random(f"oracle:{self.seed}")
        self._error = (0.0, 0.0, 0.0)
        self._t_error: float | None = None

    def estimate(self, pose: Pose, t: float) -> Pose:
        """The observed pose with a slowly varying error (Ornstein-Uhlenbeck in time): what
        a localiser or a VLM's spatial reading gets wrong stays wrong for a few seconds."""
        c = self.config
        sigma = (c.pose_noise_m, c.pose_noise_m, math.radians(c.yaw_noise_deg))
        if self._t_error is None:
            keep = 0.0
        else:
            keep = math.exp(-max(0.0, t - self._t_error) / max(c.noise_time_s, 1e-6))
        fresh = math.sqrt(max(0.0, 1.0 - keep * keep))
        self._error = tuple(  # type: ignore[assignment]
            e * keep + fresh * self._rng.gauss(0.0, s) for e, s in zip(self._error, sigma,
                                                                         strict=True))
        self._t_error = t
        ex, ey, eyaw = self._error
        return self._snap(Pose(pose.x + ex, pose.y + ey, wrap(pose.yaw + eyaw)))

    def _snap(self, pose: Pose) -> Pose:
        """A localiser never puts the robot inside furniture: move to the nearest free cell."""
        grid = self.world.grid
        if grid.is_free(pose.x, pose.y):
            return pose
        iy, ix = grid.index(pose.x, pose.y)
        ny, nx = grid.shape
        for r in range(1, 20):
            cells = [(jy, jx)
                     for jy in range(iy - r, iy + r + 1) for jx in range(ix - r, ix + r + 1)
                     if 0 <= jy < ny and 0 <= jx < nx and grid.free[jy, jx]]
            if cells:
                jy, jx = min(cells, key=lambda c: (c[0] - iy) ** 2 + (c[1] - ix) ** 2)
                x, y = grid.centre(jy, jx)
                return Pose(x, y, pose.yaw)
        return pose

    def predict(self, pose: Pose, request: NavRequest) -> Pose:
        """The pose after the pending units, the first one already ``progress`` done."""
        for i, unit in enumerate(request.pending):
            remaining = 1.0 - request.progress if i == 0 else 1.0
            pose = self.world.planned(pose, unit, remaining)
        return pose

    def next_primitive(self, pose: Pose, bumped: bool = False) -> ActionUnit:
        """Greedy step along the planning field; ``bumped``: the robot's last forward step hit
        something (its bumper or odometry says so), so do not push forward again."""
        remaining = self.field(pose.x, pose.y)
        near = 2 * self.config.stop_radius_m
        if remaining < self.config.stop_radius_m or (bumped and remaining < near):
            return STOP  # there, or blocked close enough: a navigator does not push into walls
        x, y = pose.x, pose.y
        travelled = 0.0
        while travelled < self.config.lookahead_m:
            nx, ny = self.plan.gradient_step(x, y, 0.1)
            step = math.hypot(nx - x, ny - y)
            if step < 1e-6:
                break
            travelled += step
            x, y = nx, ny
        if travelled < 1e-6:
            return ActionUnit(Kind.TURN_LEFT)  # no way down from here: look around
        error = wrap(math.atan2(y - pose.y, x - pose.x) - pose.yaw)
        # Turn only when the error exceeds most of a turn step: no left-right dithering.
        tolerance = 0.75 * math.radians(self.world.steps.turn_deg)
        if abs(error) <= tolerance and not bumped:
            _, blocked = self.world.move(pose, self.world.steps.forward_m)
            if not blocked:
                return ActionUnit(Kind.FORWARD)
        return ActionUnit(Kind.TURN_LEFT if error > 0 else Kind.TURN_RIGHT)

    def infer(self, request: NavRequest) -> NavReply:
        frame = request.observation.frame
        pose = self.predict(self.estimate(frame["pose"], request.observation.t), request)
        prims: list[ActionUnit] = []
        limit = self.preset.horizon * self.preset.max_merge
        # The bumper is a fact about now whatever is still pending: the plan must not push on.
        bumped = bool(frame.get("bumped", False))
        while len(prims) < limit:
            prim = self.next_primitive(pose, bumped)
            bumped = False
            prims.append(prim)
            if prim.is_stop:
                break
            pose = self.world.planned(pose, prim)
        units = merge_runs(prims, self.preset.max_merge)[: self.preset.horizon]
        return NavReply(round=request.round, units=tuple(units))


def perceived_goal(world: World, field: GeodesicField, noise_m: float, seed: int
                   ) -> tuple[float, float]:
    """Where a navigator with grounding error believes the goal is: the true goal moved by a
    seeded Gaussian offset, snapped to the nearest reachable free point."""
    if noise_m <= 0:
        return field.goal
    rng = random.Random(f"goal:{seed}")
    gx = field.goal[0] + rng.gauss(0.0, noise_m)
    gy = field.goal[1] + rng.gauss(0.0, noise_m)
    grid = world.grid
    room = clearance(grid) >= 0.25  # somewhere a robot can actually stand and turn
    iy, ix = grid.index(gx, gy)
    ny, nx = grid.shape
    for radius in range(0, max(ny, nx)):
        best: tuple[float, float, float] | None = None
        for jy in range(iy - radius, iy + radius + 1):
            for jx in range(ix - radius, ix + radius + 1):
                if (0 <= jy < ny and 0 <= jx < nx and room[jy, jx]
                        and math.isfinite(field.distance[jy, jx])):
                    cx, cy = grid.centre(jy, jx)
                    d = math.hypot(cx - gx, cy - gy)
                    if best is None or d < best[0]:
                        best = (d, cx, cy)
        if best is not None:
            return (best[1], best[2])
    return field.goal

