"""Waypoints of the robot experiments: where on a map the routes of ``vgm navigate-eval`` and
``vgm durability`` run, unless given.

A and C at the two ends of the longest route through the drivable region (a double sweep of
geodesic distances), B the point farthest from both, each with some clearance, and every leg
checked with the robot's own A* (:func:`robot_agent.astar`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from fleet.mapdb import MapDatabase, Occupancy


def geodesic_m(occupancy: Occupancy, source_xy) -> np.ndarray:
    """(rows, cols) 8-connected route length in metres from ``source_xy`` over drivable cells (inf elsewhere)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    free = occupancy.codes == Occupancy.DRIVABLE
    rows, cols = free.shape
    index = np.full(free.shape, -1, np.int64)
    index[free] = np.arange(int(free.sum()))
    heads, tails, weights = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each undirected 8-neighbour pair once
        lo, hi = max(0, -dc), cols - max(0, dc)
        both = free[: rows - dr, lo:hi] & free[dr:, lo + dc : hi + dc]
        if dr and dc:  # no corner cutting, as A* plans
            both &= free[dr:, lo:hi] & free[: rows - dr, lo + dc : hi + dc]
        r, c = np.nonzero(both)
        heads.append(index[r, c + lo])
        tails.append(index[r + dr, c + lo + dc])
        weights.append(np.full(len(r), math.hypot(dr, dc) * occupancy.resolution_m))
    n = int(free.sum())
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(heads), np.concatenate(tails))), shape=(n, n))
    source = occupancy.world2cell(np.asarray(source_xy, np.float64)[None])[0]
    if not (0 <= source[0] < rows and 0 <= source[1] < cols and free[source[0], source[1]]):
        raise ValueError(f"waypoint {tuple(source_xy)} is not on drivable space")
    distance = dijkstra(graph.tocsr(), directed=False, indices=int(index[source[0], source[1]]))
    out = np.full(free.shape, np.inf)
    out[free] = distance
    return out


OPEN_CLEARANCE_M = 0.6  # waypoints lie this far inside drivable space, preferably in its widely joined part
OPEN_SHARE = 0.6  # ... unless keeping to that part shortens the A-C route below this share


def pick_waypoints(db: MapDatabase, given: dict[str, tuple[float, float]] | None = None) -> dict[str, tuple]:
    """Waypoints ``A``, ``B``, ``C`` (those in ``given`` kept): A and C far apart along drivable routes, B far
    from both, each at least ``min(OPEN_CLEARANCE_M, half the widest clearance)`` inside drivable space, and
    all joined by A*.

    They are picked in the largest part that passages that wide join (corridors and halls, not the rooms
    behind doors, which a 0.4 m template grid cannot guide a robot through reliably), unless that part's
    A-C route is under ``OPEN_SHARE`` of the whole floor's (a flat where every passage is a door).

    Raises:
        ValueError: a given waypoint is off drivable space, or A* finds no route between two of them.
    """
    from robot_agent import NoPath, astar

    occ = db.occupancy
    free = occ.codes == Occupancy.DRIVABLE
    if not free.any():
        raise ValueError(f"map {db.map_id} has no drivable cells")
    clearance = occ.clearance_m
    candidates = free & (clearance >= min(OPEN_CLEARANCE_M, 0.5 * float(clearance.max())))
    points, span = _far_apart(occ, candidates, given)
    count, labels = cv2.connectedComponents(candidates.astype(np.uint8), connectivity=8)
    if count > 2:
        sizes = np.bincount(labels[candidates])
        largest = labels == int(np.argmax(sizes[1:]) + 1)
        open_points, open_span = _far_apart(occ, largest, given)
        if open_span >= OPEN_SHARE * span:
            points = open_points
    for a, b in (("A", "C"), ("B", "C"), ("A", "B")):
        try:
            astar(occ, points[a], points[b])
        except NoPath as error:
            raise ValueError(f"waypoints {a} and {b}: {error}") from None
    return {name: (round(points[name][0], 3), round(points[name][1], 3)) for name in sorted(points)}


def _far_apart(occupancy: Occupancy, candidates: np.ndarray, given: dict | None) -> tuple[dict, float]:
    """A, C at the ends of the longest route among ``candidates`` (a double sweep), B farthest from both
    (given ones kept); and the A-C route length."""
    points = dict(given or {})
    cells = np.argwhere(candidates)
    xy = occupancy.cell2world(cells)

    def farthest(score: np.ndarray) -> tuple[float, float]:
        values = score[cells[:, 0], cells[:, 1]]
        values = np.where(np.isfinite(values), values, -np.inf)
        return tuple(float(v) for v in xy[int(np.argmax(values))])

    if "A" not in points:
        seed = xy[int(np.argmin(np.linalg.norm(xy - xy.mean(axis=0), axis=1)))]
        points["A"] = farthest(geodesic_m(occupancy, seed))
    from_a = geodesic_m(occupancy, points["A"])
    if "C" not in points:
        points["C"] = farthest(from_a)
    from_c = geodesic_m(occupancy, points["C"])
    if "B" not in points:
        points["B"] = farthest(np.minimum(from_a, from_c))
    c = occupancy.world2cell(np.asarray(points["C"])[None])[0]
    return points, float(from_a[c[0], c[1]])


def start_pose(db: MapDatabase, here, towards) -> tuple[float, float, float]:
    """A pose at ``here`` facing along the A* route to ``towards`` (about 1 m ahead)."""
    from robot_agent import astar

    route = astar(db.occupancy, here, towards)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    ahead = route[min(int(np.searchsorted(along, 1.0)), len(route) - 1)]
    return (float(here[0]), float(here[1]), math.atan2(ahead[1] - here[1], ahead[0] - here[0]))


def route_length(db: MapDatabase, names: list[str], points: dict) -> float:
    """Metres of the A* routes through the waypoints ``names`` in order (``points``: name -> (x, y))."""
    from robot_agent import astar

    total = 0.0
    for a, b in zip(names, names[1:]):
        route = astar(db.occupancy, points[a], points[b])
        total += float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    return total
