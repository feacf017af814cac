"""Agents in one process on the wall clock: :func:`run_live` runs :class:`RobotAgent` s with their
sources (:mod:`._sources`) in one thread, and :func:`run_agents` is ``vgm agent --source
zenoh|camera|ros2``: the agents of several robots on one Zenoh session. A robot may have a rig of
cameras (:func:`rig_of`: several ``camera.toml`` files, or the map's camera at ``--cameras`` mounts):
its source then gives one frame per camera each moment, and its agent one query of them all.

Time: :func:`run_live` hands each agent seconds since the run's epoch (and tells it the epoch,
for its log's Unix times), so requests carry capture times on one clock with the odometry. An
event stamped outside a window of this host's clock (:func:`._ranges.stamp_refusal`: a second
ahead, ten behind) is refused and counted in its source's ``bad_reasons``.

No robot's message may end the loop: all the robots of a process share it. Whatever a source's
poll, an agent's handling of one event or one robot's control step raises is counted (the
source's ``bad_reasons``, the agent's ``refused``) and logged with its traceback once per reason,
and the loop goes on.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from fleet import net
from fleet.panorama import intrinsics

from ._query import Camera, check_mount_height, load_camera
from ._ranges import stamp_refusal
from ._ros2 import namespace_of, restart_at
from ._sources import Ros2Source, Source, VideoSource, ZenohSource

log = logging.getLogger(__name__)


# --- the loop ------------------------------------------------------------------------------------


def run_live(pairs, *, seconds: float, control_hz: float = 10.0, stop: threading.Event | None = None,
             odometry_timeout_s: float = 0.5, drain_s: float = 2.5, poll_s: float = 0.005) -> list[dict]:
    """Runs ``pairs`` of ``(RobotAgent, Source)`` on the wall clock for ``seconds`` (or until
    ``stop`` is set, or every source has finished); returns one summary per robot.

    Each source's odometry and frames go to its agent as they come (the agent requests a fix
    once a second); at ``control_hz`` each agent's command goes to its source's base, its pose
    to the log and to Zenoh. Where no odometry came for ``odometry_timeout_s`` the loop steps
    the EKF itself (prediction alone: the constant-velocity model between fixes). Events
    stamped before the run began (queued while it set up) are dropped; those stamped outside
    the window of this host's clock are refused and counted. A pose hint holds from when it is
    taken. When every source has finished, replies still in flight get ``drain_s`` to land. All
    agent calls happen on this thread, each robot's under its own guard (see the module's doc).
    """
    pairs = list(pairs)
    epoch_ns = time.time_ns()
    for agent, source in pairs:
        agent.set_epoch(epoch_ns)  # the agents' time 0 is the run's start: their logs' times are Unix ns from it
        source.start(epoch_ns)
    last_odometry = [-math.inf] * len(pairs)
    errors: list[list[float]] = [[] for _ in pairs]
    tracks: list[list[tuple[float, float, float, float]]] = [[] for _ in pairs]
    control_dt = 1.0 / control_hz
    next_control = 0.0
    ended_at = None
    while True:
        t = (time.time_ns() - epoch_ns) / 1e9
        if t >= seconds or (stop is not None and stop.is_set()):
            break
        if ended_at is None and all(source.finished for _, source in pairs):
            ended_at = t
        if ended_at is not None and (t - ended_at > drain_s or not any(a.in_flight for a, _ in pairs)):
            break
        for i, (agent, source) in enumerate(pairs):
            for event in _polled(source):
                try:
                    if _deliver(agent, source, event, t, epoch_ns):
                        last_odometry[i] = t
                except Exception as error:  # noqa: BLE001 (see the module's doc)
                    agent.refuse(f"{event.kind} event", error)
        if t >= next_control:
            next_control = max(next_control + control_dt, t)
            now_ns = epoch_ns + int(t * 1e9)
            for i, (agent, source) in enumerate(pairs):
                try:
                    pose = _control(agent, source, t, now_ns, odometry_late=t - last_odometry[i] > odometry_timeout_s)
                    if pose is None:
                        continue
                    truth = source.truth if abs(now_ns - source.truth_time_ns) < 0.5e9 else None
                    agent.log_pose(t, truth)
                except Exception as error:  # noqa: BLE001 (see the module's doc)
                    agent.refuse("control step", error)
                    continue
                tracks[i].append((t, *map(float, pose)))
                if truth is not None:
                    errors[i].append(math.hypot(*(pose[:2] - truth[:2])))
        time.sleep(poll_s)
    elapsed = (time.time_ns() - epoch_ns) / 1e9
    return [_summary(agent, source, err, np.array(track).reshape(-1, 4), elapsed)
            for (agent, source), err, track in zip(pairs, errors, tracks)]


def _polled(source: Source) -> list:
    """``source.poll()``; nothing (counted) where it raises: a bug, which must not end the other robots."""
    try:
        return source.poll()
    except Exception as error:  # noqa: BLE001
        source.bad(f"{source.kind} source's poll", error)
        return []


def _deliver(agent, source: Source, event, t: float, epoch_ns: int) -> bool:
    """Hands one ``event`` of ``source`` to ``agent`` at loop time ``t``; True if it was odometry taken."""
    if event.kind == "camera":  # a calibration that came with the frames (ROS 2 CameraInfo, /tf_static)
        agent.set_camera(event.value)
        return False
    if (reason := stamp_refusal(event.kind, event.time_ns, time.time_ns())) is not None:
        source.bad(reason)
        return False
    if event.kind == "initial_pose":  # a pose hint (ROS 2 initialpose) holds from now
        restart_at(agent, t, *event.value)
        return False
    if event.kind == "reinitialize":  # ROS 2 reinitialize_global_localization: search from now
        agent.reinitialize(t)
        return False
    if event.kind == "request_fix":  # ROS 2 request_nomotion_update: the next frame, whatever the rate
        agent.request_fix()
        return False
    if event.time_ns < epoch_ns:
        return False  # queued before the run began: not on the agent's time line
    at = (event.time_ns - epoch_ns) / 1e9
    if event.kind == "odom":
        agent.on_odometry(at, event.value)
        return True
    agent.on_frame(at, event.value)
    return False


def _control(agent, source: Source, t: float, now_ns: int, *, odometry_late: bool):
    """One robot's control step at ``t``: the filter predicted where odometry is late, the command to its
    base, its fused pose published; the (3,) pose, or None without a filter."""
    if agent.ekf is not None and odometry_late:
        agent.predict_to(t)  # fixes alone: the EKF's prediction carries the pose
    velocity = agent.control(t)  # also applies the replies that came in
    if source.has_base:
        source.command(now_ns, velocity)  # zeros while the robot has no pose
    if agent.places is not None and agent.places.places:  # searching: its hypotheses, for a view (ROS 2: a PoseArray)
        source.publish_hypotheses(now_ns, [place.pose for place in agent.places.places])
    if agent.ekf is None:
        return None
    agent.ekf.name = agent.robot_id
    pose = agent.ekf.pose
    source.publish_pose(now_ns, pose, agent.ekf.pose_covariance)
    return pose


def _summary(agent, source: Source, errors: list[float], track: np.ndarray, seconds: float) -> dict:
    s = source.stats
    return {
        **agent.summary(xy_errors_m=errors), "source": source.kind, "seconds": round(seconds, 3),
        "frames": s.frames, "odometry": s.odometry, "commands": s.commands, "bad_messages": s.bad_messages,
        "bad_reasons": dict(s.reasons), "dropped_frames": s.dropped_frames, "trajectory": track,
    }


# --- agents in one process -----------------------------------------------------------------------


def map_reference_camera(db) -> Camera:
    """The camera a map was built for (undistorted, level): the simulator's camera."""
    meta = db.meta["camera"]
    width, height = int(meta["width"]), int(meta["height"])
    return Camera(width, height, intrinsics(width, height, math.radians(float(meta["hfov_deg"]))), np.zeros(5))


