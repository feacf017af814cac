"""Hostile headers against every decoder of the wire protocol (hypothesis; issue 16).

A valid message of each kind (request, reply, camera frame, odometry, velocity command, stamped
pose) is encoded, and its header JSON changed with its structure in mind, one field at a time,
writing raw JSON text where ``json.dumps`` cannot (a key twice, a 5000-digit integer, ``1e400``,
20,000 levels of ``[``, invalid UTF-8): deep nesting, huge and tiny numbers, wrong types,
duplicate keys, unicode, extra and missing fields, and bad array descriptions.

Each decoder is held to the contract of :mod:`fleet.wire`: it returns a message or raises
``WireError``, nothing else; what the contract refuses raises ``WireError`` (the peeks, which
check less, refuse what is wrong with the header JSON itself and the field they read); what it
allows decodes (extra unknown top-level fields, an optional field left out); and what decodes is
safe to use (a request's query and window, a reply's or pose's covariance).
"""

import copy
import json
import math
import time
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet import wire
from fleet.query import EdgeQuery, SearchWindow
from sim_fleet import _fuzz_mutations as fuzz
from sim_fleet import _fuzz_contract as contract
from sim_fleet._fuzz_contract import covariance_refused, lookup
from sim_fleet._fuzz_json import (Pairs, Raw, at, dotted, dumps, is_number, json_type, outside_int64, removed, replaced,
                                  walk)
from sim_fleet._fuzz_json import join_frame as frame
from sim_fleet._fuzz_json import split_frame as split
from test_wire_properties import DECODERS

# The contract's limits (test_the_contract_limits_and_statuses_are_named pins their values).
MAX_JSON_DEPTH = wire.MAX_JSON_DEPTH
MAX_COORDINATE_M = wire.MAX_COORDINATE_M
MAX_ANGLE_RAD = wire.MAX_ANGLE_RAD
MAX_SPEED_M_S = wire.MAX_SPEED_M_S
MAX_TURN_RAD_S = wire.MAX_TURN_RAD_S
MAX_REASON_CHARS = wire.MAX_REASON_CHARS
INT64 = 1 << 63

# Per kind of message: its full decoder, and a peek with the one field it reads.
FULL = {"request": "decode_request", "reply": "decode_reply", "camera_frame": "decode_camera_frame",
        "odometry": "decode_odometry", "velocity_command": "decode_velocity_command", "pose": "decode_pose"}
PEEKS = {"request": ("peek_request", "map_id"), "reply": ("peek_reply_status", "status")}
KINDS = tuple(FULL)
WITH_ARRAYS = ("request", "camera_frame")
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- raw JSON ------------------------------------------------------------------------------------


# --- one valid message of each kind --------------------------------------------------------------


def _covariance() -> np.ndarray:
    a = np.array([[0.2, 0.05, 0.0], [0.01, 0.1, 0.02], [0.0, 0.03, 0.05]])
    c = a @ a.T + 1e-4 * np.eye(3)
    return 0.5 * (c + c.T)


def valid_messages() -> dict[str, bytes]:
    n = 40
    query = EdgeQuery(np.arange(n, dtype=np.int16), np.arange(n, dtype=np.int16) - 20, 0.05, yaw_offset_rad=0.1,
                      orientation=(np.arange(n) % 3).astype(np.uint8))
    request = wire.LocalizeRequest(
        "r1", "floor", 3, 10, query,
        camera={"id": "cam0", "width": 64, "height": 48, "fx": 45.0, "fy": 45.0, "cx": 32.0, "cy": 24.0,
                "distortion": [0.01, -0.002, 0.0, 0.0, 0.0]},
        window=SearchWindow(1.0, 2.0, 0.1, 0.5, 0.3), deadline_ns=time.time_ns() + 10**9, top_k=5)
    reply = wire.LocalizeReply(
        "ok", robot_id="r1", map_id="floor", seq=3, capture_time_ns=10, pose=(1.0, 2.0, 0.1), score=0.8,
        covariance=_covariance(), ambiguity=0.5, p_right=0.9,
        hypotheses=({"x": 1.0, "y": 2.0, "yaw": 0.1, "score": 0.8, "p_right": 0.9},
                    {"x": 4.0, "y": -2.0, "yaw": 3.0, "score": 0.6}),
        worker_id="w0", timings_ms={"queue": 1.0, "match": 4.5, "total": 6.0})
    return {
        "request": wire.encode_request(request),
        "reply": wire.encode_reply(reply),
        "camera_frame": wire.encode_camera_frame(wire.CameraFrame(
            robot_id="r1", time_ns=5, width=8, height=6, encoding="gray8", data=np.zeros((6, 8), np.uint8), seq=2)),
        "odometry": wire.encode_odometry(wire.Odometry(robot_id="r1", time_ns=5, twist=(0.1, 0.0, 0.2), seq=2)),
        "velocity_command": wire.encode_velocity_command(wire.VelocityCommand(robot_id="r1", time_ns=5,
                                                                              twist=(0.1, 0.0, 0.2), seq=2)),
        "pose": wire.encode_pose(wire.PoseStamped(robot_id="r1", time_ns=5, pose=(1.0, 2.0, 0.1), source="fused",
                                                  covariance=_covariance(), seq=2)),
    }


