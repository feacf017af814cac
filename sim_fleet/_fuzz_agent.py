"""A robot inside the fuzzer's process, for the families that reach the agent: its source on an
in-process Zenoh session (what a hostile robot or ROS 2 node publishes reaches its subscribers
there), and a :class:`robot_agent.RobotAgent` (on a send that never answers) driven by
:func:`robot_agent.run_live`, the loop of ``vgm agent``, for a moment after each message.

:meth:`Robot.drive` says what became of the message: refused (the source or the agent counted
it, with the reason), accepted (it reached the agent), or ignored; an exception is what would
end ``vgm agent`` for every robot of its process, and a filter left not finite is harm.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from fleet.panorama import intrinsics

from ._fuzz_measure import Harm

# How long the loop runs after each message: long enough for a poll and a control step (a
# command, the fused pose published), no longer (the families send thousands of messages).
DRIVE_S = 0.02
CONTROL_HZ = 100.0
POLL_S = 0.002
# Valid messages are stamped this far after they are made: after the loop's start (it drops what
# was stamped before it began), well within any receiver's window for clock offsets.
LEAD_NS = 200_000_000


def reference_camera(db):
    """The camera the map was built for (undistorted, level), as a :class:`robot_agent.Camera`."""
    from robot_agent import Camera

    meta = db.meta["camera"]
    width, height = int(meta["width"]), int(meta["height"])
    return Camera(width, height, intrinsics(width, height, math.radians(float(meta["hfov_deg"]))), np.zeros(5))


class KeepsReasons:
    """Mixin for a source: keeps the last reason it dropped a message for."""

    last_bad = ""

    def bad(self, reason: str) -> None:
        self.last_bad = reason
        super().bad(reason)


def watched(source_class):
    """``source_class`` with :class:`KeepsReasons` mixed in."""
    return type(f"Watched{source_class.__name__}", (KeepsReasons, source_class), {})


def watched_agent_class():
    """A :class:`robot_agent.RobotAgent` that counts what reached it (odometry, frames, pose hints)."""
    from robot_agent import RobotAgent

    class WatchedAgent(RobotAgent):
        def __init__(self, *args, **kwargs):
            self.reached = Counter()
            super().__init__(*args, **kwargs)

        def on_odometry(self, time_s, twist):
            self.reached["odometry"] += 1
            return super().on_odometry(time_s, twist)

        def on_frame(self, time_s, frame):
            self.reached["frame"] += 1
            return super().on_frame(time_s, frame)

        def restart_at(self, time_s, pose, std):
            self.reached["initial_pose"] += 1
            return super().restart_at(time_s, pose, std)

    return WatchedAgent


def _refusals(summary: dict) -> dict:
    """What an agent's summary counts as refused: by the agent, by its filter, filters dropped."""
    refused = dict(summary.get("refused") or {})
    refused.update({f"ekf {k}": v for k, v in (summary.get("ekf_refused") or {}).items()})
    if summary.get("filter_failures"):
        refused["filter failures"] = summary["filter_failures"]
    return {k: v for k, v in refused.items() if v}


class Robot:
    """One robot on ``source`` (made on an in-process session): a fresh agent for each message,
    started at the map's first template position."""

    def __init__(self, config, db, source, camera):
        self.config, self.db, self.source, self.camera = config, db, source, camera
        self.agent_class = watched_agent_class()
        self.start = (float(db.positions[0][0]), float(db.positions[0][1]), 0.0)
        self.requests = 0
        # Once with nothing: the first agent and loop import and build what they need (a second or
        # more), which would otherwise fall between the first message's stamp and the loop's start.
        self.drive(lambda: None)

    def _send(self, request, on_reply) -> None:
        self.requests += 1  # never answered: the families fuzz what comes in, not the service

    def drive(self, publish) -> str | None:
        """Calls ``publish()`` (the message onto the session), runs the loop a moment with a fresh
        agent; returns None when the message reached the agent, else why not (its refusal's
        reason, or that nothing came of it). Raises :class:`Harm` for a filter left not finite."""
        from robot_agent import run_live

        agent = self.agent_class(self.config, self.db, self.camera, self._send, robot_id=self.source.robot_id,
                                 initial_pose=self.start)
        bad_before = self.source.stats.bad_messages
        publish()
        (summary,) = run_live([(agent, self.source)], seconds=DRIVE_S, control_hz=CONTROL_HZ, poll_s=POLL_S)
        ekf = agent.ekf
        if ekf is not None and not (np.all(np.isfinite(ekf.pose)) and np.all(np.isfinite(ekf.pose_covariance))):
            raise Harm(f"the filter's pose is not finite: {ekf.pose}")
        if self.source.stats.bad_messages > bad_before:
            return self.source.last_bad or "dropped by the source"
        refused = _refusals(summary)
        if refused:
            return "refused by the agent: " + ", ".join(f"{k} {v}" for k, v in refused.items())
        if agent.reached:
            return None
        return "ignored: nothing reached the agent"
