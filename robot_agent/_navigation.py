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
import weakref
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from fleet.mapdb import Occupancy


class NoPath(ValueError):
    """Start or goal is not drivable, or no drivable route joins them."""


WALL_MARGIN_M = 0.4  # routes keep this much room beyond the robot's radius from obstacles where they can
WALL_COST = 2.0  # a step at the edge of drivable space costs this much more than one WALL_MARGIN_M away


def astar(occupancy: Occupancy, start_xy, goal_xy) -> np.ndarray:
    """A short 8-connected route over drivable cells, (K, 2) world points from ``start_xy`` to ``goal_xy``.

    A step costs its length times ``1 + WALL_COST * (1 - d / WALL_MARGIN_M)`` within ``WALL_MARGIN_M``
    of the drivable space's edge (``d`` from it), its length beyond: routes keep to the middle of
    corridors and doors, so a pose error of a few decimetres does not touch a wall.

    The search runs on cells twice the occupancy's size, each drivable where all four of its cells
    are (a quarter of the cells, so a quarter of the time: a fleet's robots replan at every goal);
    the DWA follows the route a metre ahead, so it needs no finer one. Where that grid has no route
    (a passage narrower than a coarse cell, or start or goal too near a wall), the search runs on
    the occupancy itself. Diagonal steps never cut a blocked corner.

    Raises:
        NoPath: start or goal off drivable space, or not connected.
    """
    start_xy, goal_xy = np.asarray(start_xy, np.float64)[:2], np.asarray(goal_xy, np.float64)[:2]
    start, goal = (tuple(int(v) for v in occupancy.world2cell(xy[None])[0]) for xy in (start_xy, goal_xy))
    rows, cols = occupancy.codes.shape
    for name, (r, c), xy in (("start", start, start_xy), ("goal", goal, goal_xy)):
        if not (0 <= r < rows and 0 <= c < cols and occupancy.codes[r, c] == Occupancy.DRIVABLE):
            raise NoPath(f"{name} ({xy[0]:.2f}, {xy[1]:.2f}) is not on drivable space")
    grids = _grids(occupancy)
    cells = _search(grids.coarse, (start[0] // 2, start[1] // 2), (goal[0] // 2, goal[1] // 2))
    if cells is not None:
        centres = occupancy.cell2world(2 * cells + 0.5)  # coarse (r, c) -> the middle of its four cells
    else:
        cells = _search(grids.fine, start, goal)
        if cells is None:
            raise NoPath(f"no drivable route from ({start_xy[0]:.2f}, {start_xy[1]:.2f}) to "
                         f"({goal_xy[0]:.2f}, {goal_xy[1]:.2f})")
        centres = occupancy.cell2world(cells)
    return np.concatenate([start_xy[None], centres, goal_xy[None]])


@dataclass(frozen=True)
class _Grid:
    """One grid A* searches, flattened with a blocked border for the search loop."""

    passable: np.ndarray  # (R, C) bool
    width: int  # C + 2: a row of the flattened grid
    open_cell: list  # passable, flattened
    factor: list  # 1 + the wall cost of a step into each cell, flattened


def _grid(passable: np.ndarray, clearance_m: np.ndarray, cell_m: float) -> _Grid:
    """``passable`` (R, C) with its cells' clearance (see :func:`astar` for the cost)."""
    extra = WALL_COST * np.clip(1.0 - (clearance_m - 0.5 * cell_m) / WALL_MARGIN_M, 0.0, 1.0)
    # Plain Python lists over flat cell indices: numpy's per-element indexing would triple the
    # time of the search loop.
    return _Grid(passable, passable.shape[1] + 2, np.pad(passable, 1).ravel().tolist(),
                 (1.0 + np.pad(extra, 1)).ravel().tolist())


class _Grids:
    """The coarse grid of an occupancy and, when first needed, its own cells, ready to search."""

    def __init__(self, occupancy: Occupancy):
        free = occupancy.codes == Occupancy.DRIVABLE
        rows, cols = free.shape
        coarse = free[: rows // 2 * 2, : cols // 2 * 2].reshape(rows // 2, 2, cols // 2, 2).all(axis=(1, 3))
        cell_m = 2 * occupancy.resolution_m
        self.coarse = _grid(coarse, cv2.distanceTransform(coarse.astype(np.uint8), cv2.DIST_L2, 5) * cell_m, cell_m)
        # Not the occupancy itself: the cache below must not keep it alive.
        self._fine = (free, occupancy.clearance_m, occupancy.resolution_m)

    @cached_property
    def fine(self) -> _Grid:
        return _grid(*self._fine)


_GRIDS: dict[int, tuple[weakref.ref, _Grids]] = {}


def _grids(occupancy: Occupancy) -> _Grids:
    """``occupancy``'s grids, prepared once and shared while it lives: every robot of a fleet plans on
    the same map, at every goal, and the preparation was a third of a plan's time."""
    key = id(occupancy)
    entry = _GRIDS.get(key)
    if entry is None or entry[0]() is not occupancy:
        entry = (weakref.ref(occupancy, lambda _, key=key: _GRIDS.pop(key, None)), _Grids(occupancy))
        _GRIDS[key] = entry
    return entry[1]


def _search(grid: _Grid, start: tuple[int, int], goal: tuple[int, int]) -> np.ndarray | None:
    """A* with the octile heuristic over ``grid``: the (K, 2) cells from ``start`` to ``goal``, or None if
    either is blocked or they are not joined. A step into a cell costs its length times the cell's
    factor (>= 1), so the heuristic stays admissible."""
    rows, cols = grid.passable.shape
    for r, c in (start, goal):
        if not (0 <= r < rows and 0 <= c < cols and grid.passable[r, c]):
            return None
    width, open_cell, factor = grid.width, grid.open_cell, grid.factor
    source, target = (start[0] + 1) * width + start[1] + 1, (goal[0] + 1) * width + goal[1] + 1
    goal_r, goal_c = divmod(target, width)
    straight = [(-width, 0, 0), (width, 0, 0), (-1, 0, 0), (1, 0, 0)]
    diagonal = [(-width - 1, -width, -1), (-width + 1, -width, 1), (width - 1, width, -1), (width + 1, width, 1)]
    root2, octile = math.sqrt(2), math.sqrt(2) - 2
    cost = {source: 0.0}
    parent = {source: source}
    frontier = [(0.0, 0.0, source)]
    while frontier:
        _, g, cell = heapq.heappop(frontier)
        if cell == target:
            break
        if g > cost[cell]:
            continue
        for moves, step in ((straight, 1.0), (diagonal, root2)):
            for offset, side_a, side_b in moves:
                near = cell + offset
                if not open_cell[near] or (side_a and not (open_cell[cell + side_a] and open_cell[cell + side_b])):
                    continue
                ng = g + step * factor[near]
                if ng < cost.get(near, math.inf):
                    cost[near] = ng
                    parent[near] = cell
                    r, c = divmod(near, width)
                    dr, dc = abs(r - goal_r), abs(c - goal_c)  # octile distance: exact on an empty grid
                    heapq.heappush(frontier, (ng + dr + dc + octile * min(dr, dc), ng, near))
    if target not in cost:
        return None
    path = [target]
    while path[-1] != source:
        path.append(parent[path[-1]])
    flat = np.array(path[::-1])
    return np.stack([flat // width - 1, flat % width - 1], axis=1)


def astar_cells(occupancy: Occupancy, start_cell: tuple[int, int], goal_cell: tuple[int, int]) -> np.ndarray | None:
    """A* on the occupancy's own cells only (what :func:`astar` falls back to): the (K, 2) cells from
    ``start_cell`` to ``goal_cell``, or None if they are not joined. Public so that
    ``bench/agent_cost.py`` can time the fallback alone."""
    return _search(_grids(occupancy).fine, start_cell, goal_cell)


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
        self.clearance_m = occupancy.clearance_m

    def window(self, velocity) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reachable ``vx``, ``vy``, ``omega`` samples from the current body ``velocity``."""
        lim, dt = self.limits, self.period_s
        vx, vy, w = velocity
        spread = np.linspace(-dt, dt, self.samples)

        def axis(v, accel, bound):
            clipped = np.clip(v + accel * spread, -bound, bound)
            return clipped[np.concatenate([[True], np.diff(clipped) > 0])]  # sorted: drop the clipped repeats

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
        x, y, theta = (float(v) for v in pose)
        target = self._lookahead(np.array([x, y]), route)
        steps = max(1, int(round(self.horizon_s / self.period_s)))
        xs, ys = (a.reshape(len(candidates), steps) for a in self._roll(x, y, theta, vxs, vys, ws, steps))
        speed = np.hypot(candidates[:, 0], candidates[:, 1])
        reachable = speed <= lim.max_speed + 1e-9
        candidates, speed, xs, ys = candidates[reachable], speed[reachable], xs[reachable], ys[reachable]
        clearance = self._clearance(xs, ys)  # (M,), -inf where a roll-out leaves drivable space
        safe = np.isfinite(clearance)
        if not safe.any():
            return self.brake(velocity)
        progress = math.hypot(x - target[0], y - target[1]) - np.hypot(xs[:, -1] - target[0], ys[:, -1] - target[1])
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

    def _roll(self, x, y, theta, vxs, vys, ws, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """World x and y, each (VX, VY, W, steps), of every velocity of the grid ``vxs x vys x ws`` held
        for ``steps`` periods. The heading depends on omega alone, so the trigonometry is done once per omega.
        Each period moves along the heading at its start, as the simulated base does (``sim_fleet._kinematics``)."""
        heading = theta + ws[:, None] * (np.arange(steps) * self.period_s)  # (W, steps)
        cos_sum = np.cumsum(np.cos(heading), axis=1) * self.period_s
        sin_sum = np.cumsum(np.sin(heading), axis=1) * self.period_s
        vx, vy = vxs[:, None, None, None], vys[None, :, None, None]
        return x + vx * cos_sum - vy * sin_sum, y + vx * sin_sum + vy * cos_sum

    def _clearance(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """(M,) the least clearance along each roll-out (``xs``, ``ys``: (M, steps)); -inf if it leaves
        drivable space (beyond the grid too)."""
        least = self.occupancy.sample(self.clearance_m, xs, ys).min(axis=1)
        return np.where(least > 0, least, -np.inf)
