"""Navigation on the map's occupancy grid: A* for the route, a dynamic window (DWA) for the next command.

The occupancy's ``DRIVABLE`` cells are where the robot's centre may be (free space
already eroded by the robot radius, :mod:`map_builder._occupancy`), so A* plans
for a point. The DWA samples body velocities ``(vx, vy, omega)`` of an
omnidirectional base inside what the acceleration limits reach in one control
period, rolls each forward, drops those that leave drivable space, and takes the
best by progress along the route, clearance and speed. Its commands never exceed
the limits (paper Table IV: 1.0 m/s, 1.0 m/s^2, 1.0 rad/s, 1.0 rad/s^2).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np

from fleet.mapdb import Occupancy

_MOVES = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
          (-1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)), (1, 1, math.sqrt(2))]


class NoPath(ValueError):
    """Start or goal is not drivable, or no drivable route joins them."""


def astar(occupancy: Occupancy, start_xy, goal_xy) -> np.ndarray:
    """The shortest 8-connected route over drivable cells, (K, 2) world points from start to goal.

    Raises:
        NoPath: start or goal off drivable space, or not connected.
    """
    free = occupancy.codes == Occupancy.DRIVABLE
    start = tuple(int(v) for v in occupancy.world2cell(np.asarray(start_xy, np.float64)[None])[0])
    goal = tuple(int(v) for v in occupancy.world2cell(np.asarray(goal_xy, np.float64)[None])[0])
    rows, cols = free.shape
    for name, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < rows and 0 <= c < cols and free[r, c]):
            raise NoPath(f"{name} {start_xy if name == 'start' else goal_xy} is not on drivable space")

    def heuristic(r, c):  # octile distance: exact on an empty 8-connected grid
        dr, dc = abs(r - goal[0]), abs(c - goal[1])
        return (dr + dc) + (math.sqrt(2) - 2) * min(dr, dc)

    cost = np.full(free.shape, np.inf)
    parent = np.full(free.shape + (2,), -1, np.int32)
    cost[start] = 0.0
    frontier = [(heuristic(*start), 0.0, start)]
    while frontier:
        _, g, (r, c) = heapq.heappop(frontier)
        if (r, c) == goal:
            break
        if g > cost[r, c]:
            continue
        for dr, dc, step in _MOVES:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols and free[nr, nc]):
                continue
            if dr and dc and not (free[r + dr, c] and free[r, c + dc]):  # no corner cutting
                continue
            ng = g + step
            if ng < cost[nr, nc]:
                cost[nr, nc] = ng
                parent[nr, nc] = (r, c)
                heapq.heappush(frontier, (ng + heuristic(nr, nc), ng, (nr, nc)))
    if not np.isfinite(cost[goal]):
        raise NoPath(f"no drivable route from {start_xy} to {goal_xy}")
    cells = [goal]
    while cells[-1] != start:
        cells.append(tuple(parent[cells[-1]]))
    return occupancy.cell2world(np.array(cells[::-1]))


@dataclass(frozen=True)
class Limits:
    """Table IV."""

    max_speed: float = 1.0  # m/s, of the (vx, vy) vector
    max_accel: float = 1.0  # m/s^2
    max_yaw_rate: float = 1.0  # rad/s
    max_yaw_accel: float = 1.0  # rad/s^2


class DwaPlanner:
    """Dynamic window approach for an omnidirectional base on an occupancy grid.

    Args:
        occupancy: the map's grid; a roll-out must stay on drivable cells.
        limits: speed and acceleration limits.
        period_s: control period (the window is what the accelerations reach in it).
        horizon_s: how far each candidate is rolled forward.
    """

    def __init__(self, occupancy: Occupancy, limits: Limits = Limits(), *, period_s: float = 0.1,
                 horizon_s: float = 1.5, samples: int = 7):
        self.occupancy = occupancy
        self.limits = limits
        self.period_s = period_s
        self.horizon_s = horizon_s
        self.samples = samples
        free = (occupancy.codes == Occupancy.DRIVABLE).astype(np.uint8)
        self.clearance_m = cv2.distanceTransform(free, cv2.DIST_L2, 5) * occupancy.resolution_m

    def window(self, velocity) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reachable ``vx``, ``vy``, ``omega`` samples from the current body ``velocity``."""
        lim, dt = self.limits, self.period_s
        vx, vy, w = velocity

        def axis(v, accel, bound):
            return np.unique(np.clip(np.linspace(v - accel * dt, v + accel * dt, self.samples), -bound, bound))

        return axis(vx, lim.max_accel, lim.max_speed), axis(vy, lim.max_accel, lim.max_speed), \
            axis(w, lim.max_yaw_accel, lim.max_yaw_rate)

    def command(self, pose, velocity, route: np.ndarray, *, speed_limit: float | None = None) -> np.ndarray:
        """The body velocity ``(vx, vy, omega)`` to send now, towards ``route`` (K, 2); zeros if none is safe.

        ``speed_limit`` lowers the speed cap (e.g. :func:`allowed_speed` when uncertain); the
        command then also respects the deceleration limit on its way down.
        """
        lim = self.limits
        cap = lim.max_speed if speed_limit is None else min(max(speed_limit, 0.0), lim.max_speed)
        vxs, vys, ws = self.window(velocity)
        candidates = np.stack(np.meshgrid(vxs, vys, ws, indexing="ij"), axis=-1).reshape(-1, 3)
        speed = np.hypot(candidates[:, 0], candidates[:, 1])
        candidates, speed = candidates[speed <= lim.max_speed + 1e-9], speed[speed <= lim.max_speed + 1e-9]
        x, y, theta = (float(v) for v in pose)
        target = self._lookahead(np.array([x, y]), route)
        steps = max(1, int(round(self.horizon_s / self.period_s)))
        paths = self._roll(x, y, theta, candidates, steps)  # (M, steps, 3)
        clearance = self._clearance(paths)  # (M,), -inf where a roll-out leaves drivable space
        safe = np.isfinite(clearance)
        if not safe.any():
            return self.brake(velocity)
        progress = np.linalg.norm(np.array([x, y]) - target) - np.linalg.norm(paths[:, -1, :2] - target, axis=1)
        score = (2.0 * progress + 0.3 * np.minimum(clearance, 1.0) + 0.1 * speed
                 - 10.0 * np.maximum(0.0, speed - cap))
        score[~safe] = -np.inf
        return candidates[int(np.argmax(score))].copy()

    def brake(self, velocity) -> np.ndarray:
        """As fast a stop as the limits allow."""
        lim, dt = self.limits, self.period_s
        vx, vy, w = velocity
        return np.array([np.sign(vx) * max(abs(vx) - lim.max_accel * dt, 0.0),
                         np.sign(vy) * max(abs(vy) - lim.max_accel * dt, 0.0),
                         np.sign(w) * max(abs(w) - lim.max_yaw_accel * dt, 0.0)])

    def _lookahead(self, xy: np.ndarray, route: np.ndarray, distance: float = 1.0) -> np.ndarray:
        route = np.asarray(route, np.float64)
        if len(route) == 0:
            return xy
        nearest = int(np.argmin(np.linalg.norm(route - xy, axis=1)))
        ahead = route[nearest:]
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ahead, axis=0), axis=1))])
        return ahead[min(int(np.searchsorted(along, distance)), len(ahead) - 1)]

    def _roll(self, x, y, theta, candidates: np.ndarray, steps: int) -> np.ndarray:
        """(M, steps, 3) poses of each (M, 3) body-velocity candidate held for ``steps`` periods."""
        t = np.arange(1, steps + 1) * self.period_s
        vx, vy, w = (candidates[:, i : i + 1] for i in range(3))
        th = theta + w * t  # heading at each step
        dx = (vx * np.cos(th) - vy * np.sin(th)) * self.period_s
        dy = (vx * np.sin(th) + vy * np.cos(th)) * self.period_s
        return np.stack([x + np.cumsum(dx, axis=1), y + np.cumsum(dy, axis=1), th], axis=-1)

    def _clearance(self, paths: np.ndarray) -> np.ndarray:
        """(M,) the least clearance along each roll-out; -inf if it leaves drivable space."""
        cells = self.occupancy.world2cell(paths[..., :2].reshape(-1, 2))
        rows, cols = self.clearance_m.shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < rows) & (cells[:, 1] >= 0) & (cells[:, 1] < cols)
        values = np.full(len(cells), -np.inf)
        values[inside] = self.clearance_m[cells[inside, 0], cells[inside, 1]]
        values[values <= 0] = -np.inf
        return values.reshape(paths.shape[:2]).min(axis=1)
