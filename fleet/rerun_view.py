"""Robot logs over their map as a Rerun recording: ``vgm play/agent/demo --rerun``.

One recording holds the map and any number of robots' MCAP logs (:mod:`fleet.logs`).
Entity paths (``<id>`` is the robot's id, by default its log's file name):

==================================  ===================  ==============================================
entity                              archetype            what
==================================  ===================  ==============================================
``world/map``                       GridMap (static)     the occupancy grid, coloured by code
``world/templates``                 Points3D (static)    the template positions
``world/<id>/truth/path``           LineStrips3D static  the whole true trajectory (``/truth/pose``)
``world/<id>/truth/pose``           Points3D             the true position at each logged time
``world/<id>/fused/path``           LineStrips3D static  the whole fused trajectory (``/robot/fused``)
``world/<id>/fused/pose``           Points3D             the fused position (orange while lost)
``world/<id>/fused/heading``        Arrows3D             the fused yaw
``world/<id>/fused/covariance``     LineStrips3D         the 2-sigma x-y ellipse of the fused covariance
``world/<id>/replayed/path``        LineStrips3D static  ``vgm play``'s trajectory, when given
``world/<id>/window``               LineStrips3D         a request's search window (Eq. 18); cleared for global
``world/<id>/fix``                  Points3D             the latest reply's pose, coloured by verdict
``world/<id>/fixes/accepted``       Points3D static      every fix the EKF took
``world/<id>/fixes/rejected``       Points3D static      every fix the EKF refused
``world/<id>/hypotheses``           Points3D, Arrows3D   a searching robot's places (``/vgm/hypotheses``): one
                                                         colour per place, fading and shrinking with its weight
``world/<id>/commit``               Points3D             where a search committed (``/vgm/commit``)
``match/<id>/fig6``                 EncodedImage (PNG)   Fig. 6: the query's edges over the matched template
``match/<id>/log``                  TextLog              seq, status, score, template, verdict of each reply
``camera/<id>``                     EncodedImage (JPEG)  the camera frame of each request
``plots/<id>/score``                Scalars              each ok reply's score
``plots/<id>/xy_error_m``           Scalars              fused against true position, when the log has truth
``plots/<id>/sigma_xy_m``           Scalars              sqrt of the largest x-y covariance eigenvalue
==================================  ===================  ==============================================

Time-indexed entities sit on the timeline :data:`TIMELINE` at their log time (a duration
from 0 for a simulator's clock, a timestamp for wall-clock logs), so scrubbing it moves
every robot; the paths are static so the whole run stays in view.

Fig. 6 follows the paper's colours: the matched template (the template nearest to the
replied pose) in green, its gradient dilation in dimmer green, the query's edge pixels
(the request's rows and column offsets, placed at the replied yaw's optical-axis column)
in magenta, white where a query edge falls on a template edge (value 255). The image is
cut to the query's columns plus half their span on each side (``full_panorama`` keeps all
``W`` columns). The camera's mount yaw is the request header's ``yaw_offset_rad`` (0 where the
log lacks it). The placement is the matcher's, ``T[i, (k + o) mod W]`` with ``k`` that column,
so the template's mean value under the query's pixels is the reply's score when the peak sat on
that template and shift (on the demo's logs it equals every ok reply's score).

A fix's verdict comes from the ``accepted`` / ``rejected`` counters of ``/robot/fused``
around the reply's log time: ``accepted``, ``rejected``, ``initial`` (the first pose, taken
without the gate), ``failed`` (no pose: a status other than ``ok``) or ``unknown`` (the log ends
before a fused pose tells); a reply to a search's request (its header's ``purpose`` is
``global`` or ``place``) is ``search``: it weighs places, it is no fix.
"""

from __future__ import annotations

import base64
import logging
import math
import os
import struct
import uuid
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet import logs
from fleet.mapdb import MapDatabase, Occupancy
from fleet.panorama import yaw2column

log = logging.getLogger(__name__)

TIMELINE = "time"
APPLICATION_ID = "panorama-vgm"
ELLIPSE_SIGMA = 2.0
ELLIPSE_POINTS = 48
ABSOLUTE_TIME_NS = 10**17  # log times beyond this (1973) are wall-clock timestamps, below a sim clock

# Per-robot colours (tab10), RGB.
PALETTE = np.array([(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)], np.uint8)
VERDICT_COLORS = {"accepted": (40, 220, 60), "rejected": (230, 30, 30), "initial": (60, 160, 255),
                  "failed": (120, 120, 120)}
