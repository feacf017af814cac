"""``RobotAgent``: one robot's loop, driven by whoever owns the clock (a simulator, a real robot, a log).

Odometry (50 Hz) steps and corrects the EKF. A frame, once a second, becomes an
edge query and a request narrowed by Eq. 20 around the fused pose. A robot
without a pose (at start, or lost) searches instead (:mod:`._hypotheses`): a
global request gives it the top places, each frame tests each of them with a
narrowed request while it turns and moves a little, and once one place holds
the belief the filter starts there. Replies arrive on Zenoh's threads and wait
in a queue; the owner's next call applies them at their capture time. The
control step plans with A* and DWA and scales the speed by the uncertainty (the
exploratory motion while searching). Everything goes to the MCAP log.

Time is the owner's clock in seconds since its run began (``epoch_ns``, Unix ns); capture
times go on the wire in ns of that clock, and log times are Unix ns (:func:`fleet.logs.log_time_ns`).

The log holds everything that changes the EKF, in the order it happened: odometry, the replies
as they were applied, and ``/vgm/filter`` events (the filter's starts with their pose and spread,
predictions without odometry, frames too bare to ask about), with the run's configuration in the
log's metadata, so ``vgm play`` (:mod:`._play`) runs the same filter to the same poses.

With ``ros2_namespace`` the log also carries ROS 2 channels (CDR, ``ros2msg`` schemas) in that
namespace: ``amcl_pose`` beside each fused pose and ``camera/image_raw/compressed`` beside each
logged frame, at the same log times, so Foxglove shows them and ``vgm ros2-bag`` copies them to a
bag for ``ros2 bag`` and rosbags (which refuse a file that mixes JSON and CDR channels).
"""

from __future__ import annotations

import base64
import logging
import math
import queue
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from fleet import logs, wire
from fleet.config import Config, EkfConfig
from fleet.mapdb import MapDatabase

from ._ekf import DelayedEkf, allowed_speed
from ._hypotheses import Exploration, Places
from ._navigation import DwaPlanner, Limits, NoPath, astar
from ._query import Camera, TooFewEdges, edge_query

log = logging.getLogger(__name__)

INITIAL_POSE_STD = (0.2, 0.2, 0.1)  # m, m, rad: the spread of a known start
NARROWED_DEADLINE_S = 2.0  # a request's deadline on the wall clock (the service answers deadline_exceeded)
GLOBAL_DEADLINE_S = 8.0
ROS2_POSE_TOPIC, ROS2_POSE_TYPE = "amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped"  # as the ros2 source's
ROS2_IMAGE_TOPIC, ROS2_IMAGE_TYPE = "camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"


@dataclass
class AgentStats:
    requests: int = 0
    global_requests: int = 0  # of the requests, those without a search window (no pose, or lost)
    replies: dict[str, int] = field(default_factory=dict)
    skipped_frames: int = 0
    fixes_accepted: int = 0
    fixes_rejected: int = 0
    commits: list[dict] = field(default_factory=list)  # each time a search settled on a place: when, where, why


def take_fix(ekf: DelayedEkf, config: EkfConfig, *, pose, p_right: float | None, capture_time_ns: int,
             covariance=None) -> bool:
    """An ``ok`` reply's pose as a fix of ``ekf``; True if the filter took it.

    Refused before the filter sees it when the matcher gives no ``p_right`` (it cannot be judged)
    or one below ``ekf.min_p_right`` (counted by :meth:`DelayedEkf.refuse_fix`); else the filter's
    gate decides. The agent and ``vgm play`` both take fixes through here, so they agree.
    """
    if p_right is None:
        return False
    if p_right < config.min_p_right:
        ekf.refuse_fix()  # unsure: no fix this time (a long run of them lets the covariance grow)
        return False
    return ekf.update_pose(pose, capture_time_ns / 1e9, covariance=covariance)


def ros2_log_topics(namespace: str) -> tuple[str, str]:
    """The fully qualified pose and image topics of a log's ROS 2 channels in ``namespace``.

    Raises:
        ValueError: ``namespace`` is not a ROS 2 namespace.
    """
    from fleet import ros2

    return ros2.qualify(namespace, ROS2_POSE_TOPIC), ros2.qualify(namespace, ROS2_IMAGE_TOPIC)


