"""The paper's robot experiments (Section V) on any map, in accelerated time.

``vgm navigate-eval`` (Tables V and VI, Figs. 9 and 10): the robot drives routes
between named waypoints (A -> C twice, A -> C -> A, by default), each trial with its
own seed; the fused pose and odometry-only dead reckoning are compared with the
truth at every control step. ``vgm durability`` (Table VII): B <-> C until
something stops the robot: lost for too long, a collision, no path, stuck, or the
time or distance cap.

Waypoints come from the map unless given: A and C at the two ends of the longest
route through the drivable region (a double sweep of geodesic distances), B the
point farthest from both, each with some clearance, and every leg checked with
the robot's own A*.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fleet.config import Config
from fleet.mapdb import MapDatabase, Occupancy, open_map

from ._accelerated import CONTROL_HZ, AcceleratedRobot, InProcessService
from ._stopping import stop_on_signals

log = logging.getLogger(__name__)

PAPER_TABLE_VI = [  # trial, route, distance m, time min, max xy, max yaw, mean xy, mean yaw, median xy, median yaw
    ("trial 1", "A → C", 70, 2.2, 0.294, 0.118, 0.117, 0.023, 0.119, 0.020),
    ("trial 2", "A → C", 70, 1.8, 0.808, 0.166, 0.119, 0.025, 0.099, 0.019),
    ("trial 3", "A → C → A", 140, 3.7, 0.928, 0.140, 0.141, 0.021, 0.107, 0.018),
]
PAPER_TABLE_VII = [  # trial, route, cycles, distance m, time min, why it stopped
    ("trial 4", "B ↔ C", 25, 1350, 42, "battery of the onboard computer"),
    ("trial 5", "B ↔ C", 48, 2590, 77, "battery of the onboard computer"),
    ("trial 6", "A ↔ C", 11, 1540, 48, "camera connection lost (vibration)"),
]


# --- waypoints ---------------------------------------------------------------------------------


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


CHI2_99_3DOF = 11.345  # the 99 % quantile of chi-square with 3 degrees of freedom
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
    from robot_agent._navigation import NoPath, astar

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
    from robot_agent._navigation import astar

    route = astar(db.occupancy, here, towards)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    ahead = route[min(int(np.searchsorted(along, 1.0)), len(route) - 1)]
    return (float(here[0]), float(here[1]), math.atan2(ahead[1] - here[1], ahead[0] - here[0]))


# --- one drive ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class StopRules:
    """When a drive ends besides arriving: the caps, and how long a bad state may last."""

    max_s: float
    max_m: float = math.inf
    lost_s: float = 30.0  # lost (or without a pose) this long
    no_path_s: float = 10.0  # A* finds no route from the fused pose this long
    stuck_s: float = 60.0  # moved under 0.5 m this long while localized
    stop_on_collision: bool = False
    max_wall_s: float = math.inf  # real seconds this drive may take (a CPU budget)


def drive(robot: AcceleratedRobot, legs: list[tuple[str, tuple[float, float]]], rules: StopRules, *,
          loop: bool = False, progress=None) -> dict:
    """Visits ``legs`` in order (over and over when ``loop``) until all are reached or a rule stops it.

    Returns the cause (``arrived``, ``lost``, ``collision``, ``no_path``, ``stuck``, ``time_cap``,
    ``distance_cap``, ``wall_cap``, or ``interrupted`` by SIGINT or SIGTERM), the legs reached and the time
    each was reached.
    """
    with stop_on_signals() as interrupted:
        return _drive(robot, legs, rules, loop, progress, interrupted)


def _drive(robot, legs, rules: StopRules, loop: bool, progress, interrupted: threading.Event) -> dict:
    agent = robot.agent
    wall_start = time.perf_counter()
    leg = 0
    agent.set_goals([legs[0][1]])
    reached: list[tuple[str, float, float]] = []
    lost_since = no_path_since = None
    anchor, anchor_t = robot.truth[:2].copy(), 0.0
    cause = None
    next_progress = 0.0
    while cause is None:
        sample = robot.tick()
        if sample is None:
            continue
        t = sample.t
        if not agent.goals:
            reached.append((legs[leg % len(legs)][0], t, sample.distance_m))
            leg += 1
            if leg == len(legs) and not loop:
                cause = "arrived"
                break
            agent.set_goals([legs[leg % len(legs)][1]])
        lost_since = (lost_since if lost_since is not None else t) if sample.lost else None
        no_path = agent.ekf is not None and not sample.lost and agent.goals and agent.route is None
        no_path_since = (no_path_since if no_path_since is not None else t) if no_path else None
        if sample.lost or np.linalg.norm(sample.truth[:2] - anchor) > 0.5:
            anchor, anchor_t = sample.truth[:2].copy(), t
        if rules.stop_on_collision and robot.collisions:
            cause = "collision"
        elif lost_since is not None and t - lost_since >= rules.lost_s:
            cause = "lost"
        elif no_path_since is not None and t - no_path_since >= rules.no_path_s:
            cause = "no_path"
        elif t - anchor_t >= rules.stuck_s:
            cause = "stuck"
        elif sample.distance_m >= rules.max_m:
            cause = "distance_cap"
        elif t >= rules.max_s:
            cause = "time_cap"
        elif interrupted.is_set():
            cause = "interrupted"
        elif time.perf_counter() - wall_start >= rules.max_wall_s:
            cause = "wall_cap"
        if progress is not None and (t >= next_progress or cause):
            progress(robot, sample, len(reached))
            next_progress = t + 10.0
    return {"cause": cause, "legs_reached": len(reached), "stop": _stop_state(robot, sample, legs),
            "reached": [{"waypoint": n, "t_s": round(t, 2), "distance_m": round(d, 2)} for n, t, d in reached]}


def _stop_state(robot: AcceleratedRobot, sample, legs) -> dict:
    """Where and in what state the robot was when the drive ended (why it was lost, where it was stuck)."""
    ekf = robot.agent.ekf
    name, xy = min(legs, key=lambda leg: math.hypot(leg[1][0] - sample.truth[0], leg[1][1] - sample.truth[1]))
    state = {"t_s": round(sample.t, 2), "truth": [round(float(v), 3) for v in sample.truth],
             "nearest_waypoint": name, "to_waypoint_m": round(math.hypot(xy[0] - sample.truth[0],
                                                                         xy[1] - sample.truth[1]), 2),
             "blocked": robot.blocked}
    if ekf is not None:
        d = ekf.diagnostics
        state.update(fused=[round(float(v), 3) for v in sample.fused],
                     xy_error_m=round(math.hypot(*(sample.fused[:2] - sample.truth[:2])), 3),
                     xy_std_m=round(ekf.xy_std, 3), rejected_in_a_row=d.rejected_in_a_row,
                     s_since_fix=round(d.steps_since_fix / ekf.config.predict_hz, 1))
    return state


def errors(robot: AcceleratedRobot) -> dict[str, np.ndarray]:
    """Per control step: time, distance, truth, and the fused and odometry-only x-y and yaw errors."""
    s = robot.samples
    truth = np.array([x.truth for x in s]).reshape(-1, 3)
    fused = np.array([x.fused for x in s]).reshape(-1, 3)
    dead = np.array([x.odometry for x in s]).reshape(-1, 3)

    def yaw(a):
        return np.abs((a[:, 2] - truth[:, 2] + math.pi) % (2 * math.pi) - math.pi)

    return {"t": np.array([x.t for x in s]), "distance": np.array([x.distance_m for x in s]), "truth": truth,
            "fused_xy": np.hypot(*(fused[:, :2] - truth[:, :2]).T), "fused_yaw": yaw(fused),
            "odometry_xy": np.hypot(*(dead[:, :2] - truth[:, :2]).T), "odometry_yaw": yaw(dead),
            "lost": np.array([x.lost for x in s], bool), "touching": np.array([x.touching for x in s], bool)}


def error_stats(xy: np.ndarray, yaw: np.ndarray) -> dict:
    keep = np.isfinite(xy)
    xy, yaw = xy[keep], yaw[keep]
    if not len(xy):
        return {k: None for k in ("max_xy_m", "mean_xy_m", "median_xy_m", "max_yaw_rad", "mean_yaw_rad",
                                  "median_yaw_rad")}
    return {"max_xy_m": float(xy.max()), "mean_xy_m": float(xy.mean()), "median_xy_m": float(np.median(xy)),
            "max_yaw_rad": float(yaw.max()), "mean_yaw_rad": float(yaw.mean()),
            "median_yaw_rad": float(np.median(yaw))}


def nees_stats(nees: list[float]) -> dict:
    """Mean and median NEES of the accepted fixes (about 3 for 3 degrees of freedom when R is honest),
    and the share beyond the 99 % chi-square bound (1 % when it is)."""
    if not nees:
        return {"fixes": 0, "mean": None, "median": None, "beyond_99": None}
    values = np.asarray(nees)
    return {"fixes": len(values), "mean": float(values.mean()), "median": float(np.median(values)),
            "beyond_99": float(np.mean(values > CHI2_99_3DOF))}


def summary(robot: AcceleratedRobot, result: dict, wall_s: float) -> dict:
    """A drive's numbers: distance, time, cause, errors (fused and odometry-only) and counts."""
    e = errors(robot)
    stats = robot.agent.stats
    d = robot.agent.ekf.diagnostics if robot.agent.ekf is not None else None
    match_ms = robot.service.match_ms[-stats.requests:] if stats.requests else []
    return {
        **result,
        "distance_m": float(robot.distance_m), "time_s": float(robot.t), "time_min": float(robot.t / 60.0),
        "fused": error_stats(e["fused_xy"], e["fused_yaw"]),
        "odometry_only": error_stats(e["odometry_xy"], e["odometry_yaw"]),
        "lost_s": float(e["lost"].sum() / CONTROL_HZ),
        "collisions": int(robot.collisions), "contacts": int(robot.contacts),
        "requests": stats.requests, "replies": dict(stats.replies),
        "skipped_frames": stats.skipped_frames, "fixes_accepted": stats.fixes_accepted,
        "fixes_rejected": stats.fixes_rejected,
        "rejected_by": None if d is None else d.rejections(),
        "fix_nees": nees_stats(robot.fix_nees),
        "match_ms_median": float(np.median(match_ms)) if match_ms else None, "wall_s": float(wall_s),
        "speedup": float(robot.t / wall_s) if wall_s > 0 else None,
    }


