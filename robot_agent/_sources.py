"""Camera and odometry sources that feed :class:`RobotAgent` s on the wall clock.

Sources (each one robot's; several run in one process, one thread: :func:`._live.run_live`):

* :class:`ZenohSource`: the streams of ``vgm sim`` (or of a real robot that publishes
  them): camera frames on ``vgm/<fleet>/robot/<id>/camera``, odometry on ``.../odom``, the
  true pose on ``.../truth``; the agent's commands go back on ``.../cmd_vel`` and its fused
  pose on ``.../pose`` (wire kinds 3-6, :mod:`fleet.wire`). A rig's frames come one message
  per camera (its ``camera`` index), joined by their stamp into one event.
* :class:`VideoSource`: ``cv2.VideoCapture`` on a device index, a file or a URL, with the
  intrinsics of a ``camera.toml``. Odometry comes from Zenoh (``.../odom``) when a session
  is given, and commands then go to ``.../cmd_vel`` for the base that publishes it. Without
  one the EKF runs on the fixes alone (a constant-velocity prediction between them) and
  **no navigation commands are sent**: the camera has no base to drive. That mode is weak:
  the 95 % ellipse passes 2 m between 1 Hz fixes, so the gate lets a look-alike view in
  (``tests/test_sources.py`` measures it); give the odometry of a base where there is one.
  Several cameras on one robot (a rig) are one :class:`._rig.RigSource` over one reader each.
* :class:`Ros2Source`: a ROS 2 robot over rmw_zenoh (:mod:`._ros2`): Odometry, Image,
  CameraInfo and ``initialpose`` in its namespace; the fused pose out as ``amcl_pose`` and ``/tf``.
* ``vgm agent --source sim`` (everything in one process) stays in :mod:`sim_fleet._drive`.

Time: every source stamps in Unix ns (a file's frames: the run's start plus the frame's
position in the file, paced in real time); the agent's loop refuses events stamped outside a
window of this host's clock (:func:`._ranges.stamp_refusal`). Bad messages and unreadable frames
are dropped and counted by reason (``SourceStats.reasons``), logged (the first few, then every
100th). No message may raise out of a source: each is decoded under its decoder's own error type,
and anything else it raises (a bug) is counted as ``internal error (<type>)``, its traceback logged
the first time (:func:`._ranges.count_refusal`). Compressed frames are decoded only once their
header says the size their message says (:func:`fleet.images.decode_gray`).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fleet import images, net, wire

from ._query import Camera, load_camera
from ._ranges import LOG_FIRST, STAMP_AHEAD_S, count_refusal
from ._ros2 import Ros2Link

log = logging.getLogger(__name__)

RING = {"camera": 4, "odom": 512, "truth": 16}  # samples kept per subscriber between two polls
RIG_PENDING = 8  # a rig's moments waiting for their last cameras


@dataclass(frozen=True)
class Event:
    kind: str  # "odom" ((3,) twist), "frame" ((h, w) uint8 gray; a rig: a list, one per camera), "camera" (a Camera),
    # "initial_pose" ((pose, cov)), "reinitialize" and "request_fix" (None: ROS 2 services asked for them)
    time_ns: int  # Unix ns
    value: object


@dataclass
class SourceStats:
    frames: int = 0
    odometry: int = 0
    commands: int = 0
    bad_messages: int = 0  # messages refused, of every reason
    dropped_frames: int = 0
    reasons: collections.Counter = field(default_factory=collections.Counter)  # refused messages by reason


class Source:
    """What :func:`run_live` asks of a source; this base is a source that never says anything."""

    kind = "none"
    has_base = False  # commands are sent (:meth:`command`)

    def __init__(self, robot_id: str):
        if not wire.is_valid_name(robot_id):
            raise ValueError(f"robot id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {robot_id!r}")
        self.robot_id = robot_id
        self.stats = SourceStats()
        self.truth: np.ndarray | None = None  # the latest true pose, where the source knows it
        self.truth_time_ns = 0

    @property
    def finished(self) -> bool:
        """Nothing more will come (a file that ended)."""
        return False

    def start(self, epoch_ns: int) -> None:
        """The run begins at ``epoch_ns`` (Unix ns)."""

    def poll(self) -> list[Event]:
        """The events that came since the last call, oldest first."""
        return []

    def command(self, time_ns: int, twist) -> None:
        """The agent's velocity command for the base."""

    def publish_pose(self, time_ns: int, pose, covariance) -> None:
        """The agent's fused pose, for whoever listens."""

    def publish_hypotheses(self, time_ns: int, poses) -> None:
        """While the agent searches: the (3,) poses of its hypotheses, for whoever looks."""

    def close(self) -> None:
        pass

    def bad(self, reason: str, error: BaseException | None = None) -> None:
        """Counts under its reason and logs (the first few, then every 100th; an unexpected ``error``
        once per reason, with its traceback) a message or frame that was dropped."""
        self.stats.bad_messages = count_refusal(self.stats.reasons, reason, who=self.robot_id, error=error,
                                                logger=log)


