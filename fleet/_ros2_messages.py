"""ROS 2 messages without ROS 2: the Jazzy types through rosbags, CDR, and the few messages we use.

:mod:`fleet.ros2` re-exports the API (the builders, readers and CDR); see its docstring for the conventions.
"""

from __future__ import annotations

import math
import re
import struct
from functools import lru_cache

import numpy as np

from fleet._checked import WireError, in_range, psd_matrix
from fleet.images import MAX_IMAGE_PIXELS, ImageError, camera_refusal, decode_image
from fleet.wire import MAX_COORDINATE_M, MAX_COVARIANCE, MAX_FRAME_SIDE, MAX_SPEED_M_S, MAX_TURN_RAD_S

# Jazzy's definitions: a robot on another distribution has other type hashes (REP-2011), and
# rmw_zenoh puts the hash in every key, so the distribution is part of the protocol.
ROS_DISTRO = "jazzy"

# The types the robot agent speaks; MESSAGE_TYPES maps each to its RIHS01 type hash.
USED_TYPES = (
    "nav_msgs/msg/Odometry",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/CameraInfo",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "tf2_msgs/msg/TFMessage",
    "nav_msgs/msg/OccupancyGrid",
    "rosgraph_msgs/msg/Clock",
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/PoseArray",
    "lifecycle_msgs/msg/TransitionEvent",
)

# The services the agent serves (a Nav2 localizer's: lifecycle, parameters, AMCL's own), each as its
# request and its response definition (Jazzy's .srv files; constants left out: REP-2011 hashes fields
# only). rosbags' store holds messages alone, so each is added to it as REP-2011 describes a service:
# ``<srv>_Request``, ``<srv>_Response``, ``<srv>_Event`` and ``<srv>`` itself with the fields
# ``request_message``, ``response_message`` and ``event_message``, whose RIHS01 is the service's hash.
SERVICE_DEFINITIONS: dict[str, tuple[str, str]] = {
    "lifecycle_msgs/srv/GetState": ("", "lifecycle_msgs/State current_state"),
    "lifecycle_msgs/srv/ChangeState": ("lifecycle_msgs/Transition transition", "bool success"),
    "lifecycle_msgs/srv/GetAvailableStates": ("", "lifecycle_msgs/State[] available_states"),
    "lifecycle_msgs/srv/GetAvailableTransitions": ("", "lifecycle_msgs/TransitionDescription[] available_transitions"),
    "rcl_interfaces/srv/ListParameters": ("string[] prefixes\nuint64 depth",
                                          "rcl_interfaces/ListParametersResult result"),
    "rcl_interfaces/srv/GetParameters": ("string[] names", "rcl_interfaces/ParameterValue[] values"),
    "rcl_interfaces/srv/SetParameters": ("rcl_interfaces/Parameter[] parameters",
                                         "rcl_interfaces/SetParametersResult[] results"),
    "rcl_interfaces/srv/SetParametersAtomically": ("rcl_interfaces/Parameter[] parameters",
                                                   "rcl_interfaces/SetParametersResult result"),
    "rcl_interfaces/srv/DescribeParameters": ("string[] names", "rcl_interfaces/ParameterDescriptor[] descriptors"),
    "rcl_interfaces/srv/GetParameterTypes": ("string[] names", "uint8[] types"),
    "std_srvs/srv/Empty": ("", ""),
}

MAX_TIME_NS = (2**31 - 1) * 10**9  # builtin_interfaces/msg/Time holds int32 seconds
IMAGE_ENCODINGS = {"mono8": 1, "bgr8": 3, "rgb8": 3}  # the raw encodings image_of reads: channels
MSG_SEPARATOR = "=" * 80


@lru_cache(maxsize=1)
def typestore():
    """rosbags' type store of ROS 2 Jazzy (built once: about 0.2 s)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    _char_as_uint8(store)
    for name, (request, response) in SERVICE_DEFINITIONS.items():
        store.register(_service_types(name, request, response))
    return store


def _char_as_uint8(store) -> None:
    """A ``.msg`` file's ``char`` is ``uint8`` to rosidl (its IDL has no other), so type descriptions
    and their hashes say uint8; rosbags keeps ``char`` (its own type id), which gave every service a
    wrong hash through ``service_msgs/ServiceEventInfo``'s ``char[16] client_gid``. Same bytes on the wire."""
    from rosbags.typesys.base import Nodetype

    def field(kind_rest):
        kind, rest = kind_rest
        if kind == Nodetype.BASE and rest[0] == "char":
            return kind, ("uint8", rest[1])
        if kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            return kind, (field(rest[0]), rest[1])
        return kind_rest

    for name, (constants, fields) in list(store.fielddefs.items()):
        store.fielddefs[name] = (constants, [(n, field(d)) for n, d in fields])


