"""``vgm agent --source ros2`` against a simulated ROS 2 robot that speaks rmw_zenoh, a real scheduler
and worker, all on 127.0.0.1.

The robot here is raw Zenoh and :mod:`fleet.ros2` (no ROS 2 installed): its Odometry, Image,
CompressedImage and CameraInfo on rmw_zenoh's keys with rmw_zenoh's attachments, frames rendered by
the map's simulated camera along a known walk. The agent runs as a process with the test camera
preset (``-c test-small``, 64 x 48 frames, the small_floor map) so that the test takes well under a
minute on 2 cores; the test reads its ``amcl_pose`` and ``/tf`` back through a :class:`Ros2Node`
and its graph through the liveliness tokens.
"""

import json
import math
import os
import subprocess
import time

import cv2
import numpy as np
import pytest

from fleet import net, ros2
from fleet.nav2_map import occupancy2grid
from zenoh_procs import REPO, VGM, one_worker_service

NAMESPACE, DOMAIN = "/robot_7", 0
START = np.array([20.0, 10.4, 0.0])  # the corridor of the built-in floor; the robot's odom frame starts here
VELOCITY = np.array([0.25, 0.0, 0.1])  # world x, y in m/s, yaw rate in rad/s
HINT_OFFSET = np.array([0.3, -0.2, 0.1])  # /initialpose is a rough hint: the fixes must correct it
WALK_S, FPS, ODOM_HZ = 10.0, 2.0, 50.0
AGENT_S = WALK_S + 8.0  # its run: the walk, the hint before it, and a margin for a busy CPU
TOLERANCE_NS = 100_000_000  # the agent stamps map -> odom this far ahead (AMCL's transform_tolerance)


def walk(t):
    """The robot's true pose ``t`` seconds into its walk: 0.25 m/s along the corridor, turning at 0.1 rad/s."""
    return START + VELOCITY * np.asarray(t, float)[..., None]


def compose(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def inverse(a):
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-(c * a[0] + s * a[1]), s * a[0] - c * a[1], -a[2]])


def odom_pose(t):
    """``odom -> base_link`` at ``t``: the walk seen from where it started (a perfect odometry pose)."""
    return compose(inverse(START), walk(t))


def angle(a):
    return abs(math.remainder(a, math.tau))


@pytest.fixture(scope="module")
def service(small_floor):
    with one_worker_service(small_floor.path, "ros2") as service:
        yield service


class Robot:
    """A ROS 2 robot's publishers as rmw_zenoh keys them: raw Zenoh, rmw_zenoh's attachment on each sample."""

    TYPES = {"odom": "nav_msgs/msg/Odometry", "odometry/filtered": "nav_msgs/msg/Odometry",
             "/clock": "rosgraph_msgs/msg/Clock",
             "camera/image_raw": "sensor_msgs/msg/Image",
             "camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
             "camera/camera_info": "sensor_msgs/msg/CameraInfo",
             "initialpose": "geometry_msgs/msg/PoseWithCovarianceStamped"}  # the robot's own: <ns>/initialpose

    def __init__(self, session):
        self.publishers = {topic: session.declare_publisher(ros2.topic_key(ros2.qualify(NAMESPACE, topic), type_name,
                                                                           domain=DOMAIN))
                           for topic, type_name in self.TYPES.items()}
        self.sequence = {topic: 0 for topic in self.TYPES}

    def put(self, topic, message):
        self.sequence[topic] += 1
        gid = topic.encode().ljust(16, b"#")[:16]
        attachment = ros2.encode_attachment(ros2.Attachment(self.sequence[topic], time.time_ns(), gid))
        self.publishers[topic].put(ros2.serialize(message, self.TYPES[topic]), attachment=attachment)

    def close(self):
        for publisher in self.publishers.values():
            publisher.undeclare()


def agent_tokens(session):
    """The parsed liveliness tokens of the graph, those of the agent's node."""
    tokens = [ros2.parse_token(str(reply.ok.key_expr))
              for reply in session.liveliness().get("@ros2_lv/**", timeout=2.0) if reply.ok]
    return [t for t in tokens if t["node_name"] == "vgm_localization" and t["namespace"] == NAMESPACE]