class _RobotStreams:
    """The Zenoh side of one robot: ring-buffered subscribers polled from the runner's thread
    (no Python thread per subscriber), and publishers."""

    def __init__(self, session, fleet: str, robot_id: str, *, listen: tuple[str, ...], speak: tuple[str, ...],
                 cameras: int = 1):
        import zenoh

        ring = dict(RING, camera=RING["camera"] * cameras)  # a rig's frames of one moment come together
        self.subscribers = {what: session.declare_subscriber(net.robot_key(fleet, robot_id, what),
                                                             zenoh.handlers.RingChannel(ring[what]))
                            for what in listen}
        self.publishers = {what: session.declare_publisher(net.robot_key(fleet, robot_id, what)) for what in speak}
        self.seq = collections.Counter()

    def drain(self, what: str) -> list[bytes]:
        subscriber, got = self.subscribers[what], []
        while (sample := subscriber.try_recv()) is not None:
            got.append(sample.payload.to_bytes())
        return got

    def put(self, what: str, message: bytes) -> None:
        self.publishers[what].put(message)
        self.seq[what] += 1

    def close(self) -> None:
        for entity in [*self.subscribers.values(), *self.publishers.values()]:
            entity.undeclare()
        self.subscribers, self.publishers = {}, {}


def _decode(source: Source, decode, payload: bytes):
    """``decode(payload)`` for ``source``'s robot, or None (counted and logged) when it is bad: the
    decoder's :class:`~fleet.wire.WireError`, or whatever else it raises (a bug: one message must not
    end every robot's loop)."""
    what = decode.__name__.removeprefix("decode_")
    try:
        message = decode(payload)
    except wire.WireError as error:
        source.bad(f"malformed {what}: {error}")
        return None
    except Exception as error:  # noqa: BLE001 (see the docstring)
        source.bad(f"decoding a {what}", error)
        return None
    if message.robot_id != source.robot_id:
        source.bad(f"robot mismatch: a message of {message.robot_id!r} on {source.robot_id!r}'s key")
        return None
    return message


class _ZenohOdometry:
    """Mixin: odometry from ``.../odom``, commands to ``.../cmd_vel``, the fused pose to ``.../pose``."""

    streams: _RobotStreams

    def _odometry_events(self) -> list[Event]:
        events = []
        for payload in self.streams.drain("odom"):
            odom = _decode(self, wire.decode_odometry, payload)
            if odom is not None:
                self.stats.odometry += 1
                events.append(Event("odom", odom.time_ns, np.array(odom.twist, np.float64)))
        return events

    def command(self, time_ns: int, twist) -> None:
        message = wire.VelocityCommand(self.robot_id, int(time_ns), tuple(float(v) for v in twist),
                                       seq=self.streams.seq["cmd_vel"])
        self.streams.put("cmd_vel", wire.encode_velocity_command(message))
        self.stats.commands += 1

    def publish_pose(self, time_ns: int, pose, covariance) -> None:
        message = wire.PoseStamped(self.robot_id, int(time_ns), tuple(float(v) for v in pose), source="fused",
                                   covariance=np.asarray(covariance), seq=self.streams.seq["pose"])
        self.streams.put("pose", wire.encode_pose(message))


def check_frame_size(width: int, height: int, camera: Camera, where: str) -> bool:
    """True if a ``width`` x ``height`` frame must be resized to the calibration, False if it has its
    size; a ValueError when its aspect ratio differs (the intrinsics would not describe it)."""
    if (width, height) == (camera.width, camera.height):
        return False
    if abs(width * camera.height - height * camera.width) <= 0.01 * width * camera.height:
        return True  # the same view scaled (a camera at another resolution): resized to the calibration
    raise ValueError(f"{where}: frames are {width} x {height} px, the calibration is {camera.width} x "
                     f"{camera.height} px (another aspect ratio: calibrate this resolution)")