def _listed(value) -> list:
    return [] if value is None else list(value) if isinstance(value, (list, tuple)) else [value]


def rig_of(db, camera_files, *, rig_yaws_deg=None) -> Camera | list[Camera]:
    """The robot's camera, or a rig's cameras (a list): from its ``camera.toml`` files (each checked
    against the map's mount height; several: a rig, each with its ``yaw_offset_deg``), else the map's
    camera, at each of ``rig_yaws_deg`` (degrees) where given."""
    from dataclasses import replace

    files = _listed(camera_files)
    if files and rig_yaws_deg is not None:
        raise ValueError("a rig is its camera.toml files (each with its yaw_offset_deg) or --cameras on the map's "
                         "camera, not both")
    cameras = []
    for path in files:
        camera, mount_height_m = load_camera(path)
        check_mount_height(mount_height_m, db, source=str(path))
        cameras.append(camera)
    if not files:
        camera = map_reference_camera(db)
        if rig_yaws_deg is None:
            return camera
        cameras = [replace(camera, yaw_offset_rad=math.radians(float(yaw))) for yaw in rig_yaws_deg]
    return cameras if len(cameras) > 1 or rig_yaws_deg is not None else cameras[0]


def run_agents(config, map_dir, *, source: str, robot_ids: list[str], starts=None, goals=(), seconds: float,
               connect, fleet: str = net.DEFAULT_FLEET, zenoh_config: str | None = None,
               log_paths=None, camera_file=None, video=None, zenoh_odometry: bool = False,
               stop: threading.Event | None = None, ros2: list[dict] | None = None,
               rig_yaws_deg: list[float] | None = None, ros2_connect=(), ros2_mode: str = "client") -> list[dict]:
    """``vgm agent --source zenoh|camera|ros2``: agents for ``robot_ids`` in this process, one Zenoh session.

    Args:
        source: ``zenoh`` (``vgm sim`` or a robot on the network), ``camera`` (``video``
            through :class:`VideoSource`, one robot; several videos: a rig, :class:`._rig.RigSource`)
            or ``ros2`` (:class:`Ros2Source`).
        starts: known start poses, one per robot, or None (each localizes globally first).
        goals: navigation goals every robot visits in order (not with a camera without odometry).
        camera_file: the camera.toml, or a list of them (a rig: one per ``video`` for ``camera``, or
            the rig the ``zenoh`` frames come from); required for ``camera``; for ``zenoh`` the map's
            camera by default.
        video: a device index, file or URL, or a list of them (a rig, in ``camera_file``'s order).
        rig_yaws_deg: ``zenoh``: the map's camera at these mount yaws (``vgm sim --cameras``'s rig).
        zenoh_odometry: with ``camera``: odometry from ``vgm/<fleet>/robot/<id>/odom``.
        ros2: per robot, a dict: with ``source="ros2"`` its :class:`._ros2.Ros2Link` options (default
            namespace ``/<robot id>``); with the other sources, ``{"namespace": ...}`` writes the log's
            ROS 2 channels in that namespace (``vgm agent --ros2-log``).
        ros2_connect, ros2_mode: ``ros2``: the robot's rmw_zenoh router; its topics then go through a
            session of their own in ``ros2_mode`` (``client`` by default: a peer would dial the
            addresses rmw_zenoh's nodes gossip, which listen on their host's localhost only), the
            fleet's through the fleet's. Empty: both through the fleet's session (one router).
    """
    from fleet import logs
    from fleet.client import LocalizationClient
    from fleet.mapdb import open_map

    from ._agent import RobotAgent

    if source not in ("zenoh", "camera", "ros2"):
        raise ValueError(f"unknown source {source!r}: zenoh, camera or ros2")
    if ros2 is not None and len(ros2) != len(robot_ids):
        raise ValueError(f"{len(ros2)} ROS 2 option sets for {len(robot_ids)} robots")
    files, videos = _listed(camera_file), _listed(video)
    if source == "camera" and (not files or not videos):
        raise ValueError("--source camera needs --camera CAMERA.toml and --video DEVICE|PATH|URL")
    if source == "camera" and len(files) != len(videos):
        raise ValueError(f"--source camera takes one --camera CAMERA.toml per --video, in order: got {len(files)} "
                         f"--camera and {len(videos)} --video")
    if source == "camera" and len(robot_ids) != 1:
        raise ValueError("--source camera drives one robot (one video, or one rig of them)")
    if rig_yaws_deg is not None and source != "zenoh":
        raise ValueError("--cameras N|YAW,... is for the simulated sources and zenoh; a camera rig's mounts are "
                         "its camera.toml files' yaw_offset_deg")
    if source == "ros2" and len(files) > 1:
        raise ValueError("--source ros2 has one camera (its CameraInfo): one --camera at most")
    if starts is not None and len(starts) != len(robot_ids):
        raise ValueError(f"{len(starts)} start poses for {len(robot_ids)} robots")
    if ros2_mode not in ("client", "peer"):
        raise ValueError(f"the ROS 2 session's mode is client or peer, got {ros2_mode!r}")
    if ros2_connect and source != "ros2":
        raise ValueError("--ros2-connect is for --source ros2")
    db = open_map(map_dir)
    camera = rig_of(db, files, rig_yaws_deg=rig_yaws_deg)
    client = LocalizationClient(robot_ids[0], fleet=fleet, connect=tuple(connect), zenoh_config=zenoh_config)
    pairs, writers, ros_session = [], [], None
    try:
        if ros2_connect:
            ros_session = net.open_session(mode=ros2_mode, connect=tuple(ros2_connect))
        for i, robot_id in enumerate(robot_ids):
            if source == "zenoh":
                src = ZenohSource(client.session, fleet, robot_id, camera)
            elif source == "ros2":  # the camera comes from CameraInfo; `camera` stands in until it does
                options = dict(ros2[i]) if ros2 else {}
                options["namespace"] = options.get("namespace") or namespace_of(robot_id)
                options.setdefault("occupancy", db.occupancy)  # /map, for Nav2
                options.setdefault("mount_height_m", float(db.meta["camera"]["mount_height_m"]))  # /tf_static's check
                src = Ros2Source(ros_session or client.session, robot_id, **options)
            elif len(videos) == 1:
                src = VideoSource(videos[0], camera, robot_id=robot_id, fleet=fleet,
                                  session=client.session if zenoh_odometry else None)
            else:
                from ._rig import RigSource

                src = RigSource(videos, camera, robot_id=robot_id, fleet=fleet,
                                session=client.session if zenoh_odometry else None)
            if goals and (not src.has_base or source == "ros2"):
                log.warning("%s: a camera without odometry has no base to drive: goals ignored", robot_id)
            writer = logs.LogWriter(log_paths[i]) if log_paths else None
            writers.append(writer)
            robot_client = LocalizationClient(robot_id, fleet=fleet, session=client.session,
                                              directory=client.directory)
            agent = RobotAgent(config, db, camera, robot_client.localize_async, robot_id=robot_id, log_writer=writer,
                               initial_pose=None if starts is None else starts[i],
                               ros2_namespace=ros2[i].get("namespace") if ros2 else None)
            agent.set_goals(list(goals) if src.has_base and source != "ros2" else [])  # ros2: Nav2 drives
            pairs.append((agent, src))
        summaries = run_live(pairs, seconds=seconds, stop=stop)
    finally:
        for _, src in pairs:
            src.close()
        time.sleep(0.1)  # replies still on Zenoh's threads land in queues nobody reads: harmless
        if ros_session is not None:
            ros_session.close()
        client.close()
        for writer in writers:
            if writer:
                writer.close()
    for summary, path in zip(summaries, log_paths or [None] * len(summaries)):
        summary["log"] = None if path is None else str(path)
    return summaries