@pytest.mark.parametrize("routers", ["one", "the-robots"])
def test_a_ros2_robot_localizes_over_rmw_zenoh(small_floor, service, tmp_path, routers):
    """``one``: the robot's nodes on the fleet's router. ``the-robots``: as rmw_zenoh runs by default,
    the robot's own router and its nodes as peers listening on localhost only; the agent reaches
    them through that router in client mode (``--ros2-connect``), the fleet through its own."""
    from sim_fleet import map_camera
    from zenoh_procs import free_port

    endpoint, fleet = service
    env = dict(os.environ, PYTHONPATH=str(REPO))
    robot_router, ros2_args = None, []
    if routers == "the-robots":
        ros2_endpoint = f"tcp/127.0.0.1:{free_port()}"
        robot_router = net.open_session(mode="router", listen=(ros2_endpoint,))
        ros2_args = ["--ros2-connect", ros2_endpoint, "--ros2-mode", "client"]
    agent = subprocess.Popen(VGM + ["-c", "test-small", "agent", "--source", "ros2", "--namespace", NAMESPACE,
                                    "--domain", str(DOMAIN), "--map", str(small_floor.path), "--seconds", str(AGENT_S),
                                    "--connect", endpoint, "--fleet", fleet, "--log", str(tmp_path / "robot_7.mcap"),
                                    "--json", *ros2_args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    camera, sim = map_camera(small_floor)  # while the agent starts
    frames = sim.render(walk(np.arange(int(WALK_S * FPS)) / FPS), seed=5)
    if robot_router is None:
        session = net.open_session(connect=(endpoint,))
    else:  # a node of the robot: a peer that listens on localhost only and knows its router
        session = net.open_session(mode="peer", listen=("tcp/127.0.0.1:0",), connect=(ros2_endpoint,))
    poses, transforms = [], []
    listener = ros2.Ros2Node(session, "test_listener")
    listener.subscribe(f"{NAMESPACE}/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped",
                       lambda message, attachment: poses.append((message, attachment)))
    listener.subscribe("/tf", "tf2_msgs/msg/TFMessage", lambda message, attachment: transforms.append(message))
    robot = Robot(session)
    try:
        # The agent joins the ROS graph: its node, publishers and subscriptions as rmw_zenoh's tokens.
        deadline = time.monotonic() + 60
        while len(tokens := agent_tokens(session)) < 25 and agent.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(tokens) == 25, (tokens, agent.poll())
        (node,) = [t for t in tokens if t["kind"] == "NN"]
        assert node["domain"] == DOMAIN and all(t["zid"] == node["zid"] and t["node_id"] == node["node_id"]
                                                for t in tokens)
        endpoints = {(t["kind"], t["topic"], t["type_name"]) for t in tokens if t["kind"] != "NN"}
        assert endpoints == {
            ("MS", f"{NAMESPACE}/odom", "nav_msgs/msg/Odometry"),
            ("MS", f"{NAMESPACE}/camera/image_raw", "sensor_msgs/msg/Image"),
            ("MS", f"{NAMESPACE}/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
            ("MS", f"{NAMESPACE}/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("MS", f"{NAMESPACE}/initialpose", "geometry_msgs/msg/PoseWithCovarianceStamped"),
            ("MS", "/tf_static", "tf2_msgs/msg/TFMessage"),
            ("MP", f"{NAMESPACE}/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped"),
            ("MP", "/tf", "tf2_msgs/msg/TFMessage"),
            ("MP", "/map", "nav_msgs/msg/OccupancyGrid"),
            ("MP", f"{NAMESPACE}/particlecloud", "geometry_msgs/msg/PoseArray"),
            ("MP", f"{NAMESPACE}/vgm_localization/transition_event", "lifecycle_msgs/msg/TransitionEvent"),
            # AMCL's services, and a managed node's: its lifecycle and its parameters.
            ("SS", f"{NAMESPACE}/reinitialize_global_localization", "std_srvs/srv/Empty"),
            ("SS", f"{NAMESPACE}/request_nomotion_update", "std_srvs/srv/Empty"),
            *(("SS", f"{NAMESPACE}/vgm_localization/{name}", f"lifecycle_msgs/srv/{kind}") for name, kind in (
                ("get_state", "GetState"), ("change_state", "ChangeState"),
                ("get_available_states", "GetAvailableStates"),
                ("get_available_transitions", "GetAvailableTransitions"),
                ("get_transition_graph", "GetAvailableTransitions"))),
            *(("SS", f"{NAMESPACE}/vgm_localization/{name}", f"rcl_interfaces/srv/{kind}") for name, kind in (
                ("list_parameters", "ListParameters"), ("get_parameters", "GetParameters"),
                ("set_parameters", "SetParameters"), ("set_parameters_atomically", "SetParametersAtomically"),
                ("describe_parameters", "DescribeParameters"),
                ("get_parameter_types", "GetParameterTypes")))}, endpoints
        # /map: the fleet map's occupancy, latched (as map_server's), to a subscription that joins later.
        maps = []
        map_listener = ros2.Ros2Node(session, "costmap")
        map_listener.subscribe("/map", "nav_msgs/msg/OccupancyGrid", lambda message, attachment: maps.append(message),
                               depth=1, transient_local=True)
        deadline = time.monotonic() + 5
        while not maps and time.monotonic() < deadline:
            time.sleep(0.05)
        map_listener.close()
        assert len(maps) == 1, "no latched /map"
        _, frame, grid, resolution, origin = ros2.occupancy_grid_of(maps[0])
        assert frame == "map" and np.allclose(origin, small_floor.occupancy.origin_xy)
        assert abs(resolution - small_floor.occupancy.resolution_m) < 1e-6
        np.testing.assert_array_equal(grid, occupancy2grid(small_floor.occupancy))

        # A rough initialpose (as a namespaced RViz sends it, again until the agent answers: discovery takes
        # a moment).
        hint = START + HINT_OFFSET
        deadline = time.monotonic() + 20
        while not poses and time.monotonic() < deadline:
            robot.put("initialpose", ros2.pose_with_covariance(time.time_ns(), x=hint[0], y=hint[1], yaw=hint[2],
                                                                covariance_xy_yaw=np.diag([0.25, 0.25, 0.07])))
            time.sleep(0.5)
        assert poses, "no amcl_pose after the initial pose"
        first = ros2.pose_of(poses[0][0])[1]
        assert np.allclose(first, hint, atol=0.05), first  # the filter restarted at the hint
        # Two frames before any CameraInfo: dropped and counted.
        for frame in frames[:2]:
            robot.put("camera/image_raw", ros2.image_mono8(time.time_ns(), "camera", frame))
        time.sleep(0.5)

        # The walk: 50 Hz odometry, 2 fps frames (raw and JPEG in turn) each with its CameraInfo.
        t0 = time.time_ns()
        rng, ticks, shown = np.random.default_rng(0), 0, 0
        while (elapsed := (time.time_ns() - t0) / 1e9) < WALK_S and agent.poll() is None:
            if shown < len(frames) and elapsed >= shown / FPS:
                stamp = t0 + int(shown / FPS * 1e9)
                robot.put("camera/camera_info", ros2.camera_info(stamp, "camera", camera.width, camera.height,
                                                                 camera.matrix, camera.distortion))
                if shown % 2 == 0:
                    robot.put("camera/image_raw", ros2.image_mono8(stamp, "camera", frames[shown]))
                else:
                    jpeg = cv2.imencode(".jpg", frames[shown])[1].tobytes()
                    robot.put("camera/image_raw/compressed", ros2.compressed_image(stamp, "camera", jpeg))
                shown += 1
            now = time.time_ns()
            yaw = walk((now - t0) / 1e9)[2]
            c, s = math.cos(yaw), math.sin(yaw)
            twist = np.array([c * VELOCITY[0] + s * VELOCITY[1], -s * VELOCITY[0] + c * VELOCITY[1],
                              VELOCITY[2]]) + rng.normal(0, 0.02, 3)
            x, y, yaw_odom = odom_pose((now - t0) / 1e9)
            robot.put("odom", ros2.odometry(now, x=x, y=y, yaw=yaw_odom, vx=twist[0], vy=twist[1], omega=twist[2]))
            ticks += 1
            time.sleep(max(0.0, t0 / 1e9 + ticks / ODOM_HZ - time.time_ns() / 1e9))
        # amcl_pose is latched (transient local, depth 1, as nav2_amcl's): a subscription that joins now,
        # as RViz would, gets the last pose at once, and the token says so.
        if agent.poll() is None:
            latched = []
            late = ros2.Ros2Node(session, "late_listener")
            late.subscribe(f"{NAMESPACE}/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped",
                           lambda message, attachment: latched.append(message), depth=1, transient_local=True)
            deadline = time.monotonic() + 5
            while not latched and time.monotonic() < deadline:
                time.sleep(0.05)
            late.close()
            assert latched, "a late transient-local subscription got no amcl_pose"
            (pose_token,) = [t for t in agent_tokens(session) if t.get("topic") == f"{NAMESPACE}/amcl_pose"]
            assert pose_token["qos_profile"]["durability"] == "transient_local"
            assert pose_token["qos_profile"]["depth"] == 1
        out, err = agent.communicate(timeout=AGENT_S + 30)
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.communicate()
        robot.close()
        listener.close()
        session.close()
        if robot_router is not None:
            robot_router.close()
    assert agent.returncode == 0, err
    (summary,) = [json.loads(line) for line in out.splitlines() if line.startswith("{")]

    # Measured (64 x 48 frames, 0.8 m grid, 2 busy cores): 20 frames, 500 odometry, 10 requests all ok,
    # 10 fixes taken; every frame but the two before the CameraInfo reached it; nothing drove the robot
    # (Nav2 would).
    assert summary["source"] == "ros2" and summary["robot_id"] == "robot_7", summary
    assert summary["bad_reasons"] == {"no camera_info yet": 2}, (summary["bad_reasons"], err[-3000:])
    assert summary["frames"] >= FPS * WALK_S - 2 and summary["odometry"] >= 0.8 * ODOM_HZ * WALK_S, summary
    assert summary["commands"] == 0 and summary["requests"] >= WALK_S - 2, summary
    assert summary["replies"].get("ok", 0) >= WALK_S - 3 and summary["fixes_accepted"] >= 3, summary

    # amcl_pose: in map, the fused pose against the truth with test_sources' bounds (median 0.45 m,
    # max 1.2 m; measured 0.13-0.15 m and 0.49-0.51 m, the largest at the start: the hint is 0.36 m
    # off); a 6 x 6 row-major covariance with the EKF's x, y, yaw at rows/columns 0, 1, 5.
    walked = []
    for message, attachment in poses:
        time_ns, pose, covariance = ros2.pose_of(message)
        full = np.asarray(message.pose.covariance).reshape(6, 6)
        assert message.header.frame_id == "map" and attachment is not None
        assert np.all(np.diag(covariance) > 0) and np.allclose(full, full.T), full
        np.testing.assert_array_equal(full[np.ix_((0, 1, 5), (0, 1, 5))], covariance)
        t = (time_ns - t0) / 1e9
        if 0.0 <= t <= WALK_S:
            walked.append((time_ns, t, pose))
    assert len(walked) >= 8 * WALK_S, len(walked)  # 10 Hz
    errors = np.array([np.hypot(*(np.asarray(pose[:2]) - walk(t)[:2])) for _, t, pose in walked])
    assert np.median(errors) < 0.45 and errors.max() < 1.2, (np.median(errors), errors.max())

    # /tf: map -> odom, stamped 0.1 s ahead of the pose it came with; with the odometry's pose it gives
    # that pose (REP-105), up to the odometry's age (measured <= 5 mm; bound 0.1 m); the odom frame's
    # origin is where the walk began (measured median 0.13-0.14 m off).
    by_stamp = {}
    for message in transforms:
        ((parent, child, x, y, yaw),) = ros2.transform_of(message)
        assert (parent, child) == ("map", "odom")
        by_stamp[ros2.time_ns_of(message.transforms[0].header.stamp)] = np.array([x, y, yaw])
    origins = []
    for time_ns, t, pose in walked:
        if (map_odom := by_stamp.get(time_ns + TOLERANCE_NS)) is None:
            continue  # none before the first odometry: REP-105's map -> odom needs its odom -> base_link
        fused = compose(map_odom, odom_pose(t))
        assert np.hypot(*(fused[:2] - pose[:2])) < 0.1 and angle(fused[2] - pose[2]) < 0.05, (fused, pose)
        origins.append(map_odom)
    assert len(origins) >= len(walked) - 3, (len(origins), len(walked))
    drift = np.linalg.norm(np.array(origins)[:, :2] - START[:2], axis=1)
    assert np.median(drift) < 0.45, np.median(drift)


def test_odometry_comes_from_the_topic_it_is_remapped_to():
    """``odom_topic="odometry/filtered"`` (robot_localization's output): that topic's Odometry comes
    in, the raw ``odom`` beside it does not, and the node's graph says so."""
    from robot_agent import Ros2Source
    from zenoh_procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE, odom_topic="odometry/filtered")
    robot = Robot(here)
    try:
        time.sleep(0.5)
        robot.put("odom", ros2.odometry(1, x=9.0, y=9.0, yaw=0.0, vx=0.5, vy=0.0, omega=0.0))
        robot.put("odometry/filtered", ros2.odometry(2, x=1.0, y=2.0, yaw=0.3, vx=0.1, vy=0.0, omega=0.0))
        events, deadline = [], time.monotonic() + 5
        while not events and time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.05)
        time.sleep(0.2)
        events += source.poll()
        assert [(e.kind, e.time_ns) for e in events] == [("odom", 2)], events
        np.testing.assert_allclose(source.link.odom_pose, (1.0, 2.0, 0.3), atol=1e-12)
        subscribed = {t["topic"] for t in agent_tokens(here) if t["kind"] == "MS"}
        assert f"{NAMESPACE}/odometry/filtered" in subscribed and f"{NAMESPACE}/odom" not in subscribed
    finally:
        source.close()
        robot.close()
        there.close()
        here.close()


def test_with_sim_time_stamps_follow_the_simulators_clock_in_and_out(small_floor):
    """``use_sim_time``: before any ``/clock`` the robot's messages are dropped and counted and
    ``/map`` waits; after it, a stamp of simulator time comes in on this machine's clock and the
    pose goes out stamped in simulator time, and so does the latched map."""
    from robot_agent import Ros2Source
    from zenoh_procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE, use_sim_time=True, occupancy=small_floor.occupancy)
    robot = Robot(here)
    poses, maps = [], []
    listener = ros2.Ros2Node(here, "listener")
    listener.subscribe(f"{NAMESPACE}/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped",
                       lambda message, attachment: poses.append(message))
    listener.subscribe("/map", "nav_msgs/msg/OccupancyGrid", lambda message, attachment: maps.append(message),
                       depth=1, transient_local=True)
    sim_s = 100.0
    try:
        time.sleep(0.5)
        robot.put("odom", ros2.odometry(int(99.5e9), x=0, y=0, yaw=0, vx=0.1, vy=0, omega=0))
        time.sleep(0.2)
        assert source.poll() == [] and source.stats.reasons == {"no /clock yet": 1}, source.stats
        assert maps == []  # the map waits for the simulator's time
        robot.put("/clock", ros2.clock(int(sim_s * 1e9)))
        wall_at_clock = time.time_ns()
        time.sleep(0.2)
        robot.put("odom", ros2.odometry(int((sim_s + 0.1) * 1e9), x=1.0, y=0, yaw=0, vx=0.1, vy=0, omega=0))
        events, deadline = [], time.monotonic() + 5
        while not events and time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.05)
        (odom,) = events
        assert abs(odom.time_ns - (wall_at_clock + 0.1e9)) < 0.3e9  # on this machine's clock
        source.link.publish_pose(time.time_ns(), (1.0, 2.0, 0.0), np.eye(3) * 0.01)
        assert wait_until(lambda: poses and maps)
        stamp = ros2.pose_of(poses[0])[0] / 1e9
        assert sim_s < stamp < sim_s + 2.0, stamp  # back in simulator time
        assert sim_s - 1.0 < ros2.occupancy_grid_of(maps[0])[0] / 1e9 < sim_s + 2.0
    finally:
        listener.close()
        source.close()
        robot.close()
        there.close()
        here.close()