def _printer(label: str):
    def progress(robot, sample, legs):
        err = math.hypot(*(sample.fused[:2] - sample.truth[:2]))
        odo = math.hypot(*(sample.odometry[:2] - sample.truth[:2]))
        print(f"\r  {label}: {sample.t / 60:5.1f} min  {sample.distance_m:7.1f} m  legs {legs:3d}  error {err:5.2f} m "
              f"(odometry only {odo:6.2f} m)  requests {robot.agent.stats.requests}  collisions {robot.collisions}  ",
              end="", flush=True)
    return progress


# --- pictures ----------------------------------------------------------------------------------


def _map_limits(occupancy: Occupancy) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners of the part of the grid inside the building, plus a margin."""
    rows, cols = np.nonzero(occupancy.codes != Occupancy.OUTSIDE)
    if not len(rows):
        x0, x1, y0, y1 = occupancy.extent
        return np.array([x0, y0]), np.array([x1, y1])
    return (occupancy.cell2world([[rows.min(), cols.min()]])[0] - 0.5,
            occupancy.cell2world([[rows.max(), cols.max()]])[0] + 0.5)


def plot_error_map(db: MapDatabase, e: dict, waypoints: dict, path: Path, title: str) -> Path:
    """Fig. 9: the true path over the occupancy map, coloured by the fused pose's x-y error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from map_builder._show import OCCUPANCY_COLOURS

    occ = db.occupancy
    lo, hi = _map_limits(occ)
    aspect = (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9)
    size = (10.0, max(3.5, 8.0 * aspect + 1.5)) if aspect <= 1 else (max(4.5, 8.0 / aspect + 2.5), 9.0)
    fig, ax = plt.subplots(figsize=size)
    ax.imshow(occ.codes, origin="lower", extent=occ.extent, cmap=OCCUPANCY_COLOURS, vmin=0, vmax=4,
              interpolation="nearest")
    for name, (x, y) in waypoints.items():
        ax.plot(x, y, "k^", ms=8)
        ax.annotate(name, (x, y), xytext=(5, 5), textcoords="offset points", fontsize=12, weight="bold")
    keep = np.isfinite(e["fused_xy"])
    top = max(0.3, float(np.percentile(e["fused_xy"][keep], 99))) if keep.any() else 1.0
    dots = ax.scatter(e["truth"][keep, 0], e["truth"][keep, 1], c=e["fused_xy"][keep], cmap="jet", vmin=0, vmax=top,
                      s=6, zorder=3)
    fig.colorbar(dots, ax=ax, label="x-y error of the fused pose [m]", shrink=0.8)
    touch = e["touching"] & ~np.concatenate([[False], e["touching"][:-1]])
    if touch.any():
        ax.plot(e["truth"][touch, 0], e["truth"][touch, 1], "mx", ms=9, mew=2, zorder=4,
                label="body touches an obstacle")
        ax.legend(fontsize=8, loc="lower right")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_error_compare(e: dict, path: Path, title: str, *, against: str = "distance") -> Path:
    """Fig. 10: odometry-only and fused errors against the distance driven (or the time, ``against="t"``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for axis, key, unit in ((top, "xy", "x-y error [m]"), (bottom, "yaw", "yaw error [rad]")):
        axis.plot(e[against], e[f"odometry_{key}"], color="tab:red", lw=1.2, label="odometry only")
        axis.plot(e[against], e[f"fused_{key}"], color="tab:blue", lw=1.2, label="odometry + panorama-VGM (EKF)")
        axis.set_ylabel(unit)
        axis.grid(True, alpha=0.3)
    if e["lost"].any():
        top.fill_between(e[against], 0, 1, where=e["lost"], color="0.8", transform=top.get_xaxis_transform(),
                         label="lost (no pose trusted; the robot stands)")
        for axis in (top, bottom):  # on a distance axis a lost robot's span is a line: mark where it began
            for x in e[against][e["lost"] & ~np.concatenate([[False], e["lost"][:-1]])]:
                axis.axvline(x, color="0.5", ls="--", lw=0.8)
    top.legend(fontsize=8, loc="upper left")
    bottom.set_xlabel("distance driven [m]" if against == "distance" else "time [s]")
    top.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --- the experiments ---------------------------------------------------------------------------


def _parse_route(text: str) -> list[str]:
    names = [n.strip() for n in text.replace("->", ",").split(",") if n.strip()]
    if len(names) < 2:
        raise ValueError(f"a route names at least two waypoints, e.g. A,C; got {text!r}")
    return names


def _setup(config: Config, map_dir: Path, waypoints, device: str, camera_preset: str | None):
    from ._camera import map_camera

    db = open_map(map_dir)
    points = pick_waypoints(db, waypoints)
    started = time.perf_counter()
    service = InProcessService(db.path, device=device, score=config.match.score, latency_s=config.sim.reply_latency_s,
                               global_latency_s=config.sim.global_reply_latency_s)
    camera = map_camera(db, device=device, options=camera_preset)
    print(f"map {db.map_id}: {db.template_count} templates at {db.grid_m:g} m, loaded in "
          f"{time.perf_counter() - started:.0f} s; waypoints " +
          ", ".join(f"{n} ({x:.1f}, {y:.1f})" for n, (x, y) in points.items()), flush=True)
    return db, points, service, camera


def _route_length(db: MapDatabase, names: list[str], points: dict) -> float:
    from robot_agent._navigation import astar

    total = 0.0
    for a, b in zip(names, names[1:]):
        route = astar(db.occupancy, points[a], points[b])
        total += float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    return total


def navigate_eval(config: Config, map_dir: Path, out: Path, *, routes: list[str] | None = None, seed: int = 0,
                  waypoints: dict | None = None, device: str = "cpu", max_minutes: float | None = None,
                  logs: bool = False, camera_preset: str | None = None) -> dict:
    """Tables V and VI, Figs. 9 and 10: one trial per route (default the paper's A,C / A,C / A,C,A).

    Writes ``report.json``, ``tables.md`` and per trial ``trial-N-error-map.png`` and
    ``trial-N-odometry-vs-fused.png`` to ``out``; returns the report.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    db, points, service, camera = _setup(config, map_dir, waypoints, device, camera_preset)
    trials = []
    for number, text in enumerate(routes or ["A,C", "A,C", "A,C,A"], start=1):
        names = _parse_route(text)
        unknown = set(names) - set(points)
        if unknown:
            raise ValueError(f"route {text!r} names unknown waypoints {sorted(unknown)}; known: {sorted(points)}")
        planned = _route_length(db, names, points)
        # Time cap: the planned route at a fifth of the top speed, plus two minutes.
        cap = 60.0 * max_minutes if max_minutes else planned / 0.2 + 120.0
        robot = AcceleratedRobot(config, db, start=start_pose(db, points[names[0]], points[names[1]]),
                                 seed=seed + number, service=service, camera=camera,
                                 log_path=out / f"trial-{number}.mcap" if logs else None, robot_id=f"trial-{number}")
        started = time.perf_counter()
        try:
            result = drive(robot, [(n, points[n]) for n in names[1:]], StopRules(max_s=cap),
                           progress=_printer(f"trial {number} {' -> '.join(names)}"))
        finally:
            robot.close()
        print()
        row = {"trial": number, "route": " → ".join(names), "seed": seed + number, "planned_m": planned,
               **summary(robot, result, time.perf_counter() - started)}
        e = errors(robot)
        title = f"{db.map_id}, trial {number} ({row['route']}): x-y error of the fused pose"
        row["error_map"] = plot_error_map(db, e, points, out / f"trial-{number}-error-map.png", title).name
        row["odometry_vs_fused"] = plot_error_compare(
            e, out / f"trial-{number}-odometry-vs-fused.png",
            f"{db.map_id}, trial {number} ({row['route']}): odometry only vs fused").name
        trials.append(row)
        if row["cause"] == "interrupted":
            break
    return _write_report(out, navigation_tables, experiment="navigation accuracy (paper Tables V, VI)", db=db,
                         points=points, device=device, config=config, trials=trials,
                         camera_preset=_preset_name(camera_preset))


def durability(config: Config, map_dir: Path, out: Path, *, route: str = "B,C", trials: int = 1, seed: int = 0,
               waypoints: dict | None = None, device: str = "cpu", max_minutes: float = 77.0,
               max_km: float = 2.59, lost_s: float = 30.0, stop_on_collision: bool = True,
               max_wall_minutes: float | None = None, camera_preset: str | None = None) -> dict:
    """Table VII: loops of ``route`` (there and back) until something stops the robot.

    Writes ``report.json``, ``tables.md`` and ``trial-N-durability.png`` to ``out``; returns the report.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    db, points, service, camera = _setup(config, map_dir, waypoints, device, camera_preset)
    names = _parse_route(route)
    loop = names + names[-2:0:-1]  # B,C -> B C (B); A,B,C -> A B C B (A)
    legs = [(n, points[n]) for n in loop[1:] + loop[:1]]
    cycle_m = _route_length(db, loop + loop[:1], points)
    rules = StopRules(max_s=60.0 * max_minutes, max_m=1000.0 * max_km, lost_s=lost_s,
                      stop_on_collision=stop_on_collision,
                      max_wall_s=60.0 * max_wall_minutes if max_wall_minutes else math.inf)
    rows = []
    for number in range(1, trials + 1):
        robot = AcceleratedRobot(config, db, start=start_pose(db, points[names[0]], points[names[1]]),
                                 seed=seed + number, service=service, camera=camera,
                                 robot_id=f"durability-{number}")
        started = time.perf_counter()
        result = drive(robot, legs, rules, loop=True, progress=_printer(f"durability {number} {' <-> '.join(names)}"))
        robot.close()
        print()
        row = {"trial": number, "route": " ↔ ".join(names), "seed": seed + number,
               "cycles": result["legs_reached"] // len(legs), "cycle_m": cycle_m,
               **summary(robot, result, time.perf_counter() - started)}
        row.pop("reached")
        e = errors(robot)
        row["picture"] = plot_error_compare(
            e, out / f"trial-{number}-durability.png",
            f"{db.map_id}, durability {number} ({row['route']}): stopped by {row['cause']}", against="t").name
        row["error_map"] = plot_error_map(
            db, e, points, out / f"trial-{number}-error-map.png",
            f"{db.map_id}, durability {number} ({row['route']}, {row['distance_m']:.0f} m): fused x-y error").name
        rows.append(row)
        if row["cause"] == "interrupted":
            break
    caps = {"minutes": max_minutes, "km": max_km, "lost_s": lost_s, "stop_on_collision": stop_on_collision,
            "wall_minutes": max_wall_minutes}
    return _write_report(out, durability_tables, experiment="durability (paper Table VII)", db=db, points=points,
                         device=device, config=config, trials=rows, caps=caps,
                         camera_preset=_preset_name(camera_preset))


def _preset_name(preset) -> str:
    from ._camera import DEFAULT_PRESET

    return DEFAULT_PRESET if preset is None else str(preset)


def _write_report(out: Path, tables, *, experiment: str, db: MapDatabase, points: dict, device: str, config: Config,
                  trials: list[dict], **extra) -> dict:
    """``report.json`` and ``tables.md`` (printed too); returns the report."""
    report = {"experiment": experiment, "map_id": db.map_id, "map": str(db.path), "grid_m": db.grid_m,
              "templates": db.template_count, "waypoints": points, "device": device, **extra,
              "config": {"ekf": vars(config.ekf), "sim": vars(config.sim), "query": vars(config.query)},
              "trials": trials}
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    text = tables(report)
    (out / "tables.md").write_text(text)
    print(text)
    return report


# --- tables ------------------------------------------------------------------------------------


def _f(value, digits=3):
    return "-" if value is None else f"{value:.{digits}f}"


def navigation_tables(report: dict) -> str:
    """Tables V and VI as Markdown, ours (fused, odometry only) beside the paper's."""
    lines = [f"Table V: routes, trip distance and time ({report['map_id']}, grid {report['grid_m']:g} m)", "",
             "| trial | route | planned [m] | driven [m] | time [min] | ended | requests | fixes accepted / "
             "rejected | skipped frames | collisions / contacts |", "|---|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in report["trials"]:
        lines.append(f"| {r['trial']} | {r['route']} | {r['planned_m']:.0f} | {r['distance_m']:.0f} | "
                     f"{r['time_min']:.1f} | {r['cause']} | {r['requests']} | {r['fixes_accepted']} / "
                     f"{r['fixes_rejected']} | {r['skipped_frames']} | {r['collisions']} / {r.get('contacts', '-')} |")
    lines += ["", "Table VI: pose error against the truth", "",
              "| trial | estimate | max x,y [m] | max θ [rad] | mean x,y [m] | mean θ [rad] | median x,y [m] | "
              "median θ [rad] |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in report["trials"]:
        for label, key in (("fused (EKF)", "fused"), ("odometry only", "odometry_only")):
            s = r[key]
            lines.append(f"| {r['trial']} | {label} | {_f(s['max_xy_m'])} | {_f(s['max_yaw_rad'])} | "
                         f"{_f(s['mean_xy_m'])} | {_f(s['mean_yaw_rad'])} | {_f(s['median_xy_m'])} | "
                         f"{_f(s['median_yaw_rad'])} |")
    for trial, route, dist, minutes, *e in PAPER_TABLE_VI:
        lines.append(f"| paper {trial} ({route}, {dist} m, {minutes} min) | fused (EKF) | "
                     + " | ".join(f"{v:.3f}" for v in e) + " |")
    lines += ["", "Accepted fixes against the truth at their capture: NEES (fix - truth)' R^-1 (fix - truth), "
              "about 3 (3 degrees of freedom) and 1 % beyond 11.34 when R is honest", "",
              "| trial | fixes | mean NEES | median NEES | beyond the 99 % bound |", "|---|---:|---:|---:|---:|"]
    for r in report["trials"]:
        n = r.get("fix_nees") or {"fixes": 0, "mean": None, "median": None, "beyond_99": None}
        beyond = "-" if n["beyond_99"] is None else f"{100 * n['beyond_99']:.0f} %"
        lines.append(f"| {r['trial']} | {n['fixes']} | {_f(n['mean'], 2)} | {_f(n['median'], 2)} | {beyond} |")
    return "\n".join(lines) + "\n"


def durability_tables(report: dict) -> str:
    """Table VII as Markdown, ours beside the paper's."""
    lines = [f"Table VII: durability ({report['map_id']}, grid {report['grid_m']:g} m; caps "
             f"{report['caps']['minutes']:g} min, {report['caps']['km']:g} km)", "",
             "| trial | route | cycles | trip distance [m] | time [min] | stopped by | collisions / contacts | "
             "requests | fixes rejected | lost [s] | median / max x,y error [m] |",
             "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in report["trials"]:
        lines.append(f"| {r['trial']} | {r['route']} | {r['cycles']} | {r['distance_m']:.0f} | {r['time_min']:.1f} | "
                     f"{r['cause']} | {r['collisions']} / {r.get('contacts', '-')} | {r['requests']} | "
                     f"{r['fixes_rejected']} | "
                     f"{r['lost_s']:.0f} | {_f(r['fused']['median_xy_m'], 2)} / {_f(r['fused']['max_xy_m'], 2)} |")
    for trial, route, cycles, dist, minutes, why in PAPER_TABLE_VII:
        lines.append(f"| paper {trial} | {route} | {cycles} | {dist} | {minutes} | {why} | 0 / 0 | - | - | - | - |")
    return "\n".join(lines) + "\n"
