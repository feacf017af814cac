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
Optional ``camera`` (int, 0..15, absent for 0): which camera of a rig took it; a robot with
several cameras publishes one frame of each per moment, all with the same ``time_ns``.

Odometry (kind 4) and velocity command (kind 5): ``twist`` (``{"vx", "vy", "omega"}``: body
velocity in m/s and rad/s, x forward, y left, counter-clockwise). No arrays.

Stamped pose (kind 6): ``source`` (``"truth"``: the simulator's true pose; ``"fused"``: the
agent's EKF), ``pose`` (``{"x", "y", "yaw"}``), ``covariance`` (9 floats as in the reply, or
``null``). No arrays.
A stream message that breaks these rules is logged and dropped by its receiver; nothing answers it.

Every field is typed and bounded, and every decoder returns a message or raises
:class:`WireError` for any bytes at all. The header's JSON nests at most
:data:`MAX_JSON_DEPTH` levels and holds no key twice; integers fit int64 and times are not
negative; numbers are finite and physical: coordinates within :data:`MAX_COORDINATE_M`, angles
within :data:`MAX_ANGLE_RAD` (a receiver wraps them), speeds within :data:`MAX_SPEED_M_S` and
:data:`MAX_TURN_RAD_S`; a covariance is symmetric and positive semi-definite. Arrays are
little-endian integers or floats, at most :data:`MAX_ARRAY_DIMS`-D, inside the payload and not
overlapping. Unknown header fields are ignored (a newer sender may add some).

A frame that breaks any rule here raises :class:`WireError`, whose message is the
``reason`` of the ``bad_request`` reply that answers it.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# The generic checks; WireError is this module's public name too.
from fleet._checked import (WireError, describe_arrays, integer, json_list, json_object, number, numbers, parse_header,
                            read_arrays, string, symmetric_psd, typed_array)
from fleet.query import ANY_ORIENTATION, EdgeQuery, SearchWindow

MAGIC = b"VGMW"
VERSION = 1
KIND_REQUEST = 1
KIND_REPLY = 2
PREFIX = struct.Struct("<4sHHI")

MAX_MESSAGE_BYTES = 1 << 20  # a full 320 x 240 edge image is 0.3 MB
MAX_HEADER_BYTES = 64 << 10
MAX_JSON_DEPTH = 8  # the deepest real header nests 3 (request: arrays -> rows -> shape)
MAX_EDGES = 200_000
MAX_TOP_K = 32
MAX_FRAME_SIDE = 8192
MAX_RIG_CAMERAS = 16  # cameras on one robot (a camera frame's ``camera`` index)
MAX_HYPOTHESES = 2 * MAX_TOP_K  # a sharded reply ranks several shards' places together
MAX_ARRAYS = 8
MAX_ARRAY_DIMS = 4
MAX_TIMINGS = 32
# Physically meaningful ranges: a building is well within 100 km, a real pose's yaw within a few
# turns (the receiver wraps it), a ground robot under 100 m/s. Beyond them a number is a fault
# or an attack, and refusing it here keeps every later float operation finite.
MAX_COORDINATE_M = 1e5
MAX_ANGLE_RAD = 100.0
MAX_SPEED_M_S = 100.0
MAX_TURN_RAD_S = 100.0
MAX_REASON_CHARS = 1000
MAX_WORKER_ID_CHARS = 200  # a sharded reply names every worker that answered, joined by "+"
MAX_COVARIANCE = 1e12  # no fix is that uncertain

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
    "worker_failed",  # the worker holding the request went away (died or never answered)
    "internal_error",  # the service failed on this one request (a bug); its log has the details
    "no_reply",  # never sent: what a client reports when nothing came back (the request was lost)
    "bad_reply",  # never sent: what a client reports when the reply could not be read
)

_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_WORKER_IDS = re.compile(r"^[A-Za-z0-9_.\-+?]{1,200}$")


