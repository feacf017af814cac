"""The hostile requests of ``vgm fuzz``: one valid request changed by one mutation of
:data:`MUTATIONS`. The first twelve break the frame (random, cut, flipped, oversized bytes, a
wrong prefix, NaN, broken arrays, an unknown map, edges off the cylinder); the structure-aware
families (:data:`STRUCTURED`, for replies too) change the header JSON one field at a time, each
knowing whether the contract refuses what it made; the last four (``_fuzz_bounds``) test that the
work per message is bounded: a quadratic header, an array shape past int64, absurd magnitudes in
every field, far stamps.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time

import numpy as np

from fleet import wire
from fleet.mapdb import MapDatabase
from fleet.query import EdgeQuery, SearchWindow

from ._fuzz_bounds import BOUNDED, BOUNDED_MUTATIONS
from ._fuzz_contract import REMOVABLE, REQUIRED, judge, lookup, message_of
from ._fuzz_json import (INT64, Pairs, Raw, at, dotted, dumps, is_number, join_frame, json_type, outside_int64, pick,
                         reframe, removed, replaced, show, split_frame, walk)

FRAME_MUTATIONS = ("random_bytes", "truncated", "bit_flips", "nan_field", "oversized", "huge_header_length",
                   "wrong_version", "wrong_kind", "bad_arrays", "unknown_map", "edges_off_the_cylinder", "valid")
HEADER_MUTATIONS = ("deep_nesting", "huge_numbers", "tiny_numbers", "wrong_types", "duplicate_keys", "unicode",
                    "extra_fields", "missing_fields")
ARRAY_MUTATIONS = ("array_dtype", "array_shape", "array_offset", "array_overlap")
MUTATIONS = FRAME_MUTATIONS + HEADER_MUTATIONS + ARRAY_MUTATIONS + BOUNDED_MUTATIONS
# Senders the messages are spread over: each stays far below the scheduler's per-robot rate limit.
ROBOTS = 1000
# How often each is drawn: an oversized message is a megabyte on the wire, so it is drawn rarely;
# a quadratic header is up to 64 KB, drawn at a quarter of the others' rate.
RATES = {"oversized": 0.1, "quadratic_header": 0.25}
WEIGHTS = np.array([RATES.get(kind, 1.0) for kind in MUTATIONS]) / sum(RATES.get(kind, 1.0) for kind in MUTATIONS)


# --- valid messages ------------------------------------------------------------------------------


def valid_request(db: MapDatabase, rng: np.random.Generator, seq: int) -> wire.LocalizeRequest:
    """A well-formed narrowed request on ``db`` (random edges on its cylinder, a window on a
    template, the camera's intrinsics, and for half of them the edges' orientation)."""
    h, w = db.cylinder.height, db.cylinder.width
    x, y = db.positions[int(rng.integers(db.template_count))]
    n = int(rng.integers(50, 400))
    orientation = rng.integers(0, 3, n).astype(np.uint8) if rng.random() < 0.5 else None
    query = EdgeQuery(rng.integers(0, h, n).astype(np.int16), rng.integers(-w // 8, w // 8, n).astype(np.int16), 0.05,
                      orientation=orientation)
    return wire.LocalizeRequest(
        robot_id=f"fuzz{seq % ROBOTS}", map_id=db.map_id, seq=seq, capture_time_ns=time.time_ns(), query=query,
        window=SearchWindow(float(x), float(y), 0.0, 0.5, 0.3),
        camera={"id": "fuzzcam", "width": 64, "height": 48, "fx": 45.0, "fy": 45.0, "cx": 32.0, "cy": 24.0,
                "distortion": [0.01, -0.002, 0.0, 0.0, 0.0]},
        deadline_ns=time.time_ns() + int(5e9))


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
    style = pick(rng, ("lists", "objects", "mixed", "unclosed"))
    per_level = {"lists": 2, "objects": 6, "mixed": 8, "unclosed": 1}[style]
    where = pick(rng, ("header", "field", "nested", "extra", "fill"))
    if where == "header":
        depth = int(min(np.exp(rng.uniform(np.log(9), np.log(20000))), wire.MAX_HEADER_BYTES // per_level))
        return _deep_text(depth, style).encode(), payload, f"the header is {style} nested {depth} deep", True
    base = len(dumps(header))
    room = (wire.MAX_HEADER_BYTES - base - 40) // per_level
    depth = room if where == "fill" else int(min(np.exp(rng.uniform(np.log(9), np.log(20000))), room))
    if where in ("extra", "fill"):
        path = ("zz_deep",)
    else:
        paths = [p for p, _ in walk(header) if (len(p) == 1) == (where == "field")]
        path = pick(rng, paths)
    return replaced(header, path, Raw(_deep_text(depth, style))), payload, \
        f"{dotted(path)} is {style} nested {depth} deep", True


def _numeric_paths(header: dict) -> list[tuple]:
    return [p for p, v in walk(header) if is_number(v)]


def _number_at(header: dict, payload: bytes, message: str, rng: np.random.Generator, values):
    path = pick(rng, _numeric_paths(header))
    value = pick(rng, values)
    original = at(header, path)
    after = replaced(header, path, value)
    if isinstance(value, Raw):
        try:
            parsed = json.loads(value.text)
        except ValueError:  # 5000 digits: past Python's own limit on int conversion
            parsed = None
        if parsed is None or not math.isfinite(parsed) or outside_int64(parsed):
            return after, payload, f"{dotted(path)}={value!r}", True
        if parsed == 0 and value.text not in (b"-0", b"0e0"):  # 1e-400: underflows to 0; not decided
            return after, payload, f"{dotted(path)}={value!r}", None
        value = parsed
    return after, payload, f"{dotted(path)}={show(value)}", judge(message, path, value, original,
                                                                      replaced(header, path, value))


def huge_numbers(header, payload, message, rng):
    """A numeric field set to 1e306, 1e400 (written as is), 2**63, 2**64, 10**30, a 5000-digit integer ..."""
    return _number_at(header, payload, message, rng, HUGE)


def tiny_numbers(header, payload, message, rng):
    """A numeric field set to 5e-324, -0.0, 0, 1e-400 (written as is) ...: often still valid."""
    return _number_at(header, payload, message, rng, TINY)


def wrong_types(header, payload, message, rng):
    """A field (leaf or object) set to a value of another JSON type: a string for a number, null, a list ..."""
    path = pick(rng, [p for p, _ in walk(header)])
    original = at(header, path)
    value = pick(rng, [v for v in WRONG if json_type(v) != json_type(original)])
    after = replaced(header, path, value)
    return after, payload, f"{dotted(path)}={show(value)}", judge(message, path, value, original, after)


def duplicate_keys(header, payload, message, rng):
    """One key twice in one object (the header itself or one inside it), same value or another."""
    objects = [()] + [p for p, v in walk(header) if isinstance(v, dict) and v]
    path = pick(rng, objects)
    obj = at(header, path)
    key = pick(rng, list(obj))
    value = obj[key]
    second = pick(rng, [value, "no-such-map", 0, -1, None, 1e306, {}, [], "x"])
    pairs = Pairs(obj.items())
    pairs.insert(int(rng.integers(len(pairs) + 1)), (key, second))
    out = pairs if path == () else replaced(header, path, pairs)
    return out, payload, f"{dotted(path + (key,))} twice (then {show(second)})", True


def unicode(header, payload, message, rng):
    """Non-ASCII text, lone surrogates, NUL, a BOM, or invalid UTF-8 bytes in a string of the header."""
    strings = [p for p, v in walk(header) if isinstance(v, str)]
    choice = pick(rng, ("text", "raw_text", "invalid", "surrogate_bytes", "key", "bom"))
    if choice == "bom":
        return b"\xef\xbb\xbf" + dumps(header), payload, "a UTF-8 byte order mark before the header", True
    if choice == "key":
        key = pick(rng, list(header))
        renamed = key[:-1] + pick(rng, ("\u0131", "\u00e9", "\ud800", "\u200b")) if key else "\u00e9"
        out = Pairs((renamed if k == key else k, v) for k, v in header.items())
        # The field is gone (an unknown one came instead): refused when it was required.
        refused = True if lookup(REQUIRED[message], (key,)) else False if lookup(REMOVABLE[message], (key,)) else None
        return out, payload, f"key {key!r} renamed {renamed!r}", refused
    path = pick(rng, strings)
    original = at(header, path)
    if choice in ("invalid", "surrogate_bytes"):
        junk = pick(rng, INVALID_UTF8) if choice == "invalid" else b"\xed\xa0\x80"
        cut = int(rng.integers(len(original) + 1))
        text = json.dumps(original).encode()[1:-1]
        value = Raw(b'"' + text[:cut] + junk + text[cut:] + b'"')
        return replaced(header, path, value), payload, f"{dotted(path)} holds bytes {junk!r}: not UTF-8", True
    value = pick(rng, UNICODE_TEXT)
    if choice == "raw_text" and not any(0xD800 <= ord(c) <= 0xDFFF for c in value):  # UTF-8, unescaped
        written = Raw(json.dumps(value, ensure_ascii=False).encode("utf-8"))
    else:
        written = value  # json escapes it: \u00e9, \ud800
    after = replaced(header, path, value)
    return replaced(header, path, written), payload, f"{dotted(path)}={value!r}", \
        judge(message, path, value, original, after)


def extra_fields(header, payload, message, rng):
    """One to three unknown top-level fields (forward compatibility: still valid)."""
    pairs = Pairs(header.items())
    added = []
    for _ in range(int(rng.integers(1, 4))):
        name = pick(rng, [n for n in EXTRA_NAMES if n not in header and n not in added])
        pairs.insert(int(rng.integers(len(pairs) + 1)), (name, pick(rng, EXTRA_VALUES)))
        added.append(name)
    return pairs, payload, f"extra fields {added}", False


def missing_fields(header, payload, message, rng):
    """One field (at any depth) left out: refused when required, still valid when optional."""
    path = pick(rng, [p for p, _ in walk(header)])
    refused = True if lookup(REQUIRED[message], path) else False if lookup(REMOVABLE[message], path) else None
    if path[0] == "camera":
        refused = None
    return removed(header, path), payload, f"{dotted(path)} left out", refused


def _array_names(header: dict) -> list[str]:
    return list(header.get("arrays") or {})


def array_dtype(header, payload, message, rng):
    """An array's dtype: big-endian, void, subarray, object, complex, unsized, not a string ..."""
    name = pick(rng, _array_names(header))
    value = pick(rng, [d for d in DTYPES if d != header["arrays"][name]["dtype"]])
    return replaced(header, ("arrays", name, "dtype"), value), payload, f"arrays.{name}.dtype={value!r}", True


