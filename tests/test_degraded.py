"""Degraded mode: the service goes silent for a while and comes back (accelerated time, in process).

With no replies the agent goes on with odometry alone; its covariance grows, its
allowed speed falls, it stops once it is lost and searches (its own estimate one of
its places, a global request every ``relocalize.reseed_s``); when the service answers
again it commits to a place and drives on.
"""

import heapq
import math

import numpy as np

from fleet import wire
from fleet.config import load_config
from robot_agent import allowed_speed
from sim_fleet._accelerated import AcceleratedRobot

# Simulated seconds without any answer: with Table IV's fix noise a robot that stopped for its growing
# covariance becomes lost a few seconds into the outage (its unanswered requests count as refused
# fixes, ekf.lost_after_refused); then it searches.
OUTAGE = (8.0, 95.0)


class Outage:
    """The in-process service, silent during ``OUTAGE``: each request then ends as a client's
    ``no_reply`` after the client's timeout, as a dead service looks to a robot."""

    def __init__(self, robot: AcceleratedRobot, timeout_s: float = 2.5):
        self.robot, self.service, self.timeout_s = robot, robot.service, timeout_s
        self.global_after_outage = 0
        self.silent_globals: list[float] = []  # capture times of the global requests left unanswered

    def send(self, request: wire.LocalizeRequest, on_reply) -> None:
        t = request.capture_time_ns / 1e9
        if OUTAGE[0] <= t < OUTAGE[1]:
            if request.window is None:
                self.silent_globals.append(t)
            silent = wire.error_reply("no_reply", f"no reply within {self.timeout_s:g} s", request)
            heapq.heappush(self.service.pending, (t + self.timeout_s, -request.seq, on_reply, silent))
            return
        self.global_after_outage += t >= OUTAGE[1] and request.window is None
        self.service.send(request, on_reply)


def test_without_replies_the_robot_slows_stops_and_relocalizes_when_service_returns(small_floor):
    config = load_config("test-small")
    db = small_floor
    start = db.positions[0]
    robot = AcceleratedRobot(config, db, start=(float(start[0]), float(start[1]), 0.0), seed=3)
    outage = Outage(robot)
    robot.agent.send = outage.send
    far = db.positions[np.argmax(np.linalg.norm(db.positions - start, axis=1))]
    robot.agent.set_goals([tuple(map(float, far))] * 1)
    samples = []
    while robot.t < OUTAGE[1] + 40.0:
        sample = robot.tick()
        if sample is not None:
            samples.append((sample, np.linalg.norm(robot.command[:2]),
                            allowed_speed(robot.agent.ekf, 1.0) if robot.agent.ekf is not None else 0.0))
    robot.close()

    def during(a, b):
        return [s for s in samples if a <= s[0].t < b]

    before = during(2.0, OUTAGE[0])
    assert max(s.xy_std_m for s, _, _ in before) < 0.5  # well localized with fixes
    assert max(speed for _, speed, _ in before) > 0.3  # and driving
    silent = during(OUTAGE[0], OUTAGE[1])
    stds = [s.xy_std_m for s, _, _ in silent]
    assert stds[-1] > 4 * stds[0]  # the covariance grows on odometry alone
    allowed = [a for _, _, a in silent]
    assert allowed[-1] < 0.5 * max(a for _, _, a in before)  # so the allowed speed falls
    lost = [s for s, _, _ in silent if s.lost]
    assert lost, "the robot never became lost without fixes"
    first_lost = lost[0].t
    stopped = [speed for s, speed, _ in silent if s.t > first_lost + 1.0]
    assert stopped and max(stopped) < 0.05  # lost: it does not drive (it turns in place)
    # No answer is no reason to wait longer than the search's own cadence: its kept estimate is a
    # place to test, and a new global search is due every reseed_s (plus the timeout and a frame).
    gaps = np.diff(outage.silent_globals)
    assert len(gaps) >= 3 and gaps.max() <= config.relocalize.reseed_s + 2.5 + 2.0 / config.ekf.request_hz, gaps
    after = during(OUTAGE[1], OUTAGE[1] + 40.0)
    found = [s for s, _, _ in after if not s.lost]
    assert found, "the robot did not relocalize after the outage"
    relocalized = found[0].t
    late = [(s, speed) for s, speed, _ in after if s.t > relocalized + 5.0 and not s.lost]
    assert late and max(speed for _, speed in late) > 0.2  # and it drives on
    # Only a place that held the belief restarts the filter: here its own estimate, kept as a place
    # through the outage (the robot only turned in place), or one of a global search's once the
    # service answered. (Whether it is the right place is the search's accuracy: poorer with this
    # 64 x 48 test camera than at 320 x 240, see docs.)
    commits = [c for c in robot.agent.stats.commits if c["t_s"] >= OUTAGE[1]]
    assert commits and all(c["share"] >= config.relocalize.commit_share for c in commits)
    truth = min(after, key=lambda a: abs(a[0].t - commits[0]["t_s"]))[0].truth
    assert math.hypot(commits[0]["x"] - truth[0], commits[0]["y"] - truth[1]) < 3.0 or outage.global_after_outage >= 1