def is_valid_name(text: str) -> bool:
    """Robot, map and worker ids: 1-64 characters of A-Z a-z 0-9 _ . - (safe in a Zenoh key)."""
    return isinstance(text, str) and bool(_NAME.match(text))


@dataclass(frozen=True)
class LocalizeRequest:
    """A robot's request: its edges on the map's cylinder (``query``: the arrays ``rows``,
    ``offsets`` and ``orientation`` and the fields ``edge_fraction`` and ``yaw_offset_rad``) and
    where to look."""

    robot_id: str
    map_id: str
    seq: int
    capture_time_ns: int
    query: EdgeQuery
    camera: dict[str, Any] = field(default_factory=dict)
    window: SearchWindow | None = None
    deadline_ns: int = 0
    top_k: int = 5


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


def _encode(kind: int, header: dict, arrays: dict[str, np.ndarray], what: str) -> bytes:
    """The frame of a message of ``kind``; ``what`` it is names it in the error."""
    described, payload = describe_arrays(arrays)
    try:
        text = json.dumps({**header, "arrays": described}, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as error:  # NaN, infinities, numpy scalars
        raise WireError(f"{what} cannot be encoded: {error}") from None
    return PREFIX.pack(MAGIC, VERSION, kind, len(text)) + text + payload


def _unframe(data: bytes | bytearray | memoryview, kind: int) -> tuple[dict, dict[str, np.ndarray]]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"a message is bytes, got {type(data).__name__}")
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
    header = parse_header(data[PREFIX.size : PREFIX.size + header_len], max_depth=MAX_JSON_DEPTH)
    # No array dimension can be longer than a message has bytes.
    arrays = read_arrays(header.pop("arrays", {}), memoryview(data)[PREFIX.size + header_len :],
                         max_arrays=MAX_ARRAYS, max_dims=MAX_ARRAY_DIMS, max_side=MAX_MESSAGE_BYTES)
    return header, arrays


def _name(header: dict, name: str) -> str:
    value = string(header, name, max_chars=64)
    if not is_valid_name(value):
        raise WireError(f"field {name!r} must be 1-64 characters of A-Z a-z 0-9 _ . -, got {value[:80]!r}")
    return value


def _pose(obj: dict, where: str) -> tuple[float, float, float]:
    """``{"x", "y", "yaw"}``: a position on the map and a heading."""
    if not isinstance(obj, dict):
        raise WireError(f"field {where!r} must be an object")
    x = number(obj, "x", low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M, where=where)
    y = number(obj, "y", low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M, where=where)
    return x, y, number(obj, "yaw", low=-MAX_ANGLE_RAD, high=MAX_ANGLE_RAD, where=where)


# --- requests ------------------------------------------------------------------------------------


def encode_request(request: LocalizeRequest) -> bytes:
    """The frame of ``request``."""
    window, query = None, request.query
    if request.window is not None:
        w = request.window
        window = {"x": w.x, "y": w.y, "yaw": w.yaw, "m_d": w.m_d, "m_theta": w.m_theta}
    header = {
        "robot_id": request.robot_id, "map_id": request.map_id, "seq": int(request.seq),
        "capture_time_ns": int(request.capture_time_ns), "deadline_ns": int(request.deadline_ns),
        "camera": request.camera, "edge_fraction": float(query.edge_fraction),
        "yaw_offset_rad": float(query.yaw_offset_rad), "window": window, "top_k": int(request.top_k),
    }
    arrays = {"rows": np.asarray(query.rows, np.int16), "offsets": np.asarray(query.offsets, np.int16)}
    if query.orientation is not None:
        arrays["orientation"] = np.asarray(query.orientation, np.uint8)
    return _encode(KIND_REQUEST, header, arrays, "request")


