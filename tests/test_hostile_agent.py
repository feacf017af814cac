"""Hostile input on the robot's side (issue 25): what one message could do to an agent or to ``vgm sim``.

Each case goes through the real code path: the EKF fed absurd values and far stamps, the agent's
loop (:func:`robot_agent._live.run_live`) fed a source's hostile events, the ROS 2 and Zenoh
sources fed bytes on 127.0.0.1 through their ``poll``, the world fed hostile commands. Nothing
may raise out of them, each refusal is counted under its reason, and what follows still comes
through. Bounded: no case runs for more than a few seconds.
"""

import logging
import math
import time

import cv2
import numpy as np
import pytest

from fleet import net, ros2, wire
from fleet.config import load_config
from robot_agent._agent import RobotAgent
from robot_agent._ekf import MAX_ADVANCE_STEPS, DelayedEkf
from robot_agent._live import map_reference_camera, run_live
from robot_agent._ranges import STAMP_AHEAD_S, STAMP_BEHIND_S
from robot_agent._sources import Event, Ros2Source, Source, VideoSource, ZenohSource
from zenoh_procs import free_port

START = np.array([20.0, 10.4, 0.0])  # the corridor of the built-in floor
NAMESPACE = "/robot_7"
LARGEST_ROS2_STAMP_S = 2.0**31  # builtin_interfaces/msg/Time's int32 seconds, and then some


@pytest.fixture()
def sessions():
    """Two Zenoh sessions on a free 127.0.0.1 port: the sender's and the receiver's."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here = net.open_session(listen=(endpoint,))
    there = net.open_session(connect=(endpoint,))
    try:
        yield here, there
    finally:
        there.close()
        here.close()


def _poll_until(source, count: int, events: list, timeout_s: float = 5.0) -> list:
    deadline = time.monotonic() + timeout_s
    while len(events) < count and time.monotonic() < deadline:
        events += source.poll()
        time.sleep(0.05)
    return events


def _with_arrays(frame: bytes, arrays: dict) -> bytes:
    """``frame`` with its header's ``arrays`` replaced (raw bytes, as an attacker writes them)."""
    import json

    magic, version, kind, length = wire.PREFIX.unpack_from(frame)
    header = json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + length])
    header["arrays"] = arrays
    text = json.dumps(header).encode()
    return wire.PREFIX.pack(magic, version, kind, len(text)) + text


# An array of no bytes whose shape numpy cannot make: a zero among dimensions that multiply past int64
# (a plain ValueError out of the decoders once: it ended vgm agent and vgm sim).
HUGE_EMPTY = {"x": {"dtype": "<f8", "shape": [0, 1 << 20, 1 << 20, 1 << 20], "offset": 0}}


