"""The frames of a turn in place, gathered by a searching robot until they cover the view (robot_agent._turn)."""

import math

import numpy as np
import pytest

from fleet.config import load_config
from fleet.panorama import intrinsics
from fleet.query import EdgeQuery
from robot_agent import Camera
from robot_agent._turn import TurnCapture, horizontal_fov

WIDTH = 360


def camera(yaw_offset_rad: float = 0.0) -> Camera:
    return Camera(320, 240, intrinsics(320, 240, math.radians(70)), np.zeros(5), yaw_offset_rad=yaw_offset_rad)


def a_query(seed: int, yaw_offset_rad: float = 0.0) -> EdgeQuery:
    """A frame's edges as robot_agent.edge_query gives them: the camera's mount travels along."""
    rng = np.random.default_rng(seed)
    cells = np.unique(np.column_stack([rng.integers(0, 50, 80), rng.integers(-35, 35, 80)]), axis=0)
    return EdgeQuery(cells[:, 0].astype(np.int16), cells[:, 1].astype(np.int16), 0.05, yaw_offset_rad)


def test_the_field_of_view_comes_from_the_intrinsics():
    assert math.degrees(horizontal_fov(camera())) == pytest.approx(70.0, abs=0.2)


def test_a_full_turn_is_done_once_its_frames_cover_the_view():
    config = load_config().relocalize
    capture = TurnCapture(config, [camera()], WIDTH)
    omega, dt, t = 0.6, 0.02, 0.0
    frames = 0
    while not capture.done:
        t += dt
        capture.moved(t, (0.0, 0.0, omega), dt)
        if round(t / dt) % 50 == 0:  # a frame a second
            capture.add(t, [a_query(frames) if frames % 3 else None])  # every third below the edge rule
            frames += 1
        assert t < 20
    # 70 degrees of view and 0.6 rad/s: a full view after turning 290 degrees, in 9 seconds or so.
    assert math.degrees(capture.yaw) >= 360 - 70 - 1
    assert 8 <= frames <= 11 and capture.bare_frames == math.ceil(frames / 3)
    stitched = capture.stitched()
    assert stitched.capture_time_s == pytest.approx(capture.frames[-1][0])
    assert len(stitched.frame_times_s) == frames - capture.bare_frames
    assert stitched.query.size > a_query(1).size
    # Each frame's yaw is the odometry's at its capture time: 0.6 rad/s since the start.
    np.testing.assert_allclose(stitched.odometry_yaws, 0.6 * np.array(stitched.frame_times_s), atol=1e-9)


def test_a_rig_covers_the_view_at_once():
    config = load_config().relocalize
    rig = [camera(k * 2 * math.pi / 6) for k in range(6)]
    capture = TurnCapture(config, rig, WIDTH)
    capture.moved(0.0, (0.0, 0.0, 0.0), 0.0)
    capture.add(0.0, [a_query(k, c.yaw_offset_rad) for k, c in enumerate(rig)])
    assert capture.done and capture.covered_deg == 360.0
    assert capture.stitched().query.yaw_offset_rad == pytest.approx(rig[-1].yaw_offset_rad)


def test_no_frame_with_edges_gives_no_query():
    capture = TurnCapture(load_config().relocalize, [camera()], WIDTH)
    capture.add(0.0, [None])
    assert capture.stitched() is None and not capture.done


def test_moving_away_starts_the_capture_again():
    capture = TurnCapture(load_config().relocalize, [camera()], WIDTH)
    capture.moved(0.0, (0.0, 0.0, 0.0), 0.0)
    capture.add(0.0, [a_query(0)])
    capture.moved(0.5, (0.1, 0.0, 0.5), 0.5)  # 5 cm: still in place
    assert len(capture.frames) == 1
    capture.moved(1.5, (0.1, 0.0, 0.5), 1.0)  # 15 cm in all: the frames no longer share a centre
    assert not capture.frames and capture.covered_deg == 0.0 and capture.stitched() is None


def test_odometry_noise_turning_in_place_does_not_restart_the_view():
    """Wheel odometry turning in place reads a centimetre a second of speed either way: the view is
    restarted by where the body went, not by the sum of those readings."""
    capture = TurnCapture(load_config().relocalize, [camera()], WIDTH)
    rng = np.random.default_rng(0)
    capture.moved(0.0, (0.0, 0.0, 0.0), 0.0)
    capture.add(0.0, [a_query(0)])
    for k in range(1, 1001):  # 20 s at 50 Hz: 0.2 m of |speed| summed
        capture.moved(k * 0.02, (rng.normal(0.0, 0.01), rng.normal(0.0, 0.01), 0.6), 0.02)
    assert len(capture.frames) == 1


def test_a_view_that_does_not_grow_is_overdue_after_a_turns_time():
    """A base that does not turn (or no odometry: a camera alone) never completes its view: after a
    full turn's time at turn_rad_s and a margin, the search asks with single frames instead."""
    config = load_config().relocalize
    capture = TurnCapture(config, [camera()], WIDTH)
    capture.add(1.0, [a_query(0)])
    turn_s = 2 * math.pi / config.turn_rad_s
    assert not capture.overdue(1.0 + turn_s) and capture.overdue(1.0 + turn_s + 6.0) and not capture.done
