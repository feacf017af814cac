"""Robots with several cameras (a rig): ``vgm agent --source camera`` with ``--camera``/``--video``
repeated (:class:`robot_agent._rig.RigSource`), a rig over Zenoh (``vgm sim --cameras``: one frame
message per camera, joined by :class:`robot_agent._sources.ZenohSource`), a simulated rig in
accelerated time (``vgm relocalize-eval --cameras``), and the rig's bad inputs."""

import json
import math
import subprocess
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest

from fleet import logs, net, wire
from fleet.config import load_config
from robot_agent._live import map_reference_camera
from robot_agent._rig import RigSource
from robot_agent._sources import ZenohSource
from test_sources import FPS, SECONDS, START, walk  # the one-camera test's walk along the corridor
from zenoh_procs import REPO, VGM, free_port, one_worker_service

MOUNTS_DEG = (0.0, 180.0)  # a camera ahead, one behind


def camera_toml(camera, mount_height_m: float, yaw_offset_deg: float) -> str:
    m = camera.matrix
    return (f"width = {camera.width}\nheight = {camera.height}\nfx = {m[0, 0]}\nfy = {m[1, 1]}\ncx = {m[0, 2]}\n"
            f"cy = {m[1, 2]}\nk1 = 0.0\nk2 = 0.0\np1 = 0.0\np2 = 0.0\nk3 = 0.0\nmount_height_m = {mount_height_m}\n"
            f"yaw_offset_deg = {yaw_offset_deg}\n")


def write_video(path, frames, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, frames.shape[:0:-1], isColor=False)
    for frame in frames:
        writer.write(frame)
    writer.release()


@pytest.fixture(scope="module")
def service(small_floor):
    with one_worker_service(small_floor.path, "rig") as service:
        yield service


@pytest.fixture(scope="module")
def rig(small_floor, tmp_path_factory):
    """The walk seen by a camera ahead and one behind at 5 fps: two Motion-JPEG files and their
    camera.toml files (yaw_offset_deg 0 and 180)."""
    from sim_fleet._camera import map_camera

    camera, sim = map_camera(small_floor)
    folder = tmp_path_factory.mktemp("rig")
    poses = walk(np.arange(int(FPS * SECONDS)) / FPS)
    videos, tomls = [], []
    for k, mount in enumerate(MOUNTS_DEG):
        frames = sim.render(poses + [0.0, 0.0, math.radians(mount)], seed=5 + k)
        videos.append(folder / f"camera-{k}.avi")
        tomls.append(folder / f"camera-{k}.toml")
        write_video(videos[-1], frames, FPS)
        tomls[-1].write_text(camera_toml(camera, small_floor.meta["camera"]["mount_height_m"], mount))
    return videos, tomls, folder


