"""The ROS 2 channels of our MCAP logs, read back and exported for ``ros2 bag`` and rosbags.

:meth:`fleet.logs.LogWriter.write_ros2` writes them; :mod:`fleet.ros2` re-exports these functions.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

from fleet import logs
from fleet._ros2_messages import deserialize

log = logging.getLogger(__name__)


def _is_ros2(channel, schema) -> bool:
    return channel.message_encoding == "cdr" and schema is not None and schema.encoding == "ros2msg"


def read_ros2_log(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, str, int, object]]:
    """``(topic, type name, log time ns, message)`` of a log's ROS 2 channels in file order, decoded
    (rosbags' Jazzy classes); a message that does not decode is skipped with a warning, and so is a
    channel of a type Jazzy does not know. A file cut short yields what it holds up to the cut.

    Raises:
        fleet.logs.LogFormatError: a record that does not read within :func:`fleet.logs.read_log`'s
            bounds (a chunk's declared size, a corrupt frame, a record's length).
    """
    from mcap.records import Channel, Message, Schema

    schemas, channels = {}, {}
    for record in logs._records(path):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel) and _is_ros2(record, schemas.get(record.schema_id)):
            channels[record.id] = (record.topic, schemas[record.schema_id].name)
        elif isinstance(record, Message) and record.channel_id in channels:
            topic, type_name = channels[record.channel_id]
            if topics is not None and topic not in topics:
                continue
            try:
                message = deserialize(record.data, type_name)
            except ValueError as error:
                log.warning("%s: skipped a %s message on %s at %d ns (%s)", path, type_name, topic,
                            record.log_time, error)
                continue
            yield topic, type_name, record.log_time, message


def export_ros2_bag(log_path: str | Path, out_path: str | Path) -> dict[str, int]:
    """Copies the ROS 2 channels of the log at ``log_path`` (schemas, channels with their QoS,
    messages with their times, and the run's metadata record) to a new MCAP file of the ``ros2``
    profile at ``out_path``, which ``ros2 bag`` and rosbags read; returns the messages copied per topic.

    Raises:
        FileNotFoundError: no file at ``log_path``.
        ValueError: ``out_path`` is the log itself.
        fleet.logs.LogFormatError: a record of the log that does not read (see :func:`read_ros2_log`).
    """
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    log_path, out_path = Path(log_path), Path(out_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"no MCAP log at {log_path}")
    if out_path.resolve() == log_path.resolve():
        raise ValueError(f"the ROS 2 bag must be another file than the log {log_path}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    schemas, new_schemas, new_channels, counts = {}, {}, {}, {}
    with open(out_path, "wb") as stream:
        writer = Writer(stream, use_chunking=True, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="panorama-vgm")
        for record in logs._records(log_path):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel) and _is_ros2(record, schema := schemas.get(record.schema_id)):
                if schema.id not in new_schemas:
                    new_schemas[schema.id] = writer.register_schema(name=schema.name, encoding=schema.encoding,
                                                                    data=schema.data)
                new_channels[record.id] = (record.topic, writer.register_channel(
                    topic=record.topic, message_encoding=record.message_encoding,
                    schema_id=new_schemas[schema.id], metadata=dict(record.metadata)))
            elif isinstance(record, Message) and record.channel_id in new_channels:
                topic, channel = new_channels[record.channel_id]
                writer.add_message(channel, record.log_time, record.data, record.publish_time, record.sequence)
                counts[topic] = counts.get(topic, 0) + 1
            elif isinstance(record, Metadata) and record.name == logs.RUN_METADATA:
                writer.add_metadata(record.name, dict(record.metadata))
        writer.finish()
    return counts
