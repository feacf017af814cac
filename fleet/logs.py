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
``/vgm/filter``            ``vgm.FilterEvent``        what changed the EKF besides odometry and fixes: a
                                                      (re)start with its pose and spread, a prediction
                                                      without odometry, a frame too bare to ask about
``/truth/pose``            ``foxglove.PoseInFrame``   ground truth, when a simulator knows it
=========================  =========================  ==============================================

A log may also carry ROS 2 channels (:meth:`LogWriter.write_ros2`: CDR with ``ros2msg`` schemas, what
``ros2 bag`` writes), which Foxglove shows beside the JSON ones; the readers here skip them. ``ros2
bag`` and rosbags read one serialization format per file only (rosbag2 refuses "topics with
different rwm serialization format", rosbags any schema but ``ros2msg``/``ros2idl``), so
:func:`fleet.ros2.export_ros2_bag` copies a log's ROS 2 channels to a file of their own for them.

Times are Unix ns (so Foxglove shows when the run happened): the robot's clock is
seconds since the run's start, and a message at robot time ``t`` is logged at
``start_time_ns + round(t * 1e9)`` (:func:`log_time_ns`; :func:`robot_time_s` inverts it).

Each log holds a metadata record :data:`RUN_METADATA` (all values strings): ``robot_id``,
``map_id``, ``software_version``, ``config_preset`` (the preset the configuration equals, or
``custom``), ``config_sha256``, ``config`` (the whole configuration as JSON), ``start_time_ns``,
``start_time`` (ISO 8601, UTC), ``initial_pose`` (JSON, ``null`` for a robot that searched) and
``log_format``; :func:`read_metadata` reads it. With it and ``/vgm/filter``, ``vgm play``
runs the EKF exactly as the run did.

The file is chunked and zstd-compressed, with the summary and indexes that make
it quick to open; the chunk in progress is closed and written every ``flush_s``
seconds, so a process killed mid-run leaves a file that :func:`read_log` reads
back up to about that long before the kill. :func:`read_robot_log` reads one
robot's log into arrays (for drawing and comparing).

A log is read as input from outside: each record within :data:`MAX_RECORD_BYTES`, a
chunk decompressed only when its declared size is within that and
:data:`MAX_COMPRESSION_RATIO` times its compressed size, and never past it, its CRC
checked; each JSON message an object. Anything else before the file's end is a
:class:`LogFormatError` naming the file and the record (a cut tail is no error).
"""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

if TYPE_CHECKING:
    from fleet.mapdb import MapDatabase

log = logging.getLogger(__name__)

RUN_METADATA = "vgm.run"  # the name of each log's metadata record
LOG_FORMAT = "2"  # 2: wall-clock times, the run metadata and /vgm/filter; 1 (no metadata): a clock from 0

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
    "vgm.FilterEvent": {"type": "object", "properties": {
        "timestamp": _TIME, "event": {"type": "string", "enum": ["start", "advance", "saw_nothing"]},
        "t_s": {"type": "number"},
        "pose": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "std": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}}},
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
    "/vgm/filter": "vgm.FilterEvent",
}


def log_time_ns(start_time_ns: int, time_s: float) -> int:
    """The Unix ns log time of robot time ``time_s`` (seconds since the run's start at ``start_time_ns``)."""
    return int(start_time_ns) + int(round(time_s * 1e9))


def robot_time_s(start_time_ns: int, log_time: int) -> float:
    """The robot time (seconds since the run's start) of a log time: :func:`log_time_ns` inverted."""
    return (int(log_time) - int(start_time_ns)) / 1e9


def run_metadata(*, robot_id: str, map_id: str, config, start_time_ns: int, initial_pose=None) -> dict[str, str]:
    """The :data:`RUN_METADATA` record of a robot's log (see the module doc); ``config`` a
    :class:`fleet.config.Config`."""
    import dataclasses
    import datetime
    import hashlib

    from fleet import __version__

    text = json.dumps(dataclasses.asdict(config), sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode()).hexdigest()
    started = datetime.datetime.fromtimestamp(start_time_ns / 1e9, datetime.timezone.utc)
    return {"robot_id": str(robot_id), "map_id": str(map_id), "software_version": __version__,
            "config_preset": _preset_of(digest), "config_sha256": digest, "config": text,
            "start_time_ns": str(int(start_time_ns)), "start_time": started.isoformat(timespec="milliseconds"),
            "initial_pose": json.dumps(None if initial_pose is None else [float(v) for v in initial_pose]),
            "log_format": LOG_FORMAT}


_PRESET_DIGESTS: dict[str, str] = {}


def _preset_of(digest: str) -> str:
    """The name of the preset in ``configs/`` whose configuration hashes to ``digest``, else ``custom``."""
    import dataclasses
    import hashlib

    from fleet.config import ConfigError, load_config, preset_names

    if not _PRESET_DIGESTS:
        for name in preset_names():
            try:
                text = json.dumps(dataclasses.asdict(load_config(name)), sort_keys=True, separators=(",", ":"))
            except ConfigError:
                continue  # a preset that does not load is nobody's configuration
            _PRESET_DIGESTS.setdefault(hashlib.sha256(text.encode()).hexdigest(), name)
    return _PRESET_DIGESTS.get(digest, "custom")


def config_of(metadata: Mapping[str, str]):
    """The :class:`fleet.config.Config` a log's run had (from its :data:`RUN_METADATA`), or None when
    the log does not hold one.

    The logged configuration passes the checks of :func:`fleet.config.load_config` (each key's
    range included) before anything uses it.

    Raises:
        fleet.config.ConfigError: the logged configuration is not a JSON object of tables, or does
            not fit this version's schema or a key's range (the message names the key and range).
    """
    from fleet.config import ConfigError, load_config

    if "config" not in metadata:
        return None
    try:
        sections = _json_message(metadata["config"], "the run metadata's config")
    except LogFormatError as error:
        raise ConfigError(str(error)) from None
    return load_config().replace(**sections)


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
    """Writes the topics of :data:`TOPICS` (and ROS 2 topics: :meth:`write_ros2`) to an MCAP file.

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
        self._ros2_channels: dict[str, tuple[int, str]] = {}  # ROS 2 topic -> its channel and message type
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
        self._add(self._channel(topic), topic, time_ns, json.dumps(message, separators=(",", ":")).encode())

    def write_ros2(self, topic: str, type_name: str, time_ns: int, message) -> None:
        """One ROS 2 message (a :mod:`fleet.ros2` message of ``type_name``, e.g. ``nav_msgs/msg/Odometry``)
        on ``topic`` (fully qualified, not one of :data:`TOPICS`) at ``time_ns``, in CDR on a channel
        of the ``ros2`` MCAP profile: its schema the ``ros2msg`` definition, as ``ros2 bag`` writes it."""
        from fleet._ros2_messages import OFFERED_QOS_YAML, message_definition, serialize, type_hash

        channel, known = self._ros2_channels.get(topic, (None, None))
        if channel is None:
            if topic in TOPICS or not (isinstance(topic, str) and topic.startswith("/")):
                raise ValueError(f"a ROS 2 log topic is fully qualified and not one of the JSON topics "
                                 f"({', '.join(TOPICS)}), got {topic!r}")
            definition = message_definition(type_name)  # also refuses an unknown type
            if type_name not in self._schemas:
                self._schemas[type_name] = self._writer.register_schema(
                    name=type_name, encoding="ros2msg", data=definition.encode())
            channel = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
                metadata={"offered_qos_profiles": OFFERED_QOS_YAML, "topic_type_hash": type_hash(type_name)})
            self._ros2_channels[topic] = channel, type_name
            known = type_name
        if known != type_name:
            raise ValueError(f"log topic {topic!r} carries {known}, not {type_name}")
        self._add(channel, topic, time_ns, serialize(message, type_name))

    def _add(self, channel: int, topic: str, time_ns: int, data: bytes) -> None:
        self._sequence += 1
        self._writer.add_message(channel, int(time_ns), data, int(time_ns), self._sequence)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if time.monotonic() - self._flushed_at >= self._flush_s:
            self._writer.flush()  # closes the chunk in progress: what a kill -9 would lose
            self._flushed_at = time.monotonic()

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """A metadata record ``name`` of string keys and values (e.g. :data:`RUN_METADATA`)."""
        if not name:
            raise ValueError("a metadata record needs a name")
        bad = [k for k, v in values.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise ValueError(f"metadata {name!r}: keys and values must be strings, not {bad[0]!r}: "
                             f"{values[bad[0]]!r}")
        self._writer.add_metadata(name, dict(values))

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LogFormatError(ValueError):
    """A log that does not read: a record that breaks the MCAP format or a bound of :func:`read_log`
    (a bomb of a chunk, a corrupt frame, a message that is not a JSON object); the text names the file
    and the record."""


# What our writer ever writes, with a margin. mcap's Writer closes a chunk at 1 MiB of records
# (chunk_size), or holds one message larger than that (a camera frame is about 100 KB of base64), and
# a record is a chunk or smaller: 64 times that is room for any log of ours, and no allocation a
# 33 KB file may ask for.
MAX_RECORD_BYTES = 64 << 20  # a record's length field, and a chunk's declared uncompressed size
# Our chunks compress 11 to 12 times (1,542 chunks of the tests' and the demo's logs, and an idle
# robot's odometry: 12.2); zstd reaches 32,000 times on runs of one byte, which no log holds. A chunk
# up to the writer's own 1 MiB may declare any ratio: that much is no bomb.
MAX_COMPRESSION_RATIO = 100
ANY_RATIO_BYTES = 1 << 20


class _FileReads:
    """A file whose reads never ask for more than it has left, so that no length field of a corrupt
    record makes the MCAP reader allocate past the file's size; ``cut`` tells that a read ran into
    the end (the cut tail of a killed writer's file, where reading stops quietly)."""

    def __init__(self, stream, size: int):
        self._stream, self._size, self.position, self.cut = stream, size, 0, False

    def read(self, count: int = -1) -> bytes:
        left = self._size - self.position
        data = self._stream.read(left if count < 0 else min(count, left))
        self.position += len(data)
        self.cut = self.cut or (count > len(data))
        return data


def _records(path: str | Path):
    """The file's records in order, chunks opened; a file cut short (a killed writer) ends at the cut.

    Each record is read within bounds: a record's length at most :data:`MAX_RECORD_BYTES`, every
    length field within what the file holds, a chunk's declared uncompressed size at most
    :data:`MAX_RECORD_BYTES` and :data:`MAX_COMPRESSION_RATIO` times its compressed size (beyond
    :data:`ANY_RATIO_BYTES`), its decompression never past that size, its CRC checked.

    Raises:
        LogFormatError: a record that breaks the format or a bound, before the file's end.
    """
    from mcap.exceptions import McapError
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as stream:
        source = _FileReads(stream, os.fstat(stream.fileno()).st_size)
        records = iter(StreamReader(source, skip_magic=False, emit_chunks=True,
                                    record_size_limit=MAX_RECORD_BYTES).records)
        index = 0
        while True:
            at = source.position
            try:
                record = next(records)
                inner = _chunk_records(record) if isinstance(record, Chunk) else [record]
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, struct.error) as error:
                if source.cut:
                    return  # the truncated tail of a killed writer's file
                raise LogFormatError(f"{path}: record {index} (after byte {at}) does not read: "
                                     f"{str(error)[:200]}") from None
            index += 1
            yield from inner


def _chunk_records(chunk) -> list:
    """The records in a chunk, decompressed no further than its declared size allows."""
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    size = chunk.uncompressed_size
    if size > MAX_RECORD_BYTES or size > max(MAX_COMPRESSION_RATIO * len(chunk.data), ANY_RATIO_BYTES):
        raise ValueError(f"a chunk of {len(chunk.data)} bytes declares {size} uncompressed, over "
                         f"{MAX_RECORD_BYTES} bytes or {MAX_COMPRESSION_RATIO} times its size (no log of ours does)")
    data = _decompress(chunk.compression, chunk.data, size)
    if len(data) != size:
        raise ValueError(f"a chunk declares {size} bytes uncompressed and holds {len(data)}")
    plain = Chunk(compression="", data=data, message_start_time=chunk.message_start_time,
                  message_end_time=chunk.message_end_time, uncompressed_crc=chunk.uncompressed_crc,
                  uncompressed_size=size)
    return breakup_chunk(plain, validate_crc=True)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    """``data`` decompressed into at most ``size`` bytes (a frame that holds more is an error)."""
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        try:
            claimed = zstandard.frame_content_size(data)  # -1: not in the frame's header
            if claimed > size:  # zstandard allocates what a frame's header claims
                raise ValueError(f"its zstd frame declares {claimed} bytes")
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError as error:
            raise ValueError(f"its zstd frame does not decompress ({error})") from None
    if compression == "lz4":
        import lz4.frame

        try:
            return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size)
        except RuntimeError as error:
            raise ValueError(f"its lz4 frame does not decompress ({error})") from None
    raise ValueError(f"a chunk's compression {compression[:40]!r} is none of zstd, lz4 or none")


def _json_message(data: bytes, where: str) -> dict:
    """A message's JSON object. Python's parser stops at the interpreter's recursion limit with a
    RecursionError (linear in what it read), refused here like any other message that is not JSON;
    our deepest message nests 4 levels (a reply's header, its places, a place)."""
    try:
        message = json.loads(data)
    except (ValueError, RecursionError) as error:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise LogFormatError(f"{where}: not JSON ({str(error)[:120]})") from None
    if not isinstance(message, dict):
        raise LogFormatError(f"{where}: not a JSON object but {type(message).__name__}")
    return message


def read_metadata(path: str | Path, name: str = RUN_METADATA) -> dict[str, str]:
    """The metadata record ``name`` of a log (by default the run's: see the module doc); {} when it has
    none (a log written before there was one)."""
    from mcap.records import Metadata

    for record in _records(path):
        if isinstance(record, Metadata) and record.name == name:
            return dict(record.metadata)
    return {}


def read_log(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, str, int, dict]]:
    """``(topic, schema name, log time ns, message)`` of the JSON channels in file order (the order
    they were written); a file cut short (a killed writer) yields what it holds up to the cut. ROS 2
    (CDR) channels are skipped: :func:`fleet.ros2.read_ros2_log` reads them.

    Raises:
        LogFormatError: a record that does not read (see :func:`_records`'s bounds), or a message
            that is not a JSON object; the text names the file and the record.
    """
    from mcap.records import Channel, Message, Schema

    schemas, channels = {}, {}
    for record in _records(path):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel) and record.message_encoding == "json":
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
        elif isinstance(record, Message) and record.channel_id in channels:
            topic, schema = channels[record.channel_id]
            if topics is None or topic in topics:
                where = f"{path}: the {topic} message of sequence {record.sequence} at {record.log_time} ns"
                yield topic, schema, record.log_time, _json_message(record.data, where)


