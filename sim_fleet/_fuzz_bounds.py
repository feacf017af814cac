"""The ``vgm fuzz`` families of bounded work: headers whose scan is quadratic, arrays whose shape
multiplies past int64, finite but absurd numbers in every field, stamps far from the clock.

Each takes a valid frame's header and payload and the message's kind (``request``, ``reply`` or
``stream``: the robot streams, wire kinds 3-6) and returns ``(header or its text, payload, what
it did, whether the contract refuses it)``, as the structure-aware families of
``_fuzz_mutations`` do (:data:`BOUNDED`); the live run sends them to the service, and the
``streams`` family (``_fuzz_streams``) to a robot's source.
"""

from __future__ import annotations

import time

import numpy as np

from fleet import wire

from ._fuzz_contract import RULES, judge
from ._fuzz_json import INT64, at, dotted, dumps, is_number, pick, replaced, walk

BOUNDED_MUTATIONS = ("quadratic_header", "huge_shapes", "absurd_magnitudes", "far_stamps")

# Quadratic headers from 8 KB (0.27 s to refuse with a scan that restarts at every quote) to the
# header limit (64 KB, ~30 s), behind this many opening brackets (more than the depth limit: the
# scan runs only then).
QUADRATIC_MIN_BYTES = 8 << 10
QUADRATIC_BRACKETS = (wire.MAX_JSON_DEPTH + 1, 64)

# Finite but absurd numbers: as large and as small as a double goes, and integers near int64's end.
ABSURD_HUGE = (1e300, -1e300, 1.7976931348623157e308, -1.7976931348623157e308, 1e200)
ABSURD_TINY = (1e-300, -1e-300, 5e-324, -5e-324, 1e-200)
ABSURD_INTS = (2**62, -(2**62), INT64 - 1, -INT64, 10**18)

# Far stamps: ahead of and behind the clock by these, and these absolute times.
HOUR_NS = 3600 * 10**9
FAR_OFFSETS_NS = (HOUR_NS, 24 * HOUR_NS, 365 * 24 * HOUR_NS, 100 * 365 * 24 * HOUR_NS)
ROS_MAX_TIME_NS = (2**31 - 1) * 10**9  # the largest builtin_interfaces/Time (int32 seconds)
FAR_ABSOLUTE_NS = (0, 1, 10**9, INT64 - 1, ROS_MAX_TIME_NS)
STAMP_FIELDS = ("capture_time_ns", "deadline_ns", "time_ns")
# A stream message stamped this far ahead of the receiver's clock is not of this run (and stepping a
# filter to it takes its time): the contract refuses it.
FAR_AHEAD_REFUSED_NS = HOUR_NS


