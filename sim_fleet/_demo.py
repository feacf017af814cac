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

from ._drive import RobotSpec, simulate
from ._loadtest import Service


def routes(db, count: int, *, goals: int = 3, seed: int = 0) -> list[RobotSpec]:
    """``count`` robots at random template positions, each with ``goals`` goals 3-10 m apart."""
    rng = np.random.default_rng(seed)
    xy = db.positions
    specs = []
    for i in range(count):
        here = xy[rng.integers(len(xy))]
        start = (float(here[0]), float(here[1]), float(rng.uniform(-math.pi, math.pi)))
        targets = []
        for _ in range(goals):
            d = np.linalg.norm(xy - here, axis=1)
            choices = np.flatnonzero((d > 3.0) & (d < 10.0))
            here = xy[rng.choice(choices)] if len(choices) else xy[rng.integers(len(xy))]
            targets.append((float(here[0]), float(here[1])))
        specs.append(RobotSpec(f"robot-{i}", start, targets))
    return specs


def plot_trajectories(db, log_paths: list[Path], path: Path) -> Path:
    """True (thin) and fused (thick) trajectories of each robot over the occupancy grid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5.5))
    ax.imshow(db.occupancy.codes == db.occupancy.DRIVABLE, origin="lower", extent=db.occupancy.extent,
              cmap="Greys", alpha=0.35)
    for i, log_path in enumerate(log_paths):
        tracks = {"/truth/pose": [], "/robot/pose": []}
        for topic, _, _, message in logs.read_log(log_path, topics=list(tracks)):
            p = message["pose"]["position"]
            tracks[topic].append((p["x"], p["y"]))
        color = plt.cm.tab10(i % 10)
        for topic, width in (("/truth/pose", 0.8), ("/robot/pose", 2.0)):
            if tracks[topic]:
                a = np.array(tracks[topic])
                ax.plot(a[:, 0], a[:, 1], color=color, lw=width, alpha=0.9 if width > 1 else 0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("simulated robots: truth (thin) and fused (thick)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_fleet(config: Config, map_dir: Path, out: Path, *, robots: int, seconds: float, device: str) -> dict:
    """The fleet part of the demo on an existing map; returns the summaries and output paths."""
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
                             device=device, progress=progress)
    print()
    picture = plot_trajectories(db, [s.log_path for s in specs], out / "trajectories.png")
    return {"robots": summaries, "trajectories": picture, "logs": out / "logs"}
