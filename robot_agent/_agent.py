"""``RobotAgent``: one robot's loop, driven by whoever owns the clock (a simulator, a real robot, a log).

Odometry (50 Hz) steps and corrects the EKF. A frame, once a second, becomes an
edge query and a request: narrowed by Eq. 20 around the fused pose, or global
while the robot has no pose or is lost. Replies arrive on Zenoh's threads and
wait in a queue; the owner's next call applies them as fixes at their capture
time. The control step plans with A* and DWA and scales the speed by the
uncertainty (zero while lost). Everything goes to the MCAP log.

Time is the owner's clock in seconds; capture times go on the wire in ns.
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
from fleet.config import Config
from fleet.mapdb import MapDatabase

from ._ekf import DelayedEkf, allowed_speed
from ._navigation import DwaPlanner, Limits, NoPath, astar
from ._query import Camera, TooFewEdges, edge_query

log = logging.getLogger(__name__)

NARROWED_DEADLINE_S = 2.0  # a request's deadline on the wall clock (the service answers deadline_exceeded)
GLOBAL_DEADLINE_S = 8.0


LOST_TURN_RAD_S = 0.3  # a lost robot turns in place this fast: a new view every second or so


@dataclass
class AgentStats:
    requests: int = 0
    global_requests: int = 0  # of the requests, those without a search window (no pose, or lost)
    replies: dict[str, int] = field(default_factory=dict)
    skipped_frames: int = 0
    fixes_accepted: int = 0
    fixes_rejected: int = 0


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
        log_writer: an MCAP log to write to, or None.
    """

    def __init__(self, config: Config, db: MapDatabase, camera: Camera, send, *, robot_id: str,
                 initial_pose=None, log_writer: logs.LogWriter | None = None, time_s: float = 0.0):
        self.config, self.db, self.camera, self.send = config, db, camera, send
        self.robot_id = robot_id
        self.log = log_writer
        self.ekf = None if initial_pose is None else DelayedEkf(config.ekf, initial_pose, time_s=time_s,
                                                                pose_std=(0.2, 0.2, 0.1))
        self.replies: queue.Queue = queue.Queue()
        self.in_flight = False
        self.in_flight_global = False
        self.global_wait_s = 1.0 / config.ekf.request_hz  # grows while global searches fail (lost_retry_max_s)
        self.seq = 0
        self.last_request_s = -math.inf
        self.stats = AgentStats()
        self.limits = Limits()
        self.planner = DwaPlanner(db.occupancy, self.limits)
        self.route: np.ndarray | None = None
        self._no_path = ""  # the last route that could not be planned, said once
        self.goals: list[tuple[float, float]] = []
        self.velocity = np.zeros(3)

    # --- inputs ----------------------------------------------------------------------------------

    def on_odometry(self, time_s: float, twist) -> None:
        """Body velocity measured at ``time_s``; also applies the replies that came in."""
        self._apply_replies(time_s)
        if self.ekf is None:
            return
        self.ekf.advance_to(time_s)
        self.ekf.update_twist(twist)
        if self.log:
            t = int(time_s * 1e9)
            self.log.write("/odom", t, {"timestamp": logs.stamp(t), "vx": float(twist[0]), "vy": float(twist[1]),
                                        "omega": float(twist[2])})

    def on_frame(self, time_s: float, frame: np.ndarray) -> None:
        """A camera frame captured at ``time_s``: a request if one is due and none is in flight."""
        searching = self.ekf is None or self.ekf.lost
        wait = self.global_wait_s if searching else 1.0 / self.config.ekf.request_hz
        if self.in_flight or time_s - self.last_request_s < wait - 1e-9:
            return
        q = self.config.query
        try:
            query = edge_query(frame, self.camera, self.db.cylinder, canny_low=q.canny_low, canny_high=q.canny_high,
                               min_edge_fraction=q.min_edge_fraction)
        except TooFewEdges:
            self.stats.skipped_frames += 1
            self.last_request_s = time_s  # try again in a second, as the paper does
            return
        window = None if self.ekf is None or self.ekf.lost else self.ekf.search_window()
        t_ns = int(time_s * 1e9)
        c = self.camera
        request = wire.LocalizeRequest(
            robot_id=self.robot_id, map_id=self.db.map_id, seq=self.seq, capture_time_ns=t_ns,
            rows=query.rows, offsets=query.offsets, orientation=query.orientation, edge_fraction=query.edge_fraction,
            camera={"width": c.width, "height": c.height, "fx": float(c.matrix[0, 0]), "fy": float(c.matrix[1, 1]),
                    "cx": float(c.matrix[0, 2]), "cy": float(c.matrix[1, 2]),
                    "distortion": [float(v) for v in c.distortion]},
            yaw_offset_rad=query.yaw_offset_rad, window=window,
            # A global search reads every template: seconds on a CPU worker, not the narrowed ~10 ms.
            deadline_ns=time.time_ns() + int((NARROWED_DEADLINE_S if window is not None else GLOBAL_DEADLINE_S) * 1e9))
        self.seq += 1
        self.in_flight, self.in_flight_global = True, window is None
        self.last_request_s = time_s
        self.stats.requests += 1
        self.stats.global_requests += window is None
        if self.log:
            jpeg = cv2.imencode(".jpg", frame)[1].tobytes()
            self.log.write("/camera/image", t_ns, {"timestamp": logs.stamp(t_ns), "frame_id": "camera",
                                                    "data": base64.b64encode(jpeg).decode(), "format": "jpeg"})
            header = {"seq": request.seq, "map_id": request.map_id, "capture_time_ns": t_ns,
                      "window": None if window is None else vars(window), "edge_fraction": query.edge_fraction}
            self.log.write("/vgm/request", t_ns, {"timestamp": logs.stamp(t_ns), "header": header,
                                                   "rows": logs.array_b64(query.rows),
                                                   "offsets": logs.array_b64(query.offsets),
                                                   **({} if query.orientation is None else
                                                      {"orientation": logs.array_b64(query.orientation)})})
        self.send(request, self.replies.put)

    def set_goals(self, goals: list[tuple[float, float]]) -> None:
        self.goals = list(goals)
        self.route = None

    # --- outputs ---------------------------------------------------------------------------------

    def control(self, time_s: float) -> np.ndarray:
        """The body velocity to command now (zeros while the robot has no trustworthy pose)."""
        self._apply_replies(time_s)
        if self.ekf is None or not self.goals:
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
                t = int(time_s * 1e9)
                self.log.write("/nav/goal", t, logs.pose_in_frame(t, *self.goals[0], 0.0))
        if self.ekf.lost:
            # Lost, it must not drive; but standing still it would see the same view, often a bare
            # wall that gives no fix, forever. Turning in place (safe for a round base) shows it others.
            self.velocity = np.array([0.0, 0.0, LOST_TURN_RAD_S])
            return self.velocity
        speed = allowed_speed(self.ekf, self.limits.max_speed)
        self.velocity = self.planner.command(pose, self.velocity, self.route, speed_limit=speed)
        return self.velocity

    def log_pose(self, time_s: float, truth=None) -> None:
        if self.log is None or self.ekf is None:
            return
        t = int(time_s * 1e9)
        x, y, yaw = self.ekf.pose
        d = self.ekf.diagnostics
        self.log.write("/robot/pose", t, logs.pose_in_frame(t, x, y, yaw))
        self.log.write("/tf", t, logs.frame_transform(t, x, y, yaw))
        self.log.write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": float(x), "y": float(y),
                                           "yaw": float(yaw), "covariance": self.ekf.pose_covariance.ravel().tolist(),
                                           "accepted": d.accepted,
                                           "rejected": d.rejected_gate + d.rejected_too_old + d.rejected_unsure,
                                           "lost": bool(self.ekf.lost)})
        if truth is not None:
            self.log.write("/truth/pose", t, logs.pose_in_frame(t, *truth))

    # --- replies ---------------------------------------------------------------------------------

    def _apply_replies(self, now_s: float) -> None:
        while True:
            try:
                reply = self.replies.get_nowait()
            except queue.Empty:
                return
            self.in_flight = False
            self.stats.replies[reply.status] = self.stats.replies.get(reply.status, 0) + 1
            if self.log:
                t = int(now_s * 1e9)  # when it was applied; the header keeps the capture time
                header = {"status": reply.status, "reason": reply.reason, "seq": reply.seq, "pose": reply.pose,
                          "score": reply.score, "ambiguity": reply.ambiguity, "p_right": reply.p_right,
                          "worker_id": reply.worker_id,
                          "capture_time_ns": reply.capture_time_ns,
                          "covariance": None if reply.covariance is None else np.ravel(reply.covariance).tolist(),
                          "timings_ms": reply.timings_ms}
                self.log.write("/vgm/reply", t, {"timestamp": logs.stamp(t), "header": header})
            taken = self.apply_reply(reply)
            if self.in_flight_global and reply.status == "ok":
                # An answer too unclear to start from: the robot stands still, so the same view would
                # give the same answer; wait twice as long before the next (ekf.lost_retry_max_s).
                self.global_wait_s = 1.0 / self.config.ekf.request_hz if taken else \
                    min(2.0 * self.global_wait_s, self.config.ekf.lost_retry_max_s)

    def apply_reply(self, reply: wire.LocalizeReply) -> bool:
        """A reply as a fix (or as the first pose); True if it was taken."""
        if reply.status != "ok" or reply.pose is None:
            return False
        if reply.p_right is None:
            # The wire format allows an ok reply without p_right (a matcher without a confidence
            # model); without one it cannot be judged.
            self.stats.fixes_rejected += 1
            return False
        capture_s = reply.capture_time_ns / 1e9
        if self.ekf is None or self.ekf.lost:
            # A first pose, or a lost robot's: its covariance would let any fix through the gate, so
            # a global answer must be sure on its own, and then it starts the filter afresh.
            if reply.p_right >= self.config.ekf.min_start_p_right:
                self.ekf = DelayedEkf(self.config.ekf, reply.pose, time_s=capture_s, pose_std=(0.3, 0.3, 0.1))
                return True
            # A lost robot's estimate is often still near (it got lost by a stretch of unsure fixes):
            # a fix the matcher believes, within lost_xy_std_m of it and through the gate, brings it back.
            near = self.ekf is not None and reply.p_right >= self.config.ekf.min_p_right and \
                math.hypot(*(np.asarray(reply.pose[:2]) - self.ekf.pose[:2])) <= self.config.ekf.lost_xy_std_m
            if not near:
                return False  # a poor match, or another place looks the same: wait for a clearer view
        elif reply.p_right < self.config.ekf.min_p_right:
            self.ekf.refuse_fix()  # unsure: no fix this time (a long run of them lets the covariance grow)
            self.stats.fixes_rejected += 1
            return False
        accepted = self.ekf.update_pose(reply.pose, capture_s, covariance=reply.covariance)
        if accepted:
            self.stats.fixes_accepted += 1
        else:
            self.stats.fixes_rejected += 1
        return accepted