LOST_COLOR = (255, 140, 0)
# RGBA per occupancy code: outside transparent, obstacles brick, unreachable dark, clearance mid, drivable light.
OCCUPANCY_RGBA = {Occupancy.OUTSIDE: (0, 0, 0, 0), Occupancy.OBSTACLE: (170, 80, 50, 255),
                  Occupancy.UNREACHABLE: (70, 70, 70, 255), Occupancy.CLEARANCE: (130, 130, 130, 255),
                  Occupancy.DRIVABLE: (205, 205, 205, 255)}
QUERY_COLOR = (255, 0, 255)
OVERLAP_COLOR = (255, 255, 255)


@dataclass(frozen=True)
class Options:
    """What a recording draws beyond the map and trajectories.

    Attributes:
        fig6: a Fig. 6 image per ok reply (needs the map).
        camera: the camera frame of each request.
        full_panorama: Fig. 6 over all W columns instead of the query's neighbourhood.
        ellipse_every_s: at most one covariance ellipse per this many seconds (0: every fused pose).
    """

    fig6: bool = True
    camera: bool = True
    full_panorama: bool = False
    ellipse_every_s: float = 0.5


@dataclass
class RobotLog:
    """One robot's MCAP log as arrays; times are log times in ns (int64).

    Attributes:
        truth_t, truth: (K,) and (K, 3) x, y, yaw from ``/truth/pose``.
        fused_t, fused: (M,) and (M, 3) x, y, yaw from ``/robot/fused`` (``/robot/pose`` if absent).
        fused_cov: (M, 3, 3) covariance over x, y, yaw (NaN where the log has none).
        fused_counts: (M, 2) int the gate's ``accepted`` and ``rejected`` counters.
        fused_lost: (M,) bool.
        requests: by ``seq``: ``(log time, header, rows (N,) int16, offsets (N,) int16)``.
        replies: ``(log time, header)`` in log order.
        camera: ``(log time, JPEG bytes)`` of each logged frame.
        goals: ``(log time, x, y)`` of each navigation goal.
        hypotheses: ``(log time, places)`` of a search, each place a dict ``id, x, y, yaw, weight``.
        commits: ``(log time, message)`` of each ``/vgm/commit``.
    """

    robot_id: str
    path: Path
    truth_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fused_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    fused: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fused_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    fused_counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    fused_lost: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    requests: dict[int, tuple[int, dict, np.ndarray, np.ndarray]] = field(default_factory=dict)
    replies: list[tuple[int, dict]] = field(default_factory=list)
    camera: list[tuple[int, bytes]] = field(default_factory=list)
    goals: list[tuple[int, float, float]] = field(default_factory=list)
    hypotheses: list[tuple[int, list[dict]]] = field(default_factory=list)
    commits: list[tuple[int, dict]] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not (len(self.truth_t) or len(self.fused_t) or self.replies or self.requests)

    @property
    def first_time_ns(self) -> int | None:
        times = [int(a[0]) for a in (self.truth_t, self.fused_t) if len(a)]
        times += [t for t, _ in self.replies[:1]] + [t for t, *_ in list(self.requests.values())[:1]]
        return min(times) if times else None