def test_the_search_turns_the_robot_in_place_and_yields_to_another_driver():
    """``search_turn``: a pure turn goes out on ``<ns>/cmd_vel`` bounded to 0.5 rad/s, one stop when it
    ends, nothing for a command that drives (Nav2's job); once another node publishes on cmd_vel, a
    stop and then nothing more. Without ``search_turn`` the source has no base."""
    from robot_agent import Ros2Source
    from zenoh_procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE, search_turn=True)
    driven_by_nav2 = Ros2Source(there, "robot_8", namespace="/robot_8")
    assert source.has_base and not driven_by_nav2.has_base
    driven_by_nav2.close()
    heard = []
    base = ros2.Ros2Node(here, "base")
    base.subscribe(f"{NAMESPACE}/cmd_vel", "geometry_msgs/msg/Twist",
                   lambda message, attachment: heard.append((message.linear.x, message.angular.z)))
    teleop_node = ros2.Ros2Node(here, "teleop", namespace=NAMESPACE)
    teleop = teleop_node.publisher("cmd_vel", "geometry_msgs/msg/Twist")
    try:
        time.sleep(0.5)
        for twist in ((0.0, 0.0, 2.0), (0.0, 0.0, -0.3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.4, 0.0, 0.1)):
            source.command(0, np.array(twist))
        assert wait_until(lambda: len(heard) == 3)
        time.sleep(0.2)
        assert heard == [(0.0, 0.5), (0.0, -0.3), (0.0, 0.0)]  # bounded, then one stop; driving not sent
        teleop.publish(ros2.twist(vx=0.2))
        assert wait_until(lambda: len(heard) == 4)
        time.sleep(0.2)
        source.command(0, np.array([0.0, 0.0, 0.4]))  # the search would turn: it yields with a stop
        source.command(0, np.array([0.0, 0.0, 0.4]))
        assert wait_until(lambda: len(heard) == 5)
        time.sleep(0.3)
        assert heard[3:] == [(0.2, 0.0), (0.0, 0.0)] and source.link.yielded
    finally:
        teleop_node.close()
        base.close()
        source.close()
        there.close()
        here.close()


