"""The ``logs`` family of ``vgm fuzz``: hostile MCAP logs, read as ``vgm play``, ``vgm rerun`` and
``vgm ros2-bag`` read them.

A valid log is recorded first (an agent on the map, odometry, frames and fixes for a few seconds,
with its ROS 2 channels); each message of the family is a file made from it: a chunk that
declares 1 GiB uncompressed (its zstd frame without a size of its own), a real zstd bomb, a
corrupt zstd frame, a record whose length says gigabytes, a 200,000-deep JSON message, a message
that is not an object, a run configuration of ``delay_slots`` 100,000 or other absurd values,
metadata that does not parse, stamps an hour to a century after the log's others, absurd values
in odometry, fixes and filter starts; cut, flipped and random files; and the valid log. Each is
read by :func:`fleet.logs.read_metadata` and :func:`~fleet.logs.config_of`, :func:`~fleet.logs.read_log`,
:func:`~fleet.logs.read_robot_log`, :func:`fleet.ros2.read_ros2_log` and replayed
(:func:`robot_agent.replay`, ``vgm play``). Their errors: the log's (``LogFormatError``), a
configuration's (``ConfigError``), and the replay's "nothing to start the filter from".
"""

from __future__ import annotations

import json
import shutil
import struct
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from fleet import logs, ros2, wire

from ._fuzz_agent import reference_camera, watched_agent_class
from ._fuzz_images import pattern
from ._fuzz_json import INT64, pick
from ._fuzz_measure import Case, Family, Harm

MUTATIONS = ("chunk_declares_1gib", "chunk_zstd_bomb", "corrupt_zstd", "record_length_bomb", "deep_json",
             "json_not_object", "delay_slots", "config_absurd", "bad_metadata", "far_stamps", "absurd_values",
             "truncated", "bit_flips", "random_bytes", "valid")
# The recorded log: this long at odometry's 50 Hz, a frame (and its fix) every second.
RECORD_S = 3.0
DEEP_JSON_LEVELS = 200_000
GIB = 1 << 30
# Real zstd bombs: zeros that compress a thousandfold or more.
ZSTD_BOMB_BYTES = (48 << 20, GIB)
# The replay's refusal of a log with nothing to replay: its documented ValueError.
NOTHING_TO_START = "no filter start"


@dataclass
class Context:
    folder: Path
    template: Path
    messages: list  # (topic, schema name, encoding, schema encoding, schema data, log time, data) of the log
    metadata: dict  # the run's metadata record
    bombs: dict  # size -> the zstd bytes of that many zeros
    serial: int = 0

    def path(self) -> Path:
        self.serial += 1
        return self.folder / f"case-{self.serial % 4}.mcap"


def _record(config, db, path: Path) -> None:
    """A valid log at ``path``: an agent on ``db`` for :data:`RECORD_S`, its fixes answered at once."""
    camera = reference_camera(db)
    start = (float(db.positions[0][0]), float(db.positions[0][1]), 0.0)
    rng = np.random.default_rng(0)

    def send(request, on_reply) -> None:
        on_reply(wire.LocalizeReply("ok", robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
                                    capture_time_ns=request.capture_time_ns, pose=start, score=0.9,
                                    covariance=np.diag([0.01, 0.01, 0.001]), p_right=0.95, worker_id="fuzz"))

    with logs.LogWriter(path) as writer:
        agent = watched_agent_class()(config, db, camera, send, robot_id="fuzz-robot", initial_pose=start,
                                      log_writer=writer, time_s=0.0, epoch_ns=time.time_ns(),
                                      ros2_namespace="/fuzz_robot")
        for step in range(int(RECORD_S * 50)):
            t = step / 50
            agent.on_odometry(t, np.array([0.1, 0.0, 0.05]))
            if step % 50 == 0:
                agent.on_frame(t, pattern(camera.height, camera.width, rng))
            if step % 5 == 0:
                agent.control(t)
                agent.log_pose(t)