VALID = valid_messages()
BASE = {kind: split(data) for kind, data in VALID.items()}


# --- the contract per field ----------------------------------------------------------------------
# Dotted paths, "*" for any list index or object key. Rules: ("int", lo, hi), ("num", lo, hi) a
# finite number, ("fin", floor?) finite (far out: the receiver may bound it), ("pos",) > 0,
# ("name",) a valid name, ("rname",) one or "", ("str", n) at most n characters, ("id", n) a
# worker id, ("enum", values), ("exact",) only the valid value (array descriptions, a frame's
# size), ("cov",) 9 numbers of a symmetric PSD matrix, ("obj",), ("list", n), ("any",).

_STAMP = ("int", 0, INT64 - 1)
_COORD = ("num", -MAX_COORDINATE_M, MAX_COORDINATE_M)
_ANGLE = ("num", -MAX_ANGLE_RAD, MAX_ANGLE_RAD)
_UNIT = ("num", 0.0, 1.0)
_SPEED = ("num", -MAX_SPEED_M_S, MAX_SPEED_M_S)
_STREAM = {"robot_id": ("name",), "seq": _STAMP, "time_ns": _STAMP, "arrays": ("obj",)}
_TWIST = {**_STREAM, "twist": ("obj",), "twist.vx": _SPEED, "twist.vy": _SPEED,
          "twist.omega": ("num", -MAX_TURN_RAD_S, MAX_TURN_RAD_S)}
_ARRAYS = {"arrays": ("obj",), "arrays.*": ("exact",), "arrays.*.dtype": ("exact",), "arrays.*.shape": ("exact",),
           "arrays.*.shape.*": ("exact",), "arrays.*.offset": ("exact",)}
SPEC = {
    "request": {
        "robot_id": ("name",), "map_id": ("name",), "seq": _STAMP, "capture_time_ns": _STAMP, "deadline_ns": _STAMP,
        "top_k": ("int", 1, wire.MAX_TOP_K), "edge_fraction": _UNIT, "yaw_offset_rad": _ANGLE, "window": ("obj",),
        "window.x": _COORD, "window.y": _COORD, "window.yaw": _ANGLE, "window.m_d": ("num", 0.0, MAX_COORDINATE_M),
        "window.m_theta": ("num", 0.0, MAX_ANGLE_RAD), "camera": ("obj",), "camera.id": ("any",),
        "camera.width": ("int", 1, 8192), "camera.height": ("int", 1, 8192), "camera.fx": ("pos",),
        "camera.fy": ("pos",), "camera.cx": ("fin",), "camera.cy": ("fin",), "camera.distortion": ("list", 14),
        "camera.distortion.*": ("fin",), **_ARRAYS},
    "reply": {
        "status": ("enum", wire.STATUSES), "reason": ("str", MAX_REASON_CHARS), "robot_id": ("rname",),
        "map_id": ("rname",), "seq": _STAMP, "capture_time_ns": _STAMP, "pose": ("obj",), "pose.x": _COORD,
        "pose.y": _COORD, "pose.yaw": _ANGLE, "score": _UNIT, "covariance": ("cov",), "covariance.*": ("cov",),
        "ambiguity": ("fin", 0.0), "p_right": _UNIT, "hypotheses": ("list", 64), "hypotheses.*": ("obj",),
        "hypotheses.*.x": _COORD, "hypotheses.*.y": _COORD, "hypotheses.*.yaw": _ANGLE,
        "hypotheses.*.score": _UNIT, "hypotheses.*.p_right": _UNIT, "worker_id": ("id", 200),
        "timings_ms": ("obj",), "timings_ms.*": ("fin",), "arrays": ("obj",)},
    "camera_frame": {**_STREAM, "encoding": ("exact",), "width": ("exact",), "height": ("exact",), **_ARRAYS},
    "odometry": _TWIST,
    "velocity_command": _TWIST,
    "pose": {**_STREAM, "source": ("enum", ("truth", "fused")), "pose": ("obj",), "pose.x": _COORD, "pose.y": _COORD,
             "pose.yaw": _ANGLE, "covariance": ("cov",), "covariance.*": ("cov",)},
}
# Fields that may be null (read as absent); fields that may be left out; fields that may not.
# The request's and reply's contract is the fuzzer's (one description); the streams' is added here.
NULLABLE = {
    **contract.NULLABLE,
    "camera_frame": {"seq"}, "odometry": {"seq"}, "velocity_command": {"seq"}, "pose": {"seq", "covariance"},
}
REMOVABLE = {kind: NULLABLE[kind] | ({"arrays"} if kind not in WITH_ARRAYS else set()) for kind in KINDS}
REMOVABLE["reply"] |= {"hypotheses.*", "timings_ms.*"}
REQUIRED = {
    **contract.REQUIRED,
    "camera_frame": {"robot_id", "time_ns", "encoding", "width", "height", "arrays", "arrays.image",
                     "arrays.*.dtype", "arrays.*.shape", "arrays.*.shape.*", "arrays.*.offset"},
    "odometry": {"robot_id", "time_ns", "twist", "twist.*"},
    "velocity_command": {"robot_id", "time_ns", "twist", "twist.*"},
    "pose": {"robot_id", "time_ns", "source", "pose", "pose.*", "covariance.*"},
}


