"""What a robot asks: a request's purpose (:class:`Purpose`) and the :class:`fleet.wire.LocalizeRequest` it sends.

A request is for one of three things: tracking (a narrowed search around the filter's pose, Eq. 20),
a global search (no window: a robot without a pose), or testing one place a searching robot holds
(a narrowed search around that place). The agent keeps each unanswered request's purpose by its
``seq``, so that the reply goes where it belongs; the log's request header names the kind.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from fleet import wire

from ._query import Camera

NARROWED_DEADLINE_S = 2.0  # a request's deadline on the wall clock (the service answers deadline_exceeded)
GLOBAL_DEADLINE_S = 8.0


@dataclass(frozen=True)
class Purpose:
    """What a request is for: ``track``, ``global``, or ``place`` (the test of place ``place_id``)."""

    kind: Literal["track", "global", "place"]
    place_id: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("track", "global", "place"):
            raise ValueError(f"unknown request purpose {self.kind!r}")
        if (self.place_id is not None) != (self.kind == "place"):
            raise ValueError(f"a place id goes with a place test, and only with one: {self!r}")


TRACK = Purpose("track")
GLOBAL = Purpose("global")


def localize_request(*, robot_id: str, map_id: str, seq: int, capture_time_ns: int, query, camera: Camera,
                     window, top_k: int) -> wire.LocalizeRequest:
    """The request for ``query`` (captured at ``capture_time_ns``) with ``window`` (None: global) and
    ``camera``'s calibration; its deadline counts from now on the wall clock."""
    c = camera
    return wire.LocalizeRequest(
        robot_id=robot_id, map_id=map_id, seq=seq, capture_time_ns=capture_time_ns, query=query,
        camera={"width": c.width, "height": c.height, "fx": float(c.matrix[0, 0]), "fy": float(c.matrix[1, 1]),
                "cx": float(c.matrix[0, 2]), "cy": float(c.matrix[1, 2]),
                "distortion": [float(v) for v in c.distortion]},
        window=window, top_k=top_k,
        # A global search reads every template: seconds on a CPU worker, not the narrowed ~10 ms.
        deadline_ns=time.time_ns() + int((NARROWED_DEADLINE_S if window is not None else GLOBAL_DEADLINE_S) * 1e9))
