"""A simulated robot through a real scheduler and worker: fixes, EKF, navigation, its MCAP log, playback."""

import math
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

from fleet.config import load_config
from fleet.mapdb import Occupancy
from robot_agent._play import replay
from sim_fleet._drive import run
from zenoh_procs import REPO, one_worker_service


@pytest.fixture(scope="module")
def small_map(small_floor):
    return small_floor


@pytest.fixture(scope="module")
def service_one(small_map):
    with one_worker_service(small_map.path, "agent") as service:
        yield service


def test_a_simulated_robot_localizes_drives_logs_and_replays(small_map, service_one, tmp_path):
    endpoint, fleet = service_one
    config = load_config("test-small")
    positions = small_map.positions
    start = positions[len(positions) // 2]
    goal = positions[np.argsort(np.linalg.norm(positions - start, axis=1))[4]]
    path = tmp_path / "robot.mcap"
    result = run(config, small_map.path, robot_id="sim-0", start=[*start, 0.0], goals=[tuple(goal)], seconds=8.0,
                 connect=[endpoint], fleet=fleet, log_path=path)
    assert result["requests"] >= 6 and result["replies"].get("ok", 0) >= 5, result
    assert result["fixes_accepted"] >= 4
    assert result["median_xy_error_m"] < 0.5
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    topics = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    assert topics["/odom"] >= 350 and topics["/robot/pose"] >= 70 and topics["/truth/pose"] == topics["/robot/pose"]
    assert topics["/vgm/request"] == result["requests"] and topics["/camera/image"] == result["requests"]
    assert {s.name for s in summary.schemas.values()} >= {"foxglove.PoseInFrame", "foxglove.CompressedImage",
                                                            "foxglove.FrameTransform"}
    first, second = replay(config, path), replay(config, path)
    np.testing.assert_array_equal(first["trajectory"], second["trajectory"])
    assert first["fixes_accepted"] >= 4 and first["median_xy_error_m"] < 0.5
    # The recorded edges sent to the live scheduler again: the worker's answers, deterministic matching.
    from fleet.client import LocalizationClient

    with LocalizationClient("replay", fleet=fleet, connect=(endpoint,)) as client:
        again = replay(config, path, relocalize=client)
    assert again["fixes_accepted"] >= 4
    np.testing.assert_allclose(again["trajectory"], first["trajectory"], atol=1e-6)


def test_vgm_play_prints_the_error_against_the_truth(small_map, service_one, tmp_path):
    endpoint, fleet = service_one
    path = tmp_path / "short.mcap"
    start = small_map.positions[len(small_map.positions) // 2]
    run(load_config("test-small"), small_map.path, robot_id="sim-1", start=[*start, 0.5], goals=[], seconds=3.0,
        connect=[endpoint], fleet=fleet, log_path=path)
    printed = subprocess.run([sys.executable, "-m", "fleet.cli", "-q", "-c", "test-small", "play", str(path)],
                             capture_output=True, text=True, timeout=120, cwd=REPO)
    assert printed.returncode == 0 and "against the logged truth" in printed.stdout, printed.stderr


def test_a_fleet_of_simulated_robots_share_one_process(small_map, service_one, tmp_path):
    from sim_fleet._demo import plot_trajectories, routes
    from sim_fleet._drive import simulate

    endpoint, fleet = service_one
    specs = routes(small_map, 3, seed=1)
    for spec in specs:
        spec.log_path = tmp_path / f"{spec.robot_id}.mcap"
    summaries = simulate(load_config("test-small"), small_map.path, specs, seconds=6.0, connect=[endpoint],
                         fleet=fleet)
    assert [s["robot_id"] for s in summaries] == ["robot-0", "robot-1", "robot-2"]
    # A frame with too few edges is skipped for that second, so counts vary by view; every robot
    # is answered, and together they get most of their seconds.
    assert sum(s["replies"].get("ok", 0) for s in summaries) >= 10
    for s in summaries:
        assert s["replies"].get("ok", 0) >= 1 and s["fixes_accepted"] >= 1, s
        assert s["requests"] + s["skipped_frames"] >= 5
        # A collision holds the body back (a few decimetres of pose error can bring one on a busy
        # machine), so whatever it counted, every body ends off the obstacles.
        end = small_map.occupancy.code_at(np.array([s["final_truth"][:2]]))[0]
        assert np.isfinite(s["median_xy_error_m"]) and isinstance(s["collisions"], int), s
        assert end in (Occupancy.DRIVABLE, Occupancy.CLEARANCE), s
    picture = plot_trajectories(small_map, [s.log_path for s in specs], tmp_path / "tracks.png")
    import cv2

    assert cv2.imread(str(picture)) is not None


def test_a_robot_without_a_pose_searches_by_hypotheses_and_commits_to_the_place_that_holds(small_map):
    """Global answers with no place double the wait (1, 2, 4 s: ekf.lost_retry_max_s); then a global
    answer gives two look-alike places, each frame tests both with a narrowed request, the one whose
    fixes the matcher believes takes the belief, and after relocalize.commit_frames frames the filter
    starts there and tracking asks once a second. (One frame a global request: relocalize.turn_deg
    0; the turn in place is the next test's.)"""
    from fleet import wire
    from robot_agent._agent import RobotAgent
    from sim_fleet._camera import map_camera

    config = load_config("test-small", relocalize={"turn_deg": 0.0})
    camera, sim = map_camera(small_map, device="cpu")
    here = (*map(float, small_map.positions[len(small_map.positions) // 2]), 0.3)
    twin = (*map(float, small_map.positions[0]), 0.3)
    frame = sim.render(np.array([here]), seed=1)[0]
    sent = []  # (time, window)

    def send(request, on_reply):
        t = request.capture_time_ns / 1e9
        sent.append((t, request.window))
        common = dict(robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
                      capture_time_ns=request.capture_time_ns, score=0.5, ambiguity=0.9)
        if request.window is None:  # the global search: no place before 7 s, then the two look-alikes
            places = () if t < 7.0 else tuple({"x": p[0], "y": p[1], "yaw": p[2], "score": 0.5, "p_right": 0.4}
                                                for p in (here, twin))
            on_reply(wire.LocalizeReply("ok", pose=here, p_right=0.4, hypotheses=places, **common))
            return
        w = request.window
        at_here = math.hypot(w.x - here[0], w.y - here[1]) < 1.0
        on_reply(wire.LocalizeReply("ok", pose=(w.x, w.y, w.yaw), p_right=0.9 if at_here else 0.05, **common))

    agent = RobotAgent(config, small_map, camera, send, robot_id="lost", initial_pose=None)
    for k in range(1, 201):  # 20 s, frames at 1 Hz, odometry and the controller at 10 Hz
        t = k * 0.1
        agent.on_odometry(t, np.zeros(3))  # a robot held in place: the test follows the belief only
        if k % 10 == 0:
            agent.on_frame(t, frame)
        agent.control(t)
    searches = [t for t, window in sent if window is None]
    assert np.allclose(searches, [1.0, 3.0, 7.0], atol=0.15), searches
    (commit,) = agent.stats.commits
    assert math.hypot(commit["x"] - here[0], commit["y"] - here[1]) < 0.3 and commit["share"] >= 0.95
    assert commit["frames"] == config.relocalize.commit_frames and commit["runner_up"] is not None
    assert agent.ekf is not None and not agent.searching
    tested = [t for t, window in sent if window is not None and t <= commit["t_s"]]
    assert len(tested) == 2 * config.relocalize.commit_frames  # both places, every frame, until the commit
    tracking = [t for t, window in sent if window is not None and t > commit["t_s"]]
    assert tracking and np.allclose(np.diff(tracking), 1.0, atol=0.15), tracking


@pytest.mark.parametrize("at_once", [False, True])
def test_a_robot_without_a_pose_turns_sends_one_stitched_global_request_and_commits(small_map, tmp_path, at_once):
    """The robot turns in place (its control command is its odometry here), gathers the turn's frames
    until they cover the view, asks one global search with them stitched into one query (logged with
    its frames and yaws), seeds its places from the answer's top-K and commits where the tests hold.
    With relocalize.ask_at_once its first frame asks too, and the places of that answer that do not
    hold (none here: the matcher answers nowhere) bring the stitched search once the view is whole."""
    from fleet import logs, wire
    from fleet.panorama import wrap_angle
    from robot_agent._agent import RobotAgent
    from sim_fleet._camera import map_camera

    config = load_config("test-small", relocalize={"ask_at_once": at_once})
    camera, sim = map_camera(small_map, device="cpu")
    start = (*map(float, small_map.positions[len(small_map.positions) // 2]), 0.3)
    twin = (*map(float, small_map.positions[0]), 0.3)
    sent = []  # (time, request)
    truth = {"yaw": start[2]}
    yaw_at: dict[float, float] = {}

    def send(request, on_reply):
        t = request.capture_time_ns / 1e9
        sent.append((t, request))
        common = dict(robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
                      capture_time_ns=request.capture_time_ns, score=0.5, ambiguity=0.5)
        here = (start[0], start[1], yaw_at[round(t, 3)])
        if request.window is None:
            one_frame = request.query.columns_covered(small_map.cylinder.width) < small_map.cylinder.width // 2
            places = () if one_frame else tuple({"x": p[0], "y": p[1], "yaw": p[2], "score": 0.5, "p_right": 0.6}
                                                for p in (here, (*twin[:2], here[2])))
            on_reply(wire.LocalizeReply("ok", pose=here, p_right=0.6, hypotheses=places, **common))
            return
        w = request.window
        at_here = math.hypot(w.x - here[0], w.y - here[1]) < 1.0
        on_reply(wire.LocalizeReply("ok", pose=(w.x, w.y, w.yaw), p_right=0.9 if at_here else 0.05, **common))

    writer = logs.LogWriter(tmp_path / "turn.mcap")
    agent = RobotAgent(config, small_map, camera, send, robot_id="turning", initial_pose=None, log_writer=writer)
    command = np.zeros(3)
    for k in range(1, 301):  # 30 s at 10 Hz, frames at 1 Hz
        t = k * 0.1
        truth["yaw"] = wrap_angle(truth["yaw"] + command[2] * 0.1)
        agent.on_odometry(t, command)
        if k % 10 == 0:
            yaw_at[round(t, 3)] = truth["yaw"]
            agent.on_frame(t, sim.render(np.array([[start[0], start[1], truth["yaw"]]]), seed=k)[0])
        command = agent.control(t)
        if agent.stats.commits:
            break
    writer.close()
    searches = [(t, r) for t, r in sent if r.window is None]
    if at_once:  # the first frame's search (which found nothing), then the whole view's
        assert searches[0][0] == pytest.approx(1.0) and len(searches) == 2, [t for t, _ in searches]
        searches = searches[1:]
    assert len(searches) == 1, [t for t, _ in searches]
    t_global, request = searches[0]
    # The turn at relocalize.turn_rad_s until 70-degree frames cover 360: about 290 degrees of turning.
    turned = (t_global - 1.0) * config.relocalize.turn_rad_s
    assert math.radians(280) <= turned <= math.radians(360), math.degrees(turned)
    single = [r for t, r in sent if r.window is not None]
    # A 70-degree frame spans 68 of the 350 columns; the turn's view holds edges in most of them.
    assert request.query.columns_covered(small_map.cylinder.width) > 0.6 * small_map.cylinder.width
    (commit,) = agent.stats.commits
    assert math.hypot(commit["x"] - start[0], commit["y"] - start[1]) < 0.3
    assert abs(wrap_angle(commit["yaw"] - truth["yaw"])) < 0.2
    assert single and all(r.capture_time_ns / 1e9 > t_global for r in single)  # no places before the answer
    logged = [message for _, _, _, message in logs.read_log(tmp_path / "turn.mcap", ["/vgm/request"])]
    stitched = [m["header"]["stitched"] for m in logged if "stitched" in m["header"]]
    assert sum(m["header"]["purpose"] == "global" for m in logged) == 1 + at_once
    assert len(stitched) == 1 and stitched[0]["frames"] + stitched[0]["bare_frames"] >= 5
    assert len(stitched[0]["yaws"]) == stitched[0]["frames"] == len(stitched[0]["frame_times_s"])
    assert stitched[0]["frame_times_s"][-1] == pytest.approx(t_global)


def test_an_ok_reply_without_p_right_is_refused_not_a_crash(small_map):
    """The wire format allows ``ok`` without ``p_right``; the agent cannot judge such a fix, first or not."""
    from fleet import wire
    from robot_agent._agent import RobotAgent
    from robot_agent._live import map_reference_camera

    config = load_config("test-small")
    here = (*map(float, small_map.positions[len(small_map.positions) // 2]), 0.3)
    unscored = wire.LocalizeReply("ok", "r", small_map.map_id, 1, 10**9, pose=here, score=0.8, ambiguity=0.0)
    agent = RobotAgent(config, small_map, map_reference_camera(small_map), lambda *a: None, robot_id="r",
                       initial_pose=here)
    assert agent.apply_reply(unscored) is False and agent.stats.fixes_rejected == 1
    # Searching, such a reply about one of its places is no evidence either way.
    from robot_agent._hypotheses import Places

    places = Places(config.relocalize, config.ekf, small_map.occupancy)
    places.seed([{"x": here[0], "y": here[1], "yaw": here[2], "score": 0.8, "p_right": 0.5}], 0.0)
    (place,), before = places.places, places.places[0].weight
    places.sent(place, 1)
    places.judge(place.id, 1, "ok", here, None)
    assert place.weight == before and place.tests == 0


def test_fixes_are_taken_by_p_right_not_by_score(small_map):
    """A high score with a low p_right is refused; a modest score the matcher is sure of is taken;
    a robot without a pose takes no single fix as its start."""
    from fleet import wire
    from robot_agent._agent import RobotAgent
    from robot_agent._live import map_reference_camera

    config = load_config("test-small")
    here = (*map(float, small_map.positions[len(small_map.positions) // 2]), 0.3)

    def reply(score, p_right, seq=1):
        return wire.LocalizeReply("ok", "r", small_map.map_id, seq, seq * 10**9, pose=here, score=score,
                                  ambiguity=0.1, p_right=p_right)

    agent = RobotAgent(config, small_map, map_reference_camera(small_map), lambda *a: None, robot_id="r",
                       initial_pose=here)
    assert agent.apply_reply(reply(0.95, config.ekf.min_p_right - 0.01)) is False
    assert agent.ekf.diagnostics.rejected_unsure == 1
    assert agent.apply_reply(reply(0.3, 0.97, seq=2)) is True
    # Without a pose no single reply starts the filter, however sure: its places must settle it.
    searching = RobotAgent(config, small_map, map_reference_camera(small_map), lambda *a: None, robot_id="r")
    assert searching.apply_reply(reply(0.9, 0.999)) is False and searching.ekf is None


def test_a_lost_robot_turns_in_place_for_a_new_view(small_map):
    """Lost, it must not drive to its goal, but standing still before a bare wall it would never see
    anything to localize on: it searches, turning in place first."""
    from robot_agent._agent import RobotAgent
    from robot_agent._live import map_reference_camera
    from sim_fleet._camera import map_camera

    config = load_config("test-small")
    here = (*map(float, small_map.positions[len(small_map.positions) // 2]), 0.3)
    agent = RobotAgent(config, small_map, map_reference_camera(small_map), lambda *a: None, robot_id="r",
                       initial_pose=here)
    far = small_map.positions[np.argmax(np.linalg.norm(small_map.positions - here[:2], axis=1))]
    agent.set_goals([tuple(map(float, far))])
    assert np.linalg.norm(agent.control(0.1)[:2]) > 0  # localized: it drives toward the goal
    agent.ekf.diagnostics.rejected_in_a_row = config.ekf.lost_after_rejects
    assert agent.ekf.lost and agent.searching
    agent.on_frame(1.0, map_camera(small_map)[1].render(np.array([here]), seed=1)[0])
    np.testing.assert_allclose(agent.control(1.1), [0.0, 0.0, config.relocalize.turn_rad_s])
    # Its first frame asks a global search at once (relocalize.ask_at_once) and begins the view of its turn.
    assert agent.in_flight and len(agent.search.view.frames) == 1
