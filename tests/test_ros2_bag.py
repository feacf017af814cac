"""ROS 2 channels in our MCAP logs: written beside the JSON ones, read by mcap, fleet.logs and rosbags."""

from __future__ import annotations

import numpy as np
import pytest

from fleet import logs, ros2

T0 = 1_700_000_000_000_000_000
COVARIANCE = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.01]])
MATRIX = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
DISTORTION = np.array([-0.1, 0.01, 0.0, 0.0, 0.0])


def write_mixed_log(path):
    """A log with JSON and ROS 2 channels interleaved; returns what went on the ROS 2 ones."""
    written = []
    with logs.LogWriter(path) as writer:
        writer.add_metadata(logs.RUN_METADATA, {"robot_id": "robot_7", "start_time_ns": str(T0)})
        for i in range(5):
            t = T0 + i * 20_000_000
            writer.write("/odom", t, {"timestamp": logs.stamp(t), "vx": 0.5, "vy": 0.0, "omega": 0.1 * i})
            writer.write_ros2("/robot_7/odom", "nav_msgs/msg/Odometry", t,
                              ros2.odometry(t, x=0.01 * i, y=0.0, yaw=0.002 * i, vx=0.5, vy=0.0, omega=0.1 * i))
            written.append(("/robot_7/odom", t))
            writer.write("/robot/pose", t, logs.pose_in_frame(t, 1.0 + i, 2.0, 0.1))
            writer.write_ros2("/robot_7/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", t,
                              ros2.pose_with_covariance(t, x=1.0 + i, y=2.0, yaw=0.1, covariance_xy_yaw=COVARIANCE))
            written.append(("/robot_7/pose", t))
        writer.write_ros2("/robot_7/camera/image_raw", "sensor_msgs/msg/Image", T0,
                          ros2.image_mono8(T0, "camera", np.arange(12, dtype=np.uint8).reshape(3, 4)))
        writer.write_ros2("/robot_7/camera/camera_info", "sensor_msgs/msg/CameraInfo", T0,
                          ros2.camera_info(T0, "camera", 320, 240, MATRIX, DISTORTION))
        writer.write_ros2("/robot_7/tf", "tf2_msgs/msg/TFMessage", T0, ros2.transform(T0, x=1.0, y=2.0, yaw=0.1))
        written += [("/robot_7/camera/image_raw", T0), ("/robot_7/camera/camera_info", T0), ("/robot_7/tf", T0)]
    return written


