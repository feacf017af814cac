"""Scores edge queries against a map's panorama templates.

Warp kernels that score a batch of queries against templates at every yaw
shift, narrowed (Eq. 18) or global, and (next) the worker process that serves
them on a Zenoh queryable. Depends on numpy, warp and zenoh only, so it runs on
a bare GPU machine.

Public API::

    matcher = Matcher(open_map("maps/builtin-floor-s0-g0.2"), device="cuda:0")
    results = matcher.match(queries, windows)     # one launch for the batch
    results[0].best.x, results[0].best.yaw, results[0].hypotheses
"""

from ._kernels import score_reference
from ._matcher import Hypothesis, Matcher, MatchResult, wrap_angle

__all__ = ["Hypothesis", "MatchResult", "Matcher", "score_reference", "wrap_angle"]
