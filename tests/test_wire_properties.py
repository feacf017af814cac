"""Property tests of every decoder of the wire protocol (hypothesis).

For any bytes at all, a decoder either returns a message or raises ``WireError``
(whose text becomes a ``bad_request`` reason); nothing else escapes. Valid
messages survive encode -> decode unchanged, and every cut or flipped byte of a
valid frame is still one of those two outcomes.
"""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fleet import wire
from fleet.query import EdgeQuery, SearchWindow

DECODERS = {
    "decode_request": wire.decode_request,
    "peek_request": wire.peek_request,
    "decode_reply": wire.decode_reply,
    "peek_reply_status": wire.peek_reply_status,
    "decode_camera_frame": wire.decode_camera_frame,
    "decode_odometry": wire.decode_odometry,
    "decode_velocity_command": wire.decode_velocity_command,
    "decode_pose": wire.decode_pose,
}
FAST = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

names = st.from_regex(r"[A-Za-z0-9_.\-]{1,64}", fullmatch=True)
finite = st.floats(-wire.MAX_COORDINATE_M, wire.MAX_COORDINATE_M, allow_nan=False, allow_infinity=False)
nasty_floats = st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.just(1e308))
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), nasty_floats, st.text(max_size=20)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


@st.composite
def requests(draw):
    n = draw(st.integers(1, 400))
    rows = np.array(draw(st.lists(st.integers(0, 2**15 - 1), min_size=n, max_size=n)), np.int16)  # >= 0 by the spec
    offsets = np.array(draw(st.lists(st.integers(-2**15, 2**15 - 1), min_size=n, max_size=n)), np.int16)
    window = draw(st.one_of(st.none(), st.builds(SearchWindow, finite, finite, st.floats(-3.1, 3.1),
                                                   st.floats(0.01, 50), st.floats(0.01, 3.1))))
    return wire.LocalizeRequest(
        robot_id=draw(names), map_id=draw(names), seq=draw(st.integers(0, 2**53)),
        capture_time_ns=draw(st.integers(0, 2**62)), query=EdgeQuery(rows, offsets, draw(st.floats(0.0, 1.0))),
        window=window, deadline_ns=draw(st.integers(0, 2**62)),
        top_k=draw(st.integers(1, wire.MAX_TOP_K)))


def valid_frames():
    request = wire.LocalizeRequest("r1", "floor", 3, 10, EdgeQuery(np.arange(50, dtype=np.int16),
                                                                   np.arange(50, dtype=np.int16) - 25, 0.05),
                                   window=SearchWindow(1, 2, 0.1, 0.5, 0.3))
    reply = wire.LocalizeReply("ok", robot_id="r1", map_id="floor", seq=3, pose=(1.0, 2.0, 0.1), score=0.8,
                               covariance=np.eye(3) * 0.01, ambiguity=0.5,
                               hypotheses=({"x": 1.0, "y": 2.0, "yaw": 0.1, "score": 0.8},), worker_id="w0",
                               timings_ms={"match": 1.0})
    return [wire.encode_request(request), wire.encode_reply(reply),
            wire.encode_camera_frame(wire.CameraFrame(robot_id="r1", time_ns=5, width=8, height=6, encoding="gray8",
                                                      data=np.zeros((6, 8), np.uint8))),
            wire.encode_odometry(wire.Odometry(robot_id="r1", time_ns=5, twist=(0.1, 0.0, 0.2))),
            wire.encode_velocity_command(wire.VelocityCommand(robot_id="r1", time_ns=5, twist=(0.1, 0.0, 0.2))),
            wire.encode_pose(wire.PoseStamped(robot_id="r1", time_ns=5, pose=(1.0, 2.0, 0.1), source="fused",
                                              covariance=np.eye(3)))]


def outcome(decoder, data):
    """The decoder's result, or None when it refused the data with a WireError that says why."""
    try:
        return decoder(data)
    except wire.WireError as error:
        assert str(error), "a WireError must say what is wrong"
        return None


@pytest.mark.parametrize("name", sorted(DECODERS))
@FAST
@given(data=st.binary(max_size=2048))
def test_any_bytes_decode_or_raise_wire_error(name, data):
    outcome(DECODERS[name], data)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FAST
@given(kind=st.integers(0, 8), version=st.integers(0, 3), header=json_values, tail=st.binary(max_size=64))
def test_any_json_header_decodes_or_raises_wire_error(name, kind, version, header, tail):
    text = json.dumps(header).encode()
    outcome(DECODERS[name], wire.PREFIX.pack(wire.MAGIC, version, kind, len(text)) + text + tail)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FAST
@given(frame=st.sampled_from(valid_frames()), cut=st.integers(0, 4096), flips=st.lists(
    st.tuples(st.integers(0, 4096), st.integers(1, 255)), max_size=4))
def test_cut_or_flipped_frames_decode_or_raise_wire_error(name, frame, cut, flips):
    data = bytearray(frame[: cut % (len(frame) + 1)])
    for at, mask in flips:
        if data:
            data[at % len(data)] ^= mask
    outcome(DECODERS[name], bytes(data))


