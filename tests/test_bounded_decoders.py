"""Bounded work per message: every decoder of what comes from outside (the wire, ROS 2 messages,
compressed images) answers each hostile input with a message or its own error type, in time and
memory linear in the input.

Images: a tiny JPEG or PNG whose header is patched to declare a huge size (a decompression
bomb) is refused from its header, before any pixel is decoded.
"""

from __future__ import annotations

import json
import math
import struct
import time
import zlib

import cv2
import numpy as np
import pytest

from fleet import images, wire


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
    (b'["\\\\"' + b"[" * 20 + b"]" * 20 + b"]", True),  # an escaped backslash escapes no quote: the string ends, the rest nests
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
