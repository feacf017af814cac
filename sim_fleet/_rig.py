"""Simulated camera rigs (``--cameras N|YAW,...``): several cameras on one body, each at its mount yaw.

Without a rig (``yaws_deg`` None) a robot has the map's one camera and each render gives it one
frame, exactly as before rigs; with one, its agent gets the list of cameras
(:class:`robot_agent.RobotAgent` takes a rig) and each render gives it one frame per camera,
camera ``k`` rendered at the body's yaw plus mount ``k``, all robots' cameras in one batch.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np


def rig_cameras(camera, yaws_deg):
    """``camera`` (a :class:`robot_agent.Camera`) itself without a rig (None), else one copy per
    mount yaw in ``yaws_deg`` (degrees, counter-clockwise from the body's +x): a list."""
    if yaws_deg is None:
        return camera
    return [replace(camera, yaw_offset_rad=math.radians(float(yaw))) for yaw in yaws_deg]


def render_rig(sim, poses, cameras, *, seed: int = 0) -> list:
    """Each body pose's view: its frame (one camera), or its list of frames (a rig, ``cameras`` a list).

    Args:
        sim: a :class:`~sim_fleet._camera.SimCamera`.
        poses: (B, 3) true body poses ``(x, y, yaw)``.
        cameras: one camera, or a rig's (each with its ``yaw_offset_rad``).
        seed: the render's noise seed.
    """
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    if not isinstance(cameras, (list, tuple)):
        return list(sim.render(poses, seed=seed))
    mounts = np.array([c.yaw_offset_rad for c in cameras], np.float64)
    k = len(mounts)
    views = np.repeat(poses, k, axis=0)
    views[:, 2] += np.tile(mounts, len(poses))
    frames = sim.render(views, seed=seed)
    return [list(frames[i * k:(i + 1) * k]) for i in range(len(poses))]