def not_finite(value) -> bool:
    if isinstance(value, dict):
        return any(not_finite(v) for v in value.values())
    if isinstance(value, list):
        return any(not_finite(v) for v in value)
    return isinstance(value, float) and not math.isfinite(value)


def judge(kind: str, path: tuple, value, original, after: dict) -> bool | None:
    """Whether the contract refuses ``value`` at ``path`` of a ``kind`` header (``after``: the header
    with it): True, False, or None (not decided here: the receiver's to choose)."""
    if outside_int64(value) or not_finite(value):
        return True
    rule = SPEC[kind].get(lookup(SPEC[kind], path))
    if value is None:
        if lookup(NULLABLE[kind], path):
            return False
        if rule is None or rule[0] == "any" or path[0] == "camera" or path == ("arrays",):
            return None
        return True
    if rule is None or rule[0] == "any":
        return None
    what = rule[0]
    if what == "exact":
        return json.dumps(value) != json.dumps(original)
    if what == "cov":
        return covariance_refused(after.get("covariance"))
    if what == "obj":
        return True if not isinstance(value, dict) else None
    if what == "list":
        if path == ("camera", "distortion") and is_number(value):
            return None  # one number for [k1]: test_camera_distortion_is_a_list decides it, on its own
        return True if not isinstance(value, list) or len(value) > rule[1] else None
    if what in ("name", "rname"):
        return not (wire.is_valid_name(value) or what == "rname" and value == "")
    if what == "enum":
        return value not in rule[1]
    if what in ("str", "id"):
        if not isinstance(value, str) or len(value) > rule[1]:
            return True
        if any(0xD800 <= ord(c) <= 0xDFFF for c in value):
            return None
        return None if what == "id" and not wire.is_valid_name(value) else False  # "" or "w0+w1": the receiver's call
    if not is_number(value):
        # A camera field other than width, height, fx and fy may be a list, as distortion is.
        return None if path[0] == "camera" and what == "fin" and isinstance(value, list) else True
    if what == "int":
        return isinstance(value, float) or not rule[1] <= value <= rule[2]
    if what == "num":
        return not rule[1] <= value <= rule[2]
    if what == "pos":
        return True if value <= 0 else None
    if what == "fin":
        if len(rule) > 1 and value < rule[1]:
            return True
        return None if abs(value) > 1e6 or path[0] == "camera" else False
    raise AssertionError(what)


# --- paths ---------------------------------------------------------------------------------------


def depth_of(value) -> int:
    if isinstance(value, dict):
        return 1 + max((depth_of(v) for v in value.values()), default=0)
    if isinstance(value, list):
        return 1 + max((depth_of(v) for v in value), default=0)
    return 0


# --- a hostile message, and what each decoder must do with it ------------------------------------


@dataclass
class Case:
    kind: str  # the kind of message it was made from
    data: bytes
    refused: bool | None  # does the contract refuse it (None: not decided here)
    what: str
    header_level: bool = False  # refused for its JSON itself: the peeks must refuse it too
    path: tuple = ()


def case(kind, header, payload, path, what, refused, header_level=False) -> Case:
    return Case(kind, frame(BASE[kind][0], header, payload), refused, what, header_level, path)


def outcome(name: str, c: Case):
    """``(message, None)`` or ``(None, the WireError's text)``; anything else escaping fails the test."""
    try:
        return DECODERS[name](c.data), None
    except wire.WireError as error:
        assert str(error), f"{name}: a WireError must say what is wrong ({c.what})"
        return None, str(error)
    except Exception as error:  # RecursionError, OverflowError, a plain ValueError, TypeError, MemoryError
        pytest.fail(f"{name} raised {type(error).__name__} on {c.kind} [{c.what}]: {str(error)[:200]}")


def expected(name: str, c: Case) -> bool | None:
    """Whether ``name`` must refuse ``c`` (True), accept it (False), or may do either (None)."""
    if name == FULL[c.kind]:
        return c.refused
    if c.kind in PEEKS and name == PEEKS[c.kind][0]:
        if c.refused is False or c.header_level or c.path[:1] == (PEEKS[c.kind][1],):
            return c.refused
        return None
    return True  # another kind's decoder: the kind in the prefix is wrong


