"""One robot: camera frame to fused pose, and navigation.

Camera frame -> edge query (:func:`edge_query`); the EKF that fuses 50 Hz odometry
with late 1 Hz VGM fixes by augmented state (:class:`DelayedEkf`, models in casadi),
with the search window of Eq. 20 and the speed the uncertainty allows; the places a
robot without a pose keeps until motion settles which is right (``_hypotheses``); the
request loop, A* + DWA navigation and MCAP logging (``_agent``), and the sources a robot's
frames and odometry come from (``_sources``).

Public API::

    query = edge_query(frame, camera, cylinder)                 # or TooFewEdges
    ekf = DelayedEkf(load_config().ekf, pose, time_s=t)
    ekf.advance_to(t); ekf.update_twist(odometry); ekf.update_pose(fix, capture_time_s)
    window = ekf.search_window()                                # the next request's Eq. 20 window
"""

import importlib

# Imported on first use: the query path (OpenCV) runs where casadi is not installed (the GPU image).
_EXPORTS = {
    "Camera": "_query",
    "TooFewEdges": "_query",
    "edge_image": "_query",
    "edge_pixels": "_query",
    "edge_query": "_query",
    "load_camera": "_query",
    "check_mount_height": "_query",
    "pixels2query": "_query",
    "DelayedEkf": "_ekf",
    "EkfDiagnostics": "_ekf",
    "allowed_speed": "_ekf",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