def check_values(topic, message):
    """The values write_mixed_log put in ``message``."""
    if topic == "/robot_7/odom":
        time_ns, pose, twist = ros2.odometry_of(message)
        i = (time_ns - T0) // 20_000_000
        np.testing.assert_allclose(pose, (0.01 * i, 0.0, 0.002 * i), atol=1e-12)
        np.testing.assert_allclose(twist, (0.5, 0.0, 0.1 * i))
    elif topic == "/robot_7/pose":
        time_ns, pose, covariance = ros2.pose_of(message)
        np.testing.assert_allclose(pose, (1.0 + (time_ns - T0) // 20_000_000, 2.0, 0.1), atol=1e-12)
        assert np.array_equal(covariance, COVARIANCE)
    elif topic == "/robot_7/camera/image_raw":
        assert np.array_equal(ros2.image_of(message), np.arange(12, dtype=np.uint8).reshape(3, 4))
    elif topic == "/robot_7/camera/camera_info":
        width, height, matrix, distortion = ros2.camera_of(message)
        assert (width, height) == (320, 240) and np.array_equal(matrix, MATRIX)
        assert np.array_equal(distortion, DISTORTION)
    else:
        ((parent, child, x, y, yaw),) = ros2.transform_of(message)
        assert (parent, child, x, y) == ("map", "odom", 1.0, 2.0) and yaw == pytest.approx(0.1)


def test_the_mcap_reader_sees_both_kinds_of_channel(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "robot_7.mcap"
    written = write_mixed_log(path)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        encodings = {c.topic: (c.message_encoding, summary.schemas[c.schema_id].encoding,
                               summary.schemas[c.schema_id].name) for c in summary.channels.values()}
        messages = [(channel.topic, message.log_time, message.data) for _, channel, message in reader.iter_messages()]
    assert encodings["/odom"] == ("json", "jsonschema", "vgm.Odometry")
    assert encodings["/robot/pose"] == ("json", "jsonschema", "foxglove.PoseInFrame")
    assert encodings["/robot_7/odom"] == ("cdr", "ros2msg", "nav_msgs/msg/Odometry")
    assert encodings["/robot_7/tf"] == ("cdr", "ros2msg", "tf2_msgs/msg/TFMessage")
    cdr = [(topic, t, data) for topic, t, data in messages if encodings[topic][0] == "cdr"]
    assert sorted((topic, t) for topic, t, _ in cdr) == sorted(written)
    for topic, _, data in cdr:
        check_values(topic, ros2.deserialize(data, encodings[topic][2]))
    qos = next(c.metadata for c in summary.channels.values() if c.topic == "/robot_7/odom")
    assert qos["topic_type_hash"] == ros2.MESSAGE_TYPES["nav_msgs/msg/Odometry"]
    assert "reliability: reliable" in qos["offered_qos_profiles"]


def test_the_json_readers_skip_the_ros2_channels(tmp_path):
    path = tmp_path / "robot_7.mcap"
    write_mixed_log(path)
    read = list(logs.read_log(path))
    assert {topic for topic, *_ in read} == {"/odom", "/robot/pose"} and len(read) == 10
    odom = [message for topic, _, _, message in read if topic == "/odom"]
    assert [m["omega"] for m in odom] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    robot = logs.read_robot_log(path)  # /robot/pose stands in for /robot/fused in a log without it
    np.testing.assert_allclose(robot.fused[:, 0], [1.0, 2.0, 3.0, 4.0, 5.0])
    assert robot.metadata["robot_id"] == "robot_7"


def test_read_ros2_log_decodes_what_was_written(tmp_path):
    path = tmp_path / "robot_7.mcap"
    written = write_mixed_log(path)
    read = list(ros2.read_ros2_log(path))
    assert [(topic, t) for topic, _, t, _ in read] == written
    for topic, _, _, message in read:
        check_values(topic, message)
    # Every type the log carries (not /map's grid, /clock, cmd_vel's twist, the hypotheses or the
    # lifecycle's events: the agent logs none of them).
    assert {type_name for _, type_name, _, _ in read} == set(ros2.USED_TYPES) - {
        "sensor_msgs/msg/CompressedImage", "nav_msgs/msg/OccupancyGrid", "rosgraph_msgs/msg/Clock",
        "geometry_msgs/msg/Twist", "geometry_msgs/msg/PoseArray", "lifecycle_msgs/msg/TransitionEvent"}
    assert len(list(ros2.read_ros2_log(path, topics=["/robot_7/tf"]))) == 1


def test_rosbags_reads_the_exported_bag(tmp_path):
    from rosbags.highlevel import AnyReader, AnyReaderError

    path = tmp_path / "robot_7.mcap"
    written = write_mixed_log(path)
    # rosbags (like rosbag2) reads only ROS 2 files: the mixed log is refused, its export is read.
    with pytest.raises((AnyReaderError, KeyError)):
        with AnyReader([path]):
            pass
    bag = tmp_path / "robot_7.ros2.mcap"
    counts = ros2.export_ros2_bag(path, bag)
    assert counts == {"/robot_7/odom": 5, "/robot_7/pose": 5, "/robot_7/camera/image_raw": 1,
                      "/robot_7/camera/camera_info": 1, "/robot_7/tf": 1}
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections}["/robot_7/odom"] == "nav_msgs/msg/Odometry"
        # The types rosbags rebuilt from our ros2msg schemas hash as Jazzy's do: the schemas are whole.
        for name in {c.msgtype for c in reader.connections}:
            assert reader.typestore.hash_rihs01(name) == ros2.MESSAGE_TYPES[name]
        read = [(connection.topic, t, reader.deserialize(raw, connection.msgtype))
                for connection, t, raw in reader.messages()]
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert sorted((topic, t) for topic, t, _ in read) == sorted(written)
    for topic, _, message in read:
        check_values(topic, message)  # rosbags' own classes: the readers go by the type name
    assert qos["/robot_7/odom"][0].depth == 10
    with pytest.raises(ValueError, match="another file"):
        ros2.export_ros2_bag(path, path)


def test_write_ros2_refuses_what_would_confuse_readers(tmp_path):
    with logs.LogWriter(tmp_path / "log.mcap") as writer:
        message = ros2.transform(T0, x=0, y=0, yaw=0)
        with pytest.raises(ValueError, match="JSON topics"):
            writer.write_ros2("/tf", "tf2_msgs/msg/TFMessage", T0, message)  # the JSON /tf is foxglove's
        with pytest.raises(ValueError, match="fully qualified"):
            writer.write_ros2("tf", "tf2_msgs/msg/TFMessage", T0, message)
        with pytest.raises(ValueError, match="unknown ROS 2 message or service type"):
            writer.write_ros2("/robot_7/tf", "tf2_msgs/msg/TF", T0, message)
        writer.write_ros2("/robot_7/tf", "tf2_msgs/msg/TFMessage", T0, message)
        with pytest.raises(ValueError, match="carries tf2_msgs/msg/TFMessage"):
            writer.write_ros2("/robot_7/tf", "nav_msgs/msg/Odometry", T0,
                              ros2.odometry(T0, x=0, y=0, yaw=0, vx=0, vy=0, omega=0))
        with pytest.raises(ValueError, match="is not a"):
            writer.write_ros2("/robot_7/tf", "tf2_msgs/msg/TFMessage", T0,
                              ros2.odometry(T0, x=0, y=0, yaw=0, vx=0, vy=0, omega=0))
