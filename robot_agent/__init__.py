"""One robot: camera frame to fused pose, and navigation.

Camera frame -> edge query (:func:`edge_query`); the EKF that fuses 50 Hz odometry
with late 1 Hz VGM fixes by augmented state (:class:`DelayedEkf`, models in casadi),
with the search window of Eq. 20 and the speed the uncertainty allows; the places a
robot without a pose keeps until motion settles which is right (``_hypotheses``) and the
search that asks about them (``_search``); the agent that coordinates the request loop
(``_agent``; a request's purpose, ``_requests``), A* + DWA driving (``_driving``, over
``_navigation``) and MCAP logging (``_recording``); the sources a robot's
frames and odometry come from (``_sources``; a ROS 2 robot's topics over rmw_zenoh, ``_ros2``;
several cameras' videos as one rig, ``_rig``),
``vgm play``'s replay of a log through the same filter (``_play``), and the Rerun recording of
logs over their map (``_rerun``).

Public API::

    query = edge_query(frame, camera, cylinder)                 # or TooFewEdges
    ekf = DelayedEkf(load_config().ekf, pose, time_s=t)
    ekf.advance_to(t); ekf.update_twist(odometry); ekf.update_pose(fix, capture_time_s)
    window = ekf.search_window()                                # the next request's Eq. 20 window
    agent = RobotAgent(config, db, camera, send, robot_id="r-0", initial_pose=(x, y, yaw), log_writer=writer)
    agent.summary(xy_errors_m=errors)                           # the numbers every driver reports
    result = replay(config, "robot.mcap")                       # the log through the EKF again
    write_recording([Path("robot.mcap")], rrd=default_rrd_path(Path("robot.mcap")))   # Rerun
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
    "replay": "_play",
    "run_agents": "_live",
    "run_live": "_live",
    "Ros2Source": "_sources",
    "ZenohSource": "_sources",
    "Ros2Link": "_ros2",
    "map_to_odom": "_ros2",
    "RobotAgent": "_agent",
    "DwaPlanner": "_navigation",
    "Limits": "_navigation",
    "NoPath": "_navigation",
    "astar": "_navigation",
    "astar_cells": "_navigation",
    "take_fix": "_agent",
    "describe_replay": "_play",
    "stamp_refusal": "_ranges",
    "count_refusal": "_ranges",
    "write_recording": "_rerun",
    "default_rrd_path": "_rerun",
    "robot_ids": "_rerun",
}
_RENAMED = {"describe_replay": "describe"}  # public name -> the module's name for it
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), _RENAMED.get(name, name))
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