def _jpeg_bomb(width: int = 64, height: int = 48) -> np.ndarray:
    """A small JPEG (a few hundred bytes) whose frame header says 32768 x 32767: 1 GB once decoded."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((height, width), np.uint8))[1].tobytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5: sof + 9] = (32767).to_bytes(2, "big") + (32768).to_bytes(2, "big")
    return np.frombuffer(bytes(data), np.uint8)


# --- the filter ----------------------------------------------------------------------------------


def test_a_far_stamp_restarts_the_filters_time_instead_of_stepping_to_it(caplog):
    """An hour ahead was 36,000 steps (1.8 s) and the largest ROS 2 stamp ~72 h of CPU, on the thread
    every robot of a process shares."""
    ekf = DelayedEkf(load_config().ekf, [1.0, 2.0, 0.0], time_s=0.0)
    with caplog.at_level(logging.WARNING):
        assert ekf.advance_to(3600.0) <= MAX_ADVANCE_STEPS
    assert ekf.time_s == 3600.0 and ekf.diagnostics.time_restarts == 1 and "restarts" in caplog.text
    assert np.allclose(ekf.pose[:2], [1.0, 2.0]) and ekf.lost  # the pose kept, with the gap's uncertainty
    assert ekf.advance_to(3601.0) == 10  # a gap within the bound is stepped as before
    started = time.perf_counter()
    ekf.advance_to(LARGEST_ROS2_STAMP_S)
    assert time.perf_counter() - started < 1.0 and ekf.diagnostics.time_restarts == 2
    assert np.all(np.isfinite(ekf.state)) and np.all(np.isfinite(ekf.covariance)) and ekf.fault is None


def test_absurd_values_are_refused_and_the_filter_stays_finite():
    """A twist of 1e300 turned the state NaN in three steps; a fix's covariance of 1e300 was taken."""
    ekf = DelayedEkf(load_config().ekf, [1.0, 2.0, 0.0], time_s=0.0)
    for i, twist in enumerate(([1e300, 0.0, 0.0], [0.0, -1e300, 0.0], [0.0, 0.0, 1e300])):
        ekf.advance_to(0.1 * (i + 1))
        assert ekf.update_twist(twist) is False
    ekf.advance_to(0.5)
    assert np.all(np.isfinite(ekf.state)) and np.all(np.isfinite(ekf.covariance))
    assert not ekf.update_pose([1e300, 2.0, 0.0], ekf.time_s)
    assert not ekf.update_pose([1.0, 2.0, 0.0], ekf.time_s, covariance=np.eye(3) * 1e300)
    assert ekf.diagnostics.refused == {"twist out of range": 3, "fix out of range": 1,
                                       "fix covariance out of range": 1}, ekf.diagnostics.refused
    assert ekf.diagnostics.accepted == 0 and ekf.diagnostics.rejected_in_a_row == 0  # not the gate's
    assert ekf.update_twist([0.5, 0.0, 0.0]) and ekf.update_pose([1.05, 2.0, 0.0], ekf.time_s)
    assert np.all(np.isfinite(ekf.state))


# --- the agent and its loop ----------------------------------------------------------------------


def _agent(db, robot_id="r1", **options):
    return RobotAgent(load_config("test-small"), db, map_reference_camera(db), lambda request, on_reply: None,
                      robot_id=robot_id, **options)


class Scripted(Source):
    """A source whose events are given as ``(after_s, kind, stamp offset s, value)``: each poll hands
    over those whose moment has come, stamped now plus their offset. Its fused poses are built as the
    ROS 2 source builds them (a non-finite pose raises there)."""

    kind = "scripted"
    has_base = True

    def __init__(self, robot_id, script):
        super().__init__(robot_id)
        self.script, self.published, self.started = sorted(script, key=lambda item: item[0]), [], None

    def start(self, epoch_ns):
        self.started = time.monotonic()

    def poll(self):
        due = [item for item in self.script if time.monotonic() - self.started >= item[0]]
        self.script = self.script[len(due):]
        now = time.time_ns()
        return [Event(kind, now + int(offset_s * 1e9), value) for _, kind, offset_s, value in due]

    def publish_pose(self, time_ns, pose, covariance):
        self.published.append(ros2.pose_with_covariance(time_ns, x=pose[0], y=pose[1], yaw=pose[2],
                                                        covariance_xy_yaw=covariance))


def test_the_agents_loop_refuses_hostile_events_and_goes_on(small_floor):
    """A twist of 1e300 made the agent raise from publish_pose; an odometry an hour ahead stepped its
    filter there (every fix then too old); an error inside the agent ended the loop of every robot."""
    camera = map_reference_camera(small_floor)
    frame = np.full((camera.height, camera.width), 128, np.uint8)
    hint = START + [0.1, 0.0, 0.0]
    script = [(0.1, "odom", 0.0, np.array([1e300, 0.0, 0.0])),
              (0.2, "odom", 3600.0, np.array([0.1, 0.0, 0.0])),
              (0.3, "odom", -60.0, np.array([0.1, 0.0, 0.0])),
              (0.4, "frame", 0.0, [frame, frame]),  # two frames for a robot of one camera: a ValueError inside
              (0.5, "initial_pose", 0.0, ((1e300, 0.0, 0.0), np.eye(3))),
              (0.6, "initial_pose", 0.0, ((-500.0, 10.0, 0.0), np.eye(3))),  # off the map
              (0.7, "initial_pose", 0.0, ((*hint[:2], 0.0), np.diag([-1.0, 0.1, 0.1]))),  # not PSD
              (0.75, "initial_pose", 3600.0, (tuple(hint), np.eye(3))),
              (0.8, "initial_pose", 0.0, (tuple(hint), np.diag([0.01, 0.01, 0.01])))]
    script += [(0.9 + 0.02 * i, "odom", 0.0, np.zeros(3)) for i in range(20)]
    agent, source = _agent(small_floor, initial_pose=START), Scripted("r1", script)
    (summary,) = run_live([(agent, source)], seconds=2.5)
    assert summary["bad_reasons"] == {"stamp ahead": 2, "stamp behind": 1}, summary["bad_reasons"]
    assert summary["refused"] == {"twist out of range": 1, "internal error (ValueError)": 1,
                                  "hint out of range": 1, "hint off the map": 1, "hint covariance": 1}, summary
    assert summary["filter_failures"] == 0 and agent.ekf.time_s < 3.0, (summary, agent.ekf.time_s)
    assert np.allclose(agent.ekf.pose, hint, atol=0.05), agent.ekf.pose  # the good hint was taken
    assert source.published and all(np.isfinite(ros2.pose_of(m)[1]).all() for m in source.published)
    assert STAMP_AHEAD_S < 3600.0 and STAMP_BEHIND_S < 60.0


