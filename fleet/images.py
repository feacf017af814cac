"""Compressed images from outside, checked by their header before they are decoded.

A JPEG or PNG file says its size in its first bytes (JPEG: the frame header, SOFn; PNG: the IHDR
chunk), and a decoder allocates what the header says whatever the file's length: a 629-byte JPEG
that declares 32768 x 32767 decodes to 1 GB of pixels. So every image is read here in two steps:
:func:`image_size` parses the header alone (a few bytes, no pixels), and only an image whose
format, size and pixel count are the expected ones reaches ``cv2.imdecode``. A decoder's work is
then bounded by the pixels the caller expects, not by what the sender wrote.

* :func:`image_size` -> ``(format, width, height)``: ``"jpeg"`` or ``"png"`` and the header's size.
* :func:`decode_gray`: an image of a known size (a camera frame whose message says it, a
  calibrated camera) as (height, width) uint8 gray.
* :func:`decode_image`: an image whose size may not be known in advance (a ROS 2
  ``CompressedImage`` before its ``CameraInfo``), bounded by a pixel count; gray or BGR.
* :func:`camera_refusal`: why a camera calibration (size, intrinsics, distortion) is not a real
  pinhole camera's, or None: checked before any frame is resized to it.

Everything refused raises :class:`ImageError` (a ValueError, so that callers that already catch
ValueError for a bad message keep doing so), whose text says what is wrong; ``cv2.error`` never
escapes. EXIF orientation is ignored (``cv2.IMREAD_IGNORE_ORIENTATION``): a camera's frame is
the sensor's rows, and a rotation would swap the size the header was checked for.
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np

from fleet.wire import MAX_FRAME_SIDE

# The largest image decoded when the caller knows no size: 16.7 megapixels, twice a 4K camera
# (8.3 MP); the agent resizes every frame to its calibration (320 x 240 by default), so anything
# bigger is a fault or an attack. Decoded it is 16.7 MB gray, 50 MB BGR.
MAX_IMAGE_PIXELS = 4096 * 4096
# Scans of one JPEG: libjpeg's progressive script has 10 (6 for gray), a baseline file 1 per
# component, and libjpeg passes over the whole image for every scan: 90,000 empty scans of 10
# bytes (under 1 MB) took 21 s of CPU at 2048 x 2048. Counted as the bytes FF DA, which an
# entropy-coded segment never holds (a marker inside an APPn segment counts too: stricter).
MAX_JPEG_SCANS = 64
FORMATS = ("jpeg", "png")

_JPEG_START = b"\xff\xd8"
_JPEG_SCAN = b"\xff\xda"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The frame headers SOF0..SOF15: every marker C0..CF but DHT (C4), JPG (C8) and DAC (CC).
_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length: TEM and the restart markers RST0..RST7.
_JPEG_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])


class ImageError(ValueError):
    """An image that is not a JPEG or PNG of the expected size; the text says what is wrong."""


def _bytes(data) -> bytes:
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise ImageError(f"an image file is bytes (uint8), got an array of {data.dtype}")
        return data.tobytes()
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ImageError(f"an image file is bytes, got {type(data).__name__}")
    return bytes(data)


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """The width and height of the JPEG's first frame header: the one libjpeg reads (a second is
    an error there). Markers are walked by their lengths from the start; bytes that are not a
    marker where one must be are refused (libjpeg would skip them with a warning)."""
    at = len(_JPEG_START)
    while True:
        if at >= len(data) or data[at] != 0xFF:
            raise ImageError(f"jpeg: no marker at byte {at} before the frame header")
        while at < len(data) and data[at] == 0xFF:  # a marker may be preceded by fill bytes
            at += 1
        if at >= len(data):
            raise ImageError("jpeg: ends before its frame header")
        marker = data[at]
        at += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD8, 0xD9, 0xDA):  # a second start, the end or a scan: no frame header first
            raise ImageError(f"jpeg: marker FF {marker:02X} before the frame header")
        if at + 2 > len(data):
            raise ImageError("jpeg: ends inside a marker's length")
        length = int.from_bytes(data[at:at + 2], "big")
        if length < 2 or at + length > len(data):
            raise ImageError(f"jpeg: marker FF {marker:02X} at byte {at - 2} has length {length}, past the end")
        if marker in _JPEG_FRAME_MARKERS:
            if length < 8:
                raise ImageError(f"jpeg: a frame header of {length} bytes (at least 8)")
            height = int.from_bytes(data[at + 3:at + 5], "big")
            width = int.from_bytes(data[at + 5:at + 7], "big")
            return width, height
        at += length


def _png_size(data: bytes) -> tuple[int, int]:
    """The width and height of the PNG's IHDR, the chunk that must come first, its CRC checked."""
    ihdr_end = len(_PNG_SIGNATURE) + 8 + 13 + 4  # length, type; 13 bytes of data; CRC
    if len(data) < ihdr_end or data[12:16] != b"IHDR" or int.from_bytes(data[8:12], "big") != 13:
        raise ImageError("png: does not start with its 13-byte IHDR chunk")
    if zlib.crc32(data[12:29]) != int.from_bytes(data[29:33], "big"):
        raise ImageError("png: the IHDR chunk's CRC is wrong")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def image_size(data) -> tuple[str, int, int]:
    """``(format, width, height)`` of a JPEG or PNG file, from its header alone (no pixels decoded).

    Raises:
        ImageError: ``data`` is not a JPEG or PNG file, or its header is cut short or malformed.
    """
    data = _bytes(data)
    if data.startswith(_PNG_SIGNATURE):
        return ("png", *_png_size(data))
    if data.startswith(_JPEG_START):
        return ("jpeg", *_jpeg_size(data))
    raise ImageError(f"not a JPEG or PNG file (it starts {data[:8].hex(' ')!r})")