def array_shape(header, payload, message, rng):
    """An array's shape: negative, bool, string, float, 10**20, too many dimensions, not a list ..."""
    name = pick(rng, _array_names(header))
    shape = header["arrays"][name]["shape"]
    n = shape[0]
    value = pick(rng, ([-1], [-n], [True], [str(n)], str(n), [float(n)], [10**20], [INT64], [2**64], [n, 1, 1, 1, 1],
                        [1] * 9, [0, 10**20], [10**20, 0], [0, 2**62, 2**62], [n + 1], [max(n - 1, 0)], [], [[n]], n,
                        None, {"n": n}, [n, 0]))
    return replaced(header, ("arrays", name, "shape"), value), payload, f"arrays.{name}.shape={show(value)}", True


def array_offset(header, payload, message, rng):
    """An array's offset: negative, a string, a float, a bool, past the payload, 10**20, misaligned ..."""
    name = pick(rng, _array_names(header))
    offset = header["arrays"][name]["offset"]
    value = pick(rng, (-1, -INT64, str(offset), float(offset), True, None, [offset], len(payload),
                        len(payload) + 1, 10**20, 2**64, offset + 1, offset - 1 if offset else -2))
    return replaced(header, ("arrays", name, "offset"), value), payload, f"arrays.{name}.offset={show(value)}", True


