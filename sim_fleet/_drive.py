"""One simulated robot in real time: ground truth, noisy odometry and rendered frames for a ``RobotAgent``.

The true pose follows the agent's commands exactly (a perfect base); odometry
reports them with Gaussian noise; once a second the simulated camera renders
the view at the true pose. The clock is the wall clock (so request latencies
are real), scaled by nothing: one simulated second takes one second.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from fleet import logs
from fleet.client import LocalizationClient
from fleet.config import Config
from fleet.mapdb import MODEL_FILE, open_map

log = logging.getLogger(__name__)


def run(config: Config, map_dir: Path, *, robot_id: str, start, goals, seconds: float, connect, fleet: str,
        log_path: Path | None, device: str = "cpu", known_start: bool = True, odometry_noise: float = 0.02,
        seed: int = 0) -> dict:
    """Drives one simulated robot for ``seconds``; returns its error against the truth and its counts."""
    from map_builder import load_mesh
    from robot_agent import Camera
    from robot_agent._agent import RobotAgent

    from ._camera import SimCamera, reference_camera_matrix

    db = open_map(map_dir)
    meta = db.meta["camera"]
    width, height = int(meta["width"]), int(meta["height"])
    matrix = reference_camera_matrix(width, height, float(meta["hfov_deg"]))
    camera = Camera(width, height, matrix, np.zeros(5))
    model = load_mesh(db.path / MODEL_FILE, floor_z=float(db.meta["model"]["floor_z_m"]))
    sim = SimCamera(model, width=width, height=height, camera_matrix=matrix,
                    mount_height_m=float(meta["mount_height_m"]), device=device)
    rng = np.random.default_rng(seed)
    truth = np.asarray(start, np.float64)
    writer = logs.LogWriter(log_path) if log_path else None
    client = LocalizationClient(robot_id, fleet=fleet, connect=tuple(connect))
    agent = RobotAgent(config, db, camera, lambda request, done: client.localize_async(request, done),
                       robot_id=robot_id, initial_pose=truth if known_start else None, log_writer=writer)
    agent.set_goals(goals)
    odom_dt, control_dt = 1.0 / config.ekf.odometry_hz, 0.1
    errors, command = [], np.zeros(3)
    t0 = time.monotonic()
    t = next_control = next_frame = 0.0
    try:
        while t < seconds:
            t += odom_dt
            c, s = math.cos(truth[2]), math.sin(truth[2])
            truth = truth + np.array([command[0] * c - command[1] * s, command[0] * s + command[1] * c,
                                      command[2]]) * odom_dt
            truth[2] = (truth[2] + math.pi) % (2 * math.pi) - math.pi
            agent.on_odometry(t, command + rng.normal(0, odometry_noise, 3))
            if t >= next_frame:
                agent.on_frame(t, sim.render(truth[None], seed=int(t * 1000))[0])
                next_frame += 1.0 / config.ekf.request_hz
            if t >= next_control:
                command = agent.control(t)
                agent.log_pose(t, truth)
                if agent.ekf is not None:
                    errors.append(math.hypot(*(agent.ekf.pose[:2] - truth[:2])))
                next_control += control_dt
            lag = t0 + t - time.monotonic()
            if lag > 0:
                time.sleep(lag)
    finally:
        client.close()
        if writer:
            writer.close()
    e = np.array(errors) if errors else np.array([math.nan])
    return {"robot_id": robot_id, "seconds": seconds, "requests": agent.stats.requests,
            "replies": agent.stats.replies, "skipped_frames": agent.stats.skipped_frames,
            "fixes_accepted": agent.stats.fixes_accepted, "fixes_rejected": agent.stats.fixes_rejected,
            "median_xy_error_m": float(np.median(e)), "max_xy_error_m": float(np.max(e)),
            "travelled_goals_left": len(agent.goals), "final_truth": truth.tolist(),
            "log": str(log_path) if log_path else None}