def check_safe(name: str, message) -> None:
    """What decoded must be usable downstream without an exception or a non-finite number."""
    if name == "decode_request":
        message.query.orientations()
        assert 0 <= message.seq < INT64 and 0 <= message.deadline_ns < INT64
        assert math.isfinite((message.deadline_ns - time.time_ns()) / 1e9)  # the scheduler's budget
        window = message.window
        if window is not None:
            for width in (350, 720, 1440):
                first, count = window.shift_range(width)  # count 0: no column within a tiny m_theta
                assert 0 <= first < width and 0 <= count <= width, (window, width, first, count)
            assert window.template_mask(np.zeros((3, 2))).shape == (3,)
    elif name == "peek_request":
        deadline = message.get("deadline_ns") if isinstance(message, dict) else None
        if isinstance(deadline, int) and not isinstance(deadline, bool) and deadline:
            assert math.isfinite((deadline - time.time_ns()) / 1e9)  # the scheduler's budget
    elif name in ("decode_reply", "decode_pose"):
        assert message.pose is None or all(math.isfinite(v) for v in message.pose)
        if name == "decode_reply":
            assert message.score is None or 0.0 <= message.score <= 1.0
            assert all(math.isfinite(v) for h in message.hypotheses for v in h.values())
            assert all(math.isfinite(v) for v in message.timings_ms.values())
        c = message.covariance
        if c is not None:
            c = np.asarray(c, np.float64)
            assert c.shape == (3, 3) and np.all(np.isfinite(c)), c
            scale = max(float(np.abs(c).max()), 1e-12)
            assert np.abs(c - c.T).max() <= 1e-6 * scale, f"covariance not symmetric: {c}"
            assert np.linalg.eigvalsh(0.5 * (c + c.T)).min() >= -1e-6 * scale, f"covariance not PSD: {c}"
    elif name in ("decode_odometry", "decode_velocity_command"):
        assert all(math.isfinite(v) for v in message.twist)


def check(c: Case) -> None:
    for name in DECODERS:
        message, error = outcome(name, c)
        must = expected(name, c)
        if must is True:
            assert message is None, f"{name} accepted {c.kind} [{c.what}], which the contract refuses"
        elif must is False:
            assert message is not None, f"{name} refused {c.kind} [{c.what}], which the contract allows: {error}"
        if message is not None:
            check_safe(name, message)


# --- the families --------------------------------------------------------------------------------

HUGE = fuzz.HUGE + (math.inf, -math.inf, math.nan)
TINY = fuzz.TINY
WRONG = fuzz.WRONG
UNICODE = fuzz.UNICODE_TEXT + ("r1\n",)
INVALID_UTF8 = fuzz.INVALID_UTF8
DTYPES = (">i2", "V8", "(3,)i2", "O", "<c16", "", "i2", "=i2", "<i8", "<u2", "<f2", "<f4", "<U2", "S2", "|b1",
          "<M8[ns]", "i2,i2", "<i2 ", "\u00fc", "|V0", "[('a', '<i2')]", ">f8", "<u1", 5, None, ["<i2"], {"a": 1}, True)

kinds = st.sampled_from(KINDS)


def number_value(raw):
    """A :class:`Raw` number as JSON reads it, or None when it is too long for Python to read."""
    try:
        return json.loads(raw.text)
    except ValueError:
        return None


@st.composite
def numbers(draw, kind, values):
    """A numeric field of ``kind`` set to one of ``values``."""
    _, header, payload = BASE[kind]
    path = draw(st.sampled_from([p for p, v in walk(header) if is_number(v)]))
    value = draw(values)
    what = f"{dotted(path)}={value!r}"
    after = replaced(header, path, value)
    if isinstance(value, Raw):
        parsed = number_value(value)
        if parsed is None or not math.isfinite(parsed) or outside_int64(parsed):
            return case(kind, after, payload, path, what, True, header_level=True)
        if parsed == 0 and value.text not in (b"-0", b"0e0"):  # 1e-400 underflows to 0: not decided here
            return case(kind, after, payload, path, what, None)
        value = parsed
    refused = judge(kind, path, value, at(header, path), replaced(header, path, value))
    return case(kind, after, payload, path, what, refused, header_level=outside_int64(value) or not_finite(value))