def quadratic_header(header: dict, payload: bytes, message: str, rng: np.random.Generator):
    """8 to 64 KB of opening brackets and then an unterminated string of escaped quotes, bare or
    in a field of the real header: a string-blanking regex that restarts at every quote takes
    seconds on it."""
    size = int(np.exp(rng.uniform(np.log(QUADRATIC_MIN_BYTES), np.log(wire.MAX_HEADER_BYTES))))
    brackets = int(rng.integers(*QUADRATIC_BRACKETS))
    style = pick(rng, ("bare", "in_a_field", "objects", "backslashes"))
    if style == "bare":
        start = b"[" * brackets
    elif style == "objects":
        start = b'{"a":' * brackets
    else:
        start = dumps(header)[:-1] + b',"zz":' + b"[" * brackets
    unit = b'\\\\\\"' if style == "backslashes" else b'\\"'  # \\\" : an escaped backslash, an escaped quote
    text = (start + b'"' + unit * max(0, (size - len(start) - 1) // len(unit)))[:wire.MAX_HEADER_BYTES]
    return text, payload, f"{style}: {brackets} brackets, an unterminated string of escaped quotes, {len(text):,} B", \
        True


def huge_shapes(header: dict, payload: bytes, message: str, rng: np.random.Generator):
    """An array of 8-byte items whose sides multiply past int64, with a zero among them: it
    declares 0 bytes, yet numpy cannot make it (a plain ValueError)."""
    dims = [wire.MAX_MESSAGE_BYTES] * wire.MAX_ARRAY_DIMS
    dims[int(rng.integers(len(dims)))] = 0
    spec = {"dtype": pick(rng, ("<f8", "<i8", "<u8")), "shape": dims, "offset": len(payload)}
    arrays = dict(header.get("arrays") or {})
    name = pick(rng, [*arrays, "zz_empty"]) if arrays else "zz_empty"
    if name in arrays:
        spec["offset"] = arrays[name]["offset"]
    arrays[name] = spec
    return {**header, "arrays": arrays}, payload, f"arrays.{name}: {spec['dtype']} of shape {dims}", True


def _combined(verdicts) -> bool | None:
    """True if any verdict refuses, False if all accept, else None."""
    verdicts = list(verdicts)
    if any(v is True for v in verdicts):
        return True
    return False if all(v is False for v in verdicts) else None


def absurd_magnitudes(header: dict, payload: bytes, message: str, rng: np.random.Generator):
    """Every numeric field at once (not the arrays' descriptions) finite but absurd: +-1e300,
    +-1.8e308, +-1e-300, 5e-324, integers near int64's end."""
    paths = [p for p, v in walk(header) if is_number(v) and p[0] != "arrays"]
    style = pick(rng, ("huge", "tiny", "mixed"))
    after = header
    for path in paths:
        if isinstance(at(header, path), int):
            value = pick(rng, ABSURD_INTS)
        else:
            value = pick(rng, ABSURD_HUGE if style == "huge" or (style == "mixed" and rng.random() < 0.5)
                         else ABSURD_TINY)
        after = replaced(after, path, value)
    if message in RULES:
        refused = _combined(judge(message, path, at(after, path), at(header, path), after) for path in paths)
    else:  # a stream's numbers are speeds, poses and sizes: none is physical at 1e200 and beyond
        refused = True if any(abs(at(after, p)) >= 1e200 for p in paths if isinstance(at(after, p), float)) else None
    shown = ", ".join(f"{dotted(p)}={at(after, p):.3g}" for p in paths[:4])
    return after, payload, f"{style}, {len(paths)} fields: {shown}{', ...' if len(paths) > 4 else ''}", refused


def far_stamps(header: dict, payload: bytes, message: str, rng: np.random.Generator):
    """A stamp (``capture_time_ns``, ``deadline_ns``, ``time_ns``) far ahead of or behind the clock
    (an hour to a century), or at 0, 1 ns, 2**63 - 1, the largest ROS 2 time."""
    fields = [f for f in STAMP_FIELDS if f in header]
    chosen = fields if rng.random() < 0.3 else [pick(rng, fields)]
    now = time.time_ns()
    after, refused, shown = dict(header), [], []
    for field in chosen:
        how = pick(rng, ("ahead", "behind", "absolute"))
        if how == "absolute":
            value = pick(rng, FAR_ABSOLUTE_NS)
        else:
            offset = pick(rng, FAR_OFFSETS_NS)
            value = min(now + offset, INT64 - 1) if how == "ahead" else max(now - offset, 0)
        after[field] = value
        shown.append(f"{field}={value} ({(value - now) / 3.6e12:+.3g} h)")
        if field == "deadline_ns":  # a deadline passed (not 0: none) is never answered ok
            refused.append(True if 0 < value < now else None)
        elif message == "stream":
            refused.append(True if value - now >= FAR_AHEAD_REFUSED_NS else None)
        else:
            refused.append(None)
    return after, payload, ", ".join(shown), _combined(refused)


BOUNDED = {"quadratic_header": quadratic_header, "huge_shapes": huge_shapes, "absurd_magnitudes": absurd_magnitudes,
           "far_stamps": far_stamps}
