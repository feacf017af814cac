"""The wire protocol: round trips, and every kind of bad frame refused with a reason."""

import json
import struct
from dataclasses import replace

import numpy as np
import pytest

from fleet import wire
from fleet.query import ANY_ORIENTATION, EdgeQuery, SearchWindow

CAMERA = {"id": "c922", "width": 320, "height": 240, "fx": 228.5, "fy": 228.5, "cx": 159.5, "cy": 119.5,
          "distortion": [0.1, -0.05, 0.0, 0.0, 0.0]}


def _request(orientation=None, edge_fraction=0.043, **changes):
    rng = np.random.default_rng(0)
    query = EdgeQuery(rng.integers(0, 240, 500).astype(np.int16), rng.integers(-170, 171, 500).astype(np.int16),
                      edge_fraction, yaw_offset_rad=0.1, orientation=orientation)
    fields = dict(robot_id="robot-007", map_id="builtin-floor-s0-g0.2", seq=41, capture_time_ns=1_700_000_000_123,
                  query=query, camera=CAMERA, window=SearchWindow(3.2, -1.5, 0.7, 0.3, 0.15),
                  deadline_ns=1_700_000_001_000, top_k=3)
    fields.update(changes)
    return wire.LocalizeRequest(**fields)


def _frame(header, payload=b"", *, magic=wire.MAGIC, version=wire.VERSION, kind=wire.KIND_REQUEST):
    text = json.dumps(header).encode() if isinstance(header, dict) else header
    return wire.PREFIX.pack(magic, version, kind, len(text)) + text + payload


def _header_of(frame):
    _, _, _, n = wire.PREFIX.unpack_from(frame)
    return json.loads(frame[wire.PREFIX.size : wire.PREFIX.size + n]), frame[wire.PREFIX.size + n :]


def test_request_round_trip():
    request = _request()
    frame = wire.encode_request(request)
    assert frame[:4] == b"VGMW" and struct.unpack_from("<HH", frame, 4) == (1, 1)
    back = wire.decode_request(frame)
    np.testing.assert_array_equal(back.query.rows, request.query.rows)
    np.testing.assert_array_equal(back.query.offsets, request.query.offsets)
    assert back.window == request.window and back.camera == CAMERA
    assert (back.robot_id, back.map_id, back.seq, back.capture_time_ns, back.deadline_ns, back.top_k) == \
        ("robot-007", "builtin-floor-s0-g0.2", 41, 1_700_000_000_123, 1_700_000_001_000, 3)
    query = back.query
    assert query.size == 500 and query.yaw_offset_rad == pytest.approx(0.1)
    # Self-describing: a client without this module finds the arrays from the header alone.
    header, payload = _header_of(frame)
    spec = header["arrays"]["offsets"]
    raw = np.frombuffer(payload, spec["dtype"], spec["shape"][0], spec["offset"])
    np.testing.assert_array_equal(raw, request.query.offsets)
    assert wire.decode_request(wire.encode_request(_request(window=None))).window is None
    assert wire.peek_request(frame)["map_id"] == "builtin-floor-s0-g0.2"
    # Without an orientation array (a client that has none) every edge is of unknown orientation.
    assert query.orientation is None and np.all(query.orientations() == ANY_ORIENTATION)


def test_request_orientation_round_trip_and_checks():
    orientation = np.random.default_rng(1).integers(0, 3, 500).astype(np.uint8)
    frame = wire.encode_request(_request(orientation=orientation))
    back = wire.decode_request(frame)
    np.testing.assert_array_equal(back.query.orientation, orientation)
    np.testing.assert_array_equal(back.query.orientations(), orientation)
    header, payload = _header_of(frame)
    bad = orientation.copy()
    bad[7] = 3
    spec = header["arrays"]["orientation"]
    corrupt = payload[: spec["offset"]] + bad.tobytes() + payload[spec["offset"] + 500:]
    with pytest.raises(wire.WireError, match="values are 0, 1 or 2"):
        wire.decode_request(_frame(header, corrupt))
    header["arrays"]["orientation"]["shape"] = [499]
    with pytest.raises(wire.WireError, match="orientation"):
        wire.decode_request(_frame(header, payload))