def read_robot_log(path: str | os.PathLike, robot_id: str | None = None) -> RobotLog:
    """Reads the topics this module draws from one MCAP log (a killed writer's file too).

    Raises:
        FileNotFoundError: no file at ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no MCAP log at {path}")
    robot = RobotLog(robot_id or path.stem, path)
    truth, fused, cov, counts, lost, poses = [], [], [], [], [], []
    topics = ["/truth/pose", "/robot/fused", "/robot/pose", "/vgm/request", "/vgm/reply", "/camera/image",
              "/nav/goal", "/vgm/hypotheses", "/vgm/commit"]
    for topic, _, t, message in logs.read_log(path, topics=topics):
        try:
            if topic == "/truth/pose":
                truth.append((t, *_planar(message)))
            elif topic == "/robot/fused":
                fused.append((t, float(message["x"]), float(message["y"]), float(message["yaw"])))
                c = message.get("covariance")
                cov.append(np.reshape(c, (3, 3)) if c is not None and len(c) == 9 else np.full((3, 3), np.nan))
                counts.append((int(message.get("accepted", 0)), int(message.get("rejected", 0))))
                lost.append(bool(message.get("lost", False)))
            elif topic == "/robot/pose":
                poses.append((t, *_planar(message)))
            elif topic == "/vgm/request":
                header = message["header"]
                robot.requests[int(header["seq"])] = (t, header, logs.b64_array(message["rows"]),
                                                      logs.b64_array(message["offsets"]))
            elif topic == "/vgm/reply":
                robot.replies.append((t, message["header"]))
            elif topic == "/camera/image" and message.get("format", "jpeg") in ("jpeg", "jpg"):
                robot.camera.append((t, base64.b64decode(message["data"])))
            elif topic == "/nav/goal":
                x, y, _ = _planar(message)
                robot.goals.append((t, x, y))
            elif topic == "/vgm/hypotheses":
                robot.hypotheses.append((t, [{k: float(p[k]) for k in ("id", "x", "y", "yaw", "weight")}
                                             for p in message["places"]]))
            elif topic == "/vgm/commit":
                robot.commits.append((t, {k: message[k] for k in ("x", "y", "yaw", "share", "frames", "searched_s")}))
        except (KeyError, TypeError, ValueError) as error:
            log.warning("%s: skipped a malformed %s message at %d ns (%r)", path, topic, t, error)
    if truth:
        a = np.array(truth)
        robot.truth_t, robot.truth = a[:, 0].astype(np.int64), a[:, 1:]
    if not fused and poses:  # an older log without /robot/fused: the pose, no covariance
        fused = poses
        cov = [np.full((3, 3), np.nan)] * len(poses)
        counts, lost = [(0, 0)] * len(poses), [False] * len(poses)
    if fused:
        a = np.array(fused)
        robot.fused_t, robot.fused = a[:, 0].astype(np.int64), a[:, 1:]
        robot.fused_cov, robot.fused_counts = np.array(cov, float), np.array(counts, np.int64)
        robot.fused_lost = np.array(lost, bool)
    return robot


def _planar(message: dict) -> tuple[float, float, float]:
    p = message["pose"]["position"]
    return float(p["x"]), float(p["y"]), logs.yaw_of(message)


def _reply_pose(header: dict) -> tuple[float, float, float] | None:
    """A reply header's pose: ``{"x", "y", "yaw"}`` on the wire, ``[x, y, yaw]`` in agent logs."""
    pose = header.get("pose")
    if pose is None or header.get("status", "ok") != "ok":
        return None
    if isinstance(pose, Mapping):
        pose = (pose["x"], pose["y"], pose["yaw"])
    x, y, yaw = (float(v) for v in pose)
    return (x, y, yaw) if all(map(math.isfinite, (x, y, yaw))) else None


# --- pure geometry and images -----------------------------------------------------------------------


def covariance_ellipses(xy: np.ndarray, cov: np.ndarray, *, sigma: float = ELLIPSE_SIGMA,
                        points: int = ELLIPSE_POINTS) -> np.ndarray:
    """(M, points + 1, 2) closed outlines of the ``sigma`` ellipses of (M, 2) means and (M, 2, 2) covariances.

    A covariance that is not finite gives a degenerate outline at its mean.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    cov = np.asarray(cov, float).reshape(-1, 2, 2)
    good = np.isfinite(cov).all(axis=(1, 2))
    sym = np.where(good[:, None, None], (cov + np.swapaxes(cov, 1, 2)) / 2, 0.0)
    values, vectors = np.linalg.eigh(sym)  # (M, 2), (M, 2, 2) columns are eigenvectors
    radii = sigma * np.sqrt(np.clip(values, 0.0, None))  # (M, 2)
    angle = np.linspace(0.0, 2 * math.pi, points + 1)
    unit = np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (P, 2)
    return xy[:, None, :] + np.einsum("mij,pj->mpi", vectors * radii[:, None, :], unit)


def thin_out(t_ns: np.ndarray, every_s: float) -> np.ndarray:
    """(K,) bool: the first of the (K,) sorted times in each ``every_s`` bucket (all when ``every_s <= 0``)."""
    t_ns = np.asarray(t_ns, np.int64)
    if every_s <= 0 or not len(t_ns):
        return np.ones(len(t_ns), bool)
    bucket = (t_ns - t_ns[0]) // max(1, int(every_s * 1e9))
    return np.concatenate([[True], bucket[1:] != bucket[:-1]])


def occupancy_rgba(occupancy: Occupancy) -> np.ndarray:
    """(rows, cols, 4) uint8 colours of the codes, row 0 the *largest* y: a GridMap's image rows
    run from its top (y = rows * cell) down, while ``codes`` row 0 is the smallest y."""
    lut = np.zeros((256, 4), np.uint8)
    for code, rgba in OCCUPANCY_RGBA.items():
        lut[code] = rgba
    return np.ascontiguousarray(lut[np.flipud(occupancy.codes)])


def nearest_template(positions: np.ndarray, xy: Sequence[float]) -> int:
    """The index of the (N, 2) template position nearest to ``xy``."""
    d = np.sum((np.asarray(positions, float) - np.asarray(xy, float)[:2]) ** 2, axis=1)
    return int(np.argmin(d))


def match_image(template: np.ndarray, rows: np.ndarray, offsets: np.ndarray, axis_column: int, *,
                full_panorama: bool = False) -> tuple[np.ndarray, int]:
    """Fig. 6: (H, w, 3) uint8 query edges over a template, and the panorama column of its column 0.

    Args:
        template: (H, W) uint8 gradient-dilated panorama (255 on an edge).
        rows, offsets: (N,) the query's edge pixels: panorama row, column offset from the optical axis.
        axis_column: the optical axis's panorama column (of the replied yaw plus the camera's mount).
        full_panorama: all W columns (the query at its place); otherwise the query's columns and half
            their span on each side, unrolled across the seam.
    """
    template = np.asarray(template, np.uint8)
    height, width = template.shape
    rows = np.asarray(rows, np.int64)
    offsets = np.asarray(offsets, np.int64)
    keep = (rows >= 0) & (rows < height)
    rows, offsets = rows[keep], offsets[keep]
    if full_panorama or not len(offsets):
        first, span = 0, width
        x = (axis_column + offsets) % width
    else:
        lo, hi = int(offsets.min()), int(offsets.max())
        margin = (hi - lo + 1) // 2
        span = min(width, hi - lo + 1 + 2 * margin)
        first = (axis_column + lo - margin) % width
        x = (axis_column + offsets - first) % width
        keep = x < span
        rows, x = rows[keep], x[keep]
    columns = (first + np.arange(span)) % width
    t = template[:, columns]  # (H, span)
    image = np.zeros((height, span, 3), np.uint8)
    image[..., 1] = np.where(t >= 255, 255, (t.astype(np.uint16) * 3 // 5).astype(np.uint8))
    on_edge = t[rows, x] >= 255
    image[rows, x] = np.where(on_edge[:, None], OVERLAP_COLOR, QUERY_COLOR)
    return image, int(first)


def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) or (H, W, 4) uint8 image as PNG file bytes (zlib, no filter; sparse edges pack small)."""
    image = np.ascontiguousarray(image, np.uint8)
    height, width, channels = image.shape
    raw = np.zeros((height, 1 + width * channels), np.uint8)
    raw[:, 1:] = image.reshape(height, -1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, {3: 2, 4: 6}[channels], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + chunk(b"IEND", b""))


