"""Robot logs over their map as a Rerun recording: ``vgm play/agent/demo --rerun`` (:func:`write_recording`).

One recording holds the map and any number of robots' MCAP logs (read by
:func:`fleet.logs.read_robot_log`).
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

Time-indexed entities sit on the timeline :data:`TIMELINE` at their log time (a timestamp:
logs are stamped in Unix time; a duration from 0 for an older log whose clock began at 0),
so scrubbing it moves every robot; the paths are static so the whole run stays in view.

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

import logging
import math
import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fleet.logs import RobotLog, find_map, read_robot_log, reply_pose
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
    """An (H, W, 3) RGB or (H, W, 4) RGBA uint8 image as PNG file bytes (OpenCV's encoder)."""
    image = np.ascontiguousarray(image, np.uint8)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"png_bytes takes an (H, W, 3) or (H, W, 4) image, got shape {image.shape}")
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR if image.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ok, encoded = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as PNG")
    return encoded.tobytes()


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
        if reply_pose(header) is None:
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
        pose = reply_pose(header)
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


def write_recording(logs: list[Path], *, rrd: Path, spawn: bool = False, db: MapDatabase | None = None,
                    map_dir: Path | None = None, replayed: dict[str, np.ndarray] | None = None,
                    options: Options = Options()) -> Path:
    """The Rerun recording of robot ``logs`` over their map, written to ``rrd``; returns it.

    Args:
        logs: MCAP logs, one per robot (ids from :func:`robot_ids`).
        rrd: the ``.rrd`` file to write (its folder is created).
        spawn: then open a Rerun viewer on it (:func:`open_viewer`; it needs a display).
        db: the map; else ``map_dir``, else :func:`fleet.logs.find_map` of the first log (none found:
            no occupancy grid and no Fig. 6).
        replayed: by robot id, (K, 4) time s, x, y, yaw trajectories (``vgm play``) drawn beside the logged ones.
        options: what to draw beyond the map and trajectories (Fig. 6 and camera images are most of the size).

    Raises:
        FileNotFoundError: a log does not exist.
        MapFormatError: ``map_dir`` is not a readable map (checked before anything is written).
    """
    import rerun as rr

    logs = [Path(p) for p in logs]
    missing = [p for p in logs if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"no MCAP log at {missing[0]}")
    if db is None and (logs or map_dir is not None):
        db = find_map(logs[0] if logs else None, map_dir)
    robots = [read_robot_log(p, name) for p, name in zip(logs, robot_ids(logs))]
    rrd = Path(rrd)
    rrd.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    rec.set_log_time_enabled(False)  # only the logs' own clock: one timeline to scrub
    rec.save(str(rrd), default_blueprint=blueprint([r.robot_id for r in robots], with_map=db is not None,
                                                   camera=options.camera))
    try:
        build(rec, robots, db=db, replayed=replayed, options=options)
    finally:
        rec.flush()
        rec.disconnect()
    if spawn:
        open_viewer(rrd)
    return rrd