def _camera(header: dict) -> dict[str, Any]:
    """The request's camera intrinsics, each field typed and bounded."""
    camera = json_object(header, "camera", required=False)
    if camera is None:
        return {}
    if len(camera) > 16:
        raise WireError(f"field 'camera' holds {len(camera)} fields, over 16")
    for key in ("id", "model"):
        string(camera, key, max_chars=64, required=False)
    for key in ("width", "height"):
        integer(camera, key, low=1, high=MAX_FRAME_SIDE, required=False)
    for key in ("fx", "fy"):
        number(camera, key, low=1e-6, high=1e6, required=False, where="camera")
    json_list(camera, "distortion", max_items=14, required=False)
    for key in camera:
        if key not in ("id", "model", "width", "height", "fx", "fy"):  # cx, cy, distortion, a newer field
            numbers(camera, key, max_items=14, max_abs=1e6, where="camera")
    return camera


def _window(header: dict) -> SearchWindow | None:
    window = json_object(header, "window", required=False)
    if window is None:
        return None
    x, y, yaw = _pose(window, "window")
    m_d = number(window, "m_d", low=0.0, high=MAX_COORDINATE_M, where="window")
    m_theta = number(window, "m_theta", low=0.0, high=MAX_ANGLE_RAD, where="window")
    return SearchWindow(x, y, yaw, m_d, m_theta)


def _request_fields(header: dict) -> dict[str, Any]:
    """Every header field of a request, checked: the keyword arguments of :class:`LocalizeRequest`
    but ``query``, and the query's ``edge_fraction`` and ``yaw_offset_rad``."""
    return dict(
        robot_id=_name(header, "robot_id"), map_id=_name(header, "map_id"), seq=integer(header, "seq"),
        capture_time_ns=integer(header, "capture_time_ns"),
        deadline_ns=integer(header, "deadline_ns", required=False, default=0),
        edge_fraction=number(header, "edge_fraction", low=0.0, high=1.0), camera=_camera(header),
        yaw_offset_rad=number(header, "yaw_offset_rad", low=-MAX_ANGLE_RAD, high=MAX_ANGLE_RAD, required=False,
                              default=0.0),
        window=_window(header), top_k=integer(header, "top_k", low=1, high=MAX_TOP_K, required=False, default=5))


def decode_request(data: bytes | bytearray | memoryview) -> LocalizeRequest:
    """The request in ``data``; :class:`WireError` with the reason when it breaks the protocol."""
    header, arrays = _unframe(data, KIND_REQUEST)
    fields = _request_fields(header)
    edge_fraction, yaw_offset_rad = fields.pop("edge_fraction"), fields.pop("yaw_offset_rad")
    rows, offsets = (typed_array(arrays, name, "<i2", ndim=1) for name in ("rows", "offsets"))
    if rows.shape != offsets.shape:
        raise WireError(f"arrays 'rows' and 'offsets' differ in length: {rows.shape[0]} and {offsets.shape[0]}")
    if rows.shape[0] > MAX_EDGES:
        raise WireError(f"{rows.shape[0]} edges is over the {MAX_EDGES} limit")
    if rows.size and rows.min() < 0:
        raise WireError("array 'rows' holds negative rows")
    orientation = typed_array(arrays, "orientation", "|u1", shape=rows.shape, required=False)
    if orientation is not None and orientation.size and int(orientation.max()) > ANY_ORIENTATION:
        raise WireError(f"array 'orientation' holds {int(orientation.max())}; values are 0, 1 or 2")
    return LocalizeRequest(**fields, query=EdgeQuery(rows, offsets, edge_fraction, yaw_offset_rad, orientation))


def peek_request(data: bytes | bytearray | memoryview) -> dict:
    """The request's header fields, checked, without checking or copying the arrays: what the
    scheduler routes on (the keyword arguments of :class:`LocalizeRequest` but ``query``, with the
    query's ``edge_fraction`` and ``yaw_offset_rad``; the window as a :class:`SearchWindow` or
    None), and ``edges``, the length of ``rows`` as described.

    Raises:
        WireError: the frame or header is malformed.
    """
    header, arrays = _unframe(data, KIND_REQUEST)
    rows = arrays.get("rows")
    return {**_request_fields(header), "edges": int(rows.shape[0]) if rows is not None and rows.ndim == 1 else 0}


