"""The agent's MCAP log with ROS 2 channels (``ros2_namespace``): ``vgm play`` still replays it exactly, mcap
sees both kinds of channel, and ``vgm ros2-bag`` writes a bag that rosbags reads back to the logged poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet import cli, logs
from fleet.config import load_config
from fleet.panorama import wrap_angle
from robot_agent import RobotAgent, replay

EPOCH_NS = 1_765_000_000_000_000_000
NAMESPACE = "/robot_0"
POSE_TOPIC, IMAGE_TOPIC = f"{NAMESPACE}/amcl_pose", f"{NAMESPACE}/camera/image_raw/compressed"


def drive(agent, frame, *, seconds: float) -> None:
    """50 Hz odometry, 1 Hz frames (every fourth a bare wall: too few edges), the 10 Hz controller and pose
    log, as a source would (the hand-driven run of tests/test_play.py, without its odometry gap)."""
    bare = np.full_like(frame, 128)
    for k in range(1, int(seconds * 50) + 1):
        t = k / 50
        agent.on_odometry(t, np.array([0.2, 0.0, 0.05]))
        if k % 50 == 0:
            agent.on_frame(t, bare if (k // 50) % 4 == 0 else frame)
        if k % 5 == 0:
            agent.control(t)
            agent.log_pose(t, truth=(0.0, 0.0, 0.0))  # truth stays JSON: no ROS 2 topic gets it


@pytest.fixture(scope="module")
def mixed_log(small_floor, tmp_path_factory):
    """A known-start robot's log with the ROS 2 channels, its fixes sure, unsure or wild in turn; returns
    the log's path and the frame's (height, width)."""
    from fleet import wire
    from sim_fleet._camera import map_camera

    config = load_config("test-small")
    camera, sim = map_camera(small_floor, device="cpu")
    here = (*map(float, small_floor.positions[len(small_floor.positions) // 2]), 0.3)
    frame = sim.render(np.array([here]), seed=1)[0]

    def send(request, on_reply):
        w = request.window
        kind = request.seq % 3
        pose = (w.x + 6.0, w.y, w.yaw) if kind == 2 else (w.x + 0.05, w.y - 0.03, w.yaw)
        on_reply(wire.LocalizeReply("ok", robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
                                    capture_time_ns=request.capture_time_ns, score=0.5, ambiguity=0.5, pose=pose,
                                    p_right=0.05 if kind == 1 else 0.95, covariance=np.diag([0.04, 0.04, 0.01])))

    path = tmp_path_factory.mktemp("ros2_log") / "robot-0.mcap"
    with logs.LogWriter(path) as writer:
        agent = RobotAgent(config, small_floor, camera, send, robot_id="robot-0", initial_pose=here,
                           log_writer=writer, epoch_ns=EPOCH_NS, ros2_namespace=NAMESPACE)
        drive(agent, frame, seconds=8.0)
    assert agent.stats.fixes_accepted and agent.ekf.diagnostics.rejected_gate  # fixes moved the track
    return path, frame.shape[:2]


def test_play_replays_the_mixed_log_exactly(mixed_log):
    path, _ = mixed_log
    played = replay(None, path)
    robot = logs.read_robot_log(path)
    assert played["departure"] is None and played["max_xy_departure_m"] == 0.0, played["departure"]
    assert len(robot.fused) >= 70 and len(played["trajectory"]) == len(robot.fused)
    np.testing.assert_array_equal(played["trajectory"][:, 1:], robot.fused)


def test_the_mcap_reader_sees_json_and_cdr_channels(mixed_log):
    from mcap.reader import make_reader

    path, _ = mixed_log
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        kinds = {c.topic: (c.message_encoding, summary.schemas[c.schema_id].encoding,
                           summary.schemas[c.schema_id].name) for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        by_topic = {c.topic: counts.get(c.id, 0) for c in summary.channels.values()}
    assert kinds["/robot/fused"] == ("json", "jsonschema", "vgm.FusedPose")
    assert kinds["/camera/image"] == ("json", "jsonschema", "foxglove.CompressedImage")
    assert kinds[POSE_TOPIC] == ("cdr", "ros2msg", "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert kinds[IMAGE_TOPIC] == ("cdr", "ros2msg", "sensor_msgs/msg/CompressedImage")
    assert {topic for topic, kind in kinds.items() if kind[0] == "cdr"} == {POSE_TOPIC, IMAGE_TOPIC}  # no truth
    # One ROS 2 message beside each JSON one it mirrors.
    assert by_topic[POSE_TOPIC] == by_topic["/robot/fused"] and by_topic[IMAGE_TOPIC] == by_topic["/camera/image"]
    assert by_topic[IMAGE_TOPIC] >= 4


def test_ros2_bag_writes_a_bag_that_rosbags_reads_back_to_the_logged_poses(mixed_log, tmp_path, capsys):
    import cv2
    from rosbags.highlevel import AnyReader

    path, (height, width) = mixed_log
    bag = tmp_path / "robot-0.ros2.mcap"
    assert cli.main(["ros2-bag", str(path), "--out", str(bag)]) == 0
    printed = capsys.readouterr().out
    assert POSE_TOPIC in printed and IMAGE_TOPIC in printed and "/robot/fused" not in printed
    robot = logs.read_robot_log(path)
    with AnyReader([bag]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        read = [(connection.topic, t, reader.deserialize(raw, connection.msgtype))
                for connection, t, raw in reader.messages()]
    assert types == {POSE_TOPIC: "geometry_msgs/msg/PoseWithCovarianceStamped",
                     IMAGE_TOPIC: "sensor_msgs/msg/CompressedImage"}
    poses = [(t, message) for topic, t, message in read if topic == POSE_TOPIC]
    assert [t for t, _ in poses] == robot.fused_t.tolist()  # the same log times as /robot/fused
    for (t, message), logged, covariance in zip(poses, robot.fused, robot.fused_cov):
        assert message.header.frame_id == "map"
        assert message.header.stamp.sec * 10**9 + message.header.stamp.nanosec == t
        q = message.pose.pose.orientation
        yaw = 2.0 * math.atan2(q.z, q.w)
        pose = message.pose.pose.position
        assert abs(pose.x - logged[0]) <= 1e-9 and abs(pose.y - logged[1]) <= 1e-9
        assert abs(wrap_angle(yaw - logged[2])) <= 1e-9
        full = np.asarray(message.pose.covariance).reshape(6, 6)
        np.testing.assert_allclose(full[np.ix_((0, 1, 5), (0, 1, 5))], covariance, rtol=1e-12)
    images = [(t, message) for topic, t, message in read if topic == IMAGE_TOPIC]
    assert [t for t, _ in images] == [t for t, _ in robot.camera]
    for _, message in images:
        assert message.format == "jpeg"
        decoded = cv2.imdecode(np.asarray(message.data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert decoded is not None and decoded.shape[:2] == (height, width)


def test_ros2_bag_says_when_a_log_has_no_ros2_channels(tmp_path, caplog):
    plain = tmp_path / "plain.mcap"
    with logs.LogWriter(plain) as writer:
        writer.write("/odom", EPOCH_NS, {"timestamp": logs.stamp(EPOCH_NS), "vx": 0.1, "vy": 0.0, "omega": 0.0})
    bag = tmp_path / "plain.ros2.mcap"
    assert cli.main(["ros2-bag", str(plain), "--out", str(bag)]) == 2
    assert "has no ROS 2 channels" in caplog.text and "--ros2-log" in caplog.text
    assert not bag.exists() and not list(tmp_path.glob("*.partial"))  # nothing half-written left behind
    assert cli.main(["ros2-bag", str(tmp_path / "missing.mcap"), "--out", str(bag)]) == 2
    assert "no MCAP log" in caplog.text
    assert cli.main(["ros2-bag", str(plain), "--out", str(plain)]) == 2
    assert "another file" in caplog.text


def test_a_bad_namespace_is_refused(small_floor):
    from sim_fleet._camera import map_camera

    camera, _ = map_camera(small_floor, device="cpu")
    with pytest.raises(ValueError, match="namespace"):
        RobotAgent(load_config("test-small"), small_floor, camera, lambda request, on_reply: None,
                   robot_id="robot-0", ros2_namespace="robot-0")
