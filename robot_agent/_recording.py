"""An agent's MCAP log (:class:`Recorder`): every message it writes, and when.

The log holds everything that changes the EKF, in the order it happened: odometry, the replies
as they were applied, and ``/vgm/filter`` events (the filter's starts with their pose and spread,
predictions without odometry, frames too bare to ask about), with the run's configuration in the
log's metadata, so ``vgm play`` (:mod:`._play`) runs the same filter to the same poses. Beside
them: the requests (edges, window, purpose), the camera frames asked about, the fused pose (and the
simulator's truth), route goals, and a search's places and commits.

Time is the owner's clock in seconds since its run began (``epoch_ns``, Unix ns); log times are
Unix ns (:func:`fleet.logs.log_time_ns`). A frame's and a request's log time is the epoch plus the
capture time on the wire (ns of the owner's clock). The metadata record goes first, before the first
message: an agent made before its owner's run began learns the epoch then (:meth:`Recorder.set_epoch`),
and what happened before (the filter's first start) waits until that first message.

With ``ros2_namespace`` the log also carries ROS 2 channels (CDR, ``ros2msg`` schemas) in that
namespace: ``amcl_pose`` beside each fused pose and ``camera/image_raw/compressed`` beside each
logged frame, at the same log times, so Foxglove shows them and ``vgm ros2-bag`` copies them to a
bag for ``ros2 bag`` and rosbags (which refuse a file that mixes JSON and CDR channels).

Without a log writer every method does nothing (the epoch is still kept).
"""

from __future__ import annotations

import base64
import time

import cv2
import numpy as np

from fleet import logs, wire
from fleet.config import Config

ROS2_POSE_TOPIC, ROS2_POSE_TYPE = "amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped"  # as the ros2 source's
ROS2_IMAGE_TOPIC, ROS2_IMAGE_TYPE = "camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"


def ros2_log_topics(namespace: str) -> tuple[str, str]:
    """The fully qualified pose and image topics of a log's ROS 2 channels in ``namespace``.

    Raises:
        ValueError: ``namespace`` is not a ROS 2 namespace.
    """
    from fleet import ros2

    return ros2.qualify(namespace, ROS2_POSE_TOPIC), ros2.qualify(namespace, ROS2_IMAGE_TOPIC)