def test_reply_round_trip():
    reply = wire.LocalizeReply(status="ok", robot_id="r1", map_id="m", seq=3, capture_time_ns=9, pose=(1.0, 2.0, -0.5),
                               score=0.81, covariance=np.diag([0.01, 0.02, 0.003]), ambiguity=0.4,
                               hypotheses=({"x": 1.0, "y": 2.0, "yaw": -0.5, "score": 0.81, "p_right": 0.7},
                                           {"x": 1.0, "y": 2.0, "yaw": 2.6, "score": 0.78}), worker_id="w0",
                               timings_ms={"queue": 0.5, "match": 2.25})
    back = wire.decode_reply(wire.encode_reply(reply))
    assert back.pose == reply.pose and back.score == reply.score and back.worker_id == "w0"
    np.testing.assert_array_equal(back.covariance, reply.covariance)
    assert back.hypotheses == reply.hypotheses and back.timings_ms == reply.timings_ms
    wrong = replace(reply, hypotheses=({"x": 1.0, "y": 2.0, "yaw": -0.5, "score": 0.81, "p_right": 1.5},))
    with pytest.raises(wire.WireError, match="'hypotheses.p_right' must be in"):
        wire.decode_reply(wire.encode_reply(wrong))
    failure = wire.decode_reply(wire.encode_reply(wire.error_reply("no_worker", "no worker holds map m", _request())))
    assert failure.status == "no_worker" and failure.pose is None and failure.seq == 41
    with pytest.raises(ValueError, match="unknown status"):
        wire.LocalizeReply(status="fine")


def _corrupt(change):
    header, payload = _header_of(wire.encode_request(_request()))
    change(header)
    return _frame(header, payload)


@pytest.mark.parametrize("frame, reason", [
    (b"", "shorter than"),
    (b"VGMW\x01", "shorter than"),
    (_frame({}, magic=b"HTTP"), "not a VGM message"),
    (_frame({}, version=2), "version 2 is not supported"),
    (_frame({}, kind=wire.KIND_REPLY), "kind 2, expected 1"),
    (wire.PREFIX.pack(wire.MAGIC, 1, 1, 5000) + b"{}", "does not fit"),
    (_frame(b"{not json"), "not JSON"),
    (_frame(b"[1, 2]"), "not a JSON object"),
    (_frame(b'{"seq": NaN}'), "must be finite"),
    (b"x" * (wire.MAX_MESSAGE_BYTES + 1), "over the"),
    (_corrupt(lambda h: h.pop("robot_id")), "'robot_id' is missing"),
    (_corrupt(lambda h: h.update(robot_id="../../etc")), "robot_id"),
    (_corrupt(lambda h: h.update(seq=-1)), "'seq' must be in 0.."),
    (_corrupt(lambda h: h.update(seq="41")), "'seq' must be an integer"),
    (_corrupt(lambda h: h.update(edge_fraction=1.5)), "edge_fraction"),
    (_corrupt(lambda h: h.update(top_k=0)), "top_k"),
    (_corrupt(lambda h: h["window"].update(m_d=-0.3)), "'window.m_d' must be in"),
    (_corrupt(lambda h: h["window"].pop("yaw")), "'yaw' is missing"),
    (_corrupt(lambda h: h["camera"].update(fx="wide")), "'camera.fx' must be a number"),
    (_corrupt(lambda h: h["arrays"].pop("rows")), "'rows' is missing"),
    (_corrupt(lambda h: h["arrays"]["rows"].update(shape=[499])), "differ in length"),
    (_corrupt(lambda h: h["arrays"]["rows"].update(offset=10**6)), "needs bytes"),
    (_corrupt(lambda h: h["arrays"]["rows"].update(dtype=">i2")), "dtype must be little-endian"),
    (_corrupt(lambda h: h["arrays"]["rows"].update(dtype="<f4", shape=[250])), "must be 1-D <i2"),
])
def test_bad_requests_are_refused_with_a_reason(frame, reason):
    with pytest.raises(wire.WireError, match=reason):
        wire.decode_request(frame)


def test_nan_cannot_be_sent():
    with pytest.raises(wire.WireError):
        wire.encode_request(_request(edge_fraction=float("nan")))


def test_random_corruption_is_a_wire_error_or_a_valid_request():
    """Bit flips and truncations anywhere in a frame never raise anything but WireError."""
    frame = bytearray(wire.encode_request(_request()))
    rng = np.random.default_rng(1)
    refused = 0
    for _ in range(400):
        bad = bytearray(frame)
        if rng.random() < 0.3:
            bad = bad[: rng.integers(0, len(bad))]
        else:
            for i in rng.integers(0, min(len(bad), 400), 3):  # mostly the prefix and the header
                bad[i] ^= 1 << int(rng.integers(8))
        try:
            wire.decode_request(bytes(bad))
        except wire.WireError:
            refused += 1
    assert refused > 100
