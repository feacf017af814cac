"""The wire protocol between robots, the scheduler and matcher workers, version 1.

Every message is one frame, integers little-endian::

    offset  size  field
    0       4     magic b"VGMW"
    4       2     version (uint16), 1
    6       2     kind (uint16): 1 localize request, 2 localize reply, 3 camera frame,
                  4 odometry, 5 velocity command, 6 stamped pose
    8       4     header length L in bytes (uint32)
    12      L     header: UTF-8 JSON object
    12 + L  ...   array payload: the arrays the header lists, back to back

The header's ``"arrays"`` entry maps each array's name to ``{"dtype", "shape",
"offset"}``: a numpy type string (little-endian, e.g. ``"<i2"``), the shape, and
the byte offset into the payload. Everything else in the header is plain JSON,
so any Zenoh client that can read JSON and raw bytes can speak the protocol.

Localize request (kind 1). Header fields:

``robot_id`` (str), ``map_id`` (str), ``seq`` (int >= 0), ``capture_time_ns``
(int, the frame's capture time on the robot's clock), ``deadline_ns`` (int,
Unix time after which the answer is useless; 0 for none), ``camera``
(``{"id", "width", "height", "fx", "fy", "cx", "cy", "distortion": [k1, k2,
p1, p2, k3]}``: the intrinsics the edges were undistorted with),
``edge_fraction`` (float, edge pixels over image pixels), ``yaw_offset_rad``
(float, camera yaw on the robot), ``window`` (``null`` for a global search, or
``{"x", "y", "yaw", "m_d", "m_theta"}``: Eq. 18), ``top_k`` (int, 1..32).
Arrays: ``rows`` and ``offsets``, both ``<i2`` of shape (n,): each edge pixel's
panorama row and column offset from the optical axis on the map's cylinder; optional
``orientation``, ``|u1`` of shape (n,): 0 near-vertical in the image, 1 any other direction,
2 not known (:mod:`fleet.query`). Without it every edge counts as 2.

Localize reply (kind 2). Header fields, no arrays:

``status`` (one of :data:`STATUSES`), ``reason`` (str, empty when ``ok``),
``robot_id``, ``map_id``, ``seq``, ``capture_time_ns`` (echoed), ``pose``
(``{"x", "y", "yaw"}`` or ``null``), ``score`` (float in [0, 1] or ``null``),
``covariance`` (9 floats, row-major 3 x 3 over x, y, yaw, or ``null``),
``ambiguity`` (float or ``null``), ``p_right`` (float in [0, 1] or ``null``: the
matcher's calibrated probability that the pose is within max(0.5 m, the map's grid) and
5 degrees of the truth), ``hypotheses`` (list of ``{"x", "y",
"yaw", "score"}`` and an optional ``p_right``, best first: the distinct places of a global
search, each with its own confidence; the same place turned round counts as another), ``worker_id`` (str or ``null``), ``timings_ms`` (object of
named durations, e.g. ``queue``, ``match``, ``total``).

Robot streams (kinds 3-6, published, not queried; keys ``vgm/<fleet>/robot/<robot_id>/...``
in :mod:`fleet.net`). Each header holds ``robot_id`` (str), ``seq`` (int >= 0, per stream) and
``time_ns`` (int >= 0, Unix time in ns on the publisher's clock: a frame's capture time, an
odometry sample's measurement time, a command's issue time, a pose's time).

Camera frame (kind 3): ``encoding`` (``"gray8"`` or ``"jpeg"``), ``width`` and ``height`` (int,
1..8192). Array ``image`` (``|u1``): shape (height, width), row-major 8-bit gray, for ``gray8``;
the bytes of a JPEG file, shape (n,), for ``jpeg`` (its decoded size must be width x height; the
receiver checks). A gray8 frame must fit the 1 MB message limit (640 x 480 does); larger, use jpeg.

Odometry (kind 4) and velocity command (kind 5): ``twist`` (``{"vx", "vy", "omega"}``: body
velocity in m/s and rad/s, x forward, y left, counter-clockwise). No arrays.

Stamped pose (kind 6): ``source`` (``"truth"``: the simulator's true pose; ``"fused"``: the
agent's EKF), ``pose`` (``{"x", "y", "yaw"}``), ``covariance`` (9 floats as in the reply, or
``null``). No arrays.
A stream message that breaks these rules is logged and dropped by its receiver; nothing answers it.

A frame that breaks any rule here raises :class:`WireError`, whose message is the
``reason`` of the ``bad_request`` reply that answers it.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet.query import ANY_ORIENTATION, EdgeQuery, SearchWindow

MAGIC = b"VGMW"
VERSION = 1
KIND_REQUEST = 1
KIND_REPLY = 2
PREFIX = struct.Struct("<4sHHI")

MAX_MESSAGE_BYTES = 1 << 20  # a full 320 x 240 edge image is 0.3 MB
MAX_HEADER_BYTES = 64 << 10
MAX_EDGES = 200_000
MAX_TOP_K = 32

STATUSES = (
    "ok",
    "too_few_edges",
    "empty_window",
    "empty_query",
    "overloaded",
    "rate_limited",
    "bad_request",
    "no_worker",
    "unknown_map",
    "deadline_exceeded",
    "worker_failed",
    "no_reply",  # never sent: what a client reports when nothing came back (the request was lost)
)

_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def is_valid_name(text: str) -> bool:
    """Robot, map and worker ids: 1-64 characters of A-Z a-z 0-9 _ . - (safe in a Zenoh key)."""
    return isinstance(text, str) and bool(_NAME.match(text))


class WireError(ValueError):
    """A message that does not follow the protocol; the text says what is wrong."""


@dataclass(frozen=True)
class LocalizeRequest:
    """A robot's request: its edges on the map's cylinder and where to look."""

    robot_id: str
    map_id: str
    seq: int
    capture_time_ns: int
    rows: np.ndarray
    offsets: np.ndarray
    edge_fraction: float
    camera: dict[str, Any] = field(default_factory=dict)
    yaw_offset_rad: float = 0.0
    window: SearchWindow | None = None
    deadline_ns: int = 0
    top_k: int = 5
    orientation: np.ndarray | None = None

    def query(self) -> EdgeQuery:
        return EdgeQuery(self.rows, self.offsets, self.edge_fraction, self.yaw_offset_rad, self.orientation)


@dataclass(frozen=True)
class LocalizeReply:
    """The answer to one request: a status, and with ``ok`` a pose."""

    status: str
    robot_id: str = ""
    map_id: str = ""
    seq: int = 0
    capture_time_ns: int = 0
    reason: str = ""
    pose: tuple[float, float, float] | None = None
    score: float | None = None
    covariance: np.ndarray | None = None
    ambiguity: float | None = None
    p_right: float | None = None
    hypotheses: tuple[dict[str, float], ...] = ()
    worker_id: str | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"unknown status {self.status!r}; one of {', '.join(STATUSES)}")


def error_reply(status: str, reason: str, request: LocalizeRequest | None = None, **extra) -> LocalizeReply:
    """A reply without a pose, echoing what is known of the request."""
    echo = {}
    if request is not None:
        echo = dict(robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
                    capture_time_ns=request.capture_time_ns)
    return LocalizeReply(status=status, reason=reason, **echo, **extra)


# --- framing -------------------------------------------------------------------------------------


def _frame(kind: int, header: dict, arrays: dict[str, np.ndarray]) -> bytes:
    described, payload, offset = {}, [], 0
    for name, array in arrays.items():
        array = np.ascontiguousarray(array)
        little = array.astype(array.dtype.newbyteorder("<"), copy=False)
        described[name] = {"dtype": little.dtype.str, "shape": list(little.shape), "offset": offset}
        payload.append(little.tobytes())
        offset += little.nbytes
    text = json.dumps({**header, "arrays": described}, separators=(",", ":"), allow_nan=False).encode()
    return PREFIX.pack(MAGIC, VERSION, kind, len(text)) + text + b"".join(payload)


def _unframe(data: bytes | bytearray | memoryview, kind: int) -> tuple[dict, dict[str, np.ndarray]]:
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
    if len(data) < PREFIX.size:
        raise WireError(f"message of {len(data)} bytes is shorter than the {PREFIX.size}-byte frame prefix")
    magic, version, got_kind, header_len = PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise WireError(f"not a VGM message (magic {magic!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise WireError(f"protocol version {version} is not supported (this side speaks {VERSION})")
    if got_kind != kind:
        raise WireError(f"message kind {got_kind}, expected {kind}")
    if header_len > MAX_HEADER_BYTES or PREFIX.size + header_len > len(data):
        raise WireError(f"header length {header_len} does not fit the {len(data)}-byte message")
    try:
        header = json.loads(data[PREFIX.size : PREFIX.size + header_len].decode("utf-8"),
                            parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise WireError(f"header is not JSON: {error}") from None
    if not isinstance(header, dict):
        raise WireError("header is not a JSON object")
    payload = memoryview(data)[PREFIX.size + header_len :]
    arrays = {}
    described = header.pop("arrays", {})
    if not isinstance(described, dict):
        raise WireError("header 'arrays' is not an object")
    for name, spec in described.items():
        try:
            dtype = np.dtype(spec["dtype"])
            shape = tuple(int(s) for s in spec["shape"])
            offset = int(spec["offset"])
        except (KeyError, TypeError, ValueError) as error:
            raise WireError(f"array {name!r} is badly described: {error}") from None
        if dtype.byteorder == ">" or dtype.kind not in "iuf" or any(s < 0 for s in shape) or offset < 0:
            raise WireError(f"array {name!r}: unsupported dtype {spec['dtype']!r}, shape {shape} or offset {offset}")
        nbytes = dtype.itemsize * math.prod(shape)
        if offset + nbytes > len(payload):
            raise WireError(f"array {name!r} needs bytes {offset}..{offset + nbytes}; the payload has {len(payload)}")
        arrays[name] = np.frombuffer(payload, dtype, math.prod(shape), offset).reshape(shape)
    return header, arrays


def _reject_constant(name: str):
    raise WireError(f"header holds {name}: numbers must be finite")


# --- field checks --------------------------------------------------------------------------------


def _field(header: dict, name: str, kind, *, required: bool = True, default=None):
    if name not in header or header[name] is None:
        if required:
            raise WireError(f"field {name!r} is missing")
        return default
    value = header[name]
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise WireError(f"field {name!r} must be a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise WireError(f"field {name!r} must be finite, got {value}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise WireError(f"field {name!r} must be an integer, got {type(value).__name__}")
        return value
    if not isinstance(value, kind):
        raise WireError(f"field {name!r} must be {kind.__name__}, got {type(value).__name__}")
    return value


def _name(header: dict, name: str) -> str:
    value = _field(header, name, str)
    if not is_valid_name(value):
        raise WireError(f"field {name!r} must be 1-64 characters of A-Z a-z 0-9 _ . -, got {value[:80]!r}")
    return value


def _floats(obj: dict, names: tuple[str, ...], where: str) -> dict[str, float]:
    if not isinstance(obj, dict):
        raise WireError(f"field {where!r} must be an object")
    return {n: _field(obj, n, float) for n in names}


# --- requests ------------------------------------------------------------------------------------


def encode_request(request: LocalizeRequest) -> bytes:
    """The frame of ``request``."""
    window = None
    if request.window is not None:
        w = request.window
        window = {"x": w.x, "y": w.y, "yaw": w.yaw, "m_d": w.m_d, "m_theta": w.m_theta}
    header = {
        "robot_id": request.robot_id, "map_id": request.map_id, "seq": int(request.seq),
        "capture_time_ns": int(request.capture_time_ns), "deadline_ns": int(request.deadline_ns),
        "camera": request.camera, "edge_fraction": float(request.edge_fraction),
        "yaw_offset_rad": float(request.yaw_offset_rad), "window": window, "top_k": int(request.top_k),
    }
    arrays = {"rows": np.asarray(request.rows, np.int16), "offsets": np.asarray(request.offsets, np.int16)}
    if request.orientation is not None:
        arrays["orientation"] = np.asarray(request.orientation, np.uint8)
    try:
        return _frame(KIND_REQUEST, header, arrays)
    except ValueError as error:  # json refuses NaN and infinities
        raise WireError(f"request cannot be encoded: {error}") from None


def decode_request(data: bytes | bytearray | memoryview) -> LocalizeRequest:
    """The request in ``data``; :class:`WireError` with the reason when it breaks the protocol."""
    header, arrays = _unframe(data, KIND_REQUEST)
    seq = _field(header, "seq", int)
    if seq < 0:
        raise WireError(f"field 'seq' must not be negative, got {seq}")
    for name in ("rows", "offsets"):
        if name not in arrays:
            raise WireError(f"array {name!r} is missing")
        if arrays[name].dtype != np.dtype("<i2") or arrays[name].ndim != 1:
            raise WireError(f"array {name!r} must be 1-D <i2, got {arrays[name].dtype.str} {arrays[name].shape}")
    rows, offsets = arrays["rows"], arrays["offsets"]
    if rows.shape != offsets.shape:
        raise WireError(f"arrays 'rows' and 'offsets' differ in length: {rows.shape[0]} and {offsets.shape[0]}")
    if rows.shape[0] > MAX_EDGES:
        raise WireError(f"{rows.shape[0]} edges is over the {MAX_EDGES} limit")
    if rows.size and rows.min() < 0:
        raise WireError("array 'rows' holds negative rows")
    orientation = arrays.get("orientation")
    if orientation is not None:
        if orientation.dtype != np.dtype("|u1") or orientation.shape != rows.shape:
            raise WireError(f"array 'orientation' must be |u1 of shape {rows.shape}, got "
                            f"{orientation.dtype.str} {orientation.shape}")
        if orientation.size and int(orientation.max()) > ANY_ORIENTATION:
            raise WireError(f"array 'orientation' holds {int(orientation.max())}; values are 0, 1 or 2")
    camera = _field(header, "camera", dict, required=False, default={})
    for key, value in camera.items():
        if key in ("id", "model"):
            continue
        values = value if isinstance(value, list) else [value]
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in values):
            raise WireError(f"camera field {key!r} must be finite numbers, got {value!r}")
    window = _field(header, "window", dict, required=False)
    if window is not None:
        w = _floats(window, ("x", "y", "yaw", "m_d", "m_theta"), "window")
        if w["m_d"] < 0 or w["m_theta"] < 0:
            raise WireError(f"window m_d and m_theta must not be negative, got {w['m_d']}, {w['m_theta']}")
        window = SearchWindow(**w)
    edge_fraction = _field(header, "edge_fraction", float)
    if not 0.0 <= edge_fraction <= 1.0:
        raise WireError(f"field 'edge_fraction' must be in [0, 1], got {edge_fraction}")
    top_k = _field(header, "top_k", int, required=False, default=5)
    if not 1 <= top_k <= MAX_TOP_K:
        raise WireError(f"field 'top_k' must be in 1..{MAX_TOP_K}, got {top_k}")
    return LocalizeRequest(
        robot_id=_name(header, "robot_id"), map_id=_name(header, "map_id"), seq=seq,
        capture_time_ns=_field(header, "capture_time_ns", int), rows=rows, offsets=offsets,
        edge_fraction=edge_fraction, camera=camera,
        yaw_offset_rad=_field(header, "yaw_offset_rad", float, required=False, default=0.0),
        window=window, deadline_ns=_field(header, "deadline_ns", int, required=False, default=0), top_k=top_k,
        orientation=orientation,
    )


def peek_request(data: bytes | bytearray | memoryview) -> dict:
    """The request header without checking or copying the arrays: what the scheduler routes on.

    Raises:
        WireError: the frame or header is malformed.
    """
    header, _ = _unframe(data, KIND_REQUEST)
    _name(header, "map_id")
    return header


# --- replies -------------------------------------------------------------------------------------


def encode_reply(reply: LocalizeReply) -> bytes:
    """The frame of ``reply``."""
    header = {
        "status": reply.status, "reason": reply.reason, "robot_id": reply.robot_id, "map_id": reply.map_id,
        "seq": int(reply.seq), "capture_time_ns": int(reply.capture_time_ns),
        "pose": None if reply.pose is None else dict(zip(("x", "y", "yaw"), map(float, reply.pose))),
        "score": None if reply.score is None else float(reply.score),
        "covariance": None if reply.covariance is None else [float(v) for v in np.ravel(reply.covariance)],
        "ambiguity": None if reply.ambiguity is None else float(reply.ambiguity),
        "p_right": None if reply.p_right is None else float(reply.p_right),
        "hypotheses": [{k: float(v) for k, v in h.items()} for h in reply.hypotheses],
        "worker_id": reply.worker_id, "timings_ms": {k: float(v) for k, v in reply.timings_ms.items()},
    }
    try:
        return _frame(KIND_REPLY, header, {})
    except ValueError as error:
        raise WireError(f"reply cannot be encoded: {error}") from None


def peek_reply_status(data: bytes | bytearray | memoryview) -> str:
    """The reply's status without checking the rest: what the scheduler counts.

    Raises:
        WireError: the frame is malformed or the status unknown.
    """
    header, _ = _unframe(data, KIND_REPLY)
    status = _field(header, "status", str)
    if status not in STATUSES:
        raise WireError(f"unknown status {status!r}")
    return status


def _hypothesis(obj) -> dict[str, float]:
    hypothesis = _floats(obj, ("x", "y", "yaw", "score"), "hypotheses")
    p_right = _field(obj, "p_right", float, required=False)
    if p_right is not None:
        if not 0.0 <= p_right <= 1.0:
            raise WireError(f"a hypothesis's 'p_right' must be in [0, 1], got {p_right}")
        hypothesis["p_right"] = p_right
    return hypothesis


def decode_reply(data: bytes | bytearray | memoryview) -> LocalizeReply:
    """The reply in ``data``; :class:`WireError` when it breaks the protocol."""
    header, _ = _unframe(data, KIND_REPLY)
    status = _field(header, "status", str)
    if status not in STATUSES:
        raise WireError(f"unknown status {status!r}")
    pose = _field(header, "pose", dict, required=False)
    if pose is not None:
        p = _floats(pose, ("x", "y", "yaw"), "pose")
        pose = (p["x"], p["y"], p["yaw"])
    covariance = _field(header, "covariance", list, required=False)
    if covariance is not None:
        if len(covariance) != 9:
            raise WireError(f"field 'covariance' must hold 9 numbers, got {len(covariance)}")
        covariance = np.array(covariance, np.float64).reshape(3, 3)
    hypotheses = tuple(_hypothesis(h) for h in _field(header, "hypotheses", list, required=False, default=[]))
    timings = _field(header, "timings_ms", dict, required=False, default={})
    p_right = _field(header, "p_right", float, required=False)
    if p_right is not None and not 0.0 <= p_right <= 1.0:
        raise WireError(f"field 'p_right' must be in [0, 1], got {p_right}")
    return LocalizeReply(
        status=status, reason=_field(header, "reason", str, required=False, default=""),
        robot_id=_field(header, "robot_id", str, required=False, default=""),
        map_id=_field(header, "map_id", str, required=False, default=""),
        seq=_field(header, "seq", int, required=False, default=0),
        capture_time_ns=_field(header, "capture_time_ns", int, required=False, default=0),
        pose=pose, score=_field(header, "score", float, required=False),
        covariance=covariance, ambiguity=_field(header, "ambiguity", float, required=False), p_right=p_right,
        hypotheses=hypotheses, worker_id=_field(header, "worker_id", str, required=False),
        timings_ms={k: _field(timings, k, float) for k in timings},
    )


# --- robot streams (kinds 3-6): camera frames, odometry, velocity commands, poses ----------------
# The simulator (``vgm sim``) or a real robot publishes frames, odometry and its true pose; an agent
# publishes velocity commands and its fused pose (keys in fleet.net, ``robot_key``). Same framing.

KIND_CAMERA_FRAME = 3
KIND_ODOMETRY = 4
KIND_VELOCITY_COMMAND = 5
KIND_POSE = 6
FRAME_ENCODINGS = ("gray8", "jpeg")
MAX_FRAME_SIDE = 8192


@dataclass(frozen=True)
class CameraFrame:
    """One camera image: ``data`` is (height, width) uint8 for ``gray8``, or the JPEG file's bytes
    as a 1-D uint8 array for ``jpeg`` (the receiver decodes it and checks its size)."""

    robot_id: str
    time_ns: int
    width: int
    height: int
    encoding: str
    data: np.ndarray
    seq: int = 0


@dataclass(frozen=True)
class Odometry:
    """Body velocity ``(vx, vy, omega)`` measured at ``time_ns`` (m/s, m/s, rad/s; REP-103 body frame)."""

    robot_id: str
    time_ns: int
    twist: tuple[float, float, float]
    seq: int = 0


@dataclass(frozen=True)
class VelocityCommand:
    """The body velocity ``(vx, vy, omega)`` an agent asks its base for, issued at ``time_ns``."""

    robot_id: str
    time_ns: int
    twist: tuple[float, float, float]
    seq: int = 0


@dataclass(frozen=True)
class PoseStamped:
    """A robot's pose at ``time_ns``: its true pose (``source`` ``truth``) or its fused one (``fused``)."""

    robot_id: str
    time_ns: int
    pose: tuple[float, float, float]
    source: str = "truth"
    covariance: np.ndarray | None = None  # (3, 3) over x, y, yaw
    seq: int = 0


