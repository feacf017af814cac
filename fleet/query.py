"""What a robot asks the matcher: its camera's edge pixels on the map's cylinder, and a window.

Producers (``robot_agent``) and consumers (``matcher_worker``) share these types: a
:class:`fleet.wire.LocalizeRequest` carries one :class:`EdgeQuery` as it is (its ``query``), which
the wire protocol writes as arrays and header fields.

A query need not be one frame: :func:`stitch_queries` joins the frames of a turn in place, or of
several cameras on one robot, into one query up to the full 360 degrees of the templates. The
matcher scores any width alike (offsets wrap around the cylinder), so look-alike rooms that one
70 degree frame cannot tell apart are told apart by the whole view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.panorama import TWO_PI, wrap_angle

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

    def columns_covered(self, width: int) -> int:
        """How many of the cylinder's ``width`` columns hold at least one of its edges."""
        return int(np.unique(np.mod(self.offsets.astype(np.int64), width)).size)


ALIGN_MIN_MATCHES = 20  # edges that must land on the frames before for a yaw to be refined
ALIGN_MIN_CONTRAST = 1.3  # ... and that many times the typical count over the searched shifts
ALIGN_MIN_PEAK_RATIO = 1.25  # ... and that many times the best count 3 or more columns away (one clear peak)
ALIGN_MIN_OVERLAP_DEG = 5.0  # ... where odometry says the frame overlaps those before by this much at least


def aligned_yaws(queries: list[EdgeQuery], body_yaws_rad, width: int, *, search_deg: float = 10.0) -> np.ndarray:
    """(F,) the body yaws of a turn's frames refined by their overlap: odometry's yaw corrected.

    Wheel odometry turning in place is off by a few percent of the turn (a 2 % scale error is 6
    degrees over a full turn, six times the templates' dilation), so the frames are registered as a
    panorama stitcher does: in capture order, each frame's column shift is searched within
    ``search_deg`` of where odometry (and the corrections so far) put it, for the most of its edges
    landing within a pixel of the edges of the frames placed before it (the last ones close the
    loop on the first). A frame whose best shift is not clear (fewer than :data:`ALIGN_MIN_MATCHES`
    edges, not :data:`ALIGN_MIN_CONTRAST` times the typical count, or a rival peak within
    :data:`ALIGN_MIN_PEAK_RATIO` of it: a repeated texture, or too little overlap), and one that odometry
    says overlaps the frames before by less than :data:`ALIGN_MIN_OVERLAP_DEG` (a busy view's edges
    coincide somewhere by chance), keep odometry's step. The
    first frame keeps its yaw: the refined yaws are relative to it as odometry's were.

    Args:
        queries: (F,) the frames' queries in capture order.
        body_yaws_rad: (F,) odometry's body yaw at each frame.
        width: the map's panorama width ``W``.
        search_deg: how far odometry's yaw may be off, frame by frame (0: keep odometry's).
    """
    yaws = np.asarray(body_yaws_rad, np.float64).reshape(-1).copy()
    if len(yaws) != len(queries):
        raise ValueError(f"aligning needs one body yaw per frame, got {len(queries)} frames and {len(yaws)} yaws")
    if not np.all(np.isfinite(yaws)) or not math.isfinite(search_deg) or search_deg < 0:
        raise ValueError(f"body yaws and search_deg must be finite (search_deg >= 0), got {yaws.tolist()}, {search_deg}")
    per_column = TWO_PI / width
    radius = int(round(math.radians(search_deg) / per_column))
    if radius == 0 or len(queries) < 2:
        return yaws
    height = 1 + max((int(q.rows.max()) for q in queries if q.size), default=0)
    # Where the frames placed so far have an edge, and within a pixel of one (a row above and below
    # the panorama: the 3 x 3 neighbourhood never wraps rows). A shift scores both: the near hits
    # make the peak, the exact ones its centre.
    exact = np.zeros((height + 2, width), bool)
    near = np.zeros((height + 2, width), bool)
    seen = np.zeros(width, bool)  # the columns the placed frames span
    min_overlap = math.radians(ALIGN_MIN_OVERLAP_DEG) / per_column

    def columns(q: EdgeQuery, yaw: float) -> np.ndarray:
        return np.mod(q.offsets.astype(np.int64) - int(round((yaw + q.yaw_offset_rad) / per_column)), width)

    def span(q: EdgeQuery, yaw: float) -> np.ndarray:
        """The columns between the frame's outermost edges."""
        first = int(q.offsets.min()) - int(round((yaw + q.yaw_offset_rad) / per_column))
        return np.mod(np.arange(first, first + int(q.offsets.max()) - int(q.offsets.min()) + 1), width)

    def place(q: EdgeQuery, yaw: float) -> None:
        c, r = columns(q, yaw), q.rows.astype(np.int64) + 1
        seen[span(q, yaw)] = True
        exact[r, c] = True
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                near[r + dr, np.mod(c + dc, width)] = True

    correction = 0.0  # radians: how far odometry had drifted by the last frame registered
    first = True
    trials = np.arange(-radius, radius + 1)
    for j, q in enumerate(queries):
        guess = yaws[j] + correction
        if q.size and not first and seen[span(q, guess)].sum() >= min_overlap:
            c, r = columns(q, guess), q.rows.astype(np.int64) + 1
            # Column c at yaw (guess + k step) moves to c - k: count hits for every trial k at once.
            where = (r[None, :], np.mod(c[None, :] - trials[:, None], width))
            hits = near[where].sum(axis=1)
            best = int(np.argmax(hits + exact[where].sum(axis=1)))
            rival = hits[np.abs(trials - trials[best]) >= 3].max(initial=0)
            if (hits[best] >= ALIGN_MIN_MATCHES and hits[best] >= ALIGN_MIN_CONTRAST * max(float(np.median(hits)), 1.0)
                    and hits[best] >= ALIGN_MIN_PEAK_RATIO * rival):
                guess += trials[best] * per_column
                correction = guess - yaws[j]
        yaws[j] = guess
        if q.size:
            place(q, guess)
            first = False
    return yaws


