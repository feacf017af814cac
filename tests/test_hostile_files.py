"""Hostile MCAP logs (issue 25): made by hand from a valid log, each refused as a LogFormatError that
names the file and the record, with little memory, and ``vgm play`` refuses what a log cannot ask of it."""

import dataclasses
import json
import struct
import tracemalloc

import pytest

from fleet import logs, ros2
from fleet.config import load_config
from robot_agent import describe_replay, replay

START_NS = 1_765_000_000_000_000_000
CHUNK = 0x06  # the MCAP opcode of a chunk record


def _write_log(path, *, config=None, extra=()):
    """A small valid log that ``vgm play`` replays: the run's metadata, a filter start, odometry and
    fused poses at 10 Hz for 2 s; then ``extra``: ``(topic, robot time s, message or raw bytes)``."""
    config = config or load_config("test-small")
    with logs.LogWriter(path) as log:
        log.add_metadata(logs.RUN_METADATA, logs.run_metadata(robot_id="r", map_id="m", config=config,
                                                              start_time_ns=START_NS, initial_pose=(1, 2, 0)))
        t = logs.log_time_ns(START_NS, 0.0)
        log.write("/vgm/filter", t, {"timestamp": logs.stamp(t), "event": "start", "t_s": 0.0,
                                     "pose": [1.0, 2.0, 0.0], "std": [0.1, 0.1, 0.05]})
        for k in range(1, 21):
            t = logs.log_time_ns(START_NS, k / 10)
            log.write("/odom", t, {"timestamp": logs.stamp(t), "vx": 0.2, "vy": 0.0, "omega": 0.0})
            log.write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": 1.0, "y": 2.0, "yaw": 0.0})
        for topic, time_s, message in extra:
            t = logs.log_time_ns(START_NS, time_s)
            if isinstance(message, bytes):  # written as it is: not JSON, or not an object
                log._add(log._channel(topic), topic, t, message)
            else:
                log.write(topic, t, {"timestamp": logs.stamp(t), **message})
    return path


def _first_chunk(raw: bytes) -> tuple[int, int, tuple[int, int, int, int], bytes, bytes]:
    """The first chunk record: its offset, its length, (start, end, uncompressed size, crc), its
    compression and its compressed records."""
    at = 8  # past the magic
    while raw[at] != CHUNK:
        at += 9 + struct.unpack_from("<Q", raw, at + 1)[0]
    length = struct.unpack_from("<Q", raw, at + 1)[0]
    body = at + 9
    fields = struct.unpack_from("<QQQI", raw, body)
    (name_length,) = struct.unpack_from("<I", raw, body + 28)
    compression = raw[body + 32:body + 32 + name_length]
    (data_length,) = struct.unpack_from("<Q", raw, body + 32 + name_length)
    data_at = body + 40 + name_length
    return at, length, fields, compression, raw[data_at:data_at + data_length]


def _with_chunk(raw: bytes, data: bytes, uncompressed_size: int) -> bytes:
    """``raw`` with its first chunk's records replaced by ``data``, which declares ``uncompressed_size``."""
    at, length, (start, end, _, crc), compression, _ = _first_chunk(raw)
    body = (struct.pack("<QQQI", start, end, uncompressed_size, crc) + struct.pack("<I", len(compression))
            + compression + struct.pack("<Q", len(data)) + data)
    return raw[:at] + bytes([CHUNK]) + struct.pack("<Q", len(body)) + body + raw[at + 9 + length:]


def _rle_zstd_frame(size: int) -> bytes:
    """A zstd frame of ``size`` spaces made of RLE blocks (4 bytes per 128 KiB: 1 GiB in 32 KB),
    its header declaring the size; built by hand, so the test never holds the gigabyte."""
    block = 1 << 17
    count = size // block
    blocks = [struct.pack("<I", (block << 3) | (1 << 1) | (i == count - 1))[:3] + b" " for i in range(count)]
    return b"\x28\xb5\x2f\xfd" + bytes([0xA0]) + struct.pack("<I", size) + b"".join(blocks)