def test_a_filter_that_turns_non_finite_anyway_makes_the_robot_search(small_floor, caplog):
    agent = _agent(small_floor, initial_pose=START)
    agent.on_odometry(0.1, [0.1, 0.0, 0.0])
    agent.ekf._covariance[:] = np.nan  # what no input can do any more: a bug
    agent.ekf._present_cache = None
    with caplog.at_level(logging.WARNING):
        agent.control(0.2)
    assert agent.ekf is None and agent.searching and agent.stats.filter_failures == 1
    assert "not finite" in caplog.text and "search" in caplog.text, caplog.text
    agent.on_odometry(0.3, [0.1, 0.0, 0.0])  # and it goes on, without a pose
    assert agent.summary()["filter_failures"] == 1


# --- the sources ---------------------------------------------------------------------------------


class Ros2Robot:
    """A ROS 2 robot's publishers as rmw_zenoh keys them (no attachment needed by the agent)."""

    TYPES = {"odom": "nav_msgs/msg/Odometry", "camera/image_raw": "sensor_msgs/msg/Image",
             "camera/camera_info": "sensor_msgs/msg/CameraInfo",
             "initialpose": "geometry_msgs/msg/PoseWithCovarianceStamped",
             "/initialpose": "geometry_msgs/msg/PoseWithCovarianceStamped"}

    def __init__(self, session, source):
        self.source, self.events = source, []
        self.publishers = {topic: session.declare_publisher(ros2.topic_key(ros2.qualify(NAMESPACE, topic), type_name))
                           for topic, type_name in self.TYPES.items()}

    def put(self, topic, message):  # one at a time: the queues keep the latest few between two polls
        self.publishers[topic].put(ros2.serialize(message, self.TYPES[topic]))
        time.sleep(0.05)
        self.events += self.source.poll()


def _pose(stamp, x, y, covariance=np.eye(3)):
    return ros2.pose_with_covariance(stamp, x=x, y=y, yaw=0.0, covariance_xy_yaw=covariance)


