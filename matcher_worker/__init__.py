"""Scores edge queries against a map's panorama templates.

Warp kernels that score a batch of queries against templates at every yaw
shift: narrowed (Eq. 18) by brute force, global by an exact branch and bound
over max-pooled bound levels (``_search``, ``_store``); templates as uint8 or
2-bit codes; and the worker process that serves them on a Zenoh queryable,
batching the requests that arrive within a few milliseconds into one launch.
Depends on numpy, warp and zenoh only, so it runs on a bare GPU machine.

Public API::

    matcher = Matcher(open_map("maps/builtin-floor-s0-g0.2"), device="cuda:0", bits=2)
    results = matcher.match(queries, windows)     # the whole batch at once
    results[0].best.x, results[0].best.yaw, results[0].hypotheses

    Worker(WorkerConfig("w0", [Path("maps/...")], device="cuda:0")).start()   # vgm worker
"""

from ._kernels import score_reference
from ._matcher import Hypothesis, Matcher, MatchResult, wrap_angle
from ._worker import Worker, WorkerConfig

__all__ = ["Hypothesis", "MatchResult", "Matcher", "Worker", "WorkerConfig", "score_reference", "wrap_angle"]
