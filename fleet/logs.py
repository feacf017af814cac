"""MCAP logs of a robot (or a fleet): what each topic carries, a writer that survives ``kill -9``, a reader.

Every message is JSON with a JSON schema, so any MCAP tool can decode it, and the
visual topics use Foxglove's schemas so the file opens in Foxglove as a pose, an
image or a transform:

=========================  =========================  ==============================================
topic                      schema                     what
=========================  =========================  ==============================================
``/odom``                  ``vgm.Odometry``           body velocity ``vx, vy, omega`` (50 Hz)
``/camera/image``          ``foxglove.CompressedImage``  the frame as JPEG (the 1 Hz request's)
``/vgm/request``           ``vgm.LocalizeRequest``    a request's header and its edges (base64 int16)
``/vgm/reply``             ``vgm.LocalizeReply``      the reply's header
``/robot/pose``            ``foxglove.PoseInFrame``   the fused pose, frame ``map``
``/robot/fused``           ``vgm.FusedPose``          fused pose with its 3 x 3 covariance and the gate's verdicts
``/tf``                    ``foxglove.FrameTransform``  ``map`` -> ``base_link``
``/nav/goal``              ``foxglove.PoseInFrame``   the navigation goal
``/vgm/hypotheses``        ``vgm.Hypotheses``         a searching robot's places and their weights, per frame
``/vgm/commit``            ``vgm.Commit``             where a search settled, and why (share, frames, tests)
``/truth/pose``            ``foxglove.PoseInFrame``   ground truth, when a simulator knows it
=========================  =========================  ==============================================

The file is chunked and zstd-compressed, with the summary and indexes that make
it quick to open; the chunk in progress is closed and written every ``flush_s``
seconds, so a process killed mid-run leaves a file that :func:`read_log` reads
back up to about that long before the kill.
"""

from __future__ import annotations

import base64
import json
import math
import struct
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VECTOR3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUATERNION = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VECTOR3, "orientation": _QUATERNION}}

SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}},
    "foxglove.CompressedImage": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}},
    "foxglove.FrameTransform": {"type": "object", "properties": {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VECTOR3, "rotation": _QUATERNION}},
    "vgm.Odometry": {"type": "object", "properties": {
        "timestamp": _TIME, "vx": {"type": "number"}, "vy": {"type": "number"}, "omega": {"type": "number"}}},
    "vgm.LocalizeRequest": {"type": "object", "properties": {
        "timestamp": _TIME, "header": {"type": "object"},
        "rows": {"type": "string", "contentEncoding": "base64"},
        "offsets": {"type": "string", "contentEncoding": "base64"},
        "orientation": {"type": "string", "contentEncoding": "base64"}}},
    "vgm.LocalizeReply": {"type": "object", "properties": {"timestamp": _TIME, "header": {"type": "object"}}},
    "vgm.FusedPose": {"type": "object", "properties": {
        "timestamp": _TIME, "x": {"type": "number"}, "y": {"type": "number"}, "yaw": {"type": "number"},
        "covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
        "accepted": {"type": "integer"}, "rejected": {"type": "integer"}, "lost": {"type": "boolean"}}},
    "vgm.Hypotheses": {"type": "object", "properties": {
        "timestamp": _TIME, "none": {"type": "number"},
        "places": {"type": "array", "items": {"type": "object", "properties": {
            "id": {"type": "integer"}, "x": {"type": "number"}, "y": {"type": "number"}, "yaw": {"type": "number"},
            "weight": {"type": "number"}, "tests": {"type": "integer"}, "fixes": {"type": "integer"}}}}}},
    "vgm.Commit": {"type": "object", "properties": {
        "timestamp": _TIME, "t_s": {"type": "number"}, "x": {"type": "number"}, "y": {"type": "number"},
        "yaw": {"type": "number"}, "share": {"type": "number"}, "frames": {"type": "integer"},
        "tests": {"type": "integer"}, "fixes": {"type": "integer"}, "places_left": {"type": "integer"},
        "searched_s": {"type": "number"}, "runner_up": {"type": ["object", "null"]}}},
}

