"""Cylinder panorama geometry of panorama-VGM (paper Section II-B), in exact form.

Conventions:

* World frame: x, y on the floor in metres, z up; yaw counter-clockwise from +x.
* Camera frame: x right, y down, z forward (OpenCV). Pixel centres sit at
  integer ``(u, v)``; ``cx = (width - 1) / 2`` for a centred principal point.
* The cylinder has radius ``R`` pixels and ``W`` columns by ``H`` rows.
  Column ``c`` looks at world azimuth ``a = -2 pi c / W`` (columns grow
  clockwise, as image columns grow to the right). Row ``r`` has height
  ``y = r + 0.5 - H / 2`` (positive down), elevation ``atan(-y / R)``.
  Continuous rows and columns are returned; ``round()`` gives the pixel.
* A camera ray ``d`` lands at column offset ``R atan2(d_x, d_z)`` from the
  optical axis and at height ``R d_y / hypot(d_x, d_z)``.
* A camera with yaw ``theta`` has its optical axis at column
  ``(-theta W / (2 pi)) mod W``.

The paper's Eqs. 8-9 and 15-16 are these forms in normalized units; the
radius used for matching is always the map's (Eq. 13), so any camera maps onto
any map. Every function is pure numpy and vectorised; shapes are in the
docstrings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(angle):
    """``angle`` (radians; a float or an array of any shape) wrapped into [-pi, pi), same shape.

    A float gives a float, an array an array: the one angle wrapper of every package.
    """
    wrapped = (np.asarray(angle, dtype=float) + math.pi) % TWO_PI - math.pi
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def compose_pose(a, b) -> np.ndarray:
    """(3,) ``a * b`` of two planar poses ``(x, y, yaw)``: ``b``, given in ``a``'s frame, in ``a``'s parent's."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2])])


def invert_pose(a) -> np.ndarray:
    """(3,) the inverse of the planar pose ``a``: ``compose_pose(a, invert_pose(a))`` is the identity."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-(c * a[0] + s * a[1]), s * a[0] - c * a[1], wrap_angle(-a[2])])


def relative_pose(a, b) -> np.ndarray:
    """(3,) the planar pose ``b`` in the frame of ``a`` (both in one frame): ``invert_pose(a) * b``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[2] - a[2])])


def reference_radius(width_px: int, hfov_rad: float) -> float:
    """R' of the reference camera (Eq. 4): ``w / (2 sin(phi / 2))`` pixels."""
    if not 0.0 < hfov_rad < math.pi:
        raise ValueError(f"hfov_rad must be in (0, pi), got {hfov_rad}")
    return width_px / (2.0 * math.sin(hfov_rad / 2.0))


def panorama_width(reference_radius_px: float) -> int:
    """W = INT(2 pi R') (Eq. 12), the template panorama's columns."""
    return int(TWO_PI * reference_radius_px)


def panorama_radius(width_px: int) -> float:
    """R = W / (2 pi) (Eq. 13), the radius after quantizing the width."""
    return width_px / TWO_PI


def query_panorama_width(hfov_rad: float, reference_radius_px: float) -> int:
    """w_pq = INT(phi R') (Eq. 5), the columns a query image covers."""
    return int(hfov_rad * reference_radius_px)


def query_panorama_radius(query_width_px: int, hfov_rad: float) -> float:
    """R_pq = w_pq / phi (Eq. 6)."""
    return query_width_px / hfov_rad


def quantization_ratio(reference_radius_px: float, radius_px: float) -> float:
    """alpha = R' / R (Eqs. 10 and 17)."""
    return reference_radius_px / radius_px


def focal_length(width_px: int, hfov_rad: float) -> float:
    """f = w / (2 tan(phi / 2)) (Eq. 3) of a pinhole camera."""
    return width_px / (2.0 * math.tan(hfov_rad / 2.0))