def _open(options: dict) -> Context:
    from fleet.config import load_config
    from fleet.mapdb import open_map

    folder = Path(tempfile.mkdtemp(prefix="vgm-fuzz-logs-"))
    template = folder / "valid.mcap"
    _record(load_config(options.get("config")), open_map(options["map_dir"]), template)
    messages, metadata = [], {}
    with open(template, "rb") as stream:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            messages.append((channel.topic, schema.name if schema else "", channel.message_encoding,
                             schema.encoding if schema else "", schema.data if schema else b"", message.log_time,
                             message.data))
        for record in reader.iter_metadata():
            if record.name == logs.RUN_METADATA:
                metadata = dict(record.metadata)
    return Context(folder, template, messages, metadata, {})


def _close(context: Context) -> None:
    shutil.rmtree(context.folder, ignore_errors=True)


def _own(context: Context) -> tuple[type, ...]:
    from fleet.config import ConfigError

    log_error = getattr(logs, "LogFormatError", None)
    return (ConfigError,) + ((log_error,) if log_error is not None else ())


# --- writing logs --------------------------------------------------------------------------------


def _write(context: Context, path: Path, *, messages=None, metadata=None) -> None:
    """A log at ``path`` of ``messages`` (the template's by default) and the run ``metadata``, chunked
    and zstd-compressed as :class:`fleet.logs.LogWriter` writes."""
    with open(path, "wb") as stream:
        writer = Writer(stream, use_chunking=True, compression=CompressionType.ZSTD)
        writer.start(profile="vgm", library="vgm fuzz")
        schemas, channels = {}, {}
        for topic, schema, encoding, schema_encoding, schema_data, log_time, data in (
                context.messages if messages is None else messages):
            if schema not in schemas:
                schemas[schema] = writer.register_schema(name=schema, encoding=schema_encoding, data=schema_data)
            if topic not in channels:
                channels[topic] = writer.register_channel(topic=topic, message_encoding=encoding,
                                                          schema_id=schemas[schema])
            writer.add_message(channels[topic], log_time, data, log_time)
        writer.add_metadata(logs.RUN_METADATA, context.metadata if metadata is None else metadata)
        writer.finish()


def _records(path: Path) -> list:
    with open(path, "rb") as stream:
        return list(StreamReader(stream, emit_chunks=True).records)


def _rewritten(path: Path, records: list, *, raw: dict | None = None) -> None:
    """``records`` written back to ``path`` as a file (``raw``: index -> bytes written instead)."""
    parts = [MCAP0_MAGIC]
    for index, record in enumerate(records):
        if raw and index in raw:
            parts.append(raw[index])
            continue
        builder = RecordBuilder()
        record.write(builder)
        parts.append(builder.end())
    parts.append(MCAP0_MAGIC)
    path.write_bytes(b"".join(parts))


def _with_chunk(context: Context, path: Path, change) -> str:
    """The template with its first chunk changed by ``change(chunk)`` (which says what it did)."""
    records = _records(context.template)
    index = next(i for i, r in enumerate(records) if isinstance(r, Chunk))
    what = change(records[index])
    _rewritten(path, records)
    return what


def _zstd_bomb(context: Context, size: int) -> bytes:
    if size not in context.bombs:
        compressor = zstandard.ZstdCompressor(level=19).compressobj(size=size)
        zeros = bytes(1 << 24)
        parts = [compressor.compress(zeros[:min(len(zeros), size - at)]) for at in range(0, size, len(zeros))]
        context.bombs[size] = b"".join(parts) + compressor.flush()
    return context.bombs[size]


# --- the mutations -------------------------------------------------------------------------------


def _edited(context: Context, topics: tuple[str, ...], edit, rng) -> tuple[list, str]:
    """The template's messages with one message of ``topics`` (drawn) made ``edit(its data)``, and its topic."""
    messages = list(context.messages)
    index = pick(rng, [i for i, m in enumerate(messages) if m[0] in topics])
    *head, data = messages[index]
    messages[index] = (*head, edit(data))
    return messages, head[0]