@FAST
@given(request=requests())
def test_requests_survive_encode_decode(request):
    decoded = wire.decode_request(wire.encode_request(request))
    assert (decoded.robot_id, decoded.map_id, decoded.seq, decoded.capture_time_ns, decoded.deadline_ns,
            decoded.top_k) == (request.robot_id, request.map_id, request.seq, request.capture_time_ns,
                               request.deadline_ns, request.top_k)
    assert np.array_equal(decoded.query.rows, request.query.rows)
    assert np.array_equal(decoded.query.offsets, request.query.offsets)
    assert decoded.query.edge_fraction == request.query.edge_fraction and decoded.window == request.window
    assert wire.peek_request(wire.encode_request(request))["map_id"] == request.map_id


@FAST
@given(status=st.sampled_from(wire.STATUSES), x=finite, y=finite, yaw=st.floats(-3.2, 3.2), score=st.floats(0, 1),
       reason=st.text(max_size=200))
def test_replies_survive_encode_decode(status, x, y, yaw, score, reason):
    reply = wire.LocalizeReply(status, robot_id="r1", reason=reason, pose=(x, y, yaw), score=score,
                               covariance=np.eye(3), timings_ms={"total": 1.5})
    decoded = wire.decode_reply(wire.encode_reply(reply))
    assert (decoded.status, decoded.reason, decoded.pose, decoded.score) == (status, reason, (x, y, yaw), score)
    assert np.array_equal(decoded.covariance, np.eye(3)) and decoded.timings_ms == {"total": 1.5}
    assert wire.peek_reply_status(wire.encode_reply(reply)) == status


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_request_fields_are_refused(bad):
    request = wire.LocalizeRequest("r1", "floor", 0, 0, EdgeQuery(np.zeros(10, np.int16), np.zeros(10, np.int16), 0.05),
                                   window=SearchWindow(1, 2, 0.1, 0.5, 0.3))
    header_len = wire.PREFIX.unpack_from(wire.encode_request(request))[3]
    frame = wire.encode_request(request)
    header = json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + header_len])
    header["window"]["x"] = bad
    text = json.dumps(header).encode()  # json writes NaN / Infinity, which the decoder must refuse
    forged = wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REQUEST, len(text)) + text + \
        frame[wire.PREFIX.size + header_len:]
    with pytest.raises(wire.WireError):
        wire.decode_request(forged)


def reference_depth(text: bytes) -> tuple[int, bool]:
    """The deepest nesting of brackets outside strings, read one character at a time as JSON reads
    strings, and whether a backslash stands outside a string (where JSON has none, and the
    decoders' scan may read the text otherwise: the parser refuses it there anyway)."""
    depth = deepest = 0
    in_string = escaped = stray_backslash = False
    for char in text.decode("latin-1"):
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char == "\\":
            stray_backslash = True
        elif char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    return deepest, stray_backslash


def depth_of_json(value) -> int:
    if isinstance(value, (list, dict)):
        items = value.values() if isinstance(value, dict) else value
        return 1 + max((depth_of_json(v) for v in items), default=0)
    return 0


@settings(FAST, max_examples=400)
@given(text=st.text(st.sampled_from('[[{{]}"\\a:,1 '), max_size=80).map(str.encode))
@example(text=b'"' + b"[" * 12)  # an unterminated string: its brackets do not nest (the old scan counted them)
@example(text=b'["\\\\"' + b"[" * 12)  # an escaped backslash escapes no quote: the string ends
@example(text=b'["\\"' + b"[" * 12)  # an escaped quote: the string goes on
@example(text=b"[" * 9 + b"]" * 9)
@example(text=b'[["\\\\\\"]"' + b"[" * 7 + b"]" * 9)  # JSON 9 deep behind an escaped quote
def test_the_header_depth_scan_reads_strings_and_escapes_as_json_does(text):
    frame = wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REQUEST, len(text)) + text
    try:
        wire.decode_request(frame)
        deep = False
    except wire.WireError as error:
        deep = "nests deeper" in str(error)
    depth, stray_backslash = reference_depth(text)
    if not stray_backslash:
        assert deep == (depth > wire.MAX_JSON_DEPTH), text
    try:
        parsed = json.loads(text)
    except ValueError:
        return
    assert deep == (depth_of_json(parsed) > wire.MAX_JSON_DEPTH), text


@settings(FAST, max_examples=400)
@given(text=st.text(st.sampled_from('[[{{]}"\\a:,1 '), max_size=80).map(str.encode))
@example(text=b'"' + b"[" * 12)
@example(text=b'"a"[' + b'"' + b"[" * 5)  # the last string unterminated
@example(text=b"]]" + b"[" * 3)
@example(text=b"[" * 5000)  # longer than a header: numpy's scan
def test_the_nesting_scan_equals_the_one_character_reference(text):
    """Both ways of the scan (texts without a backslash: strings blanked by a regex; with one:
    numpy's running sums) give the reference's depth wherever no backslash stands outside a string."""
    from fleet._checked import _nesting_depth

    depth, stray_backslash = reference_depth(text)
    if not stray_backslash:
        assert _nesting_depth(text) == depth, text