class Recorder:
    """One agent's log (see the module doc).

    Args:
        writer: the MCAP log, or None (nothing is written).
        robot_id, map_id, config: for the run's metadata record.
        time_s: the owner's time now; epoch_ns: the Unix ns of its time 0 (default: now minus ``time_s``).
        initial_pose: the known start, or None, for the metadata record.
        ros2_namespace: also write the ROS 2 channels in this namespace; None: none.

    Raises:
        ValueError: ``ros2_namespace`` is not a ROS 2 namespace.
    """

    def __init__(self, writer: logs.LogWriter | None, *, robot_id: str, map_id: str, config: Config,
                 time_s: float, epoch_ns: int | None, initial_pose, ros2_namespace: str | None):
        self.writer = writer
        self.robot_id, self.map_id, self.config = robot_id, map_id, config
        # (pose topic, image topic) of the log's ROS 2 channels, or None; fleet.ros2 (rosbags) loads only then.
        self.ros2_topics = None if ros2_namespace is None else ros2_log_topics(ros2_namespace)
        self.epoch_ns = time.time_ns() - int(round(time_s * 1e9)) if epoch_ns is None else int(epoch_ns)
        self.initial_pose = None if initial_pose is None else tuple(float(v) for v in initial_pose)
        self._logging = False  # the metadata and the first filter start wait for the first message (set_epoch)
        self._pending: list[tuple[str, float, dict]] = []

    def set_epoch(self, epoch_ns: int) -> None:
        """The Unix ns of the owner's time 0; only before anything is logged."""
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
            self.writer.add_metadata(logs.RUN_METADATA, logs.run_metadata(
                robot_id=self.robot_id, map_id=self.map_id, config=self.config, start_time_ns=self.epoch_ns,
                initial_pose=self.initial_pose))
            for event, time_s, fields in self._pending:
                self.filter_event(event, time_s, **fields)
            self._pending = []
        self.writer.write(topic, t_ns, message)

    # --- what changes the filter -----------------------------------------------------------------

    def filter_event(self, event: str, time_s: float, **fields) -> None:
        """A ``/vgm/filter`` event (``start``, ``advance``, ``saw_nothing``, ``failed``, ``dropped``) at ``time_s``."""
        if not self.writer:
            return
        if not self._logging:  # made before its owner's run began: logged once the epoch is known
            self._pending.append((event, time_s, fields))
            return
        t = self._log_time(time_s)
        # t_s exactly (JSON floats round-trip): the filter's clock must not move by a rounding.
        self._write("/vgm/filter", t, {"timestamp": logs.stamp(t), "event": event, "t_s": float(time_s), **fields})

    def odometry(self, time_s: float, twist) -> None:
        if not self.writer:
            return
        t = self._log_time(time_s)
        self._write("/odom", t, {"timestamp": logs.stamp(t), "vx": float(twist[0]), "vy": float(twist[1]),
                                 "omega": float(twist[2])})

    def reply(self, now_s: float, reply: wire.LocalizeReply) -> None:
        """A reply as it was applied, at ``now_s`` (its header keeps the capture time)."""
        if not self.writer:
            return
        t = self._log_time(now_s)
        header = {"status": reply.status, "reason": reply.reason, "seq": reply.seq, "pose": reply.pose,
                  "score": reply.score, "ambiguity": reply.ambiguity, "p_right": reply.p_right,
                  "worker_id": reply.worker_id,
                  "capture_time_ns": reply.capture_time_ns,
                  "covariance": None if reply.covariance is None else np.ravel(reply.covariance).tolist(),
                  "timings_ms": reply.timings_ms}
        self._write("/vgm/reply", t, {"timestamp": logs.stamp(t), "header": header})

    # --- what the robot saw and asked ------------------------------------------------------------

    def frame(self, capture_s: float, frame: np.ndarray, *, camera: int = 0) -> None:
        """A camera frame about to be asked about (JPEG; and the ROS 2 compressed image): frame id
        ``camera``, or ``camera_<k>`` for a rig's camera ``k`` > 0."""
        if not self.writer:
            return
        jpeg = cv2.imencode(".jpg", frame)[1].tobytes()
        t = self.epoch_ns + int(capture_s * 1e9)  # the capture time as the request's, on the wire
        frame_id = f"camera_{camera}" if camera else "camera"
        self._write("/camera/image", t, {"timestamp": logs.stamp(t), "frame_id": frame_id,
                                         "data": base64.b64encode(jpeg).decode(), "format": "jpeg"})
        if self.ros2_topics and not camera:  # the ROS 2 channel is the robot's one camera topic
            from fleet import ros2

            self.writer.write_ros2(self.ros2_topics[1], ROS2_IMAGE_TYPE, t, ros2.compressed_image(t, "camera", jpeg))

    def request(self, request: wire.LocalizeRequest, kind: str, *, stitched: dict | None = None) -> None:
        """A request sent, with its purpose's ``kind`` (``track``, ``global``, ``place``) and, for a
        turn's frames stitched into one query, which frames and yaws (``stitched``)."""
        if not self.writer:
            return
        query, window, t_ns = request.query, request.window, request.capture_time_ns
        header = {"seq": request.seq, "map_id": request.map_id, "capture_time_ns": t_ns, "purpose": kind,
                  "window": None if window is None else vars(window), "edge_fraction": query.edge_fraction,
                  "yaw_offset_rad": query.yaw_offset_rad}
        if stitched is not None:
            header["stitched"] = stitched
        t = self.epoch_ns + t_ns
        self._write("/vgm/request", t, {"timestamp": logs.stamp(t), "header": header,
                                        "rows": logs.array_b64(query.rows),
                                        "offsets": logs.array_b64(query.offsets),
                                        **({} if query.orientation is None else
                                           {"orientation": logs.array_b64(query.orientation)})})

    # --- where it is and where it goes -----------------------------------------------------------

    def pose(self, time_s: float, ekf, truth=None) -> None:
        """The fused pose of ``ekf`` (a :class:`._ekf.DelayedEkf`; and ``/tf``, the ROS 2 pose) and the truth."""
        if self.writer is None:
            return
        t = self._log_time(time_s)
        x, y, yaw = ekf.pose
        d = ekf.diagnostics
        self._write("/robot/pose", t, logs.pose_in_frame(t, x, y, yaw))
        self._write("/tf", t, logs.frame_transform(t, x, y, yaw))
        self._write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": float(x), "y": float(y),
                                        "yaw": float(yaw), "covariance": ekf.pose_covariance.ravel().tolist(),
                                        "accepted": d.accepted,
                                        "rejected": d.rejected_gate + d.rejected_too_old + d.rejected_unsure,
                                        "lost": bool(ekf.lost)})
        if self.ros2_topics:
            from fleet import ros2

            self.writer.write_ros2(self.ros2_topics[0], ROS2_POSE_TYPE, t, ros2.pose_with_covariance(
                t, frame_id="map", x=x, y=y, yaw=yaw, covariance_xy_yaw=ekf.pose_covariance))
        if truth is not None:  # the simulator's truth has no ROS 2 counterpart: JSON only
            self._write("/truth/pose", t, logs.pose_in_frame(t, *truth))

    def goal(self, time_s: float, goal) -> None:
        """The goal ``(x, y)`` a route was just planned to."""
        if not self.writer:
            return
        t = self._log_time(time_s)
        self._write("/nav/goal", t, logs.pose_in_frame(t, *goal, 0.0))

    # --- a search --------------------------------------------------------------------------------

    def hypotheses(self, now_s: float, places) -> None:
        """A search's places (a :class:`._hypotheses.Places`) and the weight of "none of them"."""
        if not self.writer:
            return
        t = self._log_time(now_s)
        self._write("/vgm/hypotheses", t, {"timestamp": logs.stamp(t), "none": places.none_weight,
                                           "places": places.summary()})

    def commit(self, now_s: float, why: dict) -> None:
        """A search settled on a place: when, where, why (the agent's ``stats.commits`` record)."""
        if not self.writer:
            return
        t = self._log_time(now_s)
        self._write("/vgm/commit", t, {"timestamp": logs.stamp(t), **why})
