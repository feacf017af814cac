"""``vgm relocalize-eval``: global localization from nowhere, and recovery from a kidnapping.

Each trial puts one robot at a random drivable pose (seeded) without telling it where, in
accelerated time (:class:`~sim_fleet._accelerated.AcceleratedRobot`, the in-process matcher
with the simulated reply latencies). The robot searches by hypotheses
(:mod:`robot_agent._hypotheses`): a global request, narrowed tests of its places, a turn in
place and short moves. A trial succeeds when the robot commits to the right place (within
:data:`RIGHT_PLACE_M` and :data:`RIGHT_PLACE_RAD` of the truth at that moment) within
``seconds``; a commit anywhere else is a wrong one.

With ``kidnap``, the robot starts tracking at its known pose and is carried
``kidnap_m`` (:data:`KIDNAP_M`) or more away (to a random drivable pose) after :data:`KIDNAP_AFTER_S`;
it succeeds when its fused pose is back within :data:`RIGHT_PLACE_M` of the truth and it
is no longer searching, within ``seconds`` of the kidnapping.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from fleet.config import Config
from fleet.mapdb import Occupancy, open_map
from fleet.panorama import wrap_angle

RIGHT_PLACE_M = 1.0  # a place, not a precise fix: the tracking that follows refines it
RIGHT_PLACE_RAD = math.radians(10.0)
KIDNAP_M = 10.0
KIDNAP_AFTER_S = 5.0


def random_poses(occupancy: Occupancy, count: int, rng: np.random.Generator, *, clearance_m: float = 0.3
                 ) -> np.ndarray:
    """(count, 3) poses uniform over drivable cells at least ``clearance_m`` from obstacles, any yaw."""
    cells = np.argwhere((occupancy.codes == Occupancy.DRIVABLE) & (occupancy.clearance_m >= clearance_m))
    if len(cells) == 0:
        raise ValueError(f"the map has no drivable cell {clearance_m} m from obstacles")
    chosen = cells[rng.integers(0, len(cells), count)]
    return np.column_stack([occupancy.cell2world(chosen), rng.uniform(-math.pi, math.pi, count)])


def _error(pose, truth) -> tuple[float, float]:
    return (math.hypot(pose[0] - truth[0], pose[1] - truth[1]),
            abs(wrap_angle(pose[2] - truth[2])))


def _trial(robot, *, seconds: float, kidnap_to=None) -> dict:
    """Runs one robot until it settles (or ``seconds`` pass); its outcome."""
    agent = robot.agent
    start_s = 0.0
    if kidnap_to is not None:
        while robot.t < KIDNAP_AFTER_S:
            robot.tick()
        robot.truth = np.asarray(kidnap_to, np.float64).copy()
        start_s = robot.t
    commits_before = len(agent.stats.commits)
    outcome = {"committed": False, "right": False, "time_to_commit_s": None, "commit_error_m": None,
               "commit_error_rad": None}
    while robot.t - start_s < seconds:
        robot.tick()
        if len(agent.stats.commits) > commits_before and kidnap_to is None:
            break
        if kidnap_to is not None and not agent.searching and agent.ekf is not None:
            xy, yaw = _error(agent.ekf.pose, robot.truth)
            if xy <= RIGHT_PLACE_M and yaw <= RIGHT_PLACE_RAD and robot.t - start_s > 1.0:
                outcome.update(committed=True, right=True, time_to_commit_s=robot.t - start_s, commit_error_m=xy,
                               commit_error_rad=yaw)
                break
    if kidnap_to is None and len(agent.stats.commits) > commits_before:
        xy, yaw = _error(agent.ekf.pose, robot.truth)
        outcome.update(committed=True, right=xy <= RIGHT_PLACE_M and yaw <= RIGHT_PLACE_RAD,
                       time_to_commit_s=robot.t - start_s, commit_error_m=xy, commit_error_rad=yaw)
    outcome.update(commits=agent.stats.commits[commits_before:], requests=agent.stats.requests,
                   global_requests=agent.stats.global_requests, skipped_frames=agent.stats.skipped_frames,
                   collisions=int(robot.collisions),
                   distance_m=float(robot.distance_m))
    return outcome


def relocalize_eval(config: Config, map_dir: Path, out: Path, *, trials: int = 50, seconds: float = 30.0,
                    seed: int = 0, kidnap: bool = False, kidnap_m: float = KIDNAP_M, device: str = "cpu",
                    camera_preset: str | None = None, progress: bool = True, rig_yaws_deg=None) -> dict:
    """``trials`` seeded trials; writes ``report.json`` (``trials``, ``success_rate``,
    ``wrong_commit_rate``, ``median_time_to_commit_s``, per-trial rows) and
    ``time-to-commit-cdf.png`` to ``out``; returns the report. ``rig_yaws_deg``: the robot's rig
    of cameras (mount yaws in degrees; then the report's ``rig_yaws_deg``), None for one camera."""
    from ._accelerated import AcceleratedRobot, InProcessService
    from ._camera import map_camera

    if trials < 1 or not seconds > 0:
        raise ValueError(f"trials must be at least 1 and seconds positive, got {trials} and {seconds}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    db = open_map(map_dir)
    service = InProcessService(db.path, device=device, score=config.match.score, latency_s=config.sim.reply_latency_s,
                               global_latency_s=config.sim.global_reply_latency_s)
    camera = map_camera(db, device=device, options=camera_preset)
    rng = np.random.default_rng(seed)
    starts = random_poses(db.occupancy, trials, rng)
    rows = []
    started = time.perf_counter()
    for number, start in enumerate(starts, start=1):
        kidnap_to = None
        if kidnap:
            far = random_poses(db.occupancy, 200, rng)
            far = far[np.hypot(*(far[:, :2] - start[:2]).T) >= kidnap_m]
            if not len(far):
                raise ValueError(f"the map has no drivable pose {kidnap_m:g} m from ({start[0]:.2f}, {start[1]:.2f}); "
                                 f"a smaller map needs a shorter kidnapping (--kidnap-m)")
            kidnap_to = far[0]
        robot = AcceleratedRobot(config, db, start=tuple(start), seed=seed + number, service=service, camera=camera,
                                 known_start=kidnap, robot_id=f"relocalize-{number}", rig_yaws_deg=rig_yaws_deg)
        try:
            row = {"trial": number, "seed": seed + number, "start": [float(v) for v in start],
                   "kidnapped_to": None if kidnap_to is None else [float(v) for v in kidnap_to],
                   **_trial(robot, seconds=seconds, kidnap_to=kidnap_to)}
        finally:
            robot.close()
        rows.append(row)
        if progress:
            verdict = "right" if row["right"] else ("WRONG" if row["committed"] else "none")
            t = "-" if row["time_to_commit_s"] is None else f"{row['time_to_commit_s']:.1f} s"
            print(f"trial {number}/{trials}: {verdict} after {t} ({time.perf_counter() - started:.0f} s wall)",
                  flush=True)
    times = [r["time_to_commit_s"] for r in rows if r["right"]]
    report = {
        "experiment": "recovery from a kidnapping" if kidnap else "global localization from an unknown start",
        "map_id": db.map_id, "map": str(db.path), "grid_m": db.grid_m, "templates": db.template_count,
        "device": device, "camera_preset": camera_preset or "realistic", "seconds": seconds, "seed": seed,
        **({} if rig_yaws_deg is None else {"rig_yaws_deg": [float(v) for v in rig_yaws_deg]}),
        "kidnap_m": kidnap_m if kidnap else None, "right_place_m": RIGHT_PLACE_M, "right_place_deg": math.degrees(RIGHT_PLACE_RAD),
        "config": {"relocalize": vars(config.relocalize)},
        "trials": len(rows),
        "success_rate": float(np.mean([r["right"] for r in rows])),
        "wrong_commit_rate": float(np.mean([r["committed"] and not r["right"] for r in rows])),
        # Starts where no frame passed the 2.5 % edge rule at any heading of its turns (a small room
        # of bare walls): nothing to search with, the camera's limit rather than the search's.
        "blind_trials": int(sum(r["requests"] == 0 for r in rows)),
        "median_time_to_commit_s": float(np.median(times)) if times else None,
        "wall_s": time.perf_counter() - started,
        "rows": rows,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    report["cdf"] = plot_time_to_commit(report, out / "time-to-commit-cdf.png").name
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    return report


def plot_time_to_commit(report: dict, path: Path) -> Path:
    """The CDF of the time to a right commit over all trials (wrong and none never reach 1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    right = np.sort([r["time_to_commit_s"] for r in rows if r["right"]])
    wrong = np.sort([r["time_to_commit_s"] for r in rows if r["committed"] and not r["right"]])
    figure, axes = plt.subplots(figsize=(6, 4))
    for values, label, style in ((right, "right place", "-"), (wrong, "wrong place", "--")):
        if len(values):
            steps = np.concatenate([[0.0], values, [report["seconds"]]])
            share = np.concatenate([[0.0], np.arange(1, len(values) + 1), [len(values)]]) / len(rows)
            axes.step(steps, share, where="post", linestyle=style, label=f"{label} ({len(values)} of {len(rows)})")
    axes.set_xlim(0, report["seconds"])
    axes.set_ylim(0, 1)
    axes.set_xlabel("time to commit [s]")
    axes.set_ylabel("share of trials")
    axes.set_title(f"{report['map_id']}: {report['experiment']}", fontsize=9)
    axes.grid(alpha=0.3)
    axes.legend(loc="lower right")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def _rig(report: dict) -> str:
    yaws = report.get("rig_yaws_deg")
    return f" (a rig at {'/'.join(f'{v:g}' for v in yaws)} deg)" if yaws else ""


def table(report: dict) -> str:
    t = report["median_time_to_commit_s"]
    return "\n".join([
        f"{report['experiment']}: {report['map_id']} ({report['templates']} templates, {report['grid_m']:g} m), "
        f"{report['camera_preset']} camera{_rig(report)}, {report['trials']} trials of {report['seconds']:g} s, device "
        f"{report['device']}",
        "| trials | right commit | wrong commit | blind (no frame with edges) | median time to a right commit [s] |",
        "|---:|---:|---:|---:|---:|",
        f"| {report['trials']} | {100 * report['success_rate']:.0f} % | {100 * report['wrong_commit_rate']:.0f} % | "
        f"{report['blind_trials']} | {'-' if t is None else f'{t:.1f}'} |",
    ])
