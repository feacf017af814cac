"""The paper's robot experiments (Section V) on any map, in accelerated time.

``vgm navigate-eval`` (Tables V and VI, Figs. 9 and 10): the robot drives routes
between named waypoints (A -> C twice, A -> C -> A, by default), each trial with its
own seed; the fused pose and odometry-only dead reckoning are compared with the
truth at every control step. ``vgm durability`` (Table VII): B <-> C until
something stops the robot: lost for too long, a collision, no path, stuck, or the
time or distance cap.

Waypoints come from the map unless given (:mod:`sim_fleet._waypoints`); the pictures
and tables are :mod:`sim_fleet._experiment_report`'s.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet.config import Config
from fleet.mapdb import MapDatabase, open_map
from fleet.panorama import wrap_angle

from ._accelerated import CONTROL_HZ, AcceleratedRobot, InProcessService
from ._experiment_report import durability_tables, navigation_tables, plot_error_compare, plot_error_map
from ._stopping import stop_on_signals
from ._waypoints import pick_waypoints, route_length, start_pose

log = logging.getLogger(__name__)

CHI2_99_3DOF = 11.345  # the 99 % quantile of chi-square with 3 degrees of freedom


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
        return np.abs(wrap_angle(a[:, 2] - truth[:, 2]))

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
    requests = robot.agent.stats.requests
    match_ms = robot.service.match_ms[-requests:] if requests else []
    return {
        **robot.agent.summary(),
        **result,
        "distance_m": float(robot.distance_m), "time_s": float(robot.t), "time_min": float(robot.t / 60.0),
        "fused": error_stats(e["fused_xy"], e["fused_yaw"]),
        "odometry_only": error_stats(e["odometry_xy"], e["odometry_yaw"]),
        "lost_s": float(e["lost"].sum() / CONTROL_HZ),
        "collisions": int(robot.collisions), "contacts": int(robot.contacts),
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


def navigate_eval(config: Config, map_dir: Path, out: Path, *, routes: list[str] | None = None, seed: int = 0,
                  waypoints: dict | None = None, device: str = "cpu", max_minutes: float | None = None,
                  logs: bool = False, camera_preset: str | None = None, rig_yaws_deg=None) -> dict:
    """Tables V and VI, Figs. 9 and 10: one trial per route (default the paper's A,C / A,C / A,C,A);
    ``rig_yaws_deg``: the robot's rig of cameras (mount yaws in degrees), None for one camera.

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
        planned = route_length(db, names, points)
        # Time cap: the planned route at a fifth of the top speed, plus two minutes.
        cap = 60.0 * max_minutes if max_minutes else planned / 0.2 + 120.0
        robot = AcceleratedRobot(config, db, start=start_pose(db, points[names[0]], points[names[1]]),
                                 seed=seed + number, service=service, camera=camera, rig_yaws_deg=rig_yaws_deg,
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
                         camera_preset=_preset_name(camera_preset),
                         **({} if rig_yaws_deg is None else {"rig_yaws_deg": [float(v) for v in rig_yaws_deg]}))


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
    cycle_m = route_length(db, loop + loop[:1], points)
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
    from ._camera_options import DEFAULT_PRESET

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
