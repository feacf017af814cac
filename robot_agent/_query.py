"""Camera frame -> edge query: Canny edges, undistorted, projected onto the map's cylinder."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fleet.panorama import Cylinder, pixels2cylinder
from fleet.query import EdgeQuery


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


def edge_image(image: np.ndarray, size: tuple[int, int], *, canny_low: float, canny_high: float) -> np.ndarray:
    """(h, w) uint8 Canny edges (255) of a frame, converted to grayscale and resized to ``size`` (w, h)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"camera frames must be uint8, got {image.dtype}")
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return cv2.Canny(image, canny_low, canny_high)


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
    edges = edge_image(image, (camera.width, camera.height), canny_low=canny_low, canny_high=canny_high)
    v, u = np.nonzero(edges)
    fraction = len(u) / edges.size
    if fraction < min_edge_fraction:
        raise TooFewEdges(fraction, min_edge_fraction)
    return pixels2query(np.column_stack([u, v]), camera, cylinder, edge_fraction=fraction)


def pixels2query(pixels: np.ndarray, camera: Camera, cylinder: Cylinder, *, edge_fraction: float) -> EdgeQuery:
    """(N, 2) distorted edge pixels ``(u, v)`` of ``camera`` -> deduplicated cylinder pixels."""
    points = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if np.any(camera.distortion):
        # undistortPoints returns normalized coordinates; P = K maps them back to pixels.
        points = cv2.undistortPoints(points[:, None, :], camera.matrix, camera.distortion, P=camera.matrix)[:, 0]
    rc = np.rint(pixels2cylinder(points, camera.matrix, cylinder, pitch_rad=camera.pitch_rad)).astype(np.int64)
    rc = rc[(rc[:, 0] >= 0) & (rc[:, 0] < cylinder.height)]
    rc = np.unique(rc, axis=0)
    return EdgeQuery(
        rows=rc[:, 0].astype(np.int16),
        offsets=rc[:, 1].astype(np.int16),
        edge_fraction=float(edge_fraction),
        yaw_offset_rad=camera.yaw_offset_rad,
    )