def wait_until(condition, seconds: float = 5.0) -> bool:
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return bool(condition())


def test_bad_ros2_inputs_are_dropped_and_counted(small_floor):
    """Junk on a topic, a frame before its CameraInfo, an unsupported camera, a frame of another aspect
    ratio, a hint in the wrong frame: each dropped with its reason; the good messages come through."""
    from robot_agent import Ros2Source
    from zenoh_procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE)
    robot = Robot(here)
    try:
        time.sleep(0.5)
        matrix = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        image = np.full((48, 64), 128, np.uint8)
        events = []

        def put(topic, message):  # one at a time: the image queue keeps the latest 4 between two polls
            if isinstance(message, bytes):
                robot.publishers[topic].put(message)
            else:
                robot.put(topic, message)
            time.sleep(0.05)
            events.extend(source.poll())
        put("camera/image_raw", ros2.image_mono8(1, "camera", image))  # no CameraInfo yet
        put("odom", b"not CDR at all")
        info = ros2.camera_info(2, "camera", 64, 48, matrix, np.zeros(5))
        info.distortion_model = "equidistant"
        put("camera/camera_info", info)
        put("camera/camera_info", ros2.camera_info(3, "camera", 64, 48, matrix, np.zeros(5)))
        put("camera/image_raw", ros2.image_mono8(4, "camera", np.zeros((48, 50), np.uint8)))  # 25:24, not 4:3
        put("initialpose", ros2.pose_with_covariance(5, frame_id="odom", x=1.0, y=2.0, yaw=0.0,
                                                     covariance_xy_yaw=np.eye(3)))
        put("camera/image_raw", ros2.image_mono8(6, "camera", image))
        put("odom", ros2.odometry(7, x=1.0, y=0.0, yaw=0.0, vx=0.1, vy=0.0, omega=0.0))
        put("initialpose", ros2.pose_with_covariance(8, x=1.0, y=2.0, yaw=0.5, covariance_xy_yaw=np.eye(3)))
        deadline = time.monotonic() + 5
        while len(events) < 4 and time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.05)
        assert [e.kind for e in events] == ["camera", "frame", "odom", "initial_pose"], events
        assert events[0].value.width == 64 and np.allclose(events[0].value.matrix, matrix)
        assert events[1].time_ns == 6 and events[1].value.shape == (48, 64) and events[2].time_ns == 7
        pose, covariance = events[3].value
        assert pose == (1.0, 2.0, 0.5) and covariance.shape == (3, 3)
        assert set(source.stats.reasons) == {"no camera_info yet", "malformed ros2 sample", "bad camera_info",
                                             "frame size", "initial pose in frame 'odom', not 'map'"}, source.stats
        assert source.stats.bad_messages == 5 and source.stats.frames == 1 and source.stats.odometry == 1
        # map -> odom will be composed with the latest Odometry's pose.
        assert source.link.odom_pose == (1.0, 0.0, 0.0)
    finally:
        source.close()
        robot.close()
        there.close()
        here.close()
    # The command line: a clear message, exit status 2, no traceback.
    for args, message in ((["--source", "zenoh", "--namespace", NAMESPACE], "--namespace is for --source ros2"),
                          (["--source", "ros2", "--namespace", "/robot-7"], "namespace")):
        run = subprocess.run(VGM + ["agent", "--map", str(small_floor.path), "--seconds", "1", "--connect",
                                    f"tcp/127.0.0.1:{free_port()}", *args],
                             capture_output=True, text=True, timeout=60, cwd=REPO)
        assert run.returncode == 2 and message in run.stderr and "Traceback" not in run.stderr, run.stderr