# --- one robot's log as arrays ------------------------------------------------------------------------


@dataclass
class RobotLog:
    """One robot's MCAP log as arrays; times are log times in ns (int64).

    Attributes:
        metadata: its :data:`RUN_METADATA` record ({} for an older log).
        start_time_ns: the log time of the robot's time 0 (0 for an older log, whose clock began at 0).
        truth_t, truth: (K,) and (K, 3) x, y, yaw from ``/truth/pose``.
        fused_t, fused: (M,) and (M, 3) x, y, yaw from ``/robot/fused`` (``/robot/pose`` if absent).
        fused_cov: (M, 3, 3) covariance over x, y, yaw (NaN where the log has none).
        fused_counts: (M, 2) int the gate's ``accepted`` and ``rejected`` counters.
        fused_lost: (M,) bool.
        requests: by ``seq``: ``(log time, header, rows (N,) int16, offsets (N,) int16)``.
        replies: ``(log time, header)`` in log order.
        camera: ``(log time, JPEG bytes)`` of each logged frame.
        goals: ``(log time, x, y)`` of each navigation goal.
        hypotheses: ``(log time, places)`` of a search, each place a dict ``id, x, y, yaw, weight``.
        commits: ``(log time, message)`` of each ``/vgm/commit``.
    """

    robot_id: str
    path: Path | None
    metadata: dict[str, str] = field(default_factory=dict)
    start_time_ns: int = 0
    truth_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fused_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    fused: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fused_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    fused_counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    fused_lost: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    requests: dict[int, tuple[int, dict, np.ndarray, np.ndarray]] = field(default_factory=dict)
    replies: list[tuple[int, dict]] = field(default_factory=list)
    camera: list[tuple[int, bytes]] = field(default_factory=list)
    goals: list[tuple[int, float, float]] = field(default_factory=list)
    hypotheses: list[tuple[int, list[dict]]] = field(default_factory=list)
    commits: list[tuple[int, dict]] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not (len(self.truth_t) or len(self.fused_t) or self.replies or self.requests)

    @property
    def first_time_ns(self) -> int | None:
        times = [int(a[0]) for a in (self.truth_t, self.fused_t) if len(a)]
        times += [t for t, _ in self.replies[:1]] + [t for t, *_ in list(self.requests.values())[:1]]
        return min(times) if times else None


