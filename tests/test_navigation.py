"""A* on a real map's occupancy, and DWA commands that stay inside the limits and reach the goal."""

import math

import numpy as np
import pytest

from fleet.config import load_config
from fleet.mapdb import Occupancy
from robot_agent import DwaPlanner, Limits, NoPath, astar


@pytest.fixture(scope="module")
def floor_occupancy():
    from map_builder import build_occupancy, generate_floor

    config = load_config()
    return build_occupancy(generate_floor(seed=0), config.robot, config.occupancy)


def _far_apart_drivable(occupancy, rng):
    cells = np.argwhere(occupancy.codes == Occupancy.DRIVABLE)
    xy = occupancy.cell2world(cells)
    start = xy[rng.integers(len(xy))]
    goal = xy[np.argmax(np.linalg.norm(xy - start, axis=1))]
    return start, goal


def test_astar_routes_across_the_floor_through_drivable_cells(floor_occupancy):
    occ = floor_occupancy
    start, goal = _far_apart_drivable(occ, np.random.default_rng(0))
    route = astar(occ, start, goal)
    assert np.allclose(route[0], start) and np.allclose(route[-1], goal)
    assert np.all(occ.drivable_at(route))
    # Every step drivable along its length, not only at its ends.
    along = route[:-1, None] + np.linspace(0, 1, 9)[None, :, None] * np.diff(route, axis=0)[:, None]
    assert np.all(occ.drivable_at(along.reshape(-1, 2)))
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert np.all(steps <= 2 * occ.resolution_m * math.sqrt(2) + 1e-9)  # 8-connected on cells of twice the size
    length = steps.sum()
    assert np.linalg.norm(goal - start) <= length < 3 * np.linalg.norm(goal - start)
    with pytest.raises(NoPath, match="not on drivable"):
        astar(occ, start, (-100.0, -100.0))


