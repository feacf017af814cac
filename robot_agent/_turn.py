"""A turn in place as one query: the frames a robot without a pose gathers before it asks.

The templates are 360-degree panoramas and one 70-degree frame often fits several look-alike
rooms, so a searching robot turns in place (``relocalize.turn_rad_s``) until its frames cover
``relocalize.turn_deg`` of the view, then stitches them (:func:`fleet.query.aligned_yaws`,
:func:`fleet.query.stitch_queries`) into one query and asks one global search. Each frame is placed
by the body's yaw at its capture time, from the odometry the robot integrates meanwhile, refined by
the frames' overlap; the stitched query asks for the pose at the newest frame, whose capture time
it carries. Frames below the edge rule add nothing but their view still counts as turned through.
A body that moves more than :data:`MAX_TRANSLATION_M` starts the capture again: stitching holds
for a turn in place, where a view's edges only shift along the cylinder.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from fleet.config import RelocalizeConfig
from fleet.query import EdgeQuery, aligned_yaws, stitch_queries

from ._query import Camera

COVERAGE_BINS = 360  # the view is counted in whole degrees
ODOMETRY_HISTORY_S = 120.0  # how far back a frame's capture time may look up the body's yaw
OVERDUE_MARGIN_S = 5.0  # beyond a full turn's time at turn_rad_s
MAX_VIEW_FRAMES = 16  # a rolling view keeps at most this many, the newest (a slow turn sees much twice)
MAX_TRANSLATION_M = 0.1  # a 1 m away wall's edges move ~5 px on the default cylinder: still in the dilation


def horizontal_fov(camera: Camera) -> float:
    """The camera's horizontal field of view in radians, from its intrinsics."""
    fx, cx = float(camera.matrix[0, 0]), float(camera.matrix[0, 2])
    return math.atan2(cx + 0.5, fx) + math.atan2(camera.width - cx - 0.5, fx)


@dataclass
class StitchedQuery:
    """A turn's frames as one query, and what went into it (for the log and a replay)."""

    query: EdgeQuery
    capture_time_s: float  # the newest frame's: the pose the answer gives is the body's then
    frame_times_s: list[float] = field(default_factory=list)  # of the frames that count, in capture order
    odometry_yaws: list[float] = field(default_factory=list)  # the body's yaw at each, by odometry
    yaws: list[float] = field(default_factory=list)  # ... refined by the frames' overlap
    bare_frames: int = 0  # frames of the turn below the edge rule
    turned_since_rad: float = 0.0  # how far the body turned from the newest frame to the stitching

    def describe(self) -> dict:
        """The stitching in a log record's terms."""
        return {"frames": len(self.frame_times_s), "bare_frames": self.bare_frames,
                "frame_times_s": [float(t) for t in self.frame_times_s],
                "odometry_yaws": [float(v) for v in self.odometry_yaws], "yaws": [float(v) for v in self.yaws]}