def _checked(data: bytes, image_format: str | None, size: tuple[int, int] | None, max_pixels: int) -> str:
    """The image's format, once its header has the expected format and size, within the bounds."""
    found, width, height = image_size(data)
    if image_format is not None and found != image_format:
        raise ImageError(f"the image is a {found} file, its message says {image_format}")
    if size is not None and (width, height) != tuple(size):
        raise ImageError(f"the {found} header says {width} x {height}, expected {size[0]} x {size[1]}")
    if not (1 <= width <= MAX_FRAME_SIDE and 1 <= height <= MAX_FRAME_SIDE) or width * height > max_pixels:
        raise ImageError(f"a {width} x {height} {found} is outside 1..{MAX_FRAME_SIDE} a side "
                         f"and {max_pixels} pixels")
    if found == "jpeg" and data.count(_JPEG_SCAN) > MAX_JPEG_SCANS:
        raise ImageError(f"the jpeg has {data.count(_JPEG_SCAN)} scans, over {MAX_JPEG_SCANS}")
    return found


def _decode(data: bytes, flags: int, found: str) -> np.ndarray:
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error as error:
        raise ImageError(f"the {found} does not decode: {str(error).strip()[:200]}") from None
    if image is None:
        raise ImageError(f"the {found} ({len(data)} bytes) does not decode")
    return image