# --- forwarding ----------------------------------------------------------------------------------
# A scheduler forwards a request's frame unchanged, with a Zenoh attachment that says when it gives
# up on the worker's answer; that and the rest of the service's time contract (admission by
# expected wait, the load every reply carries) are :mod:`fleet.service_time`'s.


# --- replies -------------------------------------------------------------------------------------


def encode_reply(reply: LocalizeReply) -> bytes:
    """The frame of ``reply`` (a reason over :data:`MAX_REASON_CHARS` is cut to fit)."""
    header = {
        "status": reply.status, "reason": reply.reason[:MAX_REASON_CHARS], "robot_id": reply.robot_id,
        "map_id": reply.map_id, "seq": int(reply.seq), "capture_time_ns": int(reply.capture_time_ns),
        "pose": None if reply.pose is None else dict(zip(("x", "y", "yaw"), map(float, reply.pose))),
        "score": None if reply.score is None else float(reply.score),
        "covariance": None if reply.covariance is None else [float(v) for v in np.ravel(reply.covariance)],
        "ambiguity": None if reply.ambiguity is None else float(reply.ambiguity),
        "p_right": None if reply.p_right is None else float(reply.p_right),
        "hypotheses": [{k: float(v) for k, v in h.items()} for h in reply.hypotheses],
        "worker_id": reply.worker_id, "timings_ms": {k: float(v) for k, v in reply.timings_ms.items()},
    }
    return _encode(KIND_REPLY, header, {}, "reply")


def _status(header: dict) -> str:
    status = string(header, "status", max_chars=64)
    if status not in STATUSES:
        raise WireError(f"unknown status {status[:40]!r}")
    return status


def peek_reply_status(data: bytes | bytearray | memoryview) -> str:
    """The reply's status without checking the rest: what the scheduler counts.

    Raises:
        WireError: the frame is malformed or the status unknown.
    """
    header, _ = _unframe(data, KIND_REPLY)
    return _status(header)


def _hypothesis(obj) -> dict[str, float]:
    x, y, yaw = _pose(obj, "hypotheses")
    hypothesis = {"x": x, "y": y, "yaw": yaw, "score": number(obj, "score", low=0.0, high=1.0, where="hypotheses")}
    p_right = number(obj, "p_right", low=0.0, high=1.0, required=False, where="hypotheses")
    if p_right is not None:
        hypothesis["p_right"] = p_right
    return hypothesis


def decode_reply(data: bytes | bytearray | memoryview) -> LocalizeReply:
    """The reply in ``data``; :class:`WireError` when it breaks the protocol."""
    header, _ = _unframe(data, KIND_REPLY)
    status = _status(header)
    pose = json_object(header, "pose", required=False)
    if pose is not None:
        pose = _pose(pose, "pose")
    hypotheses = tuple(_hypothesis(h) for h in json_list(header, "hypotheses", max_items=MAX_HYPOTHESES,
                                                         required=False) or [])
    timings = json_object(header, "timings_ms", required=False) or {}
    if len(timings) > MAX_TIMINGS:
        raise WireError(f"field 'timings_ms' holds {len(timings)} entries, over {MAX_TIMINGS}")
    worker_id = string(header, "worker_id", max_chars=MAX_WORKER_ID_CHARS, required=False)
    if worker_id is not None and not _WORKER_IDS.match(worker_id):
        raise WireError(f"field 'worker_id' must be worker names joined by '+', got {worker_id[:80]!r}")
    robot_id = string(header, "robot_id", max_chars=64, required=False, default="")
    map_id = string(header, "map_id", max_chars=64, required=False, default="")
    for name, value in (("robot_id", robot_id), ("map_id", map_id)):
        if value and not is_valid_name(value):
            raise WireError(f"field {name!r} must be empty or a valid name, got {value[:80]!r}")
    return LocalizeReply(
        status=status, reason=string(header, "reason", max_chars=MAX_REASON_CHARS, required=False, default=""),
        robot_id=robot_id, map_id=map_id, seq=integer(header, "seq", required=False, default=0),
        capture_time_ns=integer(header, "capture_time_ns", required=False, default=0),
        pose=pose, score=number(header, "score", low=0.0, high=1.0, required=False),
        covariance=symmetric_psd(header, "covariance", size=3, max_abs=MAX_COVARIANCE),
        ambiguity=number(header, "ambiguity", low=0.0, high=1e6, required=False),
        p_right=number(header, "p_right", low=0.0, high=1.0, required=False),
        hypotheses=hypotheses, worker_id=worker_id,
        timings_ms={str(k)[:64]: number(timings, k, low=-1e12, high=1e12, where="timings_ms") for k in timings},
    )


