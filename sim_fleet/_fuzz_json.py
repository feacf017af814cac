"""The JSON that ``vgm fuzz`` writes and walks: raw text where ``json.dumps`` cannot write it
(:class:`Raw`, :class:`Pairs`), frames taken apart and put together around a header, and paths
into a header (a tuple of keys and list indices) to read, replace or remove a value at.
"""

from __future__ import annotations

import copy
import json

import numpy as np

from fleet import wire

INT64 = 1 << 63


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


def reframe(frame: bytes, edit) -> bytes:
    """``frame`` with its JSON header passed through ``edit(header) -> header`` (json may write NaN)."""
    magic, version, kind, length = wire.PREFIX.unpack_from(frame)
    header = json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + length])
    text = json.dumps(edit(header)).encode()
    return wire.PREFIX.pack(magic, version, kind, len(text)) + text + frame[wire.PREFIX.size + length:]


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def outside_int64(value) -> bool:
    """True when ``value`` holds an integer outside int64 anywhere."""
    if isinstance(value, dict):
        return any(outside_int64(v) for v in value.values())
    if isinstance(value, list):
        return any(outside_int64(v) for v in value)
    return is_number(value) and isinstance(value, int) and not -INT64 <= value < INT64


# --- paths into a header -------------------------------------------------------------------------


def walk(value, path: tuple = ()):
    """Every ``(path, value)`` below ``value``, containers included."""
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield path + (key,), child
        yield from walk(child, path + (key,))


def at(value, path: tuple):
    for key in path:
        value = value[key]
    return value


def replaced(header: dict, path: tuple, value) -> dict:
    out = copy.deepcopy(header)
    at(out, path[:-1])[path[-1]] = value
    return out


def removed(header: dict, path: tuple) -> dict:
    out = copy.deepcopy(header)
    del at(out, path[:-1])[path[-1]]
    return out


def dotted(path: tuple) -> str:
    return ".".join(str(p) for p in path) or "(header)"


def show(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:30] + "..." + text[-6:]


def pick(rng: np.random.Generator, choices):
    return choices[int(rng.integers(len(choices)))]


def json_type(value) -> str:
    if value is None or isinstance(value, bool):
        return repr(value)
    return "number" if is_number(value) else type(value).__name__
