"""Camera frame -> edge query: Canny edges, undistorted, projected onto the map's cylinder."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fleet.panorama import Cylinder, pixels2cylinder
from fleet.query import OTHER, VERTICAL, EdgeQuery

# An edge is near-vertical when its image gradient runs across it: |gx| > 2 |gy|, within about
# 27 degrees of upright. A level camera keeps vertical lines vertical on the map's cylinder.
VERTICAL_GRADIENT_RATIO = 2.0


class TooFewEdges(ValueError):
    """The frame has fewer edge pixels than the minimum (paper Table IV: 2.5 %)."""

    def __init__(self, fraction: float, minimum: float):
        super().__init__(f"too_few_edges: {fraction * 100:.2f} % edge pixels, at least {minimum * 100:.2f} % needed")
        self.fraction = fraction
        self.minimum = minimum


@dataclass(frozen=True)
class Camera:
    """A robot camera: image size, intrinsics, distortion (OpenCV's k1 k2 p1 p2 k3) and mount."""

    width: int
    height: int
    matrix: np.ndarray  # (3, 3)
    distortion: np.ndarray  # (5,)
    pitch_rad: float = 0.0
    yaw_offset_rad: float = 0.0


def _gray(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"camera frames must be uint8, got {image.dtype}")
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image


def edge_image(image: np.ndarray, size: tuple[int, int], *, canny_low: float, canny_high: float) -> np.ndarray:
    """(h, w) uint8 Canny edges (255) of a frame, converted to grayscale and resized to ``size`` (w, h)."""
    return cv2.Canny(_gray(image, size), canny_low, canny_high)


def edge_pixels(image: np.ndarray, size: tuple[int, int], *, canny_low: float, canny_high: float
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """A frame's Canny edge pixels and their orientations.

    Returns:
        ``pixels`` (N, 2) int ``(u, v)``, ``orientation`` (N,) uint8 (:data:`fleet.query.VERTICAL`
        where the Sobel gradient has |gx| > 2 |gy|, else :data:`fleet.query.OTHER`), and the edge
        pixels' share of the image.
    """
    gray = _gray(image, size)
    edges = cv2.Canny(gray, canny_low, canny_high)
    v, u = np.nonzero(edges)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)[v, u]
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)[v, u]
    orientation = np.where(np.abs(gx) > VERTICAL_GRADIENT_RATIO * np.abs(gy), VERTICAL, OTHER).astype(np.uint8)
    return np.column_stack([u, v]), orientation, len(u) / edges.size


def edge_query(
    image: np.ndarray,
    camera: Camera,
    cylinder: Cylinder,
    *,
    canny_low: float = 50.0,
    canny_high: float = 110.0,
    min_edge_fraction: float = 0.025,
) -> EdgeQuery:
    """A camera frame -> its edge pixels on the map's cylinder (paper Section II-B).

    The frame is brought to the camera's calibrated size, Canny runs with the
    paper's thresholds (Table I), the edge pixels are undistorted with the
    camera's intrinsics, projected onto the cylinder (Eqs. 1-10), rounded to
    panorama pixels and deduplicated.

    Raises:
        TooFewEdges: below ``min_edge_fraction`` edge pixels (Table IV).
    """
    pixels, orientation, fraction = edge_pixels(image, (camera.width, camera.height), canny_low=canny_low,
                                                canny_high=canny_high)
    if fraction < min_edge_fraction:
        raise TooFewEdges(fraction, min_edge_fraction)
    return pixels2query(pixels, camera, cylinder, edge_fraction=fraction, orientation=orientation)


