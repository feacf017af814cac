"""What the wire contract refuses, as far as a ``vgm fuzz`` mutation needs to know: per field
of a request or a reply header, the type and range it allows, whether it may be null or left out,
and :func:`judge`, which says of a changed value whether the contract refuses it.
"""

from __future__ import annotations

import json
import math

import numpy as np

from fleet import wire

from ._fuzz_json import INT64, at, is_number, outside_int64

# The contract's limits (fleet.wire).
MAX_COORDINATE_M = wire.MAX_COORDINATE_M
MAX_ANGLE_RAD = wire.MAX_ANGLE_RAD
MAX_REASON_CHARS = wire.MAX_REASON_CHARS

# Per field (dotted path, "*" for any list index or key): what the contract allows. A mutation
# asks judge whether the contract refuses what it made: True, False, or None (not decided here).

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


def lookup(patterns, path: tuple):
    """The most specific of ``patterns`` (a dict or a set) that matches ``path``, or None."""
    found = [p for p in patterns if _matches(p, path)]
    return min(found, key=lambda p: p.count("*")) if found else None


def covariance_refused(values) -> bool | None:
    """Whether the contract refuses ``values`` as a covariance: 9 finite numbers forming a
    symmetric positive semi-definite matrix (None: too close to the tolerance, or huge)."""
    if not isinstance(values, list) or len(values) != 9 or not all(is_number(v) for v in values):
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


def judge(message: str, path: tuple, value, original, after) -> bool | None:
    """Whether the contract refuses ``value`` at ``path`` (``original`` was there; ``after`` is
    the whole header with it): True, False, or None (not decided)."""
    if outside_int64(value):
        return True
    rule = RULES[message].get(lookup(RULES[message], path))
    if value is None:
        if lookup(NULLABLE[message], path):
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
        return covariance_refused(at(after, ("covariance",)))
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
    if not is_number(value):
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


def message_of(kind: int) -> str:
    return "request" if kind == wire.KIND_REQUEST else "reply"


def decode_here(payload: bytes, decoder=None) -> tuple[object | None, str | None]:
    """``(message, None)`` when this side's decoder accepts ``payload``; ``(None, "WireError")``
    when it refuses it; ``(None, "<exception type>")`` when something else escaped it."""
    try:
        return (decoder or wire.decode_request)(payload), None
    except wire.WireError:
        return None, "WireError"
    except Exception as error:  # RecursionError, OverflowError, a plain ValueError ...: a decoder bug
        return None, type(error).__name__