TOPICS: dict[str, str] = {
    "/odom": "vgm.Odometry",
    "/camera/image": "foxglove.CompressedImage",
    "/vgm/request": "vgm.LocalizeRequest",
    "/vgm/reply": "vgm.LocalizeReply",
    "/robot/pose": "foxglove.PoseInFrame",
    "/robot/fused": "vgm.FusedPose",
    "/tf": "foxglove.FrameTransform",
    "/nav/goal": "foxglove.PoseInFrame",
    "/truth/pose": "foxglove.PoseInFrame",
    "/vgm/hypotheses": "vgm.Hypotheses",
    "/vgm/commit": "vgm.Commit",
}


def stamp(time_ns: int) -> dict[str, int]:
    return {"sec": int(time_ns // 1_000_000_000), "nsec": int(time_ns % 1_000_000_000)}


def pose_in_frame(time_ns: int, x: float, y: float, yaw: float, frame_id: str = "map") -> dict:
    """A ``foxglove.PoseInFrame`` of a planar pose."""
    return {"timestamp": stamp(time_ns), "frame_id": frame_id,
            "pose": {"position": {"x": float(x), "y": float(y), "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}}


def frame_transform(time_ns: int, x: float, y: float, yaw: float) -> dict:
    return {"timestamp": stamp(time_ns), "parent_frame_id": "map", "child_frame_id": "base_link",
            "translation": {"x": float(x), "y": float(y), "z": 0.0},
            "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def yaw_of(message: dict) -> float:
    """The yaw of a ``foxglove.PoseInFrame`` message."""
    q = message["pose"]["orientation"]
    return 2.0 * math.atan2(q["z"], q["w"])


def array_b64(values: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(values, "<i2").tobytes()).decode()


def b64_array(text: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), "<i2").copy()


class LogWriter:
    """Writes the topics of :data:`TOPICS` to an MCAP file.

    Args:
        path: the file; its folder is created.
        flush_s: the longest a written message waits in memory before it reaches the file.
    """

    def __init__(self, path: str | Path, *, flush_s: float = 0.5, profile: str = "vgm"):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, use_chunking=True, compression=CompressionType.ZSTD)
        self._writer.start(profile=profile, library="panorama-vgm")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence = 0
        self._flush_s = flush_s
        self._flushed_at = time.monotonic()
        self.counts: dict[str, int] = {}

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            if topic not in TOPICS:
                raise ValueError(f"unknown log topic {topic!r}; topics: {', '.join(TOPICS)}")
            name = TOPICS[topic]
            if name not in self._schemas:
                self._schemas[name] = self._writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[name])
        return self._channels[topic]

    def write(self, topic: str, time_ns: int, message: dict[str, Any]) -> None:
        """One message at ``time_ns`` (the log and publish time)."""
        channel = self._channel(topic)
        self._sequence += 1
        self._writer.add_message(channel, int(time_ns), json.dumps(message, separators=(",", ":")).encode(),
                                 int(time_ns), self._sequence)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if time.monotonic() - self._flushed_at >= self._flush_s:
            self._writer.flush()  # closes the chunk in progress: what a kill -9 would lose
            self._flushed_at = time.monotonic()

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_log(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, str, int, dict]]:
    """``(topic, schema name, log time ns, message)`` in file order; a file cut short (a killed
    writer) yields what it holds up to the cut."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels = {}, {}
    with open(path, "rb") as stream:
        records = iter(StreamReader(stream, skip_magic=False).records)
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, struct.error):
                return  # the truncated tail of a killed writer's file
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
            elif isinstance(record, Message) and record.channel_id in channels:
                topic, schema = channels[record.channel_id]
                if topics is None or topic in topics:
                    yield topic, schema, record.log_time, json.loads(record.data)
