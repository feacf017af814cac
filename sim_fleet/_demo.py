"""``vgm demo`` (``make demo``): the whole system on the built-in floor in a few minutes.

Builds the floor's map if it is missing, starts a worker and the scheduler as
processes, drives simulated robots along random routes in real time with a
live progress line, and prints a summary: per robot its error against the
truth, requests and replies, and where its MCAP log is; plus a picture of the
true and fused trajectories over the map.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from fleet import logs
from fleet.config import Config
from fleet.mapdb import open_map

from ._drive import simulate
from ._services import Service
from ._routes import routes


def plot_trajectories(db, log_paths: list[Path], path: Path, *, goals: list[list[tuple]] | None = None) -> Path:
    """True (thin) and fused (thick) trajectories of each robot over the occupancy grid, in ``vgm map
    show``'s colours (dark obstacles, light drivable floor), with each robot's start (circle) and goals
    (stars: ``goals``, one list per log, else the goals its log names) and a legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from map_builder import OCCUPANCY_COLOURS

    fig, ax = plt.subplots(figsize=(10, 5.5))
    ax.imshow(db.occupancy.codes, origin="lower", extent=db.occupancy.extent, cmap=OCCUPANCY_COLOURS, vmin=0, vmax=4,
              interpolation="nearest")
    handles = []
    for i, log_path in enumerate(log_paths):
        robot = logs.read_robot_log(log_path)
        color = plt.cm.tab10(i % 10)
        if len(robot.truth):
            ax.plot(robot.truth[:, 0], robot.truth[:, 1], color=color, lw=0.8, alpha=0.6)
        if len(robot.fused):
            ax.plot(robot.fused[:, 0], robot.fused[:, 1], color=color, lw=2.0, alpha=0.9)
        start = robot.truth[0] if len(robot.truth) else robot.fused[0] if len(robot.fused) else None
        if start is not None:
            ax.plot(start[0], start[1], "o", color=color, ms=7, mec="black", mew=0.8)
        targets = goals[i] if goals is not None else [(x, y) for _, x, y in robot.goals]
        if targets:
            xy = np.array(targets, float).reshape(-1, 2)
            ax.plot(xy[:, 0], xy[:, 1], "*", color=color, ms=12, mec="black", mew=0.6, ls="none")
        handles.append(Line2D([], [], color=color, lw=2.0, label=robot.robot_id))
    handles += [Line2D([], [], color="grey", lw=0.8, label="truth"),
                Line2D([], [], color="grey", lw=2.0, label="fused"),
                Line2D([], [], marker="o", color="grey", mec="black", ls="none", label="start"),
                Line2D([], [], marker="*", color="grey", mec="black", ms=12, ls="none", label="goal")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.9)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("simulated robots: truth (thin) and fused (thick)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_fleet(config: Config, map_dir: Path, out: Path, *, robots: int, seconds: float, device: str,
              rig_yaws_deg=None) -> dict:
    """The fleet part of the demo on an existing map; returns the summaries and output paths.
    ``rig_yaws_deg``: every robot's cameras' mounts (a rig), or None (one camera)."""
    db = open_map(map_dir)
    specs = routes(db, robots)
    for spec in specs:
        spec.log_path = out / "logs" / f"{spec.robot_id}.mcap"
    print(f"starting the scheduler and a worker ({db.template_count} templates) ...", flush=True)
    started = time.perf_counter()

    def progress(t, agents, truths):
        replies = sum(sum(a.stats.replies.values()) for a in agents)
        errors = [math.hypot(*(a.ekf.pose[:2] - truth[:2])) for a, truth in zip(agents, truths) if a.ekf is not None]
        goals = sum(len(a.goals) for a in agents)
        print(f"\r  {t:5.0f} / {seconds:.0f} s  {len(agents)} robots  {replies} replies  goals left {goals:3d}  "
              f"median error {np.median(errors) if errors else math.nan:.2f} m   ", end="", flush=True)

    with Service([db.path], workers=1, device=device, fleet="demo") as service:
        print(f"service up in {time.perf_counter() - started:.0f} s; driving {robots} robots for {seconds:.0f} s",
              flush=True)
        summaries = simulate(config, db.path, specs, seconds=seconds, connect=[service.endpoint], fleet="demo",
                             device=device, progress=progress, rig_yaws_deg=rig_yaws_deg)
    print()
    picture = plot_trajectories(db, [s.log_path for s in specs], out / "trajectories.png",
                                goals=[s.goals for s in specs])
    return {"robots": summaries, "trajectories": picture, "logs": out / "logs"}
