"""Warp kernels that score edge queries against templates at yaw shifts, and their numpy reference.

Score of template ``t`` at optical-axis column ``k`` (the paper's Eq. 17; README.md, "Serving a fleet")::

    S(t, k) = sum over query edges (i, o) of T_t[i, (k + o) mod W]

as an exact integer; divided by ``255 n`` it is the paper's similarity in [0, 1].
A batch is flattened into (query, template) pairs, each with its own range of
shifts, so one launch serves queries with different windows, and the global
search's bound levels (:class:`._store.BoundLevel`, searched by :mod:`._search`) run through the
same kernel: their "templates" are max-pooled arrays and their "edges" weighted cells.

Templates are stored either as one uint8 value per pixel or as 2-bit codes,
four pixels per byte (the low bits hold the leftmost pixel), that a small
table turns back into values. A template of two orientation channels (the
default score, :mod:`._store`) interleaves them: pixel ``c`` of channel ``o`` is
stored value ``2 c + o`` of its row, and each query edge reads its own channel
(an edge of unknown orientation the larger of the two).
"""

from __future__ import annotations

import numpy as np
import warp as wp


ANY_ORIENTATION = wp.constant(2)  # fleet.query.ANY_ORIENTATION


@wp.func
def stored_value(
    templates: wp.array3d(dtype=wp.uint8), bits: int, levels: wp.array(dtype=wp.int32), t: int, row: int, i: int
) -> int:
    if bits == 8:
        return int(templates[t, row, i])
    packed = int(templates[t, row, i >> 2])
    return levels[(packed >> ((i & 3) * 2)) & 3]


@wp.func
def template_value(
    templates: wp.array3d(dtype=wp.uint8),
    bits: int,
    levels: wp.array(dtype=wp.int32),
    channels: int,
    t: int,
    row: int,
    column: int,
    orientation: int,
) -> int:
    if channels == 1:
        return stored_value(templates, bits, levels, t, row, column)
    if orientation == ANY_ORIENTATION:
        return wp.max(stored_value(templates, bits, levels, t, row, 2 * column),
                      stored_value(templates, bits, levels, t, row, 2 * column + 1))
    return stored_value(templates, bits, levels, t, row, 2 * column + orientation)


@wp.kernel
def score_pairs(
    templates: wp.array3d(dtype=wp.uint8),
    bits: int,
    levels: wp.array(dtype=wp.int32),
    channels: int,
    width: int,
    edge_rows: wp.array(dtype=wp.int32),
    edge_offsets: wp.array(dtype=wp.int32),
    edge_weights: wp.array(dtype=wp.int32),
    edge_orientation: wp.array(dtype=wp.int32),
    edge_start: wp.array(dtype=wp.int32),
    pair_query: wp.array(dtype=wp.int32),
    pair_template: wp.array(dtype=wp.int32),
    pair_first: wp.array(dtype=wp.int32),
    pair_count: wp.array(dtype=wp.int32),
    edge_chunk: int,
    scores: wp.array2d(dtype=wp.int32),
):
    """scores[p, s]: pair p's template at shift ``pair_first[p] + s``; -1 past the pair's count.

    ``width`` is the number of columns (pixels, not bytes) of a template row, each of
    ``channels`` values; edge offsets lie in (-width, width). Thread ``(p, c, s)`` sums the
    query's edges ``c edge_chunk .. (c + 1) edge_chunk``: with one chunk (``edge_chunk`` at
    least the longest query) it writes the score, with more it adds its part to ``scores``,
    which must then start at zero. Chunks let a GPU run thousands of edges in parallel; one
    thread walking them all in turn waits on each read.
    """
    p, c, s = wp.tid()
    if s >= pair_count[p]:
        if c == 0:
            scores[p, s] = -1
        return
    q = pair_query[p]
    lo = edge_start[q] + c * edge_chunk
    hi = wp.min(lo + edge_chunk, edge_start[q + 1])
    if lo >= hi and c > 0:
        return
    k = (pair_first[p] + s) % width
    t = pair_template[p]
    total = int(0)
    for e in range(lo, hi):
        # offsets lie in (-W, W): one added W keeps the index non-negative.
        column = (k + edge_offsets[e] + width) % width
        total += edge_weights[e] * template_value(templates, bits, levels, channels, t, edge_rows[e], column,
                                                  edge_orientation[e])
    if c == 0 and edge_start[q] + edge_chunk >= edge_start[q + 1]:
        scores[p, s] = total  # the only chunk: a plain store (the CPU path, and short queries)
    else:
        wp.atomic_add(scores, p, s, total)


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


@wp.kernel
def query_maximum(scores: wp.array2d(dtype=wp.int32), pair_query: wp.array(dtype=wp.int32),
                  maxima: wp.array(dtype=wp.int32)):
    """maxima[q]: the highest of query q's pairs' scores (``maxima`` starts at -1)."""
    p, s = wp.tid()
    wp.atomic_max(maxima, pair_query[p], scores[p, s])