# --- robot streams (kinds 3-6): camera frames, odometry, velocity commands, poses ----------------
# The simulator (``vgm sim``) or a real robot publishes frames, odometry and its true pose; an agent
# publishes velocity commands and its fused pose (keys in fleet.net, ``robot_key``). Same framing.

KIND_CAMERA_FRAME = 3
KIND_ODOMETRY = 4
KIND_VELOCITY_COMMAND = 5
KIND_POSE = 6
FRAME_ENCODINGS = ("gray8", "jpeg")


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
    camera: int = 0  # a rig's camera index (0 for a robot's one camera)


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
    return {"robot_id": _name(header, "robot_id"), "seq": integer(header, "seq", required=False, default=0),
            "time_ns": integer(header, "time_ns")}


def encode_camera_frame(frame: CameraFrame) -> bytes:
    """The frame of a camera image (kind 3)."""
    header = {**_stamp_header(frame), "encoding": frame.encoding, "width": int(frame.width),
              "height": int(frame.height), **({"camera": int(frame.camera)} if frame.camera else {})}
    return _encode(KIND_CAMERA_FRAME, header, {"image": np.asarray(frame.data, np.uint8)}, "camera frame")


def decode_camera_frame(data: bytes | bytearray | memoryview) -> CameraFrame:
    """The camera image in ``data``; :class:`WireError` when it breaks the protocol."""
    header, arrays = _unframe(data, KIND_CAMERA_FRAME)
    encoding = string(header, "encoding", max_chars=16)
    if encoding not in FRAME_ENCODINGS:
        raise WireError(f"field 'encoding' must be one of {', '.join(FRAME_ENCODINGS)}, got {encoding[:40]!r}")
    width = integer(header, "width", low=1, high=MAX_FRAME_SIDE)
    height = integer(header, "height", low=1, high=MAX_FRAME_SIDE)
    image = typed_array(arrays, "image", "|u1")
    if encoding == "gray8" and image.shape != (height, width):
        raise WireError(f"a gray8 image must have shape ({height}, {width}), got {image.shape}")
    if encoding == "jpeg" and (image.ndim != 1 or image.size < 4 or bytes(image[:2]) != b"\xff\xd8"):
        raise WireError("a jpeg image must be the 1-D bytes of a JPEG file (starting FF D8)")
    camera = integer(header, "camera", high=MAX_RIG_CAMERAS - 1, required=False, default=0)
    return CameraFrame(**_stamp_fields(header), width=width, height=height, encoding=encoding, data=image,
                       camera=camera)


def _twist(header: dict) -> tuple[float, float, float]:
    twist = json_object(header, "twist")
    speed = dict(low=-MAX_SPEED_M_S, high=MAX_SPEED_M_S, where="twist")
    return (number(twist, "vx", **speed), number(twist, "vy", **speed),
            number(twist, "omega", low=-MAX_TURN_RAD_S, high=MAX_TURN_RAD_S, where="twist"))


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
    source = string(header, "source", max_chars=16)
    if source not in ("truth", "fused"):
        raise WireError(f"field 'source' must be 'truth' or 'fused', got {source[:40]!r}")
    return PoseStamped(**_stamp_fields(header), pose=_pose(json_object(header, "pose"), "pose"), source=source,
                       covariance=symmetric_psd(header, "covariance", size=3, max_abs=MAX_COVARIANCE))
