"""Simulated wheel odometry: speed-proportional noise and slowly wandering scale and yaw-rate errors.

What a base's encoders report for a true body velocity ``(vx, vy, omega)``::

    measured = (1 + scale) * true + (0, 0, yaw_bias) + speed_noise * (|v|, |v|, |omega|) * N(0, 1)

``scale`` (one error each for vx, vy and omega: a wheel radius off, mecanum
rollers slipping sideways) and ``yaw_bias`` (a yaw rate the wheels report while
the base goes straight: unequal wheels, a soft tyre) start at a random draw of
their configured standard deviations and wander as Ornstein-Uhlenbeck processes
with the configured correlation time, so they keep those deviations for ever but
change over minutes. The white noise is per sample and scales with the speed, so
it averages out; the biases do not, and make dead reckoning drift further the
farther the robot goes. At rest (a zero true velocity) the wheels do not turn
and the reading is exactly zero. Everything is drawn from one seeded generator.
"""

from __future__ import annotations

import math

import numpy as np

from fleet.config import SimConfig


class WheelOdometry:
    """One robot's odometry: :meth:`measure` each sample of the true body velocity.

    Args:
        config: the ``[sim]`` section (``odometry_*`` keys).
        seed: the generator's seed; the same seed gives the same readings.
    """

    def __init__(self, config: SimConfig, *, seed: int):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.scale = self.rng.normal(0.0, config.odometry_scale_std, 3)
        self.yaw_bias = float(self.rng.normal(0.0, config.odometry_yaw_bias_std))

    def measure(self, twist, dt: float) -> np.ndarray:
        """(3,) the reading of ``dt`` seconds at true body velocity ``twist``; the biases wander by ``dt``."""
        c = self.config
        twist = np.asarray(twist, np.float64)
        keep = math.exp(-dt / c.odometry_bias_time_s)
        spread = math.sqrt(1.0 - keep * keep)
        self.scale = self.scale * keep + spread * self.rng.normal(0.0, c.odometry_scale_std, 3)
        self.yaw_bias = self.yaw_bias * keep + spread * float(self.rng.normal(0.0, c.odometry_yaw_bias_std))
        noise = self.rng.normal(0.0, 1.0, 3)
        if not np.any(np.abs(twist) > 1e-9):
            return np.zeros(3)
        speed = math.hypot(twist[0], twist[1])
        reading = twist * (1.0 + self.scale)
        reading[2] += self.yaw_bias
        return reading + c.odometry_speed_noise * np.array([speed, speed, abs(twist[2])]) * noise
