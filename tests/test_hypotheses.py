"""The places a searching robot keeps (robot_agent._hypotheses): motion, evidence, commits, exploration."""

import math

import numpy as np
import pytest

from fleet.config import load_config
from fleet.mapdb import Occupancy
from robot_agent._hypotheses import Exploration, Places, compose_pose, relative_pose


def room(width_m=10.0, depth_m=6.0, resolution=0.05):
    """A drivable width x depth room from (0, 0), walled by a cell of obstacle."""
    codes = np.full((int(depth_m / resolution), int(width_m / resolution)), Occupancy.DRIVABLE, np.uint8)
    codes[[0, -1], :] = codes[:, [0, -1]] = Occupancy.OBSTACLE
    return Occupancy(codes, (0.0, 0.0), resolution)


def hypothesis(x, y, yaw, p_right=0.5):
    return {"x": x, "y": y, "yaw": yaw, "score": 0.5, "p_right": p_right}


@pytest.fixture
def config():
    return load_config()


def test_relative_and_compose_are_inverse():
    rng = np.random.default_rng(1)
    for a, b in zip(rng.uniform(-5, 5, (20, 3)), rng.uniform(-5, 5, (20, 3))):
        a[2], b[2] = a[2] % 6.28 - 3.14, b[2] % 6.28 - 3.14
        back = compose_pose(a, relative_pose(a, b))
        np.testing.assert_allclose(back[:2], b[:2], atol=1e-12)
        assert abs((back[2] - b[2] + math.pi) % (2 * math.pi) - math.pi) < 1e-12


def test_a_late_global_answer_is_carried_to_now_by_the_motion_since_its_frame(config):
    places = Places(config.relocalize, config.ekf, room())
    places.frame_sent(7)
    for _ in range(15):  # 1.5 s turning at 0.6 rad/s while the global search runs
        places.predict((0.0, 0.0, 0.6), 0.1)
    places.seed([hypothesis(3.0, 2.0, 0.2), hypothesis(7.0, 4.0, -1.0)], 1.5, seq=7)
    yaws = sorted(float(p.pose[2]) for p in places.places)
    np.testing.assert_allclose(yaws, sorted([0.2 + 0.9, -1.0 + 0.9]), atol=1e-9)
    assert places.none_weight == pytest.approx(config.relocalize.null_weight)
    assert sum(p.weight for p in places.places) + places.none_weight == pytest.approx(1.0)


def test_a_place_that_drives_into_a_wall_dies(config):
    places = Places(config.relocalize, config.ekf, room())
    places.seed([hypothesis(9.5, 3.0, 0.0), hypothesis(3.0, 3.0, 0.0)], 0.0)
    for _ in range(20):  # 1 m forward: the first place leaves the room
        places.predict((0.5, 0.0, 0.0), 0.1)
    assert [round(float(p.pose[0]), 3) for p in places.places] == [4.0] and places.deaths == 1


def test_sure_fixes_take_the_belief_and_it_commits_after_commit_frames(config):
    r = config.relocalize
    places = Places(r, config.ekf, room())
    places.seed([hypothesis(2.0, 2.0, 0.0), hypothesis(8.0, 4.0, 0.0), hypothesis(2.6, 2.0, 0.0)], 0.0)
    right, wrong, neighbour = sorted(places.places, key=lambda p: (p.pose[0], p.pose[1]))[0], \
        max(places.places, key=lambda p: p.pose[0]), sorted(places.places, key=lambda p: p.pose[0])[1]
    before = {p.id: p.weight for p in places.places}
    seq = 0
    for p in places.places:  # evidence at the calibration's base rate changes nothing
        places.sent(p, seq)
        places.judge(p.id, seq, "ok", p.pose, r.prior_right)
    assert {p.id: p.weight for p in places.places} == pytest.approx(before)
    commits = []
    for frame in range(1, 6):
        for p in list(places.places):
            seq += 1
            places.sent(p, seq)
            sure = p is not wrong
            places.judge(p.id, seq, "ok", p.pose + [0.05, 0.0, 0.0] if sure else p.pose, 0.9 if sure else 0.05)
        commits.append(places.end_frame())
    # The two neighbours (0.6 m apart: one place to the robot) hold the belief together.
    assert places.share_near(right) >= r.commit_share and wrong.weight < 0.01
    assert commits[: r.commit_frames - 1] == [None] * (r.commit_frames - 1)
    assert commits[r.commit_frames - 1] is not None and commits[r.commit_frames - 1].id in (right.id, neighbour.id)
    assert right.fixes >= 1 and right.pose[0] > 2.0  # its believed fixes moved it