def _stamp_header(message) -> dict:
    return {"robot_id": message.robot_id, "seq": int(message.seq), "time_ns": int(message.time_ns)}


def _stamp_fields(header: dict) -> dict:
    seq = _field(header, "seq", int, required=False, default=0)
    time_ns = _field(header, "time_ns", int)
    if seq < 0 or time_ns < 0:
        raise WireError(f"fields 'seq' and 'time_ns' must not be negative, got {seq}, {time_ns}")
    return {"robot_id": _name(header, "robot_id"), "seq": seq, "time_ns": time_ns}


def _encode(kind: int, header: dict, arrays: dict[str, np.ndarray], what: str) -> bytes:
    try:
        return _frame(kind, header, arrays)
    except (TypeError, ValueError) as error:  # NaN, infinities, numpy scalars
        raise WireError(f"{what} cannot be encoded: {error}") from None


def encode_camera_frame(frame: CameraFrame) -> bytes:
    """The frame of a camera image (kind 3)."""
    header = {**_stamp_header(frame), "encoding": frame.encoding, "width": int(frame.width),
              "height": int(frame.height)}
    return _encode(KIND_CAMERA_FRAME, header, {"image": np.asarray(frame.data, np.uint8)}, "camera frame")


def decode_camera_frame(data: bytes | bytearray | memoryview) -> CameraFrame:
    """The camera image in ``data``; :class:`WireError` when it breaks the protocol."""
    header, arrays = _unframe(data, KIND_CAMERA_FRAME)
    encoding = _field(header, "encoding", str)
    if encoding not in FRAME_ENCODINGS:
        raise WireError(f"field 'encoding' must be one of {', '.join(FRAME_ENCODINGS)}, got {encoding[:40]!r}")
    width, height = _field(header, "width", int), _field(header, "height", int)
    if not (1 <= width <= MAX_FRAME_SIDE and 1 <= height <= MAX_FRAME_SIDE):
        raise WireError(f"frame size {width} x {height} is outside 1..{MAX_FRAME_SIDE} px")
    image = arrays.get("image")
    if image is None:
        raise WireError("array 'image' is missing")
    if image.dtype != np.uint8:
        raise WireError(f"array 'image' must be |u1, got {image.dtype.str}")
    if encoding == "gray8" and image.shape != (height, width):
        raise WireError(f"a gray8 image must have shape ({height}, {width}), got {image.shape}")
    if encoding == "jpeg" and (image.ndim != 1 or image.size < 4 or bytes(image[:2]) != b"\xff\xd8"):
        raise WireError("a jpeg image must be the 1-D bytes of a JPEG file (starting FF D8)")
    return CameraFrame(**_stamp_fields(header), width=width, height=height, encoding=encoding, data=image)


