"""``vgm play``: a recorded log through the EKF again, for the same fused trajectory every time.

The log's odometry steps and corrects a fresh filter, and its recorded replies
to tracking requests are applied as fixes when they were applied in the run (their
log time), at their capture time. The start is the run's first fused pose; where the
run's search by hypotheses committed to a place (``/vgm/commit``), the filter starts
again there, as the run's did. When the log holds ground truth, the error of the
replayed trajectory against it is reported.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fleet import logs
from fleet.config import Config

from ._ekf import DelayedEkf


def replay(config: Config, path: Path, *, every_s: float = 0.1, relocalize=None) -> dict:
    """Replays ``path``; returns the trajectory ((K, 4) time, x, y, yaw) and its error against the truth.

    Args:
        relocalize: a :class:`~fleet.client.LocalizationClient`: the recorded requests (their
            edges and windows) are sent to a live scheduler again, and its replies replace the
            recorded ones, applied when the recorded ones were.
    """
    events, truth, requests, applied_at, purposes, commits = [], [], [], {}, {}, []
    start = None
    topics = ["/odom", "/vgm/reply", "/truth/pose", "/robot/fused", "/vgm/request", "/vgm/commit"]
    for topic, _, t, message in logs.read_log(path, topics=topics):
        if topic == "/vgm/reply" and purposes.get(message["header"].get("seq"), "track") != "track":
            continue  # a search's global request or a test of one of its places, not a fix
        if topic == "/vgm/commit":
            commits.append({k: message[k] for k in ("t_s", "x", "y", "yaw", "share", "frames", "searched_s")})
            events.append((t, 2, np.array([message["x"], message["y"], message["yaw"]])))
            continue
        if topic == "/robot/fused" and start is None:
            start = (t, np.array([message["x"], message["y"], message["yaw"]]))
        elif topic == "/odom":
            events.append((t, 0, np.array([message["vx"], message["vy"], message["omega"]])))
        elif topic == "/vgm/reply":
            applied_at[message["header"].get("seq")] = t
            if relocalize is None:
                events.append((t, 1, message["header"]))
        elif topic == "/vgm/request":
            purposes[message["header"].get("seq")] = message["header"].get("purpose", "track")
            if purposes[message["header"].get("seq")] == "track":
                requests.append(message)
        elif topic == "/truth/pose":
            p = message["pose"]["position"]
            truth.append((t, p["x"], p["y"], logs.yaw_of(message)))
    if relocalize is not None:
        events += _relocalize(relocalize, requests, applied_at)
    if start is None:
        raise ValueError(f"{path} holds no /robot/fused message to start from")
    events.sort(key=lambda e: (e[0], e[1]))
    ekf = DelayedEkf(config.ekf, start[1], time_s=start[0] / 1e9, pose_std=(0.2, 0.2, 0.1))
    trajectory, next_sample = [], start[0] / 1e9
    accepted = rejected = 0
    for t_ns, kind, payload in events:
        t = t_ns / 1e9
        if t < start[0] / 1e9:
            continue
        ekf.advance_to(t)
        if kind == 2:
            ekf = DelayedEkf(config.ekf, payload, time_s=t, pose_std=(0.2, 0.2, 0.1))
        elif kind == 0:
            ekf.update_twist(payload)
        elif payload.get("status") == "ok" and payload.get("pose") is not None:
            cov = None if payload.get("covariance") is None else np.reshape(payload["covariance"], (3, 3))
            if ekf.update_pose(payload["pose"], payload["capture_time_ns"] / 1e9, covariance=cov):
                accepted += 1
            else:
                rejected += 1
        while t >= next_sample:
            trajectory.append((t, *ekf.pose))
            next_sample += every_s
    trajectory = np.array(trajectory).reshape(-1, 4)
    result = {"messages": len(events), "fixes_accepted": accepted, "fixes_rejected": rejected,
              "commits": commits, "trajectory": trajectory}
    if truth and len(trajectory):
        truth = np.array(truth)
        nearest = np.clip(np.searchsorted(truth[:, 0] / 1e9, trajectory[:, 0]), 0, len(truth) - 1)
        errors = np.hypot(*(trajectory[:, 1:3] - truth[nearest, 1:3]).T)
        result.update(median_xy_error_m=float(np.median(errors)), max_xy_error_m=float(np.max(errors)))
        result["median_yaw_error_rad"] = float(np.median(np.abs(
            (trajectory[:, 3] - truth[nearest, 3] + math.pi) % (2 * math.pi) - math.pi)))
    return result


def _relocalize(client, requests: list[dict], applied_at: dict) -> list[tuple]:
    """The recorded requests sent again; their replies as events at the recorded replies' times."""
    from fleet import wire
    from fleet.query import SearchWindow

    events = []
    for message in requests:
        header = message["header"]
        window = header.get("window")
        request = wire.LocalizeRequest(
            robot_id=client.robot_id, map_id=header["map_id"], seq=int(header["seq"]),
            capture_time_ns=int(header["capture_time_ns"]), rows=logs.b64_array(message["rows"]),
            offsets=logs.b64_array(message["offsets"]), edge_fraction=float(header["edge_fraction"]),
            orientation=logs.b64_array(message["orientation"]) if "orientation" in message else None,
            window=None if window is None else SearchWindow(**window))
        reply = client.localize(request)
        t = applied_at.get(request.seq, request.capture_time_ns)
        events.append((t, 1, {"status": reply.status, "pose": reply.pose, "capture_time_ns": request.capture_time_ns,
                              "covariance": None if reply.covariance is None else np.ravel(reply.covariance).tolist()}))
    return events