def test_a_ros2_source_refuses_absurd_messages_and_hears_hints_in_its_namespace_only(sessions):
    """A CameraInfo of 2^20 x 786432 made every frame's resize raise cv2.error out of poll (40000 x
    30000: a 1.2 GB resize a frame); fx = 1e-300 and distortion 1e300 passed; an odometry pose of
    1e308 made map -> odom inf; any node's /initialpose restarted every robot's filter."""
    here, there = sessions
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE)
    robot = Ros2Robot(here, source)
    try:
        assert source.link.topics["initial_pose"] == "initialpose"  # relative: /robot_7/initialpose
        time.sleep(0.5)
        now = time.time_ns()
        matrix = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        image = np.full((48, 64), 128, np.uint8)
        robot.put("camera/camera_info", ros2.camera_info(now, "camera", 1 << 20, 786432, matrix * 16384, np.zeros(5)))
        robot.put("camera/image_raw", ros2.image_mono8(now + 1, "camera", image))
        tiny = matrix.copy()
        tiny[0, 0] = 1e-300
        robot.put("camera/camera_info", ros2.camera_info(now + 2, "camera", 64, 48, tiny, np.zeros(5)))
        robot.put("camera/camera_info", ros2.camera_info(now + 3, "camera", 64, 48, matrix, np.full(5, 1e300)))
        robot.put("camera/camera_info", ros2.camera_info(now + 4, "camera", 64, 48, matrix, np.zeros(5)))
        robot.put("camera/image_raw", ros2.image_mono8(now + 5, "camera", image))
        robot.put("odom", ros2.odometry(now + 6, x=1.0, y=0.0, yaw=0.0, vx=0.1, vy=0.0, omega=0.0))
        robot.put("odom", ros2.odometry(now + 7, x=1e308, y=1e308, yaw=0.5, vx=0.1, vy=0.0, omega=0.0))
        robot.put("odom", ros2.odometry(now + 8, x=1.0, y=0.0, yaw=0.0, vx=1e300, vy=0.0, omega=0.0))
        robot.put("/initialpose", _pose(now + 9, 1.0, 2.0))  # another robot's, or anyone's: not heard
        robot.put("initialpose", _pose(0, 3.0, 4.0))  # stamp 0: "now", as ros2 topic pub sends it
        robot.put("initialpose", _pose(now + 10, 1.0, 2.0))
        events = _poll_until(source, 5, robot.events)
        assert [e.kind for e in events] == ["camera", "frame", "odom", "initial_pose", "initial_pose"], events
        assert events[0].value.width == 64 and events[1].time_ns == now + 5
        assert [e.value[0] for e in events[3:]] == [(3.0, 4.0, 0.0), (1.0, 2.0, 0.0)]
        assert now < events[3].time_ns < time.time_ns() and events[4].time_ns == now + 10
        assert source.link.odom_pose == (1.0, 0.0, 0.0)  # the absurd ones did not replace it
        assert dict(source.stats.reasons) == {"bad camera_info": 3, "no camera_info yet": 1,
                                              "bad odometry": 2}, source.stats.reasons
    finally:
        source.close()


def test_a_zenoh_source_counts_what_its_decoders_refuse_or_raise_and_goes_on(small_floor, sessions, monkeypatch,
                                                                          caplog):
    """A plain ValueError of a decoder ended vgm agent; a 333-byte JPEG frame was decoded to 1 GB before
    its size was checked; a truth stamped far ahead hid every later one."""
    here, there = sessions
    fleet = "hostile-agent"
    camera = map_reference_camera(small_floor)
    source = ZenohSource(there, fleet, "r1", camera)
    publishers = {what: here.declare_publisher(net.robot_key(fleet, "r1", what))
                  for what in ("camera", "odom", "truth")}
    decoded = []
    real_imdecode = cv2.imdecode

    def imdecode(data, flags):  # a bomb must be refused by its header, never decoded
        decoded.append(len(data))
        assert len(data) > 1000, "a JPEG bomb reached the decoder"
        return real_imdecode(data, flags)
    monkeypatch.setattr(cv2, "imdecode", imdecode)
    try:
        time.sleep(0.5)
        now = time.time_ns()
        image = np.full((camera.height, camera.width), 128, np.uint8)
        events = []

        def put(what, data):
            publishers[what].put(data)
            time.sleep(0.05)
            events.extend(source.poll())
        frame = wire.encode_camera_frame(wire.CameraFrame("r1", now, camera.width, camera.height, "gray8", image))
        odometry = wire.encode_odometry(wire.Odometry("r1", now, (0.1, 0.0, 0.0)))
        put("camera", _with_arrays(frame, HUGE_EMPTY))
        put("odom", _with_arrays(odometry, HUGE_EMPTY))
        bomb = _jpeg_bomb(camera.width, camera.height)
        assert len(bomb) < 1000
        put("camera", wire.encode_camera_frame(wire.CameraFrame("r1", now + 1, camera.width, camera.height, "jpeg",
                                                                bomb)))
        put("truth", wire.encode_pose(wire.PoseStamped("r1", now + int(3600e9), (9.0, 9.0, 0.0))))
        put("truth", wire.encode_pose(wire.PoseStamped("r1", now + 2, (1.0, 2.0, 0.5))))
        put("camera", wire.encode_camera_frame(wire.CameraFrame("r1", now + 3, camera.width, camera.height, "gray8",
                                                                image)))

        def decode_odometry(data):  # a bug in a decoder: it must not end the agent either
            raise RuntimeError("a bug")
        monkeypatch.setattr(wire, "decode_odometry", decode_odometry)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            for _ in range(3):
                put("odom", odometry)
        monkeypatch.undo()
        put("odom", wire.encode_odometry(wire.Odometry("r1", now + 4, (0.1, 0.0, 0.0))))
        _poll_until(source, 2, events)
        assert [(e.kind, e.time_ns) for e in events] == [("frame", now + 3), ("odom", now + 4)], events
        np.testing.assert_array_equal(source.truth, [1.0, 2.0, 0.5])
        reasons = source.stats.reasons
        assert reasons["internal error (RuntimeError)"] == 3 and reasons["bad jpeg"] == 1, reasons
        assert reasons["truth ahead"] == 1 and source.stats.bad_messages == sum(reasons.values()) == 7, reasons
        assert caplog.text.count("Traceback") == 1, caplog.text  # a bug's traceback once, then counted
        assert not decoded
    finally:
        source.close()