def _peak_bytes(call) -> int:
    """The most memory Python allocated at once during ``call()``."""
    tracemalloc.start()
    try:
        call()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _refused(path, match):
    def read():
        with pytest.raises(logs.LogFormatError, match=match) as caught:
            list(logs.read_log(path))
        assert str(path) in str(caught.value)  # the file is named
    return read


def test_a_chunk_that_declares_a_gigabyte_is_refused_before_it_is_decompressed(tmp_path):
    raw = _write_log(tmp_path / "valid.mcap").read_bytes()
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(_with_chunk(raw, _rle_zstd_frame(1 << 30), 1 << 30))  # 33 KB: was 2.3 GB allocated
    assert bomb.stat().st_size < 40_000
    peak = _peak_bytes(_refused(bomb, r"record \d+ \(after byte \d+\).*declares 1073741824 uncompressed"))
    assert peak < 4 << 20, peak
    with pytest.raises(logs.LogFormatError):
        replay(None, bomb)  # vgm play refuses it the same way
    with pytest.raises(logs.LogFormatError):
        list(ros2.read_ros2_log(bomb))  # and so does the ROS 2 channels' reader


def test_a_zstd_frame_that_declares_more_than_its_chunk_is_not_decompressed(tmp_path):
    raw = _write_log(tmp_path / "valid.mcap").read_bytes()
    frame = _rle_zstd_frame(1 << 30)
    lying = tmp_path / "lying.mcap"  # the chunk declares 3 times its bytes, the frame inside a gigabyte
    lying.write_bytes(_with_chunk(raw, frame, 3 * len(frame)))
    assert _peak_bytes(_refused(lying, r"zstd frame declares 1073741824 bytes")) < 4 << 20


def test_a_corrupt_zstd_frame_and_a_wrong_checksum_are_log_format_errors(tmp_path):
    raw = _write_log(tmp_path / "valid.mcap").read_bytes()
    *_, (_, _, size, _), _, data = _first_chunk(raw)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(_with_chunk(raw, b"\x00" + data[1:], size))  # not a zstd frame: was ZstdError
    _refused(broken, "zstd frame does not decompress")()
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(_with_chunk(raw, data[:-40] + bytes(b ^ 0x55 for b in data[-40:-30]) + data[-30:], size))
    _refused(flipped, "does not read")()  # a frame that decodes to other bytes, or not at all


def test_a_record_length_past_the_bound_is_refused_not_taken_for_a_cut_file(tmp_path):
    raw = _write_log(tmp_path / "valid.mcap").read_bytes()
    at, *_ = _first_chunk(raw)
    long = tmp_path / "long.mcap"
    long.write_bytes(raw[:at + 1] + struct.pack("<Q", 1 << 40) + raw[at + 9:])  # was read as a cut tail: nothing
    _refused(long, "exceeds limit")()


def test_a_message_nested_200000_deep_or_not_an_object_is_refused(tmp_path):
    deep = _write_log(tmp_path / "deep.mcap", extra=[("/odom", 2.1, b"[" * 200_000 + b"]" * 200_000)])
    _refused(deep, r"the /odom message of sequence \d+ at \d+ ns: not JSON")()  # was RecursionError
    with pytest.raises(logs.LogFormatError):
        replay(None, deep)
    listed = _write_log(tmp_path / "list.mcap", extra=[("/camera/image", 2.1, b"[1, 2]")])
    with pytest.raises(logs.LogFormatError, match="/camera/image message .* not a JSON object but list"):
        logs.read_robot_log(listed)  # was AttributeError from message.get


def test_every_cut_reads_a_prefix_and_every_flipped_byte_is_at_most_a_log_format_error(tmp_path):
    path = _write_log(tmp_path / "valid.mcap")
    raw = path.read_bytes()
    whole = list(logs.read_log(path))
    damaged = tmp_path / "damaged.mcap"
    for cut in range(0, len(raw), 37):  # a killed writer's file: what it holds up to the cut, quietly
        damaged.write_bytes(raw[:cut])
        got = list(logs.read_log(damaged))
        assert got == whole[:len(got)], cut
    for at in range(8, len(raw), 11):  # one corrupt byte anywhere: read, or refused as a log error
        damaged.write_bytes(raw[:at] + bytes([raw[at] ^ 0xA5]) + raw[at + 1:])
        try:
            list(logs.read_log(damaged))
            logs.read_metadata(damaged)
        except logs.LogFormatError:
            pass


