"""Where simulated robots start and go: a start pose and goals per robot, drawn on a map."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class RobotSpec:
    """One simulated robot: its name, true start pose ``(x, y, yaw)``, goals in order, its log."""

    robot_id: str
    start: tuple[float, float, float]
    goals: list[tuple[float, float]] = field(default_factory=list)
    log_path: Path | None = None
    known_start: bool = True  # False: the agent is not told its start and localizes globally first
    ros2_namespace: str | None = None  # its log also carries ROS 2 channels in this namespace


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
