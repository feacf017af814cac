"""``vgm fuzz``: hostile requests against a live scheduler and worker, and hostile replies to a client.

Each message is made from one valid request by one of the mutations in
:data:`MUTATIONS` and sent like a robot's request. The first twelve break the
frame (random, cut, flipped, oversized bytes, a wrong prefix, NaN, broken arrays,
an unknown map, edges off the cylinder). The others change the header JSON with
its structure in mind, one field at a time, writing raw JSON text where
``json.dumps`` cannot (:class:`Raw`, :class:`Pairs`): nesting thousands of levels
deep, numbers that overflow a double or an int64 or underflow to zero, a value of
the wrong type, a key twice, non-ASCII text, lone surrogates and invalid UTF-8,
unknown extra fields, a field left out, and bad array descriptions (dtype,
shape, offset, overlapping arrays).

The rules every answer is held to:

* every message gets an answer (a reply frame that this side's decoder reads);
* a message this side's decoder refuses, or the protocol's contract refuses (what
  each mutation knows it broke), is never answered ``ok``;
* a ``valid`` message, and a valid one with extra unknown fields, is answered ``ok`` (or
  ``overloaded``, which is true of a saturated worker, and which the table shows);
* a message this side's decoder accepts whose window lies on a template of the map
  is never answered ``worker_failed``, ``internal_error`` or not at all
  (``valid_failed``: a bad batch-mate must not take it down);
* this side's decoder raises nothing but ``WireError`` (``escaped_here``).

Then the other direction, "replies to clients" (:func:`run_reply_fuzz`): a
hostile queryable in this process answers a :class:`fleet.client.LocalizationClient`'s
valid requests with replies mutated by :data:`REPLY_MUTATIONS`; the client must hand
back a reply every time, without raising or hanging, and an unreadable one as
``bad_reply``.

The report counts messages per mutation and replies per status.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from fleet import net, wire
from fleet.mapdb import MapDatabase, open_map
from fleet.query import SearchWindow

FRAME_MUTATIONS = ("random_bytes", "truncated", "bit_flips", "nan_field", "oversized", "huge_header_length",
                   "wrong_version", "wrong_kind", "bad_arrays", "unknown_map", "edges_off_the_cylinder", "valid")
HEADER_MUTATIONS = ("deep_nesting", "huge_numbers", "tiny_numbers", "wrong_types", "duplicate_keys", "unicode",
                    "extra_fields", "missing_fields")
ARRAY_MUTATIONS = ("array_dtype", "array_shape", "array_offset", "array_overlap")
MUTATIONS = FRAME_MUTATIONS + HEADER_MUTATIONS + ARRAY_MUTATIONS
REPLY_MUTATIONS = ("random_bytes", "truncated", "wrong_kind") + HEADER_MUTATIONS + ("bad_covariance",
                                                                                    "ok_without_pose", "valid")
# Senders the messages are spread over: each stays far below the scheduler's per-robot rate limit.
ROBOTS = 1000
# How often each is drawn: an oversized message is a megabyte on the wire, so it is drawn rarely.
WEIGHTS = np.array([0.1 if kind == "oversized" else 1.0 for kind in MUTATIONS]) / \
    sum(0.1 if kind == "oversized" else 1.0 for kind in MUTATIONS)
# What must answer a message narrowed to a window on a template of the map, if anything but
# these: a worker that failed on it (or on a batch-mate), or nothing at all.
FAILED = ("worker_failed", "internal_error", "no_reply", "lost")
# What a client reports for a reply it cannot read.
UNREADABLE = ("bad_reply",)

# The contract's limits (fleet.wire).
MAX_JSON_DEPTH = wire.MAX_JSON_DEPTH
MAX_COORDINATE_M = wire.MAX_COORDINATE_M
MAX_ANGLE_RAD = wire.MAX_ANGLE_RAD
MAX_REASON_CHARS = wire.MAX_REASON_CHARS
INT64 = 1 << 63


# --- valid messages ------------------------------------------------------------------------------


def valid_request(db: MapDatabase, rng: np.random.Generator, seq: int) -> wire.LocalizeRequest:
    """A well-formed narrowed request on ``db`` (random edges on its cylinder, a window on a
    template, the camera's intrinsics, and for half of them the edges' orientation)."""
    h, w = db.cylinder.height, db.cylinder.width
    x, y = db.positions[int(rng.integers(db.template_count))]
    n = int(rng.integers(50, 400))
    orientation = rng.integers(0, 3, n).astype(np.uint8) if rng.random() < 0.5 else None
    return wire.LocalizeRequest(
        robot_id=f"fuzz{seq % ROBOTS}", map_id=db.map_id, seq=seq, capture_time_ns=time.time_ns(),
        rows=rng.integers(0, h, n).astype(np.int16), offsets=rng.integers(-w // 8, w // 8, n).astype(np.int16),
        edge_fraction=0.05, window=SearchWindow(float(x), float(y), 0.0, 0.5, 0.3),
        camera={"id": "fuzzcam", "width": 64, "height": 48, "fx": 45.0, "fy": 45.0, "cx": 32.0, "cy": 24.0,
                "distortion": [0.01, -0.002, 0.0, 0.0, 0.0]},
        deadline_ns=time.time_ns() + int(5e9), orientation=orientation)


def valid_reply(request: wire.LocalizeRequest, rng: np.random.Generator) -> wire.LocalizeReply:
    """An ``ok`` answer to ``request``: a pose in its window, a symmetric positive definite
    covariance, one to three hypotheses, timings."""
    w = request.window or SearchWindow(0.0, 0.0, 0.0, 1.0, 1.0)
    pose = (w.x + float(rng.uniform(-0.3, 0.3)), w.y + float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-3, 3)))
    a = rng.normal(0.0, 0.1, (3, 3))
    covariance = a @ a.T + 1e-4 * np.eye(3)
    covariance = 0.5 * (covariance + covariance.T)
    hypotheses = tuple({"x": pose[0] + float(rng.uniform(-2, 2)), "y": pose[1] + float(rng.uniform(-2, 2)),
                        "yaw": float(rng.uniform(-3, 3)), "score": float(rng.uniform(0, 1)),
                        **({"p_right": float(rng.uniform(0, 1))} if rng.random() < 0.5 else {})}
                       for _ in range(int(rng.integers(1, 4))))
    return wire.LocalizeReply(
        "ok", robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
        capture_time_ns=request.capture_time_ns, pose=pose, score=float(rng.uniform(0.3, 1.0)),
        covariance=covariance, ambiguity=float(rng.uniform(0, 1)), p_right=float(rng.uniform(0, 1)),
        hypotheses=hypotheses, worker_id="hostile",
        timings_ms={"queue": float(rng.uniform(0, 5)), "match": float(rng.uniform(0, 20)), "total": 25.0})


# --- raw JSON ------------------------------------------------------------------------------------


class Raw:
    """JSON text written as it is: what ``json.dumps`` cannot write (``1e400``, a 5000-digit
    integer, 20,000 levels of ``[``, invalid UTF-8)."""

    __slots__ = ("text",)

    def __init__(self, text: str | bytes):
        self.text = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else bytes(text)

    def __repr__(self) -> str:
        shown = self.text if len(self.text) <= 24 else self.text[:10] + b"..." + self.text[-6:]
        return f"Raw({shown.decode('utf-8', 'replace')!r}, {len(self.text)} bytes)"


class Pairs(list):
    """A JSON object written with these ``(key, value)`` pairs in this order, a key twice included."""


def dumps(value) -> bytes:
    """``value`` as JSON text, :class:`Raw` and :class:`Pairs` included (NaN written as ``NaN``)."""
    if isinstance(value, Raw):
        return value.text
    if isinstance(value, dict):
        value = Pairs(value.items())
    if isinstance(value, Pairs):
        return b"{" + b",".join((k.text if isinstance(k, Raw) else json.dumps(str(k)).encode()) + b":" + dumps(v)
                                for k, v in value) + b"}"
    if isinstance(value, (list, tuple)):
        return b"[" + b",".join(dumps(v) for v in value) + b"]"
    return json.dumps(value).encode()


def split_frame(frame: bytes) -> tuple[int, dict, bytes]:
    """``(kind, header, payload)`` of a valid frame."""
    _, _, kind, length = wire.PREFIX.unpack_from(frame)
    return kind, json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + length]), frame[wire.PREFIX.size + length:]


def join_frame(kind: int, header, payload: bytes = b"") -> bytes:
    """A frame of ``kind`` around ``header`` (a JSON value with :class:`Raw` parts, or its text)."""
    text = bytes(header) if isinstance(header, (bytes, bytearray)) else dumps(header)
    return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, kind, len(text)) + text + payload


def _reframe(frame: bytes, edit) -> bytes:
    """``frame`` with its JSON header passed through ``edit(header) -> header`` (json may write NaN)."""
    magic, version, kind, length = wire.PREFIX.unpack_from(frame)
    header = json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + length])
    text = json.dumps(edit(header)).encode()
    return wire.PREFIX.pack(magic, version, kind, len(text)) + text + frame[wire.PREFIX.size + length:]


# --- the contract, as far as a mutation needs it -------------------------------------------------
# Per field (dotted path, "*" for any list index or key): what the contract allows. A mutation
# asks _judge whether the contract refuses what it made: True, False, or None (not decided here).

_COORD = ("num", -MAX_COORDINATE_M, MAX_COORDINATE_M)
_ANGLE = ("num", -MAX_ANGLE_RAD, MAX_ANGLE_RAD)
_STAMP = ("int", 0, INT64 - 1)
_UNIT = ("num", 0.0, 1.0)
RULES = {
    "request": {
        "robot_id": ("name",), "map_id": ("name",), "seq": _STAMP, "capture_time_ns": _STAMP, "deadline_ns": _STAMP,
        "top_k": ("int", 1, wire.MAX_TOP_K), "edge_fraction": _UNIT, "yaw_offset_rad": _ANGLE,
        "window": ("obj",), "window.x": _COORD, "window.y": _COORD, "window.yaw": _ANGLE,
        "window.m_d": ("num", 0.0, MAX_COORDINATE_M), "window.m_theta": ("num", 0.0, MAX_ANGLE_RAD),
        "camera": ("obj",), "camera.id": ("any",), "camera.width": ("int", 1, 8192), "camera.height": ("int", 1, 8192),
        "camera.fx": ("pos",), "camera.fy": ("pos",), "camera.cx": ("fin",), "camera.cy": ("fin",),
        "camera.distortion": ("list", 14), "camera.distortion.*": ("fin",),
        "arrays": ("obj",), "arrays.*": ("exact",), "arrays.*.dtype": ("exact",), "arrays.*.shape": ("exact",),
        "arrays.*.shape.*": ("exact",), "arrays.*.offset": ("exact",),
    },
    "reply": {
        "status": ("status",), "reason": ("str", MAX_REASON_CHARS), "robot_id": ("rname",), "map_id": ("rname",),
        "seq": _STAMP, "capture_time_ns": _STAMP, "pose": ("obj",), "pose.x": _COORD, "pose.y": _COORD,
        "pose.yaw": _ANGLE, "score": _UNIT, "covariance": ("cov",), "covariance.*": ("cov",),
        "ambiguity": ("fin", 0.0), "p_right": _UNIT, "hypotheses": ("list", 64), "hypotheses.*": ("obj",),
        "hypotheses.*.x": _COORD, "hypotheses.*.y": _COORD, "hypotheses.*.yaw": _ANGLE, "hypotheses.*.score": _UNIT,
        "hypotheses.*.p_right": _UNIT, "worker_id": ("id", 200), "timings_ms": ("obj",), "timings_ms.*": ("fin",),
        "arrays": ("obj",),
    },
}
# Fields that may be null (read as absent), and fields that may be left out.
NULLABLE = {
    "request": {"camera", "window", "top_k", "yaw_offset_rad", "deadline_ns"},
    "reply": {"reason", "robot_id", "map_id", "seq", "capture_time_ns", "pose", "score", "covariance", "ambiguity",
              "p_right", "hypotheses", "worker_id", "timings_ms", "hypotheses.*.p_right"},
}
REMOVABLE = {"request": NULLABLE["request"],
             "reply": NULLABLE["reply"] | {"arrays", "hypotheses.*", "timings_ms.*"}}
REQUIRED = {
    "request": {"robot_id", "map_id", "seq", "capture_time_ns", "edge_fraction", "arrays", "arrays.rows",
                "arrays.offsets", "arrays.*.dtype", "arrays.*.shape", "arrays.*.shape.*", "arrays.*.offset",
                "window.*"},
    "reply": {"status", "pose.*", "hypotheses.*.x", "hypotheses.*.y", "hypotheses.*.yaw", "hypotheses.*.score",
              "covariance.*"},
}


def _matches(pattern: str, path: tuple) -> bool:
    parts = pattern.split(".")
    return len(parts) == len(path) and all(p in ("*", str(q)) for p, q in zip(parts, path))


def _lookup(patterns, path: tuple):
    """The most specific of ``patterns`` (a dict or a set) that matches ``path``, or None."""
    found = [p for p in patterns if _matches(p, path)]
    return min(found, key=lambda p: p.count("*")) if found else None


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _big_int(value) -> bool:
    """True when ``value`` holds an integer outside int64 anywhere."""
    if isinstance(value, dict):
        return any(_big_int(v) for v in value.values())
    if isinstance(value, list):
        return any(_big_int(v) for v in value)
    return _number(value) and isinstance(value, int) and not -INT64 <= value < INT64


def _covariance_refused(values) -> bool | None:
    """Whether the contract refuses ``values`` as a covariance: 9 finite numbers forming a
    symmetric positive semi-definite matrix (None: too close to the tolerance, or huge)."""
    if not isinstance(values, list) or len(values) != 9 or not all(_number(v) for v in values):
        return True
    matrix = np.array(values, np.float64).reshape(3, 3)
    if not np.all(np.isfinite(matrix)):
        return True
    scale = max(float(np.abs(matrix).max()), 1e-12)
    if scale > 1e6:
        return None
    asymmetry = float(np.abs(matrix - matrix.T).max()) / scale
    lowest = float(np.linalg.eigvalsh(0.5 * (matrix + matrix.T)).min()) / scale
    if asymmetry > 1e-3 or lowest < -1e-3:
        return True
    if asymmetry > 1e-12 or lowest < -1e-12:
        return None
    return False


def _judge(message: str, path: tuple, value, original, after) -> bool | None:
    """Whether the contract refuses ``value`` at ``path`` (``original`` was there; ``after`` is
    the whole header with it): True, False, or None (not decided)."""
    if _big_int(value):
        return True
    rule = RULES[message].get(_lookup(RULES[message], path))
    if value is None:
        if _lookup(NULLABLE[message], path):
            return False
        if rule is None or rule[0] == "any" or path[0] == "camera":  # a camera field null: read as absent?
            return None
        return True
    if rule is None:
        return None
    kind = rule[0]
    if kind == "any":
        return None
    if kind == "exact":
        return json.dumps(value) != json.dumps(original)
    if kind == "cov":
        return _covariance_refused(_at(after, ("covariance",)))
    if kind == "obj":
        return True if not isinstance(value, dict) else None
    if kind == "list":
        return True if not isinstance(value, list) or len(value) > rule[1] else None
    if kind in ("name", "rname"):
        return not (wire.is_valid_name(value) or kind == "rname" and value == "")
    if kind == "status":
        return value not in wire.STATUSES
    if kind in ("str", "id"):
        if not isinstance(value, str) or len(value) > rule[1]:
            return True
        if any(0xD800 <= ord(c) <= 0xDFFF for c in value):
            return None
        return None if kind == "id" and not wire.is_valid_name(value) else False  # "", "w0+w1": the receiver's call
    if not _number(value):
        # A camera field other than width, height, fx, fy may be a list (as distortion is).
        return None if path[0] == "camera" and kind == "fin" and isinstance(value, list) else True
    if kind == "int":
        return isinstance(value, float) or not rule[1] <= value <= rule[2]
    if not math.isfinite(value):
        return True
    if kind == "num":
        return not rule[1] <= value <= rule[2]
    if kind == "pos":  # fx, fy > 0; how large (or how small) is the receiver's to bound
        return True if value <= 0 else None
    if kind == "fin":  # finite, optionally >= a floor; far out, the receiver may bound it
        if len(rule) > 1 and value < rule[1]:
            return True
        return None if abs(value) > 1e6 else False
    raise AssertionError(kind)


def _message_of(kind: int) -> str:
    return "request" if kind == wire.KIND_REQUEST else "reply"


# --- paths into a header -------------------------------------------------------------------------


def _walk(value, path: tuple = ()):
    """Every ``(path, value)`` below ``value``, containers included."""
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield path + (key,), child
        yield from _walk(child, path + (key,))


def _at(value, path: tuple):
    for key in path:
        value = value[key]
    return value


def _replaced(header: dict, path: tuple, value) -> dict:
    out = copy.deepcopy(header)
    _at(out, path[:-1])[path[-1]] = value
    return out


def _removed(header: dict, path: tuple) -> dict:
    out = copy.deepcopy(header)
    del _at(out, path[:-1])[path[-1]]
    return out


def _dotted(path: tuple) -> str:
    return ".".join(str(p) for p in path) or "(header)"


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:30] + "..." + text[-6:]


def _pick(rng: np.random.Generator, choices):
    return choices[int(rng.integers(len(choices)))]


def _json_type(value) -> str:
    if value is None or isinstance(value, bool):
        return repr(value)
    return "number" if _number(value) else type(value).__name__


# --- the structure-aware families ----------------------------------------------------------------
# Each takes a valid frame's header and payload and returns (header or its text, payload, what it
# did, whether the contract refuses it).

HUGE = (1e306, -1e306, 1e308, -1.7976931348623157e308, Raw("1e400"), Raw("-1e400"), Raw("1" + "0" * 400 + ".5"),
        INT64, -INT64, 2**64, 10**30, -10**30, Raw("9" * 5000), Raw("-" + "9" * 5000))
TINY = (5e-324, -5e-324, -0.0, 0, 0.0, 1e-300, -1e-300, Raw("1e-400"), Raw("-0"), Raw("0e0"), 1, -1)
WRONG = ("1", "", "null", [1], [], {"a": 1}, {}, True, False, None, 1, 1.5, -1)
UNICODE_TEXT = ("røbot-1", "ロボット", "r\u00e9", "\u0130", "a\u200bb", "\U0001F916", "\ud800", "\udc00x", "x\ud83e",
                "r\x00", "a\u2028b", "\ufeffr1")
INVALID_UTF8 = (b"\xff", b"\xc3", b"\xc0\xaf", b"\xed\xa0\x80", b"\xf4\x90\x80\x80", b"r\x80bot", b"\xe3\x81")
EXTRA_NAMES = ("x_future", "trace_id", "priority", "ünïcode_key", "a" * 64, "Arrays", "WINDOW", "", "seq ")
EXTRA_VALUES = (1, 1.5, "text", None, True, [1, 2, 3], {"nested": {"ok": 1}}, "ロボット", [], "[[[[[[[[[[[[[[[[",
                "\\\"[[[[[[[[[[[[", "}}}}]]]]")
DTYPES = (">i2", "V8", "(3,)i2", "O", "<c16", "", "i2", "=i2", "<i8", "<u2", "<f2", "<f4", "<U2", "S2", "|b1",
          "<M8[ns]", "i2,i2", "<i2 ", "\u00fc", "|V0", "[('a', '<i2')]", ">f8", 5, None, ["<i2"], {"a": 1}, True)


def _deep_text(depth: int, style: str) -> str:
    if style == "lists":
        return "[" * depth + "]" * depth
    if style == "objects":
        return '{"a":' * depth + "0" + "}" * depth
    if style == "mixed":
        return '[{"a":' * (depth // 2) + "0" + "}]" * (depth // 2)
    return "[" * depth  # unclosed: a parser that recurses fails before it sees the end


def deep_nesting(header: dict, payload: bytes, message: str, rng: np.random.Generator):
    """A field (or the whole header) nested 9 to 20,000 levels deep, or as deep as fits the header."""
    style = _pick(rng, ("lists", "objects", "mixed", "unclosed"))
    per_level = {"lists": 2, "objects": 6, "mixed": 8, "unclosed": 1}[style]
    where = _pick(rng, ("header", "field", "nested", "extra", "fill"))
    if where == "header":
        depth = int(min(np.exp(rng.uniform(np.log(9), np.log(20000))), wire.MAX_HEADER_BYTES // per_level))
        return _deep_text(depth, style).encode(), payload, f"the header is {style} nested {depth} deep", True
    base = len(dumps(header))
    room = (wire.MAX_HEADER_BYTES - base - 40) // per_level
    depth = room if where == "fill" else int(min(np.exp(rng.uniform(np.log(9), np.log(20000))), room))
    if where in ("extra", "fill"):
        path = ("zz_deep",)
    else:
        paths = [p for p, _ in _walk(header) if (len(p) == 1) == (where == "field")]
        path = _pick(rng, paths)
    return _replaced(header, path, Raw(_deep_text(depth, style))), payload, \
        f"{_dotted(path)} is {style} nested {depth} deep", True


def _numeric_paths(header: dict) -> list[tuple]:
    return [p for p, v in _walk(header) if _number(v)]


def _number_at(header: dict, payload: bytes, message: str, rng: np.random.Generator, values):
    path = _pick(rng, _numeric_paths(header))
    value = _pick(rng, values)
    original = _at(header, path)
    after = _replaced(header, path, value)
    if isinstance(value, Raw):
        try:
            parsed = json.loads(value.text)
        except ValueError:  # 5000 digits: past Python's own limit on int conversion
            parsed = None
        if parsed is None or not math.isfinite(parsed) or _big_int(parsed):
            return after, payload, f"{_dotted(path)}={value!r}", True
        if parsed == 0 and value.text not in (b"-0", b"0e0"):  # 1e-400: underflows to 0; not decided
            return after, payload, f"{_dotted(path)}={value!r}", None
        value = parsed
    return after, payload, f"{_dotted(path)}={_show(value)}", _judge(message, path, value, original,
                                                                      _replaced(header, path, value))


def huge_numbers(header, payload, message, rng):
    """A numeric field set to 1e306, 1e400 (written as is), 2**63, 2**64, 10**30, a 5000-digit integer ..."""
    return _number_at(header, payload, message, rng, HUGE)


def tiny_numbers(header, payload, message, rng):
    """A numeric field set to 5e-324, -0.0, 0, 1e-400 (written as is) ...: often still valid."""
    return _number_at(header, payload, message, rng, TINY)


def wrong_types(header, payload, message, rng):
    """A field (leaf or object) set to a value of another JSON type: a string for a number, null, a list ..."""
    path = _pick(rng, [p for p, _ in _walk(header)])
    original = _at(header, path)
    value = _pick(rng, [v for v in WRONG if _json_type(v) != _json_type(original)])
    after = _replaced(header, path, value)
    return after, payload, f"{_dotted(path)}={_show(value)}", _judge(message, path, value, original, after)


def duplicate_keys(header, payload, message, rng):
    """One key twice in one object (the header itself or one inside it), same value or another."""
    objects = [()] + [p for p, v in _walk(header) if isinstance(v, dict) and v]
    path = _pick(rng, objects)
    obj = _at(header, path)
    key = _pick(rng, list(obj))
    value = obj[key]
    second = _pick(rng, [value, "no-such-map", 0, -1, None, 1e306, {}, [], "x"])
    pairs = Pairs(obj.items())
    pairs.insert(int(rng.integers(len(pairs) + 1)), (key, second))
    out = pairs if path == () else _replaced(header, path, pairs)
    return out, payload, f"{_dotted(path + (key,))} twice (then {_show(second)})", True


def unicode(header, payload, message, rng):
    """Non-ASCII text, lone surrogates, NUL, a BOM, or invalid UTF-8 bytes in a string of the header."""
    strings = [p for p, v in _walk(header) if isinstance(v, str)]
    choice = _pick(rng, ("text", "raw_text", "invalid", "surrogate_bytes", "key", "bom"))
    if choice == "bom":
        return b"\xef\xbb\xbf" + dumps(header), payload, "a UTF-8 byte order mark before the header", True
    if choice == "key":
        key = _pick(rng, list(header))
        renamed = key[:-1] + _pick(rng, ("\u0131", "\u00e9", "\ud800", "\u200b")) if key else "\u00e9"
        out = Pairs((renamed if k == key else k, v) for k, v in header.items())
        # The field is gone (an unknown one came instead): refused when it was required.
        refused = True if _lookup(REQUIRED[message], (key,)) else False if _lookup(REMOVABLE[message], (key,)) else None
        return out, payload, f"key {key!r} renamed {renamed!r}", refused
    path = _pick(rng, strings)
    original = _at(header, path)
    if choice in ("invalid", "surrogate_bytes"):
        junk = _pick(rng, INVALID_UTF8) if choice == "invalid" else b"\xed\xa0\x80"
        at = int(rng.integers(len(original) + 1))
        text = json.dumps(original).encode()[1:-1]
        value = Raw(b'"' + text[:at] + junk + text[at:] + b'"')
        return _replaced(header, path, value), payload, f"{_dotted(path)} holds bytes {junk!r}: not UTF-8", True
    value = _pick(rng, UNICODE_TEXT)
    if choice == "raw_text" and not any(0xD800 <= ord(c) <= 0xDFFF for c in value):  # UTF-8, unescaped
        written = Raw(json.dumps(value, ensure_ascii=False).encode("utf-8"))
    else:
        written = value  # json escapes it: \u00e9, \ud800
    after = _replaced(header, path, value)
    return _replaced(header, path, written), payload, f"{_dotted(path)}={value!r}", \
        _judge(message, path, value, original, after)


def extra_fields(header, payload, message, rng):
    """One to three unknown top-level fields (forward compatibility: still valid)."""
    pairs = Pairs(header.items())
    added = []
    for _ in range(int(rng.integers(1, 4))):
        name = _pick(rng, [n for n in EXTRA_NAMES if n not in header and n not in added])
        pairs.insert(int(rng.integers(len(pairs) + 1)), (name, _pick(rng, EXTRA_VALUES)))
        added.append(name)
    return pairs, payload, f"extra fields {added}", False


def missing_fields(header, payload, message, rng):
    """One field (at any depth) left out: refused when required, still valid when optional."""
    path = _pick(rng, [p for p, _ in _walk(header)])
    refused = True if _lookup(REQUIRED[message], path) else False if _lookup(REMOVABLE[message], path) else None
    if path[0] == "camera":
        refused = None
    return _removed(header, path), payload, f"{_dotted(path)} left out", refused


def _array_names(header: dict) -> list[str]:
    return list(header.get("arrays") or {})


def array_dtype(header, payload, message, rng):
    """An array's dtype: big-endian, void, subarray, object, complex, unsized, not a string ..."""
    name = _pick(rng, _array_names(header))
    value = _pick(rng, [d for d in DTYPES if d != header["arrays"][name]["dtype"]])
    return _replaced(header, ("arrays", name, "dtype"), value), payload, f"arrays.{name}.dtype={value!r}", True


def array_shape(header, payload, message, rng):
    """An array's shape: negative, bool, string, float, 10**20, too many dimensions, not a list ..."""
    name = _pick(rng, _array_names(header))
    shape = header["arrays"][name]["shape"]
    n = shape[0]
    value = _pick(rng, ([-1], [-n], [True], [str(n)], str(n), [float(n)], [10**20], [INT64], [2**64], [n, 1, 1, 1, 1],
                        [1] * 9, [0, 10**20], [10**20, 0], [0, 2**62, 2**62], [n + 1], [max(n - 1, 0)], [], [[n]], n,
                        None, {"n": n}, [n, 0]))
    return _replaced(header, ("arrays", name, "shape"), value), payload, f"arrays.{name}.shape={_show(value)}", True


def array_offset(header, payload, message, rng):
    """An array's offset: negative, a string, a float, a bool, past the payload, 10**20, misaligned ..."""
    name = _pick(rng, _array_names(header))
    offset = header["arrays"][name]["offset"]
    value = _pick(rng, (-1, -INT64, str(offset), float(offset), True, None, [offset], len(payload),
                        len(payload) + 1, 10**20, 2**64, offset + 1, offset - 1 if offset else -2))
    return _replaced(header, ("arrays", name, "offset"), value), payload, f"arrays.{name}.offset={_show(value)}", True


def array_overlap(header, payload, message, rng):
    """Two arrays over the same bytes, more than 8 arrays, an array entry or 'arrays' that is not an object."""
    names = _array_names(header)
    choice = _pick(rng, ("same", "partial", "too_many", "entry", "arrays"))
    if choice in ("same", "partial") and len(names) >= 2:
        first, second = (names[i] for i in rng.permutation(len(names))[:2])
        spec = header["arrays"][first]
        start = spec["offset"]
        if choice == "partial":
            size = np.dtype(spec["dtype"]).itemsize * math.prod(spec["shape"])
            start += int(rng.integers(1, max(size, 2)))
            # keep the second inside the payload, so that only the overlap is wrong
            second_size = np.dtype(header["arrays"][second]["dtype"]).itemsize * \
                math.prod(header["arrays"][second]["shape"])
            start = min(start, len(payload) - second_size)
        if start == header["arrays"][second]["offset"] or start < 0:
            start = header["arrays"][first]["offset"]
        return _replaced(header, ("arrays", second, "offset"), start), payload, \
            f"arrays.{second} at offset {start}, over arrays.{first}", True
    if choice == "too_many" or choice in ("same", "partial"):
        extra = int(rng.integers(9 - len(names), 14))
        arrays = copy.deepcopy(header["arrays"])
        for i in range(extra):
            arrays[f"extra{i}"] = {"dtype": "|u1", "shape": [1], "offset": len(payload) + i}
        return _replaced(header, ("arrays",), arrays), payload + bytes(extra), \
            f"{len(arrays)} arrays, each in its own bytes", True
    if choice == "entry":
        name = _pick(rng, names)
        value = _pick(rng, ([header["arrays"][name]], "<i2", 5, None, True, []))
        return _replaced(header, ("arrays", name), value), payload, f"arrays.{name}={_show(value)}", True
    value = _pick(rng, ([], "rows", 5, True, [header["arrays"]], None))
    return _replaced(header, ("arrays",), value), payload, f"arrays={_show(value)}", True


STRUCTURED = {"deep_nesting": deep_nesting, "huge_numbers": huge_numbers, "tiny_numbers": tiny_numbers,
              "wrong_types": wrong_types, "duplicate_keys": duplicate_keys, "unicode": unicode,
              "extra_fields": extra_fields, "missing_fields": missing_fields, "array_dtype": array_dtype,
              "array_shape": array_shape, "array_offset": array_offset, "array_overlap": array_overlap}


def structured(kind: str, frame: bytes, rng: np.random.Generator) -> tuple[bytes, str, bool | None]:
    """``frame`` (a valid request or reply) changed by the family ``kind`` of :data:`STRUCTURED`:
    ``(message, what was done, whether the contract refuses it)``."""
    code, header, payload = split_frame(frame)
    out, payload, what, refused = STRUCTURED[kind](header, payload, _message_of(code), rng)
    return join_frame(code, out, payload), what, refused


# --- request mutations ---------------------------------------------------------------------------


def mutate(kind: str, request: wire.LocalizeRequest, rng: np.random.Generator) -> bytes:
    """One fuzz message of ``kind`` (one of :data:`MUTATIONS`) made from ``request``."""
    return mutate_described(kind, request, rng)[0]


def mutate_described(kind: str, request: wire.LocalizeRequest,
                     rng: np.random.Generator) -> tuple[bytes, str, bool | None]:
    """One fuzz message of ``kind`` made from ``request``, what was done to it, and whether the
    contract refuses it (True; False: it is valid; None: the mutation does not know)."""
    frame = wire.encode_request(request)
    if kind in STRUCTURED:
        return structured(kind, frame, rng)
    if kind == "random_bytes":
        return rng.bytes(int(rng.integers(0, 2048))), "random bytes", True
    if kind == "truncated":
        cut = int(rng.integers(0, len(frame)))
        return frame[:cut], f"cut at {cut} of {len(frame)}", True
    if kind == "bit_flips":
        data = bytearray(frame)
        for at in rng.integers(0, len(data), int(rng.integers(1, 8))):
            data[at] ^= int(rng.integers(1, 256))
        return bytes(data), "flipped bytes", None
    if kind == "nan_field":
        value = [math.nan, math.inf, -math.inf][int(rng.integers(3))]
        field = ["edge_fraction", "yaw_offset_rad", "window"][int(rng.integers(3))]

        def edit(header):
            if field == "window":
                header["window"]["m_d"] = value
            else:
                header[field] = value
            return header
        return _reframe(frame, edit), f"{field}={value}", True
    if kind == "oversized":
        return frame + bytes(wire.MAX_MESSAGE_BYTES), "a megabyte over", True
    if kind == "huge_header_length":
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REQUEST, 0xFFFFFFFF) + frame[wire.PREFIX.size:], \
            "header length 2**32 - 1", True
    if kind == "wrong_version":
        version = wire.VERSION + 1 + int(rng.integers(100))
        prefix = wire.PREFIX.pack(wire.MAGIC, version, wire.KIND_REQUEST, wire.PREFIX.unpack_from(frame)[3])
        return prefix + frame[wire.PREFIX.size:], f"version {version}", True
    if kind == "wrong_kind":
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REPLY, wire.PREFIX.unpack_from(frame)[3]) + \
            frame[wire.PREFIX.size:], "kind 2", True
    if kind == "bad_arrays":
        choice = int(rng.integers(4))

        def edit(header):
            spec = header["arrays"]["rows"]
            if choice == 0:
                spec["shape"] = [spec["shape"][0] + 1000]
            elif choice == 1:
                spec["dtype"] = ">i8"
            elif choice == 2:
                spec["offset"] = -4
            else:
                del header["arrays"]["offsets"]
            return header
        return _reframe(frame, edit), ["rows too long", "rows >i8", "rows at -4", "no offsets"][choice], True
    if kind == "unknown_map":
        return _reframe(frame, lambda header: {**header, "map_id": "no-such-map"}), "map no-such-map", None
    if kind == "edges_off_the_cylinder":
        rows = np.full(len(request.rows), 30000, np.int16)
        return wire.encode_request(wire.LocalizeRequest(**{**vars(request), "rows": rows})), "rows 30000", None
    if kind == "valid":
        return frame, "valid", False
    raise ValueError(f"unknown mutation {kind!r}; one of {', '.join(MUTATIONS)}")