def intrinsics(width_px: int, height_px: int, hfov_rad: float) -> np.ndarray:
    """(3, 3) pinhole matrix with square pixels and a centred principal point."""
    f = focal_length(width_px, hfov_rad)
    return np.array(
        [[f, 0.0, (width_px - 1) / 2.0], [0.0, f, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


@dataclass(frozen=True)
class Cylinder:
    """The panorama cylinder of a map: ``width`` x ``height`` pixels of radius ``radius``."""

    reference_radius: float  # R' (Eq. 4, 11)
    width: int  # W (Eq. 12)
    radius: float  # R (Eq. 13)
    height: int  # H = h_bq (Eq. 7)

    @classmethod
    def from_camera(cls, width_px: int, height_px: int, hfov_rad: float) -> "Cylinder":
        """The cylinder that a ``width_px`` x ``height_px`` camera of ``hfov_rad`` defines."""
        r_prime = reference_radius(width_px, hfov_rad)
        w = panorama_width(r_prime)
        return cls(reference_radius=r_prime, width=w, radius=panorama_radius(w), height=height_px)

    @property
    def alpha(self) -> float:
        return quantization_ratio(self.reference_radius, self.radius)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)


def column2azimuth(column: np.ndarray, width: int) -> np.ndarray:
    """World azimuth (rad) that panorama ``column`` (continuous) looks at."""
    return -TWO_PI * np.asarray(column, dtype=np.float64) / width


def azimuth2column(azimuth: np.ndarray, width: int) -> np.ndarray:
    """Continuous column in ``[0, W)`` that looks at world ``azimuth`` (rad)."""
    return np.mod(-np.asarray(azimuth, dtype=np.float64) * width / TWO_PI, width)


yaw2column = azimuth2column  # a camera's optical axis column is the column of its yaw
column2yaw = column2azimuth


def row2height(row: np.ndarray, height: int) -> np.ndarray:
    """Cylinder height ``y`` (px, positive down) of continuous ``row``."""
    return np.asarray(row, dtype=np.float64) + 0.5 - height / 2.0


def height2row(y: np.ndarray, height: int) -> np.ndarray:
    """Continuous row of cylinder height ``y`` (px, positive down)."""
    return np.asarray(y, dtype=np.float64) - 0.5 + height / 2.0


def cylinder_directions(cylinder: Cylinder) -> np.ndarray:
    """(H, W, 3) unit world-frame ray directions of every panorama pixel at yaw 0.

    The template of a position is the panorama seen by a level camera at that
    position: pixel ``(r, c)`` looks along azimuth ``column2azimuth(c)`` with
    elevation ``atan(-y / R)``.
    """
    a = column2azimuth(np.arange(cylinder.width), cylinder.width)
    y = row2height(np.arange(cylinder.height), cylinder.height)
    d = np.empty(cylinder.shape + (3,))
    d[..., 0] = cylinder.radius * np.cos(a)[None, :]
    d[..., 1] = cylinder.radius * np.sin(a)[None, :]
    d[..., 2] = -y[:, None]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def pitch2rotation(pitch_rad: float) -> np.ndarray:
    """(3, 3) rotation taking rays of a camera pitched up by ``pitch_rad`` to a level camera."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    # About the camera x axis (right); y points down, so looking up turns +z towards -y.
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rays2cylinder(rays: np.ndarray, radius: float, height: int) -> np.ndarray:
    """Level-camera rays -> cylinder ``(row, column offset)``.

    Args:
        rays: (N, 3) directions in a level camera frame (x right, y down, z forward).
        radius: cylinder radius R (px).
        height: cylinder rows H.

    Returns:
        (N, 2) continuous row and column offset from the optical axis (px, right positive).
    """
    rays = np.asarray(rays, dtype=np.float64)
    horizontal = np.hypot(rays[:, 0], rays[:, 2])
    offset = radius * np.arctan2(rays[:, 0], rays[:, 2])
    y = radius * rays[:, 1] / horizontal
    return np.stack([height2row(y, height), offset], axis=1)


def pixels2rays(pixels: np.ndarray, camera_matrix: np.ndarray) -> np.ndarray:
    """(N, 2) undistorted pixels ``(u, v)`` -> (N, 3) rays ``((u-cx)/fx, (v-cy)/fy, 1)``."""
    pixels = np.asarray(pixels, dtype=np.float64)
    k = np.asarray(camera_matrix, dtype=np.float64)
    rays = np.ones((len(pixels), 3))
    rays[:, 0] = (pixels[:, 0] - k[0, 2]) / k[0, 0]
    rays[:, 1] = (pixels[:, 1] - k[1, 2]) / k[1, 1]
    return rays


def pixels2cylinder(
    pixels: np.ndarray,
    camera_matrix: np.ndarray,
    cylinder: Cylinder,
    *,
    pitch_rad: float = 0.0,
) -> np.ndarray:
    """The query projection (Eqs. 1-10): undistorted camera pixels -> cylinder.

    Args:
        pixels: (N, 2) ``(u, v)``, lens distortion already removed.
        camera_matrix: (3, 3) intrinsics of the camera that took them.
        cylinder: the map's cylinder (its radius, not the camera's, is used).
        pitch_rad: camera pitch, positive up; rays are levelled first.

    Returns:
        (N, 2) continuous ``(row, column offset)``; add the optical axis column
        of the camera's yaw to get panorama columns.
    """
    rays = pixels2rays(pixels, camera_matrix)
    if pitch_rad:
        rays = rays @ pitch2rotation(pitch_rad).T
    return rays2cylinder(rays, cylinder.radius, cylinder.height)


def camera_rotation(yaw_rad: float, pitch_rad: float = 0.0) -> np.ndarray:
    """(3, 3) rotation camera frame -> world frame of a camera with ``yaw`` and ``pitch``.

    At yaw 0 and pitch 0 the camera looks along world +x: camera z = world x,
    camera x = world -y, camera y = world -z.
    """
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return yaw @ level @ pitch2rotation(pitch_rad)


def world2camera(points: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> camera frame, for a camera at ``position`` (3,) with ``rotation`` (3, 3)."""
    return (np.asarray(points, dtype=np.float64) - position) @ rotation


def camera2pixels(points: np.ndarray, camera_matrix: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points (z > 0) -> (N, 2) pixels through a pinhole."""
    p = np.asarray(points, dtype=np.float64)
    k = np.asarray(camera_matrix, dtype=np.float64)
    return np.stack(
        [k[0, 0] * p[:, 0] / p[:, 2] + k[0, 2], k[1, 1] * p[:, 1] / p[:, 2] + k[1, 2]], axis=1
    )


def world2cylinder(points: np.ndarray, position: np.ndarray, cylinder: Cylinder) -> np.ndarray:
    """The direct cylinder ray: (N, 3) world points -> (N, 2) continuous ``(row, column)``.

    ``position`` (3,) is the cylinder's centre (the camera's optical centre).
    """
    d = np.asarray(points, dtype=np.float64) - position
    horizontal = np.hypot(d[:, 0], d[:, 1])
    column = azimuth2column(np.arctan2(d[:, 1], d[:, 0]), cylinder.width)
    y = -cylinder.radius * d[:, 2] / horizontal
    return np.stack([height2row(y, cylinder.height), column], axis=1)


# The four basic template images (Eqs. 11-17): 90-degree pinhole views whose
# edges touch the cylinder, looking at columns 0, W/4, W/2 and 3W/4.
BASIC_VIEWS = 4
BASIC_HFOV = math.pi / 2.0


def basic_view_yaws() -> np.ndarray:
    """(4,) yaw of each basic template view: columns 0, W/4, W/2, 3W/4."""
    return -np.arange(BASIC_VIEWS) * BASIC_HFOV


def basic_view_camera(cylinder: Cylinder) -> tuple[int, int, np.ndarray]:
    """``(width, height, K)`` of a basic template view (Eq. 14: ``w_bt = sqrt(2) R``).

    The focal length is exact (``R / sqrt(2)``); the width is rounded up so the
    view reaches the cylinder at its borders, and the height covers the
    panorama rows there, where the view is magnified most (``H``).
    """
    focal = 2.0 * math.sin(BASIC_HFOV / 2.0) * cylinder.radius / (2.0 * math.tan(BASIC_HFOV / 2.0))
    width = int(math.ceil(math.sqrt(2.0) * cylinder.radius)) + 2
    height = cylinder.height + 2
    k = np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return width, height, k


def basic_views2panorama(views: np.ndarray, cylinder: Cylinder) -> np.ndarray:
    """Four basic template images -> one panorama template (Eqs. 15-17).

    Each view pixel is carried to the panorama by Eqs. 15-16 (the pixel's ray
    onto the cylinder), and each panorama pixel also takes the nearest pixel
    of the view whose 90 degrees contain its azimuth; where both land, the
    larger value wins. The view is finer than the panorama towards its sides
    and coarser at its centre, so either mapping alone would drop or break
    one-pixel edges.

    Args:
        views: (4, h, w) images from :func:`basic_view_camera` at the yaws of
            :func:`basic_view_yaws`.

    Returns:
        (H, W) panorama of the views' dtype.
    """
    width, height, k = basic_view_camera(cylinder)
    if views.shape[0] != BASIC_VIEWS or views.shape[1:] != (height, width):
        raise ValueError(f"views must be (4, {height}, {width}), got {views.shape}")
    quarter = cylinder.width / BASIC_VIEWS
    # Inverse: panorama pixel -> nearest view pixel.
    columns = np.arange(cylinder.width, dtype=np.float64)
    view = np.mod(np.floor(columns / quarter + 0.5), BASIC_VIEWS).astype(np.int64)
    offset = columns - view * quarter
    offset -= cylinder.width * np.round(offset / cylinder.width)  # wrap into [-W/2, W/2)
    dx = np.tan(offset * TWO_PI / cylinder.width)
    y = row2height(np.arange(cylinder.height), cylinder.height)
    u = k[0, 2] + k[0, 0] * dx
    v = k[1, 2] + k[1, 1] * (y[:, None] * np.hypot(dx, 1.0)[None, :] / cylinder.radius)
    ui = np.clip(np.rint(u), 0, width - 1).astype(np.int64)
    vi = np.clip(np.rint(v), 0, height - 1).astype(np.int64)
    out = views[view[None, :], vi, ui[None, :]]
    # Forward (Eqs. 15-16): view pixel -> its ray on the cylinder.
    vv, uu = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    rc = rays2cylinder(pixels2rays(np.column_stack([uu.ravel(), vv.ravel()]), k), cylinder.radius, cylinder.height)
    in_sector = np.abs(rc[:, 1]) <= quarter / 2.0
    row = np.rint(rc[in_sector, 0]).astype(np.int64)
    in_rows = (row >= 0) & (row < cylinder.height)
    for index in range(BASIC_VIEWS):
        col = np.mod(np.rint(index * quarter + rc[in_sector, 1]), cylinder.width).astype(np.int64)
        values = views[index].ravel()[in_sector]
        np.maximum.at(out, (row[in_rows], col[in_rows]), values[in_rows])
    return out
