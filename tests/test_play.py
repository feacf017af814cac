"""``vgm play``: a demo fleet's logs replay to their logged fused tracks; a replay that departs says where and why."""

import json
import time

import numpy as np
import pytest

from fleet import logs
from fleet.config import load_config
from fleet.panorama import wrap_angle
from robot_agent import describe_replay, replay


@pytest.fixture(scope="module")
def demo(small_floor, tmp_path_factory):
    """``vgm demo``'s fleet part (scheduler and worker as processes, robots in real time) on the small floor."""
    from sim_fleet._demo import run_fleet

    out = tmp_path_factory.mktemp("demo")
    before = time.time_ns()
    result = run_fleet(load_config("test-small"), small_floor.path, out, robots=3, seconds=12.0, device="cpu")
    return result, sorted((out / "logs").glob("*.mcap")), (before, time.time_ns())


def test_every_demo_robots_log_replays_to_its_logged_fused_track(demo, small_floor):
    result, paths, (before, after) = demo
    assert [p.stem for p in paths] == ["robot-0", "robot-1", "robot-2"]
    fixes = 0
    for path in paths:
        played = replay(None, path)
        robot = logs.read_robot_log(path)
        # Compared here with the log as read independently, at every logged fused time.
        assert len(robot.fused) > 50 and len(played["trajectory"]) == len(robot.fused), path
        np.testing.assert_allclose(played["trajectory"][:, 0], (robot.fused_t - robot.start_time_ns) / 1e9)
        xy = np.hypot(*(played["trajectory"][:, 1:3] - robot.fused[:, :2]).T)
        yaw = np.abs(wrap_angle(played["trajectory"][:, 3] - robot.fused[:, 2]))
        assert xy.max() <= 1e-3 and yaw.max() <= 1e-3, (path, xy.max(), yaw.max())
        assert played["departure"] is None and played["config_source"] == "run", played["departure"]
        assert played["fixes_accepted"] == robot.fused_counts[-1, 0]  # the run's own count of fixes taken
        fixes += played["fixes_accepted"]
        # Wall-clock log times, and the metadata names the run.
        assert before <= robot.fused_t[0] <= robot.fused_t[-1] <= after
        meta = played["metadata"]
        assert meta["robot_id"] == path.stem and meta["config_preset"] == "test-small"
        assert meta["map_id"] == small_floor.map_id and json.loads(meta["initial_pose"]) is not None
        assert before <= int(meta["start_time_ns"]) <= robot.fused_t[0]
        assert any("the same fused track as the log" in line for line in describe_replay(played))
    assert fixes >= 3  # the replays had fixes to agree on, not odometry alone
    assert result["trajectories"].is_file()


def test_a_replay_with_another_configuration_says_where_it_departs_and_why(demo):
    _, paths, _ = demo
    path = paths[0]
    run = logs.config_of(logs.read_metadata(path))
    other = run.replace(ekf={"vgm_xy_std_m": run.ekf.vgm_xy_std_m * 3})  # fixes weigh less
    played = replay(other, path, use_run_config=False)
    departure = played["departure"]
    assert played["config_source"] == "given" and departure is not None
    assert "another configuration" in departure["why"] and departure["xy_m"] > 1e-6
    first_fix = min(t for t, header in logs.read_robot_log(path).replies if header["status"] == "ok")
    assert departure["log_time_ns"] >= first_fix  # the same until the first fix is weighed otherwise
    assert any(line.startswith("departs from the logged fused track at") for line in describe_replay(played))
    # With the run's configuration (the default) the same log replays exactly.
    assert replay(other, path)["departure"] is None


def test_a_log_of_the_older_format_replays_close_and_says_why_not_exactly(demo, tmp_path):
    """A log without the run metadata and filter events (as written before them): the filter starts at
    the first fused pose with a guessed spread, on the given configuration."""
    _, paths, _ = demo
    source = paths[0]
    meta = logs.read_metadata(source)
    start_ns = int(meta["start_time_ns"])
    old = tmp_path / "old.mcap"
    with logs.LogWriter(old) as log:  # the old clock: robot time from 0
        for topic, _, t, message in logs.read_log(source):
            if topic != "/vgm/filter":
                log.write(topic, t - start_ns, message)
    played = replay(logs.config_of(meta), old)
    assert played["metadata"] == {} and played["config_source"] == "given"
    assert played["departure"] is not None and "older format" in played["departure"]["why"]
    assert played["max_xy_departure_m"] < 0.5  # close: the same inputs, another start
    logged = logs.read_robot_log(old)
    np.testing.assert_allclose(played["trajectory"][:, 0], logged.fused_t / 1e9)