def test_a_replay_refuses_the_logs_configuration_outside_its_ranges(tmp_path):
    """The run's configuration in the log passes load_config's checks: delay_slots 100000 was a
    MemoryError (a 75 GiB covariance); it is refused, naming key and range, and the replay says so."""
    path = _write_log(tmp_path / "slots.mcap")
    meta = logs.read_metadata(path)
    config = dataclasses.asdict(load_config("test-small"))
    config["ekf"]["delay_slots"] = 100_000
    hostile = tmp_path / "hostile.mcap"
    with logs.LogWriter(hostile) as log:
        log.add_metadata(logs.RUN_METADATA, {**meta, "config": json.dumps(config)})
        for topic, _, t, message in logs.read_log(path):
            log.write(topic, t, message)
    played = replay(None, hostile)
    assert played["config_source"] == "default"
    (note,) = [n for n in played["notes"] if "configuration" in n]
    assert r"ekf.delay_slots: must be in [1, 200], got 100000" in note
    assert any(note in line for line in describe_replay(played))
    for name, text in (("deep", "[" * 100_000 + "]" * 100_000), ("list", "[1, 2]"), ("number", '{"ekf": 3}')):
        other = tmp_path / f"{name}.mcap"  # not a table of tables: refused as well
        with logs.LogWriter(other) as log:
            log.add_metadata(logs.RUN_METADATA, {**meta, "config": text})
            for topic, _, t, message in logs.read_log(path):
                log.write(topic, t, message)
        assert "does not load in this version" in replay(None, other)["notes"][0], name


def test_a_replay_refuses_records_outside_the_logs_span_and_malformed_ones_with_their_reasons(tmp_path):
    far = 2.0 + 3600.0  # an hour past the log's last record: the filter would step 36,000 times
    path = _write_log(tmp_path / "odd.mcap", extra=[
        ("/odom", far, {"vx": 0.2, "vy": 0.0, "omega": 0.0}),
        ("/vgm/filter", 2.05, {"event": "start", "t_s": 1e12, "pose": [0, 0, 0], "std": [1, 1, 1]}),
        ("/odom", 2.1, {"vy": 0.0, "omega": 0.0}),  # no vx: was a KeyError
        ("/robot/fused", 2.1, {"x": "here", "y": 2.0, "yaw": 0.0}),
        ("/vgm/reply", 2.1, {"header": {"status": "ok", "seq": 1, "pose": [1, 2, 0], "p_right": 0.9,
                                        "capture_time_ns": 10**18}}),
    ])
    played = replay(None, path)
    refused = played["refused"]
    assert refused == {
        "a record more than 60 s from the one replayed before it": 1,
        "/vgm/filter: a filter event's t_s more than 0.001 s from its record's time": 1,
        "/odom: malformed (KeyError)": 1,
        "/robot/fused: malformed (ValueError)": 1,
        "/vgm/reply: a reply's capture time more than 60 s from its record's time": 1,
    }, refused
    assert len(played["trajectory"]) == 20  # the log's own fused poses are compared, the refused one not
    assert any("refused 1 records: a record more than 60 s" in line for line in describe_replay(played))


def test_a_logs_map_id_that_leads_out_of_the_maps_folder_is_not_followed(tmp_path, caplog):
    """find_map looks for ``<folder>/<map_id>``: a log's ``../elsewhere`` opened a map beside the folder."""
    from test_mapdb import _write

    _write(tmp_path / "elsewhere")
    (tmp_path / "maps").mkdir()
    path = tmp_path / "logs" / "r.mcap"
    with logs.LogWriter(path) as log:
        log.add_metadata(logs.RUN_METADATA, {"map_id": "../elsewhere"})
    assert logs.find_map(path, search=[tmp_path / "maps"]) is None
    assert "not a map's name" in caplog.text
    reply = _write_log(tmp_path / "reply.mcap", extra=[("/vgm/reply", 2.1, {"header": [1, 2]})])
    assert logs.read_robot_log(reply).replies == []  # skipped with a warning, not kept for the drawing
