"""Hostile image files for the ``streams`` and ``ros2`` families of ``vgm fuzz``: a tiny JPEG or
PNG whose header declares a huge size (a decoder allocates what the header says), a real PNG of
zeros that inflates a thousandfold, and valid ones to start from.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

# Sizes a bomb's header declares: 1 GB of gray pixels (the 629-byte JPEG), a JPEG's
# largest side, and sizes just past the wire's 8192-pixel side.
DECLARED_SIZES = ((32768, 32767), (65535, 65535), (30000, 30000), (8193, 8193), (40000, 30000))
# Sides of the real PNG bombs: 64 MB, 268 MB and 537 MB of gray pixels from a few hundred KB.
PNG_BOMB_SIDES = (8192, 16384, 23170)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG frame headers SOF0..SOF15 (every marker C0..CF but DHT C4, JPG C8 and DAC CC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def pattern(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """A gray image of random blocks: edges for the agent's query, and a JPEG that stays small."""
    cells = rng.integers(0, 256, (max(1, height // 8 + 1), max(1, width // 8 + 1)), dtype=np.uint8)
    return np.ascontiguousarray(np.kron(cells, np.ones((8, 8), np.uint8))[:height, :width])


def jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """The JPEG file of ``image``."""
    import cv2

    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return data.tobytes()


def png(image: np.ndarray) -> bytes:
    """The PNG file of ``image``."""
    import cv2

    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def declaring(data: bytes, width: int, height: int) -> bytes:
    """The JPEG or PNG file ``data`` with its header (the first frame header; IHDR, its CRC
    recomputed) saying ``width`` x ``height``; the pixels stay as few as they were."""
    if data.startswith(_PNG_SIGNATURE):
        ihdr = struct.pack(">II", width, height) + data[24:29]
        return data[:8] + _chunk(b"IHDR", ihdr) + data[33:]
    at = 2
    while at + 4 <= len(data):
        marker, length = data[at + 1], int.from_bytes(data[at + 2:at + 4], "big")
        if marker in _SOF_MARKERS:
            return data[:at + 5] + struct.pack(">HH", height, width) + data[at + 9:]
        at += 2 + length
    raise ValueError("no frame header in this JPEG")


def png_bomb(side: int) -> bytes:
    """A real gray PNG of ``side`` x ``side`` zeros: a few hundred KB that decode to side**2 bytes."""
    packer = zlib.compressobj(9)
    row = b"\x00" * (side + 1)  # each row: filter type 0, then its pixels
    block = row * 64
    parts = [packer.compress(block) for _ in range(side // 64)]
    parts += [packer.compress(row * (side % 64)), packer.flush()]
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    return _PNG_SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", b"".join(parts)) + _chunk(b"IEND", b"")