@st.composite
def deep_nesting(draw, kind):
    """The header, a field, a nested field or an extra one nested 9 to 20,000 levels (or as deep as
    the header has room for)."""
    code, header, payload = BASE[kind]
    style = draw(st.sampled_from(("lists", "objects", "mixed", "unclosed")))
    per_level = {"lists": 2, "objects": 6, "mixed": 4, "unclosed": 1}[style]
    where = draw(st.sampled_from(("header", "field", "nested", "extra", "fill")))
    base = len(dumps(header))
    room = (wire.MAX_HEADER_BYTES - (0 if where == "header" else base + 40)) // per_level
    depth = room if where == "fill" else min(room, draw(st.one_of(st.integers(MAX_JSON_DEPTH + 1, 20000),
                                                                   st.sampled_from((9, 10, 100, 1000, 20000)))))
    text = {"lists": "[" * depth + "]" * depth, "objects": '{"a":' * depth + "0" + "}" * depth,
            "mixed": '[{"a":' * (depth // 2) + "0" + "}]" * (depth // 2), "unclosed": "[" * depth}[style]
    if where == "header":
        return case(kind, text.encode(), payload, (), f"the header, {style} {depth} deep", True, header_level=True)
    if where in ("extra", "fill"):
        path = ("zz_deep",)
    else:
        path = draw(st.sampled_from([p for p, _ in walk(header) if (len(p) == 1) == (where == "field")]))
    return case(kind, replaced(header, path, Raw(text)), payload, path, f"{dotted(path)}, {style} {depth} deep",
                True, header_level=True)


@st.composite
def wrong_types(draw, kind):
    """A field, leaf or object, set to a value of another JSON type."""
    _, header, payload = BASE[kind]
    path = draw(st.sampled_from([p for p, _ in walk(header)]))
    original = at(header, path)
    value = draw(st.sampled_from([v for v in WRONG if json_type(v) != json_type(original)]))
    after = replaced(header, path, value)
    return case(kind, after, payload, path, f"{dotted(path)}={value!r}", judge(kind, path, value, original, after))


@st.composite
def duplicate_keys(draw, kind):
    """A key twice in one object: the header or one inside it; the same value again, or another."""
    _, header, payload = BASE[kind]
    path = draw(st.sampled_from([()] + [p for p, v in walk(header) if isinstance(v, dict) and v]))
    obj = at(header, path)
    key = draw(st.sampled_from(sorted(obj)))
    second = draw(st.sampled_from([obj[key], 0, "x", None, {}, [], 1e306, "no-such-map"]))
    pairs = Pairs(obj.items())
    pairs.insert(draw(st.integers(0, len(pairs))), (key, second))
    out = pairs if path == () else replaced(header, path, pairs)
    return case(kind, out, payload, path + (key,), f"{dotted(path + (key,))} twice, then {second!r}", True,
                header_level=True)


@st.composite
def unicode(draw, kind):
    """Non-ASCII text, lone surrogates, NUL, a BOM, invalid UTF-8 in a string or a renamed key."""
    _, header, payload = BASE[kind]
    how = draw(st.sampled_from(("escaped", "utf8", "invalid", "bom", "key")))
    if how == "bom":
        return case(kind, b"\xef\xbb\xbf" + dumps(header), payload, (), "a byte order mark first", True,
                    header_level=True)
    if how == "key":
        key = draw(st.sampled_from(sorted(header)))
        renamed = key[:-1] + draw(st.sampled_from(("\u0131", "\u00e9", "\ud800", "\u200b")))
        out = Pairs((renamed if k == key else k, v) for k, v in header.items())
        refused = True if lookup(REQUIRED[kind], (key,)) else False if lookup(REMOVABLE[kind], (key,)) else None
        return case(kind, out, payload, (key,), f"key {key!r} renamed {renamed!r}", refused)
    path = draw(st.sampled_from([p for p, v in walk(header) if isinstance(v, str)]))
    original = at(header, path)
    if how == "invalid":
        junk = draw(st.sampled_from(INVALID_UTF8))
        text = json.dumps(original).encode()[1:-1]
        cut = draw(st.integers(0, len(text)))
        value = Raw(b'"' + text[:cut] + junk + text[cut:] + b'"')
        return case(kind, replaced(header, path, value), payload, path, f"{dotted(path)} holds {junk!r}", True,
                    header_level=True)
    value = draw(st.one_of(st.sampled_from(UNICODE), st.text(st.characters(blacklist_categories=()), max_size=8)))
    surrogates = any(0xD800 <= ord(c) <= 0xDFFF for c in value)
    if how == "utf8":  # unescaped; a lone surrogate so written is not UTF-8
        written = Raw(json.dumps(value, ensure_ascii=False).encode("utf-8", "surrogatepass"))
        if surrogates:
            return case(kind, replaced(header, path, written), payload, path, f"{dotted(path)}={value!r} as bytes",
                        True, header_level=True)
    else:
        written = value
    after = replaced(header, path, value)
    return case(kind, replaced(header, path, written), payload, path, f"{dotted(path)}={value!r}",
                judge(kind, path, value, original, after))


benign = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-INT64, INT64 - 1),
              st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=12),
              st.sampled_from(("[[[[[[[[[[[[[[[[", '\\"{{{{{{{{{{{{{{', "]]]]}}}}", "\\"))),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6).filter(lambda v: depth_of(v) < MAX_JSON_DEPTH)


@st.composite
def extra_fields(draw, kind):
    """One to three unknown top-level fields: forward compatibility, still valid."""
    _, header, payload = BASE[kind]
    names = draw(st.lists(st.text(max_size=12).filter(lambda n: n not in header), min_size=1, max_size=3,
                          unique=True))
    pairs = Pairs(header.items())
    for name in names:
        pairs.insert(draw(st.integers(0, len(pairs))), (name, draw(benign)))
    return case(kind, pairs, payload, (), f"extra fields {names}", False)


@st.composite
def missing_fields(draw, kind):
    """One field, at any depth, left out."""
    _, header, payload = BASE[kind]
    path = draw(st.sampled_from([p for p, _ in walk(header)]))
    refused = True if lookup(REQUIRED[kind], path) else False if lookup(REMOVABLE[kind], path) else None
    if path[0] == "camera":
        refused = None
    return case(kind, removed(header, path), payload, path, f"{dotted(path)} left out", refused)


