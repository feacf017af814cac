"""``RobotAgent``: one robot's loop, driven by whoever owns the clock (a simulator, a real robot, a log).

Odometry (50 Hz) steps and corrects the EKF. A frame, once a second, becomes an
edge query and a request narrowed by Eq. 20 around the fused pose; a robot with several
cameras (a rig, each with its mount yaw) sends one query of all their frames
(:func:`fleet.query.stitch_queries`). A robot
without a pose (at start, or lost) searches instead (:mod:`._search`, over the
hypotheses of :mod:`._hypotheses`) until it commits to a place, where the filter
starts. Replies arrive on Zenoh's threads and wait in a queue; the owner's next
call applies them at their capture time, each where its request's purpose
(:class:`._requests.Purpose`) says: the filter, or the search. The control step
drives toward the goals (:mod:`._driving`: A* and DWA, the speed scaled by the
uncertainty), or makes the search's exploratory motion. Everything goes to the
MCAP log (:mod:`._recording`), which ``vgm play`` (:mod:`._play`) replays.

The agent is the coordinator of those jobs: it owns the filter (its starts, fixes and
predictions), the requests in flight and the counts (:class:`AgentStats`), and holds a
:class:`._search.Search` while it searches (None while it tracks), a
:class:`._driving.Driver` and a :class:`._recording.Recorder`.

Time is the owner's clock in seconds since its run began (``epoch_ns``, Unix ns); capture
times go on the wire in ns of that clock.

What comes from outside is checked before it is used (:mod:`._ranges`): a twist beyond a ground
robot's speeds, a pose hint beyond the map's coordinates, off its floor or with a covariance that
is not one, are refused and counted in ``AgentStats.refused`` by reason (so are a driver's
errors on an input: :meth:`RobotAgent.refuse`). Should the filter's state turn non-finite all the
same (:attr:`._ekf.DelayedEkf.fault`), the robot says why (a WARNING, ``filter_failures``), drops
the filter and searches.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
from dataclasses import dataclass, field

import numpy as np

from fleet import logs, wire
from fleet.config import Config, EkfConfig
from fleet.mapdb import MapDatabase
from fleet.query import EdgeQuery, stitch_queries

from ._driving import Driver
from ._ekf import DelayedEkf
from ._hypotheses import Places
from ._query import Camera, TooFewEdges, edge_query
from ._ranges import count_refusal, pose_refusal, twist_refusal
from ._recording import Recorder
from ._requests import TRACK, Purpose, localize_request
from ._search import Commit, Search

INITIAL_POSE_STD = (0.2, 0.2, 0.1)  # m, m, rad: the spread of a known start

log = logging.getLogger(__name__)


@dataclass
class AgentStats:
    requests: int = 0
    global_requests: int = 0  # of the requests, those without a search window (no pose, or lost)
    replies: dict[str, int] = field(default_factory=dict)
    skipped_frames: int = 0
    fixes_accepted: int = 0
    fixes_rejected: int = 0
    commits: list[dict] = field(default_factory=list)  # each time a search settled on a place: when, where, why
    refused: collections.Counter = field(default_factory=collections.Counter)  # inputs refused, by reason
    filter_failures: int = 0  # filters dropped because their state was not finite (the robot searched)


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


class RobotAgent:
    """One robot.

    Args:
        config: the full configuration (camera, query, ekf).
        db: the map it localizes on (cylinder, occupancy for navigation).
        camera: its calibrated camera, or a rig's cameras (a list: each with its ``yaw_offset_rad``;
            :meth:`on_frame` then takes one frame of each, and every request is one query of all).
        send: ``send(request, on_reply)``: sends a request and calls ``on_reply(reply)`` once
            (from any thread); e.g. :meth:`fleet.client.LocalizationClient.localize_async`.
        robot_id: its name on the wire.
        initial_pose: a known start ``(x, y, yaw)``; without one, a global request finds it.
        log_writer: an MCAP log to write to, or None; the agent writes its metadata record first.
        time_s: the owner's time now.
        epoch_ns: the Unix ns of the owner's time 0 (log times are counted from it); default: now
            minus ``time_s``.
        ros2_namespace: with a log, also write its ROS 2 channels in this namespace (``/robot_7``):
            ``<ns>/amcl_pose`` and ``<ns>/camera/image_raw/compressed`` (see :mod:`._recording`); None: none.

    Raises:
        ValueError: ``ros2_namespace`` is not a ROS 2 namespace.
    """

    def __init__(self, config: Config, db: MapDatabase, camera: Camera | list[Camera], send, *, robot_id: str,
                 initial_pose=None, log_writer: logs.LogWriter | None = None, time_s: float = 0.0,
                 epoch_ns: int | None = None, ros2_namespace: str | None = None):
        self.cameras = list(camera) if isinstance(camera, (list, tuple)) else [camera]
        if not self.cameras:
            raise ValueError("a robot needs at least one camera")
        self.config, self.db, self.send = config, db, send
        self.camera = self.cameras[0]  # the request's calibration: a rig's first camera
        self.robot_id = robot_id
        self.recorder = Recorder(log_writer, robot_id=robot_id, map_id=db.map_id, config=config, time_s=time_s,
                                 epoch_ns=epoch_ns, initial_pose=initial_pose, ros2_namespace=ros2_namespace)
        self.ekf: DelayedEkf | None = None
        if initial_pose is not None:
            self._start_filter(initial_pose, time_s, INITIAL_POSE_STD)
        self.replies: queue.Queue = queue.Queue()  # (seq, its reply)
        self.waiting: dict[int, Purpose] = {}  # seq -> what it was for, unanswered
        self.search: Search | None = None  # while searching (no pose, or lost), once it has seen a frame
        self.last_odometry_s: float | None = None
        self.seq = 0
        self.last_frame_s = -math.inf  # the last frame looked at (asked about, or seen while searching)
        self.stats = AgentStats()
        self.driver = Driver(db.occupancy, robot_id=robot_id, on_route=self.recorder.goal)

    @property
    def searching(self) -> bool:
        """No pose to trust (none yet, or lost): it searches by hypotheses."""
        return self.ekf is None or self.ekf.lost

    @property
    def in_flight(self) -> bool:
        return bool(self.waiting)

    @property
    def places(self) -> Places | None:
        """While searching: the hypotheses (None before the search's first frame, and while tracking)."""
        return None if self.search is None else self.search.places

    @property
    def goals(self) -> list[tuple[float, float]]:
        """The goals not reached yet, the next first."""
        return self.driver.goals

    @property
    def route(self) -> np.ndarray | None:
        """The A* route to the next goal, or None (none planned yet, or none possible)."""
        return self.driver.route

    @property
    def epoch_ns(self) -> int:
        """The Unix ns of the owner's time 0."""
        return self.recorder.epoch_ns

    def set_epoch(self, epoch_ns: int) -> None:
        """The Unix ns of the owner's time 0, when the owner's run begins after the agent was made
        (:func:`._live.run_live`); only before the agent has logged anything."""
        self.recorder.set_epoch(epoch_ns)

    def restart_at(self, time_s: float, pose, std) -> bool:
        """The filter starts again at ``pose`` with spread ``std`` (x, y, yaw: m, m, rad), and a search
        in progress ends: an operator's hint (ROS 2's ``initialpose``). Logged as a filter start, so
        ``vgm play`` restarts there too; fixes that follow confirm it or, if the hint was wrong, are
        refused until the robot is lost and searches again. A hint beyond the map's coordinates or
        off its floor's grid is refused (counted): False."""
        reason = pose_refusal("hint", pose) or self._off_the_map(pose)
        if reason is not None:
            self.refuse(reason)
            return False
        self._start_filter(pose, time_s, std)
        self.search = None
        self.driver.route = None
        return True

    def set_camera(self, camera: Camera) -> None:
        """A single camera's calibration and mount as its robot reports them (ROS 2's CameraInfo and
        ``/tf_static``): its frames' edges and its requests use it from the next frame on."""
        if len(self.cameras) != 1:
            raise ValueError(f"{self.robot_id}: a rig of {len(self.cameras)} cameras takes no single camera")
        self.cameras[:] = [camera]  # in place: a search in progress holds this list
        self.camera = camera

    def reinitialize(self, time_s: float) -> None:
        """The pose is forgotten and the robot searches the whole map again (AMCL's
        ``reinitialize_global_localization``): for a robot that was carried, or an operator who
        doubts its pose. Logged as the filter dropped, so ``vgm play`` drops it too."""
        if self.ekf is not None:
            self.recorder.filter_event("dropped", time_s, reason="reinitialize")
        self.ekf, self.search = None, None
        self.driver.route = None

    def request_fix(self) -> None:
        """The next frame is looked at whatever the request rate (AMCL's ``request_nomotion_update``:
        an update without waiting for motion)."""
        self.last_frame_s = -math.inf

    def _off_the_map(self, pose) -> str | None:
        grid = self.db.occupancy
        rows, cols = grid.codes.shape
        (x0, y0), size = grid.origin_xy, grid.resolution_m
        x1, y1 = x0 + cols * size, y0 + rows * size
        if x0 <= pose[0] <= x1 and y0 <= pose[1] <= y1:
            return None
        return (f"hint off the map: ({pose[0]:.3g}, {pose[1]:.3g}) is outside map {self.db.map_id}'s floor "
                f"(x {x0:g}..{x1:g}, y {y0:g}..{y1:g} m)")

    def refuse(self, reason: str, error: BaseException | None = None) -> None:
        """Counts (and logs, :func:`._ranges.count_refusal`) an input refused, or an ``error`` a driver
        met handing one over: a message must not end the robot's loop."""
        count_refusal(self.stats.refused, reason, who=self.robot_id, error=error)

    def _check_filter(self, time_s: float) -> None:
        """Drops a filter whose state is not finite (:attr:`._ekf.DelayedEkf.fault`): the robot says why
        and searches, without the lost filter's estimate (it has none)."""
        fault = None if self.ekf is None else self.ekf.fault
        if fault is None:
            return
        self.stats.filter_failures += 1
        log.warning("%s: t=%.1f s: the filter failed (%s): it is dropped and the robot searches (%d such failures)",
                    self.robot_id, time_s, fault, self.stats.filter_failures)
        self.recorder.filter_event("failed", time_s, reason=fault)
        self.ekf, self.search = None, None
        self.driver.route = None

    def _start_filter(self, pose, time_s: float, std) -> None:
        """A fresh EKF at ``pose`` (a known start, or where a search committed), logged for replay."""
        pose = tuple(float(v) for v in pose)
        std = tuple(float(v) for v in std)
        self.ekf = DelayedEkf(self.config.ekf, pose, time_s=time_s, pose_std=std)
        self.recorder.filter_event("start", time_s, pose=list(pose), std=list(std))

    def predict_to(self, time_s: float) -> None:
        """Steps the EKF to ``time_s`` without odometry (prediction alone: a source whose odometry
        stopped); logged, so a replay steps it too."""
        if self.ekf is None:
            return
        self.ekf.advance_to(time_s)
        self.recorder.filter_event("advance", time_s)
        self._check_filter(time_s)

    # --- inputs ----------------------------------------------------------------------------------

    def on_odometry(self, time_s: float, twist) -> None:
        """Body velocity measured at ``time_s``; also applies the replies that came in. A twist beyond a
        ground robot's speeds is refused (counted) before the search or the filter sees it."""
        if (reason := twist_refusal(twist)) is not None:
            self.refuse(reason)
            return
        self._apply_replies(time_s)
        dt = 0.0 if self.last_odometry_s is None else time_s - self.last_odometry_s
        self.last_odometry_s = time_s
        if self.searching and self.search is not None:
            self.search.moved(time_s, twist, dt)
        if self.ekf is None:
            return
        self.ekf.advance_to(time_s)
        self.ekf.update_twist(twist)
        self.recorder.odometry(time_s, twist)
        self._check_filter(time_s)

    def on_frame(self, time_s: float, frame) -> None:
        """A camera frame captured at ``time_s`` (a rig: a list of one frame per camera, in the order
        of its cameras), looked at once per ``1 / ekf.request_hz``: requests when none is in flight;
        while searching the frame joins the view of the turn even then (a turn's frames must not wait
        for the answers to its tests)."""
        if time_s - self.last_frame_s < 1.0 / self.config.ekf.request_hz - 1e-9:
            return
        if self.in_flight and not self.searching:
            return
        frames = list(frame) if isinstance(frame, (list, tuple)) else [frame]
        if len(frames) != len(self.cameras):
            raise ValueError(f"{self.robot_id}: {len(frames)} frames for a rig of {len(self.cameras)} cameras")
        searching = self.searching  # as the frame came: a bare frame below may make a tracking robot lost
        if searching and self.search is None:
            self.search = Search(self.config, self.db.occupancy, time_s, robot_id=self.robot_id,
                                 lost_filter=self.ekf, recorder=self.recorder, cameras=self.cameras,
                                 width=self.db.cylinder.width)
        queries = [self._edges(image, camera) for image, camera in zip(frames, self.cameras)]
        self.last_frame_s = time_s  # a bare frame too: try again in a second, as the paper does
        query = self._rig_query(queries)
        if query is None:
            self.stats.skipped_frames += 1
            if not searching:
                self.ekf.saw_nothing()
                self.recorder.filter_event("saw_nothing", time_s)
        for k, (image, found) in enumerate(zip(frames, queries)):
            if found is not None:
                self.recorder.frame(time_s, image, camera=k)
        if not searching:
            if query is not None:
                self._request(query, time_s, self.ekf.search_window(), TRACK)
        else:  # what a search asks is its own policy; a turn's bare frames count as turned through
            self.search.on_frame(time_s, queries, query, self._request, can_ask=not self.in_flight)

    def _edges(self, image: np.ndarray, camera: Camera) -> EdgeQuery | None:
        """One camera's frame as its query, or None below the edge rule."""
        q = self.config.query
        try:
            return edge_query(image, camera, self.db.cylinder, canny_low=q.canny_low, canny_high=q.canny_high,
                              min_edge_fraction=q.min_edge_fraction)
        except TooFewEdges:
            return None

    def _rig_query(self, queries: list[EdgeQuery | None]) -> EdgeQuery | None:
        """The cameras' queries of one moment as one (each camera's edges moved by its mount), or None."""
        found = [q for q in queries if q is not None]
        if len(found) <= 1:
            return found[0] if found else None
        return stitch_queries(found, np.zeros(len(found)), self.db.cylinder.width, reference=0)

    def _request(self, query, capture_s: float, window, purpose: Purpose, *, top_k: int = 5,
                 stitched: dict | None = None) -> int:
        """Sends a request about ``query`` (captured at ``capture_s``) for ``purpose``; its seq.
        ``stitched``: a turn's frames and yaws, for the log."""
        request = localize_request(robot_id=self.robot_id, map_id=self.db.map_id, seq=self.seq,
                                   capture_time_ns=int(capture_s * 1e9), query=query, camera=self.camera,
                                   window=window, top_k=top_k)
        self.waiting[request.seq] = purpose
        self.seq += 1
        self.stats.requests += 1
        self.stats.global_requests += window is None
        self.recorder.request(request, purpose.kind, stitched=stitched)
        self.send(request, lambda reply, seq=request.seq: self.replies.put((seq, reply)))
        return request.seq

    def set_goals(self, goals: list[tuple[float, float]]) -> None:
        self.driver.set_goals(goals)

    # --- outputs ---------------------------------------------------------------------------------

    def control(self, time_s: float) -> np.ndarray:
        """The body velocity to command now (zeros while the robot has no trustworthy pose)."""
        self._apply_replies(time_s)
        self._check_filter(time_s)
        if self.searching:
            return self.driver.hold(self.search.command() if self.search is not None else np.zeros(3))
        return self.driver.command(time_s, self.ekf)

    def log_pose(self, time_s: float, truth=None) -> None:
        if self.ekf is not None:
            self.recorder.pose(time_s, self.ekf, truth)

    # --- replies ---------------------------------------------------------------------------------

    def _apply_replies(self, now_s: float) -> None:
        while True:
            try:
                seq, reply = self.replies.get_nowait()
            except queue.Empty:
                return
            purpose = self.waiting.pop(seq, TRACK)
            self.stats.replies[reply.status] = self.stats.replies.get(reply.status, 0) + 1
            self.recorder.reply(now_s, reply)  # when it was applied; the header keeps the capture time
            if purpose.kind == "track":
                if not self.searching:
                    self.apply_reply(reply)
            elif self.search is not None:  # else it belongs to a search that ended meanwhile
                commit = self.search.on_reply(purpose, seq, reply, now_s, tests_pending=any(
                    p.kind == "place" for p in self.waiting.values()))
                if commit is not None:
                    self._commit(commit, now_s)

    def _commit(self, commit: Commit, now_s: float) -> None:
        """The search settled on a place: the filter starts there, and the search ends."""
        self._start_filter(commit.pose, now_s, commit.std)
        self.search = None
        self.driver.route = None
        self.stats.commits.append(commit.why)
        self.recorder.commit(now_s, commit.why)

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
        taken and refused (by reason), inputs refused (``refused``: the agent's, by reason;
        ``ekf_refused``: its filter's), filters dropped as not finite, search commits, the final pose
        and whether it is lost, goals left; with ``xy_errors_m`` (the fused pose's x-y errors against
        the truth, where the driver knows it) also their median and max (NaN when there are none)."""
        ekf, stats = self.ekf, self.stats
        summary = {
            "robot_id": self.robot_id, "requests": stats.requests, "global_requests": stats.global_requests,
            "replies": dict(stats.replies), "skipped_frames": stats.skipped_frames,
            "fixes_accepted": stats.fixes_accepted, "fixes_rejected": stats.fixes_rejected,
            "rejected_by": None if ekf is None else ekf.diagnostics.rejections(),
            "ellipse_warnings": 0 if ekf is None else ekf.diagnostics.ellipse_warnings,
            "refused": dict(stats.refused), "filter_failures": stats.filter_failures,
            "ekf_refused": {} if ekf is None else dict(ekf.diagnostics.refused),
            "commits": list(stats.commits),
            "final_pose": None if ekf is None else [float(v) for v in ekf.pose],
            "lost": None if ekf is None else bool(ekf.lost), "goals_left": len(self.driver.goals)}
        if xy_errors_m is not None:
            e = np.asarray(xy_errors_m, float) if len(xy_errors_m) else np.array([math.nan])
            summary.update(median_xy_error_m=float(np.median(e)), max_xy_error_m=float(np.max(e)))
        return summary