def test_a_video_source_goes_on_past_a_frame_it_cannot_read(small_floor, tmp_path, monkeypatch):
    """An error on one frame (cv2.error, or a bug) ended the reader: the robot's camera went dark."""
    from robot_agent import _sources

    camera = map_reference_camera(small_floor)
    path = tmp_path / "ten.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (camera.width, camera.height),
                             isColor=False)
    for k in range(10):
        writer.write(np.full((camera.height, camera.width), 20 * k, np.uint8))
    writer.release()
    real_to_gray, calls = _sources.to_gray, []

    def to_gray(image, camera, where):
        calls.append(1)
        if len(calls) == 3:
            raise cv2.error("a frame OpenCV cannot convert")
        if len(calls) == 5:
            raise RuntimeError("a bug")
        return real_to_gray(image, camera, where)
    source = VideoSource(str(path), camera, robot_id="r1")
    monkeypatch.setattr(_sources, "to_gray", to_gray)
    try:
        source.start(time.time_ns())
        events, deadline = [], time.monotonic() + 5
        while not source.finished and time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.02)
        events += source.poll()
        assert len(events) == 10 - 2, len(events)  # ten frames, two refused
        assert source.stats.reasons == {"unreadable frame": 1, "internal error (RuntimeError)": 1}, source.stats
    finally:
        source.close()


# --- the world -----------------------------------------------------------------------------------


def test_the_world_survives_hostile_commands(small_floor, sessions):
    """A plain ValueError of the command decoder ended vgm sim for every robot in it (any robot's own
    cmd_vel feeds it); a command stamped an hour ahead was taken."""
    from sim_fleet._world import World

    here, there = sessions
    fleet = "hostile-world"
    world = World(load_config("test-small"), small_floor, [START], session=here, fleet=fleet)
    commands = there.declare_publisher(net.robot_key(fleet, "robot-0", "cmd_vel"))
    try:
        time.sleep(0.5)
        now = time.time_ns()
        good = wire.encode_velocity_command(wire.VelocityCommand("robot-0", now, (0.5, 0.0, 0.0)))
        commands.put(_with_arrays(good, HUGE_EMPTY))
        commands.put(wire.encode_velocity_command(wire.VelocityCommand("robot-0", now + int(3600e9), (1.0, 0, 0))))
        commands.put(good)
        time.sleep(0.2)
        summary = world.run(0.4)
    finally:
        world.close()
        commands.undeclare()
    assert summary["bad_commands"] == 2 and summary["robots"][0]["commands"] == 1, summary
    assert summary["refused_commands"].get("stamp ahead") == 1, summary
    assert 0.15 < summary["robots"][0]["distance_m"] <= 0.2 + 1e-9, summary  # 0.5 m/s for 0.4 s
    assert math.isfinite(summary["worst_lag_ms"])
