"""``vgm sim``: the simulated world as its own process, on the wall clock, over Zenoh (issue 6).

The world holds every robot's true pose (:class:`Bodies`: omnidirectional bases that
follow their commands exactly and stop at obstacles of the map's occupancy, the same
kinematics ``vgm agent --source sim`` uses in one process). For each robot it publishes
noisy odometry at ``ekf.odometry_hz`` (50 Hz), a frame rendered at its true pose at
``ekf.request_hz`` (once a second; all robots in one batched render) and its true pose at
10 Hz, and takes the velocity commands its agent publishes (``vgm agent --source zenoh``,
:class:`robot_agent._sources.ZenohSource`). Keys: :func:`fleet.net.robot_key`; messages:
wire kinds 3-6. A robot whose commands stop for ``command_timeout_s`` stops; a command over
the base's limits is clipped; a bad command (malformed, misaddressed, stamped outside a window
of this host's clock: :func:`robot_agent.stamp_refusal`) is dropped and counted by reason
(``refused_commands``). Any robot's own ``cmd_vel`` feeds the world, so nothing one command holds
may end it: whatever else decoding or taking a command raises (a bug) is counted too, its
traceback logged once (:func:`robot_agent.count_refusal`). The odometry is the
command plus Gaussian noise, as in ``--source sim``. With a rig (``vgm sim --cameras``) each
robot's frame moment is one message per camera, its ``camera`` index set, all of one stamp
(:class:`robot_agent._sources.ZenohSource` joins them again).

The clock is an integer count of odometry periods from the start, so frames are exactly
a second apart; stamps are the start's Unix time plus it, and each period's state is
published once its time has come. When rendering makes the loop late it catches up
without sleeping and reports the worst lag.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from fleet import net, wire

from ._kinematics import step_bodies, wheel_twists

log = logging.getLogger(__name__)


class Bodies:
    """True poses ``(x, y, yaw)`` of omnidirectional bases on a map's occupancy, with their
    collision counts and distance driven.

    Each step moves every body by its body-frame command exactly; the body may touch
    clearance cells but not pass obstacles (:func:`~sim_fleet._kinematics.step_bodies`,
    shared with the accelerated clock): a blocked robot stays where it is (its yaw still
    turns). Collisions count the steps a robot became blocked.
    """

    def __init__(self, occupancy, starts):
        self.occupancy = occupancy
        self.poses = np.array(starts, np.float64).reshape(-1, 3)
        n = len(self.poses)
        self.collisions = np.zeros(n, np.int64)
        self.distance = np.zeros(n)
        self._was_blocked = np.zeros(n, bool)

    def step(self, commands: np.ndarray, dt: float) -> np.ndarray:
        """Moves every body by its ``(vx, vy, omega)`` for ``dt``; returns which were blocked."""
        moved, blocked = step_bodies(self.occupancy, self.poses, commands, dt)
        self.collisions += blocked & ~self._was_blocked
        self._was_blocked = blocked
        self.distance += np.linalg.norm(moved[:, :2] - self.poses[:, :2], axis=1)
        self.poses = moved
        return blocked


def noisy_odometry(commands: np.ndarray, blocked: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    """What the wheels report: the twists they drive (:func:`~sim_fleet._kinematics.wheel_twists`: a
    blocked body's stall) with Gaussian noise."""
    return wheel_twists(commands, blocked) + rng.normal(0, std, commands.shape)


@dataclass
class RobotCounters:
    commands: int = 0
    last_command_s: float = -math.inf
    command: np.ndarray = field(default_factory=lambda: np.zeros(3))


class World:
    """The simulated robots of ``vgm sim``, publishing on ``session``.

    Args:
        config: the configuration (odometry and frame rates).
        db: the map; its model renders the frames.
        starts: (N, 3) start poses; robots are ``robot-0`` ... unless ``robot_ids`` names them.
        encoding: frames as ``gray8`` (lossless, the default) or ``jpeg``.
        rig_yaws_deg: every robot's cameras' mount yaws in degrees (a rig); None: one camera.
    """

    def __init__(self, config, db, starts, *, session, fleet: str = net.DEFAULT_FLEET, robot_ids=None,
                 device: str = "cpu", odometry_noise: float = 0.02, seed: int = 0, encoding: str = "gray8",
                 jpeg_quality: int = 90, command_timeout_s: float = 0.5, truth_hz: float = 10.0,
                 rig_yaws_deg=None):
        import zenoh
        from robot_agent import Limits

        from ._camera import map_camera
        from ._rig import rig_cameras

        if encoding not in wire.FRAME_ENCODINGS:
            raise ValueError(f"frame encoding must be one of {', '.join(wire.FRAME_ENCODINGS)}, got {encoding!r}")
        self.config, self.db, self.fleet = config, db, fleet
        self.bodies = Bodies(db.occupancy, starts)
        n = len(self.bodies.poses)
        self.robot_ids = list(robot_ids or [f"robot-{i}" for i in range(n)])
        if len(self.robot_ids) != n or len(set(self.robot_ids)) != n:
            raise ValueError(f"{n} robots need {n} distinct ids, got {self.robot_ids}")
        for robot_id in self.robot_ids:
            if not wire.is_valid_name(robot_id):
                raise ValueError(f"robot id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {robot_id!r}")
        codes = db.occupancy.code_at(self.bodies.poses[:, :2])
        if np.any(codes != db.occupancy.DRIVABLE):
            bad = [self.robot_ids[i] for i in np.flatnonzero(codes != db.occupancy.DRIVABLE)]
            raise ValueError(f"start poses of {', '.join(bad)} are not on drivable space")
        camera, self.sim = map_camera(db, device=device)
        self.camera = rig_cameras(camera, rig_yaws_deg)
        self.sim.render(self.bodies.poses[:1])  # compiles and loads the kernels before the clock starts
        self.rng = np.random.default_rng(seed)
        self.seed, self.odometry_noise = seed, odometry_noise
        self.encoding, self.jpeg_quality = encoding, int(jpeg_quality)
        self.command_timeout_s = command_timeout_s
        limits = Limits()
        self.max_speed, self.max_yaw_rate = limits.max_speed, limits.max_yaw_rate
        self.truth_every = max(1, round(config.ekf.odometry_hz / truth_hz))
        self.frame_every = max(1, round(config.ekf.odometry_hz / config.ekf.request_hz))
        self.session = session
        self.counters = {robot_id: RobotCounters() for robot_id in self.robot_ids}
        self.bad_commands = 0
        self.refused = collections.Counter()  # bad commands by reason
        self.publishers = {(r, what): session.declare_publisher(net.robot_key(fleet, r, what))
                           for r in self.robot_ids for what in ("camera", "odom", "truth")}
        self.commands_in = session.declare_subscriber(net.robot_key(fleet, "*", "cmd_vel"),
                                                      zenoh.handlers.RingChannel(64 * n))
        self.published = {"frames": 0, "odometry": 0, "truth": 0}

    # --- commands in -----------------------------------------------------------------------------

    def _bad(self, reason: str, error: BaseException | None = None) -> None:
        from robot_agent import count_refusal

        self.bad_commands = count_refusal(self.refused, reason, who="world", error=error, logger=log)

    def _take_commands(self, now_s: float) -> None:
        while (sample := self.commands_in.try_recv()) is not None:
            try:
                self._take_command(sample, now_s)
            except Exception as error:  # noqa: BLE001 (see the module's doc)
                self._bad(f"a command on {sample.key_expr}", error)

    def _take_command(self, sample, now_s: float) -> None:
        from robot_agent import stamp_refusal

        robot_id = net.robot_of(sample.key_expr)
        try:
            command = wire.decode_velocity_command(sample.payload.to_bytes())
        except wire.WireError as error:
            self._bad(f"malformed command on {sample.key_expr}: {error}")
            return
        counters = self.counters.get(robot_id)
        if counters is None or command.robot_id != robot_id:
            self._bad(f"a command of {command.robot_id!r} on {sample.key_expr}: no such robot here")
            return
        if (reason := stamp_refusal("command", command.time_ns, time.time_ns())) is not None:
            self._bad(reason)
            return
        twist = np.array(command.twist)
        speed = math.hypot(twist[0], twist[1])
        if speed > self.max_speed:
            twist[:2] *= self.max_speed / speed
        twist[2] = np.clip(twist[2], -self.max_yaw_rate, self.max_yaw_rate)
        counters.command, counters.last_command_s = twist, now_s
        counters.commands += 1

    def commands(self, now_s: float) -> np.ndarray:
        """(N, 3) the latest command of each robot, zeros where none came for ``command_timeout_s``."""
        return np.array([c.command if now_s - c.last_command_s <= self.command_timeout_s else np.zeros(3)
                         for c in self.counters.values()])

    # --- streams out -----------------------------------------------------------------------------

    def _publish_frames(self, stamp_ns: int, tick: int) -> None:
        import cv2

        from ._rig import render_rig

        views = render_rig(self.sim, self.bodies.poses, self.camera, seed=self.seed * 1_000_003 + tick)
        for robot_id, view in zip(self.robot_ids, views):
            for k, frame in enumerate(view if isinstance(view, list) else [view]):
                h, w = frame.shape
                data = frame if self.encoding == "gray8" else \
                    cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])[1].ravel()
                message = wire.CameraFrame(robot_id, stamp_ns, w, h, self.encoding, data, seq=tick // self.frame_every,
                                           camera=k)
                self.publishers[robot_id, "camera"].put(wire.encode_camera_frame(message))
                self.published["frames"] += 1

    def run(self, seconds: float, *, stop: threading.Event | None = None) -> dict:
        """Runs for ``seconds`` of wall time (0: until ``stop``); returns the summary."""
        period_ns = round(1e9 / self.config.ekf.odometry_hz)
        dt = period_ns / 1e9
        epoch_ns, started = time.time_ns(), time.monotonic()
        tick, worst_lag = 0, 0.0
        while (seconds <= 0 or tick * dt < seconds) and not (stop is not None and stop.is_set()):
            lag = time.monotonic() - started - (tick + 1) * dt  # the next tick's state is published at its time
            if lag < 0:
                time.sleep(-lag)
            worst_lag = max(worst_lag, lag)
            now_s = time.monotonic() - started
            self._take_commands(now_s)
            commands = self.commands(now_s)
            blocked = self.bodies.step(commands, dt)
            tick += 1
            stamp_ns = epoch_ns + tick * period_ns
            odometry = noisy_odometry(commands, blocked, self.rng, self.odometry_noise)
            for robot_id, twist in zip(self.robot_ids, odometry):
                message = wire.Odometry(robot_id, stamp_ns, tuple(map(float, twist)), seq=tick)
                self.publishers[robot_id, "odom"].put(wire.encode_odometry(message))
            self.published["odometry"] += len(odometry)
            if tick % self.truth_every == 0:
                for robot_id, pose in zip(self.robot_ids, self.bodies.poses):
                    message = wire.PoseStamped(robot_id, stamp_ns, tuple(map(float, pose)), seq=tick)
                    self.publishers[robot_id, "truth"].put(wire.encode_pose(message))
                self.published["truth"] += len(self.robot_ids)
            if tick % self.frame_every == 0:
                self._publish_frames(stamp_ns, tick)
        return self.summary(tick * dt, worst_lag)

    def summary(self, seconds: float, worst_lag_s: float) -> dict:
        b = self.bodies
        robots = [{"robot_id": r, "commands": c.commands, "distance_m": round(float(d), 3),
                   "collisions": int(k), "final_truth": [round(float(v), 4) for v in pose]}
                  for (r, c), d, k, pose in zip(self.counters.items(), b.distance, b.collisions, b.poses)]
        return {"seconds": round(seconds, 3), "robots": robots, "published": dict(self.published),
                "bad_commands": self.bad_commands, "refused_commands": dict(self.refused),
                "worst_lag_ms": round(worst_lag_s * 1e3, 1)}

    def close(self) -> None:
        for publisher in self.publishers.values():
            publisher.undeclare()
        self.commands_in.undeclare()