class RobotAgent:
    """One robot.

    Args:
        config: the full configuration (camera, query, ekf).
        db: the map it localizes on (cylinder, occupancy for navigation).
        camera: its calibrated camera.
        send: ``send(request, on_reply)``: sends a request and calls ``on_reply(reply)`` once
            (from any thread); e.g. :meth:`fleet.client.LocalizationClient.localize_async`.
        robot_id: its name on the wire.
        initial_pose: a known start ``(x, y, yaw)``; without one, a global request finds it.
        log_writer: an MCAP log to write to, or None; the agent writes its metadata record first.
        time_s: the owner's time now.
        epoch_ns: the Unix ns of the owner's time 0 (log times are counted from it); default: now
            minus ``time_s``.
        ros2_namespace: with a log, also write its ROS 2 channels in this namespace (``/robot_7``):
            ``<ns>/amcl_pose`` and ``<ns>/camera/image_raw/compressed`` (see the module doc); None: none.

    Raises:
        ValueError: ``ros2_namespace`` is not a ROS 2 namespace.
    """

    def __init__(self, config: Config, db: MapDatabase, camera: Camera, send, *, robot_id: str,
                 initial_pose=None, log_writer: logs.LogWriter | None = None, time_s: float = 0.0,
                 epoch_ns: int | None = None, ros2_namespace: str | None = None):
        self.config, self.db, self.camera, self.send = config, db, camera, send
        self.robot_id = robot_id
        self.log = log_writer
        # (pose topic, image topic) of the log's ROS 2 channels, or None; fleet.ros2 (rosbags) loads only then.
        self.ros2_topics = None if ros2_namespace is None else ros2_log_topics(ros2_namespace)
        self.epoch_ns = time.time_ns() - int(round(time_s * 1e9)) if epoch_ns is None else int(epoch_ns)
        self.initial_pose = None if initial_pose is None else tuple(float(v) for v in initial_pose)
        self._logging = False  # the metadata and the first filter start wait for the first message (set_epoch)
        self._pending: list[tuple[str, float, dict]] = []
        self.ekf: DelayedEkf | None = None
        if initial_pose is not None:
            self._start_filter(initial_pose, time_s, INITIAL_POSE_STD)
        self.replies: queue.Queue = queue.Queue()  # (what the request was for, its reply)
        self.waiting: dict[int, tuple] = {}  # seq -> ("track",) | ("global",) | ("place", place id), unanswered
        self.global_wait_s = 1.0 / config.ekf.request_hz  # grows while global searches give no place
        self.last_global_s = -math.inf
        self.places: Places | None = None  # while searching: the hypotheses
        self.exploration: Exploration | None = None
        self.search_started_s: float | None = None
        self._keep_estimate = False  # lost: its estimate joins the places of its first global answer
        self.last_odometry_s: float | None = None
        self.seq = 0
        self.last_request_s = -math.inf
        self.stats = AgentStats()
        self.limits = Limits()
        self.planner = DwaPlanner(db.occupancy, self.limits)
        self.route: np.ndarray | None = None
        self._no_path = ""  # the last route that could not be planned, said once
        self.goals: list[tuple[float, float]] = []
        self.velocity = np.zeros(3)

    @property
    def searching(self) -> bool:
        """No pose to trust (none yet, or lost): it searches by hypotheses."""
        return self.ekf is None or self.ekf.lost

    @property
    def in_flight(self) -> bool:
        return bool(self.waiting)

    def set_epoch(self, epoch_ns: int) -> None:
        """The Unix ns of the owner's time 0, when the owner's run begins after the agent was made
        (:func:`._live.run_live`); only before the agent has logged anything."""
        if self._logging:
            raise ValueError(f"{self.robot_id}: the epoch can only be set before the agent logs anything")
        self.epoch_ns = int(epoch_ns)

    def _log_time(self, time_s: float) -> int:
        return logs.log_time_ns(self.epoch_ns, time_s)

    def _write(self, topic: str, t_ns: int, message: dict) -> None:
        """One message to the log; the first is preceded by the run's metadata and what happened
        before it (the filter's first start, with the epoch now known)."""
        if not self._logging:
            self._logging = True
            self.log.add_metadata(logs.RUN_METADATA, logs.run_metadata(
                robot_id=self.robot_id, map_id=self.db.map_id, config=self.config, start_time_ns=self.epoch_ns,
                initial_pose=self.initial_pose))
            for event, time_s, fields in self._pending:
                self._filter_event(event, time_s, **fields)
            self._pending = []
        self.log.write(topic, t_ns, message)

    def restart_at(self, time_s: float, pose, std) -> None:
        """The filter starts again at ``pose`` with spread ``std`` (x, y, yaw: m, m, rad), and a search
        in progress ends: an operator's hint (ROS 2's ``/initialpose``). Logged as a filter start, so
        ``vgm play`` restarts there too; fixes that follow confirm it or, if the hint was wrong, are
        refused until the robot is lost and searches again."""
        self._start_filter(pose, time_s, std)
        self.places = self.exploration = None
        self.search_started_s = None
        self._keep_estimate = False
        self.route = None

    def _start_filter(self, pose, time_s: float, std) -> None:
        """A fresh EKF at ``pose`` (a known start, or where a search committed), logged for replay."""
        pose = tuple(float(v) for v in pose)
        std = tuple(float(v) for v in std)
        self.ekf = DelayedEkf(self.config.ekf, pose, time_s=time_s, pose_std=std)
        self._filter_event("start", time_s, pose=list(pose), std=list(std))

    def _filter_event(self, event: str, time_s: float, **fields) -> None:
        if not self.log:
            return
        if not self._logging:  # made before its owner's run began: logged once the epoch is known
            self._pending.append((event, time_s, fields))
            return
        t = self._log_time(time_s)
        # t_s exactly (JSON floats round-trip): the filter's clock must not move by a rounding.
        self._write("/vgm/filter", t, {"timestamp": logs.stamp(t), "event": event, "t_s": float(time_s), **fields})

    def predict_to(self, time_s: float) -> None:
        """Steps the EKF to ``time_s`` without odometry (prediction alone: a source whose odometry
        stopped); logged, so a replay steps it too."""
        if self.ekf is None:
            return
        self.ekf.advance_to(time_s)
        self._filter_event("advance", time_s)

    # --- inputs ----------------------------------------------------------------------------------

    def on_odometry(self, time_s: float, twist) -> None:
        """Body velocity measured at ``time_s``; also applies the replies that came in."""
        self._apply_replies(time_s)
        dt = 0.0 if self.last_odometry_s is None else time_s - self.last_odometry_s
        self.last_odometry_s = time_s
        if self.searching and self.places is not None:
            self.places.predict(twist, dt)
            self.exploration.moved(twist, dt)
        if self.ekf is None:
            return
        self.ekf.advance_to(time_s)
        self.ekf.update_twist(twist)
        if self.log:
            t = self._log_time(time_s)
            self._write("/odom", t, {"timestamp": logs.stamp(t), "vx": float(twist[0]), "vy": float(twist[1]),
                                     "omega": float(twist[2])})

    def on_frame(self, time_s: float, frame: np.ndarray) -> None:
        """A camera frame captured at ``time_s``: requests if they are due and none is in flight."""
        if self.in_flight or time_s - self.last_request_s < 1.0 / self.config.ekf.request_hz - 1e-9:
            return
        if self.searching and self.places is None:
            self._start_search(time_s)
        q = self.config.query
        try:
            query = edge_query(frame, self.camera, self.db.cylinder, canny_low=q.canny_low, canny_high=q.canny_high,
                               min_edge_fraction=q.min_edge_fraction)
        except TooFewEdges:
            self.stats.skipped_frames += 1
            if not self.searching:
                self.ekf.saw_nothing()
                self._filter_event("saw_nothing", time_s)
            self.last_request_s = time_s  # try again in a second, as the paper does
            return
        self.last_request_s = time_s
        t_ns = int(time_s * 1e9)
        if self.log:
            jpeg = cv2.imencode(".jpg", frame)[1].tobytes()
            t = self.epoch_ns + t_ns
            self._write("/camera/image", t, {"timestamp": logs.stamp(t), "frame_id": "camera",
                                                 "data": base64.b64encode(jpeg).decode(), "format": "jpeg"})
            if self.ros2_topics:
                from fleet import ros2

                self.log.write_ros2(self.ros2_topics[1], ROS2_IMAGE_TYPE, t, ros2.compressed_image(t, "camera", jpeg))
        if not self.searching:
            self._request(query, t_ns, self.ekf.search_window(), ("track",))
        elif self.places.needs_global(time_s):
            if time_s - self.last_global_s >= self.global_wait_s - 1e-9:
                self.last_global_s = time_s
                self.places.frame_sent(self.seq)
                self._request(query, t_ns, None, ("global",), top_k=self.config.relocalize.top_k)
            elif self.places.places:
                self._test_places(query, t_ns)
        else:
            self._test_places(query, t_ns)

    def _test_places(self, query, t_ns: int) -> None:
        for place, window in self.places.windows():
            self.places.sent(place, self.seq)
            self._request(query, t_ns, window, ("place", place.id))

    def _request(self, query, t_ns: int, window, purpose: tuple, *, top_k: int = 5) -> None:
        c = self.camera
        request = wire.LocalizeRequest(
            robot_id=self.robot_id, map_id=self.db.map_id, seq=self.seq, capture_time_ns=t_ns, query=query,
            camera={"width": c.width, "height": c.height, "fx": float(c.matrix[0, 0]), "fy": float(c.matrix[1, 1]),
                    "cx": float(c.matrix[0, 2]), "cy": float(c.matrix[1, 2]),
                    "distortion": [float(v) for v in c.distortion]},
            window=window, top_k=top_k,
            # A global search reads every template: seconds on a CPU worker, not the narrowed ~10 ms.
            deadline_ns=time.time_ns() + int((NARROWED_DEADLINE_S if window is not None else GLOBAL_DEADLINE_S) * 1e9))
        self.waiting[request.seq] = purpose
        self.seq += 1
        self.stats.requests += 1
        self.stats.global_requests += window is None
        if self.log:
            header = {"seq": request.seq, "map_id": request.map_id, "capture_time_ns": t_ns, "purpose": purpose[0],
                      "window": None if window is None else vars(window), "edge_fraction": query.edge_fraction,
                      "yaw_offset_rad": query.yaw_offset_rad}
            t = self.epoch_ns + t_ns
            self._write("/vgm/request", t, {"timestamp": logs.stamp(t), "header": header,
                                                "rows": logs.array_b64(query.rows),
                                                "offsets": logs.array_b64(query.offsets),
                                                **({} if query.orientation is None else
                                                   {"orientation": logs.array_b64(query.orientation)})})
        self.send(request, lambda reply, seq=request.seq: self.replies.put((seq, reply)))

    def set_goals(self, goals: list[tuple[float, float]]) -> None:
        self.goals = list(goals)
        self.route = None

    # --- outputs ---------------------------------------------------------------------------------

    def control(self, time_s: float) -> np.ndarray:
        """The body velocity to command now (zeros while the robot has no trustworthy pose)."""
        self._apply_replies(time_s)
        if self.searching:
            # Standing still it would see the same view, often one that cannot tell the places
            # apart, forever: it turns in place and moves a little where every place says it is free.
            self.velocity = self.exploration.command(self.places) if self.places is not None else np.zeros(3)
            return self.velocity
        if not self.goals:
            self.velocity = self.planner.brake(self.velocity)
            return self.velocity
        pose = self.ekf.pose
        if np.linalg.norm(pose[:2] - np.asarray(self.goals[0])) < 0.3:
            self.goals.pop(0)
            self.route = None
            if not self.goals:
                self.velocity = self.planner.brake(self.velocity)
                return self.velocity
        if self.route is None:
            try:
                self.route = astar(self.db.occupancy, pose[:2], self.goals[0])
            except NoPath as error:
                if str(error) != self._no_path:  # once, not at every control step
                    log.warning("%s: %s", self.robot_id, error)
                self._no_path = str(error)
                self.velocity = self.planner.brake(self.velocity)
                return self.velocity
            if self.log:
                t = self._log_time(time_s)
                self._write("/nav/goal", t, logs.pose_in_frame(t, *self.goals[0], 0.0))
        speed = allowed_speed(self.ekf, self.limits.max_speed)
        self.velocity = self.planner.command(pose, self.velocity, self.route, speed_limit=speed)
        return self.velocity

    def log_pose(self, time_s: float, truth=None) -> None:
        if self.log is None or self.ekf is None:
            return
        t = self._log_time(time_s)
        x, y, yaw = self.ekf.pose
        d = self.ekf.diagnostics
        self._write("/robot/pose", t, logs.pose_in_frame(t, x, y, yaw))
        self._write("/tf", t, logs.frame_transform(t, x, y, yaw))
        self._write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": float(x), "y": float(y),
                                           "yaw": float(yaw), "covariance": self.ekf.pose_covariance.ravel().tolist(),
                                           "accepted": d.accepted,
                                           "rejected": d.rejected_gate + d.rejected_too_old + d.rejected_unsure,
                                           "lost": bool(self.ekf.lost)})
        if self.ros2_topics:
            from fleet import ros2

            self.log.write_ros2(self.ros2_topics[0], ROS2_POSE_TYPE, t, ros2.pose_with_covariance(
                t, frame_id="map", x=x, y=y, yaw=yaw, covariance_xy_yaw=self.ekf.pose_covariance))
        if truth is not None:  # the simulator's truth has no ROS 2 counterpart: JSON only
            self._write("/truth/pose", t, logs.pose_in_frame(t, *truth))

    # --- replies ---------------------------------------------------------------------------------

    def _apply_replies(self, now_s: float) -> None:
        while True:
            try:
                seq, reply = self.replies.get_nowait()
            except queue.Empty:
                return
            purpose = self.waiting.pop(seq, ("track",))
            self.stats.replies[reply.status] = self.stats.replies.get(reply.status, 0) + 1
            if self.log:
                t = self._log_time(now_s)  # when it was applied; the header keeps the capture time
                header = {"status": reply.status, "reason": reply.reason, "seq": reply.seq, "pose": reply.pose,
                          "score": reply.score, "ambiguity": reply.ambiguity, "p_right": reply.p_right,
                          "worker_id": reply.worker_id,
                          "capture_time_ns": reply.capture_time_ns,
                          "covariance": None if reply.covariance is None else np.ravel(reply.covariance).tolist(),
                          "timings_ms": reply.timings_ms}
                self._write("/vgm/reply", t, {"timestamp": logs.stamp(t), "header": header})
            if purpose[0] == "track":
                if not self.searching:
                    self.apply_reply(reply)
            elif self.places is None:
                continue  # a search that ended meanwhile
            elif purpose[0] == "global":
                self._seed(reply, seq, now_s)
            else:
                self.places.judge(purpose[1], seq, reply.status, reply.pose, reply.p_right, reply.covariance)
                if not any(p[0] == "place" for p in self.waiting.values()):
                    self._end_frame(now_s)

    # --- searching by hypotheses -----------------------------------------------------------------

    def _start_search(self, time_s: float) -> None:
        self.places = Places(self.config.relocalize, self.config.ekf, self.db.occupancy)
        self.exploration = Exploration(self.config.relocalize)
        self.search_started_s = time_s
        self.global_wait_s = 1.0 / self.config.ekf.request_hz
        # Lost: its own estimate is often still near; it joins the global search's places.
        self._keep_estimate = self.ekf is not None
        log.info("%s: searching for its place (%s)", self.robot_id, "lost" if self.ekf is not None else "no pose")

    def _seed(self, reply: wire.LocalizeReply, seq: int, now_s: float) -> None:
        hypotheses = reply.hypotheses if reply.status == "ok" else ()
        # The lost filter went on with the odometry: its pose is now's, as the places are.
        keep = (self.ekf.pose.copy(), self.ekf.pose_covariance.copy()) if self._keep_estimate else None
        added = self.places.seed(hypotheses, now_s, seq=seq, keep=keep)
        self._keep_estimate = False
        # An answer with no new place: the robot turns, so the next view differs, but wait longer
        # each time (ekf.lost_retry_max_s) not to fill the workers with global searches (seconds
        # each on a CPU) that starve the others' tracking. No answer (an error, a deadline) is no
        # reason to wait longer.
        if reply.status == "ok" and not added:
            self.global_wait_s = min(2.0 * self.global_wait_s, self.config.ekf.lost_retry_max_s)
        else:
            self.global_wait_s = 1.0 / self.config.ekf.request_hz
        self._log_places(now_s)

    def _end_frame(self, now_s: float) -> None:
        place = self.places.end_frame()
        self._log_places(now_s)
        if place is None:
            return
        ranked = self.places.shares()
        why = {"t_s": round(now_s, 3), "x": float(place.pose[0]), "y": float(place.pose[1]),
               "yaw": float(place.pose[2]), "share": round(self.places.share_near(place), 4),
               "frames": self.places.streak,
               "tests": place.tests, "fixes": place.fixes, "places_left": len(ranked),
               "died": self.places.deaths, "none": round(self.places.none_weight, 4),
               "searched_s": round(now_s - self.search_started_s, 3),
               "runner_up": None if len(ranked) < 2 else {"x": float(ranked[1][0].pose[0]),
                                                          "y": float(ranked[1][0].pose[1]),
                                                          "share": round(ranked[1][1], 4)}}
        std = np.sqrt(np.maximum(np.diag(place.covariance), [0.05**2, 0.05**2, 0.02**2]))
        self._start_filter(place.pose, now_s, std)
        self.places = self.exploration = None
        self.route = None
        self.stats.commits.append(why)
        log.info("%s: committed to (%.2f, %.2f, %.2f) after %.1f s: share %.3f for %d frames, %d tests, "
                 "%d places left", self.robot_id, why["x"], why["y"], why["yaw"], why["searched_s"], why["share"],
                 why["frames"], why["tests"], why["places_left"])
        if self.log:
            t = self._log_time(now_s)
            self._write("/vgm/commit", t, {"timestamp": logs.stamp(t), **why})

    def _log_places(self, now_s: float) -> None:
        if self.log and self.places is not None:
            t = self._log_time(now_s)
            self._write("/vgm/hypotheses", t, {"timestamp": logs.stamp(t), "none": self.places.none_weight,
                                                   "places": self.places.summary()})

    def apply_reply(self, reply: wire.LocalizeReply) -> bool:
        """A tracking reply as a fix; True if it was taken. (A searching robot judges its places instead.)"""
        if reply.status != "ok" or reply.pose is None or self.searching:
            return False
        # The wire format allows an ok reply without p_right (a matcher without a confidence model):
        # take_fix refuses it, as it refuses an unsure one.
        accepted = take_fix(self.ekf, self.config.ekf, pose=reply.pose, p_right=reply.p_right,
                            capture_time_ns=reply.capture_time_ns, covariance=reply.covariance)
        if accepted:
            self.stats.fixes_accepted += 1
        else:
            self.stats.fixes_rejected += 1
        return accepted

    # --- summary ---------------------------------------------------------------------------------

    def summary(self, *, xy_errors_m=None) -> dict:
        """The numbers every driver reports of this robot's run: requests, replies by status, fixes
        taken and refused (by reason), search commits, the final pose and whether it is lost, goals
        left; with ``xy_errors_m`` (the fused pose's x-y errors against the truth, where the driver
        knows it) also their median and max (NaN when there are none)."""
        ekf, stats = self.ekf, self.stats
        summary = {
            "robot_id": self.robot_id, "requests": stats.requests, "global_requests": stats.global_requests,
            "replies": dict(stats.replies), "skipped_frames": stats.skipped_frames,
            "fixes_accepted": stats.fixes_accepted, "fixes_rejected": stats.fixes_rejected,
            "rejected_by": None if ekf is None else ekf.diagnostics.rejections(),
            "ellipse_warnings": 0 if ekf is None else ekf.diagnostics.ellipse_warnings,
            "commits": list(stats.commits),
            "final_pose": None if ekf is None else [float(v) for v in ekf.pose],
            "lost": None if ekf is None else bool(ekf.lost), "goals_left": len(self.goals)}
        if xy_errors_m is not None:
            e = np.asarray(xy_errors_m, float) if len(xy_errors_m) else np.array([math.nan])
            summary.update(median_xy_error_m=float(np.median(e)), max_xy_error_m=float(np.max(e)))
        return summary
