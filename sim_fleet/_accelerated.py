"""Accelerated time: one simulated robot as fast as the CPU allows, for accuracy and durability runs.

The same parts as the real-time simulator (:mod:`sim_fleet._drive`): a
:class:`~robot_agent.RobotAgent` driven by its owner's clock, a true
body that follows its commands and stops at obstacles
(:func:`~sim_fleet._kinematics.step_bodies`), wheel odometry
(:class:`~sim_fleet._odometry.WheelOdometry`) and frames rendered at the true
pose once a second (a rig: one per camera, :mod:`sim_fleet._rig`). What differs is the
clock and the service: simulated time advances one odometry period per
:meth:`AcceleratedRobot.tick`, nothing sleeps,
and the matcher runs in this process (:class:`InProcessService`, the worker's own
request-to-reply path), its reply held back until ``sim.reply_latency_s``
(``sim.global_reply_latency_s`` for a global search) after the frame's capture,
so the EKF sees fixes as late as the paper's.

Alongside, the odometry alone is dead-reckoned from the true start, so a run can
compare the fused pose and odometry-only against the truth.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet import logs, wire
from fleet.config import Config
from fleet.mapdb import MapDatabase, Occupancy
from fleet.panorama import wrap_angle

from ._kinematics import integrate, step_bodies, wheel_twists
from ._odometry import WheelOdometry
from ._rig import render_rig, rig_cameras

CONTROL_HZ = 10.0  # the agent's control and pose-logging rate (as in the real-time simulator)


class _Payload:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _LocalQuery:
    """What the worker's batch step uses of a ``zenoh.Query``, for a request answered in this process."""

    key_expr = "in-process"

    def __init__(self, data: bytes):
        self.payload = _Payload(data)
        self.answer: wire.LocalizeReply | None = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> bool:
        return False

    def reply(self, key_expr, data: bytes) -> None:
        self.answer = wire.decode_reply(data)


class InProcessService:
    """The matcher as a ``send(request, on_reply)`` for accelerated time.

    A request goes through the wire encoding and the worker's own batch step
    (:class:`matcher_worker.Worker`: checks, matching, the reply), at once;
    the reply is handed to ``on_reply`` by :meth:`deliver` once the simulated clock
    reaches the capture time plus the latency.
    """

    def __init__(self, map_dir: Path, *, device: str = "cpu", latency_s: float = 0.3,
                 global_latency_s: float = 1.5, worker_id: str = "in-process", score: str = "oriented"):
        from matcher_worker import Worker, WorkerConfig

        # The experiments opened the map already (sizes checked); hashing its templates again costs a full read.
        self.worker = Worker(WorkerConfig(worker_id=worker_id, maps=[Path(map_dir)], device=device, verify=False,
                                          score=score))
        self.latency_s, self.global_latency_s = float(latency_s), float(global_latency_s)
        self.pending: list[tuple[float, int, object, wire.LocalizeReply]] = []
        self.count = 0
        self.match_ms: list[float] = []
        self.global_requests = 0

    def send(self, request: wire.LocalizeRequest, on_reply) -> None:
        query = _LocalQuery(wire.encode_request(request))
        self.worker.answer_now([(query, time.perf_counter())])
        if query.answer is None:
            raise RuntimeError(f"the worker gave no reply to request {request.seq} of {request.robot_id}")
        if query.answer.timings_ms and "match" in query.answer.timings_ms:
            self.match_ms.append(float(query.answer.timings_ms["match"]))
        self.global_requests += request.window is None
        delay = self.global_latency_s if request.window is None else self.latency_s
        heapq.heappush(self.pending, (request.capture_time_ns / 1e9 + delay, self.count, on_reply, query.answer))
        self.count += 1

    def deliver(self, now_s: float) -> int:
        """Hands every reply that is due by ``now_s`` to its caller; returns how many."""
        handed = 0
        while self.pending and self.pending[0][0] <= now_s + 1e-9:
            _, _, on_reply, reply = heapq.heappop(self.pending)
            on_reply(reply)
            handed += 1
        return handed


@dataclass
class Sample:
    """The robot at one control step."""

    t: float
    truth: np.ndarray  # (3,)
    fused: np.ndarray  # (3,); NaN while the agent has no pose
    odometry: np.ndarray  # (3,) dead reckoning from the true start
    distance_m: float  # the true path's length so far
    xy_std_m: float  # NaN while the agent has no pose
    lost: bool
    touching: bool = False  # the body touches an obstacle (its centre is off drivable space)


