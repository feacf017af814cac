"""``RigSource``: a robot with several cameras (a rig), each read by its own :class:`._sources.VideoSource`.

``vgm agent --source camera`` with ``--camera FILE --video SRC`` repeated: camera ``k``'s
``camera.toml`` (its intrinsics and ``yaw_offset_deg``, the mount on the body) goes with video
``k``. The source emits one ``"frame"`` event per moment whose value is a list of one gray frame
per camera, in the rig's order (what :meth:`RobotAgent.on_frame` takes for a rig):

* **files** (videos or image sequences, all of them): frame ``i`` of every file makes moment ``i``,
  stamped with the run's start plus its position in the first file; each reader plays in real
  time from the same start, so their frames ``i`` come together. The files must share their frame
  rate (to 1 %; else a ValueError at the start: frame ``i`` would not be one moment). Of files of
  unequal length the rig stops at the end of the shortest (said in the log at the start); a frame
  a file cannot read leaves its moment without it, and the moment is dropped (``dropped_frames``).
* **devices or URLs** (all of them): once every camera has grabbed a frame since the last moment,
  the newest of each make the next, stamped with the first camera's grab time; a camera that
  stops giving frames ends the rig.

Files and devices do not mix in one rig (a ValueError). Odometry and commands go through the
first camera's reader (its Zenoh ``session``), as with one camera.
"""

from __future__ import annotations

import collections
import logging

import cv2

from fleet import net

from ._query import Camera
from ._sources import Event, Source, SourceStats, VideoSource

log = logging.getLogger(__name__)

FPS_TOLERANCE = 0.01  # files whose frame rates differ by more cannot be paired frame by frame


class RigSource(Source):
    """One robot's cameras, each a :class:`VideoSource` (a device, a file or a URL), as one source.

    Args:
        videos: one device index, file or URL per camera.
        cameras: one :class:`Camera` (or the path of its ``camera.toml``) per video, in the same order.
        robot_id: the robot.
        session, fleet: Zenoh odometry and commands, through the first camera's reader (optional).

    Raises:
        ValueError: fewer than two cameras, unequal numbers of videos and cameras, files mixed
            with devices, files of different frame rates, or any reader's own errors.
    """

    kind = "camera"

    def __init__(self, videos, cameras, *, robot_id: str = "camera-0", session=None,
                 fleet: str = net.DEFAULT_FLEET):
        super().__init__(robot_id)
        videos, cameras = list(videos), list(cameras)
        if len(videos) != len(cameras):
            raise ValueError(f"a rig needs one --camera per --video: {len(cameras)} cameras, {len(videos)} videos")
        if len(videos) < 2:
            raise ValueError("a rig has at least two cameras (one camera is a VideoSource)")
        self.readers: list[VideoSource] = []
        try:
            for k, (video, camera) in enumerate(zip(videos, cameras)):
                self.readers.append(VideoSource(video, camera, robot_id=robot_id, fleet=fleet,
                                                session=session if k == 0 else None))
            self.is_file = self._check_pairing()
        except BaseException:
            self.close()
            raise
        self.cameras: list[Camera] = [r.camera for r in self.readers]
        self.camera = self.cameras[0]
        self.has_base = self.readers[0].has_base
        self.waiting = [collections.deque() for _ in self.readers]  # frames not in a moment yet, per camera
        self.unpaired = 0  # frames dropped for want of the other cameras' frames of their moment

    def _check_pairing(self) -> bool:
        """True for a rig of files (checked: one frame rate; unequal lengths are logged), False for devices."""
        files = [r.is_file for r in self.readers]
        names = ", ".join(r.name for r in self.readers)
        if any(files) and not all(files):
            raise ValueError(f"a rig's videos must be all files or all devices/URLs, got {names}: a file's "
                             "frames cannot be paired with a live camera's")
        if not all(files):
            return False
        rates = [r.fps for r in self.readers]
        if any(not fps > 0 for fps in rates) or max(rates) > min(rates) * (1 + FPS_TOLERANCE):
            raise ValueError(f"a rig's files must have one frame rate to be paired frame by frame: {names} are "
                             f"{', '.join(f'{fps:g}' for fps in rates)} fps (re-encode them at one rate)")
        counts = [int(r.capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0) for r in self.readers]
        if min(counts) > 0 and max(counts) != min(counts):
            log.warning("%s: the rig's files have %s frames: it stops at the end of the shortest (%d frames, "
                        "%.1f s)", self.robot_id, ", ".join(map(str, counts)), min(counts), min(counts) / rates[0])
        return True

    @property
    def finished(self) -> bool:
        """A camera whose reader ended and whose frames are all used: no moment can be complete again."""
        return any(r.finished and not w for r, w in zip(self.readers, self.waiting))

    def start(self, epoch_ns: int) -> None:
        for reader in self.readers:
            reader.start(epoch_ns)

    def poll(self) -> list[Event]:
        events = []
        for reader, waiting in zip(self.readers, self.waiting):
            for event in reader.poll():
                (waiting.append if event.kind == "frame" else events.append)(event)
        moments = self._file_moments() if self.is_file else self._live_moments()
        self.stats.frames += len(moments)
        self._merge_stats()
        events += moments
        events.sort(key=lambda e: e.time_ns)
        return events

    def _file_moments(self) -> list[Event]:
        """Frame ``i`` of every file: heads of one stamp (to half a frame) make a moment; an older head
        than the newest (its moment lacks a camera's frame) is dropped."""
        half_ns = 0.5e9 / self.readers[0].fps
        moments = []
        while all(self.waiting):
            heads = [w[0].time_ns for w in self.waiting]
            newest = max(heads)
            if newest - min(heads) <= half_ns:
                got = [w.popleft() for w in self.waiting]
                moments.append(Event("frame", got[0].time_ns, [e.value for e in got]))
                continue
            for w, t in zip(self.waiting, heads):
                if newest - t > half_ns:
                    w.popleft()
                    self.unpaired += 1
        return moments

    def _live_moments(self) -> list[Event]:
        """Once every camera has a new frame: the newest of each, the older ones dropped."""
        if not all(self.waiting):
            return []
        got = [w[-1] for w in self.waiting]
        self.unpaired += sum(len(w) - 1 for w in self.waiting)
        for w in self.waiting:
            w.clear()
        return [Event("frame", got[0].time_ns, [e.value for e in got])]

    def _merge_stats(self) -> None:
        """The rig's counts: its moments as frames, the first reader's odometry and commands, every
        reader's bad and dropped frames."""
        stats = SourceStats(frames=self.stats.frames, odometry=self.readers[0].stats.odometry,
                            commands=self.readers[0].stats.commands)
        for reader in self.readers:
            stats.bad_messages += reader.stats.bad_messages
            stats.dropped_frames += reader.stats.dropped_frames
            stats.reasons.update(reader.stats.reasons)
        stats.dropped_frames += self.unpaired
        self.stats = stats

    def command(self, time_ns: int, twist) -> None:
        self.readers[0].command(time_ns, twist)
        self._merge_stats()

    def publish_pose(self, time_ns: int, pose, covariance) -> None:
        self.readers[0].publish_pose(time_ns, pose, covariance)

    def close(self) -> None:
        for reader in self.readers:
            reader.close()

