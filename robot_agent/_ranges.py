"""The physical ranges of what reaches a robot agent from outside, and the count of what it refuses.

Every message a robot's agent takes (odometry, frames, pose hints, camera calibrations; and the
commands ``vgm sim`` takes) comes from a process it does not control: one robot's certificate, or
any ROS 2 node on the domain. Its numbers are checked here against what a real robot can do
before they reach the filter or a resize:

* stamps within a window of this host's clock (:func:`stamp_refusal`);
* speeds and poses within :mod:`fleet.wire`'s physical bounds (:func:`twist_refusal`,
  :func:`pose_refusal`), a covariance symmetric positive semi-definite and bounded
  (:func:`covariance_refusal`, the wire's own check);
* a camera's size and intrinsics those of a real pinhole camera (:func:`camera_refusal`, which is
  :func:`fleet.images.camera_refusal`).

Each check returns None for a value in range, else the reason it is refused: its text up to the
first ``:`` is the reason it is counted under (:func:`count_refusal`), the rest says what and why.
"""

from __future__ import annotations

import collections
import logging

import numpy as np

from fleet import images, wire

log = logging.getLogger(__name__)

# --- stamps --------------------------------------------------------------------------------------
# A message's stamp (Unix ns) against the receiving host's clock. Robots and the fleet's hosts keep
# their clocks together with NTP or chrony (docs/ros2.md): within milliseconds. A stamp more than
# STAMP_AHEAD_S ahead is a clock that is not synchronized (at boot) or a forged stamp: taken, it would
# put the EKF in the future, and the fixes of the frames that follow would land behind its present
# by as much (the delay stack holds ekf.delay_slots / ekf.predict_hz, 2.5 s by default).
STAMP_AHEAD_S = 1.0
# A message's latency: milliseconds on Zenoh, a few seconds where a congested Wi-Fi link buffers, up
# to a second for a ROS 2 frame held for its CameraInfo. Older than this it is of no use to a filter
# whose delay stack holds 2.5 s, and a clock this far behind is not synchronized.
STAMP_BEHIND_S = 10.0

LOG_FIRST = 5  # refusals logged one by one; after that every 100th


def stamp_refusal(what: str, time_ns: int, now_ns: int) -> str | None:
    """Why a ``what`` stamped ``time_ns`` is refused on a host whose clock reads ``now_ns``, or None."""
    ahead_s = (int(time_ns) - int(now_ns)) / 1e9
    if ahead_s > STAMP_AHEAD_S:
        return (f"stamp ahead: {what} stamped {ahead_s:.3g} s ahead of this host's clock (at most "
                f"{STAMP_AHEAD_S:g} s: are the clocks synchronized?)")
    if -ahead_s > STAMP_BEHIND_S:
        return (f"stamp behind: {what} stamped {-ahead_s:.3g} s behind this host's clock (at most "
                f"{STAMP_BEHIND_S:g} s: too late to use, or the clocks are not synchronized)")
    return None


# --- speeds, poses, covariances ------------------------------------------------------------------


def twist_refusal(twist) -> str | None:
    """Why a body velocity ``(vx, vy, omega)`` is refused (beyond the wire's speed bounds), or None."""
    vx, vy, omega = (float(v) for v in twist)
    if abs(vx) <= wire.MAX_SPEED_M_S and abs(vy) <= wire.MAX_SPEED_M_S and abs(omega) <= wire.MAX_TURN_RAD_S:
        return None  # (also False for NaN)
    return (f"twist out of range: ({vx:.3g}, {vy:.3g}, {omega:.3g}); a ground robot's speeds are within "
            f"{wire.MAX_SPEED_M_S:g} m/s and {wire.MAX_TURN_RAD_S:g} rad/s")


def pose_refusal(what: str, pose) -> str | None:
    """Why a planar ``pose`` ``(x, y, yaw)`` is refused (beyond the wire's coordinate and angle bounds), or None."""
    x, y, yaw = (float(v) for v in pose)
    if abs(x) <= wire.MAX_COORDINATE_M and abs(y) <= wire.MAX_COORDINATE_M and abs(yaw) <= wire.MAX_ANGLE_RAD:
        return None
    return (f"{what} out of range: ({x:.3g}, {y:.3g}, {yaw:.3g}); coordinates are within "
            f"{wire.MAX_COORDINATE_M:g} m and angles within {wire.MAX_ANGLE_RAD:g} rad")


def covariance_refusal(what: str, covariance) -> str | None:
    """Why a (3, 3) covariance is refused (not finite, symmetric and positive semi-definite with no entry
    over :data:`fleet.wire.MAX_COVARIANCE`: the wire's own check of a reply's), or None."""
    matrix = np.asarray(covariance, np.float64)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        return f"{what}: must be 3 x 3 finite numbers, got {np.array2string(matrix.ravel(), precision=3)[:120]}"
    try:
        wire.symmetric_psd({"covariance": matrix.ravel().tolist()}, "covariance", size=3,
                           max_abs=wire.MAX_COVARIANCE)
    except wire.WireError as error:
        return f"{what}: {error}"
    return None


# --- cameras -------------------------------------------------------------------------------------
# A calibration's size and intrinsics are checked where any calibration from outside is read, in
# fleet.images (a ROS 2 CameraInfo's reader calls it too): one set of bounds.
camera_refusal = images.camera_refusal


# --- counting --------------------------------------------------------------------------------------


def count_refusal(counts: collections.Counter, reason: str, *, who: str, error: BaseException | None = None,
                  logger: logging.Logger = log) -> int:
    """Counts a refused message in ``counts`` under its ``reason``'s text up to the first ``:``, and logs
    it: the first :data:`LOG_FIRST` refusals and every 100th after at WARNING. With ``error``, an
    unexpected exception met on a message where ``reason`` says (a bug: a message must not end the
    process, nor log 50 tracebacks a second), it is counted as ``internal error (<its type>)`` and
    logged at ERROR with its traceback the first time. Returns the total refused so far."""
    if error is not None:
        reason = f"internal error ({type(error).__name__}): {reason}: {str(error)[:200]}"
    key = reason.split(":")[0]
    counts[key] += 1
    total = sum(counts.values())
    if error is not None and counts[key] == 1:
        logger.error("%s: dropped (%d so far): %s", who, total, reason, exc_info=error)
    elif total <= LOG_FIRST or total % 100 == 0:
        logger.warning("%s: dropped (%d so far): %s", who, total, reason)
    return total
