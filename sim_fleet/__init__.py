"""Simulated fleets and the evaluations that run on them.

A simulated camera (:class:`SimCamera`, shaded frames of a model ray-cast with Warp) and
``vgm eval`` (:func:`evaluate`, the paper's Section IV on rendered queries); robots with
odometry noise, routes and ground truth; load tests, fuzzing, soaks and durability runs
(``vgm loadtest``, ``vgm fuzz``, ``vgm soak``, ``vgm durability``). May import every other
package.
"""

import importlib

# Imported on first use: the load test and the fuzzer run where OpenCV is not installed (the GPU image).
_EXPORTS = {
    "SimCamera": "_camera",
    "reference_camera_matrix": "_camera",
    "write_dataset": "_dataset",
    "localize": "_eval",
    "evaluate": "_eval",
}
_RENAMED = {"evaluate": "main"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), _RENAMED.get(name, name))
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
