"""``vgm play``: a recorded log through the EKF again, to the logged fused track, or where and why not.

The agent logs everything that changes its filter, in the order it happened (:mod:`._recording`):
odometry, the replies as it applied them, and ``/vgm/filter`` events (each start of the filter
with its pose and spread: a known start, or where a search committed; predictions without
odometry; frames too bare to ask about), and the run's configuration in the log's metadata
(:data:`fleet.logs.RUN_METADATA`). Replaying them in file order with that configuration, and
taking fixes by the agent's own rule (:func:`._agent.take_fix`: ``p_right``, then the gate;
none while the filter is lost), gives the logged fused poses to float precision. At each logged
``/robot/fused`` the replayed pose is compared with it; the first departure beyond ``tolerance_m``
(or ``tolerance_rad``) is reported with its time and what explains it: replies from a live
scheduler (``relocalize``), another configuration, a log of an older format (no metadata: the
filter starts at the first fused pose with a guessed spread), or a fix taken in one and refused
in the other. When the log holds ground truth, the error of the replayed trajectory against it is
reported too.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from fleet import logs
from fleet.config import Config, ConfigError, load_config
from fleet.panorama import wrap_angle

from ._agent import INITIAL_POSE_STD, take_fix
from ._ekf import DelayedEkf

TOPICS = ["/odom", "/vgm/reply", "/vgm/request", "/vgm/filter", "/vgm/commit", "/robot/fused", "/truth/pose"]
# The agent logs its fused pose at 10 Hz and odometry at 50 Hz: no log of a run has a minute between
# two records, and across one the filter would predict 600 steps. A record that far from the one
# replayed before it is refused (the log's own span is where its records lie).
MAX_RECORD_GAP_S = 60.0
# A filter event's t_s and a record's log time come from the same clock (log_time_ns rounds to the ns).
STAMP_TOLERANCE_S = 1e-3


def replay(config: Config | None, path: Path, *, relocalize=None, use_run_config: bool = True,
           tolerance_m: float = 1e-6, tolerance_rad: float = 1e-6) -> dict:
    """Replays the log at ``path``; returns how it went (see the module doc).

    Args:
        config: the configuration to replay with where the log holds none (an older log), or
            always with ``use_run_config=False``; None: the default.
        relocalize: a :class:`~fleet.client.LocalizationClient`: the recorded tracking requests (their
            edges and windows) are sent to a live scheduler again, and its replies replace the
            recorded ones, applied where the recorded ones were.
        use_run_config: replay with the configuration the log's metadata holds (the run's).
        tolerance_m, tolerance_rad: a replayed pose farther than this from the logged one departs.

    Returns:
        ``trajectory`` (K, 4): robot time s, x, y, yaw replayed at each logged fused pose (the one
        array; the rest is JSON-ready); ``max_xy_departure_m``, ``max_yaw_departure_rad`` from the
        logged ones; ``departure``: None, or the first ``{"t_s", "log_time_ns", "xy_m", "yaw_rad",
        "why"}`` (``xy_m`` and ``yaw_rad`` None where the replay had no filter yet);
        ``metadata`` (the log's run record), ``config_source`` (``run``, ``given`` or ``default``),
        ``messages``, ``refused`` (records not replayed, by reason: a stamp outside the log's span,
        :data:`MAX_RECORD_GAP_S` from the record replayed before it, or a filter event's ``t_s``
        or a reply's capture time that disagrees with its record's; a malformed message), ``notes``
        (why the replay may not be the run's: the run's configuration refused, with the key and
        its range; records refused), ``fixes_accepted``, ``fixes_rejected``, ``commits``, and against the truth
        ``median_xy_error_m``, ``max_xy_error_m``, ``median_yaw_error_rad`` where the log has it.

    Raises:
        ValueError: bad tolerances, or a log with nothing to start the filter from.
        fleet.logs.LogFormatError: a log that does not read (a ValueError; see :func:`fleet.logs.read_log`).
        FileNotFoundError: no file at ``path``.
    """
    if not (tolerance_m >= 0 and tolerance_rad >= 0):
        raise ValueError(f"tolerances must be non-negative, got {tolerance_m} m and {tolerance_rad} rad")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no MCAP log at {path}")
    metadata = logs.read_metadata(path)
    start_ns = logs.start_time_of(metadata)
    config, config_source, notes = _choose_config(config, metadata, use_run_config)
    exact = _format(metadata) >= int(logs.LOG_FORMAT)
    if not exact:
        notes.append("the log is of an older format (no run metadata or filter events): the filter starts at "
                     "the first fused pose with a guessed spread, so the replay is only close")
    if relocalize is not None:
        notes.append("the replies came from a live scheduler (relocalize), not from the log")
    state = _Replay(config, relocalize, name=f"replay of {metadata.get('robot_id', path.stem)}")
    truth, rows, departure, last_t = [], [], None, None
    for topic, _, t_ns, message in logs.read_log(path, topics=TOPICS):
        t = logs.robot_time_s(start_ns, t_ns)
        if last_t is not None and abs(t - last_t) > MAX_RECORD_GAP_S:
            state.refuse(f"a record more than {MAX_RECORD_GAP_S:g} s from the one replayed before it", t)
            continue
        try:
            if topic == "/truth/pose":
                truth.append((t, *logs.planar_pose(message)))
            elif topic == "/robot/fused":
                logged = np.array([message["x"], message["y"], message["yaw"]], float)
                if state.ekf is None and not exact:
                    state.start(logged, t, INITIAL_POSE_STD)
                if state.ekf is None:
                    if departure is None:
                        departure = _departure(t, t_ns, None, None, "the log has a fused pose before any "
                                               "filter start the replay knows of", notes)
                else:
                    pose = state.ekf.pose
                    xy, yaw = float(np.hypot(*(pose[:2] - logged[:2]))), abs(wrap_angle(pose[2] - logged[2]))
                    rows.append((t, *pose, *logged))
                    if departure is None and (xy > tolerance_m or yaw > tolerance_rad):
                        departure = _departure(t, t_ns, xy, yaw, state.explain(message), notes)
            else:
                state.apply(topic, t, message, exact=exact)
                state.messages += 1
        except _Refused as refused:
            state.refuse(f"{topic}: {refused}", t)
            continue
        except (KeyError, IndexError, TypeError, ValueError) as error:  # a field missing, of a wrong type or value
            state.refuse(f"{topic}: malformed ({type(error).__name__})", t)
            continue
        last_t = t
    if state.refused:
        notes.append("the replay refused " + "; ".join(
            f"{count} records: {reason} (first at {state.first_refused[reason]:.3f} s)"
            for reason, count in state.refused.items()))
    if not rows and state.starts == 0:
        raise ValueError(f"{path} holds no filter start and no /robot/fused message to start from")
    rows = np.array(rows, float).reshape(-1, 7)
    trajectory, logged = rows[:, :4], rows[:, [0, 4, 5, 6]]
    result = {"metadata": metadata, "config_source": config_source, "messages": state.messages,
              "refused": dict(state.refused), "notes": notes,
              "fixes_accepted": state.accepted, "fixes_rejected": state.rejected, "commits": state.commits,
              "trajectory": trajectory, "departure": departure,
              "max_xy_departure_m": float(np.max(np.hypot(*(trajectory[:, 1:3] - logged[:, 1:3]).T)))
              if len(rows) else 0.0,
              "max_yaw_departure_rad": float(np.max(np.abs(wrap_angle(trajectory[:, 3] - logged[:, 3]))))
              if len(rows) else 0.0}
    if truth and len(trajectory):
        truth = np.array(truth)
        nearest = np.clip(np.searchsorted(truth[:, 0], trajectory[:, 0]), 0, len(truth) - 1)
        errors = np.hypot(*(trajectory[:, 1:3] - truth[nearest, 1:3]).T)
        result.update(median_xy_error_m=float(np.median(errors)), max_xy_error_m=float(np.max(errors)),
                      median_yaw_error_rad=float(np.median(np.abs(wrap_angle(trajectory[:, 3] - truth[nearest, 3])))))
    return result


def _choose_config(config: Config | None, metadata: dict, use_run_config: bool) -> tuple[Config, str, list[str]]:
    """The configuration to replay with, where it came from, and notes on why it is not the run's."""
    notes = []
    try:
        run = logs.config_of(metadata)
    except (ConfigError, ValueError) as error:
        run = None
        notes.append(f"the run's configuration does not load in this version ({error})")
    if run is not None and use_run_config:
        return run, "run", notes
    chosen = config if config is not None else load_config()
    if run is not None and dataclasses.asdict(chosen) != dataclasses.asdict(run):
        notes.append("replayed with another configuration than the run's")
    return chosen, "given" if config is not None else "default", notes


def _format(metadata: dict) -> int:
    """The log's format number (1 when not said); :class:`fleet.logs.LogFormatError` when it is not one."""
    text = metadata.get("log_format", "1")
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = 0
    if not 1 <= value <= 1000:  # a small version number; a log of another program otherwise
        raise logs.LogFormatError(f"the log's log_format is not a format number: {str(text)[:40]!r}")
    return value


def _departure(t: float, t_ns: int, xy: float | None, yaw: float | None, why: str, notes: list[str]) -> dict:
    return {"t_s": round(t, 6), "log_time_ns": int(t_ns), "xy_m": xy, "yaw_rad": yaw,
            "why": "; ".join([why, *notes]) if why else "; ".join(notes) or "unexplained"}


class _Refused(ValueError):
    """A record the replay does not take; the text says why."""


def _check_stamp(stamp_s: float, t: float, what: str, tolerance_s: float) -> None:
    if not abs(stamp_s - t) <= tolerance_s:  # also refuses NaN
        raise _Refused(f"{what} more than {tolerance_s:g} s from its record's time")


class _Replay:
    """The replayed filter and what the log says happened to it."""

    def __init__(self, config: Config, relocalize, *, name: str):
        self.config, self.relocalize, self.name = config, relocalize, name
        self.ekf: DelayedEkf | None = None
        self.purposes: dict[int, str] = {}  # request seq -> track, global or place
        self.requests: dict[int, dict] = {}  # tracking requests by seq, for relocalize
        self.messages = self.accepted = self.rejected = self.starts = 0
        self.commits: list[dict] = []
        self.differences: list[str] = []  # fixes the replay judged otherwise than the run
        self.refused: dict[str, int] = {}  # records not replayed, by reason
        self.first_refused: dict[str, float] = {}  # ... and the robot time of the first of each

    def refuse(self, reason: str, t: float) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1
        self.first_refused.setdefault(reason, t)

    def start(self, pose, t: float, std) -> None:
        self.ekf = DelayedEkf(self.config.ekf, pose, time_s=t, pose_std=tuple(std), name=self.name)
        self.starts += 1

    def apply(self, topic: str, t: float, message: dict, *, exact: bool) -> None:
        if topic == "/vgm/filter":
            event = message["event"]
            _check_stamp(float(message["t_s"]), t, "a filter event's t_s", STAMP_TOLERANCE_S)
            if event == "start":
                self.start(message["pose"], float(message["t_s"]), message["std"])
            elif self.ekf is not None and event == "advance":
                self.ekf.advance_to(float(message["t_s"]))
            elif self.ekf is not None and event == "saw_nothing":
                self.ekf.saw_nothing()
            elif event == "dropped":  # reinitialize_global_localization: the run searched again
                self.ekf = None
        elif topic == "/vgm/commit":
            self.commits.append({k: message[k] for k in ("t_s", "x", "y", "yaw", "share", "frames", "searched_s")})
            if not exact:  # an older log: the filter started again where the search settled
                self.start([message["x"], message["y"], message["yaw"]], t, INITIAL_POSE_STD)
        elif topic == "/odom" and self.ekf is not None:
            self.ekf.advance_to(t)
            self.ekf.update_twist(np.array([message["vx"], message["vy"], message["omega"]], float))
        elif topic == "/vgm/request":
            header = message["header"]
            self.purposes[header.get("seq")] = header.get("purpose", "track")
            if self.relocalize is not None and header.get("purpose", "track") == "track":
                self.requests[header.get("seq")] = message
        elif topic == "/vgm/reply":
            self._reply(message["header"])

    def _reply(self, header: dict) -> None:
        # As the agent: a search's replies weigh its places, and a lost filter takes no fix.
        if self.purposes.get(header.get("seq"), "track") != "track" or self.ekf is None or self.ekf.lost:
            return
        if self.relocalize is not None and header.get("seq") in self.requests:
            header = _ask_again(self.relocalize, self.requests[header["seq"]])
        if header.get("status") != "ok" or header.get("pose") is None:
            return
        _check_stamp(int(header["capture_time_ns"]) / 1e9, self.ekf.time_s, "a reply's capture time",
                     MAX_RECORD_GAP_S)
        covariance = None if header.get("covariance") is None else np.reshape(header["covariance"], (3, 3))
        if take_fix(self.ekf, self.config.ekf, pose=header["pose"], p_right=header.get("p_right"),
                    capture_time_ns=int(header["capture_time_ns"]), covariance=covariance):
            self.accepted += 1
        else:
            self.rejected += 1

    def explain(self, fused: dict) -> str:
        """Why the replay departs at this logged fused pose, as far as its counters tell."""
        d = self.ekf.diagnostics
        replayed = (d.accepted, d.rejected_gate + d.rejected_too_old + d.rejected_unsure)
        logged = (fused.get("accepted"), fused.get("rejected"))
        if logged[0] is not None and replayed != logged:
            return (f"the run had taken {logged[0]} fixes and refused {logged[1]} by then, the replay "
                    f"{replayed[0]} and {replayed[1]}")
        if fused.get("lost") is not None and bool(fused["lost"]) != bool(self.ekf.lost):
            return f"the run's filter was {'' if fused['lost'] else 'not '}lost here, the replay's the opposite"
        return ""


def _ask_again(client, message: dict) -> dict:
    """A recorded tracking request sent to a live scheduler; its reply as a logged reply's header."""
    from fleet import wire
    from fleet.query import EdgeQuery, SearchWindow

    header = message["header"]
    window = header.get("window")
    orientation = message.get("orientation")
    query = EdgeQuery(rows=logs.b64_array(message["rows"]), offsets=logs.b64_array(message["offsets"]),
                      edge_fraction=float(header["edge_fraction"]),
                      yaw_offset_rad=float(header.get("yaw_offset_rad", 0.0)),
                      orientation=None if orientation is None else logs.b64_array(orientation).astype(np.uint8))
    request = wire.LocalizeRequest(robot_id=client.robot_id, map_id=header["map_id"], seq=int(header["seq"]),
                                   capture_time_ns=int(header["capture_time_ns"]), query=query,
                                   window=None if window is None else SearchWindow(**window))
    reply = client.localize(request)
    return {"status": reply.status, "pose": reply.pose, "p_right": reply.p_right,
            "capture_time_ns": request.capture_time_ns,
            "covariance": None if reply.covariance is None else np.ravel(reply.covariance).tolist()}


def describe(result: dict) -> list[str]:
    """Lines for ``vgm play`` to print: the run's metadata, how the replay matched the log, and the truth."""
    meta = result["metadata"]
    lines = []
    if meta:
        lines.append(f"robot {meta.get('robot_id', '?')} on map {meta.get('map_id', '?')}, started "
                     f"{meta.get('start_time', '?')}, vgm {meta.get('software_version', '?')}, config "
                     f"{meta.get('config_preset', '?')} (sha256 {meta.get('config_sha256', '?')[:12]})")
        start = meta.get("initial_pose", "null")
        lines.append(f"known start {start}" if start != "null" else "no known start: it searched for its place")
    else:
        lines.append("the log holds no run metadata (an older log)")
    source = {"run": "run's", "given": "given", "default": "default"}[result["config_source"]]
    lines.append(f"replayed with the {source} configuration: {result['messages']} messages, "
                 f"{result['fixes_accepted']} fixes taken, {result['fixes_rejected']} refused")
    lines += [f"note: {note}" for note in result["notes"]]
    for c in result["commits"]:
        lines.append(f"search committed at {c['t_s']:.1f} s to ({c['x']:.2f}, {c['y']:.2f}, {c['yaw']:+.3f}) "
                     f"after {c['searched_s']:.1f} s: share {c['share']:.3f} for {c['frames']} frames")
    d = result["departure"]
    if d is None:
        lines.append(f"the same fused track as the log: {len(result['trajectory'])} poses within "
                     f"{result['max_xy_departure_m']:.2g} m and {result['max_yaw_departure_rad']:.2g} rad")
    else:
        by = "" if d["xy_m"] is None else f" by {d['xy_m']:.3g} m and {d['yaw_rad']:.3g} rad"
        lines.append(f"departs from the logged fused track at {d['t_s']:.2f} s{by} (at most "
                     f"{result['max_xy_departure_m']:.3g} m): {d['why']}")
    if "median_xy_error_m" in result:
        yaw_deg = math.degrees(result["median_yaw_error_rad"])
        lines.append(f"against the logged truth: median {result['median_xy_error_m']:.3f} m, max "
                     f"{result['max_xy_error_m']:.3f} m, median yaw {yaw_deg:.2f} deg")
    return lines