def array_overlap(header, payload, message, rng):
    """Two arrays over the same bytes, more than 8 arrays, an array entry or 'arrays' that is not an object."""
    names = _array_names(header)
    choice = pick(rng, ("same", "partial", "too_many", "entry", "arrays"))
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
        return replaced(header, ("arrays", second, "offset"), start), payload, \
            f"arrays.{second} at offset {start}, over arrays.{first}", True
    if choice == "too_many" or choice in ("same", "partial"):
        extra = int(rng.integers(9 - len(names), 14))
        arrays = copy.deepcopy(header["arrays"])
        for i in range(extra):
            arrays[f"extra{i}"] = {"dtype": "|u1", "shape": [1], "offset": len(payload) + i}
        return replaced(header, ("arrays",), arrays), payload + bytes(extra), \
            f"{len(arrays)} arrays, each in its own bytes", True
    if choice == "entry":
        name = pick(rng, names)
        value = pick(rng, ([header["arrays"][name]], "<i2", 5, None, True, []))
        return replaced(header, ("arrays", name), value), payload, f"arrays.{name}={show(value)}", True
    value = pick(rng, ([], "rows", 5, True, [header["arrays"]], None))
    return replaced(header, ("arrays",), value), payload, f"arrays={show(value)}", True


STRUCTURED = {"deep_nesting": deep_nesting, "huge_numbers": huge_numbers, "tiny_numbers": tiny_numbers,
              "wrong_types": wrong_types, "duplicate_keys": duplicate_keys, "unicode": unicode,
              "extra_fields": extra_fields, "missing_fields": missing_fields, "array_dtype": array_dtype,
              "array_shape": array_shape, "array_offset": array_offset, "array_overlap": array_overlap, **BOUNDED}


def structured(kind: str, frame: bytes, rng: np.random.Generator) -> tuple[bytes, str, bool | None]:
    """``frame`` (a valid request or reply) changed by the family ``kind`` of :data:`STRUCTURED`:
    ``(message, what was done, whether the contract refuses it)``."""
    code, header, payload = split_frame(frame)
    out, payload, what, refused = STRUCTURED[kind](header, payload, message_of(code), rng)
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
        for index in rng.integers(0, len(data), int(rng.integers(1, 8))):
            data[index] ^= int(rng.integers(1, 256))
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
        return reframe(frame, edit), f"{field}={value}", True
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
        return reframe(frame, edit), ["rows too long", "rows >i8", "rows at -4", "no offsets"][choice], True
    if kind == "unknown_map":
        return reframe(frame, lambda header: {**header, "map_id": "no-such-map"}), "map no-such-map", None
    if kind == "edges_off_the_cylinder":
        off = dataclasses.replace(request.query, rows=np.full(request.query.size, 30000, np.int16))
        return wire.encode_request(dataclasses.replace(request, query=off)), "rows 30000", None
    if kind == "valid":
        return frame, "valid", False
    raise ValueError(f"unknown mutation {kind!r}; one of {', '.join(MUTATIONS)}")
