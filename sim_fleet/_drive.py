"""Simulated robots in real time: ground truth, noisy odometry and rendered frames for ``RobotAgent`` s.

Each true pose follows its agent's commands exactly (a perfect base, blocked by
obstacles: :class:`~sim_fleet._world.Bodies`, the same as ``vgm sim``'s); odometry
reports them with Gaussian noise (a blocked robot's wheels stall); once a second
one batched render gives every robot the view at its true pose (a rig: one per camera). The clock keeps
pace with the wall clock, so request latencies are real: one simulated second
takes one second, or longer when the machine cannot keep up (the loop then runs
flat out). All agents live in this process and share one Zenoh session.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import numpy as np

from fleet import logs
from fleet.client import LocalizationClient
from fleet.config import Config
from fleet.mapdb import open_map

from ._routes import RobotSpec

log = logging.getLogger(__name__)


def simulate(config: Config, map_dir: Path, robots: list[RobotSpec], *, seconds: float, connect, fleet: str,
             device: str = "cpu", odometry_noise: float = 0.02, seed: int = 0, progress=None,
             stop: threading.Event | None = None, rig_yaws_deg=None, zenoh_config=None) -> list[dict]:
    """Drives ``robots`` for ``seconds``; returns one summary per robot (error against the truth, counts).

    ``rig_yaws_deg``: every robot has a rig of cameras at these mount yaws (degrees,
    :mod:`sim_fleet._rig`); None: the map's one camera.

    ``zenoh_config``: the robots' session's JSON5 file (``configs/zenoh/client.json5``: a client of
    every router in ``connect``, moving to a live one when its router goes); None: a peer.

    ``progress(t, agents, truths)``, if given, is called about once a second. ``stop``, once set
    (by SIGINT, say: :func:`sim_fleet._stopping.stop_on_signals`), ends the drive at the next
    odometry step; each summary's ``seconds`` is the simulated time actually driven.
    """
    from robot_agent import RobotAgent

    from ._camera import map_camera
    from ._rig import render_rig, rig_cameras
    from ._world import Bodies, noisy_odometry

    db = open_map(map_dir)
    camera, sim = map_camera(db, device=device)
    camera = rig_cameras(camera, rig_yaws_deg)
    rng = np.random.default_rng(seed)
    client = LocalizationClient("sim", fleet=fleet, connect=tuple(connect), zenoh_config=zenoh_config)
    writers = [logs.LogWriter(r.log_path) if r.log_path else None for r in robots]
    agents = []
    for spec, writer in zip(robots, writers):
        robot_client = LocalizationClient(spec.robot_id, fleet=fleet, session=client.session)
        agent = RobotAgent(config, db, camera, robot_client.localize_async, robot_id=spec.robot_id,
                           initial_pose=spec.start if spec.known_start else None, log_writer=writer,
                           ros2_namespace=spec.ros2_namespace)
        agent.set_goals(spec.goals)
        agents.append(agent)
    bodies = Bodies(db.occupancy, [r.start for r in robots])
    commands = np.zeros((len(robots), 3))
    errors: list[list[float]] = [[] for _ in robots]
    odom_dt, control_dt = 1.0 / config.ekf.odometry_hz, 0.1
    t0 = time.monotonic()
    epoch_ns = time.time_ns()  # simulated time 0 is now: the logs' times are Unix ns from it
    for agent in agents:
        agent.set_epoch(epoch_ns)
    t = next_control = next_frame = 0.0
    next_progress = 1.0
    try:
        while t < seconds and not (stop is not None and stop.is_set()):
            t += odom_dt
            blocked = bodies.step(commands, odom_dt)
            truths = bodies.poses
            for agent, twist in zip(agents, noisy_odometry(commands, blocked, rng, odometry_noise)):
                agent.on_odometry(t, twist)
            if t >= next_frame:
                for agent, frame in zip(agents, render_rig(sim, truths, camera, seed=int(t * 1000))):
                    agent.on_frame(t, frame)
                next_frame += 1.0 / config.ekf.request_hz
            if t >= next_control:
                for i, agent in enumerate(agents):
                    commands[i] = agent.control(t)
                    agent.log_pose(t, truths[i])
                    if agent.ekf is not None:
                        errors[i].append(math.hypot(*(agent.ekf.pose[:2] - truths[i, :2])))
                next_control += control_dt
            if progress is not None and t >= next_progress:
                progress(t, agents, truths)
                next_progress += 1.0
            lag = t0 + t - time.monotonic()
            if lag > 0:
                time.sleep(lag)
    finally:
        client.close()
        for writer in writers:
            if writer:
                writer.close()
    summaries = []
    for spec, agent, err, truth, hits in zip(robots, agents, errors, bodies.poses, bodies.collisions):
        summaries.append({
            **agent.summary(xy_errors_m=err), "seconds": round(t, 3), "final_truth": truth.tolist(),
            "collisions": int(hits), "log": str(spec.log_path) if spec.log_path else None})
    return summaries


def run(config: Config, map_dir: Path, *, robot_id: str, start, goals, seconds: float, connect, fleet: str,
        log_path: Path | None, device: str = "cpu", known_start: bool = True, odometry_noise: float = 0.02,
        seed: int = 0, ros2_namespace: str | None = None, rig_yaws_deg=None) -> dict:
    """One simulated robot (``vgm agent --source sim``); ``ros2_namespace``: its log's ROS 2 channels;
    ``rig_yaws_deg``: its cameras' mounts (a rig), or None."""
    spec = RobotSpec(robot_id, tuple(start), list(goals), log_path, known_start, ros2_namespace)
    (summary,) = simulate(config, map_dir, [spec], seconds=seconds, connect=connect, fleet=fleet, device=device,
                          odometry_noise=odometry_noise, seed=seed, rig_yaws_deg=rig_yaws_deg)
    return summary
