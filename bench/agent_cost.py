"""What one simulated robot costs the CPU: the agent's filter, its DWA and its A*.

    python bench/agent_cost.py --map /tmp/maps/small-floor-g0.4
    python bench/agent_cost.py --map /tmp/maps/small-floor-g0.4 --robots 100 --slots 50,25

A fleet simulator (``vgm soak``, ``vgm demo``) runs every robot's agent in one
Python process, so these are what bound the robots one core carries in real
time. Per robot and second of its clock, as ``sim_fleet._drive.simulate`` drives
it: 50 odometry samples (``advance_to`` + ``update_twist``), 10 prediction steps
and 10 reads of the pose and its uncertainty (the controller's), over
``--robots`` filters at once (their covariances do not fit a cache together,
as in a fleet). Then one DWA command (10 per robot-second) at poses along A*
routes, and one A* plan between template positions 3-10 m apart (one per
goal), on the coarse grid with its fallback and on the occupancy's own cells.
Prints a table last.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fleet.config import load_config  # noqa: E402
from fleet.mapdb import open_map  # noqa: E402
from robot_agent import DelayedEkf, DwaPlanner, astar, astar_cells  # noqa: E402


def ekf_ms_per_robot_second(config, robots: int, seconds: int, rng) -> float:
    """Wall ms of one robot-second of filtering, averaged over ``robots`` filters run side by side."""
    filters = [DelayedEkf(config.ekf, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.2, 0.2, 0.1)) for _ in range(robots)]
    odometry_dt = 1.0 / config.ekf.odometry_hz
    reads_every = round(config.ekf.odometry_hz / 10)  # the controller's 10 Hz
    started = time.perf_counter()
    for k in range(1, int(seconds * config.ekf.odometry_hz) + 1):
        t = k * odometry_dt
        for ekf in filters:
            ekf.advance_to(t)
            ekf.update_twist(np.array([0.5, 0.0, 0.1]) + rng.normal(0, 0.02, 3))
            if k % reads_every == 0:
                ekf.pose, ekf.xy_std, ekf.lost  # noqa: B018 (what DwaPlanner and allowed_speed read)
    return (time.perf_counter() - started) * 1e3 / (robots * seconds)


def legs(db, count: int, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` (start, goal) pairs of template positions 3-10 m apart, as the demo's routes."""
    xy = db.positions
    pairs = []
    while len(pairs) < count:
        a = xy[rng.integers(len(xy))]
        d = np.linalg.norm(xy - a, axis=1)
        choices = np.flatnonzero((d > 3.0) & (d < 10.0))
        if len(choices):
            pairs.append((a, xy[rng.choice(choices)]))
    return pairs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, required=True, help="map folder (its occupancy and templates)")
    parser.add_argument("--robots", type=int, default=100, help="filters run side by side (default 100)")
    parser.add_argument("--seconds", type=int, default=5, help="simulated seconds of filtering (default 5)")
    parser.add_argument("--slots", default="25,50", help="ekf.delay_slots to measure (default 25,50)")
    parser.add_argument("--plans", type=int, default=20, help="A* plans (default 20)")
    args = parser.parse_args()

    db = open_map(args.map)
    rng = np.random.default_rng(0)
    device = f"CPU {platform.processor() or platform.machine()} x{os.cpu_count()}, Python {platform.python_version()}"
    print(f"device: {device}; map {db.map_id}: {db.template_count} templates, occupancy "
          f"{db.occupancy.codes.shape[1]} x {db.occupancy.codes.shape[0]} cells of {db.occupancy.resolution_m} m")
    rows = []
    for slots in (int(s) for s in args.slots.split(",")):
        config = load_config(ekf={"delay_slots": slots})
        ms = ekf_ms_per_robot_second(config, args.robots, args.seconds, rng)
        rows.append((f"EKF, {slots} delay slots ({args.robots} filters)", "robot-second", ms, ms))

    pairs = legs(db, args.plans, rng)
    planner = DwaPlanner(db.occupancy)
    routes = [astar(db.occupancy, a, b) for a, b in pairs]
    cases = [(np.array([*route[i], rng.uniform(-np.pi, np.pi)]), rng.uniform(-0.7, 0.7, 3), route)
             for route in routes for i in rng.integers(len(route), size=10)]
    started = time.perf_counter()
    for pose, velocity, route in cases:
        planner.command(pose, velocity, route, speed_limit=0.8)
    ms = (time.perf_counter() - started) * 1e3 / len(cases)
    rows.append(("DWA command (343 velocities, 1.5 s roll-out)", "call", ms, 10 * ms))

    def cell(xy) -> tuple[int, int]:
        return tuple(int(v) for v in db.occupancy.world2cell(xy[None])[0])

    astar_cells(db.occupancy, cell(pairs[0][0]), cell(pairs[0][0]))  # prepares the fine grid outside the timing
    for name, plan in (("A*, coarse grid with fallback", lambda a, b: astar(db.occupancy, a, b)),
                       ("A*, the occupancy's own cells", lambda a, b: astar_cells(db.occupancy, cell(a), cell(b)))):
        started = time.perf_counter()
        for a, b in pairs:
            plan(a, b)
        rows.append((name, "plan (3-10 m apart)", (time.perf_counter() - started) * 1e3 / len(pairs), None))

    print()
    print(f"Agent cost on {device}")
    print("| what | per | ms | ms per robot-second |")
    print("|---|---|---:|---:|")
    for name, per, ms, per_second in rows:
        print(f"| {name} | {per} | {ms:.3f} | {'-' if per_second is None else f'{per_second:.2f}'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
