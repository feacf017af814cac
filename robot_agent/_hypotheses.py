"""Global localization by hypotheses: the places a robot may be in, until motion settles which.

Buildings repeat their rooms, so one frame often cannot tell them apart. A robot without a
pose (at start, or lost) takes the global search's ``top_k`` distinct places as hypotheses
(:class:`Places`), each a pose with a covariance and a weight, plus the weight of "none of
them". All move with the robot's odometry (the body moves the same way whichever place is
true); one that leaves drivable space dies. Every frame each live place is tested by a
narrowed request around it, and its weight is multiplied by the evidence of the reply:
the odds of its ``p_right`` over the odds the confidence model was calibrated at
(``relocalize.prior_right``), so a sure fix raises it, an unsure one lowers it and one at
the calibration's base rate leaves it. A believed fix also corrects the place's pose by a
Kalman update at the frame's capture time. The robot commits to a place once it holds
``commit_share`` of the weight for ``commit_frames`` frames in a row.

While it searches the robot moves so that the places come to look different
(:class:`Exploration`): a full turn in place, then a short straight move along the direction
that is free under every live place, then another turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleet.config import EkfConfig, RelocalizeConfig
from fleet.mapdb import Occupancy
from fleet.panorama import compose_pose, relative_pose, wrap_angle
from fleet.query import SearchWindow

from ._ekf import fix_noise

LIKELIHOOD_RANGE = (1e-3, 1e3)  # one reply moves a place's odds by at most this much
EMPTY_WINDOW_LIKELIHOOD = 0.05  # no template near the place: the map says nobody stands there
MERGE_M, MERGE_RAD = 0.5, math.radians(20.0)  # a new place this near an old one is the same


def moved_pose(pose: np.ndarray, twist, dt: float) -> np.ndarray:
    """(3,) ``pose`` after the body ``twist`` (vx, vy, omega) for ``dt`` (one Euler step, yaw wrapped)."""
    vx, vy, omega = (float(v) for v in twist)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    moved = pose + np.array([vx * c - vy * s, vx * s + vy * c, omega]) * dt
    moved[2] = wrap_angle(moved[2])
    return moved


@dataclass
class Place:
    """One hypothesis: where the robot may be, how sure, and how it has fared."""

    id: int
    pose: np.ndarray  # (3,) x, y, yaw now
    covariance: np.ndarray  # (3, 3)
    weight: float
    tests: int = 0  # narrowed replies that judged it
    fixes: int = 0  # of those, believed fixes that corrected its pose
    at_capture: dict[int, np.ndarray] = field(default_factory=dict)  # request seq -> its pose at that frame


class Places:
    """The hypotheses of one robot (see the module docstring).

    Args:
        config: ``[relocalize]``.
        ekf: ``[ekf]``: fix noise (Table IV), process noise and ``min_p_right``.
        occupancy: the map's drivable space; a place that leaves it dies.
    """

    def __init__(self, config: RelocalizeConfig, ekf: EkfConfig, occupancy: Occupancy):
        self.config, self.ekf, self.occupancy = config, ekf, occupancy
        self.places: list[Place] = []
        self.none_weight = 1.0
        self.next_id = 0
        self.leader_id: int | None = None
        self.streak = 0  # frames in a row the leader held commit_share
        self.seeded_at_s: float | None = None
        self.deaths = 0
        # The body's own dead reckoning, and where it stood at each frame a request was sent for:
        # an answer about a frame is carried to now by the motion since that frame.
        self.odometry = np.zeros(3)
        self.at_frame: dict[int, np.ndarray] = {}

    def frame_sent(self, seq: int, *, turned_since_rad: float = 0.0) -> None:
        """A request ``seq`` about the frame just captured went out (or about one captured since when
        the body turned ``turned_since_rad`` in place: a turn's newest frame with edges)."""
        self.at_frame[seq] = compose_pose(self.odometry, np.array([0.0, 0.0, -float(turned_since_rad)]))

    def since(self, seq: int) -> np.ndarray:
        """(3,) the body's motion since request ``seq``'s frame, in that frame's body coordinates."""
        then = self.at_frame.pop(seq, None)
        return np.zeros(3) if then is None else relative_pose(then, self.odometry)

    # --- the set of places -----------------------------------------------------------------------

    def seed(self, hypotheses, time_s: float, *, seq: int | None = None, keep=None) -> int:
        """Adds the places of a global reply's ``hypotheses`` (dicts ``x, y, yaw, score`` and
        ``p_right``, at the frame of request ``seq``) that are not already held; ``keep``
        ``(pose, covariance)`` adds that one too (a lost robot's estimate, now). Returns how many
        were added.

        The new places share ``null_weight`` of the belief that the truth is none of those
        held (and "none" keeps the rest), in proportion to their ``p_right``. A place off
        drivable space (a stale estimate, or a reply that makes no sense on this map) is not added.
        """
        c = self.config
        motion = self.since(seq) if seq is not None else np.zeros(3)
        new = []
        if keep is not None:
            new.append((np.asarray(keep[0], np.float64), np.asarray(keep[1], np.float64), 1.0))
        for h in list(hypotheses)[: c.top_k]:
            pose = compose_pose(np.array([h["x"], h["y"], h["yaw"]], np.float64), motion)
            covariance = np.diag([c.place_xy_std_m**2, c.place_xy_std_m**2, c.place_yaw_std_rad**2])
            new.append((pose, covariance, float(h.get("p_right") or 0.0)))
        added = []
        drivable = self.occupancy.code_at(np.array([pose[:2] for pose, _, _ in new]).reshape(-1, 2)) == \
            Occupancy.DRIVABLE
        for (pose, covariance, p), on_map in zip(new, drivable):
            if not on_map or len(self.places) + len(added) >= c.top_k + 1 or self._held(pose, added):
                continue
            added.append(Place(self.next_id, pose, covariance, p + 0.02))  # +: no place starts at zero
            self.next_id += 1
        if added:
            share = (1.0 - c.null_weight) * self.none_weight if self.places else 1.0 - c.null_weight
            total = sum(p.weight for p in added)
            for p in added:
                p.weight *= share / total
            self.none_weight = self.none_weight - share if self.places else c.null_weight
            self.places += added
            self._normalize()
        self.seeded_at_s = time_s
        return len(added)

    def _held(self, pose, extra) -> bool:
        return any(math.hypot(*(pose[:2] - p.pose[:2])) < MERGE_M
                   and abs(wrap_angle(pose[2] - p.pose[2])) < MERGE_RAD for p in self.places + extra)

    def _normalize(self) -> None:
        total = self.none_weight + sum(p.weight for p in self.places)
        self.none_weight /= total
        for p in self.places:
            p.weight /= total

    def shares(self) -> list[tuple[Place, float]]:
        """The live places, heaviest first, with their share of the belief."""
        return sorted(((p, p.weight) for p in self.places), key=lambda pw: -pw[1])

    # --- motion ----------------------------------------------------------------------------------

    def predict(self, twist, dt: float) -> None:
        """Moves every place by the body ``twist`` (vx, vy, omega) for ``dt``; the covariance
        grows with the odometry noise of Table IV; places off drivable space die."""
        if dt <= 0:
            return
        self.odometry = moved_pose(self.odometry, twist, dt)
        if not self.places:
            return
        vx, vy, omega = (float(v) for v in twist)
        q = (self.ekf.odometry_velocity_std * 0.1) ** 2 * dt  # the odometry's drift per second, not its jitter
        for p in self.places:
            c, s = math.cos(p.pose[2]), math.sin(p.pose[2])  # the Jacobian's, before the move
            p.pose = moved_pose(p.pose, twist, dt)
            jacobian = np.array([[1, 0, (-vx * s - vy * c) * dt], [0, 1, (vx * c - vy * s) * dt], [0, 0, 1]])
            speed = math.hypot(vx, vy) + abs(omega)
            p.covariance = jacobian @ p.covariance @ jacobian.T + np.eye(3) * q * min(speed, 1.0)
        alive = self.occupancy.code_at(np.array([p.pose[:2] for p in self.places])) == Occupancy.DRIVABLE
        if not alive.all():
            self.deaths += int((~alive).sum())
            self.places = [p for p, a in zip(self.places, alive) if a]
            self._normalize()

    # --- tests -----------------------------------------------------------------------------------

    def windows(self) -> list[tuple[Place, SearchWindow]]:
        """A narrowed search (Eq. 20) around each live place."""
        e = self.ekf
        return [(p, SearchWindow(float(p.pose[0]), float(p.pose[1]), float(p.pose[2]),
                                 e.window_base_m + math.sqrt(p.covariance[0, 0] + p.covariance[1, 1]),
                                 e.window_base_rad + math.sqrt(p.covariance[2, 2])))
                for p in self.places]

    def sent(self, place: Place, seq: int) -> None:
        """The request ``seq`` tests ``place``: remember where it was at that frame."""
        place.at_capture[seq] = place.pose.copy()

    def judge(self, place_id: int, seq: int, status: str, pose=None, p_right: float | None = None,
              covariance=None) -> None:
        """The reply to the request ``seq`` that tested place ``place_id``: its evidence, and a fix."""
        place = next((p for p in self.places if p.id == place_id), None)
        if place is None:
            return  # it died meanwhile
        captured = place.at_capture.pop(seq, None)
        if status == "empty_window":
            likelihood = EMPTY_WINDOW_LIKELIHOOD
        elif status == "ok" and p_right is not None:
            odds = p_right / max(1.0 - p_right, 1e-9)
            prior = self.config.prior_right / (1.0 - self.config.prior_right)
            likelihood = float(np.clip(odds / prior, *LIKELIHOOD_RANGE))
        else:
            return  # no answer (an error, a deadline): no evidence either way
        place.weight *= likelihood
        place.tests += 1
        self._normalize()
        if status == "ok" and p_right >= self.ekf.min_p_right and captured is not None:
            self._correct(place, captured, np.asarray(pose, np.float64), covariance)

    def _correct(self, place: Place, captured: np.ndarray, fix: np.ndarray, covariance) -> None:
        """A Kalman update of the place's pose at the capture, carried to now by the motion since."""
        noise = fix_noise(self.ekf, covariance)
        since = relative_pose(captured, place.pose)
        residual = fix - captured
        residual[2] = wrap_angle(residual[2])
        gain = place.covariance @ np.linalg.inv(place.covariance + noise)
        corrected = captured + gain @ residual
        place.pose = compose_pose(corrected, since)
        place.covariance = (np.eye(3) - gain) @ place.covariance
        place.covariance = 0.5 * (place.covariance + place.covariance.T)
        place.fixes += 1

    def share_near(self, place: Place) -> float:
        """The belief on ``place`` and the places within ``same_place_m`` and :data:`MERGE_RAD` of it:
        neighbouring templates of one place are distinct hypotheses to the matcher, not to the robot."""
        return sum(p.weight for p in self.places
                   if math.hypot(*(p.pose[:2] - place.pose[:2])) <= self.config.same_place_m
                   and abs(wrap_angle(p.pose[2] - place.pose[2])) <= MERGE_RAD)

    def _merge(self) -> None:
        """Places that came together (their fixes moved them onto one pose) become one."""
        kept: list[Place] = []
        for p in sorted(self.places, key=lambda p: -p.weight):
            twin = next((k for k in kept if math.hypot(*(p.pose[:2] - k.pose[:2])) < MERGE_M
                         and abs(wrap_angle(p.pose[2] - k.pose[2])) < MERGE_RAD), None)
            if twin is None:
                kept.append(p)
            else:
                twin.weight += p.weight
                twin.tests, twin.fixes = max(twin.tests, p.tests), max(twin.fixes, p.fixes)
        self.places = kept

    def end_frame(self) -> Place | None:
        """Counts a frame's tests: the place to commit to, once one (with its near neighbours,
        :meth:`share_near`) has held ``commit_share`` of the belief for ``commit_frames`` frames
        in a row and had a believed fix, else None."""
        self._merge()
        ranked = self.shares()
        if not ranked:
            self.leader_id, self.streak = None, 0
            return None
        leader = ranked[0][0]
        share = self.share_near(leader)
        if share >= self.config.commit_share and leader.fixes:
            self.streak = self.streak + 1 if leader.id == self.leader_id else 1
        else:
            self.streak = 0
        self.leader_id = leader.id
        return leader if self.streak >= self.config.commit_frames else None

    def needs_global(self, time_s: float) -> bool:
        """Whether to ask a global search: no place left, most of the belief on "none of them",
        or no commit ``reseed_s`` after the last one."""
        if self.seeded_at_s is None or not self.places:
            return True
        return self.none_weight > 0.5 or time_s - self.seeded_at_s >= self.config.reseed_s

    def summary(self) -> list[dict]:
        """The places for a log or a report."""
        return [{"id": p.id, "x": float(p.pose[0]), "y": float(p.pose[1]), "yaw": float(p.pose[2]),
                 "weight": float(w), "tests": p.tests, "fixes": p.fixes} for p, w in self.shares()]


class Exploration:
    """The motion of a searching robot: a full turn in place, a short straight move along the
    freest direction under every live place that matters (weight 5 % or more), and again. It
    moves straight only where each such place knows its position within :data:`SURE_XY_STD_M`
    and sees :data:`MARGIN_M` free ahead; else it keeps turning.

    Commands are body velocities; the odometry (:meth:`moved`) tells how far each phase got.
    """

    RAY_M, STEP_M, MARGIN_M = 3.0, 0.1, 0.5
    SURE_XY_STD_M = 1.0  # a place less sure of its position than this allows no straight move

    def __init__(self, config: RelocalizeConfig):
        self.config = config
        self.phase, self.turned, self.driven, self.aim = "turn", 0.0, 0.0, 0.0

    def turn_in_place(self) -> None:
        """A full turn in place from now (the frames of a turn become one query: :mod:`._turn`)."""
        self.phase, self.turned = "turn", 0.0

    def moved(self, twist, dt: float) -> None:
        self.turned += abs(float(twist[2])) * dt
        self.driven += math.hypot(float(twist[0]), float(twist[1])) * dt

    def command(self, places: Places) -> np.ndarray:
        c = self.config
        if self.phase == "turn" and self.turned >= 2 * math.pi:
            self.aim = self._freest(places)
            self.phase, self.turned = "aim", 0.0
        if self.phase == "aim" and self.turned >= abs(self.aim):
            self.phase, self.driven = "go", 0.0
        if self.phase == "go" and (self.driven >= c.explore_m or self._free_ahead(places) < self.MARGIN_M):
            self.phase, self.turned = "turn", 0.0
        if self.phase == "turn":
            return np.array([0.0, 0.0, c.turn_rad_s])
        if self.phase == "aim":
            return np.array([0.0, 0.0, math.copysign(c.turn_rad_s, self.aim)])
        return np.array([c.explore_speed, 0.0, 0.0])

    def _free(self, places: Places, turn: float) -> float:
        """The straight distance free of obstacles at body heading ``turn`` under every place that matters."""
        heavy = [p for p, w in places.shares() if w >= 0.05] or [p for p, _ in places.shares()[:1]]
        if not heavy or any(math.sqrt(p.covariance[0, 0] + p.covariance[1, 1]) > self.SURE_XY_STD_M for p in heavy):
            return 0.0  # no place, or one that does not know where the walls are (a lost estimate)
        steps = np.arange(1, int(self.RAY_M / self.STEP_M) + 1) * self.STEP_M
        free = []
        for p in heavy:
            heading = p.pose[2] + turn
            points = p.pose[:2] + steps[:, None] * np.array([math.cos(heading), math.sin(heading)])
            blocked = np.flatnonzero(places.occupancy.code_at(points) != Occupancy.DRIVABLE)
            free.append(steps[blocked[0]] - self.STEP_M if len(blocked) else self.RAY_M)
        return float(min(free))

    def _free_ahead(self, places: Places) -> float:
        return self._free(places, 0.0)

    def _freest(self, places: Places) -> float:
        """The body turn (rad, within +-pi) to the freest heading of 16."""
        turns = np.linspace(-math.pi, math.pi, 16, endpoint=False)
        return float(turns[int(np.argmax([self._free(places, t) for t in turns]))])