def fix_verdicts(robot: RobotLog) -> list[str]:
    """Per reply of ``robot.replies``: ``accepted``, ``rejected``, ``initial``, ``failed``, ``unknown``
    or ``search`` (see the module doc)."""
    verdicts = []
    t = robot.fused_t
    for time_ns, header in robot.replies:
        request = robot.requests.get(header.get("seq")) if header.get("seq") is not None else None
        if request is not None and request[1].get("purpose", "track") != "track":
            verdicts.append("search")
            continue
        if _reply_pose(header) is None:
            verdicts.append("failed")
            continue
        after = int(np.searchsorted(t, time_ns, side="left"))
        if after >= len(t):
            verdicts.append("initial" if not len(t) else "unknown")
            continue
        before = robot.fused_counts[after - 1] if after > 0 else np.zeros(2, np.int64)
        delta = robot.fused_counts[after] - before
        verdicts.append("accepted" if delta[0] > 0 else "rejected" if delta[1] > 0 else "initial")
    return verdicts


# --- logging into a recording ---------------------------------------------------------------------


def _times(t_ns: np.ndarray, absolute: bool) -> dict[str, Any]:
    t_ns = np.asarray(t_ns, np.int64)
    return {"timestamp": t_ns.astype("datetime64[ns]")} if absolute else {"duration": t_ns.astype("timedelta64[ns]")}


def _set_time(rec, t_ns: int, absolute: bool) -> None:
    if absolute:
        rec.set_time(TIMELINE, timestamp=np.datetime64(int(t_ns), "ns"))
    else:
        rec.set_time(TIMELINE, duration=np.timedelta64(int(t_ns), "ns"))


def _xyz(xy: np.ndarray, z: float) -> np.ndarray:
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    return np.concatenate([xy, np.full((len(xy), 1), z, np.float32)], axis=1)


def log_map(rec, db: MapDatabase) -> None:
    """The occupancy grid (``world/map``) and the template positions (``world/templates``), static."""
    import rerun as rr

    occ = db.occupancy
    rgba = occupancy_rgba(occ)
    rows, cols = occ.codes.shape
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/map", rr.GridMap(
        data=rgba.tobytes(), format=rr.components.ImageFormat(width=cols, height=rows, color_model="RGBA",
                                                              channel_datatype="U8"),
        cell_size=float(occ.resolution_m), translation=[float(occ.origin_xy[0]), float(occ.origin_xy[1]), 0.0],
        opacity=0.9), static=True)
    rec.log("world/templates", rr.Points3D(_xyz(db.positions, 0.005), radii=0.03, colors=(90, 90, 160)),
            static=True)