@st.composite
def array_descriptions(draw, kind):
    """An array's dtype, shape or offset changed; two arrays over the same bytes; more than 8
    arrays; an array entry or ``arrays`` that is not an object."""
    _, header, payload = BASE[kind]
    names = sorted(header["arrays"])
    name = draw(st.sampled_from(names))
    spec = header["arrays"][name]
    how = draw(st.sampled_from(("dtype", "shape", "offset", "overlap", "too_many", "entry", "arrays", "empty")))
    if how == "empty":  # no bytes, yet 2**60 elements of 8 bytes: numpy's reshape raised ValueError
        value = {"dtype": draw(st.sampled_from(("<f8", "<i8", "<u8"))), "offset": 0,
                 "shape": draw(st.permutations([0, 2**20, 2**20, 2**20]))}
        path = ("arrays", name)
    elif how == "dtype":
        value = draw(st.one_of(st.sampled_from(DTYPES), st.text(max_size=6)).filter(lambda d: d != spec["dtype"]))
        path = ("arrays", name, "dtype")
    elif how == "shape":
        n = spec["shape"][0]
        value = draw(st.one_of(
            st.sampled_from(([-1], [-n], [True], [str(n)], str(n), [float(n)], [10**20], [INT64], [2**64],
                             [n, 1, 1, 1, 1], [1] * 9, [0, 10**20], [10**20, 0], [0, 2**62, 2**62], [0, INT64 - 1],
                             [n + 1], [n - 1], [], [[n]], n, None, {"n": n}, [n, 0])),
            st.lists(st.integers(-2**70, 2**70), max_size=6),
        ).filter(lambda s: json.dumps(s) != json.dumps(spec["shape"])))
        path = ("arrays", name, "shape")
    elif how == "offset":
        offset = spec["offset"]
        value = draw(st.one_of(
            st.sampled_from((-1, -INT64, str(offset), float(offset), True, None, [offset], len(payload),
                             len(payload) + 1, 10**20, 2**64, offset + 1)),
            st.integers(-2**70, 2**70)).filter(lambda o: json.dumps(o) != json.dumps(offset)))
        path = ("arrays", name, "offset")
    elif how == "overlap" and len(names) > 1:
        other = draw(st.sampled_from([n for n in names if n != name]))
        size = np.dtype(spec["dtype"]).itemsize * math.prod(spec["shape"])
        other_size = np.dtype(header["arrays"][other]["dtype"]).itemsize * math.prod(header["arrays"][other]["shape"])
        start = min(spec["offset"] + draw(st.integers(0, size - 1)), len(payload) - other_size)
        if start == header["arrays"][other]["offset"]:
            start = spec["offset"]
        return case(kind, replaced(header, ("arrays", other, "offset"), start), payload, ("arrays",),
                    f"arrays.{other} at {start}, over arrays.{name}", True)
    elif how in ("too_many", "overlap"):
        arrays = copy.deepcopy(header["arrays"])
        extra = draw(st.integers(9 - len(arrays), 12))
        for i in range(extra):
            arrays[f"extra{i}"] = {"dtype": "|u1", "shape": [1], "offset": len(payload) + i}
        return case(kind, replaced(header, ("arrays",), arrays), payload + bytes(extra), ("arrays",),
                    f"{len(arrays)} arrays", True)
    elif how == "entry":
        value = draw(st.sampled_from(([spec], "<i2", 5, None, True, [])))
        path = ("arrays", name)
    else:
        value = draw(st.sampled_from(([], "rows", 5, True, [header["arrays"]], None)))
        path = ("arrays",)
    return case(kind, replaced(header, path, value), payload, path, f"{dotted(path)}={value!r}", True)


# --- the properties ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_deep_nesting_is_refused_by_every_decoder(kind, data):
    check(data.draw(deep_nesting(kind)))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_huge_numbers_are_refused_where_out_of_range(kind, data):
    check(data.draw(numbers(kind, st.one_of(st.sampled_from(HUGE), st.floats(), st.integers(-2**80, 2**80)))))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_tiny_numbers_decode_or_are_refused_by_the_range(kind, data):
    check(data.draw(numbers(kind, st.sampled_from(TINY))))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_wrong_types_are_refused(kind, data):
    check(data.draw(wrong_types(kind)))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_duplicate_keys_are_refused(kind, data):
    check(data.draw(duplicate_keys(kind)))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_unicode_and_invalid_utf8(kind, data):
    check(data.draw(unicode(kind)))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_extra_top_level_fields_still_decode(kind, data):
    c = data.draw(extra_fields(kind))
    check(c)
    assert same(DECODERS[FULL[kind]](c.data), DECODERS[FULL[kind]](VALID[kind]))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_missing_fields_are_refused_when_required(kind, data):
    check(data.draw(missing_fields(kind)))


@pytest.mark.parametrize("kind", WITH_ARRAYS)
@settings(FAST, max_examples=60)
@given(data=st.data())
def test_bad_array_descriptions_are_refused(kind, data):
    check(data.draw(array_descriptions(kind)))