def test_a_managed_node_waits_for_its_lifecycle_manager_and_serves_amcls_services(small_floor):
    """``autostart=False`` (under Nav2's lifecycle manager): unconfigured, it takes nothing and
    publishes nothing, ``/map`` included; activated through ``change_state`` it does; AMCL's
    ``reinitialize_global_localization`` and ``request_nomotion_update`` become the agent's events;
    the hypotheses go out as a PoseArray; ``tf_broadcast`` set false stops ``map -> odom``;
    deactivated, it is silent again."""
    from robot_agent import Ros2Source
    from zenoh_procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE, occupancy=small_floor.occupancy, autostart=False)
    robot = Robot(here)
    heard = {"pose": [], "tf": [], "map": [], "cloud": []}
    manager = ros2.Ros2Node(here, "lifecycle_manager")
    for topic, type_name, what in ((f"{NAMESPACE}/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", "pose"),
                                   ("/tf", "tf2_msgs/msg/TFMessage", "tf"),
                                   (f"{NAMESPACE}/particlecloud", "geometry_msgs/msg/PoseArray", "cloud")):
        manager.subscribe(topic, type_name, lambda message, attachment, what=what: heard[what].append(message))
    manager.subscribe("/map", "nav_msgs/msg/OccupancyGrid", lambda message, attachment: heard["map"].append(message),
                      depth=1, transient_local=True)
    node = f"{NAMESPACE}/vgm_localization/"
    change_state = manager.client(node + "change_state", "lifecycle_msgs/srv/ChangeState")
    get_state = manager.client(node + "get_state", "lifecycle_msgs/srv/GetState")
    set_parameters = manager.client(node + "set_parameters", "rcl_interfaces/srv/SetParameters")
    services = {name: manager.client(f"{NAMESPACE}/{name}", "std_srvs/srv/Empty")
                for name in ("reinitialize_global_localization", "request_nomotion_update")}
    empty = ros2.new_message("std_srvs/srv/Empty_Request")

    def state():
        return get_state.call(ros2.new_message("lifecycle_msgs/srv/GetState_Request")).current_state.label

    def change(transition_id):
        transition = ros2.new_message("lifecycle_msgs/msg/Transition", id=transition_id)
        return change_state.call(ros2.new_message("lifecycle_msgs/srv/ChangeState_Request", transition=transition))

    def polled(seconds=0.5):
        events, deadline = [], time.monotonic() + seconds
        while time.monotonic() < deadline:
            events += source.poll()
            time.sleep(0.05)
        return events

    def publish_all():
        robot.put("odom", ros2.odometry(time.time_ns(), x=1.0, y=0.0, yaw=0.0, vx=0.1, vy=0.0, omega=0.0))
        source.publish_pose(time.time_ns(), (1.0, 2.0, 0.0), np.eye(3) * 0.01)
        source.publish_hypotheses(time.time_ns(), [(1.0, 2.0, 0.0), (5.0, 6.0, 1.0)])

    try:
        time.sleep(0.5)
        assert state() == "unconfigured"
        publish_all()
        for name in services:
            services[name].call(empty)
        assert polled() == [] and source.stats.bad_messages == 0  # inactive: nothing taken, nothing is bad
        source.publish_pose(time.time_ns(), (1.0, 2.0, 0.0), np.eye(3) * 0.01)
        time.sleep(0.3)
        assert heard == {"pose": [], "tf": [], "map": [], "cloud": []}
        assert change(1).success and change(3).success and state() == "active"
        assert wait_until(lambda: heard["map"])  # map_server's way: published on activation
        robot.put("odom", ros2.odometry(time.time_ns(), x=1.0, y=0.0, yaw=0.0, vx=0.1, vy=0.0, omega=0.0))
        assert [e.kind for e in polled()] == ["odom"]
        publish_all()
        assert wait_until(lambda: heard["pose"] and heard["tf"] and heard["cloud"])
        (cloud,) = heard["cloud"]
        assert cloud.header.frame_id == "map" and [(p.position.x, p.position.y) for p in cloud.poses] == [
            (1.0, 2.0), (5.0, 6.0)]
        services["reinitialize_global_localization"].call(empty)
        services["request_nomotion_update"].call(empty)
        assert [e.kind for e in polled() if e.kind != "odom"] == ["reinitialize", "request_fix"]
        parameter = ros2.new_message("rcl_interfaces/msg/Parameter", name="tf_broadcast", value=ros2.new_message(
            "rcl_interfaces/msg/ParameterValue", type=1, bool_value=False))
        (result,) = set_parameters.call(ros2.new_message("rcl_interfaces/srv/SetParameters_Request",
                                                         parameters=[parameter])).results
        assert result.successful
        before = {what: len(messages) for what, messages in heard.items()}
        source.publish_pose(time.time_ns(), (1.0, 2.0, 0.0), np.eye(3) * 0.01)
        assert wait_until(lambda: len(heard["pose"]) > before["pose"])
        time.sleep(0.3)
        assert len(heard["tf"]) == before["tf"]  # no map -> odom any more
        assert change(4).success and state() == "inactive"
        before = {what: len(messages) for what, messages in heard.items()}
        publish_all()
        time.sleep(0.5)
        assert {what: len(messages) for what, messages in heard.items()} == before and polled() == []
    finally:
        manager.close()
        source.close()
        robot.close()
        there.close()
        here.close()