def test_a_fix_corrects_the_place_at_its_capture_and_carries_the_motion_since(config):
    places = Places(config.relocalize, config.ekf, room())
    places.seed([hypothesis(3.0, 3.0, 0.0)], 0.0)
    (place,) = places.places
    places.sent(place, 1)  # captured at (3, 3, 0)
    for _ in range(10):  # then 1 m forward before the reply arrives
        places.predict((1.0, 0.0, 0.0), 0.1)
    places.judge(place.id, 1, "ok", (3.0, 3.4, 0.0), 0.95, covariance=None)  # the fix: 0.4 m to the left
    assert place.pose[0] == pytest.approx(4.0, abs=0.01)  # the motion since capture is kept
    assert 3.0 < place.pose[1] < 3.4  # pulled toward the fix by the Kalman gain
    gain = 0.3**2 / (0.3**2 + config.ekf.vgm_xy_std_m**2)
    assert place.pose[1] == pytest.approx(3.0 + 0.4 * gain, rel=0.1)


def test_no_place_left_or_none_likelier_asks_a_new_global_search(config):
    places = Places(config.relocalize, config.ekf, room())
    assert places.needs_global(0.0)
    places.seed([hypothesis(3.0, 3.0, 0.0)], 0.0)
    assert not places.needs_global(1.0)
    (place,) = places.places
    for seq in range(3):
        places.sent(place, seq)
        places.judge(place.id, seq, "ok", place.pose, 0.02)  # never believed there
    assert places.none_weight > 0.5 and places.needs_global(2.0)
    places.seed([hypothesis(7.0, 3.0, 1.0), hypothesis(3.1, 3.0, 0.05)], 2.0)  # the second is held already
    assert len(places.places) == 2
    assert not places.needs_global(3.0) and places.needs_global(2.0 + config.relocalize.reseed_s)


def test_exploration_turns_round_then_moves_where_every_place_is_free(config):
    r = config.relocalize
    places = Places(r, config.ekf, room())
    # Two places facing +x: one near the east wall, one in the open. Only west is free under both.
    places.seed([hypothesis(9.3, 3.0, 0.0), hypothesis(5.0, 3.0, 0.0)], 0.0)
    explore = Exploration(r)
    dt, turned = 0.1, 0.0
    command = explore.command(places)
    while explore.phase == "turn":
        np.testing.assert_allclose(command, [0.0, 0.0, r.turn_rad_s])
        explore.moved(command, dt)
        turned += command[2] * dt
        command = explore.command(places)
    assert turned == pytest.approx(2 * math.pi, abs=r.turn_rad_s * dt)
    assert explore.phase == "aim" and abs(abs(explore.aim) - math.pi) < 0.4  # turn round, to the west
    while explore.phase == "aim":
        explore.moved(command, dt)
        for _ in range(1):
            places.predict(command, dt)
        command = explore.command(places)
    assert explore.phase == "go" and command[0] == pytest.approx(r.explore_speed) and command[2] == 0.0
    driven = 0.0
    while explore.phase == "go":
        explore.moved(command, dt)
        places.predict(command, dt)
        driven += command[0] * dt
        command = explore.command(places)
    assert driven == pytest.approx(r.explore_m, abs=r.explore_speed * dt + 1e-9) and explore.phase == "turn"
    assert len(places.places) == 2  # nobody hit a wall