def _twist(header: dict) -> tuple[float, float, float]:
    t = _floats(_field(header, "twist", dict), ("vx", "vy", "omega"), "twist")
    return (t["vx"], t["vy"], t["omega"])


def _encode_twist(kind: int, message, what: str) -> bytes:
    vx, vy, omega = (float(v) for v in message.twist)
    return _encode(kind, {**_stamp_header(message), "twist": {"vx": vx, "vy": vy, "omega": omega}}, {}, what)


def encode_odometry(odometry: Odometry) -> bytes:
    """The frame of an odometry sample (kind 4)."""
    return _encode_twist(KIND_ODOMETRY, odometry, "odometry")


def decode_odometry(data: bytes | bytearray | memoryview) -> Odometry:
    """The odometry sample in ``data``; :class:`WireError` when it breaks the protocol."""
    header, _ = _unframe(data, KIND_ODOMETRY)
    return Odometry(**_stamp_fields(header), twist=_twist(header))


def encode_velocity_command(command: VelocityCommand) -> bytes:
    """The frame of a velocity command (kind 5)."""
    return _encode_twist(KIND_VELOCITY_COMMAND, command, "velocity command")


def decode_velocity_command(data: bytes | bytearray | memoryview) -> VelocityCommand:
    """The velocity command in ``data``; :class:`WireError` when it breaks the protocol."""
    header, _ = _unframe(data, KIND_VELOCITY_COMMAND)
    return VelocityCommand(**_stamp_fields(header), twist=_twist(header))


