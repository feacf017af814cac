"""MCAP logs: every topic, schema and count reads back with the mcap reader; a killed writer's file reads."""

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from fleet import logs

REPO = Path(__file__).resolve().parents[1]


def _write_every_topic(path):
    t0 = 1_700_000_000_000_000_000
    jpeg = cv2.imencode(".jpg", np.full((48, 64), 128, np.uint8))[1].tobytes()
    rows = np.arange(10, dtype=np.int16)
    with logs.LogWriter(path) as log:
        for i in range(100):
            t = t0 + i * 20_000_000
            log.write("/odom", t, {"timestamp": logs.stamp(t), "vx": 0.5, "vy": 0.0, "omega": 0.1})
            if i % 10 == 0:
                log.write("/robot/pose", t, logs.pose_in_frame(t, i * 0.01, 0.0, 3.0))
                log.write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": i * 0.01, "y": 0.0, "yaw": 3.0,
                                              "covariance": list(np.eye(3).ravel()), "accepted": 1, "rejected": 0,
                                              "lost": False})
                log.write("/tf", t, logs.frame_transform(t, i * 0.01, 0.0, 3.0))
                log.write("/truth/pose", t, logs.pose_in_frame(t, i * 0.01, 0.01, 3.0))
            if i % 50 == 0:
                log.write("/camera/image", t, {"timestamp": logs.stamp(t), "frame_id": "camera",
                                               "data": __import__("base64").b64encode(jpeg).decode(), "format": "jpeg"})
                log.write("/vgm/request", t, {"timestamp": logs.stamp(t), "header": {"seq": i, "map_id": "m"},
                                              "rows": logs.array_b64(rows), "offsets": logs.array_b64(-rows)})
                log.write("/vgm/reply", t, {"timestamp": logs.stamp(t), "header": {"status": "ok", "seq": i}})
        log.write("/nav/goal", t0, logs.pose_in_frame(t0, 5.0, 2.0, 0.0))
        log.write("/vgm/hypotheses", t0, {"timestamp": logs.stamp(t0), "none": 0.2, "places": [
            {"id": 0, "x": 1.0, "y": 2.0, "yaw": 0.5, "weight": 0.8, "tests": 1, "fixes": 1}]})
        log.write("/vgm/commit", t0, {"timestamp": logs.stamp(t0), "t_s": 1.0, "x": 1.0, "y": 2.0, "yaw": 0.5,
                                      "share": 0.97, "frames": 3, "tests": 3, "fixes": 3, "places_left": 2,
                                      "searched_s": 9.0, "runner_up": None})
        log.write("/vgm/filter", t0, {"timestamp": logs.stamp(t0), "event": "start", "t_s": 0.0,
                                      "pose": [1.0, 2.0, 0.5], "std": [0.2, 0.2, 0.1]})
        return dict(log.counts)


