"""Warp kernels that score edge queries against templates at yaw shifts, and their numpy reference.

Score of template ``t`` at optical-axis column ``k`` (DESIGN.md, Matching)::

    S(t, k) = sum over query edges (i, o) of T_t[i, (k + o) mod W]

as an exact integer; divided by ``255 n`` it is the paper's similarity in [0, 1].
A batch is flattened into (query, template) pairs, each scored at its query's
shift range, so one launch serves queries with different windows.
"""

from __future__ import annotations

import numpy as np
import warp as wp


@wp.kernel
def score_pairs(
    templates: wp.array3d(dtype=wp.uint8),
    edge_rows: wp.array(dtype=wp.int32),
    edge_offsets: wp.array(dtype=wp.int32),
    edge_start: wp.array(dtype=wp.int32),
    pair_query: wp.array(dtype=wp.int32),
    pair_template: wp.array(dtype=wp.int32),
    shift_first: wp.array(dtype=wp.int32),
    shift_count: wp.array(dtype=wp.int32),
    scores: wp.array2d(dtype=wp.int32),
):
    """scores[p, s]: pair p's template at its query's s-th shift; -1 past the query's range."""
    p, s = wp.tid()
    q = pair_query[p]
    if s >= shift_count[q]:
        scores[p, s] = -1
        return
    width = templates.shape[2]
    k = (shift_first[q] + s) % width
    t = pair_template[p]
    total = int(0)
    for e in range(edge_start[q], edge_start[q + 1]):
        # offsets lie in (-W, W): one added W keeps the index non-negative.
        column = (k + edge_offsets[e] + width) % width
        total += int(templates[t, edge_rows[e], column])
    scores[p, s] = total


@wp.kernel
def best_shift(
    scores: wp.array2d(dtype=wp.int32),
    best_score: wp.array(dtype=wp.int32),
    best_index: wp.array(dtype=wp.int32),
):
    """Per pair, the highest score over its shifts and the first shift that reaches it."""
    p = wp.tid()
    top = int(-1)
    where = int(0)
    for s in range(scores.shape[1]):
        value = scores[p, s]
        if value > top:
            top = value
            where = s
    best_score[p] = top
    best_index[p] = where


def score_reference(template: np.ndarray, rows: np.ndarray, offsets: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """numpy reference: (len(columns),) int64 scores of one (H, W) template at optical-axis ``columns``."""
    width = template.shape[1]
    cols = (np.asarray(columns)[:, None] + np.asarray(offsets, np.int64)[None, :]) % width
    return template[np.asarray(rows, np.int64)[None, :], cols].astype(np.int64).sum(axis=1)