def encode_pose(pose: PoseStamped) -> bytes:
    """The frame of a stamped pose (kind 6)."""
    header = {**_stamp_header(pose), "source": pose.source,
              "pose": dict(zip(("x", "y", "yaw"), (float(v) for v in pose.pose))),
              "covariance": None if pose.covariance is None else [float(v) for v in np.ravel(pose.covariance)]}
    return _encode(KIND_POSE, header, {}, "pose")


def decode_pose(data: bytes | bytearray | memoryview) -> PoseStamped:
    """The stamped pose in ``data``; :class:`WireError` when it breaks the protocol."""
    header, _ = _unframe(data, KIND_POSE)
    source = _field(header, "source", str)
    if source not in ("truth", "fused"):
        raise WireError(f"field 'source' must be 'truth' or 'fused', got {source[:40]!r}")
    p = _floats(_field(header, "pose", dict), ("x", "y", "yaw"), "pose")
    covariance = _field(header, "covariance", list, required=False)
    if covariance is not None:
        if len(covariance) != 9 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in covariance):
            raise WireError("field 'covariance' must hold 9 numbers")
        covariance = np.array(covariance, np.float64).reshape(3, 3)
    return PoseStamped(**_stamp_fields(header), pose=(p["x"], p["y"], p["yaw"]), source=source,
                       covariance=covariance)
