"""What a robot asks the matcher: its camera's edge pixels on the map's cylinder, and a window.

Producers (``robot_agent``) and consumers (``matcher_worker``) share these types: a
:class:`fleet.wire.LocalizeRequest` carries one :class:`EdgeQuery` as it is (its ``query``), which
the wire protocol writes as arrays and header fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.panorama import TWO_PI

# An edge pixel's orientation, which the matcher's default score matches channel by channel:
# near-vertical in the image (door frames, wall corners: upright on a level camera), every other
# direction, or not known (a client that sends none), which scores against either channel.
VERTICAL, OTHER, ANY_ORIENTATION = 0, 1, 2


@dataclass(frozen=True)
class EdgeQuery:
    """Edge pixels of one camera frame on the map's cylinder.

    Attributes:
        rows: (N,) int16 panorama rows in ``[0, H)``.
        offsets: (N,) int16 column offsets from the camera's optical axis
            (right positive); the pair ``(rows[i], offsets[i])`` is unique.
        edge_fraction: edge pixels over image pixels, before projection.
        yaw_offset_rad: camera yaw relative to the robot's +x (the mount).
        orientation: (N,) uint8 :data:`VERTICAL`, :data:`OTHER` or :data:`ANY_ORIENTATION` per
            edge; None: not known for any.
    """

    rows: np.ndarray
    offsets: np.ndarray
    edge_fraction: float
    yaw_offset_rad: float = 0.0
    orientation: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.rows.shape != self.offsets.shape or self.rows.ndim != 1:
            raise ValueError(f"rows and offsets must be equal 1-D arrays, got {self.rows.shape} and {self.offsets.shape}")
        if self.orientation is not None:
            if self.orientation.shape != self.rows.shape:
                raise ValueError(f"orientation must be ({self.size},), got {self.orientation.shape}")
            if self.size and int(np.max(self.orientation)) > ANY_ORIENTATION:
                raise ValueError(f"orientation values must be 0, 1 or 2, got up to {int(np.max(self.orientation))}")

    def orientations(self) -> np.ndarray:
        """(N,) int32 orientation of every edge, :data:`ANY_ORIENTATION` where not known."""
        if self.orientation is None:
            return np.full(self.size, ANY_ORIENTATION, np.int32)
        return self.orientation.astype(np.int32)

    @property
    def size(self) -> int:
        return int(self.rows.shape[0])


@dataclass(frozen=True)
class SearchWindow:
    """The narrowed search of Eq. 18: templates within ``m_d`` of (x, y), yaw within ``m_theta``."""

    x: float
    y: float
    yaw: float
    m_d: float
    m_theta: float

    def __post_init__(self) -> None:
        values = (self.x, self.y, self.yaw, self.m_d, self.m_theta)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"search window values must be finite, got {values}")
        if self.m_d < 0 or self.m_theta < 0:
            raise ValueError(f"m_d and m_theta must not be negative, got {self.m_d}, {self.m_theta}")

    def template_mask(self, positions: np.ndarray) -> np.ndarray:
        """(N,) bool: templates at ``positions`` (N, 2) inside the window (Eq. 18)."""
        return (np.abs(positions[:, 0] - self.x) <= self.m_d) & (np.abs(positions[:, 1] - self.y) <= self.m_d)

    def shift_range(self, width: int) -> tuple[int, int]:
        """``(first column, count)`` of the optical-axis columns with |wrap(yaw - yaw_c)| <= m_theta.

        Columns run clockwise: yaw ``theta`` is column ``-theta W / (2 pi)``.
        """
        half = self.m_theta * width / TWO_PI
        if 2 * half + 1 >= width:
            return 0, width
        centre = -(self.yaw % TWO_PI) * width / TWO_PI  # wrapped first: any finite yaw has a column
        first = math.ceil(centre - half - 1e-9)
        last = math.floor(centre + half + 1e-9)
        if last < first:  # narrower than a column (m_theta near 0): the nearest column, not none
            first = last = round(centre)
        return first % width, last - first + 1
