"""The robot's EKF: 50 Hz odometry and late, sometimes wrong, 1 Hz VGM fixes (paper Section III).

Delay compensation by augmented state, as Autoware's ekf_localizer does: the state
holds the current step and the ``delay_slots - 1`` before it, ``predict_hz`` apart,
with their full joint covariance. A fix captured ``d`` steps ago updates slot
``d`` (observing that past pose), and the correlation carries the correction to
the present. A fix older than the stack is rejected.

Each fix passes a chi-square gate first: with ``y`` the residual (yaw wrapped
relative to the slot's yaw) and ``S = H P H' + R`` from the delayed slot, it is
accepted when ``y' S^-1 y`` is within the chi-square quantile of 3 degrees of
freedom at ``gate_probability``. (Autoware compares the square root of that
distance with a chi-square value; this compares like with like.) An accepted fix
is spread over ``pose_smoothing_steps`` steps, each with ``R`` times that many, so
one fix does not jerk the pose.

All times are seconds on the robot's clock (capture times of frames, and the
times the filter is stepped to).

Odometry samples between two prediction steps are fused as one update, when the
state is next read: odometry observes the present's velocities linearly, so k
samples ``z_i`` with noise ``R_i`` are exactly one sample of their
information-weighted mean with noise ``(sum R_i^-1)^-1``. At 50 Hz odometry and
10 Hz prediction this is a fifth of the updates of the stack (6 x ``delay_slots``
states), with the same result.

Covariance ellipse warnings: after every step the x-y covariance's 95 % ellipse is
checked; when its semi-major axis first grows beyond ``ellipse_warning_m`` (default:
the lost bound ``lost_xy_std_m``, which the ellipse crosses before sqrt(C_xx + C_yy)
does), a warning is counted in :class:`EkfDiagnostics` and logged (at most once per
30 s of filter time, with the count); it is armed again once the axis is back under
80 % of the bound.

Inputs from outside are checked before they are used (:mod:`._ranges`): a twist beyond a ground
robot's speeds, a fix beyond the map's coordinates or with a covariance that is not a bounded
positive semi-definite matrix is refused and counted (``EkfDiagnostics.refused``), as is an update
whose result would not be finite. Time is bounded too: :meth:`DelayedEkf.advance_to` takes at most
:data:`MAX_ADVANCE_STEPS` steps a call, and a jump past them restarts the filter's time base there
(logged) instead of stepping to it. Should the state turn non-finite anyway, :attr:`DelayedEkf.fault`
says why and :attr:`DelayedEkf.lost` is True: its owner drops the filter and searches.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from fleet.config import EkfConfig
from fleet.panorama import wrap_angle
from fleet.query import SearchWindow

from . import _models as models
from ._models import OMEGA, STATE_SIZE, THETA, VX, X, Y
from ._ranges import covariance_refusal, pose_refusal, twist_refusal

N = STATE_SIZE
ELLIPSE_PROBABILITY = 0.95
ELLIPSE_REARM = 0.8  # the warning is armed again below this share of the bound
MAX_WARNINGS = 20  # the diagnostics keep the latest this many warning texts
ELLIPSE_LOG_EVERY_S = 30.0  # a filter logs its ellipse warnings at most this often
# advance_to takes at most this many prediction steps a call: a minute at the default 10 Hz, longer than
# any pause of a live agent's loop (it steps every robot's filter at 10 Hz) or gap in its log, and about
# 50 ms of CPU on the thread all robots of a process share. A longer jump (a stamp far ahead: an hour
# was 36,000 steps, 1.8 s; the largest ROS 2 stamp 72 h of CPU) restarts the filter's time base instead.
MAX_ADVANCE_STEPS = 600
# After such a jump the pose and velocities have random-walked for the gap (the process noise over it,
# of at most a day: beyond, the numbers only grow), and the pose is at least this many times the lost
# bound uncertain: the filter knows nothing of where the robot went meanwhile, so it is lost.
JUMP_NOISE_MAX_S = 86_400.0
JUMP_LOST_FACTOR = 2.0

log = logging.getLogger(__name__)


@dataclass
class _QueuedFix:
    pose: np.ndarray  # (3,)
    capture_time_s: float
    noise: np.ndarray  # (3, 3), already multiplied by the smoothing steps
    steps_left: int


@dataclass
class EkfDiagnostics:
    accepted: int = 0
    rejected_gate: int = 0
    rejected_too_old: int = 0
    rejected_unsure: int = 0  # refused before the filter saw them: p_right below ekf.min_p_right
    rejected_in_a_row: int = 0
    refused_in_a_row: int = 0  # fixes refused for p_right or by the gate since the last accepted one
    steps_since_fix: int = 0
    last_mahalanobis2: float | None = None
    warnings: list[str] = field(default_factory=list)
    ellipse_warnings: int = 0  # times the 95 % ellipse grew beyond the bound
    ellipse_semi_major_m: float = 0.0  # the latest 95 % ellipse's semi-major axis
    # The latest accepted fix: (pose (3,), its measurement noise R (3, 3), capture time), for a
    # consistency check against the truth (NEES) where a simulator knows it.
    last_fix: tuple[np.ndarray, np.ndarray, float] | None = None
    # Inputs refused before use, by reason: out of range, or an update whose result would not be finite.
    refused: collections.Counter = field(default_factory=collections.Counter)
    time_restarts: int = 0  # jumps past MAX_ADVANCE_STEPS that restarted the time base

    def rejections(self) -> dict[str, int]:
        """Refused fixes by reason, as run summaries report them."""
        return {"gate": self.rejected_gate, "too_old": self.rejected_too_old, "p_right": self.rejected_unsure}


def fix_noise(config: EkfConfig, covariance=None) -> np.ndarray:
    """(3, 3) measurement noise R of a VGM fix: Table IV's fixed noise, widened by the reply's
    ``covariance`` (3, 3, or None) where it is wider, with ``use_reply_covariance`` (:func:`noise_at_least`)."""
    noise = np.diag([config.vgm_xy_std_m**2, config.vgm_xy_std_m**2, config.vgm_yaw_std_rad**2])
    if covariance is not None and config.use_reply_covariance:
        covariance = np.asarray(covariance, np.float64)
        if covariance.shape == (3, 3) and np.all(np.isfinite(covariance)) and \
                np.all(np.linalg.eigvalsh(0.5 * (covariance + covariance.T)) > 0):
            noise = noise_at_least(0.5 * (covariance + covariance.T), noise)
    return noise


def noise_at_least(covariance: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The smallest (3, 3) matrix that is at least both ``covariance`` and ``floor`` along every direction
    of the ``floor``'s metric: ``F^1/2 max(I, F^-1/2 C F^-1/2) F^1/2`` (eigenvalues clipped at 1).

    Where the reply is tighter than the fixed noise, the fixed noise; where it is wider (a peak
    smeared along a corridor), the reply's along that direction.
    """
    root = np.linalg.cholesky(floor)
    inverse = np.linalg.inv(root)
    whitened = inverse @ covariance @ inverse.T
    values, vectors = np.linalg.eigh(0.5 * (whitened + whitened.T))
    clipped = (vectors * np.maximum(values, 1.0)) @ vectors.T
    out = root @ clipped @ root.T
    return 0.5 * (out + out.T)