def main(config, map_dir, *, robots: int, seconds: float, connect=(), listen=(), fleet: str = net.DEFAULT_FLEET,
         zenoh_config: str | None = None, starts=(), device: str = "cpu", seed: int = 0,
         encoding: str = "gray8", odometry_noise: float = 0.02, rig_yaws_deg=None) -> dict:
    """``vgm sim``: ``robots`` robots for ``seconds`` (0: until SIGTERM or SIGINT); prints and returns
    the summary. Start poses: ``starts`` first, then random template positions. ``rig_yaws_deg``:
    every robot's rig of cameras (mount yaws in degrees), or None (one camera each)."""
    import signal

    from fleet.mapdb import open_map

    from ._routes import routes

    if robots < 1 or len(starts) > robots:
        raise ValueError(f"--robots must be at least 1 and at least the {len(starts)} --start poses")
    db = open_map(map_dir)
    poses = [tuple(s) for s in starts] + [spec.start for spec in routes(db, robots, goals=0, seed=seed)]
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = net.open_session(connect=tuple(connect), listen=tuple(listen), config_file=zenoh_config)
    try:
        world = World(config, db, poses[:robots], session=session, fleet=fleet, device=device, seed=seed,
                      encoding=encoding, odometry_noise=odometry_noise, rig_yaws_deg=rig_yaws_deg)
        log.info("world: %d robots on %s, fleet %r: %s", robots, db.map_id, fleet,
                 ", ".join(f"{r} at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})" for r, p in zip(world.robot_ids, poses)))
        try:
            summary = world.run(seconds, stop=stop)
        finally:
            world.close()
    finally:
        session.close()
    print(json.dumps(summary), flush=True)
    return summary
