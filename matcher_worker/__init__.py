"""Scores edge queries against a map's panorama templates.

Warp kernels that score a batch of queries against templates at every yaw
shift: narrowed (Eq. 18) by brute force, global by an exact branch and bound
over max-pooled bound levels (``_search``, ``_store``); templates as uint8 or
2-bit codes, split into orientation channels for the default score; and the
worker process that serves them on a Zenoh queryable, batching the requests
that arrive within a few milliseconds into one launch. Depends on numpy, warp
and zenoh, and OpenCV for the orientation channels (``score="paper"`` needs none).

Public API::

    matcher = Matcher(open_map("maps/builtin-floor-s0-g0.2"), device="cuda:0", bits=2)
    results = matcher.match(queries, windows)     # the whole batch at once
    results[0].best.x, results[0].best.yaw, results[0].hypotheses
    results[0].p_right                            # how likely the pose is right (confidence-<score>.json)

    Worker(WorkerConfig("w0", [Path("maps/...")], device="cuda:0")).start()   # vgm worker
"""

from ._confidence import FEATURES, ConfidenceModel, fit_confidence, load_confidence, right_radius_m, roc_auc
from ._kernels import score_reference
from ._matcher import SCORES, Hypothesis, Matcher, MatchResult
from ._store import orientation_channels
from ._worker import Worker, WorkerConfig, result_reply

__all__ = ["FEATURES", "SCORES", "ConfidenceModel", "Hypothesis", "MatchResult", "Matcher", "Worker", "WorkerConfig",
           "fit_confidence", "load_confidence", "orientation_channels", "result_reply", "right_radius_m", "roc_auc",
           "score_reference"]