def start_time_of(metadata: Mapping[str, str]) -> int:
    """The log time of the robot's time 0: the metadata's ``start_time_ns``, 0 for an older log.

    Raises:
        LogFormatError: it is not an integer of Unix ns (0 .. 2**63 - 1).
    """
    text = metadata.get("start_time_ns", 0)
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = -1
    if not 0 <= value < 1 << 63:
        raise LogFormatError(f"the log's start_time_ns is not a time in Unix ns: {str(text)[:40]!r}")
    return value


def read_robot_log(path: str | os.PathLike, robot_id: str | None = None) -> RobotLog:
    """Reads what a drawing of one robot needs from its MCAP log (a killed writer's file too).

    A message of a wrong form (a field missing or of a wrong type) is skipped with a warning.

    Raises:
        FileNotFoundError: no file at ``path``.
        LogFormatError: a record that does not read (see :func:`read_log`).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no MCAP log at {path}")
    metadata = read_metadata(path)
    robot = RobotLog(robot_id or path.stem, path, metadata=metadata, start_time_ns=start_time_of(metadata))
    truth, fused, cov, counts, lost, poses = [], [], [], [], [], []
    topics = ["/truth/pose", "/robot/fused", "/robot/pose", "/vgm/request", "/vgm/reply", "/camera/image",
              "/nav/goal", "/vgm/hypotheses", "/vgm/commit"]
    for topic, _, t, message in read_log(path, topics=topics):
        try:
            if topic == "/truth/pose":
                truth.append((t, *planar_pose(message)))
            elif topic == "/robot/fused":
                fused.append((t, float(message["x"]), float(message["y"]), float(message["yaw"])))
                c = message.get("covariance")
                cov.append(np.reshape(c, (3, 3)) if c is not None and len(c) == 9 else np.full((3, 3), np.nan))
                counts.append((int(message.get("accepted", 0)), int(message.get("rejected", 0))))
                lost.append(bool(message.get("lost", False)))
            elif topic == "/robot/pose":
                poses.append((t, *planar_pose(message)))
            elif topic == "/vgm/request":
                header = _header(message)
                robot.requests[int(header["seq"])] = (t, header, b64_array(message["rows"]),
                                                      b64_array(message["offsets"]))
            elif topic == "/vgm/reply":
                robot.replies.append((t, _header(message)))
            elif topic == "/camera/image" and message.get("format", "jpeg") in ("jpeg", "jpg"):
                robot.camera.append((t, base64.b64decode(message["data"])))
            elif topic == "/nav/goal":
                x, y, _ = planar_pose(message)
                robot.goals.append((t, x, y))
            elif topic == "/vgm/hypotheses":
                robot.hypotheses.append((t, [{k: float(p[k]) for k in ("id", "x", "y", "yaw", "weight")}
                                             for p in message["places"]]))
            elif topic == "/vgm/commit":
                robot.commits.append((t, {k: message[k] for k in ("x", "y", "yaw", "share", "frames", "searched_s")}))
        except (KeyError, TypeError, ValueError) as error:
            log.warning("%s: skipped a malformed %s message at %d ns (%r)", path, topic, t, error)
    # Times apart from the poses: Unix ns do not fit a float64 to the nanosecond.
    if truth:
        robot.truth_t = np.array([row[0] for row in truth], np.int64)
        robot.truth = np.array([row[1:] for row in truth], float)
    if not fused and poses:  # an older log without /robot/fused: the pose, no covariance
        fused = poses
        cov = [np.full((3, 3), np.nan)] * len(poses)
        counts, lost = [(0, 0)] * len(poses), [False] * len(poses)
    if fused:
        robot.fused_t = np.array([row[0] for row in fused], np.int64)
        robot.fused = np.array([row[1:] for row in fused], float)
        robot.fused_cov, robot.fused_counts = np.array(cov, float), np.array(counts, np.int64)
        robot.fused_lost = np.array(lost, bool)
    return robot


def _header(message: dict) -> dict:
    """A request's or reply's logged header (a TypeError, a malformed message, when it is no object)."""
    header = message["header"]
    if not isinstance(header, dict):
        raise TypeError(f"a header is an object, not {type(header).__name__}")
    return header


def planar_pose(message: dict) -> tuple[float, float, float]:
    """``x, y, yaw`` of a ``foxglove.PoseInFrame`` message."""
    p = message["pose"]["position"]
    return float(p["x"]), float(p["y"]), yaw_of(message)


def reply_pose(header: dict) -> tuple[float, float, float] | None:
    """A reply header's pose, or None (no pose, a status other than ``ok``, not finite):
    ``{"x", "y", "yaw"}`` on the wire, ``[x, y, yaw]`` in agent logs."""
    pose = header.get("pose")
    if pose is None or header.get("status", "ok") != "ok":
        return None
    if isinstance(pose, Mapping):
        pose = (pose["x"], pose["y"], pose["yaw"])
    x, y, yaw = (float(v) for v in pose)
    return (x, y, yaw) if all(map(math.isfinite, (x, y, yaw))) else None


def find_map(log_path: str | os.PathLike | None, map_dir: str | os.PathLike | None = None,
             search: Sequence[str | os.PathLike] | None = None) -> MapDatabase | None:
    """The map of a log: ``map_dir`` if given, else ``<folder>/<map_id>`` for the first folder of
    ``search`` that holds the map its metadata (or first request) names; None (with a warning) when none does.
    ``search`` defaults to ``maps/`` here and beside the log's folder (``out/demo/maps`` for
    ``out/demo/logs/robot-0.mcap``).

    Raises:
        MapFormatError: ``map_dir`` is not a readable map.
    """
    from fleet.mapdb import MapFormatError, is_plain_name, open_map

    if map_dir is not None:
        return open_map(map_dir)
    map_id = None if log_path is None else map_id_of(log_path)
    if map_id is not None and not is_plain_name(map_id):  # it would lead out of the maps' folder
        log.warning("%s: the log's map id %r is not a map's name; no map looked for", log_path, str(map_id)[:80])
        map_id = None
    if search is None:
        search = [Path("maps")] + ([] if log_path is None else
                                   [Path(log_path).parent / "maps", Path(log_path).parent.parent / "maps"])
    for folder in search if map_id else ():
        try:
            return open_map(Path(folder) / str(map_id))
        except MapFormatError:
            continue
    log.warning("%s: no map found%s; the recording has no occupancy grid and no Fig. 6 (pass --map)", log_path,
                f" for map id {map_id!r} under {', '.join(map(str, search))}" if map_id else "")
    return None


def map_id_of(log_path: str | os.PathLike) -> str | None:
    """The map a log was recorded on: its metadata's ``map_id``, else its first request's."""
    map_id = read_metadata(log_path).get("map_id")
    if map_id:
        return map_id
    headers = (m.get("header") for _, _, _, m in read_log(log_path, topics=["/vgm/request"]))
    return next((h.get("map_id") for h in headers if isinstance(h, dict)), None)
