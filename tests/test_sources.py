"""Camera sources on the wall clock: a video file through VideoSource, ``vgm sim`` + ``vgm agent --source
zenoh`` as processes, the robot-stream messages, and bad inputs (clear errors, nothing crashes)."""

import json
import math
import os
import subprocess
import threading
import time

import cv2
import numpy as np
import pytest

from fleet import net, wire
from fleet.config import load_config
from robot_agent._query import Camera
from robot_agent._live import map_reference_camera, run_live
from robot_agent._sources import VideoSource, ZenohSource
from zenoh_procs import REPO, VGM, free_port, one_worker_service

FPS, SECONDS = 5.0, 10.0
START = np.array([20.0, 10.4, 0.0])  # the corridor of the built-in floor
VELOCITY = np.array([0.25, 0.0, 0.1])  # world x, y in m/s, yaw rate in rad/s


def walk(t):
    """The known path of the video: 0.25 m/s along the corridor, turning at 0.1 rad/s."""
    return START + VELOCITY * np.asarray(t)[..., None]


@pytest.fixture(scope="module")
def service(small_floor):
    with one_worker_service(small_floor.path, "sources") as service:
        yield service


@pytest.fixture(scope="module")
def video(small_floor, tmp_path_factory):
    """The walk rendered by the map's simulated camera at 5 fps, written as Motion-JPEG, and its camera.toml."""
    from sim_fleet._camera import map_camera

    camera, sim = map_camera(small_floor)
    frames = sim.render(walk(np.arange(int(FPS * SECONDS)) / FPS), seed=5)
    folder = tmp_path_factory.mktemp("video")
    writer = cv2.VideoWriter(str(folder / "walk.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS,
                             (camera.width, camera.height), isColor=False)
    for frame in frames:
        writer.write(frame)
    writer.release()
    m = camera.matrix
    (folder / "camera.toml").write_text(
        f"width = {camera.width}\nheight = {camera.height}\nfx = {m[0, 0]}\nfy = {m[1, 1]}\ncx = {m[0, 2]}\n"
        f"cy = {m[1, 2]}\nk1 = 0.0\nk2 = 0.0\np1 = 0.0\np2 = 0.0\nk3 = 0.0\n"
        f"mount_height_m = {small_floor.meta['camera']['mount_height_m']}\n")
    return folder / "walk.avi", folder / "camera.toml", frames


def _errors(track):
    """x-y errors of a (K, 4) fused trajectory (time, x, y, yaw) against the walk."""
    return track[:, 0], np.linalg.norm(track[:, 1:3] - walk(track[:, 0])[:, :2], axis=1)


def test_a_video_file_localizes_with_and_without_odometry(small_floor, service, video):
    """Two agents in one loop play the same video: one with odometry published on Zenoh (a real
    robot's base), one on fixes alone."""
    from fleet.client import LocalizationClient
    from robot_agent._agent import RobotAgent

    endpoint, fleet = service
    path, camera_file, _ = video
    config = load_config("test-small")
    start = walk(0.0) + np.array([0.3, -0.2, 0.1])  # a rough start: the fixes must correct it
    with LocalizationClient("cam-odo", fleet=fleet, connect=(endpoint,)) as client:
        pairs = []
        for robot_id, session in (("cam-odo", client.session), ("cam-only", None)):
            source = VideoSource(str(path), camera_file, robot_id=robot_id, session=session, fleet=fleet)
            robot = LocalizationClient(robot_id, fleet=fleet, session=client.session, directory=client.directory)
            pairs.append((RobotAgent(config, small_floor, source.camera, robot.localize_async, robot_id=robot_id,
                                     initial_pose=start), source))
        done = threading.Event()

        def wheels():  # the base of cam-odo: body-frame odometry of the walk at 50 Hz, a little noise
            publisher = client.session.declare_publisher(net.robot_key(fleet, "cam-odo", "odom"))
            rng, began, seq = np.random.default_rng(0), time.time_ns(), 0
            while not done.is_set():
                now = time.time_ns()
                yaw = walk((now - began) / 1e9)[2]
                c, s = math.cos(yaw), math.sin(yaw)
                twist = np.array([c * VELOCITY[0] + s * VELOCITY[1], -s * VELOCITY[0] + c * VELOCITY[1],
                                  VELOCITY[2]]) + rng.normal(0, 0.02, 3)
                publisher.put(wire.encode_odometry(wire.Odometry("cam-odo", now, tuple(twist), seq=seq)))
                seq += 1
                time.sleep(0.02)
            publisher.undeclare()

        thread = threading.Thread(target=wheels)
        thread.start()
        try:
            began = time.monotonic()
            with_odometry, fixes_only = run_live(pairs, seconds=SECONDS + 5)
            took = time.monotonic() - began
        finally:
            done.set()
            thread.join()
            for _, source in pairs:
                source.close()
    # The file plays in real time and ends cleanly: every frame delivered, none dropped.
    assert SECONDS - 0.5 < took < SECONDS + 3.5, took
    for summary in (with_odometry, fixes_only):
        assert summary["frames"] == FPS * SECONDS and summary["bad_messages"] == 0, summary
        assert summary["requests"] >= 9 and summary["replies"].get("ok", 0) >= 9, summary
        assert summary["fixes_accepted"] >= 5, summary
    assert with_odometry["odometry"] >= 30 * SECONDS and fixes_only["odometry"] == 0
    assert with_odometry["commands"] > 0 and fixes_only["commands"] == 0  # no base: nothing is driven
    # Measured (MJPG, 64 x 48 frames, 0.8 m grid; the fixes are grid points, +-0.4 m, that the odometry
    # smooths): median 0.10-0.13 m, max 0.31-0.36 m with the plain simulated look; median 0.22-0.26 m,
    # max 0.49-0.84 m (7-10 of 10 fixes taken) with the realistic one. Bounds: 0.45 and 1.2 m.
    # (The runs repeat to the millimetre: the same frames, the same replies.)
    t, error = _errors(with_odometry["trajectory"])
    assert len(t) >= 80 and np.median(error) < 0.45 and error.max() < 1.2, (np.median(error), error.max())
    assert with_odometry["ellipse_warnings"] == 0
    # On fixes alone the constant-velocity EKF overshoots between grid-point fixes, and after 3-6 s look-alike views of the corridor pull it
    # off (measured over the run: median 0.36-1.55 m, max 0.8-5.2 m; bound on the median 2.5 m,
    # where a wrong global match here was 14 m off). Over the first 3 s: measured median 0.3 m, max 0.71-0.77 m;
    # bounds 0.6 and 1.2 m.
    t, error = _errors(fixes_only["trajectory"])
    early = error[t < 3.0]
    assert len(early) >= 25 and np.median(early) < 0.6 and early.max() < 1.2, early
    assert np.median(error) < 2.5, np.median(error)
    # Its 95 % ellipse warning (tests/test_ekf.py) fired here while fixes were taken by score; taken by
    # p_right (8 of 10), the ellipse stayed within 2 m in this run.


def _vgm(args, **kwargs):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(VGM + ["-c", "test-small"] + args, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def test_vgm_sim_and_a_zenoh_agent_as_processes(small_floor, service, tmp_path):
    endpoint, fleet = service
    start = ",".join(f"{v:g}" for v in START)
    world = _vgm(["sim", "--map", str(small_floor.path), "--robots", "2", "--start", start, "--seconds", "60",
                  "--connect", endpoint, "--fleet", fleet])
    session = net.open_session(connect=(endpoint,))
    try:
        agent = _vgm(["agent", "--source", "zenoh", "--map", str(small_floor.path), "--robot-id", "robot-0",
                      "--start", start, "--goal", "22.4,10.4", "--seconds", "8", "--connect", endpoint,
                      "--fleet", fleet, "--log", str(tmp_path / "robot-0.mcap"), "--json"])
        # Garbage on the robot's camera topic while it runs: logged and dropped by the agent.
        garbage = session.declare_publisher(net.robot_key(fleet, "robot-0", "camera"))
        while agent.poll() is None:
            garbage.put(b"VGMW not a frame")
            time.sleep(0.5)
        out, err = agent.communicate(timeout=30)
        assert agent.returncode == 0, err
    finally:
        session.close()
        world.terminate()  # SIGTERM: the world stops and prints its summary
        world_out, world_err = world.communicate(timeout=30)
    assert world.returncode == 0, world_err
    (summary,) = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    world_summary = json.loads(world_out.strip().splitlines()[-1])
    # Measured over the agent's 8 s: 7-8 frames, ~390 odometry samples, 80 commands, 7-8 requests all
    # ok. How many fixes are taken depends on which frames the corridor gives: 2-8 (the rest refused
    # for p_right, none by the gate or for age), median error 0.10-0.22 m.
    assert summary["frames"] >= 6 and summary["odometry"] >= 300 and summary["commands"] >= 60, summary
    assert summary["requests"] + summary["skipped_frames"] >= 6, summary
    ok = summary["replies"].get("ok", 0)
    assert ok >= 4 and summary["fixes_accepted"] >= 1, summary
    # Every ok reply is judged, and each refusal has its reason.
    assert summary["fixes_accepted"] + summary["fixes_rejected"] == ok, summary
    assert sum(summary["rejected_by"].values()) == summary["fixes_rejected"], summary
    assert summary["bad_messages"] >= 3 and summary["bad_reasons"].get("malformed camera_frame", 0) >= 3, summary
    assert summary["median_xy_error_m"] < 1.5, summary
    robot0, robot1 = world_summary["robots"]
    assert robot0["commands"] >= 60 and robot0["distance_m"] > 1.0, world_summary  # collisions: 0-2 measured
    assert robot1["commands"] == 0 and robot1["distance_m"] == 0.0  # nobody drives it: it stays put
    # Both robots get every frame the agent saw (the world falls behind the wall clock on a busy CPU,
    # so not a fixed 2 x 8: 14 once in CI).
    assert world_summary["bad_commands"] == 0 and world_summary["published"]["frames"] >= 2 * summary["frames"]
    assert (tmp_path / "robot-0.mcap").stat().st_size > 0


def test_robot_stream_messages_round_trip_and_reject_bad_frames():
    image = np.arange(48 * 64, dtype=np.uint8).reshape(48, 64)
    frame = wire.decode_camera_frame(wire.encode_camera_frame(wire.CameraFrame("r1", 123, 64, 48, "gray8", image, 7)))
    assert (frame.robot_id, frame.time_ns, frame.seq, frame.encoding) == ("r1", 123, 7, "gray8")
    np.testing.assert_array_equal(frame.data, image)
    jpeg = cv2.imencode(".jpg", image)[1].ravel()
    assert wire.decode_camera_frame(wire.encode_camera_frame(wire.CameraFrame("r1", 5, 64, 48, "jpeg", jpeg))).data.size
    odom = wire.decode_odometry(wire.encode_odometry(wire.Odometry("r1", 9, (0.5, -0.1, 0.2), seq=3)))
    assert odom.twist == (0.5, -0.1, 0.2) and odom.seq == 3
    command = wire.decode_velocity_command(wire.encode_velocity_command(wire.VelocityCommand("r1", 9, (1, 0, 0))))
    assert command.twist == (1.0, 0.0, 0.0)
    pose = wire.decode_pose(wire.encode_pose(wire.PoseStamped("r1", 9, (1, 2, 3), "fused", np.eye(3))))
    assert pose.pose == (1.0, 2.0, 3.0) and pose.source == "fused" and pose.covariance[2, 2] == 1.0
    bad = [
        wire.encode_camera_frame(wire.CameraFrame("r1", 1, 64, 40, "gray8", image)),  # shape is not 40 x 64
        wire.encode_camera_frame(wire.CameraFrame("r1", 1, 64, 48, "png", image)),
        wire.encode_camera_frame(wire.CameraFrame("r1", 1, 64, 48, "jpeg", np.zeros(10, np.uint8))),
        wire.encode_camera_frame(wire.CameraFrame("r 1", 1, 64, 48, "gray8", image)),
        wire.encode_odometry(wire.Odometry("r1", 1, (0.0, 0.0, 0.0)))[:-3],
        wire.encode_odometry(wire.Odometry("r1", 1, (0.0, 0.0, 0.0))),  # another kind
    ]
    for data in bad:
        with pytest.raises(wire.WireError):
            wire.decode_camera_frame(data)
    with pytest.raises(wire.WireError, match="cannot be encoded"):
        wire.encode_odometry(wire.Odometry("r1", 1, (float("nan"), 0.0, 0.0)))
    assert net.robot_key("f", "r1", "cmd_vel") == "vgm/f/robot/r1/cmd_vel"
    assert net.robot_of("vgm/f/robot/r1/odom") == "r1"


def test_bad_camera_inputs_are_clear_errors(small_floor, video, tmp_path, service):
    path, camera_file, _ = video
    with pytest.raises(ValueError, match="does not exist"):
        VideoSource(str(path), tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="no such file"):
        VideoSource(str(tmp_path / "missing.avi"), camera_file)
    (tmp_path / "junk.avi").write_bytes(b"not a video at all" * 10)
    with pytest.raises(ValueError, match="cannot open|gave no frame"):
        VideoSource(str(tmp_path / "junk.avi"), camera_file)
    wide = map_reference_camera(small_floor)
    wide = Camera(80, 48, wide.matrix, wide.distortion)  # 5:3 calibration, 4:3 video
    with pytest.raises(ValueError, match=r"64 x 48 px, the calibration is 80 x 48"):
        VideoSource(str(path), wide)
    half = Camera(32, 24, wide.matrix / 2, wide.distortion)  # the same aspect ratio: resized
    source = VideoSource(str(path), half)
    assert source._pending[1].shape == (24, 32)
    source.close()
    # The command line: a clear message and exit status 2, no traceback.
    endpoint, fleet = service
    run = subprocess.run(VGM + ["agent", "--source", "camera", "--map", str(small_floor.path), "--camera",
                                str(tmp_path / "missing.toml"), "--video", str(path), "--connect", endpoint,
                                "--fleet", fleet, "--seconds", "1"],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert run.returncode == 2 and "does not exist" in run.stderr and "Traceback" not in run.stderr, run.stderr


def test_bad_stream_messages_are_dropped_and_counted(small_floor):
    """Malformed, misaddressed and misfit messages on a robot's topics, and bad commands to the world."""
    from sim_fleet._world import World

    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "bad"
    here = net.open_session(listen=(endpoint,))
    there = net.open_session(connect=(endpoint,))
    camera = map_reference_camera(small_floor)
    source = ZenohSource(there, fleet, "r1", camera)
    try:
        publishers = {what: here.declare_publisher(net.robot_key(fleet, "r1", what)) for what in ("camera", "odom",
                                                                                                  "truth")}
        time.sleep(0.5)
        image = np.full((camera.height, camera.width), 128, np.uint8)
        events = []

        def put(what, data):  # one at a time: the camera subscriber keeps the latest 4 between two polls
            publishers[what].put(data)
            time.sleep(0.05)
            events.extend(source.poll())
        put("camera", b"junk")
        put("camera", wire.encode_camera_frame(wire.CameraFrame("r2", 1, camera.width, camera.height, "gray8", image)))
        narrow = np.zeros((48, 50), np.uint8)  # 25:24, not the calibration's 4:3
        put("camera", wire.encode_camera_frame(wire.CameraFrame("r1", 2, 50, 48, "gray8", narrow)))
        fake = np.frombuffer(b"\xff\xd8" + b"\0" * 20, np.uint8)  # starts like a JPEG, decodes to nothing
        put("camera", wire.encode_camera_frame(wire.CameraFrame("r1", 3, camera.width, camera.height, "jpeg", fake)))
        put("odom", wire.encode_velocity_command(wire.VelocityCommand("r1", 4, (0, 0, 0))))  # the wrong kind
        put("camera", wire.encode_camera_frame(wire.CameraFrame("r1", 5, camera.width, camera.height, "gray8", image)))
        put("odom", wire.encode_odometry(wire.Odometry("r1", 6, (0.1, 0.0, 0.0))))
        put("truth", wire.encode_pose(wire.PoseStamped("r1", 7, (1.0, 2.0, 0.5))))
        deadline = time.monotonic() + 5
        while len(events) < 2 and time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.05)
        assert [(e.kind, e.time_ns) for e in events] == [("frame", 5), ("odom", 6)]
        assert events[0].value.shape == (camera.height, camera.width)
        assert source.stats.bad_messages == 5, source.stats
        assert set(source.stats.reasons) == {"malformed camera_frame", "robot mismatch", "frame size", "bad jpeg",
                                             "malformed odometry"}
        np.testing.assert_array_equal(source.truth, [1.0, 2.0, 0.5])
        # The world: junk, a stranger's command and an over-fast one; the last is clipped to 1 m/s.
        world = World(load_config("test-small"), small_floor, [START], session=here, fleet=fleet)
        commands = here.declare_publisher(net.robot_key(fleet, "robot-0", "cmd_vel"))
        stranger = here.declare_publisher(net.robot_key(fleet, "ghost", "cmd_vel"))
        time.sleep(0.3)
        commands.put(b"VGMW")
        stranger.put(wire.encode_velocity_command(wire.VelocityCommand("ghost", 1, (0.5, 0, 0))))
        # Stamped now: the world refuses a command stamped outside a window of its clock.
        commands.put(wire.encode_velocity_command(wire.VelocityCommand("robot-0", time.time_ns(), (5.0, 0, 0))))
        time.sleep(0.2)
        summary = world.run(0.4)
        world.close()
        assert summary["bad_commands"] == 2 and summary["robots"][0]["commands"] == 1, summary
        assert 0.3 < summary["robots"][0]["distance_m"] <= 0.4 + 1e-9, summary  # 1 m/s for 0.4 s
        assert summary["published"]["odometry"] == 20 and summary["published"]["truth"] == 4
    finally:
        source.close()
        there.close()
        here.close()