@wp.kernel
def query_histogram(scores: wp.array2d(dtype=wp.int32), pair_query: wp.array(dtype=wp.int32),
                    maxima: wp.array(dtype=wp.int32), histogram: wp.array2d(dtype=wp.int32)):
    """histogram[q, b]: how many of query q's scores lie in bin b of [0, maxima[q]] cut into
    ``histogram.shape[1]`` equal bins (-1, past a pair's count, in none)."""
    p, s = wp.tid()
    value = scores[p, s]
    if value < 0:
        return
    q = pair_query[p]
    bins = histogram.shape[1]
    wp.atomic_add(histogram, q, int(wp.int64(value) * wp.int64(bins) // wp.int64(maxima[q] + 1)), 1)


@wp.kernel
def count_children(
    scores: wp.array2d(dtype=wp.int32),
    pair_query: wp.array(dtype=wp.int32),
    pair_group: wp.array(dtype=wp.int32),
    threshold: wp.array(dtype=wp.int32),
    child_start: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
):
    """counts[p S + s]: the children of block ``s`` of pair ``p`` if its bound reaches its query's threshold, else 0."""
    p, s = wp.tid()
    value = scores[p, s]
    n = int(0)
    if value >= 0 and value >= threshold[pair_query[p]]:
        g = pair_group[p]
        n = child_start[g + 1] - child_start[g]
    counts[p * scores.shape[1] + s] = n


@wp.kernel
def write_children(
    counts: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    shifts_per_pair: int,
    pair_query: wp.array(dtype=wp.int32),
    pair_group: wp.array(dtype=wp.int32),
    pair_first: wp.array(dtype=wp.int32),
    child_start: wp.array(dtype=wp.int32),
    children: wp.array(dtype=wp.int32),
    ratio: int,
    out_query: wp.array(dtype=wp.int32),
    out_group: wp.array(dtype=wp.int32),
    out_first: wp.array(dtype=wp.int32),
):
    """Writes the surviving blocks' children, block ``i``'s ending at ``offsets[i]`` (an inclusive scan of ``counts``).

    A child covers its parent's block ``pair_first[p] + s`` as ``ratio`` finer blocks from
    ``(pair_first[p] + s) * ratio``.
    """
    i = wp.tid()
    n = counts[i]
    if n == 0:
        return
    p = i // shifts_per_pair
    g = pair_group[p]
    first = (pair_first[p] + i % shifts_per_pair) * ratio
    start = offsets[i] - n
    for c in range(n):
        out_query[start + c] = pair_query[p]
        out_group[start + c] = children[child_start[g] + c]
        out_first[start + c] = first


@wp.kernel
def pack_codes(
    values: wp.array3d(dtype=wp.uint8),
    code_of_value: wp.array(dtype=wp.int32),
    first: int,
    packed: wp.array3d(dtype=wp.uint8),
):
    """packed[first + b, r, j]: the 2-bit codes of values[b, r, 4j .. 4j + 3] (past the row's end: 0)."""
    b, r, j = wp.tid()
    width = values.shape[2]
    byte = int(0)
    for i in range(4):
        c = 4 * j + i
        if c < width:
            byte = byte | (code_of_value[int(values[b, r, c])] << (2 * i))
    packed[first + b, r, j] = wp.uint8(byte)


@wp.kernel
def pool_shifts(
    values: wp.array3d(dtype=wp.uint8),
    value_of: wp.array(dtype=wp.int32),
    channels: int,
    block: int,
    first: int,
    pooled: wp.array3d(dtype=wp.uint8),
):
    """pooled[first + b, r, C m + o] = max of value_of[values[b, r, C c + o]] over c in
    [m block, m block + 2 block - 1) mod W, for each of the C = ``channels`` channels o.

    ``value_of`` maps a stored value to the one the exact kernel scores (the
    identity, or a 2-bit code's level), so the pooled maximum bounds that score.
    """
    b, r, i = wp.tid()
    width = values.shape[2] // channels
    m = i // channels
    o = i - m * channels
    top = int(0)
    for k in range(2 * block - 1):
        top = wp.max(top, value_of[int(values[b, r, ((m * block + k) % width) * channels + o])])
    pooled[first + b, r, i] = wp.uint8(top)


@wp.kernel
def group_max(
    pooled: wp.array3d(dtype=wp.uint8),
    member_start: wp.array(dtype=wp.int32),
    members: wp.array(dtype=wp.int32),
    grouped: wp.array3d(dtype=wp.uint8),
):
    """grouped[g, r, m] = max over the group's member templates of pooled[t, r, m]."""
    g, r, m = wp.tid()
    top = wp.uint8(0)
    for i in range(member_start[g], member_start[g + 1]):
        top = wp.max(top, pooled[members[i], r, m])
    grouped[g, r, m] = top


def score_reference(
    template: np.ndarray, rows: np.ndarray, offsets: np.ndarray, columns: np.ndarray, weights: np.ndarray | None = None,
    orientation: np.ndarray | None = None,
) -> np.ndarray:
    """numpy reference: (len(columns),) int64 scores of one template at optical-axis ``columns``.

    ``template`` is (H, W), or (H, W, 2) orientation channels that each edge's ``orientation``
    (0, 1, or 2 for the larger) picks from.
    """
    width = template.shape[1]
    cols = (np.asarray(columns)[:, None] + np.asarray(offsets, np.int64)[None, :]) % width
    if template.ndim == 3:
        either = np.concatenate([template, template.max(axis=2, keepdims=True)], axis=2)  # (H, W, 3)
        values = either[np.asarray(rows, np.int64)[None, :], cols,
                        np.asarray(orientation, np.int64)[None, :]].astype(np.int64)
    else:
        values = template[np.asarray(rows, np.int64)[None, :], cols].astype(np.int64)
    if weights is not None:
        values = values * np.asarray(weights, np.int64)[None, :]
    return values.sum(axis=1)