def _service_types(name: str, request: str, response: str) -> dict:
    """rosbags field definitions of service ``name`` (REP-2011's four types, see
    :data:`SERVICE_DEFINITIONS`). rosbags' parser files every type under ``msg``
    (``pkg/srv/msg/X``): the names are put back where ROS 2 has them (``pkg/srv/X``)."""
    from rosbags.typesys import get_types_from_msg
    from rosbags.typesys.base import Nodetype

    def renamed(text: str) -> str:
        return text.replace("/srv/msg/", "/srv/")

    def field(kind_rest):
        kind, rest = kind_rest
        if kind == Nodetype.NAME:
            return kind, renamed(rest)
        if kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            return kind, (field(rest[0]), rest[1])
        return kind_rest

    texts = {f"{name}_Request": request, f"{name}_Response": response,
             f"{name}_Event": (f"service_msgs/ServiceEventInfo info\n{name}_Request[<=1] request\n"
                               f"{name}_Response[<=1] response"),
             name: f"{name}_Request request_message\n{name}_Response response_message\n{name}_Event event_message"}
    types = {}
    for type_name, text in texts.items():
        types.update(get_types_from_msg(text + "\n", type_name))
    return {renamed(type_name): (constants, [(n, field(d)) for n, d in fields])
            for type_name, (constants, fields) in types.items()}


def _known(type_name: str) -> str:
    if not isinstance(type_name, str) or type_name not in typestore().fielddefs:
        raise ValueError(f"unknown ROS 2 message or service type {type_name!r} (not in ROS 2 {ROS_DISTRO}); "
                         f"the agent uses {', '.join(USED_TYPES)} and the services {', '.join(SERVICE_DEFINITIONS)}")
    return type_name


@lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of a Jazzy message or service type (REP-2011: SHA-256 of its type description)."""
    return typestore().hash_rihs01(_known(type_name))


MESSAGE_TYPES: dict[str, str] = {name: type_hash(name) for name in USED_TYPES}
SERVICE_TYPES: dict[str, str] = {name: type_hash(name) for name in SERVICE_DEFINITIONS}


def dds_type_name(type_name: str) -> str:
    """The type name rmw_zenoh puts in keys: ``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_``."""
    package, kind, name = _known(type_name).split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """:func:`dds_type_name` inverted; ValueError when ``dds_name`` is not of that form."""
    parts = str(dds_name).split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or not all(parts):
        raise ValueError(f"not a ROS 2 DDS type name (pkg::msg::dds_::Type_): {str(dds_name)[:80]!r}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def message_definition(type_name: str) -> str:
    """The ``ros2msg`` text of a type as rosbag2's MCAP storage writes it: the type's own definition,
    then each type it uses after a line of 80 ``=`` and ``MSG: pkg/msg/Type`` (the rosbag2 doc
    "Message Definition Encoding")."""
    dependencies: dict[str, tuple[str, str]] = {}
    text, _ = typestore().gendefhash(_known(type_name), dependencies, ros_version=2)
    parts = [text] + [f"{MSG_SEPARATOR}\nMSG: {name}\n{definition}" for name, (definition, _) in dependencies.items()]
    return "".join(parts)


def serialize(message, type_name: str) -> bytes:
    """CDR of ``message``: little-endian with its 4-byte encapsulation header, as rmw_zenoh sends it."""
    _known(type_name)
    if getattr(message, "__msgtype__", None) != type_name:
        raise ValueError(f"a {getattr(message, '__msgtype__', type(message).__name__)} is not a {type_name}")
    from rosbags.serde import SerdeError

    try:
        return bytes(typestore().serialize_cdr(message, type_name, little_endian=True))
    # A field of the wrong type, length or range (a list of 35 covariances, seconds past int32).
    except (SerdeError, AttributeError, TypeError, ValueError, OverflowError, IndexError, struct.error) as error:
        raise ValueError(f"cannot serialize this {type_name}: {error}") from None


def _is_empty(type_name: str) -> bool:
    """A type without fields but the one that rosidl gives every empty structure."""
    return [name for name, _ in typestore().fielddefs[type_name][1]] in ([], ["structure_needs_at_least_one_member"])


def deserialize(data: bytes | bytearray | memoryview, type_name: str):
    """The ``type_name`` message in the CDR bytes ``data``; ValueError when they are not one."""
    _known(type_name)
    data = bytes(data)
    if len(data) == 4 and _is_empty(type_name):  # an empty request (std_srvs/Empty) sent as its header alone
        return new_message(type_name)
    try:
        return typestore().deserialize_cdr(data, type_name)
    # rosbags' generated readers raise SerdeError for most bad input but can raise others (an index
    # past the end, a bad enum); any of them means the bytes are not this message.
    except Exception as error:  # noqa: BLE001
        raise ValueError(f"malformed {type_name} CDR ({len(data)} bytes): {error}") from None


# --- building messages -------------------------------------------------------------------------------


def new_message(type_name: str, **fields):
    """A ``type_name`` message (or service request or response: ``pkg/srv/Name_Request``) of ``fields``,
    rosbags' class; each field left out is ROS 2's default (zero, false, empty, nested defaults)."""
    store = typestore()
    for name, desc in store.fielddefs[_known(type_name)][1]:
        if name not in fields:
            fields[name] = _default(desc)
    return store.types[type_name](**fields)


_NUMPY_TYPES = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "float32": np.float32, "float64": np.float64,
                **{f"{s}int{b}": getattr(np, f"{s}int{b}") for s in ("", "u") for b in (8, 16, 32, 64)}}


def _default(desc):
    """ROS 2's default of a field of rosbags' description ``desc``."""
    from rosbags.typesys.base import Nodetype

    kind, rest = desc
    if kind == Nodetype.NAME:
        return new_message(rest)
    if kind == Nodetype.BASE:
        return "" if rest[0] == "string" else False if rest[0] == "bool" else 0.0 if "float" in rest[0] else 0
    (inner_kind, inner), length = rest
    count = length if kind == Nodetype.ARRAY else 0
    if inner_kind == Nodetype.BASE and inner[0] in _NUMPY_TYPES:
        return np.zeros(count, _NUMPY_TYPES[inner[0]])
    return [_default((inner_kind, inner)) for _ in range(count)]


_new = new_message


def _finite(*values: float, what: str) -> list[float]:
    numbers = [float(v) for v in values]
    if not all(map(math.isfinite, numbers)):
        raise ValueError(f"{what} must be finite, got {numbers}")
    return numbers


def stamp(time_ns: int):
    """A ``builtin_interfaces/msg/Time`` of Unix time ``time_ns``."""
    time_ns = int(time_ns)
    if not 0 <= time_ns <= MAX_TIME_NS:
        raise ValueError(f"a ROS 2 time is 0 .. {MAX_TIME_NS} ns, got {time_ns}")
    return _new("builtin_interfaces/msg/Time", sec=time_ns // 10**9, nanosec=time_ns % 10**9)


def _header(time_ns: int, frame_id: str):
    if not isinstance(frame_id, str):
        raise ValueError(f"a frame id is a string, got {frame_id!r}")
    return _new("std_msgs/msg/Header", stamp=stamp(time_ns), frame_id=frame_id)


def _quaternion(yaw: float):
    return _new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x: float, y: float, yaw: float):
    x, y, yaw = _finite(x, y, yaw, what="a pose")
    return _new("geometry_msgs/msg/Pose", position=_new("geometry_msgs/msg/Point", x=x, y=y, z=0.0),
                orientation=_quaternion(yaw))


def _vector3(x: float, y: float, z: float):
    return _new("geometry_msgs/msg/Vector3", x=x, y=y, z=z)


def twist(*, vx: float = 0.0, vy: float = 0.0, omega: float = 0.0):
    """A ``geometry_msgs/msg/Twist`` of a planar body velocity (``cmd_vel``: m/s, m/s, rad/s)."""
    vx, vy, omega = _finite(vx, vy, omega, what="a twist")
    return _new("geometry_msgs/msg/Twist", linear=_vector3(vx, vy, 0.0), angular=_vector3(0.0, 0.0, omega))


def odometry(time_ns: int, *, frame_id: str = "odom", child_frame_id: str = "base_link", x: float, y: float,
             yaw: float, vx: float, vy: float, omega: float):
    """A ``nav_msgs/msg/Odometry``: the pose in ``frame_id``, the twist in ``child_frame_id`` (the body);
    both covariances zero (unknown)."""
    return _new("nav_msgs/msg/Odometry", header=_header(time_ns, frame_id), child_frame_id=child_frame_id,
                pose=_new("geometry_msgs/msg/PoseWithCovariance", pose=_pose(x, y, yaw),
                          covariance=np.zeros(36)),
                twist=_new("geometry_msgs/msg/TwistWithCovariance", twist=twist(vx=vx, vy=vy, omega=omega),
                           covariance=np.zeros(36)))


def image_mono8(time_ns: int, frame_id: str, array: np.ndarray):
    """A ``sensor_msgs/msg/Image`` of an (H, W) uint8 gray image."""
    array = np.asarray(array)
    if array.ndim != 2 or array.dtype != np.uint8 or array.size == 0:
        raise ValueError(f"a mono8 image is a non-empty (H, W) uint8 array, got {array.dtype} {array.shape}")
    height, width = array.shape
    return _new("sensor_msgs/msg/Image", header=_header(time_ns, frame_id), height=height, width=width,
                encoding="mono8", is_bigendian=0, step=width, data=np.ascontiguousarray(array).ravel())


def compressed_image(time_ns: int, frame_id: str, jpeg_bytes: bytes):
    """A ``sensor_msgs/msg/CompressedImage`` holding a JPEG file."""
    data = bytes(jpeg_bytes)
    if data[:2] != b"\xff\xd8":
        raise ValueError("a compressed image here is the bytes of a JPEG file (starting FF D8)")
    return _new("sensor_msgs/msg/CompressedImage", header=_header(time_ns, frame_id), format="jpeg",
                data=np.frombuffer(data, np.uint8).copy())


def camera_info(time_ns: int, frame_id: str, width: int, height: int, matrix: np.ndarray, distortion: np.ndarray):
    """A ``sensor_msgs/msg/CameraInfo`` of a plumb-bob camera: ``matrix`` the 3 x 3 intrinsics K,
    ``distortion`` k1, k2, p1, p2, k3; no rectification (R = I) and P = [K | 0]."""
    matrix = np.asarray(matrix, float)
    distortion = np.asarray(distortion, float)
    if matrix.shape != (3, 3) or distortion.shape != (5,):
        raise ValueError(f"a camera needs a (3, 3) matrix and 5 distortion coefficients, got {matrix.shape} "
                         f"and {distortion.shape}")
    _finite(*matrix.ravel(), *distortion, what="camera intrinsics")
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise ValueError(f"a camera image is at least 1 x 1, got {width} x {height}")
    projection = np.hstack([matrix, np.zeros((3, 1))])
    roi = _new("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _new("sensor_msgs/msg/CameraInfo", header=_header(time_ns, frame_id), height=height, width=width,
                distortion_model="plumb_bob", d=distortion.copy(), k=matrix.ravel().copy(),
                r=np.eye(3).ravel(), p=projection.ravel(), binning_x=0, binning_y=0, roi=roi)


# The 6 x 6 covariance of ROS 2 poses is over x, y, z, roll, pitch, yaw; ours are over x, y, yaw.
_PLANAR = (0, 1, 5)


def pose_with_covariance(time_ns: int, *, frame_id: str = "map", x: float, y: float, yaw: float,
                         covariance_xy_yaw: np.ndarray):
    """A ``geometry_msgs/msg/PoseWithCovarianceStamped`` of a planar pose. The 3 x 3 covariance over
    x, y, yaw goes to rows and columns 0, 1, 5 of the row-major 6 x 6; z, roll and pitch stay 0, as
    AMCL (nav2_amcl) publishes them."""
    covariance = np.asarray(covariance_xy_yaw, float)
    if covariance.shape != (3, 3):
        raise ValueError(f"covariance_xy_yaw must be 3 x 3, got {covariance.shape}")
    _finite(*covariance.ravel(), what="a covariance")
    full = np.zeros((6, 6))
    full[np.ix_(_PLANAR, _PLANAR)] = covariance
    return _new("geometry_msgs/msg/PoseWithCovarianceStamped", header=_header(time_ns, frame_id),
                pose=_new("geometry_msgs/msg/PoseWithCovariance", pose=_pose(x, y, yaw), covariance=full.ravel()))


def pose_array(time_ns: int, *, frame_id: str = "map", poses):
    """A ``geometry_msgs/msg/PoseArray`` of planar ``(x, y, yaw)`` poses (a search's hypotheses)."""
    return _new("geometry_msgs/msg/PoseArray", header=_header(time_ns, frame_id),
                poses=[_pose(*(float(v) for v in pose)) for pose in poses])


def transform(time_ns: int, *, parent: str = "map", child: str = "odom", x: float, y: float, yaw: float):
    """A ``tf2_msgs/msg/TFMessage`` of one planar transform ``parent`` -> ``child``."""
    x, y, yaw = _finite(x, y, yaw, what="a transform")
    stamped = _new("geometry_msgs/msg/TransformStamped", header=_header(time_ns, parent), child_frame_id=child,
                   transform=_new("geometry_msgs/msg/Transform", translation=_vector3(x, y, 0.0),
                                  rotation=_quaternion(yaw)))
    return _new("tf2_msgs/msg/TFMessage", transforms=[stamped])


def clock(time_ns: int):
    """A ``rosgraph_msgs/msg/Clock`` (``/clock``: a simulator's time)."""
    return _new("rosgraph_msgs/msg/Clock", clock=stamp(time_ns))


def occupancy_grid(time_ns: int, *, frame_id: str = "map", grid: np.ndarray, resolution_m: float,
                   origin_xy: tuple[float, float]):
    """A ``nav_msgs/msg/OccupancyGrid`` of ``grid`` (rows, cols) int8 values (-1 unknown, 0 free to
    100 occupied), row 0 at the origin's y (``data`` row by row from the origin, as map_server
    fills it); ``origin_xy`` is the lower-left corner of cell (0, 0), yaw 0."""
    grid = np.asarray(grid)
    if grid.ndim != 2 or not grid.size:
        raise ValueError(f"an occupancy grid is a non-empty 2-D array, got shape {grid.shape}")
    if grid.min() < -1 or grid.max() > 100:
        raise ValueError("occupancy values are -1 (unknown) or 0-100")
    resolution_m, x0, y0 = _finite(resolution_m, *origin_xy, what="a map's resolution and origin")
    if resolution_m <= 0:
        raise ValueError(f"a map's resolution must be positive, got {resolution_m}")
    rows, cols = grid.shape
    info = _new("nav_msgs/msg/MapMetaData", map_load_time=stamp(time_ns), resolution=float(resolution_m),
                width=cols, height=rows, origin=_pose(x0, y0, 0.0))
    return _new("nav_msgs/msg/OccupancyGrid", header=_header(time_ns, frame_id), info=info,
                data=np.ascontiguousarray(grid, np.int8).ravel())


# --- reading messages --------------------------------------------------------------------------------
# What comes in from any node on the domain is bounded as the wire's messages are (fleet.wire): the
# same physical ranges, the same covariance check. Each reader raises ValueError (the shared
# checks' WireError is one) naming the field and its range.

# A tf2 frame id is a short name ("robot_7/odom"); the agent echoes the odometry's in every
# transform it publishes and names the others in its log.
MAX_FRAME_ID_CHARS = 256
# A rotation's quaternion is of unit length; one of another norm is normalized before its yaw is
# read, within these: shorter has no direction to speak of, longer is no rotation a node computed.
MIN_QUATERNION_NORM = 1e-6
MAX_QUATERNION_NORM = 1e6
# CompressedImage.format: "jpeg" or "png", or image_transport's "<encoding>; jpeg compressed <encoding>".
MAX_FORMAT_CHARS = 64
_FORMAT_TOKEN = re.compile(r"[a-z0-9]+")
_FORMAT_NAMES = {"jpeg": "jpeg", "jpg": "jpeg", "png": "png"}


def _expect(message, *type_names: str) -> str:
    got = getattr(message, "__msgtype__", None)
    if got not in type_names:
        raise ValueError(f"expected a {' or '.join(type_names)}, got {got or type(message).__name__}")
    return got


def _integer(value, label: str, low: int, high: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"field {label!r} must be an integer in {low}..{high}, got {str(value)[:40]}")
    return int(value)


def time_ns_of(time) -> int:
    """Unix ns of a ``builtin_interfaces/msg/Time``: ``sec`` in 0 .. 2**31 - 1 (the message's int32, not
    before 1970), ``nanosec`` in 0 .. 999999999."""
    sec = _integer(time.sec, "stamp.sec", 0, MAX_TIME_NS // 10**9)
    return sec * 10**9 + _integer(time.nanosec, "stamp.nanosec", 0, 10**9 - 1)


def _frame_id(value, label: str) -> str:
    if not isinstance(value, str) or len(value) > MAX_FRAME_ID_CHARS or not value.isprintable() or " " in value:
        raise ValueError(f"field {label!r} must be a frame name of at most {MAX_FRAME_ID_CHARS} printable "
                         f"characters without spaces, got {str(value)[:40]!r}")
    return value


def _stamp_of(header) -> int:
    """The header's time; its frame id checked, so that what the caller reads of it is a name."""
    _frame_id(header.frame_id, "header.frame_id")
    return time_ns_of(header.stamp)


def yaw_of_quaternion(q) -> float:
    """The rotation about z of quaternion ``q``, normalized first (a norm in
    :data:`MIN_QUATERNION_NORM` .. :data:`MAX_QUATERNION_NORM`): what a planar robot's heading is."""
    x, y, z, w = _finite(q.x, q.y, q.z, q.w, what="a quaternion")
    norm = math.hypot(x, y, z, w)  # without overflow: (1e200) ** 2 is inf
    if not MIN_QUATERNION_NORM <= norm <= MAX_QUATERNION_NORM:
        raise ValueError(f"a quaternion's norm must be in [{MIN_QUATERNION_NORM:g}, {MAX_QUATERNION_NORM:g}], got "
                         f"{norm:g}" + (" (a zero quaternion is no rotation)" if norm == 0 else ""))
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def _planar(position, orientation, label: str) -> tuple[float, float, float]:
    """``(x, y, yaw)`` of a position (a Point or Vector3) and an orientation, x and y within
    ``MAX_COORDINATE_M``; ``label`` names the position's field."""
    coordinate = dict(low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M)
    return (in_range(position.x, f"{label}.x", **coordinate), in_range(position.y, f"{label}.y", **coordinate),
            yaw_of_quaternion(orientation))


def odometry_of(message) -> tuple[int, tuple[float, float, float], tuple[float, float, float]]:
    """``(time_ns, (x, y, yaw), (vx, vy, omega))`` of a ``nav_msgs/msg/Odometry``: the pose in its
    ``header.frame_id``, the twist in its ``child_frame_id`` (the body), as nav_msgs defines them.
    Bounded as the wire's odometry: coordinates within ``MAX_COORDINATE_M``, speeds within
    ``MAX_SPEED_M_S`` and ``MAX_TURN_RAD_S``; frame ids are names."""
    _expect(message, "nav_msgs/msg/Odometry")
    time_ns = _stamp_of(message.header)
    _frame_id(message.child_frame_id, "child_frame_id")
    twist = message.twist.twist
    speed = dict(low=-MAX_SPEED_M_S, high=MAX_SPEED_M_S)
    velocity = (in_range(twist.linear.x, "twist.linear.x", **speed),
                in_range(twist.linear.y, "twist.linear.y", **speed),
                in_range(twist.angular.z, "twist.angular.z", low=-MAX_TURN_RAD_S, high=MAX_TURN_RAD_S))
    pose = message.pose.pose
    return time_ns, _planar(pose.position, pose.orientation, "pose.position"), velocity


def image_of(message, *, size: tuple[int, int] | None = None) -> np.ndarray:
    """The pixels of a ``sensor_msgs/msg/Image`` (mono8, bgr8, rgb8) or ``CompressedImage``: (H, W)
    uint8 gray, or (H, W, 3) uint8 colour in OpenCV's BGR order whatever the encoding.

    A compressed image is a JPEG or PNG whose ``format`` says which (``jpeg``, ``png``, or
    image_transport's ``bgr8; jpeg compressed bgr8``), checked by its header before it is decoded
    (:mod:`fleet.images`): ``size`` ``(width, height)`` when known (its CameraInfo's), else at most
    ``images.MAX_IMAGE_PIXELS``. A raw image too is at most that, and ``size`` when given."""
    kind = _expect(message, "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
    _frame_id(message.header.frame_id, "header.frame_id")
    if kind == "sensor_msgs/msg/CompressedImage":
        image_format = _compressed_format(message.format)
        width, height = (None, None) if size is None else size
        try:
            return decode_image(np.asarray(message.data, np.uint8), image_format=image_format, width=width,
                                height=height)
        except ImageError as error:
            raise ValueError(f"a compressed image of format {image_format!r} ({np.size(message.data)} bytes) "
                             f"does not decode: {error}") from None
    channels = IMAGE_ENCODINGS.get(str(message.encoding))
    if channels is None:
        raise ValueError(f"image encoding {str(message.encoding)[:40]!r} is not read here; "
                         f"one of {', '.join(IMAGE_ENCODINGS)}")
    width, height = _image_size(message.width, message.height, "image")
    if size is not None and (width, height) != tuple(size):
        raise ValueError(f"a {width} x {height} image, expected {size[0]} x {size[1]}")
    step = _integer(message.step, "step", width * channels, 2**32 - 1)  # at least a row; data.size checks the rest
    data = np.asarray(message.data, np.uint8)
    if data.size != height * step:
        raise ValueError(f"a {width} x {height} {message.encoding} image with step {step} cannot hold "
                         f"{data.size} bytes")
    rows = data.reshape(height, step)[:, :width * channels]  # a row may be padded past its pixels
    pixels = rows.reshape(height, width, channels) if channels == 3 else rows
    if message.encoding == "rgb8":
        pixels = pixels[:, :, ::-1]
    return np.ascontiguousarray(pixels)


def _compressed_format(text) -> str:
    """``"jpeg"`` or ``"png"``: what a CompressedImage's ``format`` names (exactly one of them)."""
    if not isinstance(text, str) or len(text) > MAX_FORMAT_CHARS:
        raise ValueError(f"a compressed image's format must be a string of at most {MAX_FORMAT_CHARS} characters")
    tokens = _FORMAT_TOKEN.findall(text.lower())
    named = {_FORMAT_NAMES[t] for t in tokens if t in _FORMAT_NAMES}
    if len(named) != 1 or "compresseddepth" in tokens:  # a depth image's PNG is behind a header of its own
        raise ValueError(f"a compressed image's format must name jpeg or png (e.g. 'jpeg', "
                         f"'bgr8; jpeg compressed bgr8'), got {text[:40]!r}")
    return named.pop()


def _image_size(width, height, what: str) -> tuple[int, int]:
    width = _integer(width, f"{what}.width", 1, MAX_FRAME_SIDE)
    height = _integer(height, f"{what}.height", 1, MAX_FRAME_SIDE)
    if width * height > MAX_IMAGE_PIXELS:
        raise ValueError(f"a {width} x {height} {what} is over {MAX_IMAGE_PIXELS} pixels")
    return width, height


def camera_of(message) -> tuple[int, int, np.ndarray, np.ndarray]:
    """``(width, height, K (3, 3), distortion (5,))`` of a ``sensor_msgs/msg/CameraInfo`` of a
    plumb-bob camera (no distortion listed counts as none), each within the bounds of a real
    camera (:func:`fleet.images.camera_refusal`: its size, K of the form ``[fx s cx; 0 fy cy; 0 0 1]``
    with a real lens's focal length and the principal point in the image, distortion bounded)."""
    _expect(message, "sensor_msgs/msg/CameraInfo")
    _frame_id(message.header.frame_id, "header.frame_id")
    distortion = np.asarray(message.d, float)
    if distortion.size == 0:
        distortion = np.zeros(5)
    if str(message.distortion_model) not in ("plumb_bob", "") or distortion.shape != (5,):
        raise ValueError(f"only plumb_bob cameras with 5 coefficients are read here, got "
                         f"{str(message.distortion_model)[:40]!r} with {distortion.size}")
    width, height = _image_size(message.width, message.height, "camera")
    matrix = np.asarray(message.k, float)
    if matrix.shape != (9,):
        raise ValueError(f"field 'k' must hold 9 numbers, got {matrix.size}")
    matrix = matrix.reshape(3, 3)
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise ValueError("the camera is not calibrated (its K has no positive focal lengths)")
    if (reason := camera_refusal(width, height, matrix, distortion)) is not None:
        raise WireError(reason)
    return width, height, matrix, distortion


def pose_of(message) -> tuple[int, tuple[float, float, float], np.ndarray]:
    """``(time_ns, (x, y, yaw), covariance_xy_yaw (3, 3))`` of a ``PoseWithCovarianceStamped``
    (e.g. RViz's ``/initialpose``): rows and columns 0, 1, 5 of its 6 x 6 covariance, which must
    be symmetric and positive semi-definite with no entry over ``MAX_COVARIANCE`` (as the wire's);
    coordinates within ``MAX_COORDINATE_M``."""
    _expect(message, "geometry_msgs/msg/PoseWithCovarianceStamped")
    time_ns = _stamp_of(message.header)
    full = np.asarray(message.pose.covariance, float)
    if full.shape != (36,):
        raise ValueError(f"field 'pose.covariance' must hold 36 numbers, got {full.size}")
    covariance = psd_matrix(full.reshape(6, 6)[np.ix_(_PLANAR, _PLANAR)].copy(), "pose.covariance",
                            max_abs=MAX_COVARIANCE)
    pose = message.pose.pose
    return time_ns, _planar(pose.position, pose.orientation, "pose.position"), covariance


MAX_GRID_CELLS = 1 << 26  # 64 M cells: a 400 m x 400 m floor at 5 cm


def occupancy_grid_of(message) -> tuple[int, str, np.ndarray, float, tuple[float, float]]:
    """``(time_ns, frame_id, grid (height, width) int8, resolution_m, origin_xy)`` of a
    ``nav_msgs/msg/OccupancyGrid`` (row 0 at the origin); its size within ``MAX_GRID_CELLS``,
    its data as long as width x height, its origin unrotated and within ``MAX_COORDINATE_M``."""
    _expect(message, "nav_msgs/msg/OccupancyGrid")
    time_ns = _stamp_of(message.header)
    frame_id = _frame_id(message.header.frame_id, "header.frame_id")
    width = _integer(message.info.width, "info.width", 1, MAX_GRID_CELLS)
    height = _integer(message.info.height, "info.height", 1, MAX_GRID_CELLS // width)
    data = np.asarray(message.data, np.int8)
    if data.shape != (width * height,):
        raise ValueError(f"field 'data' must hold width x height = {width * height} cells, got {data.size}")
    resolution = float(message.info.resolution)
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"field 'info.resolution' must be positive, got {resolution}")
    x0, y0, yaw = _planar(message.info.origin.position, message.info.origin.orientation, "info.origin.position")
    if abs(yaw) > 1e-9:
        raise ValueError(f"a rotated map origin (yaw {yaw:.3g} rad) is not supported")
    return time_ns, frame_id, data.reshape(height, width), resolution, (x0, y0)


def transform_of(message) -> list[tuple[str, str, float, float, float]]:
    """``(parent, child, x, y, yaw)`` of each transform of a ``tf2_msgs/msg/TFMessage`` (frame ids
    names, coordinates within ``MAX_COORDINATE_M``)."""
    _expect(message, "tf2_msgs/msg/TFMessage")
    out = []
    for stamped in message.transforms:
        t = stamped.transform
        x, y, yaw = _planar(t.translation, t.rotation, "transform.translation")
        out.append((_frame_id(stamped.header.frame_id, "header.frame_id"),
                    _frame_id(stamped.child_frame_id, "child_frame_id"), x, y, yaw))
    return out


def rigid_transforms_of(message) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(parent, child, translation (3,), rotation (4,) x y z w, unit)`` of each transform of a
    ``tf2_msgs/msg/TFMessage`` in 3D (``/tf_static``: a camera's mount); translations within
    ``MAX_COORDINATE_M``, rotations of a norm a quaternion may have (normalized here)."""
    _expect(message, "tf2_msgs/msg/TFMessage")
    out = []
    for stamped in message.transforms:
        t, r = stamped.transform.translation, stamped.transform.rotation
        translation = np.array(_finite(t.x, t.y, t.z, what="a translation"))
        if np.abs(translation).max() > MAX_COORDINATE_M:
            raise ValueError(f"transform.translation beyond {MAX_COORDINATE_M:g} m")
        rotation = np.array(_finite(r.x, r.y, r.z, r.w, what="a rotation"))
        norm = float(np.linalg.norm(rotation))
        if not MIN_QUATERNION_NORM <= norm <= MAX_QUATERNION_NORM:
            raise ValueError(f"transform.rotation is not a rotation (norm {norm:.3g})")
        out.append((_frame_id(stamped.header.frame_id, "header.frame_id"),
                    _frame_id(stamped.child_frame_id, "child_frame_id"), translation, rotation / norm))
    return out


# What rosbag2 (Jazzy, metadata version 9) records as a topic's offered_qos_profiles: one publisher,
# reliable, volatile, keep last 10, infinite durations (rmw's RMW_DURATION_INFINITE as sec, nsec).
_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"
OFFERED_QOS_YAML = ("- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: volatile\n"
                    f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: automatic\n"
                    f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false")