def same(a, b) -> bool:
    """Equal decoded messages (numpy arrays compared by value)."""
    left, right = vars(a), vars(b)
    if left.keys() != right.keys():
        return False
    for key in left:
        x, y = left[key], right[key]
        if isinstance(x, EdgeQuery) or isinstance(y, EdgeQuery):  # a request's edges: arrays again
            if not (isinstance(x, EdgeQuery) and isinstance(y, EdgeQuery) and same(x, y)):
                return False
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


# --- the inputs of issue 16, one by one: each failed on the decoders before the contract ---------


def _kind_code(name: str) -> int:
    kind = next(k for k, full in FULL.items() if full == name or PEEKS.get(k, ("",))[0] == name)
    return BASE[kind][0]


@pytest.mark.parametrize("name", sorted(DECODERS))
@pytest.mark.parametrize("text", ["[" * 30000 + "]" * 30000, "[" * 60000, '{"a":' * 10000 + "1" + "}" * 10000],
                         ids=["60KB-of-brackets", "60KB-unclosed", "objects"])
def test_a_deeply_nested_header_is_a_wire_error_not_a_recursion_error(name, text):
    data = frame(_kind_code(name), text.encode())
    with pytest.raises(wire.WireError):
        DECODERS[name](data)


@pytest.mark.parametrize("kind", KINDS)
def test_a_deep_field_behind_a_valid_header_is_a_wire_error(kind):
    code, header, payload = BASE[kind]
    depth = (wire.MAX_HEADER_BYTES - len(dumps(header)) - 20) // 2
    data = frame(code, replaced(header, ("zz",), Raw("[" * depth + "]" * depth)), payload)
    assert wire.PREFIX.unpack_from(data)[3] <= wire.MAX_HEADER_BYTES
    for name in (FULL[kind],) + ((PEEKS[kind][0],) if kind in PEEKS else ()):
        with pytest.raises(wire.WireError):
            DECODERS[name](data)


def test_nesting_up_to_the_limit_decodes_and_one_more_level_is_refused():
    code, header, payload = BASE["request"]
    levels = MAX_JSON_DEPTH - 1  # the header object is the first level
    fits = frame(code, {**header, "zz": Raw("[" * levels + "]" * levels)}, payload)
    deeper = frame(code, {**header, "zz": Raw("[" * (levels + 1) + "]" * (levels + 1))}, payload)
    wire.decode_request(fits)
    with pytest.raises(wire.WireError):
        wire.decode_request(deeper)
    with pytest.raises(wire.WireError):
        wire.peek_request(deeper)


def test_brackets_inside_strings_are_not_nesting():
    code, header, payload = BASE["reply"]
    text = '[[[[{{{{ \\" [[[[[[[[ \\\\'
    reply = wire.decode_reply(frame(code, {**header, "reason": "[" * 100 + text + "{" * 100, "zz": "]]]]" * 20}))
    assert reply.reason.startswith("[" * 100)


@pytest.mark.parametrize("path", [("window", "yaw"), ("yaw_offset_rad",), ("window", "x"), ("window", "y"),
                                  ("window", "m_d"), ("window", "m_theta")], ids=dotted)
@pytest.mark.parametrize("value", [1e306, -1e306, 1e308], ids=str)
def test_a_window_or_yaw_offset_of_1e306_is_refused(path, value):
    code, header, payload = BASE["request"]
    data = frame(code, replaced(header, path, value), payload)
    with pytest.raises(wire.WireError):
        wire.decode_request(data)


@pytest.mark.parametrize("deadline", [10**30, 2**63, 2**64, Raw("9" * 5000), 1e30, -1], ids=repr)
def test_a_huge_deadline_is_refused_by_the_decoder_and_by_the_schedulers_peek(deadline):
    code, header, payload = BASE["request"]
    data = frame(code, {**header, "deadline_ns": deadline}, payload)
    with pytest.raises(wire.WireError):
        wire.decode_request(data)
    if deadline != -1 and not isinstance(deadline, float):  # the peek checks the JSON's integers at least
        with pytest.raises(wire.WireError):
            wire.peek_request(data)


@pytest.mark.parametrize("name", sorted(DECODERS))
@pytest.mark.parametrize("number", [Raw("9" * 5000), Raw("1e400"), Raw("-1e400"), 2**63, 10**30])
def test_numbers_past_a_double_or_an_int64_are_wire_errors(name, number):
    kind = next(k for k in KINDS if name in (FULL[k], PEEKS.get(k, ("",))[0]))
    code, header, payload = BASE[kind]
    with pytest.raises(wire.WireError):
        DECODERS[name](frame(code, {**header, "zz": number}, payload))