def stitch_queries(queries: list[EdgeQuery], body_yaws_rad, width: int, *, reference: int = -1,
                   min_edge_fraction: float = 0.0) -> EdgeQuery:
    """Frames of one place (a turn in place, several cameras, or both) -> one wider query.

    Each frame's edges move along the cylinder by the yaw between its camera and the reference
    frame's camera: ``(body_yaws_rad[j] + queries[j].yaw_offset_rad) - (the same of the reference)``,
    ``-delta W / (2 pi)`` columns (columns grow clockwise), rounded, and wrap into ``[-W/2, W/2)``.
    Where views overlap (neighbouring frames, a turn past 360 degrees) each column is taken from
    the frame whose axis is nearest (a seam halfway between axes, as a panorama stitcher cuts), so
    an edge seen twice counts once even where the yaws are a few columns off; a pixel that two
    frames still share counts once, with the first frame's orientation. The result reads like the
    reference frame's query: the matcher's yaw is the body's at the reference frame.

    Args:
        queries: each frame's query (``yaw_offset_rad``: its camera's mount on the body).
        body_yaws_rad: (F,) the body's yaw at each frame's capture, in any one frame (odometry's).
        width: the map's panorama width ``W``.
        reference: the frame whose pose the stitched query asks for (default the last, the newest).
        min_edge_fraction: a frame below it adds nothing (the edge rule, frame by frame).

    Returns:
        An :class:`EdgeQuery` with offsets relative to the reference camera's axis, its
        ``yaw_offset_rad``, ``edge_fraction`` the mean of the frames that count, and an
        orientation when every counted frame has one.

    Raises:
        ValueError: no frames, ``body_yaws_rad`` of another length, or no frame passes the edge rule.
    """
    yaws = np.asarray(body_yaws_rad, np.float64).reshape(-1)
    if not queries or len(yaws) != len(queries):
        raise ValueError(f"stitching needs one body yaw per frame, got {len(queries)} frames and {len(yaws)} yaws")
    if not np.all(np.isfinite(yaws)):
        raise ValueError(f"body yaws must be finite, got {yaws.tolist()}")
    if width < 1:
        raise ValueError(f"width must be positive, got {width}")
    base = queries[reference]
    base_yaw = float(yaws[reference]) + base.yaw_offset_rad
    counted = [j for j, q in enumerate(queries) if q.edge_fraction >= min_edge_fraction]
    if not counted:
        raise ValueError(f"no frame has {min_edge_fraction * 100:.2f} % edge pixels or more")
    # The reference frame first: its edges keep their exact offsets and orientations.
    ref = reference % len(queries)
    order = ([ref] if ref in counted else []) + [j for j in counted if j != ref]
    rows, offsets, orientation, owner = [], [], [], []
    oriented = all(queries[j].orientation is not None for j in order)
    shifts = np.array([int(round(-wrap_angle(float(yaws[j]) + queries[j].yaw_offset_rad - base_yaw) * width / TWO_PI))
                       for j in order])
    for k, j in enumerate(order):
        q = queries[j]
        rows.append(q.rows.astype(np.int64))
        offsets.append(np.mod(q.offsets.astype(np.int64) + shifts[k] + width // 2, width) - width // 2)
        owner.append(np.full(q.size, k))
        if oriented:
            orientation.append(q.orientation)
    rows, offsets, owner = np.concatenate(rows), np.concatenate(offsets), np.concatenate(owner)
    # Columns from the view whose axis is nearest: overlaps are cut at a seam (on the seam itself
    # both views keep theirs, and a pixel both have counts once below).
    distance = np.abs(np.mod(offsets[:, None] - shifts[None, :] + width // 2, width) - width // 2)
    seamed = np.flatnonzero(distance[np.arange(len(owner)), owner] <= distance.min(axis=1))
    rows, offsets = rows[seamed], offsets[seamed]
    _, first = np.unique(rows * (2 * width) + (offsets + width), return_index=True)
    first.sort()  # np.unique keeps the first occurrence of each pixel: the reference frame's, then in order
    return EdgeQuery(
        rows=rows[first].astype(np.int16),
        offsets=offsets[first].astype(np.int16),
        edge_fraction=float(np.mean([queries[j].edge_fraction for j in order])),
        yaw_offset_rad=base.yaw_offset_rad,
        orientation=np.concatenate(orientation)[seamed][first].astype(np.uint8) if oriented else None,
    )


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