def to_gray(image: np.ndarray, camera: Camera, where: str) -> np.ndarray:
    """A BGR(A) or gray uint8 frame -> gray at the calibration size; ValueError on a size that does not
    fit, or another kind of image."""
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise ValueError(f"{where}: frames must be 8-bit gray, BGR or BGRA, got {image.dtype} {image.shape}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if check_frame_size(image.shape[1], image.shape[0], camera, where):
        image = cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return image


class ZenohSource(_ZenohOdometry, Source):
    """One simulated (``vgm sim``) or networked robot's camera, odometry and truth over Zenoh.

    A rig (``camera`` a list) takes frame messages with ``camera`` indices 0..K-1 and gives one
    event per stamp once every camera's frame of it has come (a list, in camera order); a moment
    still missing a camera when a newer one is complete is dropped (``dropped_frames``). A frame
    of a camera index the robot does not have is bad (a rig seen by a one-camera agent).

    Args:
        session: an open Zenoh session (shared by all the robots of a process).
        fleet: the fleet's name in the keys.
        robot_id: the robot.
        camera: its calibration, or a rig's (a list, each with its ``yaw_offset_rad``): frames of
            another size are resized if the aspect ratio matches, else dropped as bad.
    """

    kind = "zenoh"
    has_base = True

    def __init__(self, session, fleet: str, robot_id: str, camera: Camera | list[Camera]):
        super().__init__(robot_id)
        self.cameras = list(camera) if isinstance(camera, (list, tuple)) else [camera]
        self.camera = self.cameras[0]
        self.rig = isinstance(camera, (list, tuple))
        self.moments: dict[int, dict[int, np.ndarray]] = {}  # a rig's stamp -> camera index -> frame
        self.streams = _RobotStreams(session, fleet, robot_id, listen=("camera", "odom", "truth"),
                                     speak=("cmd_vel", "pose"), cameras=len(self.cameras))

    def poll(self) -> list[Event]:
        events = self._odometry_events()
        for payload in self.streams.drain("camera"):
            frame = _decode(self, wire.decode_camera_frame, payload)
            if frame is not None and frame.camera >= len(self.cameras):
                self.bad(f"camera index: a frame of camera {frame.camera}, this robot has {len(self.cameras)} "
                         "(vgm agent --cameras)")
                continue
            image = None if frame is None else self._image(frame)
            if image is None:
                continue
            if not self.rig:
                self.stats.frames += 1
                events.append(Event("frame", frame.time_ns, image))
            else:
                self.moments.setdefault(frame.time_ns, {})[frame.camera] = image
        events += self._rig_events()
        for payload in self.streams.drain("truth"):
            truth = _decode(self, wire.decode_pose, payload)
            if truth is not None and (ahead_s := (truth.time_ns - time.time_ns()) / 1e9) > STAMP_AHEAD_S:
                self.bad(f"truth ahead: a truth stamped {ahead_s:.3g} s ahead of this host's clock would hide "
                         f"every later one (at most {STAMP_AHEAD_S:g} s)")
            elif truth is not None and truth.time_ns >= self.truth_time_ns:
                self.truth, self.truth_time_ns = np.array(truth.pose), truth.time_ns
        events.sort(key=lambda e: e.time_ns)
        return events

    def _rig_events(self) -> list[Event]:
        """A rig's complete moments as frame events; the incomplete ones before them dropped."""
        complete = [t for t, got in self.moments.items() if len(got) == len(self.cameras)]
        last = max(complete, default=-1)
        events = []
        for t in sorted(self.moments):
            if t > last and len(self.moments) <= RIG_PENDING:
                break
            got = self.moments.pop(t)
            if len(got) < len(self.cameras):
                self.stats.dropped_frames += 1
                if self.stats.dropped_frames <= LOG_FIRST or self.stats.dropped_frames % 100 == 0:
                    log.warning("%s: a rig moment without all its %d cameras (got %s): dropped", self.robot_id,
                                len(self.cameras), sorted(got))
                continue
            self.stats.frames += 1
            events.append(Event("frame", t, [got[k] for k in range(len(self.cameras))]))
        return events

    def _image(self, frame: wire.CameraFrame) -> np.ndarray | None:
        image = frame.data
        if frame.encoding == "jpeg":  # decoded only once its header says the frame's size (a bomb's does not)
            try:
                image = images.decode_gray(frame.data, width=frame.width, height=frame.height)
            except images.ImageError as error:
                self.bad(f"bad jpeg: {error}")
                return None
        try:
            return to_gray(image, self.cameras[frame.camera], f"{self.robot_id} camera topic")
        except ValueError as error:
            self.bad(f"frame size: {error}")
            return None

    def close(self) -> None:
        self.streams.close()


class VideoSource(_ZenohOdometry, Source):
    """Frames from ``cv2.VideoCapture``: a device index (``0`` or ``"0"``), a video file or a URL.

    Frames become grayscale at the calibration's size (a frame of the same aspect ratio is
    resized; another aspect ratio is a ValueError). A device or URL's frame is stamped when
    it is grabbed, and only the latest waits for the agent; a file plays in real time, each
    frame stamped with the run's start plus its position in the file, and the source
    finishes cleanly at its end.

    Without ``session`` there is no odometry: the EKF runs on the fixes alone and no
    navigation commands are sent. With one, odometry comes from ``vgm/<fleet>/robot/<id>/odom``
    and commands go to ``.../cmd_vel`` (a real base that speaks the wire protocol).

    Args:
        video: device index, file path or URL.
        camera: a :class:`Camera` or the path of its ``camera.toml``.
        robot_id: the robot.
        session, fleet: Zenoh odometry and commands (optional).

    Raises:
        ValueError: the calibration is missing or wrong, the video cannot be opened or gives no
            frame, or its frames do not fit the calibration.
    """

    kind = "camera"

    def __init__(self, video, camera: Camera | str | Path, *, robot_id: str = "camera-0", session=None,
                 fleet: str = net.DEFAULT_FLEET):
        super().__init__(robot_id)
        self.camera = camera if isinstance(camera, Camera) else load_camera(camera)[0]
        if isinstance(video, str) and video.isdigit():
            video = int(video)
        self.name = f"video {video!r}"
        # A file, or an image sequence (frame_%04d.png): played in real time; a device or URL: live.
        self.is_file = isinstance(video, (str, Path)) and (Path(video).is_file() or "%" in str(video))
        if isinstance(video, (str, Path)) and not self.is_file and "://" not in str(video):
            raise ValueError(f"cannot open {self.name}: no such file (a device index or a URL also work)")
        self.capture = cv2.VideoCapture(video if isinstance(video, int) else str(video))
        if not self.capture.isOpened():
            raise ValueError(f"cannot open {self.name}: OpenCV's VideoCapture refused it")
        if isinstance(video, int):  # ask a device for the calibrated size; check what it gives
            self.capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.camera.width)
            self.capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.camera.height)
        self.fps = self.capture.get(cv2.CAP_PROP_FPS) or 0.0
        ok, image = self.capture.read()
        if not ok or image is None:
            self.capture.release()
            raise ValueError(f"{self.name} opened but gave no frame")
        try:
            first = to_gray(image, self.camera, self.name)
        except ValueError:
            self.capture.release()
            raise
        self._pending = (self._position_ns(0), first)
        self.has_base = session is not None
        self.streams = None if session is None else _RobotStreams(session, fleet, robot_id, listen=("odom",),
                                                                   speak=("cmd_vel", "pose"))
        self._frames: collections.deque = collections.deque(maxlen=None if self.is_file else 2)
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def finished(self) -> bool:
        return self._done.is_set() and not self._frames

    def start(self, epoch_ns: int) -> None:
        if not self.is_file:
            self._pending = None  # a live source's first frame (read to check it) is stale by now
        self._thread = threading.Thread(target=self._read, args=(epoch_ns,), name=f"video-{self.robot_id}",
                                        daemon=True)
        self._thread.start()

    def _position_ns(self, index: int) -> int:
        """A file frame's time from the start of the file, just after it was read."""
        ms = self.capture.get(cv2.CAP_PROP_POS_MSEC)
        if (ms <= 0 and index > 0) or not math.isfinite(ms):
            ms = 1e3 * index / self.fps if self.fps > 0 else 1e3 * index / 30.0
        return int(round(ms * 1e6))

    def _read(self, epoch_ns: int) -> None:
        index = 0
        try:
            while not self._stop.is_set():
                if self._pending is not None:
                    position_ns, image = self._pending
                    self._pending = None
                    stamp = epoch_ns + position_ns if self.is_file else time.time_ns()
                else:
                    if not self.capture.grab():
                        if not self.is_file:
                            log.warning("%s: %s stopped giving frames", self.robot_id, self.name)
                        break
                    index += 1
                    stamp = time.time_ns()
                    ok, image = self.capture.retrieve()
                    if not ok or image is None:
                        self.bad(f"unreadable frame: {self.name} frame {index}")
                        continue
                    if self.is_file:
                        stamp = epoch_ns + self._position_ns(index)
                try:
                    gray = to_gray(image, self.camera, self.name)
                except ValueError as error:  # a stream that changed its size on the way
                    self.bad(f"frame size: {error}")
                    continue
                except cv2.error as error:
                    self.bad(f"unreadable frame: {self.name} frame {index}: {str(error).strip()[:200]}")
                    continue
                except Exception as error:  # noqa: BLE001 (one frame must not end the camera: counted)
                    self.bad(f"{self.name} frame {index}", error)
                    continue
                if self.is_file:  # real time: wait until the frame's moment has come
                    while not self._stop.is_set() and time.time_ns() < stamp:
                        time.sleep(min(0.05, (stamp - time.time_ns()) / 1e9))
                if len(self._frames) == self._frames.maxlen:
                    self.stats.dropped_frames += 1
                self._frames.append(Event("frame", stamp, gray))
        except cv2.error as error:
            log.error("%s: %s failed: %s", self.robot_id, self.name, error)
        finally:
            self._done.set()

    def poll(self) -> list[Event]:
        events = [] if self.streams is None else self._odometry_events()
        while self._frames:
            events.append(self._frames.popleft())
            self.stats.frames += 1
        events.sort(key=lambda e: e.time_ns)
        return events

    def command(self, time_ns: int, twist) -> None:
        if self.streams is not None:
            super().command(time_ns, twist)

    def publish_pose(self, time_ns: int, pose, covariance) -> None:
        if self.streams is not None:
            super().publish_pose(time_ns, pose, covariance)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.capture.release()
        if self.streams is not None:
            self.streams.close()