def _config(context: Context, section: str, key: str, value) -> dict:
    config = json.loads(context.metadata["config"])
    config[section][key] = value
    return {**context.metadata, "config": json.dumps(config)}


def _case(kind: str, rng: np.random.Generator, context: Context, path: Path) -> tuple[str, bool | None]:
    """Writes the file of ``kind`` at ``path``; what it is and whether the contract refuses it."""
    if kind == "chunk_declares_1gib":
        declared = pick(rng, (GIB, 4 * GIB, 1 << 62))

        def change(chunk):
            data = zstandard.ZstdDecompressor().decompress(chunk.data)  # the template's frames say their size
            chunk.data = zstandard.ZstdCompressor(write_content_size=False).compress(data)
            chunk.uncompressed_size, chunk.uncompressed_crc = declared, 0
            return f"a {len(chunk.data):,}-byte chunk declaring {declared:,} bytes, its zstd frame without a size"
        return _with_chunk(context, path, change), True
    if kind == "chunk_zstd_bomb":
        size = pick(rng, ZSTD_BOMB_BYTES)

        def change(chunk):
            chunk.data, chunk.uncompressed_size, chunk.uncompressed_crc = _zstd_bomb(context, size), size, 0
            return f"a {len(chunk.data):,}-byte chunk of {size:,} zeros"
        return _with_chunk(context, path, change), True
    if kind == "corrupt_zstd":
        how = pick(rng, ("flipped", "random", "cut"))

        def change(chunk):
            data = bytearray(chunk.data)
            if how == "flipped":
                for at in rng.integers(4, len(data), 8):
                    data[at] ^= 0xFF
            elif how == "random":
                data[4:] = rng.bytes(len(data) - 4)
            else:
                data = data[: len(data) // 2]
            chunk.data = bytes(data)
            return f"a chunk's zstd frame {how}"
        return _with_chunk(context, path, change), True
    if kind == "record_length_bomb":
        records = _records(context.template)
        index = int(rng.integers(1, len(records) - 1))
        length = pick(rng, (3 * GIB, 1 << 62, 5 * GIB))
        builder = RecordBuilder()
        records[index].write(builder)
        data = builder.end()
        _rewritten(path, records, raw={index: data[:1] + struct.pack("<Q", length) + data[9:]})
        return f"record {index} ({type(records[index]).__name__}) says {length:,} bytes", None
    if kind == "deep_json":
        levels = DEEP_JSON_LEVELS if rng.random() < 0.7 else int(rng.integers(100, 5000))
        messages, topic = _edited(context, ("/robot/fused", "/odom", "/vgm/reply", "/vgm/filter"),
                                  lambda data: b"[" * levels + b"]" * levels, rng)
        _write(context, path, messages=messages)
        return f"a {topic} message {levels:,} lists deep", True
    if kind == "json_not_object":
        value = pick(rng, (b"5", b'"text"', b"null", b"[1, 2]", b"true", b"{\"x\": NaN}", b"\xff\xfe"))
        topic = pick(rng, ("/robot/fused", "/odom", "/vgm/reply", "/vgm/filter", "/vgm/request"))
        messages = [m if m[0] != topic else (*m[:-1], value) for m in context.messages]
        _write(context, path, messages=messages)
        return f"every {topic} message is {value[:10]!r}", True
    if kind == "delay_slots":
        slots = pick(rng, (100_000, 10**6, 10**9))
        _write(context, path, metadata=_config(context, "ekf", "delay_slots", slots))
        return f"the run's configuration says ekf.delay_slots {slots:,}", True
    if kind == "config_absurd":
        section, key, value = pick(rng, (("ekf", "predict_hz", 1e9), ("map", "grid_m", 1e-300),
                                         ("camera", "width", 2**40), ("ekf", "lost_retry_max_s", 1e300),
                                         ("ekf", "pose_smoothing_steps", 10**9), ("ekf", "odometry_hz", 1e300)))
        _write(context, path, metadata=_config(context, section, key, value))
        return f"the run's configuration says {section}.{key} {value:g}", True
    if kind == "bad_metadata":
        key, value = pick(rng, (("start_time_ns", "abc"), ("start_time_ns", "9" * 5000), ("log_format", "two"),
                                ("config", "{not json"), ("config", "[" * DEEP_JSON_LEVELS),
                                ("config", json.dumps({"ekf": {"delay_slots": "25"}}))))
        _write(context, path, metadata={**context.metadata, key: value})
        return f"the run's metadata {key} = {value[:20]!r}{'...' if len(value) > 20 else ''}", True
    if kind == "far_stamps":
        offset = pick(rng, (3600 * 10**9, 365 * 24 * 3600 * 10**9, 100 * 365 * 24 * 3600 * 10**9))
        topic = pick(rng, ("/odom", "/vgm/filter", "/vgm/reply"))
        messages = list(context.messages)
        index = pick(rng, [i for i, m in enumerate(messages) if m[0] == topic])
        *head, log_time, data = messages[index]
        messages[index] = (*head, min(log_time + offset, INT64 - 1), data)
        _write(context, path, messages=messages)
        return f"a {topic} message logged {offset / 3.6e12:g} h after the one before", True
    if kind == "absurd_values":
        topic, field, value = pick(rng, (("/odom", "vx", 1e300), ("/odom", "omega", -1e300),
                                         ("/vgm/reply", "pose", None), ("/vgm/filter", "pose", None)))

        def edit(data: bytes) -> bytes:
            message = json.loads(data)
            if field == "pose":
                target = message.get("header", message)
                if isinstance(target.get("pose"), dict):
                    target["pose"] = {**target["pose"], "x": 1e308}
                elif isinstance(target.get("pose"), list):
                    target["pose"] = [1e308, *target["pose"][1:]]
            else:
                message[field] = value
            return json.dumps(message).encode()
        messages, _ = _edited(context, (topic,), edit, rng)
        _write(context, path, messages=messages)
        # The file is well formed: whether the replay refuses the value or its filter carries it
        # (never to a pose that is not finite: harm) is the replay's.
        return f"a {topic} message with {field} {value:g}" if value is not None else \
            f"a {topic} message with pose x 1e308", None
    data = context.template.read_bytes()
    if kind == "truncated":
        cut = int(rng.integers(8, len(data)))
        path.write_bytes(data[:cut])
        return f"the log cut at {cut:,} of {len(data):,} bytes", None
    if kind == "bit_flips":
        flipped = bytearray(data)
        for at in rng.integers(8, len(data), int(rng.integers(1, 16))):
            flipped[at] ^= int(rng.integers(1, 256))
        path.write_bytes(bytes(flipped))
        return "bytes flipped", None
    if kind == "random_bytes":
        path.write_bytes(data[:8] + rng.bytes(int(rng.integers(0, 64 << 10))))
        return "the magic and then random bytes", True
    shutil.copyfile(context.template, path)
    return "the valid log", False


def _make(kind: str, rng: np.random.Generator, context: Context) -> Case:
    path = context.path()
    what, refused = _case(kind, rng, context, path)
    return Case(kind, what, path, refused, path.stat().st_size)


def _feed(case: Case, context: Context) -> str | None:
    """The file through every reader of logs, then ``vgm play``'s replay; a refusal's reason, or None."""
    from robot_agent import replay

    path = case.data
    logs.config_of(logs.read_metadata(path))
    for _ in logs.read_log(path):
        pass
    logs.read_robot_log(path)
    for _ in ros2.read_ros2_log(path):
        pass
    try:
        result = replay(None, path)
    except ValueError as error:
        if type(error) is ValueError and NOTHING_TO_START in str(error):
            return str(error)
        raise
    if not np.all(np.isfinite(result["trajectory"])):
        raise Harm("the replayed trajectory is not finite")
    refused = result.get("refused") or {}
    if refused:
        return "refused by the replay: " + "; ".join(f"{reason} ({n})" for reason, n in refused.items())
    return None


FAMILIES = {"logs": Family("logs", MUTATIONS, _open, _make, _feed, _own, close=_close)}
