"""The robot's EKF against a plain numpy EKF, and its delay compensation, gate and yaw wrap on
synthetic trajectories with known truth."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from fleet.config import load_config
from robot_agent._ekf import DelayedEkf, allowed_speed, noise_at_least, wrap_angle
from robot_agent._models import process_noise


def _config(**changes):
    return dataclasses.replace(load_config().ekf, **changes)


class PlainEkf:
    """A textbook EKF over the same state, with the Jacobian written by hand: the reference."""

    def __init__(self, config, pose, std=(1.0, 1.0, 0.5)):
        self.x = np.array([pose[0], pose[1], pose[2], 0.0, 0.0, 0.0])
        self.p = np.diag([std[0] ** 2, std[1] ** 2, std[2] ** 2, 0.25, 0.25, 0.25])
        self.dt = 1.0 / config.predict_hz
        self.q = process_noise(self.dt, config.process_accel_std, config.process_yaw_accel_std)
        self.c = config

    def step(self):
        x, y, th, vx, vy, w = self.x
        dt = self.dt
        c, s = math.cos(th), math.sin(th)
        self.x = np.array([x + (vx * c - vy * s) * dt, y + (vx * s + vy * c) * dt, wrap_angle(th + w * dt), vx, vy, w])
        a = np.eye(6)
        a[0, 2], a[0, 3], a[0, 4] = (-vx * s - vy * c) * dt, c * dt, -s * dt
        a[1, 2], a[1, 3], a[1, 4] = (vx * c - vy * s) * dt, s * dt, c * dt
        a[2, 5] = dt
        self.p = a @ self.p @ a.T + self.q

    def update(self, z, idx, r):
        h = np.zeros((3, 6))
        h[range(3), idx] = 1
        y = z - self.x[idx]
        if idx[2] == 2:
            y[2] = wrap_angle(y[2])
        s = h @ self.p @ h.T + r
        k = self.p @ h.T @ np.linalg.inv(s)
        self.x = self.x + k @ y
        self.x[2] = wrap_angle(self.x[2])
        self.p = (np.eye(6) - k @ h) @ self.p


def test_matches_a_plain_numpy_ekf_without_delay():
    config = _config(delay_slots=1, pose_smoothing_steps=1, gate_probability=0.999999)
    ekf, plain = DelayedEkf(config, [1.0, 2.0, 0.3], time_s=0.0), PlainEkf(config, [1.0, 2.0, 0.3])
    rng = np.random.default_rng(0)
    r_twist = np.eye(3) * config.odometry_velocity_std**2
    r_pose = np.diag([config.vgm_xy_std_m**2, config.vgm_xy_std_m**2, config.vgm_yaw_std_rad**2])
    for k in range(40):
        ekf.step()
        plain.step()
        twist = np.array([0.5, 0.1, 0.2]) + rng.normal(0, 0.05, 3)
        ekf.update_twist(twist)
        plain.update(twist, [3, 4, 5], r_twist)
        if k % 10 == 9:
            fix = plain.x[:3] + rng.normal(0, 0.05, 3)
            assert ekf.update_pose(fix, ekf.time_s)
            plain.update(fix, [0, 1, 2], r_pose)
        np.testing.assert_allclose(ekf.state, plain.x, atol=1e-9)
        np.testing.assert_allclose(ekf.covariance, plain.p, atol=1e-9)


def test_odometry_between_steps_fused_as_one_update_matches_one_update_per_sample():
    config = _config(delay_slots=1, pose_smoothing_steps=1, gate_probability=0.999999)
    ekf, plain = DelayedEkf(config, [1.0, 2.0, 0.3], time_s=0.0), PlainEkf(config, [1.0, 2.0, 0.3])
    rng = np.random.default_rng(1)
    for k in range(30):
        ekf.step()
        plain.step()
        for _ in range(5):  # 50 Hz odometry, 10 Hz steps; some samples with their own noise
            twist = np.array([0.4, -0.1, 0.3]) + rng.normal(0, 0.05, 3)
            std = None if rng.random() < 0.5 else float(rng.uniform(0.1, 1.5))
            ekf.update_twist(twist, std=std)
            plain.update(twist, [3, 4, 5], np.eye(3) * (config.odometry_velocity_std if std is None else std) ** 2)
            # The present as read between steps, before the stack is updated.
            np.testing.assert_allclose(np.r_[ekf.pose, ekf.velocity], plain.x, atol=1e-9)
            np.testing.assert_allclose(ekf.pose_covariance, plain.p[:3, :3], atol=1e-9)
        if k % 10 == 9:
            fix = plain.x[:3] + rng.normal(0, 0.05, 3)
            assert ekf.update_pose(fix, ekf.time_s)
            plain.update(fix, [0, 1, 2], np.diag([config.vgm_xy_std_m**2] * 2 + [config.vgm_yaw_std_rad**2]))
        np.testing.assert_allclose(ekf.state, plain.x, atol=1e-9)
        np.testing.assert_allclose(ekf.covariance, plain.p, atol=1e-9)
        np.testing.assert_array_equal(ekf.covariance, ekf.covariance.T)
    with pytest.raises(ValueError, match="std"):
        ekf.update_twist([0.0, 0.0, 0.0], std=0.0)


def _drive(ekf, *, seconds, delay_s, fix_std, rng, apply_delay=True, outlier_at=None, yaw0=0.0, omega=0.3):
    """Drives a circle at 0.5 m/s; 50 Hz odometry, 1 Hz fixes that arrive ``delay_s`` late.
    Returns the mean x-y error of the filter over the run (after the first second)."""
    dt_odom = 1 / 50
    truth = np.array([0.0, 0.0, yaw0])
    history = []  # (time, truth)
    pending = []  # (arrival time, capture time, fix)
    errors, t = [], 0.0
    vx, vy = 0.5, 0.0
    results = []
    while t < seconds:
        t += dt_odom
        c, s = math.cos(truth[2]), math.sin(truth[2])
        truth = truth + np.array([(vx * c - vy * s) * dt_odom, (vx * s + vy * c) * dt_odom, omega * dt_odom])
        truth[2] = wrap_angle(truth[2])
        history.append((t, truth.copy()))
        ekf.advance_to(t)
        ekf.update_twist(np.array([vx, vy, omega]) + rng.normal(0, 0.02, 3))
        if abs(t - round(t)) < dt_odom / 2 and t > 0.5:
            fix = truth + rng.normal(0, fix_std, 3)
            if outlier_at is not None and abs(t - outlier_at) < dt_odom / 2:
                fix = fix + np.array([5.0, 0.0, 0.0])
            pending.append((t + delay_s, t, fix))
        for item in [p for p in pending if p[0] <= t]:
            pending.remove(item)
            results.append(ekf.update_pose(item[2], item[1] if apply_delay else t))
        if t > 1.0:
            errors.append(math.hypot(*(ekf.pose[:2] - truth[:2])))
            errors_yaw = abs(wrap_angle(ekf.pose[2] - truth[2]))
            assert errors_yaw < 0.5
    return float(np.mean(errors)), results


def test_the_delayed_slot_beats_ignoring_the_delay():
    config = _config()
    compensated = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.1, 0.1, 0.05))
    naive = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.1, 0.1, 0.05))
    good, _ = _drive(compensated, seconds=30, delay_s=0.6, fix_std=0.03, rng=np.random.default_rng(1))
    bad, _ = _drive(naive, seconds=30, delay_s=0.6, fix_std=0.03, rng=np.random.default_rng(1), apply_delay=False)
    assert good < 0.7 * bad, (good, bad)
    assert good < 0.15


def test_a_5_m_outlier_is_rejected_and_a_02_m_fix_accepted():
    config = _config()
    ekf = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.1, 0.1, 0.05))
    for _ in range(20):
        ekf.step()
        ekf.update_twist([0.0, 0.0, 0.0])
    assert not ekf.update_pose(ekf.pose + [5.0, 0.0, 0.0], ekf.time_s)
    assert ekf.diagnostics.rejected_gate == 1 and ekf.diagnostics.last_mahalanobis2 > ekf.gate
    assert np.linalg.norm(ekf.pose[:2]) < 0.05  # untouched
    assert ekf.update_pose(ekf.pose + [0.2, 0.0, 0.0], ekf.time_s)
    # In a drive: the outlier's second is rejected, the run stays accurate.
    ekf = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.1, 0.1, 0.05))
    error, accepted = _drive(ekf, seconds=12, delay_s=0.3, fix_std=0.03, rng=np.random.default_rng(2), outlier_at=6.0)
    assert accepted.count(False) == 1 and error < 0.15


def test_yaw_across_plus_minus_pi():
    config = _config()
    ekf = DelayedEkf(config, [0.0, 0.0, math.pi - 0.05], time_s=0.0, pose_std=(0.1, 0.1, 0.05))
    error, accepted = _drive(ekf, seconds=8, delay_s=0.3, fix_std=0.02, rng=np.random.default_rng(3),
                             yaw0=math.pi - 0.05, omega=0.4)  # crosses +pi within the first second
    assert all(accepted) and error < 0.15
    assert -math.pi <= ekf.pose[2] < math.pi


def test_too_old_fixes_are_rejected_and_the_window_follows_eq_20():
    config = _config(delay_slots=10)
    ekf = DelayedEkf(config, [1.0, 1.0, 0.0], time_s=0.0)
    ekf.advance_to(3.0)
    assert not ekf.update_pose([1.0, 1.0, 0.0], capture_time_s=1.5)  # 1.5 s ago, the stack holds 1 s
    assert ekf.diagnostics.rejected_too_old == 1
    window = ekf.search_window()
    c = ekf.covariance
    assert window.m_d == pytest.approx(0.30 + math.sqrt(c[0, 0] + c[1, 1]))
    assert window.m_theta == pytest.approx(0.15 + math.sqrt(c[2, 2]))
    with pytest.raises(ValueError):
        ekf.update_pose([float("nan"), 0.0, 0.0], 3.0)


def test_speed_falls_with_uncertainty_and_stops_when_lost():
    config = _config()
    sure = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.05, 0.05, 0.05))
    unsure = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.8, 0.8, 0.3))
    lost = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(3.0, 3.0, 1.0))
    assert allowed_speed(sure, 1.0) == pytest.approx(1.0)
    assert 0.0 < allowed_speed(unsure, 1.0) < 1.0
    assert lost.lost and allowed_speed(lost, 1.0) == 0.0


def test_a_growing_covariance_ellipse_warns_once_and_rearms_after_fixes(caplog):
    config = _config()
    ekf = DelayedEkf(config, [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.1, 0.1, 0.05), ellipse_warning_m=1.0,
                     name="r7")
    major, minor, _ = ekf.covariance_ellipse()
    assert major == pytest.approx(math.sqrt(chi2.ppf(0.95, 2)) * 0.1) and minor == pytest.approx(major)
    # Odometry only, no fixes: the position variance grows until the 95 % ellipse passes 1 m.
    with caplog.at_level("WARNING", logger="robot_agent._ekf"):
        for _ in range(600):
            ekf.step()
            ekf.update_twist([0.5, 0.0, 0.0])
            if ekf.diagnostics.ellipse_warnings:
                break
    d = ekf.diagnostics
    assert d.ellipse_warnings == 1 and 1.0 < d.ellipse_semi_major_m < 1.05, d
    ekf.step()  # the check runs after each prediction step, on the closed form of the 2 x 2 eigenvalue
    assert d.ellipse_semi_major_m == pytest.approx(ekf.covariance_ellipse()[0])
    assert [r.getMessage() for r in caplog.records if "ellipse" in r.getMessage()][0].startswith("r7: t=")
    assert ekf.xy_std < config.lost_xy_std_m  # a warning before the robot is lost
    for _ in range(50):  # still beyond the bound: no second warning
        ekf.step()
        ekf.update_twist([0.5, 0.0, 0.0])
    assert ekf.diagnostics.ellipse_warnings == 1
    # Fixes shrink it under 80 % of the bound, which arms the warning again; a second gap warns again.
    for _ in range(30):
        for _ in range(10):
            ekf.step()
            ekf.update_twist([0.5, 0.0, 0.0])
        ekf.update_pose(ekf.pose, ekf.time_s)
    assert ekf.diagnostics.ellipse_semi_major_m < 0.8
    for _ in range(600):
        ekf.step()
        ekf.update_twist([0.5, 0.0, 0.0])
    assert ekf.diagnostics.ellipse_warnings == 2
    assert sum("ellipse" in w for w in ekf.diagnostics.warnings) == 2


def test_a_well_fixed_drive_raises_no_ellipse_warning():
    ekf = DelayedEkf(_config(), [0.0, 0.0, 0.0], time_s=0.0, pose_std=(0.1, 0.1, 0.05))
    _drive(ekf, seconds=10, delay_s=0.3, fix_std=0.05, rng=np.random.default_rng(4))
    assert ekf.diagnostics.ellipse_warnings == 0 and 0 < ekf.diagnostics.ellipse_semi_major_m < 1.0


def test_fix_noise_is_never_below_table_iv_and_widens_with_the_reply():
    """The reply's covariance (a softmax over neighbours: a few centimetres, a few mrad) cannot make R
    tighter than Table IV's 0.2 m / 0.2 rad; where it is wider (a corridor's smeared peak) it widens R."""
    floor = np.diag([0.2**2, 0.2**2, 0.2**2])
    tight = np.diag([0.06**2, 0.05**2, 0.004**2])
    np.testing.assert_allclose(noise_at_least(tight, floor), floor, atol=1e-12)
    along = np.array([[0.5**2, 0.0, 0.0], [0.0, 0.03**2, 0.0], [0.0, 0.0, 0.01**2]])
    rotation = np.eye(3)
    rotation[:2, :2] = [[math.cos(0.6), -math.sin(0.6)], [math.sin(0.6), math.cos(0.6)]]
    corridor = rotation @ along @ rotation.T
    r = noise_at_least(corridor, floor)
    for m in (floor, corridor):  # R >= both, in every direction
        assert np.linalg.eigvalsh(r - m).min() > -1e-12
    direction = rotation[:, 0]
    assert direction @ r @ direction == pytest.approx(0.5**2)
    # An accepted fix is then weighed by that R: a 0.15 m error barely moves a settled filter.
    config = _config(use_reply_covariance=True)
    ekf = DelayedEkf(config, (0.0, 0.0, 0.0), time_s=0.0, pose_std=(0.05, 0.05, 0.02))
    ekf.step()
    assert ekf.update_pose((0.15, 0.0, 0.0), ekf.time_s, covariance=tight)
    np.testing.assert_allclose(ekf.diagnostics.last_fix[1], floor, atol=1e-12)
    assert abs(ekf.pose[0]) < 0.03
