"""The ``ros2`` family of ``vgm fuzz``: hostile ROS 2 messages (CDR, as any node on the domain may
publish them), in process.

Each message is read twice, as the product reads it: by :mod:`fleet.ros2`'s decoders alone
(``deserialize`` and the reader of its type: ``odometry_of``, ``image_of``, ``camera_of``,
``pose_of``; their error is ``ValueError``), then published on an in-process Zenoh session to a
:class:`robot_agent.Ros2Source` (``vgm agent --source ros2``) whose events a fresh agent takes in
:func:`robot_agent.run_live`'s loop (``_fuzz_agent``), which publishes the fused pose and
``map -> odom`` back. The mutations: CompressedImage bombs (a tiny JPEG or PNG whose header says
32768 x 32767, a PNG of zeros, a format that lies), CameraInfo of absurd sizes and intrinsics
(followed by a valid image, which is resized to it), Odometry with twist 1e300 or pose 1e308,
stamps far ahead, pose hints of x = 1e300 or on the global ``/initialpose``, truncated CDR,
sequence and string lengths of 2**32 - 1 with a few bytes left, random bytes; and valid messages
of each type, which must reach the agent.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import numpy as np

from fleet import net, ros2

from ._fuzz_agent import LEAD_NS, Robot, reference_camera, watched
from ._fuzz_bounds import FAR_OFFSETS_NS, ROS_MAX_TIME_NS
from ._fuzz_images import DECLARED_SIZES, declaring, jpeg, pattern, png, png_bomb
from ._fuzz_json import pick
from ._fuzz_measure import Case, Family

ROBOT = "fuzz-robot"
NAMESPACE = "/fuzz_robot"
# What each of Ros2Link's topics carries (rmw_zenoh puts the type in the key).
TYPES = {"odom": "nav_msgs/msg/Odometry", "image": "sensor_msgs/msg/Image",
         "compressed": "sensor_msgs/msg/CompressedImage", "camera_info": "sensor_msgs/msg/CameraInfo",
         "initial_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}
GLOBAL_INITIAL_POSE = "/initialpose"
# fleet.ros2's reader of each topic's message.
READERS = {"odom": ros2.odometry_of, "image": ros2.image_of, "compressed": ros2.image_of,
           "camera_info": ros2.camera_of, "initial_pose": ros2.pose_of}
MUTATIONS = ("compressed_jpeg_bomb", "compressed_png_bomb", "compressed_format_lies", "compressed_size_disagrees",
             "image_absurd_size", "camera_info_absurd", "odometry_absurd", "odometry_far_stamp",
             "initial_pose_absurd", "initial_pose_global", "truncated_cdr", "sequence_length_bomb", "random_cdr",
             "valid_odometry", "valid_image", "valid_compressed", "valid_camera_info", "valid_initial_pose")
HUGE_LENGTHS = (0xFFFFFFFF, 0x7FFFFFFF, 0x10000000)
PNG_BOMB_SIDE = 16384  # 268 MB of gray pixels from 261 KB


@dataclass
class Context:
    robot: Robot
    session: object
    publishers: dict  # topic what (and "global_initial_pose") -> a Zenoh publisher on its rmw_zenoh key
    camera: object
    bomb: bytes = b""

    def png_bomb(self) -> bytes:
        if not self.bomb:
            self.bomb = png_bomb(PNG_BOMB_SIDE)
        return self.bomb


def _key(topic: str, what: str) -> str:
    return ros2.topic_key(ros2.qualify(NAMESPACE, topic), TYPES[what])


def _open(options: dict) -> Context:
    from fleet.config import load_config
    from fleet.mapdb import open_map
    from robot_agent import Ros2Source

    db = open_map(options["map_dir"])
    camera = reference_camera(db)
    session = net.open_session()
    source = watched(Ros2Source)(session, ROBOT, namespace=NAMESPACE)
    publishers = {what: session.declare_publisher(_key(topic, what)) for what, topic in source.link.topics.items()}
    publishers["global_initial_pose"] = session.declare_publisher(_key(GLOBAL_INITIAL_POSE, "initial_pose"))
    context = Context(Robot(load_config(options.get("config")), db, source, camera), session, publishers, camera)
    _reset(context)
    return context


def _reset(context: Context) -> None:
    """The robot's calibration back to the map's camera (a hostile CameraInfo may have changed it)."""
    context.publishers["camera_info"].put(_camera_info(context))
    context.robot.source.poll()


def _close(context: Context) -> None:
    context.robot.source.close()
    for publisher in context.publishers.values():
        publisher.undeclare()
    context.session.close()


# --- messages ------------------------------------------------------------------------------------


def _now() -> int:
    return time.time_ns() + LEAD_NS


def _cdr(message) -> bytes:
    return ros2.serialize(message, message.__msgtype__)


def _camera_info(context: Context, **change) -> bytes:
    c = context.camera
    message = ros2.camera_info(_now(), "camera", c.width, c.height, c.matrix, c.distortion)
    for name, value in change.items():
        setattr(message, name, value)
    return _cdr(message)


def _image(context: Context, rng) -> bytes:
    return _cdr(ros2.image_mono8(_now(), "camera", pattern(context.camera.height, context.camera.width, rng)))


def _compressed(data: bytes, image_format: str = "jpeg") -> bytes:
    message = ros2.compressed_image(_now(), "camera", b"\xff\xd8")
    message.data, message.format = np.frombuffer(data, np.uint8).copy(), image_format
    return _cdr(message)


def _odometry(**change) -> bytes:
    message = ros2.odometry(_now(), x=1.0, y=2.0, yaw=0.3, vx=0.2, vy=0.0, omega=0.1)
    twist, pose = message.twist.twist, message.pose.pose
    for name, value in change.items():
        if name in ("vx", "vy", "omega"):
            setattr(twist.angular if name == "omega" else twist.linear, {"vx": "x", "vy": "y"}.get(name, "z"), value)
        elif name == "quaternion":
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = value
        else:
            setattr(pose.position, name, value)
    return _cdr(message)


def _hint(time_ns: int | None = None, *, x: float = 1.0, covariance=None) -> bytes:
    message = ros2.pose_with_covariance(_now() if time_ns is None else time_ns, x=1.0, y=2.0, yaw=0.3,
                                        covariance_xy_yaw=np.diag([0.25, 0.25, 0.07]))
    message.pose.pose.position.x = x
    if covariance is not None:
        message.pose.covariance = np.asarray(covariance, np.float64)
    return _cdr(message)


def _with_length(data: bytes, needle: bytes, length: int, new_length: int) -> bytes:
    """``data`` with the CDR length ``length`` of the sequence or string whose bytes start with
    ``needle`` (4 or 8 bytes before them: doubles are aligned to 8) set to ``new_length``."""
    start = data.index(needle)
    for back in (4, 8):
        if data[start - back:start - back + 4] == struct.pack("<I", length):
            return data[:start - back] + struct.pack("<I", new_length) + data[start - back + 4:]
    raise ValueError("no length before these bytes")


# --- the mutations -------------------------------------------------------------------------------


def _messages(kind: str, context: Context, rng) -> tuple[list[tuple[str, bytes]], str, bool | None]:
    """The messages of a case of ``kind`` (in order, each ``(topic, CDR)``), what it is, whether the
    contract refuses it."""
    camera = context.camera
    image = pattern(camera.height, camera.width, rng)
    if kind == "compressed_jpeg_bomb":
        width, height = pick(rng, DECLARED_SIZES)
        return [("compressed", _compressed(declaring(jpeg(image), width, height)))], \
            f"a {len(jpeg(image))}-byte jpeg whose header says {width} x {height}", True
    if kind == "compressed_png_bomb":
        image_format = pick(rng, ("png", "jpeg", ""))
        if rng.random() < 0.5:
            return [("compressed", _compressed(context.png_bomb(), image_format))], \
                f"a real PNG of {PNG_BOMB_SIDE} x {PNG_BOMB_SIDE} zeros, format {image_format!r}", True
        width, height = pick(rng, DECLARED_SIZES)
        return [("compressed", _compressed(declaring(png(image), width, height), image_format))], \
            f"a png whose header says {width} x {height}, format {image_format!r}", True
    if kind == "compressed_format_lies":
        image_format, data = pick(rng, (("png", jpeg(image)), ("jpeg", png(image)), ("rgb8", jpeg(image)),
                                        ("x" * 5000, jpeg(image))))
        return [("compressed", _compressed(data, image_format))], f"format {image_format[:20]!r}, another file", True
    if kind == "compressed_size_disagrees":
        scale = pick(rng, (2, 8))
        if rng.random() < 0.5:  # the same view, larger: resized to the calibration
            big = pattern(camera.height * scale, camera.width * scale, rng)
            return [("compressed", _compressed(jpeg(big)))], \
                f"a {camera.width * scale} x {camera.height * scale} jpeg of a {camera.width} x {camera.height} " \
                "camera", None
        return [("compressed", _compressed(jpeg(image[:, : camera.width // scale])))], \
            f"a {camera.width // scale} x {camera.height} jpeg: another aspect ratio", True
    if kind == "image_absurd_size":
        message = ros2.image_mono8(_now(), "camera", image)
        field, value = pick(rng, (("height", 2**31 - 1), ("width", 2**31 - 1), ("step", 2**32 - 1), ("step", 1),
                                  ("encoding", "mono16"), ("height", 0)))
        setattr(message, field, value)
        return [("image", _cdr(message))], f"an Image of {field} {value!r}", True
    if kind == "camera_info_absurd":
        k = camera.matrix.ravel().copy()
        change = pick(rng, ({"width": 40000, "height": 30000}, {"width": 2**31 - 1, "height": 1},
                            {"width": 8192, "height": 8192}, {"k": _k(k, 0, 1e-300)}, {"k": _k(k, 0, 1e300)},
                            {"k": _k(k, 2, 1e300)}, {"k": np.zeros(9)}, {"d": np.full(5, 1e300)},
                            {"d": np.array([-2e3, 0, 0, 0, 0])}))  # past any lens's (1e-300 is none: taken)
        shown = ", ".join(f"{n}={v if np.ndim(v) == 0 else np.asarray(v)[np.flatnonzero(np.asarray(v))[:1]]}"
                          for n, v in change.items())
        return [("camera_info", _camera_info(context, **change)), ("image", _image(context, rng))], \
            f"a CameraInfo with {shown}, then a valid image", True
    if kind == "odometry_absurd":
        change = pick(rng, ({"vx": 1e300}, {"omega": -1e300}, {"vy": 1.7976931348623157e308}, {"x": 1e308},
                            {"y": -1e308}, {"quaternion": (0.0, 0.0, 0.0, 0.0)},
                            {"quaternion": (0.0, 0.0, 1e300, 1.0)}))
        return [("odom", _odometry(**change))], f"an Odometry with {change}", True
    if kind == "odometry_far_stamp":
        stamp = min(time.time_ns() + pick(rng, FAR_OFFSETS_NS), ROS_MAX_TIME_NS)
        message = ros2.odometry(stamp, x=1.0, y=2.0, yaw=0.3, vx=0.2, vy=0.0, omega=0.1)
        return [("odom", _cdr(message))], f"an Odometry stamped {(stamp - time.time_ns()) / 3.6e12:+.3g} h ahead", True
    if kind == "initial_pose_absurd":
        x, covariance = pick(rng, ((1e300, None), (-1e308, None), (1.0, np.full(36, 1e300)),
                                   (1.0, -np.eye(6).ravel()), (1.0, np.arange(36, dtype=float))))
        shown = f"x={x:g}" + ("" if covariance is None else f", covariance {covariance[:2]}...")
        return [("initial_pose", _hint(x=x, covariance=covariance))], f"a pose hint with {shown}", True
    if kind == "initial_pose_global":
        return [("global_initial_pose", _hint())], "a valid hint on the global /initialpose", True
    if kind == "truncated_cdr":
        what, data = _valid(pick(rng, ("odom", "image", "compressed", "camera_info", "initial_pose")), context, rng)
        cut = int(rng.integers(0, len(data)))
        return [(what, data[:cut])], f"a {TYPES[what].rsplit('/', 1)[1]} cut at {cut} of {len(data)} bytes", True
    if kind == "sequence_length_bomb":
        length = pick(rng, HUGE_LENGTHS)
        choice = pick(rng, ("data", "frame_id", "distortion"))
        if choice == "data":
            data = jpeg(image)
            cdr = _with_length(_compressed(data), data[:16], len(data), length)[: -len(data) + 64]
            return [("compressed", cdr)], f"a CompressedImage whose data says {length} bytes, 64 follow", True
        if choice == "frame_id":
            cdr = _image(context, rng)
            return [("image", cdr[:12] + struct.pack("<I", length) + cdr[16:80])], \
                f"an Image whose frame_id says {length} characters, 64 bytes follow", True
        marker = np.array([0.0123, -0.0045, 0.0006, 0.0007, 0.0008])
        cdr = _camera_info(context, d=marker)
        return [("camera_info", _with_length(cdr, marker.tobytes()[:8], 5, length))], \
            f"a CameraInfo whose distortion says {length} doubles, 5 follow", True
    if kind == "random_cdr":
        what = pick(rng, list(TYPES))
        return [(what, b"\x00\x01\x00\x00" + rng.bytes(int(rng.integers(0, 512))))], \
            f"random bytes as a {TYPES[what].rsplit('/', 1)[1]}", True
    what = {"valid_odometry": "odom", "valid_image": "image", "valid_compressed": "compressed",
            "valid_camera_info": "camera_info", "valid_initial_pose": "initial_pose"}[kind]
    messages = [_valid(what, context, rng)]
    if what == "camera_info":  # a calibration alone reaches no one: a frame makes it the agent's
        messages.append(_valid("image", context, rng))
    return messages, f"a valid {TYPES[what].rsplit('/', 1)[1]}", False


def _k(k: np.ndarray, index: int, value: float) -> np.ndarray:
    out = k.copy()
    out[index] = value
    return out


def _valid(what: str, context: Context, rng) -> tuple[str, bytes]:
    if what == "odom":
        return what, _odometry()
    if what == "image":
        return what, _image(context, rng)
    if what == "compressed":
        return what, _compressed(jpeg(pattern(context.camera.height, context.camera.width, rng)))
    if what == "camera_info":
        return what, _camera_info(context)
    return what, _hint()


def _make(kind: str, rng: np.random.Generator, context: Context) -> Case:
    messages, what, refused = _messages(kind, context, rng)
    return Case(kind, what, messages, refused, sum(len(data) for _, data in messages))


def _feed(case: Case, context: Context) -> str | None:
    """Each message through fleet.ros2's decoder of its type (its refusal a ValueError), then all of
    them through the robot's source and agent, whose verdict is the case's."""
    for what, data in case.data:
        topic = "initial_pose" if what == "global_initial_pose" else what
        try:
            READERS[topic](ros2.deserialize(data, TYPES[topic]))
        except ValueError:
            pass  # refused by the decoder: the source must refuse it too (the verdict below)

    def publish() -> None:
        for what, data in case.data:
            context.publishers[what].put(data)

    return context.robot.drive(publish)


FAMILIES = {"ros2": Family("ros2", MUTATIONS, _open, _make, _feed, lambda context: (), reset=_reset, close=_close)}
