"""Scores edge queries against a map's panorama templates.

Warp kernels that score a batch of queries against templates at every yaw
shift: narrowed (Eq. 18) by brute force, global by an exact branch and bound
over max-pooled bound levels (``_search``, ``_store``); templates as uint8 or
2-bit codes; and (next) the worker process that serves them on a Zenoh
queryable. Depends on numpy, warp and zenoh only, so it runs on
a bare GPU machine.

Public API::

    matcher = Matcher(open_map("maps/builtin-floor-s0-g0.2"), device="cuda:0", bits=2)
    results = matcher.match(queries, windows)     # the whole batch at once
    results[0].best.x, results[0].best.yaw, results[0].hypotheses
"""

from ._kernels import score_reference
from ._matcher import Hypothesis, Matcher, MatchResult, wrap_angle

__all__ = ["Hypothesis", "MatchResult", "Matcher", "score_reference", "wrap_angle"]