class Ros2Source(Source):
    """A ROS 2 robot over rmw_zenoh through a :class:`._ros2.Ros2Link` (``options``: namespace, domain, frames).
    Its camera comes from CameraInfo; its own stack drives it.

    Frames stamped before the first CameraInfo are dropped and counted. Image and CameraInfo come on
    two topics, so an image may arrive just before the CameraInfo of its stamp: a frame that comes
    while no CameraInfo has is held (up to :data:`HOLD_S`) and judged by its stamp once one comes."""

    kind = "ros2"
    HOLD_S = 1.0  # how long a frame waits for the first CameraInfo (wall clock)

    def __init__(self, session, robot_id: str, **options):
        super().__init__(robot_id)
        self.link = Ros2Link(session, on_bad=self.bad, **options)
        self.has_base = self.link.search_turn  # the search may turn it (cmd_vel); Nav2 drives it
        self.camera: Camera | None = None  # the one the agent was told of
        self.held: collections.deque = collections.deque()  # (stamp ns, frame, when it came): no CameraInfo yet

    def poll(self) -> list[Event]:
        events, now = [], time.monotonic()
        try:
            drained = self.link.drain()
        except Exception as error:  # noqa: BLE001 (the link reads each message under its own guard; a bug)
            self.bad(f"{self.link.namespace} topics", error)
            drained = []
        for kind, time_ns, value in drained:
            if kind == "frame":
                self.held.append((time_ns, value, now))
            else:
                self.stats.odometry += kind == "odom"
                events.append(Event(kind, time_ns, value))
        while self.held and (self.link.camera is not None or now - self.held[0][2] > self.HOLD_S or
                             len(self.held) > 4):
            time_ns, frame, _ = self.held.popleft()
            if self.link.camera is None or time_ns < self.link.camera_since_ns:
                self.bad("no camera_info yet: a frame without its calibration")
                continue
            if self.link.camera is not self.camera:
                self.camera = self.link.camera
                events.append(Event("camera", time_ns, self.camera))
            try:
                events.append(Event("frame", time_ns, to_gray(frame, self.camera, f"{self.link.namespace} image")))
            except ValueError as error:
                self.bad(f"frame size: {error}")
                continue
            except cv2.error as error:  # the camera's size is bounded (._ranges.camera_refusal): a bug
                self.bad(f"{self.link.namespace} image", error)
                continue
            self.stats.frames += 1
        events.sort(key=lambda event: event.time_ns)  # held frames before newer odometry
        return events

    def publish_pose(self, time_ns: int, pose, covariance) -> None:
        self.link.publish_pose(time_ns, pose, covariance)

    def publish_hypotheses(self, time_ns: int, poses) -> None:
        self.link.publish_hypotheses(time_ns, poses)

    def command(self, time_ns: int, twist) -> None:
        self.link.command(twist)

    def close(self) -> None:
        self.link.close()