COVARIANCES = {
    "strings": ["a"] * 9, "number-strings": ["0.1"] * 9, "inf-string": ["inf"] + [0.0] * 8,
    "nan-string": ["nan"] + [0.0] * 8, "null-inside": [None] + [0.1] * 8, "Infinity": [Raw("Infinity")] + [0.0] * 8,
    "NaN": [Raw("NaN")] + [0.0] * 8, "1e400": [Raw("1e400")] + [0.0] * 8,
    "asymmetric": [1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    "not-psd": [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    "indefinite": [1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0], "eight": [0.1] * 8, "ten": [0.1] * 10,
    "nested": [[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], "bools": [True] * 9, "a-string": "eye", "object": {"a": 1},
}


@pytest.mark.parametrize("kind", ["reply", "pose"])
@pytest.mark.parametrize("bad", list(COVARIANCES), ids=str)
def test_a_covariance_must_be_nine_finite_numbers_of_a_symmetric_psd_matrix(kind, bad):
    code, header, payload = BASE[kind]
    with pytest.raises(wire.WireError):
        DECODERS[FULL[kind]](frame(code, {**header, "covariance": COVARIANCES[bad]}, payload))


@pytest.mark.parametrize("kind", ["reply", "pose"])
def test_a_psd_covariance_and_none_decode(kind):
    code, header, payload = BASE[kind]
    for good in (None, [0.0] * 9, np.ravel(_covariance()).tolist(), [1.0, 0, 0, 0, 1.0, 0, 0, 0, 0.0]):
        decoded = DECODERS[FULL[kind]](frame(code, {**header, "covariance": good}, payload))
        assert (decoded.covariance is None) == (good is None)


@pytest.mark.parametrize("key", ["map_id", "robot_id", "seq"])
def test_a_key_twice_is_refused_so_that_scheduler_and_worker_cannot_disagree(key):
    code, header, payload = BASE["request"]
    pairs = Pairs(header.items())
    pairs.append((key, "no-such-map" if key != "seq" else 4))
    data = frame(code, pairs, payload)
    with pytest.raises(wire.WireError):
        wire.decode_request(data)
    with pytest.raises(wire.WireError):
        wire.peek_request(data)


ARRAY_CASES = {
    "big-endian": ("rows", "dtype", ">i2"), "void": ("rows", "dtype", "V8"), "subarray": ("rows", "dtype", "(3,)i2"),
    "object": ("rows", "dtype", "O"), "complex": ("rows", "dtype", "<c16"), "empty-dtype": ("rows", "dtype", ""),
    "no-byte-order": ("rows", "dtype", "i2"), "dtype-number": ("rows", "dtype", 5),
    "shape-string": ("rows", "shape", ["40"]), "shape-float": ("rows", "shape", [40.0]),
    "shape-bool": ("orientation", "shape", [True]), "shape-negative": ("rows", "shape", [-1]),
    "shape-huge": ("rows", "shape", [10**20]), "shape-five-dims": ("rows", "shape", [40, 1, 1, 1, 1]),
    "shape-zero-by-huge": ("rows", "shape", [0, 10**20]),
    "shape-zero-by-2**62-squared": ("rows", "shape", [0, 2**62, 2**62]),
    "shape-not-a-list": ("rows", "shape", "40"), "offset-string": ("rows", "offset", "0"),
    "offset-float": ("rows", "offset", 0.0), "offset-bool": ("offsets", "offset", True),
    "offset-negative": ("rows", "offset", -1), "offset-past-the-end": ("orientation", "offset", 10**6),
    "overlap": ("offsets", "offset", 0), "overlap-partly": ("offsets", "offset", 2),
    "entry-not-an-object": ("rows", None, ["<i2", [40], 0]),
}


@pytest.mark.parametrize("bad", list(ARRAY_CASES), ids=str)
def test_bad_array_descriptions_are_wire_errors(bad):
    name, key, value = ARRAY_CASES[bad]
    code, header, payload = BASE["request"]
    path = ("arrays", name) + ((key,) if key else ())
    with pytest.raises(wire.WireError):
        wire.decode_request(frame(code, replaced(header, path, value), payload))


def test_more_than_eight_arrays_are_refused():
    code, header, payload = BASE["request"]
    arrays = {**header["arrays"], **{f"x{i}": {"dtype": "|u1", "shape": [1], "offset": len(payload) + i}
                                     for i in range(6)}}
    with pytest.raises(wire.WireError):
        wire.decode_request(frame(code, {**header, "arrays": arrays}, payload + bytes(6)))


@pytest.mark.parametrize("distortion", [0.01, "0.01", {"k1": 0.01}, [0.0] * 15, [math.inf], [None]], ids=repr)
def test_camera_distortion_is_a_list_of_at_most_14_finite_numbers(distortion):
    code, header, payload = BASE["request"]
    data = frame(code, replaced(header, ("camera", "distortion"), distortion), payload)
    with pytest.raises(wire.WireError):
        wire.decode_request(data)


def test_the_contract_limits_and_statuses_are_named():
    assert (wire.MAX_JSON_DEPTH, wire.MAX_COORDINATE_M, wire.MAX_ANGLE_RAD, wire.MAX_SPEED_M_S, wire.MAX_TURN_RAD_S,
            wire.MAX_REASON_CHARS) == (8, 1e5, 100, 100, 100, 1000)
    assert {"internal_error", "bad_reply"} <= set(wire.STATUSES)


def test_the_valid_messages_decode():
    for kind, data in VALID.items():
        check(Case(kind, data, False, "valid"))