def test_a_two_camera_rig_localizes_through_vgm_agent(small_floor, service, rig, tmp_path):
    """The rig's two files through ``vgm agent --source camera`` as a process, on fixes alone: every
    request carries both cameras' edges (ahead and behind on the cylinder), and it tracks the walk."""
    endpoint, fleet = service
    (v0, v1), (c0, c1), _ = rig
    start = walk(0.0) + np.array([0.3, -0.2, 0.1])  # a rough start: the fixes must correct it
    log_path = tmp_path / "rig.mcap"
    began = time.monotonic()
    run = subprocess.run(VGM + ["-c", "test-small", "agent", "--source", "camera", "--map", str(small_floor.path),
                                "--camera", str(c0), "--video", str(v0), "--camera", str(c1), "--video", str(v1),
                                "--start", ",".join(f"{v:g}" for v in start), "--seconds", str(SECONDS + 5),
                                "--connect", endpoint, "--fleet", fleet, "--log", str(log_path), "--json"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    took = time.monotonic() - began
    assert run.returncode == 0, run.stderr
    (summary,) = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    # Both files play in real time from one start and end together: every moment paired, none dropped.
    assert took < SECONDS + 30, took
    assert summary["frames"] == FPS * SECONDS and summary["bad_messages"] == 0, summary
    assert summary["dropped_frames"] == 0 and summary["odometry"] == 0 and summary["commands"] == 0, summary
    assert summary["requests"] >= 9 and summary["replies"].get("ok", 0) >= 9, summary
    assert summary["fixes_accepted"] >= 5, summary
    robot = logs.read_robot_log(log_path)
    width = small_floor.cylinder.width
    one_camera = math.radians(float(small_floor.meta["camera"]["hfov_deg"])) * width / (2 * math.pi)
    assert len(robot.requests) == summary["requests"]
    for _, header, _, offsets in robot.requests.values():
        # Offsets from camera 0's axis: its edges near 0, camera 1's (180 degrees round) near +-W/2.
        ahead, behind = np.abs(offsets) < width / 4, np.abs(offsets) > width / 4
        assert ahead.sum() > 20 and behind.sum() > 20, (ahead.sum(), behind.sum())
        assert len(np.unique(offsets)) > 1.3 * one_camera, (len(np.unique(offsets)), one_camera)
        assert header["yaw_offset_rad"] == 0.0  # the reference camera: the first
    # Both cameras' frames are in the log (frame ids camera and camera_1).
    assert len(robot.camera) == 2 * summary["requests"]
    t = (robot.fused_t - robot.start_time_ns) / 1e9
    error = np.linalg.norm(robot.fused[:, :2] - walk(t)[:, :2], axis=1)
    # The bounds of the one-camera test on fixes alone (tests/test_sources.py): over the first 3 s
    # median 0.6 m and max 1.2 m; over the run median 2.5 m. Measured: 10 requests of 103-128 columns
    # (one camera's 68), all ok and taken; first 3 s median 0.23 m, max 0.70 m; over the run median
    # 0.65 m, max 4.9 m (from 5 s a fix 1.25 m short along the corridor, a look-alike view ahead and
    # behind, moved the window, and the next fixes followed it: fixes alone, as with one camera).
    early = error[t < 3.0]
    assert len(early) >= 25 and np.median(early) < 0.6 and early.max() < 1.2, early
    assert np.median(error) < 2.5, np.median(error)


def test_a_rig_of_files_pairs_them_frame_by_frame_and_stops_at_the_shortest(small_floor, rig):
    (v0, v1), (c0, c1), folder = rig
    # A shorter file (2 s of camera 1's): the rig gives 10 moments of two frames and finishes.
    capture, short = cv2.VideoCapture(str(v1)), []
    while len(short) < 2 * FPS and (got := capture.read())[0]:
        short.append(cv2.cvtColor(got[1], cv2.COLOR_BGR2GRAY))
    capture.release()
    write_video(folder / "short.avi", np.array(short), FPS)
    source = RigSource([str(v0), str(folder / "short.avi")], [c0, c1], robot_id="rig")
    assert [math.degrees(c.yaw_offset_rad) for c in source.cameras] == [0.0, 180.0]
    events = []
    try:
        epoch = time.time_ns()
        source.start(epoch)
        deadline = time.monotonic() + 10
        while not source.finished and time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.01)
        assert source.finished
    finally:
        source.close()
    assert [e.kind for e in events] == ["frame"] * 10 and source.stats.frames == 10
    steps = np.diff([e.time_ns for e in events]) / 1e9
    assert events[0].time_ns == epoch and np.allclose(steps, 1 / FPS, atol=1e-3), steps  # the files' positions
    for event in events:
        assert len(event.value) == 2 and all(f.shape == (48, 64) and f.dtype == np.uint8 for f in event.value)
    # Another frame rate cannot be paired frame by frame: refused at the start.
    write_video(folder / "fast.avi", np.array(short), 2 * FPS)
    with pytest.raises(ValueError, match=r"one frame rate.*5, 10 fps"):
        RigSource([str(v0), str(folder / "fast.avi")], [c0, c1])
    with pytest.raises(ValueError, match="one --camera per --video: 1 cameras, 2 videos"):
        RigSource([str(v0), str(v1)], [c0])


def test_rig_frames_over_zenoh_are_joined_by_their_stamp(small_floor):
    """``vgm sim --cameras 2``'s world publishes one message per camera; a rig's ZenohSource joins
    them into one event per stamp, drops a moment that misses a camera, and refuses a camera it lacks."""
    from sim_fleet._world import World

    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "rig-zenoh"
    here = net.open_session(listen=(endpoint,))
    there = net.open_session(connect=(endpoint,))
    camera = map_reference_camera(small_floor)
    pair = [camera, replace(camera, yaw_offset_rad=math.pi)]
    rig_source = ZenohSource(there, fleet, "robot-0", pair)
    single = ZenohSource(there, fleet, "robot-1", camera)
    try:
        world = World(load_config("test-small"), small_floor, [START, START], session=here, fleet=fleet,
                      rig_yaws_deg=[0.0, 180.0])
        time.sleep(0.5)
        summary = world.run(2.05)  # frames at 1 s and 2 s, two cameras each, for both robots
        world.close()
        assert summary["published"]["frames"] == 8, summary
        events, singles = [], []
        deadline = time.monotonic() + 5
        # Zenoh delivers each camera's frames in order, but the two sources' subscribers run independently.
        while time.monotonic() < deadline and (len([e for e in events if e.kind == "frame"]) < 2
                                               or single.stats.reasons.get("camera index", 0) < 2):
            events += rig_source.poll()
            singles += single.poll()
            time.sleep(0.05)
        singles += single.poll()
        frames = [e for e in events if e.kind == "frame"]
        assert len(frames) == 2 and all(len(e.value) == 2 for e in frames), frames
        assert not np.array_equal(frames[0].value[0], frames[0].value[1])  # ahead and behind differ
        assert frames[1].time_ns - frames[0].time_ns == 10**9
        # A one-camera agent of a rig robot: camera 0's frames, camera 1's are bad (a clear reason).
        assert [len(np.shape(e.value)) for e in singles if e.kind == "frame"] == [2, 2]
        assert single.stats.reasons.get("camera index") == 2, single.stats
        # A moment without one of its cameras is dropped once a later one is complete.
        publisher = here.declare_publisher(net.robot_key(fleet, "robot-0", "camera"))
        time.sleep(0.3)
        image = np.full((camera.height, camera.width), 100, np.uint8)
        for stamp, k in ((10, 0), (20, 0), (20, 1), (30, 2)):
            publisher.put(wire.encode_camera_frame(wire.CameraFrame("robot-0", stamp, camera.width, camera.height,
                                                                    "gray8", image, camera=k)))
        got, deadline = [], time.monotonic() + 5
        # The moment at 20 is complete once its second frame is in; camera 2's frame may come a poll later.
        while (not got or "camera index" not in rig_source.stats.reasons) and time.monotonic() < deadline:
            got += [e for e in rig_source.poll() if e.kind == "frame"]
            time.sleep(0.05)
        assert [e.time_ns for e in got] == [20] and rig_source.stats.dropped_frames == 1, rig_source.stats
        assert rig_source.stats.reasons.get("camera index") == 1, rig_source.stats  # camera 2 of two
        publisher.undeclare()
    finally:
        rig_source.close()
        single.close()
        there.close()
        here.close()


def test_vgm_sim_and_a_zenoh_agent_with_a_rig_as_processes(small_floor, service, tmp_path):
    """``vgm sim --cameras 3`` and ``vgm agent --source zenoh --cameras 3``: three frame messages a
    moment, one request of the three cameras each."""
    endpoint, fleet = service
    start = ",".join(f"{v:g}" for v in START)
    common = ["-c", "test-small", "--map", str(small_floor.path), "--cameras", "3", "--connect", endpoint,
              "--fleet", fleet]
    world = subprocess.Popen(VGM + ["sim", "--robots", "1", "--start", start, "--seconds", "60", *common], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        agent = subprocess.run(VGM + ["agent", "--source", "zenoh", "--robots", "1", "--start", start, "--seconds",
                                      "6", "--log", str(tmp_path / "robot-0.mcap"), "--json", *common],
                               capture_output=True, text=True, timeout=120, cwd=REPO)
    finally:
        world.terminate()
        world_out, world_err = world.communicate(timeout=30)
    assert agent.returncode == 0, agent.stderr
    assert world.returncode == 0, world_err
    (summary,) = [json.loads(line) for line in agent.stdout.splitlines() if line.startswith("{")]
    published = json.loads(world_out.strip().splitlines()[-1])["published"]
    # Measured by hand over 10 s: 10 moments of 3 frames, 10 requests of 141-177 columns, 9 fixes taken.
    assert summary["frames"] >= 4 and summary["bad_messages"] == 0 and summary["dropped_frames"] <= 1, summary
    assert published["frames"] >= 3 * summary["frames"], published
    assert summary["replies"].get("ok", 0) >= 3 and summary["fixes_accepted"] >= 1, summary
    width = small_floor.cylinder.width
    one_camera = math.radians(float(small_floor.meta["camera"]["hfov_deg"])) * width / (2 * math.pi)
    requests = logs.read_robot_log(tmp_path / "robot-0.mcap").requests.values()
    assert requests and all(len(np.unique(offsets)) > 1.8 * one_camera for *_, offsets in requests)


def test_a_frame_message_carries_its_camera_index():
    image = np.zeros((6, 8), np.uint8)
    one = wire.encode_camera_frame(wire.CameraFrame("r1", 5, 8, 6, "gray8", image))
    assert b'"camera"' not in one and wire.decode_camera_frame(one).camera == 0  # a one-camera robot: as before
    assert wire.decode_camera_frame(wire.encode_camera_frame(wire.CameraFrame("r1", 5, 8, 6, "gray8", image,
                                                                             camera=3))).camera == 3
    for bad in (16, -1):
        with pytest.raises(wire.WireError, match="'camera' must be in 0..15"):
            wire.decode_camera_frame(wire.encode_camera_frame(wire.CameraFrame("r1", 5, 8, 6, "gray8", image,
                                                                               camera=bad)))


def test_a_simulated_rig_tracks_in_accelerated_time(small_floor):
    """An AcceleratedRobot with three cameras 120 degrees apart: each request is one query of the three
    (its columns cover more than two cameras'), and the fixes hold the robot on its known start."""
    from sim_fleet._accelerated import AcceleratedRobot, InProcessService

    config = load_config("test-small")
    service = InProcessService(small_floor.path, score=config.match.score, latency_s=config.sim.reply_latency_s,
                               global_latency_s=config.sim.global_reply_latency_s)
    sent, send = [], service.send
    service.send = lambda request, on_reply: (sent.append(request), send(request, on_reply))
    robot = AcceleratedRobot(config, small_floor, start=tuple(START), seed=3, service=service,
                             rig_yaws_deg=[0.0, 120.0, 240.0])
    try:
        assert [round(math.degrees(c.yaw_offset_rad)) for c in robot.agent.cameras] == [0, 120, 240]
        while robot.t < 6.0:
            robot.tick()
    finally:
        robot.close()
    width = small_floor.cylinder.width
    one_camera = math.radians(float(small_floor.meta["camera"]["hfov_deg"])) * width / (2 * math.pi)
    # Measured: 6 requests of 179-181 columns (one camera's 68; three, 204, less their bare columns),
    # 5 fixes taken, the fused pose on the start's grid point.
    assert len(sent) >= 5, len(sent)
    for request in sent:
        assert len(np.unique(request.query.offsets)) > 2.2 * one_camera, len(np.unique(request.query.offsets))
    assert robot.agent.stats.fixes_accepted >= 3, robot.agent.summary()
    assert math.hypot(*(robot.agent.ekf.pose[:2] - robot.truth[:2])) < 0.6, (robot.agent.ekf.pose, robot.truth)


def test_a_simulated_rig_relocalizes_in_accelerated_time(small_floor, tmp_path):
    """``vgm relocalize-eval --cameras 3`` runs its trials with a rig and says so in its report."""
    run = subprocess.run(VGM + ["-c", "test-small", "relocalize-eval", "--map", str(small_floor.path), "--cameras",
                                "3", "--trials", "2", "--seconds", "20", "--out", str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=400, cwd=REPO)
    assert run.returncode == 0, run.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["rig_yaws_deg"] == [0.0, 120.0, 240.0] and report["trials"] == 2, report
    assert "a rig at 0/120/240 deg" in run.stdout, run.stdout
    # Measured: both trials commit to the right place (after 9.3 and 17.3 s; one camera on these two
    # starts: 9.3 s and no commit in 20 s). The search's outcome is not this test's (it is tuned elsewhere).
    assert all(row["requests"] >= 1 for row in report["rows"]), report["rows"]


def test_bad_rig_options_are_clear_errors(small_floor, rig, service):
    """Unequal numbers of --camera and --video, and --cameras where the camera.toml files are the rig:
    exit status 2 and a message that says what to give, no traceback."""
    endpoint, fleet = service
    (v0, v1), (c0, _), _ = rig
    common = ["agent", "--source", "camera", "--map", str(small_floor.path), "--connect", endpoint, "--fleet", fleet,
              "--seconds", "1"]
    for extra, message in (
            (["--camera", str(c0), "--video", str(v0), "--video", str(v1)],
             "one --camera CAMERA.toml per --video, in order: got 1 --camera and 2 --video"),
            (["--camera", str(c0), "--video", str(v0), "--cameras", "2"], "a camera rig's mounts are its camera.toml")):
        run = subprocess.run(VGM + common + extra, capture_output=True, text=True, timeout=60, cwd=REPO)
        assert run.returncode == 2 and message in run.stderr and "Traceback" not in run.stderr, run.stderr