def decode_gray(data, *, width: int, height: int, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """The JPEG or PNG file ``data`` as (height, width) uint8 gray, decoded only once its header
    says ``width`` x ``height`` (at most ``max_pixels``).

    Raises:
        ImageError: not a JPEG or PNG, another size, over the bounds, or it does not decode.
    """
    data = _bytes(data)
    found = _checked(data, None, (width, height), max_pixels)
    image = _decode(data, cv2.IMREAD_GRAYSCALE, found)
    if image.shape != (height, width):  # the header was checked; this is the decoder's word
        raise ImageError(f"the {found} decoded to {image.shape[1]} x {image.shape[0]}, expected {width} x {height}")
    return image


def decode_image(data, *, image_format: str | None = None, width: int | None = None, height: int | None = None,
                 max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """The JPEG or PNG file ``data`` as (H, W) uint8 gray or (H, W, 3) uint8 BGR (gray when the
    file is gray, else colour), decoded only once its header is ``image_format`` (``"jpeg"`` or
    ``"png"``, when given), ``width`` x ``height`` (when given) and at most ``max_pixels``.

    Raises:
        ImageError: not a JPEG or PNG, another format or size, over the bounds, or it does not decode.
    """
    if image_format is not None and image_format not in FORMATS:
        raise ImageError(f"image format {str(image_format)[:40]!r} is not one of {', '.join(FORMATS)}")
    if (width is None) != (height is None):
        raise ImageError("give both width and height, or neither")
    data = _bytes(data)
    found = _checked(data, image_format, None if width is None else (width, height), max_pixels)
    # IMREAD_ANYCOLOR: gray stays gray, colour becomes BGR; 8 bits either way (no ANYDEPTH).
    image = _decode(data, cv2.IMREAD_ANYCOLOR, found)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ImageError(f"the {found} decoded to {image.dtype} {image.shape}, not 8-bit gray or BGR")
    return image


# --- calibrations -------------------------------------------------------------------------------------
# A camera's calibration from outside (a ROS 2 CameraInfo, a camera file). Its size: the wire's frame
# bound a side, and the pixel bound above (twice a 4K camera): every frame is resized to it and its
# edges computed there, so a calibration of 40000 x 30000 made every frame a 1.2 GB resize.
MAX_CAMERA_SIDE = MAX_FRAME_SIDE
MAX_CAMERA_PIXELS = MAX_IMAGE_PIXELS
# A pinhole camera's focal length in pixels over its image width: 0.05 is a 170-degree view (beyond
# what plumb_bob's model describes), 50 a 1-degree telephoto; fx = 1e-300 is no lens.
FOCAL_PER_WIDTH = (0.05, 50.0)
# Plumb-bob coefficients (k1, k2, p1, p2, k3) of real lenses are within a few units (a wide lens: k1
# about -0.4, k3 a few); beyond this the undistortion's polynomial is meaningless.
MAX_DISTORTION = 100.0


def camera_refusal(width: int, height: int, matrix, distortion) -> str | None:
    """Why a camera of ``width`` x ``height`` px with intrinsics ``matrix`` (3, 3) and plumb-bob
    ``distortion`` (5,) is refused (not a real pinhole camera of a size the agent can take), or None."""
    if not (1 <= width <= MAX_CAMERA_SIDE and 1 <= height <= MAX_CAMERA_SIDE) or width * height > MAX_CAMERA_PIXELS:
        return (f"camera size: {width} x {height} px is outside 1..{MAX_CAMERA_SIDE} a side and "
                f"{MAX_CAMERA_PIXELS} pixels")
    k, d = np.asarray(matrix, np.float64), np.asarray(distortion, np.float64)
    if k.shape != (3, 3) or d.shape != (5,) or not (np.all(np.isfinite(k)) and np.all(np.isfinite(d))):
        return "camera intrinsics: a 3 x 3 matrix and 5 distortion coefficients, all finite"
    low, high = (bound * width for bound in FOCAL_PER_WIDTH)
    if not (low <= k[0, 0] <= high and low <= k[1, 1] <= high):
        return (f"camera focal length: fx {k[0, 0]:.3g}, fy {k[1, 1]:.3g} px must be within {FOCAL_PER_WIDTH[0]:g}"
                f"-{FOCAL_PER_WIDTH[1]:g} times the width ({low:.3g}-{high:.3g} px)")
    if not (0 <= k[0, 2] <= width and 0 <= k[1, 2] <= height):
        return f"camera principal point: ({k[0, 2]:.3g}, {k[1, 2]:.3g}) is outside the {width} x {height} image"
    if abs(k[0, 1]) > k[0, 0] or np.any(k[1, 0] != 0) or not np.allclose(k[2], [0.0, 0.0, 1.0]):
        return "camera matrix: not [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with |s| <= fx"
    if np.abs(d).max() > MAX_DISTORTION:
        return f"camera distortion: coefficients within {MAX_DISTORTION:g}, got {np.abs(d).max():.3g}"
    return None
