"""Bounded work per message (issue 25): every decoder of what comes from outside (the wire, ROS 2
messages, compressed images) answers each hostile input with a message or its own error type, in
time and memory linear in the input.

* Images: a tiny JPEG or PNG whose header is patched to declare a huge size (a decompression
  bomb) is refused from its header, before any pixel is decoded; so are JPEGs of many scans.
* The wire: the header's depth scan is linear (64 KB of escaped quotes took 10 s), an empty
  array of absurd dimensions is a WireError (numpy raised ValueError).
* ROS 2: each field of Odometry, PoseWithCovarianceStamped, CameraInfo, CompressedImage and
  Image is bounded like the wire's.
* Then every decoder over hypothesis families (random bytes, cut and flipped messages, the
  hostile headers of test_wire_hostile, bombs, huge lengths, absurd numbers), each message timed
  and traced (:func:`measured`): the slowest and largest per test print at the end (``pytest -s``).
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import json
import math
import os
import struct
import time
import tracemalloc
import zlib

import cv2
import numpy as np
import pytest
import test_wire_hostile as hostile
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_wire_properties import DECODERS, valid_frames

from fleet import images, ros2, wire


# --- image bombs ---------------------------------------------------------------------------------


def tiny_jpeg(width: int = 16, height: int = 12, *, colour: bool = False, progressive: bool = False) -> bytes:
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 255, (height, width, 3) if colour else (height, width), dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
    assert ok
    return data.tobytes()


def tiny_png(width: int = 16, height: int = 12, *, colour: bool = False) -> bytes:
    rng = np.random.default_rng(2)
    pixels = rng.integers(0, 255, (height, width, 3) if colour else (height, width), dtype=np.uint8)
    ok, data = cv2.imencode(".png", pixels)
    assert ok
    return data.tobytes()


def jpeg_declaring(width: int, height: int, **kwargs) -> bytes:
    """A tiny JPEG whose frame header (SOF) is patched to say ``width`` x ``height``."""
    data = bytearray(tiny_jpeg(**kwargs))
    at = next(i for i in range(2, len(data) - 1) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC2))
    struct.pack_into(">HH", data, at + 5, height, width)
    return bytes(data)


def png_declaring(width: int, height: int, **kwargs) -> bytes:
    """A tiny PNG whose IHDR is patched to say ``width`` x ``height``, its CRC made valid again."""
    data = bytearray(tiny_png(**kwargs))
    struct.pack_into(">II", data, 16, width, height)
    struct.pack_into(">I", data, 29, zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def test_image_size_reads_the_header_of_jpeg_and_png():
    assert images.image_size(tiny_jpeg(64, 48)) == ("jpeg", 64, 48)
    assert images.image_size(tiny_jpeg(64, 48, colour=True, progressive=True)) == ("jpeg", 64, 48)
    assert images.image_size(tiny_png(64, 48, colour=True)) == ("png", 64, 48)
    assert images.image_size(jpeg_declaring(32768, 32767)) == ("jpeg", 32768, 32767)
    assert images.image_size(png_declaring(100000, 100000)) == ("png", 100000, 100000)


@pytest.mark.parametrize("make", [tiny_jpeg, tiny_png])
def test_an_image_of_the_expected_size_decodes_to_gray(make):
    gray = images.decode_gray(make(64, 48, colour=True), width=64, height=48)
    assert gray.shape == (48, 64) and gray.dtype == np.uint8
    assert images.decode_image(make(64, 48, colour=True)).shape == (48, 64, 3)
    assert images.decode_image(make(64, 48)).shape == (48, 64)


@pytest.mark.parametrize("bomb", [jpeg_declaring(32768, 32767), jpeg_declaring(32768, 32767, progressive=True),
                                  png_declaring(32768, 32767), png_declaring(8192, 8192, colour=True)],
                         ids=["jpeg", "progressive-jpeg", "png", "png-colour"])
def test_a_decompression_bomb_is_refused_from_its_header(bomb):
    start = time.process_time()
    with pytest.raises(images.ImageError, match="header says|outside"):
        images.decode_gray(bomb, width=640, height=480)
    with pytest.raises(images.ImageError, match="outside"):
        images.decode_image(bomb)
    assert time.process_time() - start < 0.5  # decoding any of them takes seconds and gigabytes


@pytest.mark.parametrize("data, reason", [
    (b"", "not a JPEG or PNG"), (b"BM" + bytes(60), "not a JPEG or PNG"), (b"\xff\xd8\xff\xff", "ends before"),
    (b"\xff\xd8\x00\x00", "no marker"), (b"\xff\xd8\xff\xe0\xff\xff", "past the end"),
    (b"\xff\xd8\xff\xda\x00\x08", "before the frame header"), (b"\x89PNG\r\n\x1a\n" + bytes(30), "IHDR"),
])
def test_what_is_not_a_jpeg_or_png_header_is_refused(data, reason):
    with pytest.raises(images.ImageError, match=reason):
        images.image_size(data)


def test_a_png_whose_ihdr_crc_is_wrong_is_refused():
    data = bytearray(tiny_png())
    data[20] ^= 1
    with pytest.raises(images.ImageError, match="CRC"):
        images.decode_gray(bytes(data), width=16, height=12)


def test_a_format_other_than_the_message_says_is_refused():
    with pytest.raises(images.ImageError, match="is a png file, its message says jpeg"):
        images.decode_image(tiny_png(), image_format="jpeg")
    with pytest.raises(images.ImageError, match="not one of"):
        images.decode_image(tiny_png(), image_format="tiff")


def test_a_jpeg_of_many_scans_is_refused_before_libjpeg_passes_over_the_image_each_time():
    data = tiny_jpeg(64, 48, progressive=True)
    last_scan = data.rindex(b"\xff\xda")
    end = data.rindex(b"\xff\xd9")
    scan = data[last_scan:end]
    many = data[:end] + scan * images.MAX_JPEG_SCANS + data[end:]
    with pytest.raises(images.ImageError, match="scans"):
        images.decode_gray(many, width=64, height=48)


def test_an_image_that_does_not_decode_raises_image_error_not_cv2_error():
    data = tiny_jpeg(64, 48)
    cut = data[:data.index(b"\xff\xda") + 2]  # the header is whole, the scan is not
    with pytest.raises(images.ImageError):
        images.decode_gray(cut + bytes(2), width=64, height=48)


# --- the wire: the header scan and the arrays --------------------------------------------------


def request_with_header(header: bytes, payload: bytes = b"") -> bytes:
    return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REQUEST, len(header)) + header + payload


def escaped_quotes_header(size: int) -> bytes:
    """An opening run of brackets (so that the depth is scanned) and an unterminated string of
    escaped quotes: the string-blanking regex of old restarted at every quote (64 KB: 30 s)."""
    return b"[" * 16 + b'"' + b'\\"' * ((size - 17) // 2)


def cpu_seconds(function, *args) -> float:
    """The least CPU time of three calls (process time: other processes on the cores do not count)."""
    best = math.inf
    for _ in range(3):
        start = time.process_time()
        try:
            function(*args)
        except wire.WireError:
            pass
        best = min(best, time.process_time() - start)
    return best


def test_the_header_depth_scan_is_linear_in_the_header():
    large = request_with_header(escaped_quotes_header(wire.MAX_HEADER_BYTES))
    start = time.process_time()
    with pytest.raises(wire.WireError, match="nests deeper"):
        wire.decode_request(large)
    assert time.process_time() - start < 0.5  # was 30 s
    small = request_with_header(escaped_quotes_header(wire.MAX_HEADER_BYTES // 8))
    # Linear: 8 times the bytes costs at most about 8 times the time (slack for the fixed costs).
    assert cpu_seconds(wire.decode_request, large) <= 8 * 3 * cpu_seconds(wire.decode_request, small) + 0.01


@pytest.mark.parametrize("header, deep", [
    (b'["[[[[[[[[[[[[[[[[[[[[["]', False),  # brackets inside a string do not nest
    (b'["\\\\"' + b"[" * 20 + b"]" * 20 + b"]", True),  # an escaped backslash escapes no quote: the rest nests
    (b'["\\"[[[[[[[[[[[[[[[[[[[[[[', False),  # an escaped quote keeps the string open to the end
    (b'{"a":"\\\\\\"}' + b"[" * 20, False),  # an escaped backslash, then an escaped quote: still a string
])
def test_the_depth_scan_reads_strings_as_json_does(header, deep):
    with pytest.raises(wire.WireError, match="nests deeper" if deep else "not JSON|not a JSON object"):
        wire.decode_request(request_with_header(header))


@pytest.mark.parametrize("name", ["decode_request", "peek_request", "decode_camera_frame"])
def test_an_empty_array_whose_other_dimensions_overflow_int64_is_a_wire_error(name):
    # 0 x 2**20 x 2**20 x 2**20 of 8-byte numbers holds no bytes, yet numpy's reshape raised ValueError.
    header = {"robot_id": "r1", "map_id": "m", "seq": 0, "capture_time_ns": 0, "edge_fraction": 0.1,
              "arrays": {"rows": {"dtype": "<f8", "shape": [0, 2**20, 2**20, 2**20], "offset": 0}}}
    data = request_with_header(json.dumps(header).encode())
    if name == "decode_camera_frame":
        data = data[:6] + struct.pack("<H", wire.KIND_CAMERA_FRAME) + data[8:]
    with pytest.raises(wire.WireError, match="elements"):
        getattr(wire, name)(data)


# --- ROS 2 messages: every field that comes in bounded like the wire -----------------------------

T = 1_700_000_000 * 10**9


def ros_odometry(**fields):
    values = dict(x=1.0, y=2.0, yaw=0.3, vx=0.5, vy=0.0, omega=0.2) | fields
    return ros2.odometry(T, **values)


def set_field(message, path: str, value):
    """``message`` with the field at dotted ``path`` set to ``value`` (as a hostile node may send it)."""
    *parents, last = path.split(".")
    obj = message
    for name in parents:
        obj = getattr(obj, name)
    setattr(obj, last, value)
    return message


def over_cdr(message, type_name):
    """``message`` as it comes in: serialized to CDR and read back (what a subscription gets)."""
    return ros2.deserialize(ros2.serialize(message, type_name), type_name)


ODOMETRY = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
CAMERA = "sensor_msgs/msg/CameraInfo"
COMPRESSED = "sensor_msgs/msg/CompressedImage"


@pytest.mark.parametrize("path, value, reason", [
    ("twist.twist.linear.x", 1e300, "twist"), ("twist.twist.linear.y", -101.0, "twist"),
    ("twist.twist.angular.z", 1e300, "twist"), ("twist.twist.linear.x", math.nan, "twist"),
    ("pose.pose.position.x", 1e308, "position"), ("pose.pose.position.y", -2e5, "position"),
    ("pose.pose.orientation.z", 1e200, "quaternion"), ("pose.pose.orientation.w", math.inf, "quaternion"),
    ("pose.pose.orientation.w", 0.0, "quaternion"),
    ("header.stamp.sec", -5, "sec"), ("header.stamp.nanosec", 10**9, "nanosec"),
    ("header.frame_id", "o" * 100_000, "frame_id"), ("header.frame_id", "odom\nx", "frame_id"),
    ("child_frame_id", "b" * 300, "child_frame_id"),
])
def test_odometry_fields_out_of_range_are_refused(path, value, reason):
    message = ros_odometry()
    if path != "pose.pose.orientation.w" or value != 0.0:
        set_field(message, path, value)
    else:
        for axis in "xyzw":
            set_field(message, f"pose.pose.orientation.{axis}", 0.0)
    with pytest.raises(ValueError, match=reason):
        ros2.odometry_of(over_cdr(message, ODOMETRY))


def test_odometry_within_range_still_decodes():
    time_ns, pose, twist = ros2.odometry_of(over_cdr(ros_odometry(vx=wire.MAX_SPEED_M_S, omega=-3.0), ODOMETRY))
    assert time_ns == T and twist == (wire.MAX_SPEED_M_S, 0.0, -3.0)
    assert pose == pytest.approx((1.0, 2.0, 0.3))
    message = ros_odometry()  # a quaternion of another length: normalized, as before
    for axis, v in zip("xyzw", (0.0, 0.0, 1e3 * math.sin(0.15), 1e3 * math.cos(0.15))):
        set_field(message, f"pose.pose.orientation.{axis}", v)
    assert ros2.odometry_of(message)[1][2] == pytest.approx(0.3)


def ros_initial_pose(x=1.0, covariance=None):
    return ros2.pose_with_covariance(T, x=x, y=2.0, yaw=0.1, covariance_xy_yaw=np.diag([0.25, 0.25, 0.07])
                                     if covariance is None else np.asarray(covariance, float))


@pytest.mark.parametrize("x, covariance, reason", [
    (1e300, None, "position"),
    (1.0, [[0.25, 0.2, 0], [0.0, 0.25, 0], [0, 0, 0.07]], "symmetric"),
    (1.0, [[1.0, 5.0, 0], [5.0, 1.0, 0], [0, 0, 0.07]], "positive semi-definite"),
    (1.0, [[1e300, 0, 0], [0, 1, 0], [0, 0, 1]], "over"),
    (1.0, [[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]], "positive semi-definite"),
])
def test_an_initial_pose_out_of_range_is_refused(x, covariance, reason):
    with pytest.raises(ValueError, match=reason):
        ros2.pose_of(over_cdr(ros_initial_pose(x, covariance), POSE))
    assert ros2.pose_of(over_cdr(ros_initial_pose(), POSE))[1] == pytest.approx((1.0, 2.0, 0.1))


def test_a_nan_in_an_initial_pose_covariance_is_refused():
    message = ros_initial_pose()
    message.pose.covariance[7] = math.nan
    with pytest.raises(ValueError, match="covariance"):
        ros2.pose_of(message)


def ros_camera(width=640, height=480, matrix=None, distortion=None):
    matrix = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]) if matrix is None else np.asarray(matrix, float)
    message = ros2.camera_info(T, "camera", 640, 480, matrix, np.zeros(5) if distortion is None else distortion)
    message.width, message.height = width, height  # past what the builder allows, as another node may send
    return message


def intrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, skew=0.0, bottom=(0.0, 0.0, 1.0)):
    return [[fx, skew, cx], [0.0, fy, cy], list(bottom)]


@pytest.mark.parametrize("width, height, matrix, distortion, reason", [
    (40000, 30000, None, None, "width"), (640, 0, None, None, "height"), (8192, 8192, None, None, "pixels"),
    (640, 480, intrinsics(fx=1e-300), None, "fx"), (640, 480, intrinsics(fy=1e30), None, "fy"),
    (640, 480, intrinsics(cx=1e9), None, "principal point"), (640, 480, intrinsics(cy=-1e4), None, "principal point"),
    (640, 480, intrinsics(skew=1e300), None, "camera matrix"),
    (640, 480, intrinsics(bottom=(0, 0, 5)), None, "camera matrix"),
    (640, 480, None, [1e300, 0, 0, 0, 0], "distortion"), (640, 480, None, [0, 0, 0, 0, -2e3], "distortion"),
])
def test_camera_info_out_of_range_is_refused(width, height, matrix, distortion, reason):
    with pytest.raises(ValueError, match=reason):
        ros2.camera_of(over_cdr(ros_camera(width, height, matrix, distortion), CAMERA))


def test_camera_info_of_a_real_camera_still_decodes():
    width, height, matrix, distortion = ros2.camera_of(over_cdr(
        ros_camera(1920, 1080, intrinsics(fx=1400, fy=1400, cx=960, cy=540), [-0.3, 0.1, 0.001, 0.0, -0.02]), CAMERA))
    assert (width, height) == (1920, 1080) and matrix[0, 0] == 1400 and distortion[0] == -0.3


def ros_compressed(data: bytes, image_format: str = "jpeg"):
    message = ros2.compressed_image(T, "camera", tiny_jpeg())
    message.data, message.format = np.frombuffer(data, np.uint8).copy(), image_format
    return over_cdr(message, COMPRESSED)


@pytest.mark.parametrize("data, image_format, reason", [
    (jpeg_declaring(32768, 32767, colour=True), "jpeg", "outside"),
    (png_declaring(32768, 32767, colour=True), "png", "outside"),
    (tiny_png(), "jpeg", "png file, its message says jpeg"),
    (tiny_jpeg(), "png", "jpeg file, its message says png"),
    (tiny_jpeg(), "tiff", "format"), (tiny_jpeg(), "", "format"), (tiny_jpeg(), "jpeg png", "format"),
    (tiny_png(), "16UC1; compressedDepth png", "format"),
])
def test_a_compressed_image_is_checked_by_its_format_and_header_before_decoding(data, image_format, reason):
    start = time.process_time()
    with pytest.raises(ValueError, match=reason):
        ros2.image_of(ros_compressed(data, image_format))
    assert time.process_time() - start < 0.5  # the 32768 x 32767 JPEG decoded to 3.2 GB in 4.7 s


@pytest.mark.parametrize("image_format", ["jpeg", "bgr8; jpeg compressed bgr8", "mono8; jpeg compressed mono8"])
def test_a_compressed_image_whose_format_agrees_decodes(image_format):
    assert ros2.image_of(ros_compressed(tiny_jpeg(64, 48, colour=True), image_format)).shape == (48, 64, 3)
    assert ros2.image_of(ros_compressed(tiny_png(64, 48), "png")).shape == (48, 64)


def test_a_compressed_image_must_have_its_camera_size_when_that_is_known():
    message = ros_compressed(tiny_jpeg(64, 48))
    assert ros2.image_of(message, size=(64, 48)).shape == (48, 64)
    with pytest.raises(ValueError, match="expected 640 x 480"):
        ros2.image_of(message, size=(640, 480))


def test_a_raw_image_over_the_side_bound_is_refused():
    wide = ros2.image_mono8(T, "camera", np.zeros((1, 100_000), np.uint8))
    with pytest.raises(ValueError, match="width"):
        ros2.image_of(over_cdr(wide, "sensor_msgs/msg/Image"))


def test_a_cdr_sequence_longer_than_the_bytes_left_is_refused_before_allocating():
    data = ros2.serialize(ros2.compressed_image(T, "c", tiny_jpeg()), COMPRESSED)
    length_at = len(data) - len(tiny_jpeg()) - 4
    hostile = data[:length_at] + struct.pack("<I", 2**32 - 1) + bytes(10)
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="sequence length"):
            ros2.deserialize(hostile, COMPRESSED)
        assert tracemalloc.get_traced_memory()[1] < 1 << 20
    finally:
        tracemalloc.stop()


# --- every decoder, every family: only its own error, bounded time and memory per message -------
# Each hostile message is decoded under tracemalloc: it must give a message or the decoder's own
# error, cost at most MAX_CPU_S of CPU (process time: a busy machine's other processes do not
# count) and allocate at most ALLOWANCE bytes per byte of input plus BASE_ALLOWANCE; an image
# decoded without a known size may add its pixels (3 bytes each, BGR), which the header bounds.

ALLOWANCE = 16
BASE_ALLOWANCE = 1 << 20
MAX_CPU_S = 0.5
MEASURED = settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))


# Per test: messages, refused, the slowest (CPU s) and the largest allocation (bytes), and the input
# sizes of those two; printed at the end of the module (pytest -s shows it).
WORST: dict[str, list] = collections.defaultdict(lambda: [0, 0, 0.0, 0, 0, 0])


@pytest.fixture(scope="module", autouse=True)
def report_the_worst():
    yield
    for test, (messages, refused, cpu_s, cpu_size, peak, peak_size) in sorted(WORST.items()):
        print(f"\n{test}: {messages} messages, {refused} refused, slowest {cpu_s * 1e3:.2f} ms "
              f"({cpu_size} B), largest allocation {peak / 1e3:.1f} kB ({peak_size} B)", end="")


def measured(decode, data, error: type[Exception], *, pixels_allowed: int = 0):
    """``decode(data)`` (or None when it raised ``error``), held to the bounds above."""
    tracemalloc.start()
    start = time.process_time()
    try:
        result = decode(data)
    except error as refused:
        assert str(refused), f"{decode.__name__}: an error must say what is wrong"
        result = None
    except Exception as escaped:  # noqa: BLE001 (what must never escape: the test names it)
        pytest.fail(f"{getattr(decode, '__name__', decode)} raised {type(escaped).__name__}: {str(escaped)[:200]}")
    finally:
        cpu_s = time.process_time() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    size = len(data) if isinstance(data, (bytes, bytearray, memoryview, str)) else 0
    worst = WORST[os.environ.get("PYTEST_CURRENT_TEST", "?").split("::")[-1].split(" ")[0]]
    worst[0] += 1
    worst[1] += result is None
    if cpu_s > worst[2]:
        worst[2:4] = cpu_s, size
    if peak > worst[4]:
        worst[4:6] = peak, size
    allowed = ALLOWANCE * size + BASE_ALLOWANCE + 3 * pixels_allowed
    assert peak <= allowed, f"{getattr(decode, '__name__', decode)}: {peak} bytes for a {size}-byte message"
    assert cpu_s <= MAX_CPU_S, f"{getattr(decode, '__name__', decode)}: {cpu_s:.2f} s for a {size}-byte message"
    return result


def all_wire_decoders(data: bytes) -> None:
    for decode in DECODERS.values():
        measured(decode, data, wire.WireError)


# The wire: random bytes, cut and flipped frames, the hostile header families of test_wire_hostile,
# escaped quotes and bracket runs up to the header limit, empty arrays of absurd shapes.

@MEASURED
@given(data=st.binary(max_size=4096))
def test_wire_random_bytes_are_bounded(data):
    all_wire_decoders(data)


@MEASURED
@given(frame=st.sampled_from(valid_frames()), cut=st.integers(0, 4096),
       flips=st.lists(st.tuples(st.integers(0, 4096), st.integers(1, 255)), max_size=4))
def test_wire_cut_and_flipped_frames_are_bounded(frame, cut, flips):
    data = bytearray(frame[: cut % (len(frame) + 1)])
    for at, mask in flips:
        if data:
            data[at % len(data)] ^= mask
    all_wire_decoders(bytes(data))


@MEASURED
@given(data=st.data(), kind=st.sampled_from(hostile.KINDS),
       family=st.sampled_from(("deep_nesting", "huge_numbers", "array_descriptions", "unicode", "duplicate_keys")))
def test_wire_hostile_headers_are_bounded(data, kind, family):
    if family == "huge_numbers":
        strategy = hostile.numbers(kind, st.sampled_from(hostile.HUGE))
    elif family == "array_descriptions":
        strategy = hostile.array_descriptions(kind if kind in hostile.WITH_ARRAYS else "request")
    else:
        strategy = getattr(hostile, family)(kind)
    all_wire_decoders(data.draw(strategy).data)


@MEASURED
@given(size=st.integers(1, wire.MAX_HEADER_BYTES), opening=st.integers(0, 64),
       filler=st.sampled_from((b'\\"', b"\\\\", b'"', b"[", b"{", b"[{", b'"[', b"\\")))
def test_wire_escaped_quotes_and_bracket_runs_are_bounded(size, opening, filler):
    body = b"[" * opening + b'"' + filler * (size // len(filler))
    all_wire_decoders(request_with_header(body[: wire.MAX_HEADER_BYTES]))


@MEASURED
@example(shape=[0, 2**20, 2**20, 2**20], dtype="<f8")  # no bytes, 2**63 of them to numpy: ValueError before
@given(shape=st.lists(st.sampled_from((0, 1, 7, 2**10, 2**19, 2**20, 2**20 + 1, 2**40)), min_size=1, max_size=5),
       dtype=st.sampled_from(("<f8", "<i2", "|u1", "<u8")))
def test_wire_absurd_array_shapes_are_bounded(shape, dtype):
    header = {"robot_id": "r1", "map_id": "m", "seq": 0, "capture_time_ns": 0, "edge_fraction": 0.1,
              "time_ns": 0, "encoding": "gray8", "width": 8, "height": 6,
              "arrays": {"rows": {"dtype": dtype, "shape": shape, "offset": 0},
                         "image": {"dtype": dtype, "shape": shape, "offset": 0}}}
    data = request_with_header(json.dumps(header).encode(), bytes(64))
    all_wire_decoders(data)
    all_wire_decoders(data[:6] + struct.pack("<H", wire.KIND_CAMERA_FRAME) + data[8:])


# Images: bombs of both formats (a patched SOF or IHDR, any declared size), many scans, random
# bytes and corrupted small files, through every image decoder, the ROS 2 CompressedImage and
# the wire's jpeg frames as the agent reads them.

def image_decoders(data: bytes) -> None:
    _, width, height = header_size(data)
    allowed = width * height if width * height <= images.MAX_IMAGE_PIXELS else 0
    measured(lambda d: images.decode_gray(d, width=64, height=48), data, images.ImageError)
    measured(images.decode_image, data, images.ImageError, pixels_allowed=allowed)
    for image_format in ("jpeg", "png"):
        cdr = ros2.serialize(ros_compressed(data, image_format), COMPRESSED)
        measured(lambda d: ros2.image_of(ros2.deserialize(d, COMPRESSED)), cdr, ValueError, pixels_allowed=allowed)
        measured(lambda d: ros2.image_of(ros2.deserialize(d, COMPRESSED), size=(64, 48)), cdr, ValueError)
    frame = wire.encode_camera_frame(wire.CameraFrame("r1", 5, 64, 48, "jpeg", np.frombuffer(data, np.uint8)))

    def as_the_agent_reads_it(message):
        decoded = wire.decode_camera_frame(message)
        return images.decode_gray(decoded.data, width=decoded.width, height=decoded.height)

    measured(as_the_agent_reads_it, frame, ValueError)  # WireError or ImageError: both ValueErrors


def header_size(data: bytes) -> tuple[str, int, int]:
    try:
        return images.image_size(data)
    except images.ImageError:
        return "", 0, 0


sides = st.one_of(st.integers(0, 65535), st.sampled_from((1, 48, 64, 4096, 8192, 8193, 32767, 32768, 65535)))


@MEASURED
@given(width=sides, height=sides, progressive=st.booleans(), colour=st.booleans())
def test_jpeg_bombs_are_bounded(width, height, progressive, colour):
    image_decoders(jpeg_declaring(width, height, progressive=progressive, colour=colour))


@MEASURED
@given(width=st.one_of(sides, st.integers(0, 2**32 - 1)), height=st.one_of(sides, st.integers(0, 2**32 - 1)),
       colour=st.booleans())
def test_png_bombs_are_bounded(width, height, colour):
    image_decoders(png_declaring(width, height, colour=colour))


@MEASURED
@given(make=st.sampled_from((tiny_jpeg, tiny_png)), colour=st.booleans(), cut=st.integers(0, 4096),
       flips=st.lists(st.tuples(st.integers(0, 4096), st.integers(1, 255)), max_size=6))
def test_corrupted_images_are_bounded(make, colour, cut, flips):
    data = bytearray(make(64, 48, colour=colour))
    data = data[: max(cut, 8) % (len(data) + 1)] if cut < len(data) else data
    for at, mask in flips:
        data[at % len(data)] ^= mask
    image_decoders(bytes(data))


@settings(MEASURED, max_examples=8)
@given(scans=st.sampled_from((images.MAX_JPEG_SCANS, 1000, 90000)), random_prefix=st.binary(max_size=16))
def test_many_scans_and_random_bytes_are_bounded(scans, random_prefix):
    data = tiny_jpeg(64, 48, progressive=True)
    end = data.rindex(b"\xff\xd9")
    image_decoders(data[:end] + b"\xff\xda\x00\x08\x01\x01\x00\x01\x3f\x10" * scans + data[end:])
    image_decoders(random_prefix + data)


# ROS 2: each message type the agent reads, from CDR, through deserialize and its reader: random
# bytes behind a valid encapsulation, cut and flipped messages, sequence and string lengths made
# huge, and every number of a valid message made absurd.

def ros_messages() -> dict[str, object]:
    return {
        ODOMETRY: ros_odometry(),
        POSE: ros_initial_pose(),
        CAMERA: ros_camera(),
        COMPRESSED: ros2.compressed_image(T, "camera", tiny_jpeg(64, 48)),
        "sensor_msgs/msg/Image": ros2.image_mono8(T, "camera", np.zeros((48, 64), np.uint8)),
        "tf2_msgs/msg/TFMessage": ros2.transform(T, x=1.0, y=2.0, yaw=0.3),
    }


ROS_MESSAGES = ros_messages()
ROS_CDR = {name: ros2.serialize(message, name) for name, message in ROS_MESSAGES.items()}
READERS = {ODOMETRY: ros2.odometry_of, POSE: ros2.pose_of, CAMERA: ros2.camera_of, COMPRESSED: ros2.image_of,
           "sensor_msgs/msg/Image": ros2.image_of, "tf2_msgs/msg/TFMessage": ros2.transform_of}


def read_ros(type_name: str, data: bytes):
    """What a subscription of ``type_name`` makes of ``data``: deserialized and read, both measured."""
    def decode(d):
        return READERS[type_name](ros2.deserialize(d, type_name))
    decode.__name__ = f"{READERS[type_name].__name__}({type_name})"
    return measured(decode, data, ValueError)


@MEASURED
@given(type_name=st.sampled_from(sorted(ROS_CDR)), tail=st.binary(max_size=2048))
def test_ros2_random_bytes_are_bounded(type_name, tail):
    read_ros(type_name, b"\x00\x01\x00\x00" + tail)
    read_ros(type_name, tail)


@MEASURED
@given(type_name=st.sampled_from(sorted(ROS_CDR)), cut=st.integers(0, 4096), at=st.integers(0, 4096),
       value=st.sampled_from((0xFFFFFFFF, 2**31, 2**31 - 1, 2**20, 10**6, 0)),
       flips=st.lists(st.tuples(st.integers(0, 4096), st.integers(1, 255)), max_size=3))
def test_ros2_cut_flipped_and_huge_lengths_are_bounded(type_name, cut, at, value, flips):
    data = bytearray(ROS_CDR[type_name])
    at = 4 + (at % max(len(data) - 8, 1)) // 4 * 4  # a 4-byte aligned word: where CDR puts lengths
    struct.pack_into("<I", data, at, value)
    for where, mask in flips:
        data[where % len(data)] ^= mask
    read_ros(type_name, bytes(data[: cut % (len(data) + 1)] if cut < len(data) else data))


def numeric_fields(message, prefix=()):
    """The dotted paths of every number of a message (an array's items by index)."""
    for field in dataclasses.fields(message):
        value = getattr(message, field.name)
        path = prefix + (field.name,)
        if dataclasses.is_dataclass(value):
            yield from numeric_fields(value, path)
        elif isinstance(value, np.ndarray) and value.dtype.kind == "f":
            yield from (path + (i,) for i in range(value.size))
        elif isinstance(value, list):
            for i, item in enumerate(value):
                yield from numeric_fields(item, path + (i,))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield path


def replaced_number(message, path, value):
    message = copy.deepcopy(message)
    obj = message
    for name in path[:-1]:
        obj = obj[name] if isinstance(name, int) else getattr(obj, name)
    if isinstance(path[-1], int):
        obj[path[-1]] = value
    elif isinstance(getattr(obj, path[-1]), int):
        setattr(obj, path[-1], int(value) if math.isfinite(value) else 0)
    else:
        setattr(obj, path[-1], value)
    return message


ABSURD = (1e300, -1e308, math.nan, math.inf, -math.inf, 5e-324, -1e-300, 1e19, 2.0**31, -(2.0**31), 2.0**32, 1e6)
FIELDS = {name: list(numeric_fields(message)) for name, message in ROS_MESSAGES.items()}


@settings(MEASURED, max_examples=400)
@given(data=st.data(), type_name=st.sampled_from(sorted(ROS_MESSAGES)), value=st.sampled_from(ABSURD))
def test_ros2_absurd_numbers_are_refused_or_read_within_range(data, type_name, value):
    path = data.draw(st.sampled_from(FIELDS[type_name]))
    try:
        cdr = ros2.serialize(replaced_number(ROS_MESSAGES[type_name], path, value), type_name)
    except ValueError:
        return  # CDR cannot carry it (an int32 past its range): no node can send it either
    result = read_ros(type_name, cdr)
    if result is None:
        return
    if type_name in (ODOMETRY, POSE):
        time_ns, (x, y, yaw), third = result
        assert 0 <= time_ns <= (2**31 - 1) * 10**9  # the stamp is int32 seconds
        assert max(abs(x), abs(y)) <= wire.MAX_COORDINATE_M and abs(yaw) <= math.pi
        third = np.asarray(third, float)
        assert np.isfinite(third).all()
        if type_name == ODOMETRY:
            assert max(abs(third[0]), abs(third[1])) <= wire.MAX_SPEED_M_S and abs(third[2]) <= wire.MAX_TURN_RAD_S
        else:
            assert np.allclose(third, third.T) and np.linalg.eigvalsh(third).min() >= -1e-9 * max(
                np.abs(third).max(), 1e-12)
    elif type_name == CAMERA:
        width, height, matrix, distortion = result
        assert 1 <= width <= wire.MAX_FRAME_SIDE and 1 <= height <= wire.MAX_FRAME_SIDE
        assert np.isfinite(matrix).all() and np.isfinite(distortion).all()
        assert 1 <= matrix[0, 0] <= 100 * max(width, height) and 1 <= matrix[1, 1] <= 100 * max(width, height)
        assert np.abs(distortion).max() <= 1e3
    elif type_name == "tf2_msgs/msg/TFMessage":
        assert all(math.isfinite(v) and abs(v) <= wire.MAX_COORDINATE_M for t in result for v in t[2:4])


@MEASURED
@given(data=st.binary(max_size=64), key=st.text(max_size=300))
def test_ros2_attachments_and_liveliness_tokens_are_bounded(data, key):
    measured(ros2.decode_attachment, data, ValueError)
    measured(ros2.parse_token, key, ValueError)
    token = ros2.endpoint_token(kind="MP", domain=0, zid="ab12", node_id=1, entity_id=2, namespace="/robot_7",
                                node_name="n", topic="/robot_7/odom", type_name=ODOMETRY)
    parts = token.split("/")
    for index in (1, 3, 4, 12):
        measured(ros2.parse_token, "/".join(parts[:index] + [key or "9" * 5000] + parts[index + 1:]), ValueError)