def _fine_optimum(occ, start, goal):
    """The shortest 8-connected route length on the occupancy's own cells (no corner cutting), by
    scipy's Dijkstra: the reference for A*."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    free = np.pad(occ.codes == Occupancy.DRIVABLE, 1)  # a blocked border: no move leaves the grid
    rows, cols = free.shape
    inner = np.arange(rows * cols).reshape(rows, cols)[1:-1, 1:-1]
    src, dst, weight = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # the other four are these reversed
        ok = free[1:-1, 1:-1] & free[1 + dr:rows - 1 + dr, 1 + dc:cols - 1 + dc]
        if dr and dc:
            ok &= free[1 + dr:rows - 1 + dr, 1:-1] & free[1:-1, 1 + dc:cols - 1 + dc]
        src.append(inner[ok])
        dst.append(inner[ok] + dr * cols + dc)
        weight.append(np.full(ok.sum(), math.hypot(dr, dc)))
    graph = coo_matrix((np.concatenate(weight), (np.concatenate(src), np.concatenate(dst))), shape=(rows * cols,) * 2)
    (r0, c0), (r1, c1) = occ.world2cell(np.array([start, goal])) + 1
    return dijkstra(graph.tocsr(), directed=False, indices=r0 * cols + c0)[r1 * cols + c1] * occ.resolution_m


def test_astar_routes_are_not_much_longer_than_the_shortest(floor_occupancy):
    occ = floor_occupancy
    rng = np.random.default_rng(3)
    cells = np.argwhere(occ.codes == Occupancy.DRIVABLE)
    xy = occ.cell2world(cells)
    for _ in range(4):
        start, goal = xy[rng.integers(len(xy))], xy[rng.integers(len(xy))]
        length = np.linalg.norm(np.diff(astar(occ, start, goal), axis=0), axis=1).sum()
        shortest = _fine_optimum(occ, start, goal)
        assert shortest - 1e-9 <= length <= 1.25 * shortest + 4 * occ.resolution_m  # they keep off the walls


def test_astar_keeps_off_the_walls_where_there_is_room():
    codes = np.full((60, 200), Occupancy.OBSTACLE, np.uint8)
    codes[10:50] = Occupancy.DRIVABLE  # a corridor: drivable y from 0.5 to 2.5 m
    occ = Occupancy(codes, (0.0, 0.0), 0.05)
    route = astar(occ, (0.5, 0.6), (9.5, 0.6))  # both ends 0.1 m from the edge
    middle = route[len(route) // 3: 2 * len(route) // 3]
    assert np.all(middle[:, 1] - 0.5 >= 0.3)  # the shortest route would run along the edge
    length = np.linalg.norm(np.diff(route, axis=0), axis=1).sum()
    assert length < 9.0 * 1.1


def test_astar_takes_a_passage_too_narrow_for_the_coarse_grid():
    codes = np.full((40, 41), Occupancy.DRIVABLE, np.uint8)
    codes[20, :] = Occupancy.OBSTACLE  # a wall across the floor ...
    codes[19:22, 21] = Occupancy.DRIVABLE  # ... with a gap one cell wide (and no coarse cell all drivable in it)
    occ = Occupancy(codes, (0.0, 0.0), 0.05)
    route = astar(occ, (0.3, 0.3), (1.8, 1.8))
    assert np.all(occ.drivable_at(route))
    crossing = route[np.argmin(np.abs(route[:, 1] - 1.025))]
    assert occ.world2cell(crossing[None])[0, 1] == 21
    codes[20, 21] = Occupancy.OBSTACLE
    with pytest.raises(NoPath, match="no drivable route"):
        astar(Occupancy(codes, (0.0, 0.0), 0.05), (0.3, 0.3), (1.8, 1.8))


def test_dwa_never_commands_past_the_limits(floor_occupancy):
    limits = Limits()
    planner = DwaPlanner(floor_occupancy, limits, samples=5)
    rng = np.random.default_rng(1)
    cells = np.argwhere(floor_occupancy.codes == Occupancy.DRIVABLE)
    xy = floor_occupancy.cell2world(cells)
    for _ in range(60):
        pose = np.array([*xy[rng.integers(len(xy))], rng.uniform(-math.pi, math.pi)])
        velocity = rng.uniform(-1, 1, 3) * [0.7, 0.7, 1.0]
        route = xy[rng.integers(len(xy), size=2)]
        command = planner.command(pose, velocity, route, speed_limit=rng.choice([None, 0.3]))
        assert math.hypot(command[0], command[1]) <= limits.max_speed + 1e-9
        assert abs(command[2]) <= limits.max_yaw_rate + 1e-9
        dv = np.abs(command - velocity) / planner.period_s
        assert dv[0] <= limits.max_accel + 1e-6 and dv[1] <= limits.max_accel + 1e-6
        assert dv[2] <= limits.max_yaw_accel + 1e-6


def test_dwa_follows_an_astar_route_to_its_goal(floor_occupancy):
    occ = floor_occupancy
    rng = np.random.default_rng(2)
    cells = np.argwhere(occ.codes == Occupancy.DRIVABLE)
    xy = occ.cell2world(cells)
    start = xy[rng.integers(len(xy))]
    # A goal 4-6 m away that A* joins to the start (a cell behind a closed door is not).
    for goal in xy[rng.permutation(len(xy))[:200]]:
        if 4.0 < np.linalg.norm(goal - start) < 6.0:
            try:
                route = astar(occ, start, goal)
                break
            except NoPath:
                continue
    else:
        pytest.fail(f"no drivable goal 4-6 m from {start} is joined to it")
    assert np.allclose(route[0], start) and np.allclose(route[-1], goal) and np.all(occ.drivable_at(route))
    planner = DwaPlanner(occ, samples=5)
    pose, velocity = np.array([*start, 0.0]), np.zeros(3)
    for _ in range(400):  # 40 s
        velocity = planner.command(pose, velocity, route)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = pose + np.array([velocity[0] * c - velocity[1] * s, velocity[0] * s + velocity[1] * c,
                                velocity[2]]) * planner.period_s
        assert occ.drivable_at(pose[None, :2])[0]
        if np.linalg.norm(pose[:2] - route[-1]) < 0.3:
            break
    assert np.linalg.norm(pose[:2] - route[-1]) < 0.3