def test_every_topic_reads_back_with_foxglove_schemas(tmp_path):
    path = tmp_path / "robot.mcap"
    written = _write_every_topic(path)
    assert set(written) == set(logs.TOPICS)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        counts = {channels_topic: summary.statistics.channel_message_counts[c.id]
                  for channels_topic, c in channels.items()}
        assert counts == written
        for topic, name in logs.TOPICS.items():
            assert schemas[name].encoding == "jsonschema" and channels[topic].message_encoding == "json"
            assert json.loads(schemas[name].data)["type"] == "object"
        assert {"foxglove.PoseInFrame", "foxglove.CompressedImage", "foxglove.FrameTransform"} <= set(schemas)
        messages = list(reader.iter_messages(topics=["/robot/pose", "/vgm/request", "/camera/image"]))
    pose = json.loads(messages[0][2].data)
    assert math.isclose(logs.yaw_of(pose), 3.0, abs_tol=1e-12)
    request = next(json.loads(m.data) for _, c, m in messages if c.topic == "/vgm/request")
    np.testing.assert_array_equal(logs.b64_array(request["rows"]), np.arange(10))
    image = next(json.loads(m.data) for _, c, m in messages if c.topic == "/camera/image")
    decoded = cv2.imdecode(np.frombuffer(__import__("base64").b64decode(image["data"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (48, 64)
    # The tolerant reader gives the same messages.
    assert sum(1 for _ in logs.read_log(path)) == sum(written.values())


WRITER = """
import sys, time
sys.path.insert(0, {repo!r})
from fleet import logs
log = logs.LogWriter({path!r}, flush_s=0.2)
start = time.time_ns()
while True:
    t = time.time_ns()
    log.write("/odom", t, {{"timestamp": logs.stamp(t), "vx": 0.1, "vy": 0.0, "omega": 0.0}})
    time.sleep(0.005)
"""


def test_a_killed_writers_file_reads_to_within_a_second_of_the_kill(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(repo=str(REPO), path=str(path))])
    time.sleep(3.0)
    killed_ns = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    times = [t for _, _, t, _ in logs.read_log(path)]
    assert len(times) > 100
    assert killed_ns - times[-1] < 1_000_000_000
    assert times == sorted(times)


def test_the_run_metadata_names_map_robot_version_config_and_start(tmp_path):
    import dataclasses

    from fleet import __version__
    from fleet.config import load_config

    config = load_config("test-small")
    start_ns = 1_765_000_000_123_456_789
    path = tmp_path / "robot.mcap"
    with logs.LogWriter(path) as log:
        log.add_metadata(logs.RUN_METADATA, logs.run_metadata(robot_id="r-1", map_id="floor", config=config,
                                                              start_time_ns=start_ns, initial_pose=(1.0, 2.0, 0.5)))
        t = logs.log_time_ns(start_ns, 1.25)
        log.write("/odom", t, {"timestamp": logs.stamp(t), "vx": 0.1, "vy": 0.0, "omega": 0.0})
    meta = logs.read_metadata(path)
    assert meta["robot_id"] == "r-1" and meta["map_id"] == "floor" and meta["software_version"] == __version__
    assert meta["config_preset"] == "test-small" and len(meta["config_sha256"]) == 64
    assert meta["start_time_ns"] == str(start_ns) and meta["start_time"].startswith("2025-12-06T")
    assert json.loads(meta["initial_pose"]) == [1.0, 2.0, 0.5] and meta["log_format"] == logs.LOG_FORMAT
    assert dataclasses.asdict(logs.config_of(meta)) == dataclasses.asdict(config)
    with open(path, "rb") as stream:  # any MCAP reader sees the record
        (record,) = list(make_reader(stream).iter_metadata())
    assert record.name == logs.RUN_METADATA and record.metadata == meta
    # Log times are Unix ns; the robot's clock comes back from them exactly enough for the filter.
    ((_, _, t_ns, _),) = list(logs.read_log(path))
    assert t_ns == start_ns + 1_250_000_000 and logs.robot_time_s(start_ns, t_ns) == 1.25
    robot = logs.read_robot_log(path)
    assert robot.start_time_ns == start_ns and robot.metadata == meta
    # Another configuration hashes otherwise and is no preset.
    other = logs.run_metadata(robot_id="r", map_id="m", config=config.replace(ekf={"min_p_right": 0.123}),
                              start_time_ns=0)
    assert other["config_sha256"] != meta["config_sha256"] and other["config_preset"] == "custom"
    assert other["initial_pose"] == "null"


def test_an_older_log_has_no_metadata_and_bad_metadata_is_refused(tmp_path):
    path = tmp_path / "old.mcap"
    with logs.LogWriter(path) as log:
        log.write("/odom", 20_000_000, {"timestamp": logs.stamp(20_000_000), "vx": 0.0, "vy": 0.0, "omega": 0.0})
        with pytest.raises(ValueError, match="must be strings"):
            log.add_metadata(logs.RUN_METADATA, {"start_time_ns": 5})
        with pytest.raises(ValueError, match="needs a name"):
            log.add_metadata("", {})
    assert logs.read_metadata(path) == {} and logs.config_of({}) is None
    assert logs.read_robot_log(path).start_time_ns == 0  # an older log's clock began at 0
    for bad in ("soon", "-5", str(1 << 63), "1" * 5000):
        with pytest.raises(logs.LogFormatError, match="start_time_ns is not a time in Unix ns"):
            logs.start_time_of({"start_time_ns": bad})