def test_reinitialize_forgets_the_pose_and_logs_it(small_floor, tmp_path):
    """``reinitialize_global_localization`` reaches :meth:`RobotAgent.reinitialize`: the filter is
    dropped and the robot searches; the log says so and ``vgm play`` replays it. ``request_nomotion_update``:
    the next frame is looked at whatever the rate."""
    from fleet import logs
    from fleet.config import load_config
    from robot_agent import RobotAgent
    from robot_agent._live import map_reference_camera
    from robot_agent._play import replay

    path = tmp_path / "robot_7.mcap"
    writer = logs.LogWriter(path)
    config = load_config("test-small")
    agent = RobotAgent(config, small_floor, map_reference_camera(small_floor), lambda *a, **k: None,
                       robot_id="robot_7", initial_pose=START, log_writer=writer)
    agent.set_epoch(time.time_ns())
    agent.on_odometry(0.5, np.array([0.2, 0.0, 0.0]))
    assert not agent.searching
    agent.reinitialize(1.0)
    assert agent.searching and agent.ekf is None
    agent.last_frame_s = 0.9
    agent.request_fix()
    assert agent.last_frame_s == -math.inf
    agent.on_odometry(1.5, np.array([0.2, 0.0, 0.0]))
    writer.close()
    events = [message["event"] for topic, _, _, message in logs.read_log(path, topics=["/vgm/filter"])]
    assert events == ["start", "dropped"]
    result = replay(config, path)
    assert result["departure"] is None and not result["refused"], result