def decode_here(payload: bytes, decoder=None) -> tuple[object | None, str | None]:
    """``(message, None)`` when this side's decoder accepts ``payload``; ``(None, "WireError")``
    when it refuses it; ``(None, "<exception type>")`` when something else escaped it."""
    try:
        return (decoder or wire.decode_request)(payload), None
    except wire.WireError:
        return None, "WireError"
    except Exception as error:  # RecursionError, OverflowError, a plain ValueError ...: a decoder bug
        return None, type(error).__name__


def _on_a_template(request, db: MapDatabase) -> bool:
    """True when ``request`` is for ``db``, narrowed to a window that holds one of its templates."""
    window = getattr(request, "window", None)
    if window is None or request.map_id != db.map_id:
        return False
    try:
        return bool(window.template_mask(db.positions).any())
    except Exception:
        return False


# --- the request run -----------------------------------------------------------------------------


def run_fuzz(session, fleet: str, db: MapDatabase, *, count: int, seed: int = 0, in_flight: int = 64,
             timeout_s: float = 10.0, progress: bool = False, only: str | None = None, stop=None) -> dict:
    """Sends ``count`` messages (kinds drawn by :data:`WEIGHTS`, seeded) with at most ``in_flight``
    outstanding (``only``: every message of that kind); the report. ``stop`` (an event), once set,
    ends the sending early; the report covers the messages sent."""
    import zenoh

    rng = np.random.default_rng(seed)
    slots = threading.Semaphore(in_flight)
    lock = threading.Lock()
    sent, statuses, per_kind, rules = Counter(), Counter(), Counter(), Counter()
    escaped, problems, examples = Counter(), [], {}
    answered = [0]
    started = time.perf_counter()
    for i in range(count):
        if stop is not None and stop.is_set():
            count = i
            break
        kind = only or MUTATIONS[int(rng.choice(len(MUTATIONS), p=WEIGHTS))]
        payload, what, contract_refuses = mutate_described(kind, valid_request(db, rng, i), rng)
        decoded, error = decode_here(payload)
        if error not in (None, "WireError"):
            escaped[f"{kind}/{error}"] += 1
            rules["escaped_here"] += 1
            problems.append(f"{kind} [{what}]: {error} escaped this side's decoder")
            examples.setdefault("escaped_here", []).append(problems[-1])
        must_fail = decoded is None or contract_refuses is True or kind in ("unknown_map", "edges_off_the_cylinder")
        must_ok = kind == "valid" or (kind == "extra_fields" and decoded is not None)
        must_not_fail = decoded is not None and _on_a_template(decoded, db)
        got: list = []

        def on_reply(reply, got=got):
            if reply.ok is not None and not got:
                got.append(reply.ok.payload.to_bytes())

        def on_done(got=got, kind=kind, what=what, must_fail=must_fail, must_ok=must_ok, must_not_fail=must_not_fail):
            broken = []
            try:  # the whole reply: the service must never send one its own clients refuse
                status = wire.decode_reply(got[0]).status if got else "lost"
            except Exception as error:
                status = "unreadable"
                broken.append(("unreadable_reply", f"unreadable reply: {str(error)[:80]}"))
            if status == "lost":
                broken.append(("lost", "lost"))
            if status == "ok" and must_fail:
                broken.append(("ok_although_refused", "ok although refused"))
            # A valid request is answered ok, or overloaded: the worker's true answer when it could not
            # match it in time (counted under valid/overloaded, not a problem).
            if must_ok and status not in ("ok", "overloaded"):
                broken.append(("valid_not_ok", f"{status}, not ok"))
            if must_not_fail and status in FAILED:
                broken.append(("valid_failed", f"{status}: a valid request failed"))
            with lock:
                statuses[status] += 1
                per_kind[(kind, status)] += 1
                answered[0] += status != "lost"
                if broken:
                    problems.append(f"{kind} [{what}]: " + "; ".join(text for _, text in broken))
                for rule, text in broken:
                    rules[rule] += 1
                    examples.setdefault(rule, []).append(problems[-1])
            slots.release()

        slots.acquire()
        sent[kind] += 1
        session.get(net.localize_key(fleet, f"fuzz{i % ROBOTS}"), payload=payload,
                    handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout_s)
        if progress and (i + 1) % 5000 == 0:
            print(f"\r{i + 1:,} / {count:,} sent, {answered[0]:,} answered", end="", flush=True)
    for _ in range(in_flight):  # every slot back: every get has ended
        slots.acquire()
    if progress:
        print()
    elapsed = time.perf_counter() - started
    return {"messages": count, "seconds": elapsed, "per_second": count / elapsed, "sent_per_mutation": dict(sent),
            "replies_per_status": dict(statuses), "lost": statuses.get("lost", 0),
            "per_mutation_and_status": {f"{k}/{s}": n for (k, s), n in sorted(per_kind.items())},
            "valid_failed": rules.get("valid_failed", 0), "escaped_here": dict(escaped),
            "problems_per_rule": dict(rules), "examples_per_rule": {r: e[:8] for r, e in examples.items()},
            "problems": len(problems), "first_problems": problems[:20]}


