"""The simulated base's motion, shared by every simulator clock (real time and accelerated).

A body velocity ``(vx, vy, omega)`` in the robot frame moves a pose ``(x, y, yaw)``
for ``dt`` (:func:`integrate`; dead reckoning uses the same step). A true body may
touch clearance cells but not pass obstacles: :func:`step_bodies` holds a blocked
body where it was and says which were blocked, so a caller can count collisions
as the steps where a body becomes blocked; a blocked body's wheels stall
(:func:`wheel_twists`), which is what its odometry measures.
"""

from __future__ import annotations

import numpy as np

from fleet.mapdb import Occupancy
from fleet.panorama import wrap_angle


def integrate(poses: np.ndarray, twists: np.ndarray, dt: float) -> np.ndarray:
    """(N, 3) poses moved by (N, 3) body twists for ``dt`` (one Euler step, yaw wrapped)."""
    poses, twists = np.asarray(poses, np.float64), np.asarray(twists, np.float64)
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    moved = poses + np.stack([twists[..., 0] * c - twists[..., 1] * s, twists[..., 0] * s + twists[..., 1] * c,
                              twists[..., 2]], axis=-1) * dt
    moved[..., 2] = wrap_angle(moved[..., 2])
    return moved


def step_bodies(occupancy: Occupancy, truths: np.ndarray, commands: np.ndarray,
                dt: float) -> tuple[np.ndarray, np.ndarray]:
    """True poses after ``dt`` of their commands, and (N,) which bodies obstacles held back.

    A blocked body keeps its position (it may still turn in place).
    """
    moved = integrate(truths, commands, dt)
    codes = occupancy.code_at(moved[:, :2])
    blocked = (codes != Occupancy.DRIVABLE) & (codes != Occupancy.CLEARANCE)
    moved[blocked, :2] = np.asarray(truths)[blocked, :2]
    return moved, blocked


def wheel_twists(commands: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """(N, 3) the body twists the wheels of (N, 3) ``commands`` drive: a blocked body's wheels stall
    in x and y (it may still turn in place)."""
    commands = np.asarray(commands, np.float64)
    return np.where(np.asarray(blocked, bool)[:, None], commands * [0.0, 0.0, 1.0], commands)