def log_robot(rec, robot: RobotLog, *, color: Sequence[int], db: MapDatabase | None, absolute: bool,
              replayed: np.ndarray | None = None, options: Options = Options()) -> dict[str, int]:
    """One robot's entities (see the module doc); returns how many of each were logged.

    Args:
        replayed: (K, 4) time s, x, y, yaw of a replay of this log (``vgm play``), drawn as a path.
        db: the map the log was recorded on; without it no Fig. 6 images.
        absolute: times are wall-clock timestamps (else durations of a simulator's clock).
    """
    import rerun as rr

    rid = rr.escape_entity_path_part(robot.robot_id)
    base = f"world/{rid}"
    color = tuple(int(c) for c in color)
    faint = tuple(int(c * 0.6) for c in color)
    counts: dict[str, int] = {}
    if len(robot.truth_t):
        rec.log(f"{base}/truth/path", rr.LineStrips3D([_xyz(robot.truth[:, :2], 0.02)], radii=0.02, colors=faint,
                                                      labels=f"{robot.robot_id} truth"), static=True)
        rec.log(f"{base}/truth/pose", rr.Points3D.from_fields(radii=0.09, colors=faint), static=True)
        rec.send_columns(f"{base}/truth/pose", indexes=[rr.TimeColumn(TIMELINE, **_times(robot.truth_t, absolute))],
                         columns=rr.Points3D.columns(positions=_xyz(robot.truth[:, :2], 0.03)))
        counts["truth"] = len(robot.truth_t)
    if len(robot.fused_t):
        xy = robot.fused[:, :2]
        times = [rr.TimeColumn(TIMELINE, **_times(robot.fused_t, absolute))]
        rec.log(f"{base}/fused/path", rr.LineStrips3D([_xyz(xy, 0.04)], radii=0.04, colors=color,
                                                      labels=robot.robot_id), static=True)
        rec.log(f"{base}/fused/pose", rr.Points3D.from_fields(radii=0.12), static=True)
        point_colors = np.where(robot.fused_lost[:, None], np.array(LOST_COLOR, np.uint8), np.array(color, np.uint8))
        rec.send_columns(f"{base}/fused/pose", indexes=times,
                         columns=rr.Points3D.columns(positions=_xyz(xy, 0.05), colors=point_colors))
        yaw = robot.fused[:, 2]
        rec.log(f"{base}/fused/heading", rr.Arrows3D.from_fields(radii=0.03, colors=color), static=True)
        rec.send_columns(f"{base}/fused/heading", indexes=times, columns=rr.Arrows3D.columns(
            origins=_xyz(xy, 0.05), vectors=_xyz(0.5 * np.stack([np.cos(yaw), np.sin(yaw)], axis=1), 0.0)))
        has_cov = np.isfinite(robot.fused_cov[:, :2, :2]).all(axis=(1, 2))
        drawn = has_cov & thin_out(robot.fused_t, options.ellipse_every_s)
        if drawn.any():
            outlines = covariance_ellipses(xy[drawn], robot.fused_cov[drawn, :2, :2])
            strips = np.concatenate([outlines.astype(np.float32),
                                     np.full((*outlines.shape[:2], 1), 0.06, np.float32)], axis=2)
            rec.log(f"{base}/fused/covariance", rr.LineStrips3D.from_fields(radii=0.015, colors=color), static=True)
            rec.send_columns(f"{base}/fused/covariance",
                             indexes=[rr.TimeColumn(TIMELINE, **_times(robot.fused_t[drawn], absolute))],
                             columns=rr.LineStrips3D.columns(strips=list(strips)))
        if has_cov.any():
            sigma = np.sqrt(np.clip(np.linalg.eigvalsh(robot.fused_cov[has_cov, :2, :2]), 0, None)[:, -1])
            rec.send_columns(f"plots/{rid}/sigma_xy_m",
                             indexes=[rr.TimeColumn(TIMELINE, **_times(robot.fused_t[has_cov], absolute))],
                             columns=rr.Scalars.columns(scalars=sigma))
        counts["fused"] = len(robot.fused_t)
        counts["covariance"] = int(drawn.sum())
        if len(robot.truth_t):
            nearest = np.clip(np.searchsorted(robot.truth_t, robot.fused_t), 0, len(robot.truth_t) - 1)
            error = np.hypot(*(xy - robot.truth[nearest, :2]).T)
            rec.send_columns(f"plots/{rid}/xy_error_m", indexes=times, columns=rr.Scalars.columns(scalars=error))
    if replayed is not None and len(replayed):
        rec.log(f"{base}/replayed/path", rr.LineStrips3D([_xyz(replayed[:, 1:3], 0.045)], radii=0.025,
                                                         colors=(255, 255, 255), labels=f"{robot.robot_id} replayed"),
                static=True)
        counts["replayed"] = len(replayed)
    if robot.goals:
        goals = np.array([(x, y) for _, x, y in robot.goals])
        rec.log(f"{base}/goals", rr.Points3D(_xyz(goals, 0.08), radii=0.15, colors=color,
                                             labels=[f"goal {i + 1}" for i in range(len(goals))]), static=True)
    counts.update(_log_replies(rec, robot, base, rid, color, db=db, absolute=absolute, options=options))
    counts.update(_log_search(rec, robot, base, rid, absolute=absolute))
    if options.camera and robot.camera:
        for t, jpeg in robot.camera:
            _set_time(rec, t, absolute)
            rec.log(f"camera/{rid}", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        counts["camera"] = len(robot.camera)
    return counts


def _log_replies(rec, robot: RobotLog, base: str, rid: str, color, *, db: MapDatabase | None, absolute: bool,
                 options: Options) -> dict[str, int]:
    import rerun as rr

    for t, header, _, _ in robot.requests.values():
        _set_time(rec, t, absolute)
        w = header.get("window")
        if w:
            x, y, d = float(w["x"]), float(w["y"]), float(w["m_d"])
            box = [(x - d, y - d, 0.01), (x + d, y - d, 0.01), (x + d, y + d, 0.01), (x - d, y + d, 0.01),
                   (x - d, y - d, 0.01)]
            rec.log(f"{base}/window", rr.LineStrips3D([box], radii=0.01, colors=color))
        else:
            rec.log(f"{base}/window", rr.Clear(recursive=False))
    verdicts = fix_verdicts(robot)
    taken = {"accepted": [], "rejected": []}
    scores_t, scores = [], []
    images = 0
    for (t, header), verdict in zip(robot.replies, verdicts):
        _set_time(rec, t, absolute)
        pose = _reply_pose(header)
        seq = header.get("seq")
        text = f"seq {seq} {header.get('status', '?')}"
        if pose is None:
            rec.log(f"match/{rid}/log", rr.TextLog(f"{text}: {header.get('reason', '')}", level="WARN"))
            continue
        score = header.get("score")
        if score is not None:
            scores_t.append(t)
            scores.append(float(score))
            text += f" score {float(score):.3f}"
        text += f" at ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:+.3f}) {verdict}"
        rec.log(f"{base}/fix", rr.Points3D(_xyz([pose[:2]], 0.07), radii=0.14, colors=VERDICT_COLORS.get(
            verdict, (200, 200, 200)), labels=f"{seq} {verdict}"))
        if verdict in taken:
            taken[verdict].append(pose[:2])
        request = robot.requests.get(int(seq)) if seq is not None else None
        if options.fig6 and db is not None and request is not None and len(request[2]):
            _, req_header, rows, offsets = request
            index = nearest_template(db.positions, pose[:2])
            yaw_offset = float(req_header.get("yaw_offset_rad", 0.0))
            axis = int(round(float(yaw2column(pose[2] + yaw_offset, db.cylinder.width)))) % db.cylinder.width
            image, first = match_image(db.templates[index], rows, offsets, axis, full_panorama=options.full_panorama)
            rec.log(f"match/{rid}/fig6", rr.EncodedImage(contents=png_bytes(image), media_type="image/png"))
            images += 1
            tx, ty = db.positions[index]
            text += f"; template {index} at ({tx:.2f}, {ty:.2f}), columns from {first}, {len(rows)} edges"
        rec.log(f"match/{rid}/log", rr.TextLog(text, level="INFO" if verdict != "rejected" else "WARN"))
    for verdict, points in taken.items():
        if points:
            rec.log(f"{base}/fixes/{verdict}", rr.Points3D(_xyz(points, 0.065), radii=0.07,
                                                            colors=VERDICT_COLORS[verdict]), static=True)
    if scores:
        rec.send_columns(f"plots/{rid}/score", indexes=[rr.TimeColumn(TIMELINE, **_times(scores_t, absolute))],
                         columns=rr.Scalars.columns(scalars=scores))
    return {"replies": len(robot.replies), "accepted": len(taken["accepted"]), "rejected": len(taken["rejected"]),
            "fig6": images, "requests": len(robot.requests)}


def _clear_places(rec, base: str) -> None:
    import rerun as rr

    for part in ("places", "headings"):
        rec.log(f"{base}/hypotheses/{part}", rr.Clear(recursive=False))


def _log_search(rec, robot: RobotLog, base: str, rid: str, *, absolute: bool) -> dict[str, int]:
    """A search's places at each frame, and its commits (the places cleared there)."""
    import rerun as rr

    events = [(t, 0, places) for t, places in robot.hypotheses] + [(t, 1, c) for t, c in robot.commits]
    for t, kind, payload in sorted(events, key=lambda e: (e[0], e[1])):
        _set_time(rec, t, absolute)
        if kind == 1:
            _clear_places(rec, base)
            rec.log(f"{base}/commit", rr.Points3D(_xyz([(payload["x"], payload["y"])], 0.09), radii=0.25,
                                                  colors=(255, 255, 255), labels="committed"))
            rec.log(f"match/{rid}/log", rr.TextLog(
                f"committed to ({payload['x']:.2f}, {payload['y']:.2f}, {payload['yaw']:+.3f}) after "
                f"{payload['searched_s']:.1f} s: share {payload['share']:.3f} held {payload['frames']} frames"))
            continue
        if not payload:
            _clear_places(rec, base)
            continue
        xy = np.array([(p["x"], p["y"]) for p in payload])
        yaw = np.array([p["yaw"] for p in payload])
        weight = np.clip([p["weight"] for p in payload], 0.0, 1.0)
        # One colour per place (by its id), fading toward grey as its weight falls.
        hue = PALETTE[np.array([int(p["id"]) for p in payload]) % len(PALETTE)].astype(float)
        fade = (0.25 + 0.75 * np.sqrt(weight))[:, None]
        colors = (hue * fade + 90.0 * (1.0 - fade)).astype(np.uint8)
        labels = [f"{int(p['id'])}: {p['weight']:.2f}" for p in payload]
        rec.log(f"{base}/hypotheses/places", rr.Points3D(_xyz(xy, 0.08), radii=0.08 + 0.3 * weight, colors=colors,
                                                         labels=labels))
        rec.log(f"{base}/hypotheses/headings", rr.Arrows3D(
            origins=_xyz(xy, 0.08), vectors=_xyz(0.6 * np.stack([np.cos(yaw), np.sin(yaw)], axis=1), 0.0),
            colors=colors, radii=0.025))
    return {"hypotheses": len(robot.hypotheses), "commits": len(robot.commits)}


def blueprint(robot_ids: Sequence[str], *, with_map: bool = True, camera: bool = True):
    """The layout: the map in 3D on the left; Fig. 6, the camera and the plots on the right."""
    import rerun as rr
    import rerun.blueprint as rrb

    ids = [rr.escape_entity_path_part(r) for r in robot_ids]
    right = []
    if ids:
        right.append(rrb.Tabs(*[rrb.Spatial2DView(origin=f"match/{i}", name=f"{r} Fig. 6")
                                for i, r in zip(ids, robot_ids)], name="Fig. 6"))
        if camera:
            right.append(rrb.Tabs(*[rrb.Spatial2DView(origin=f"camera/{i}", name=f"{r} camera")
                                    for i, r in zip(ids, robot_ids)], name="camera"))
        right.append(rrb.TimeSeriesView(origin="plots", name="score, x-y error, sigma"))
        right.append(rrb.TextLogView(origin="match", name="replies"))
    world = rrb.Spatial3DView(origin="world", name="map and trajectories" if with_map else "trajectories")
    layout = rrb.Horizontal(world, rrb.Vertical(*right), column_shares=[3, 2]) if right else world
    return rrb.Blueprint(layout, rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)


def build(rec, robots: Sequence[RobotLog], *, db: MapDatabase | None = None,
          replayed: Mapping[str, np.ndarray] | None = None, options: Options = Options()) -> dict[str, dict[str, int]]:
    """Logs the map (when given) and every robot into ``rec``; returns per robot the counts logged."""
    import rerun as rr

    firsts = [t for t in (r.first_time_ns for r in robots) if t is not None]
    absolute = bool(firsts) and min(firsts) > ABSOLUTE_TIME_NS
    if db is not None:
        log_map(rec, db)
    else:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    summary = {}
    for i, robot in enumerate(robots):
        if robot.empty:
            log.warning("%s holds nothing to draw (no poses, truth or replies)", robot.path)
        summary[robot.robot_id] = log_robot(rec, robot, color=PALETTE[i % len(PALETTE)], db=db, absolute=absolute,
                                            replayed=(replayed or {}).get(robot.robot_id), options=options)
    return summary


def robot_ids(paths: Sequence[Path]) -> list[str]:
    """Each log's robot id: its file name without ``.mcap``, made unique with its folder or a number."""
    ids: list[str] = []
    for p in map(Path, paths):
        name = p.stem
        if name in ids:
            name = f"{p.parent.name}/{p.stem}" if f"{p.parent.name}/{p.stem}" not in ids else f"{p.stem}-{len(ids)}"
        ids.append(name)
    return ids


def save(path: str | os.PathLike, log_paths: Sequence[str | os.PathLike], *, db: MapDatabase | None = None,
         spawn: bool = False, replayed: Mapping[str, np.ndarray] | None = None, options: Options = Options(),
         names: Sequence[str] | None = None) -> Path:
    """Writes the recording of ``log_paths`` over ``db`` to the ``.rrd`` file ``path``; returns it.

    Args:
        spawn: then open a Rerun viewer on the file (:func:`open_viewer`; it needs a display).
        replayed: by robot id, (K, 4) time s, x, y, yaw trajectories to draw beside the logged ones.
        options: what to draw beyond the map and trajectories (Fig. 6 and camera images are most of the size).
        names: the robots' ids, one per log (default :func:`robot_ids`).

    Raises:
        FileNotFoundError: a log does not exist.
    """
    import rerun as rr

    path = Path(path)
    names = list(names) if names is not None else robot_ids([Path(p) for p in log_paths])
    robots = [read_robot_log(p, name) for p, name in zip(log_paths, names)]
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    rec.set_log_time_enabled(False)  # only the logs' own clock: one timeline to scrub
    rec.save(str(path), default_blueprint=blueprint([r.robot_id for r in robots], with_map=db is not None,
                                                    camera=options.camera))
    try:
        build(rec, robots, db=db, replayed=replayed, options=options)
    finally:
        rec.flush()
        rec.disconnect()
    if spawn:
        open_viewer(path)
    return path


def open_viewer(path: str | os.PathLike) -> bool:
    """Starts a Rerun viewer on an ``.rrd`` file, detached (the ``rerun`` of this environment, else of
    ``PATH``); False, with a warning, when there is none or it cannot start."""
    import shutil
    import subprocess
    import sys

    beside = Path(sys.executable).with_name("rerun")
    exe = str(beside) if beside.is_file() else shutil.which("rerun")
    if exe is None:
        log.warning("no Rerun viewer (rerun) found; open %s with it later", path)
        return False
    try:
        subprocess.Popen([exe, str(path)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    except OSError as error:
        log.warning("could not start the Rerun viewer %s (%s); open %s with it later", exe, error, path)
        return False
    return True


def default_rrd_path(log_path: str | os.PathLike) -> Path:
    """``robot.mcap`` -> ``robot.rrd`` beside it."""
    return Path(log_path).with_suffix(".rrd")


def find_map(log_path: str | os.PathLike, map_dir: str | os.PathLike | None = None,
             search: Sequence[str | os.PathLike] | None = None) -> MapDatabase | None:
    """The map of a log: ``map_dir`` if given, else ``<folder>/<map_id>`` for the first folder of
    ``search`` that holds the map its first request names; None (with a warning) when none does.
    ``search`` defaults to ``maps/`` here and beside the log's folder (``out/demo/maps`` for
    ``out/demo/logs/robot-0.mcap``).

    Raises:
        MapFormatError: ``map_dir`` is not a readable map.
    """
    from fleet.mapdb import MapFormatError, open_map

    if map_dir is not None:
        return open_map(map_dir)
    map_id = next((m["header"].get("map_id") for _, _, _, m in logs.read_log(log_path, topics=["/vgm/request"])),
                  None)
    if search is None:
        search = [Path("maps"), Path(log_path).parent / "maps", Path(log_path).parent.parent / "maps"]
    for folder in search if map_id else ():
        try:
            return open_map(Path(folder) / str(map_id))
        except MapFormatError:
            continue
    log.warning("%s: no map found%s; the recording has no occupancy grid and no Fig. 6 (pass --map)", log_path,
                f" for map id {map_id!r} under {', '.join(map(str, search))}" if map_id else "")
    return None


def from_cli(args: Any, log_paths: Sequence[str | os.PathLike], *, default: str | os.PathLike,
             db: MapDatabase | None = None, map_dir: str | os.PathLike | None = None,
             replayed: Mapping[str, np.ndarray] | None = None, always: bool = False) -> Path | None:
    """What the ``--rerun [RRD]``, ``--rerun-spawn`` (and ``--no-rerun``) flags of a command ask for.

    ``--rerun`` alone writes ``default``; ``--rerun RRD`` writes RRD; ``--rerun-spawn`` also
    opens a viewer (and implies ``--rerun``). With ``always`` (``vgm demo``) the recording is
    written unless ``--no-rerun``. The map is ``db``, else :func:`find_map` of the first log and
    ``map_dir``. Returns the ``.rrd`` written, or None.
    """
    target = getattr(args, "rerun", None)
    spawn = bool(getattr(args, "rerun_spawn", False))
    if getattr(args, "no_rerun", False) or (target is None and not spawn and not always):
        return None
    if db is None and (log_paths or map_dir is not None):
        db = find_map(log_paths[0], map_dir) if log_paths else find_map("", map_dir)
    return save(Path(target) if target else Path(default), log_paths, db=db, spawn=spawn, replayed=replayed)
