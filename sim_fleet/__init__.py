"""Simulated fleets and the evaluations that run on them.

A simulated camera (:class:`SimCamera`, shaded frames of a model ray-cast with Warp) and
``vgm eval`` (:func:`evaluate`, the paper's Section IV on rendered queries); robots with
odometry noise, routes and ground truth (each with the map's camera, or a rig of them:
``--cameras``); load tests, fuzzing, soaks and durability runs
(``vgm loadtest``, ``vgm fuzz``, ``vgm soak``, ``vgm durability``); the service processes they,
the benchmarks and the tests start (:class:`Service`, :func:`start_process`). May import every
other package.
"""

import importlib

# Imported on first use: the load test and the fuzzer run where OpenCV is not installed (the GPU image).
_EXPORTS = {
    "SimCamera": "_camera",
    "map_camera": "_camera",
    "reference_camera_matrix": "_camera",
    "DEFAULT_PRESET": "_camera_options",
    "PRESETS": "_camera_options",
    "SimCameraOptions": "_camera_options",
    "camera_options": "_camera_options",
    "Clutter": "_clutter",
    "write_dataset": "_dataset",
    "localize": "_eval",
    "evaluate_turns": "_turn_eval",
    "plot_turn_cdf": "_turn_eval",
    "turn_table": "_turn_eval",
    "evaluate": "_eval",
    "match_frame": "_eval",
    "sample_poses": "_eval",
    "Frame": "_loadtest",
    "load_frames": "_loadtest",
    "prerender": "_loadtest",
    "run_load": "_loadtest",
    "run_load_processes": "_loadtest",
    "summarize_load": "_loadtest",
    "SchedulerStats": "_services",
    "Service": "_services",
    "cpu_seconds": "_services",
    "free_endpoint": "_services",
    "free_port": "_services",
    "start_process": "_services",
    "stop_processes": "_services",
    "vgm_command": "_services",
    "wait_until_serving": "_services",
}
_RENAMED = {"evaluate": "main", "summarize_load": "summarize"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), _RENAMED.get(name, name))
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