class AcceleratedRobot:
    """One robot on a map in simulated time.

    Args:
        config: the full configuration (``[ekf]`` rates, ``[sim]`` odometry and latencies).
        db: the opened map; its model renders the frames.
        start: the true start ``(x, y, yaw)``.
        seed: seeds the odometry and the camera noise.
        known_start: tell the agent its start (else it localizes globally first).
        service: a shared :class:`InProcessService` (one per map saves loading it again).
        camera: ``(Camera, SimCamera)`` of :func:`~sim_fleet._camera.map_camera` (default: the map's).
        log_path: an MCAP log of the agent, or None.
        rig_yaws_deg: a rig's mount yaws in degrees (:mod:`sim_fleet._rig`); None: one camera.
    """

    def __init__(self, config: Config, db: MapDatabase, *, start, seed: int = 0, device: str = "cpu",
                 known_start: bool = True, service: InProcessService | None = None, camera=None,
                 log_path: Path | None = None, robot_id: str = "sim-0", rig_yaws_deg=None):
        from robot_agent import RobotAgent

        from ._camera import map_camera

        self.config, self.db = config, db
        camera, self.sim = camera if camera is not None else map_camera(db, device=device)
        self.camera = rig_cameras(camera, rig_yaws_deg)  # a rig: a list
        self.service = service or InProcessService(db.path, device=device, score=config.match.score,
                                                   latency_s=config.sim.reply_latency_s,
                                                   global_latency_s=config.sim.global_reply_latency_s)
        self.writer = logs.LogWriter(log_path) if log_path else None
        self.agent = RobotAgent(config, db, self.camera, self.service.send, robot_id=robot_id,
                                initial_pose=tuple(start) if known_start else None, log_writer=self.writer)
        self.odometry = WheelOdometry(config.sim, seed=seed)
        self.seed = int(seed)
        self.truth = np.asarray(start, np.float64).copy()
        self.dead = self.truth.copy()
        self.command = np.zeros(3)
        self.dt = 1.0 / config.ekf.odometry_hz
        self.frame_every = max(1, round(config.ekf.odometry_hz / config.ekf.request_hz))
        self.control_every = max(1, round(config.ekf.odometry_hz / CONTROL_HZ))
        self.ticks = 0
        self.distance_m = 0.0
        self.collisions = 0  # steps where an obstacle started to hold the body back
        self.blocked = False
        self.contacts = 0  # times the true centre left drivable space: the body touched an obstacle
        self.touching = False
        self.samples: list[Sample] = []
        self.frame_truth: dict[int, np.ndarray] = {}  # capture tick -> true pose, for the fixes' NEES
        self.fix_nees: list[float] = []  # per accepted fix: (fix - truth)' R^-1 (fix - truth), 3 dof
        self._fixes_seen: tuple[int, int] | None = None

    @property
    def t(self) -> float:
        return self.ticks * self.dt

    def tick(self) -> Sample | None:
        """One odometry period; returns the control step's sample when one was taken."""
        self.ticks += 1
        t = self.t
        self.service.deliver(t)
        (moved,), (blocked,) = step_bodies(self.db.occupancy, self.truth[None], self.command[None], self.dt)
        self.collisions += int(blocked and not self.blocked)
        self.blocked = bool(blocked)
        self.distance_m += math.hypot(*(moved[:2] - self.truth[:2]))
        self.truth = moved
        touching = bool(self.db.occupancy.code_at(moved[None, :2])[0] != Occupancy.DRIVABLE)
        self.contacts += int(touching and not self.touching)
        self.touching = touching
        reading = self.odometry.measure(wheel_twists(self.command[None], [blocked])[0], self.dt)
        self.dead = integrate(self.dead, reading, self.dt)
        self.agent.on_odometry(t, reading)
        if self.ticks % self.frame_every == 0:
            frame = render_rig(self.sim, self.truth[None], self.camera, seed=self.seed * 7919 + self.ticks)[0]
            self.frame_truth[self.ticks] = self.truth.copy()
            self.frame_truth.pop(self.ticks - 60 * self.frame_every, None)  # a minute back is plenty
            self.agent.on_frame(t, frame)
        self._record_fix_nees()
        if self.ticks % self.control_every:
            return None
        self.command = self.agent.control(t)
        self.agent.log_pose(t, self.truth)
        ekf = self.agent.ekf
        sample = Sample(t, self.truth.copy(), ekf.pose if ekf is not None else np.full(3, math.nan),
                        self.dead.copy(), self.distance_m, ekf.xy_std if ekf is not None else math.nan,
                        ekf is None or ekf.lost, self.touching)
        self.samples.append(sample)
        return sample

    def _record_fix_nees(self) -> None:
        """The NEES of a fix the filter took since the last tick, against the truth at its capture."""
        ekf = self.agent.ekf
        if ekf is None:
            return
        seen = (id(ekf), ekf.diagnostics.accepted)  # a lost robot's filter starts afresh
        if seen == self._fixes_seen or ekf.diagnostics.last_fix is None:
            self._fixes_seen = seen
            return
        self._fixes_seen = seen
        pose, noise, capture_s = ekf.diagnostics.last_fix
        truth = self.frame_truth.get(round(capture_s / self.dt))
        if truth is None:
            return
        error = pose - truth
        error[2] = wrap_angle(float(error[2]))
        self.fix_nees.append(float(error @ np.linalg.solve(noise, error)))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