def test_replay_refuses_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="no MCAP log"):
        replay(None, tmp_path / "missing.mcap")
    empty = tmp_path / "empty.mcap"
    logs.LogWriter(empty).close()
    with pytest.raises(ValueError, match="nothing to start|no filter start"):
        replay(None, empty)
    with pytest.raises(ValueError, match="non-negative"):
        replay(None, empty, tolerance_m=-1.0)


def _drive_by_hand(agent, frame, *, seconds: float, odometry_gap=(5.0, 7.0), bare_every: int = 4):
    """50 Hz odometry (none within ``odometry_gap``: the agent predicts alone), 1 Hz frames (every
    ``bare_every``-th a bare wall: too few edges) and the 10 Hz controller, as a source would."""
    bare = np.full_like(frame, 128)
    for k in range(1, int(seconds * 50) + 1):
        t = k / 50
        if not odometry_gap[0] <= t < odometry_gap[1]:
            agent.on_odometry(t, np.array([0.2, 0.0, 0.05]))
        if k % 50 == 0:
            agent.on_frame(t, bare if (k // 50) % bare_every == 0 else frame)
        if k % 5 == 0:
            if odometry_gap[0] <= t < odometry_gap[1]:
                agent.predict_to(t)
            agent.control(t)
            agent.log_pose(t)


def test_what_changes_the_filter_besides_odometry_and_fixes_is_logged_and_replayed(small_floor, tmp_path):
    """Predictions without odometry, bare frames, unsure fixes (p_right below ekf.min_p_right), gate
    rejections, a known start and a search's commit: each reaches the log, and the replay is exact.
    (The hand-driven odometry moves ahead, so no turn in place ever completes: its search asks with
    one frame, relocalize.turn_deg 0.)"""
    import math

    from fleet import wire
    from robot_agent import RobotAgent
    from sim_fleet._camera import map_camera

    config = load_config("test-small", relocalize={"turn_deg": 0.0})
    camera, sim = map_camera(small_floor, device="cpu")
    here = (*map(float, small_floor.positions[len(small_floor.positions) // 2]), 0.3)
    twin = (*map(float, small_floor.positions[0]), 0.3)
    frame = sim.render(np.array([here]), seed=1)[0]

    def send(request, on_reply):  # sure fixes near the window, then an unsure one, then a wild one
        common = dict(robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
                      capture_time_ns=request.capture_time_ns, score=0.5, ambiguity=0.5)
        w = request.window
        if w is None:  # a search's global request: two look-alike places
            places = tuple({"x": p[0], "y": p[1], "yaw": p[2], "score": 0.5, "p_right": 0.4} for p in (here, twin))
            on_reply(wire.LocalizeReply("ok", pose=here, p_right=0.4, hypotheses=places, **common))
            return
        near = math.hypot(w.x - here[0], w.y - here[1]) < 5.0
        kind = request.seq % 3 if not agents[-1].searching else 0  # a search's tests: sure where it is
        pose = (w.x + 6.0, w.y, w.yaw) if kind == 2 else (w.x + 0.05, w.y - 0.03, w.yaw)
        on_reply(wire.LocalizeReply("ok", pose=pose, p_right=0.05 if kind == 1 or not near else 0.95,
                                    covariance=np.diag([0.04, 0.04, 0.01]), **common))

    agents = []

    for name, start in (("known", here), ("searching", None)):
        path = tmp_path / f"{name}.mcap"
        with logs.LogWriter(path) as writer:
            agent = RobotAgent(config, small_floor, camera, send, robot_id=name, initial_pose=start,
                               log_writer=writer, epoch_ns=1_765_000_000_000_000_000)
            agents.append(agent)
            _drive_by_hand(agent, frame, seconds=14.0)
        events = {m["event"] for _, _, _, m in logs.read_log(path, topics=["/vgm/filter"])}
        assert {"start", "advance", "saw_nothing"} <= events, (name, events)
        if start is None:
            assert agent.stats.commits, "the search did not commit"
        d = agent.ekf.diagnostics
        assert d.accepted and d.rejected_unsure and d.rejected_gate, (name, d)  # every kind of verdict happened
        played = replay(None, path)
        assert played["departure"] is None and played["max_xy_departure_m"] == 0.0, (name, played["departure"])
        assert played["fixes_accepted"] == agent.stats.fixes_accepted
        assert played["metadata"]["initial_pose"] == ("null" if start is None else json.dumps(list(here)))
