"""The ``streams`` family of ``vgm fuzz``: hostile robot streams (wire kinds 3-6), in process.

Camera frames and odometry go where ``vgm agent --source zenoh`` reads them: published on an
in-process Zenoh session to a :class:`robot_agent.ZenohSource`, whose events a fresh agent takes
in :func:`robot_agent.run_live`'s loop (``_fuzz_agent``). Frames: JPEG bombs (a tiny JPEG whose
frame header says 32768 x 32767, a PNG of zeros that inflates to 268 MB), sizes that disagree
(the message's, the header's, the pixels', the calibration's), broken files; every frame and
odometry message also through the four families of bounded work (``_fuzz_bounds``: quadratic
header, a shape past int64, absurd magnitudes, far stamps). Velocity commands (what ``vgm sim``'s
world reads of every robot) and poses go through their decoders alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from fleet import net, wire

from ._fuzz_agent import LEAD_NS, Robot, reference_camera, watched
from ._fuzz_bounds import BOUNDED, BOUNDED_MUTATIONS
from ._fuzz_images import DECLARED_SIZES, PNG_BOMB_SIDES, declaring, jpeg, pattern, png, png_bomb
from ._fuzz_json import join_frame, pick, split_frame
from ._fuzz_measure import Case, Family

ROBOT = "fuzz-robot"
FRAME_MUTATIONS = ("jpeg_bomb", "png_bomb", "jpeg_size_disagrees", "not_a_jpeg", "jpeg_garbage", "jpeg_truncated",
                   "gray8_shape", "valid_gray8", "valid_jpeg")
# Each family of bounded work on each stream: frame_quadratic_header, odometry_far_stamps, ...
STREAMS = ("frame", "odometry", "command", "pose")
BOUNDED_STREAM_MUTATIONS = tuple(f"{stream}_{kind}" for stream in STREAMS for kind in BOUNDED_MUTATIONS)
MUTATIONS = FRAME_MUTATIONS + BOUNDED_STREAM_MUTATIONS + ("valid_odometry", "valid_command", "valid_pose")


@dataclass
class Context:
    robot: Robot
    session: object
    publishers: dict
    camera: object
    bombs: dict = field(default_factory=dict)  # side -> a PNG bomb, made once

    def png_bomb(self, side: int) -> bytes:
        if side not in self.bombs:
            self.bombs[side] = png_bomb(side)
        return self.bombs[side]


def _open(options: dict) -> Context:
    from fleet.config import load_config
    from fleet.mapdb import open_map
    from robot_agent import ZenohSource

    db = open_map(options["map_dir"])
    camera = reference_camera(db)
    session = net.open_session()
    fleet = f"fuzz-streams-{time.monotonic_ns()}"
    source = watched(ZenohSource)(session, fleet, ROBOT, camera)
    publishers = {what: session.declare_publisher(net.robot_key(fleet, ROBOT, what)) for what in ("camera", "odom")}
    return Context(Robot(load_config(options.get("config")), db, source, camera), session, publishers, camera)


def _close(context: Context) -> None:
    context.robot.source.close()
    for publisher in context.publishers.values():
        publisher.undeclare()
    context.session.close()


# --- valid messages ------------------------------------------------------------------------------


def _frame(context: Context, rng, encoding: str = "gray8", data: bytes | np.ndarray | None = None,
           size: tuple[int, int] | None = None) -> bytes:
    width, height = size or (context.camera.width, context.camera.height)
    if data is None:
        image = pattern(context.camera.height, context.camera.width, rng)
        data = image if encoding == "gray8" else jpeg(image)
    array = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    return wire.encode_camera_frame(wire.CameraFrame(ROBOT, time.time_ns() + LEAD_NS, width, height, encoding, array))


def _valid(stream: str, context: Context, rng) -> bytes:
    now = time.time_ns() + LEAD_NS
    twist = (float(rng.uniform(-0.5, 0.5)), 0.0, float(rng.uniform(-0.5, 0.5)))
    if stream == "frame":
        return _frame(context, rng, pick(rng, ("gray8", "jpeg")))
    if stream == "odometry":
        return wire.encode_odometry(wire.Odometry(ROBOT, now, twist))
    if stream == "command":
        return wire.encode_velocity_command(wire.VelocityCommand(ROBOT, now, twist))
    return wire.encode_pose(wire.PoseStamped(ROBOT, now, (1.0, 2.0, 0.5), source="fused",
                                             covariance=np.diag([0.04, 0.04, 0.01])))


# --- the frame mutations -------------------------------------------------------------------------


def _frame_case(kind: str, context: Context, rng) -> tuple[bytes, str, bool | None]:
    """A camera frame message of ``kind`` (one of :data:`FRAME_MUTATIONS`), what it is, whether the
    contract refuses it."""
    camera = context.camera
    image = pattern(camera.height, camera.width, rng)
    if kind == "jpeg_bomb":
        width, height = pick(rng, DECLARED_SIZES)
        return _frame(context, rng, "jpeg", declaring(jpeg(image), width, height)), \
            f"a {camera.width} x {camera.height} jpeg whose header says {width} x {height}", True
    if kind == "png_bomb":  # a PNG is not a jpeg frame; its header must not be what decides
        side = pick(rng, PNG_BOMB_SIDES[:2])
        return _frame(context, rng, "jpeg", b"\xff\xd8" + context.png_bomb(side)), \
            f"FF D8 and then a PNG of {side} x {side} zeros", True
    if kind == "jpeg_size_disagrees":
        choice = pick(rng, ("pixels_larger", "message_larger", "other_aspect"))
        if choice == "pixels_larger":  # the message and the header agree, the calibration does not
            width, height = 8 * camera.width, 8 * camera.height
            big = pattern(height, width, rng)
            return _frame(context, rng, "jpeg", jpeg(big), (width, height)), \
                f"a {width} x {height} jpeg (the calibration is {camera.width} x {camera.height})", None
        if choice == "message_larger":
            return _frame(context, rng, "jpeg", jpeg(image), (wire.MAX_FRAME_SIDE, wire.MAX_FRAME_SIDE)), \
                f"a {camera.width} x {camera.height} jpeg in a message saying 8192 x 8192", True
        return _frame(context, rng, "jpeg", jpeg(image[:, : camera.width // 2]), (camera.width // 2, camera.height)), \
            f"a {camera.width // 2} x {camera.height} jpeg: another aspect ratio", True
    if kind == "not_a_jpeg":
        return _frame(context, rng, "jpeg", png(image)), "a PNG in a jpeg frame", True
    if kind == "jpeg_garbage":
        return _frame(context, rng, "jpeg", b"\xff\xd8" + rng.bytes(int(rng.integers(2, 4096)))), \
            "FF D8 and random bytes", True
    if kind == "jpeg_truncated":
        data = jpeg(image)
        cut = int(rng.integers(4, len(data)))
        return _frame(context, rng, "jpeg", data[:cut]), f"a jpeg cut at {cut} of {len(data)} bytes", None
    if kind == "gray8_shape":
        width, height = pick(rng, ((camera.width, camera.height + 1), (wire.MAX_FRAME_SIDE, 1),
                                   (camera.width * 2, camera.height)))
        data = np.zeros((height, width), np.uint8)
        return _frame(context, rng, "gray8", data), f"a gray8 frame of {width} x {height}", True
    encoding = "gray8" if kind == "valid_gray8" else "jpeg"
    return _frame(context, rng, encoding), f"a valid {encoding} frame", False


def _make(kind: str, rng: np.random.Generator, context: Context) -> Case:
    if kind in FRAME_MUTATIONS:
        data, what, refused = _frame_case(kind, context, rng)
        stream = "frame"
    elif kind.startswith("valid_"):
        stream = kind.removeprefix("valid_")
        data, what, refused = _valid(stream, context, rng), f"a valid {stream}", False
    else:
        stream, family = kind.split("_", 1)
        code, header, payload = split_frame(_valid(stream, context, rng))
        header, payload, what, refused = BOUNDED[family](header, payload, "stream", rng)
        if family == "far_stamps" and stream in ("command", "pose"):
            refused = None  # decoded alone: the stamp is the receiver's to judge, and no receiver is here
        data = join_frame(code, header, payload)
    return Case(kind, what, (stream, data), refused, len(data))


def _feed(case: Case, context: Context) -> str | None:
    stream, data = case.data
    if stream == "command":  # what vgm sim's world reads of each robot's cmd_vel
        wire.decode_velocity_command(data)
        return None
    if stream == "pose":
        wire.decode_pose(data)
        return None
    publisher = context.publishers["camera" if stream == "frame" else "odom"]
    return context.robot.drive(lambda: publisher.put(data))


FAMILIES = {"streams": Family("streams", MUTATIONS, _open, _make, _feed, lambda context: (wire.WireError,),
                              close=_close)}
