"""The EKF's motion and measurement models, written once in casadi with their Jacobians.

State (paper Eq. 19): ``[x, y, theta, vx, vy, omega]``: the pose in the map frame and the body-frame
velocities of an omnidirectional base. Over a step ``dt`` the pose moves by the body velocity
rotated into the map frame; the velocities stay (a random walk, through the process noise).

Measurements: a VGM fix observes ``[x, y, theta]``; odometry observes ``[vx, vy, omega]``.
"""

from __future__ import annotations

from functools import cache

import casadi
import numpy as np

STATE_SIZE = 6
X, Y, THETA, VX, VY, OMEGA = range(STATE_SIZE)


@cache
def _motion() -> casadi.Function:
    state = casadi.SX.sym("state", STATE_SIZE)
    dt = casadi.SX.sym("dt")
    x, y, theta, vx, vy, omega = (state[i] for i in range(STATE_SIZE))
    moved = casadi.vertcat(
        x + (vx * casadi.cos(theta) - vy * casadi.sin(theta)) * dt,
        y + (vx * casadi.sin(theta) + vy * casadi.cos(theta)) * dt,
        theta + omega * dt,
        vx,
        vy,
        omega,
    )
    return casadi.Function("motion", [state, dt], [moved, casadi.jacobian(moved, state)],
                           ["state", "dt"], ["next", "jacobian"])


def motion(state: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``f(state, dt)`` (6,) and its Jacobian ``df/dstate`` (6, 6); theta is not wrapped here."""
    moved, jacobian = _motion()(state, dt)
    return np.asarray(moved).ravel(), np.asarray(jacobian)


@cache
def _observation(indices: tuple[int, ...]) -> casadi.Function:
    state = casadi.SX.sym("state", STATE_SIZE)
    observed = casadi.vertcat(*(state[i] for i in indices))
    return casadi.Function("observe", [state], [observed, casadi.jacobian(observed, state)])


def pose_observation(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``h(state) = [x, y, theta]`` (3,) and its Jacobian (3, 6)."""
    observed, jacobian = _observation((X, Y, THETA))(state)
    return np.asarray(observed).ravel(), np.asarray(jacobian)


def twist_observation(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``h(state) = [vx, vy, omega]`` (3,) and its Jacobian (3, 6)."""
    observed, jacobian = _observation((VX, VY, OMEGA))(state)
    return np.asarray(observed).ravel(), np.asarray(jacobian)


def process_noise(dt: float, accel_std: float, yaw_accel_std: float) -> np.ndarray:
    """(6, 6) diagonal process noise of one step.

    The velocities random-walk with white acceleration of these standard deviations
    (variance ``std^2 dt``); the pose gets what that integrates to over the step
    (``std^2 dt^3 / 3``). The position-velocity cross terms of the exact model are
    left out because the velocities live in the body frame and the pose in the map's.
    """
    diagonal = [accel_std**2 * dt**3 / 3, accel_std**2 * dt**3 / 3, yaw_accel_std**2 * dt**3 / 3,
                accel_std**2 * dt, accel_std**2 * dt, yaw_accel_std**2 * dt]
    return np.diag(diagonal)