def quaternion_rpy(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def static_tf(parent, child, xyz, rpy):
    message = ros2.transform(T, parent=parent, child=child, x=0.0, y=0.0, yaw=0.0)
    stamped = message.transforms[0]
    stamped.transform.translation.x, stamped.transform.translation.y, stamped.transform.translation.z = xyz
    q = stamped.transform.rotation
    q.x, q.y, q.z, q.w = quaternion_rpy(*rpy)
    return message


T = 1_700_000_000_000_000_000


def test_the_cameras_mount_comes_from_tf_static_and_a_height_off_the_maps_is_reported():
    """robot_state_publisher's latched ``/tf_static``, sent before the agent starts: the chain
    base_footprint -> base_link -> camera_link (turned 90 deg left, pitched 10 deg down) ->
    camera_optical_frame (REP-103's optical rotation) gives the camera its yaw and pitch on the
    base; its height (1.0 m) off the map's (0.5 m) is reported once. Without the chain: level, ahead."""
    from robot_agent import Ros2Source
    from robot_agent._ros2 import camera_mount
    from zenoh_procs import free_port

    optical = (-math.pi / 2, 0.0, -math.pi / 2)
    chain = [("base_footprint", "base_link", (0.0, 0.0, 0.1), (0.0, 0.0, 0.0)),
             ("base_link", "camera_link", (0.2, 0.0, 0.9), (0.0, math.radians(10), math.pi / 2)),
             ("camera_link", "camera_optical_frame", (0.0, 0.0, 0.0), optical)]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    robot_state_publisher = ros2.Ros2Node(here, "robot_state_publisher", namespace=NAMESPACE)
    latched = robot_state_publisher.publisher("/tf_static", "tf2_msgs/msg/TFMessage", depth=1, transient_local=True)
    everything = ros2.transform(T, x=0.0, y=0.0, yaw=0.0)
    everything.transforms = [static_tf(*link).transforms[0] for link in chain]
    latched.publish(everything)
    time.sleep(0.3)
    source = Ros2Source(there, "robot_7", namespace=NAMESPACE, mount_height_m=0.5)
    robot = Robot(here)
    matrix = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    try:
        time.sleep(0.5)
        for frame_id in ("camera_optical_frame", "camera_optical_frame", "elsewhere"):
            before = source.link.camera
            robot.put("camera/camera_info", ros2.camera_info(time.time_ns(), frame_id, 64, 48, matrix, np.zeros(5)))
            # The same camera again keeps its Camera; another mount makes a new one.
            changed = wait_until(lambda: source.poll() == [] and source.link.camera is not before, 2.0)
            assert changed == (frame_id != "camera_optical_frame" or before is None)
            camera = source.link.camera
            if frame_id == "elsewhere":
                assert (camera.yaw_offset_rad, camera.pitch_rad) == (0.0, 0.0)
            else:
                assert camera.yaw_offset_rad == pytest.approx(math.pi / 2, abs=1e-9)
                assert camera.pitch_rad == pytest.approx(math.radians(-10), abs=1e-9)
        assert source.stats.reasons == {"camera mount": 1}, source.stats.reasons  # once, the numbers logged
    finally:
        source.close()
        robot.close()
        robot_state_publisher.close()
        there.close()
        here.close()
    transforms = {child: (parent, np.array(xyz), np.array(quaternion_rpy(*rpy))) for parent, child, xyz, rpy in chain}
    base, yaw, pitch, height = camera_mount(transforms, "camera_optical_frame")
    assert (base, round(math.degrees(yaw), 9), round(math.degrees(pitch), 9)) == ("base_footprint", 90.0, -10.0)
    assert height == pytest.approx(1.0)
    del transforms["base_link"]  # the chain ends at base_link: its height above the floor is not known
    assert camera_mount(transforms, "camera_optical_frame")[0] == "base_link"
    transforms["camera_link"] = ("camera_optical_frame", *transforms["camera_link"][1:])  # a loop
    assert camera_mount(transforms, "camera_optical_frame") is None


def test_the_camera_a_robot_reports_is_the_one_its_edges_and_requests_use(small_floor):
    """CameraInfo and ``/tf_static`` come as a ``camera`` event: from the next frame on the agent's
    edges are projected with that camera and its requests carry its mount (before, only the
    requests' calibration changed and the edges kept the map's camera)."""
    from dataclasses import replace

    from fleet.config import load_config
    from robot_agent import RobotAgent
    from robot_agent._live import _deliver, map_reference_camera
    from robot_agent._sources import Event, Source
    from sim_fleet import map_camera

    sent = []
    agent = RobotAgent(load_config("test-small"), small_floor, map_reference_camera(small_floor),
                       lambda request, on_reply: sent.append(request), robot_id="robot_7", initial_pose=START)
    _, sim = map_camera(small_floor)
    frame = sim.render(START[None], seed=1)[0]
    reported = replace(agent.camera, yaw_offset_rad=0.5, pitch_rad=-0.1)
    _deliver(agent, Source("robot_7"), Event("camera", time.time_ns(), reported), 0.0, time.time_ns())
    assert agent.cameras == [reported] and agent.camera is reported
    agent.on_frame(1.0, frame)
    (request,) = sent
    assert request.query.yaw_offset_rad == 0.5
    rig = RobotAgent(load_config("test-small"), small_floor, [reported, reported], lambda *a: None, robot_id="rig")
    with pytest.raises(ValueError, match="a rig of 2 cameras"):
        rig.set_camera(reported)