def pixels2query(pixels: np.ndarray, camera: Camera, cylinder: Cylinder, *, edge_fraction: float,
                 orientation: np.ndarray | None = None) -> EdgeQuery:
    """(N, 2) distorted edge pixels ``(u, v)`` of ``camera`` -> deduplicated cylinder pixels.

    ``orientation`` (N,), if given, goes with its pixels; where several land on one cylinder
    pixel, the first one's (in image order) is kept.
    """
    points = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if np.any(camera.distortion):
        # undistortPoints returns normalized coordinates; P = K maps them back to pixels.
        points = cv2.undistortPoints(points[:, None, :], camera.matrix, camera.distortion, P=camera.matrix)[:, 0]
    rc = np.rint(pixels2cylinder(points, camera.matrix, cylinder, pitch_rad=camera.pitch_rad)).astype(np.int64)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < cylinder.height)
    rc = rc[inside]
    rc, first = np.unique(rc.reshape(-1, 2), axis=0, return_index=True)
    return EdgeQuery(
        rows=rc[:, 0].astype(np.int16),
        offsets=rc[:, 1].astype(np.int16),
        edge_fraction=float(edge_fraction),
        yaw_offset_rad=camera.yaw_offset_rad,
        orientation=None if orientation is None else np.asarray(orientation, np.uint8)[inside][first],
    )


CAMERA_KEYS = {
    "width": int, "height": int, "fx": float, "fy": float, "cx": float, "cy": float,
    "k1": float, "k2": float, "p1": float, "p2": float, "k3": float, "mount_height_m": float,
}
CAMERA_OPTIONAL = {"pitch_deg": float, "yaw_offset_deg": float}


MOUNT_HEIGHT_TOLERANCE_M = 0.02


def check_mount_height(mount_height_m: float, db, *, source: str) -> None:
    """Refuses a camera mounted more than 2 cm from the height the map ``db`` was rendered for.

    Templates are panoramas at the map's camera height: 5 cm off moves the horizon's rows about
    ``R * 0.05 / 3`` = 4.6 px at 3 m on the default cylinder, nearly the whole dilation radius,
    so such a camera's edges land beside the template's everywhere.

    Raises:
        ValueError: naming ``source``, both heights and what to do.
    """
    expected = float(db.meta["camera"]["mount_height_m"])
    off = float(mount_height_m) - expected
    if abs(off) > MOUNT_HEIGHT_TOLERANCE_M:
        shift = db.cylinder.radius * abs(off) / 3.0
        raise ValueError(
            f"{source}: the camera is mounted {mount_height_m:.3f} m above the floor, but map {db.map_id} was "
            f"rendered for {expected:.3f} m ({abs(off) * 100:.0f} cm off: rows {shift:.1f} px apart at 3 m). "
            f"Build the map for this camera ([camera] mount_height_m = {mount_height_m:g} in a -c preset) "
            "or correct mount_height_m in the calibration."
        )


def load_camera(path) -> tuple[Camera, float]:
    """Reads a ``camera.toml`` calibration: ``(camera, mount height in metres)``.

    Keys: width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3, mount_height_m;
    optional pitch_deg, yaw_offset_deg. A missing, unknown or mistyped key is a
    ValueError that names it.
    """
    import math
    import tomllib

    try:
        with open(path, "rb") as stream:
            values = tomllib.load(stream)
    except FileNotFoundError:
        raise ValueError(f"camera file {path} does not exist") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"camera file {path} is not valid TOML: {error}") from None
    known = CAMERA_KEYS | CAMERA_OPTIONAL
    for key in values:
        if key not in known:
            raise ValueError(f"{path}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    parsed = {}
    for key, kind in known.items():
        if key not in values:
            if key in CAMERA_KEYS:
                raise ValueError(f"{path}: missing key {key!r}")
            parsed[key] = 0.0
            continue
        value = values[key]
        ok = isinstance(value, int) if kind is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok or not math.isfinite(value):
            raise ValueError(f"{path}: {key} must be {'an integer' if kind is int else 'a finite number'}, got {value!r}")
        parsed[key] = kind(value)
    if parsed["width"] < 8 or parsed["height"] < 8 or parsed["fx"] <= 0 or parsed["fy"] <= 0:
        raise ValueError(f"{path}: width/height must be >= 8 px and fx, fy positive")
    matrix = np.array([[parsed["fx"], 0.0, parsed["cx"]], [0.0, parsed["fy"], parsed["cy"]], [0.0, 0.0, 1.0]])
    distortion = np.array([parsed[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    camera = Camera(parsed["width"], parsed["height"], matrix, distortion,
                    pitch_rad=math.radians(parsed["pitch_deg"]), yaw_offset_rad=math.radians(parsed["yaw_offset_deg"]))
    return camera, parsed["mount_height_m"]