# --- the reply run: hostile replies to a client --------------------------------------------------

COVARIANCES = (["a"] * 9, ["0.1"] * 9, ["inf"] + [0.0] * 8, ["nan"] + [0.0] * 8, [None] + [0.1] + [0.0] * 7,
               [Raw("Infinity")] + [0.0] * 8, [Raw("NaN")] * 9, [Raw("1e400")] + [0.0] * 8,
               [1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [-1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
               [1.0, 2.0, 0, 2.0, 1.0, 0, 0, 0, 1.0], [0.1] * 8, [0.1] * 10, [[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
               "eye", [True] * 9, [0.01, 1e306, 0, 0, 0.01, 0, 0, 0, 0.01], {"xx": 1}, 5, [])


def mutate_reply(kind: str, reply: wire.LocalizeReply, rng: np.random.Generator) -> tuple[bytes, str, bool | None]:
    """A reply frame of ``kind`` (one of :data:`REPLY_MUTATIONS`) made from ``reply``, what was
    done, and whether the contract refuses it."""
    frame = wire.encode_reply(reply)
    if kind in STRUCTURED:
        return structured(kind, frame, rng)
    if kind == "random_bytes":
        return rng.bytes(int(rng.integers(0, 512))), "random bytes", True
    if kind == "truncated":
        cut = int(rng.integers(0, len(frame)))
        return frame[:cut], f"cut at {cut} of {len(frame)}", True
    if kind == "wrong_kind":
        code = _pick(rng, (0, 1, 3, 4, 5, 6, 7, 0xFFFF))
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, code, wire.PREFIX.unpack_from(frame)[3]) + \
            frame[wire.PREFIX.size:], f"kind {code}", True
    code, header, payload = split_frame(frame)
    if kind == "bad_covariance":
        value = COVARIANCES[int(rng.integers(len(COVARIANCES)))]
        return join_frame(code, _replaced(header, ("covariance",), value), payload), f"covariance={_show(value)}", True
    if kind == "ok_without_pose":
        choice = _pick(rng, ("pose null", "score null", "both null", "pose left out", "score left out", "pose {}",
                             "pose without yaw", "score a string"))
        edits = {"pose null": {"pose": None}, "score null": {"score": None}, "both null": {"pose": None, "score": None},
                 "pose {}": {"pose": {}}, "pose without yaw": {"pose": {"x": 1.0, "y": 2.0}},
                 "score a string": {"score": "high"}}
        out = {**header, **edits.get(choice, {})}
        if choice.endswith("left out"):
            del out[choice.split()[0]]
        refused = True if choice in ("pose {}", "pose without yaw", "score a string") else None
        return join_frame(code, out, payload), f"status ok, {choice}", refused
    if kind == "valid":
        return frame, "valid", False
    raise ValueError(f"unknown reply mutation {kind!r}; one of {', '.join(REPLY_MUTATIONS)}")


def unsafe(reply: wire.LocalizeReply) -> str | None:
    """What in a decoded reply a robot could not safely use (a non-finite pose, a covariance that
    is not finite, symmetric, positive semi-definite), or None."""
    try:
        if reply.pose is not None and not all(math.isfinite(v) for v in reply.pose):
            return f"pose {reply.pose}"
        if reply.score is not None and not 0.0 <= reply.score <= 1.0:
            return f"score {reply.score}"
        if reply.covariance is not None:
            c = np.asarray(reply.covariance, np.float64)
            if c.shape != (3, 3) or not np.all(np.isfinite(c)):
                return "covariance not 3 x 3 finite"
            scale = max(float(np.abs(c).max()), 1e-12)
            if float(np.abs(c - c.T).max()) > 1e-6 * scale:
                return "covariance not symmetric"
            if float(np.linalg.eigvalsh(0.5 * (c + c.T)).min()) < -1e-6 * scale:
                return "covariance not positive semi-definite"
    except Exception as error:
        return f"{type(error).__name__} reading it: {error}"
    return None


def run_reply_fuzz(session, fleet: str, db: MapDatabase, *, count: int, seed: int = 0, in_flight: int = 16,
                   timeout_s: float = 2.0, only: str | None = None) -> dict:
    """A hostile queryable on ``<fleet>-replies`` answers ``count`` valid requests of a
    :class:`~fleet.client.LocalizationClient` with replies made by :data:`REPLY_MUTATIONS`; the report.

    The client must return a reply every time, within its timeout, without raising: decoded,
    or ``bad_reply`` / ``bad_request`` for one it cannot read (never ``no_reply``: every request
    was answered), and never one that the contract refuses as if it were fine.
    """
    from fleet.client import REPLY_MARGIN_S, LocalizationClient

    hostile = f"{fleet}-replies"
    rng = np.random.default_rng([seed, 0x7e9])
    planned: dict[int, bytes] = {}
    queries, server_errors = Counter(), []

    def on_query(query) -> None:
        try:
            _, header, _ = split_frame(query.payload.to_bytes())  # the client's own, valid request
            data = planned[int(header["seq"])]
        except Exception as error:  # a bug of this fuzzer, not of the client: counted apart
            server_errors.append(f"{type(error).__name__}: {error}")
            data = b""
        queries["answered"] += 1
        with query:
            query.reply(query.key_expr, data)

    queryable = session.declare_queryable(net.localize_key(hostile, "*"), on_query)
    client = LocalizationClient("fuzz-client", fleet=hostile, session=session)
    hang_s = timeout_s + REPLY_MARGIN_S + 3.0
    slots = threading.Semaphore(in_flight)
    jobs = []
    started = time.perf_counter()
    try:
        for i in range(count):
            kind = only or REPLY_MUTATIONS[int(rng.integers(len(REPLY_MUTATIONS)))]
            request = dataclasses.replace(valid_request(db, rng, i), deadline_ns=time.time_ns() + int(timeout_s * 1e9))
            reply_rng = np.random.default_rng([seed, i])
            data, what, contract_refuses = mutate_reply(kind, valid_reply(request, reply_rng), reply_rng)
            planned[i] = data
            job = {"kind": kind, "what": what, "refused": contract_refuses, "data": data, "replies": [],
                   "done": threading.Event(), "raised": None}

            def on_reply(answer, job=job):
                job["replies"].append(answer)
                if not job["done"].is_set():
                    job["done"].set()
                    slots.release()

            slots.acquire(timeout=hang_s)  # a slot that never comes back is a hang, counted below
            job["sent"] = time.perf_counter()
            try:
                client.localize_async(request, on_reply, timeout_s=timeout_s)
            except Exception as error:
                job["raised"] = f"{type(error).__name__}: {error}"
                slots.release()
            jobs.append(job)
        for job in jobs:
            job["done"].wait(max(0.0, job["sent"] + hang_s - time.perf_counter()))
    finally:
        client.close()
        queryable.undeclare()
    per_kind: dict[str, dict] = {k: {"sent": 0, "returned": Counter(), "raised": 0, "hung": 0, "escaped_here": 0,
                                     "problems": 0} for k in REPLY_MUTATIONS}
    totals, problems, examples = Counter(), [], {}
    for job in jobs:
        row, kind, what = per_kind[job["kind"]], job["kind"], job["what"]
        row["sent"] += 1
        _, error = decode_here(job["data"], wire.decode_reply)
        broken = []
        if error not in (None, "WireError"):
            row["escaped_here"] += 1
            broken.append(("escaped_here", f"{error} escaped this side's decode_reply"))
        if job["raised"]:
            row["raised"] += 1
            broken.append(("raised", f"the client raised {job['raised']}"))
        elif not job["replies"]:
            row["hung"] += 1
            broken.append(("hung", f"no answer within {hang_s:g} s"))
        else:
            answer = job["replies"][0]
            if not isinstance(answer, wire.LocalizeReply):
                row["raised"] += 1
                broken.append(("raised", f"the client handed on a {type(answer).__name__}"))
            else:
                status = answer.status
                row["returned"][status] += 1
                if len(job["replies"]) > 1:
                    broken.append(("answered_twice", f"on_reply called {len(job['replies'])} times"))
                if status == "no_reply":
                    broken.append(("no_reply", "no_reply, though the reply came"))
                elif job["refused"] is True and status not in UNREADABLE:
                    broken.append(("accepted_bad", f"returned {status} from a reply the contract refuses"))
                elif kind in ("valid", "extra_fields") and status != "ok":
                    broken.append(("good_refused", f"{status} for a valid reply: {answer.reason[:80]}"))
                harm = unsafe(answer) if status not in UNREADABLE + ("no_reply",) else None
                if harm:
                    broken.append(("unsafe", f"returned {status} with {harm}"))
        if broken:
            row["problems"] += 1
            problems.append(f"{kind} [{what}]: " + "; ".join(text for _, text in broken))
        for rule, _ in broken:
            totals[rule] += 1
            examples.setdefault(rule, []).append(problems[-1])
    returned = Counter()
    for row in per_kind.values():
        returned.update(row["returned"])
        row["returned"] = dict(row["returned"])
    return {"sent": len(jobs), "seconds": time.perf_counter() - started, "queries_answered": queries["answered"],
            "returned_per_status": dict(returned), "raised": totals.get("raised", 0), "hung": totals.get("hung", 0),
            "per_mutation": {k: v for k, v in per_kind.items() if v["sent"]}, "problems_per_rule": dict(totals),
            "examples_per_rule": {r: e[:8] for r, e in examples.items()},
            "server_errors": len(server_errors), "first_server_errors": server_errors[:5],
            "problems": len(problems) + len(server_errors), "first_problems": problems[:20]}


# --- the command ---------------------------------------------------------------------------------


def _statuses(counts: dict) -> str:
    return ", ".join(f"{s} {n:,}" for s, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))) or "-"


def table(report: dict) -> str:
    """The request run's report as a Markdown table, one row per mutation (as in docs/reliability.md)."""
    rows = ["| mutation | sent | answered | status of the answers |", "|---|---:|---:|---|"]
    for kind in MUTATIONS:
        sent = report["sent_per_mutation"].get(kind, 0)
        got = {k.split("/", 1)[1]: n for k, n in report["per_mutation_and_status"].items()
               if k.split("/", 1)[0] == kind}
        rows.append(f"| {kind} | {sent:,} | {sum(n for s, n in got.items() if s != 'lost'):,} | {_statuses(got)} |")
    rows.append(f"| **all** | **{report['messages']:,}** | **{report['messages'] - report['lost']:,}** | "
                f"**{report['lost']:,} lost, {report['problems']:,} problems, {report['valid_failed']:,} valid "
                f"requests failed** |")
    return "\n".join(rows)


def reply_table(report: dict) -> str:
    """The reply run's report as a Markdown table, one row per reply mutation."""
    rows = ["| reply mutation | sent | returned | statuses the client returned | raised | hung | problems |",
            "|---|---:|---:|---|---:|---:|---:|"]
    for kind, row in report["per_mutation"].items():
        rows.append(f"| {kind} | {row['sent']:,} | {sum(row['returned'].values()):,} | {_statuses(row['returned'])} | "
                    f"{row['raised']:,} | {row['hung']:,} | {row['problems']:,} |")
    rows.append(f"| **all** | **{report['sent']:,}** | **{sum(report['returned_per_status'].values()):,}** | "
                f"{_statuses(report['returned_per_status'])} | **{report['raised']:,}** | **{report['hung']:,}** | "
                f"**{report['problems']:,}** |")
    return "\n".join(rows)


def main(map_dir: Path, *, count: int, out: Path | None, seed: int = 0, device: str = "cpu") -> int:
    """Starts a scheduler and a worker, fuzzes them, checks they survived, then fuzzes a client
    with hostile replies; prints the tables and returns 1 on any problem."""
    from ._loadtest import Service
    from ._stopping import stop_on_signals

    db = open_map(map_dir)
    # SIGINT or SIGTERM ends the sending; the answers still out come back, the service stops in
    # order, and the report of what was sent is written, marked interrupted.
    with stop_on_signals() as stop, Service([db.path], workers=1, device=device, fleet="fuzz") as service:
        report = run_fuzz(service.session, "fuzz", db, count=count, seed=seed, progress=True, stop=stop)
        alive = {f"pid {p.pid}": p.poll() is None for p in service.procs}
        check = run_fuzz(service.session, "fuzz", db, count=0 if stop.is_set() else 20, seed=seed + 1, only="valid")
        replies = run_reply_fuzz(service.session, "fuzz", db, count=0 if stop.is_set() else max(200, count // 20),
                                 seed=seed)
    report["interrupted"] = stop.is_set()
    report["processes_alive_after"] = alive
    report["valid_after"] = check["per_mutation_and_status"].get("valid/ok", 0)
    report["replies_to_clients"] = replies
    failed = report["problems"] or replies["problems"] or not all(alive.values()) or (
        report["valid_after"] < 20 and not stop.is_set())
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(table(report))
    print()
    print(f"{report['messages']:,} messages in {report['seconds']:.0f} s ({report['per_second']:.0f}/s): "
          f"{'interrupted; ' if stop.is_set() else ''}lost {report['lost']}; "
          f"problems {report['problems']} {report['problems_per_rule']}; valid requests failed "
          f"{report['valid_failed']}; escaped this side's decoder {sum(report['escaped_here'].values())}; "
          f"processes alive {all(alive.values())}; valid requests after it: {report['valid_after']} ok")
    for rule, shown in report["examples_per_rule"].items():
        print(f"  {rule}: " + " | ".join(shown[:3]))
    print()
    print("Replies to clients:")
    print(reply_table(replies))
    print(f"{replies['sent']:,} replies in {replies['seconds']:.0f} s: problems {replies['problems']} "
          f"{replies['problems_per_rule']}")
    for rule, shown in replies["examples_per_rule"].items():
        print(f"  {rule}: " + " | ".join(shown[:3]))
    if stop.is_set():
        return stop.exit_code
    return 1 if failed else 0