class DelayedEkf:
    """Augmented-state EKF over ``[x, y, theta, vx, vy, omega]``.

    Args:
        config: rates, noises, slots, gate (``[ekf]`` of the configuration).
        pose: (3,) initial ``x, y, theta``.
        time_s: the time of the initial state.
        pose_std: (3,) initial standard deviations of ``x, y, theta``.
        ellipse_warning_m: warn when the 95 % x-y ellipse's semi-major axis exceeds this
            (default ``config.lost_xy_std_m``).
        name: who the filter belongs to, in the warnings.
    """

    def __init__(self, config: EkfConfig, pose, *, time_s: float, pose_std=(1.0, 1.0, 0.5),
                 ellipse_warning_m: float | None = None, name: str = "ekf"):
        pose = np.asarray(pose, np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"initial pose must be 3 finite numbers, got {pose}")
        self.config = config
        self.dt = 1.0 / config.predict_hz
        self.slots = config.delay_slots
        self.time_s = float(time_s)
        state = np.zeros(N)
        state[[X, Y, THETA]] = pose[0], pose[1], wrap_angle(pose[2])
        self._state = np.tile(state, self.slots)
        single = np.diag([pose_std[0] ** 2, pose_std[1] ** 2, pose_std[2] ** 2, 0.5**2, 0.5**2, 0.5**2])
        # The past slots start as copies of the present: fully correlated.
        self._covariance = np.kron(np.ones((self.slots, self.slots)), single)
        self.gate = float(chi2.ppf(config.gate_probability, 3))
        self.queue: list[_QueuedFix] = []
        self.diagnostics = EkfDiagnostics()
        self.ellipse_warning_m = float(config.lost_xy_std_m if ellipse_warning_m is None else ellipse_warning_m)
        if not self.ellipse_warning_m > 0:
            raise ValueError(f"ellipse_warning_m must be positive, got {ellipse_warning_m}")
        self.name = name
        self._ellipse_scale = math.sqrt(float(chi2.ppf(ELLIPSE_PROBABILITY, 2)))
        self._ellipse_armed = True
        self._ellipse_logged_s = -math.inf
        self._q = models.process_noise(self.dt, config.process_accel_std, config.process_yaw_accel_std)
        self._twist_information = np.eye(3) / config.odometry_velocity_std**2
        # The odometry model is linear: its casadi Jacobian is the same at every state, so it is taken once.
        self._twist_h = models.twist_observation(np.zeros(N))[1]
        # Odometry not yet fused: sums of R_i^-1 and of R_i^-1 z_i (see the module docstring).
        self._odometry_information = np.zeros((3, 3))
        self._odometry_weighted = np.zeros(3)
        self._present_cache: tuple[np.ndarray, np.ndarray] | None = None
        self.failed: str | None = None  # why a prediction would have turned the state non-finite

    # The whole stack, fused with the odometry received so far (reads of the present need not be).

    @property
    def state(self) -> np.ndarray:
        """(6 K,) the stacked states, present first."""
        self._fuse_odometry()
        return self._state

    @property
    def covariance(self) -> np.ndarray:
        """(6 K, 6 K) their joint covariance."""
        self._fuse_odometry()
        return self._covariance

    # --- the present -----------------------------------------------------------------------------

    def _present(self) -> tuple[np.ndarray, np.ndarray]:
        """(6,) state and (6, 6) covariance of the present, with the odometry not fused yet: that update's
        rows for the present alone, so reading the pose (10 Hz per robot) never touches the whole stack."""
        if self._present_cache is None:
            x, p = self._state[:N].copy(), self._covariance[:N, :N].copy()
            if self._odometry_information.any():
                noise, twist = self._pending_odometry()
                h = self._twist_h
                s = h @ p @ h.T + noise
                gain = np.linalg.solve(s, h @ p).T  # P H' S^-1 of the present, (6, 3)
                x += gain @ (twist - h @ x)
                x[THETA] = wrap_angle(x[THETA])
                p -= gain @ s @ gain.T
            self._present_cache = (x, p)
        return self._present_cache

    @property
    def pose(self) -> np.ndarray:
        """(3,) current ``x, y, theta``."""
        return self._present()[0][[X, Y, THETA]]

    @property
    def velocity(self) -> np.ndarray:
        """(3,) current body ``vx, vy, omega``."""
        return self._present()[0][[VX, VX + 1, OMEGA]]

    @property
    def pose_covariance(self) -> np.ndarray:
        """(3, 3) current covariance of ``x, y, theta``."""
        idx = [X, Y, THETA]
        return self._present()[1][np.ix_(idx, idx)]

    @property
    def xy_std(self) -> float:
        """sqrt(C_xx + C_yy) of the current pose: the radius Eq. 20 adds."""
        p = self._present()[1]
        return math.sqrt(max(p[X, X] + p[Y, Y], 0.0))

    @property
    def fault(self) -> str | None:
        """Why the filter cannot be trusted at all (its state or covariance not finite), or None."""
        if self.failed is not None:
            return self.failed
        x, p = self._present()
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
            return "its state or covariance is not finite"
        return None

    @property
    def lost(self) -> bool:
        """Too uncertain, or too many fixes refused in a row, to trust the pose (or :attr:`fault`)."""
        return (self.failed is not None or not self.xy_std <= self.config.lost_xy_std_m
                or self.diagnostics.rejected_in_a_row >= self.config.lost_after_rejects
                or self.diagnostics.refused_in_a_row >= self.config.lost_after_refused)

    def covariance_ellipse(self, probability: float = ELLIPSE_PROBABILITY) -> tuple[float, float, float]:
        """The x-y confidence ellipse of the current pose: ``(semi-major m, semi-minor m, angle rad)``,
        the angle of the major axis from +x."""
        values, vectors = np.linalg.eigh(self._present()[1][:2, :2])
        scale = math.sqrt(float(chi2.ppf(probability, 2)))
        major, minor = (scale * math.sqrt(max(float(v), 0.0)) for v in values[::-1])
        return major, minor, math.atan2(vectors[1, 1], vectors[0, 1])

    def search_window(self) -> SearchWindow:
        """The narrowed search of Eq. 20 around the current pose."""
        c, (x, p) = self.config, self._present()
        return SearchWindow(float(x[X]), float(x[Y]), float(x[THETA]),
                            c.window_base_m + self.xy_std, c.window_base_rad + math.sqrt(p[THETA, THETA]))

    # --- prediction ------------------------------------------------------------------------------

    def step(self) -> None:
        """One prediction step of ``dt``: the slots shift back and a new present is predicted."""
        self._fuse_odometry()
        predicted, a = models.motion(self._state[:N], self.dt)
        predicted[THETA] = wrap_angle(predicted[THETA])
        p = self._covariance
        block = a @ p[:N, :N] @ a.T
        if not (np.all(np.isfinite(predicted)) and np.all(np.isfinite(block))):
            # Only the present is new: the past slots are the last step's. Kept as they were, time goes on.
            self.failed = self.failed or f"t={self.time_s:.1f} s: the prediction is not finite"
            self.time_s += self.dt
            return
        moved = np.empty_like(p)
        moved[N:, N:] = p[:-N, :-N]
        # Exactly symmetric, as the rest of the stack stays (the updates subtract W' W).
        moved[:N, :N] = 0.5 * (block + block.T) + self._q
        moved[:N, N:] = a @ p[:N, :-N]
        moved[N:, :N] = moved[:N, N:].T
        self._covariance = moved
        self._state = np.concatenate([predicted, self._state[:-N]])
        self._present_cache = None
        self.time_s += self.dt
        self.diagnostics.steps_since_fix += 1
        self._apply_queued()
        if self.xy_std > self.config.lost_xy_std_m and "position uncertain" not in self.diagnostics.warnings:
            self.diagnostics.warnings.append("position uncertain")
        self._check_ellipse()

    def _check_ellipse(self) -> None:
        """Warns once when the 95 % ellipse grows beyond the bound; armed again once it shrinks."""
        c = self._present()[1]
        # The larger eigenvalue of the 2 x 2 block, in closed form: this runs every step.
        half_trace, det = 0.5 * (c[0, 0] + c[1, 1]), c[0, 0] * c[1, 1] - c[0, 1] * c[1, 0]
        largest = half_trace + math.sqrt(max(half_trace * half_trace - det, 0.0))
        major = self._ellipse_scale * math.sqrt(max(largest, 0.0))
        d = self.diagnostics
        d.ellipse_semi_major_m = major
        if self._ellipse_armed and major > self.ellipse_warning_m:
            self._ellipse_armed = False
            d.ellipse_warnings += 1
            text = (f"t={self.time_s:.1f} s: 95 % position ellipse {major:.2f} m (semi-major) is beyond "
                    f"{self.ellipse_warning_m:.2f} m, {d.steps_since_fix * self.dt:.1f} s since the last fix")
            d.warnings = (d.warnings + [text])[-MAX_WARNINGS:]
            if self.time_s - self._ellipse_logged_s >= ELLIPSE_LOG_EVERY_S:
                self._ellipse_logged_s = self.time_s
                log.warning("%s: %s (%d such warnings so far)", self.name, text, d.ellipse_warnings)
        elif not self._ellipse_armed and major < ELLIPSE_REARM * self.ellipse_warning_m:
            self._ellipse_armed = True

    def advance_to(self, time_s: float) -> int:
        """Steps until the filter's time reaches ``time_s``; returns the steps taken (at most
        :data:`MAX_ADVANCE_STEPS`: a jump past them restarts the time base at ``time_s``, :meth:`_jump`)."""
        time_s = float(time_s)
        if not math.isfinite(time_s):
            raise ValueError(f"time must be finite, got {time_s}")
        if (time_s - self.time_s) / self.dt > MAX_ADVANCE_STEPS + 1:
            self._jump(time_s)
            return 0
        steps = 0
        while self.time_s + self.dt <= time_s + 1e-9:
            self.step()
            steps += 1
        return steps

    def _jump(self, time_s: float) -> None:
        """The filter's time moves to ``time_s`` at once: the pose and velocities stay, their uncertainty
        grows by the process noise of the gap and the pose's past the lost bound; the past slots become
        copies of the present (fully correlated, as at the start) and queued fixes are dropped."""
        gap = time_s - self.time_s
        self._fuse_odometry()
        present, p = self._state[:N].copy(), self._covariance[:N, :N].copy()
        p += models.process_noise(min(gap, JUMP_NOISE_MAX_S), self.config.process_accel_std,
                                  self.config.process_yaw_accel_std)
        lost_variance = (JUMP_LOST_FACTOR * self.config.lost_xy_std_m) ** 2
        p[X, X], p[Y, Y] = max(p[X, X], lost_variance), max(p[Y, Y], lost_variance)
        self._state = np.tile(present, self.slots)
        self._covariance = np.kron(np.ones((self.slots, self.slots)), p)
        self.queue = []
        self._present_cache = None
        self.diagnostics.time_restarts += 1
        log.warning("%s: asked to step %.3g s ahead at t=%.1f s, more than %d steps: its time restarts at "
                    "%.1f s, the pose kept and lost (%d such restarts)", self.name, gap, self.time_s,
                    MAX_ADVANCE_STEPS, time_s, self.diagnostics.time_restarts)
        self.time_s = time_s
        self._check_ellipse()

    # --- measurements ----------------------------------------------------------------------------

    def update_twist(self, twist, *, std: float | None = None) -> bool:
        """Odometry ``[vx, vy, omega]`` (body frame) at the present; False (counted) when it is beyond a
        ground robot's speeds (:func:`._ranges.twist_refusal`).

        Raises:
            ValueError: not 3 finite numbers, or ``std`` not a positive number (no decoder gives them).
        """
        twist = np.asarray(twist, np.float64)
        if twist.shape != (3,) or not np.all(np.isfinite(twist)):
            raise ValueError(f"twist must be 3 finite numbers, got {twist}")
        if std is not None and not (math.isfinite(std) and std > 0):
            raise ValueError(f"odometry std must be a positive number, got {std}")
        if (reason := twist_refusal(twist)) is not None:
            return self._refuse(reason)
        information = self._twist_information if std is None else np.eye(3) / std**2
        self._odometry_information += information
        self._odometry_weighted += information @ twist
        self._present_cache = None
        return True

    def _refuse(self, reason: str) -> bool:
        self.diagnostics.refused[reason.split(":")[0]] += 1
        return False

    def _pending_odometry(self) -> tuple[np.ndarray, np.ndarray]:
        """(3, 3) noise and (3,) twist of the odometry not fused yet, as one sample."""
        noise = np.linalg.inv(self._odometry_information)
        return noise, noise @ self._odometry_weighted

    def _fuse_odometry(self) -> None:
        """One update of the stack with the odometry received since the last (see the module docstring)."""
        if not self._odometry_information.any():
            return
        noise, twist = self._pending_odometry()
        self._odometry_information = np.zeros((3, 3))
        self._odometry_weighted = np.zeros(3)
        if not self._update(0, twist - self._twist_h @ self._state[:N], self._twist_h, noise):
            self._refuse("odometry update not finite")

    def update_pose(self, pose, capture_time_s: float, *, covariance=None) -> bool:
        """A VGM fix ``[x, y, theta]`` captured at ``capture_time_s``; True if accepted.

        ``covariance`` (3, 3) is the reply's: with ``use_reply_covariance`` the noise R is the
        larger of it and Table IV's fixed noise (:func:`noise_at_least`), never below the latter:
        the matcher's softmax covariance is far tighter than its fixes are right (issue 14).
        A fix beyond the map's coordinates (:func:`._ranges.pose_refusal`) or whose covariance is not a
        bounded positive semi-definite matrix is refused and counted, not toward lost.

        Raises:
            ValueError: not 3 finite numbers with a finite time (no decoder gives them).
        """
        pose = np.asarray(pose, np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)) or not math.isfinite(capture_time_s):
            raise ValueError(f"fix must be 3 finite numbers with a finite time, got {pose} at {capture_time_s}")
        reason = pose_refusal("fix", pose) or (None if covariance is None else
                                               covariance_refusal("fix covariance out of range", covariance))
        if reason is not None:
            return self._refuse(reason)
        c = self.config
        noise = fix_noise(c, covariance)
        slot = self._slot(capture_time_s)
        if slot is None:
            self.diagnostics.rejected_too_old += 1
            self.diagnostics.rejected_in_a_row += 1
            return False
        residual, h = self._pose_residual(pose, slot)
        s = h @ self.covariance[self._cols(slot)][:, self._cols(slot)] @ h.T + noise
        distance2 = float(residual @ np.linalg.solve(s, residual))
        self.diagnostics.last_mahalanobis2 = distance2
        if distance2 > self.gate:
            self.diagnostics.rejected_gate += 1
            self.diagnostics.rejected_in_a_row += 1
            self.diagnostics.refused_in_a_row += 1
            return False
        self.diagnostics.accepted += 1
        self.diagnostics.last_fix = (pose.copy(), noise, float(capture_time_s))
        self.diagnostics.rejected_in_a_row = 0
        self.diagnostics.refused_in_a_row = 0
        self.diagnostics.steps_since_fix = 0
        steps = c.pose_smoothing_steps
        self.queue.append(_QueuedFix(pose, float(capture_time_s), noise * steps, steps))
        self._apply_queued()
        return True

    def refuse_fix(self) -> None:
        """Counts a fix refused before the filter saw it (its p_right below ekf.min_p_right).

        Not toward ``lost_after_rejects``: one unsure fix says little about the estimate (a gate
        rejection contradicts it); five in a row made robots lost whose estimate was 0.1-0.3 m from
        the truth. A longer run (``lost_after_refused``: the matcher believes nothing around the
        estimate for that long, or refuses the rest by the gate) does: a robot carried elsewhere
        sees only unsure fixes around where it was, and would otherwise wait for its covariance to
        grow past ``lost_xy_std_m``.
        """
        self.diagnostics.refused_in_a_row += 1
        self.diagnostics.rejected_unsure += 1

    def saw_nothing(self) -> None:
        """A frame with too few edges to ask about: no fix, and toward ``lost_after_refused`` as
        an unsure one (a robot that sees a bare wall for that long turns round to search)."""
        self.diagnostics.refused_in_a_row += 1

    def _slot(self, capture_time_s: float) -> int | None:
        delay = int(round((self.time_s - capture_time_s) / self.dt))
        if delay >= self.slots:
            return None
        return max(delay, 0)  # a capture time ahead of the filter is taken as now

    def _cols(self, slot: int) -> slice:
        return slice(slot * N, (slot + 1) * N)

    def _pose_residual(self, pose: np.ndarray, slot: int) -> tuple[np.ndarray, np.ndarray]:
        predicted, h = models.pose_observation(self.state[self._cols(slot)])
        residual = pose - predicted
        residual[2] = wrap_angle(residual[2])
        return residual, h

    def _apply_queued(self) -> None:
        """Applies one share of every queued fix, at the slot of its capture time."""
        kept = []
        for fix in self.queue:
            slot = self._slot(fix.capture_time_s)
            if slot is None:
                continue  # fell off the stack
            residual, h = self._pose_residual(fix.pose, slot)
            if not self._update(slot, residual, h, fix.noise):
                self._refuse("fix update not finite")
                continue
            fix.steps_left -= 1
            if fix.steps_left > 0:
                kept.append(fix)
        self.queue = kept

    def _update(self, slot: int, residual: np.ndarray, h_slot: np.ndarray, noise: np.ndarray) -> bool:
        """EKF update of the whole stack with an observation of one slot (``h_slot`` is (m, 6)); False,
        the filter unchanged, when its result would not be finite."""
        cols = self._cols(slot)
        p_ht = self._covariance[:, cols] @ h_slot.T  # (6K, m)
        s = h_slot @ p_ht[cols] + noise
        # With S = L L' and W = L^-1 H P: the gain is W' L^-1 and P H' S^-1 H P is W' W, which numpy
        # computes as an exactly symmetric product, subtracted in place (the stack is 6K x 6K).
        try:
            chol = np.linalg.cholesky(s)
        except np.linalg.LinAlgError:  # S not positive definite: NaN in it, or no longer a covariance
            return False
        w = np.linalg.solve(chol, p_ht.T)  # (m, 6K)
        state = self._state + w.T @ np.linalg.solve(chol, residual)
        product = w.T @ w
        # |(W'W)_ij| <= sqrt((W'W)_ii (W'W)_jj): the diagonal is finite only if the whole product is.
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(product.diagonal()))):
            return False
        self._state = state
        self._covariance -= product
        self._state[THETA::N] = wrap_angle(self._state[THETA::N])
        self._present_cache = None
        return True


def allowed_speed(ekf: DelayedEkf, max_speed: float) -> float:
    """The speed the robot may drive at: full when well localized, falling to 0 as it gets lost
    (paper Sections III and V: speed from the covariance)."""
    if ekf.lost:
        return 0.0
    base = ekf.config.window_base_m
    share = (ekf.xy_std - base) / max(ekf.config.lost_xy_std_m - base, 1e-9)
    return float(max_speed * np.clip(1.0 - share, 0.0, 1.0))