class TurnCapture:
    """Gathers a turn in place's frames until they cover ``turn_deg`` of the view.

    Args:
        config: ``[relocalize]`` (``turn_deg``, ``stitch_search_deg``).
        cameras: the robot's cameras (a rig covers more of the view at each frame).
        width: the map's panorama width.
    """

    def __init__(self, config: RelocalizeConfig, cameras: list[Camera], width: int):
        self.config, self.width = config, int(width)
        self.cameras = list(cameras)
        self.fovs = [horizontal_fov(c) for c in self.cameras]
        self.yaw = 0.0  # the body's yaw by odometry since the capture began, unwrapped
        self.history: collections.deque[tuple[float, float]] = collections.deque()  # (time, yaw)
        self.restart()

    def restart(self) -> None:
        """Drops the frames gathered so far (the body moved away from where they were taken)."""
        self.covered = np.zeros(COVERAGE_BINS, bool)
        self.frames: list[tuple[float, float, EdgeQuery]] = []  # (time, odometry yaw, query) with edges
        self.bare_frames = 0
        self.moved_xy = np.zeros(2)  # the body's displacement since the restart (odometry, metres)
        self.started_s: float | None = None  # the first frame's time since the restart

    @property
    def wanted_deg(self) -> float:
        return min(float(self.config.turn_deg), 360.0)

    def moved(self, time_s: float, twist, dt: float) -> None:
        """The body moved at ``twist`` (vx, vy, omega) for ``dt`` up to ``time_s`` (an odometry sample)."""
        if dt > 0:
            # Where the body went, not how far it went: odometry's noise turning in place (a
            # centimetre a second either way) sums to nothing, not to a false 0.1 m in 10 s.
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            vx, vy = float(twist[0]), float(twist[1])
            self.moved_xy += np.array([c * vx - s * vy, s * vx + c * vy]) * dt
            self.yaw += float(twist[2]) * dt
            if math.hypot(*self.moved_xy) > MAX_TRANSLATION_M:
                self.restart()
        self.history.append((float(time_s), self.yaw))
        while self.history and self.history[0][0] < time_s - ODOMETRY_HISTORY_S:
            self.history.popleft()  # at 50 Hz, two minutes: a list's pop(0) would move 6,000 entries

    def yaw_at(self, time_s: float) -> float:
        """The body's odometry yaw at ``time_s`` (interpolated between samples; held past the ends)."""
        if not self.history:
            return self.yaw
        times, yaws = zip(*self.history)
        return float(np.interp(time_s, times, yaws))

    def add(self, time_s: float, queries: list[EdgeQuery | None]) -> None:
        """One frame per camera captured at ``time_s`` (None: below the edge rule)."""
        yaw = self.yaw_at(time_s)
        if self.started_s is None:
            self.started_s = float(time_s)
        for camera, fov, query in zip(self.cameras, self.fovs, queries):
            axis = math.degrees(yaw + camera.yaw_offset_rad)
            half = math.degrees(fov) / 2.0
            bins = np.arange(math.floor(axis - half), math.ceil(axis + half)) % COVERAGE_BINS
            self.covered[bins] = True
            if query is None:
                self.bare_frames += 1
            else:
                self.frames.append((float(time_s), yaw, query))

    def keep_last_turn(self) -> None:
        """Forgets the frames a full turn or more before the newest (a rolling view of the last turn:
        what a searching robot tests its places with, :class:`._search.Search`)."""
        if not self.frames:
            return
        newest = self.frames[-1][1]
        self.frames = [f for f in self.frames if abs(newest - f[1]) < 2 * math.pi - 1e-9][-MAX_VIEW_FRAMES:]

    @property
    def covered_deg(self) -> float:
        return float(self.covered.sum()) * 360.0 / COVERAGE_BINS

    def overdue(self, time_s: float) -> bool:
        """The view is still short of ``turn_deg`` well after a turn should have covered it (a base
        that does not turn, or no odometry: a camera alone): the search asks with single frames."""
        turn_s = 2 * math.pi / self.config.turn_rad_s
        return self.started_s is not None and time_s - self.started_s > turn_s + OVERDUE_MARGIN_S

    @property
    def done(self) -> bool:
        """The frames cover the view wanted (``turn_deg``); with ``turn_deg`` 0, any frame does."""
        return bool(self.frames or self.bare_frames) and self.covered_deg >= self.wanted_deg - 1e-9

    def stitched(self) -> StitchedQuery | None:
        """The turn's frames with edges as one query, or None when none had edges."""
        if not self.frames:
            return None
        times, odometry, queries = (list(v) for v in zip(*self.frames))
        yaws = aligned_yaws(queries, odometry, self.width, search_deg=self.config.stitch_search_deg)
        query = stitch_queries(queries, yaws, self.width, reference=-1)
        return StitchedQuery(query, times[-1], times, odometry, [float(v) for v in yaws], self.bare_frames,
                             turned_since_rad=self.yaw - odometry[-1])
