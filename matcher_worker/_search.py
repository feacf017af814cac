"""Exact scoring of (query, template, shift range) pairs, and the branch-and-bound global search.

Global search must find, for each query, the template and shift of the highest
exact score over all N templates and W shifts. Brute force costs N W n edge
reads. Branch and bound gets the same maximum from far fewer:

1. **coarse bounds** for every (template group, shift block) of the coarsest
   level of :mod:`._store`: the query's edges merged into (row, B-column cell)
   counts, scored on the level's pooled maxima. Cost about
   N / group * W / B * cells, a fraction of a percent of brute force.
2. **a lower bound**: the few highest-bounded blocks of each level, followed down
   to exact scores.
3. **finer bounds**, level by level, for the children of each block whose bound
   reaches ``keep_ratio`` times the lower bound, and at last **exact scores**
   of the finest surviving blocks.

A block whose upper bound is below the best exact score found cannot hold the
maximum, so the best pose equals brute force's (ties aside); every hypothesis
scoring at least ``keep_ratio`` times the best is scored exactly, too, and so are
the ``top_k`` best distinct places when asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from fleet import parallel

from ._kernels import best_shift, count_children, score_pairs, write_children
from ._store import TemplateStore


@dataclass
class EdgeSet:
    """Several queries' (row, offset, weight, orientation) edges, concatenated, on a device."""

    rows: wp.array
    offsets: wp.array
    weights: wp.array
    orientation: wp.array
    start: wp.array

    @classmethod
    def build(cls, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], device) -> "EdgeSet":
        def cat(i):
            return np.concatenate([np.asarray(p[i], np.int32) for p in parts]) if parts else np.zeros(0, np.int32)

        start = np.cumsum([0] + [len(p[0]) for p in parts]).astype(np.int32)
        return cls(*(wp.array(a, dtype=wp.int32, device=device) for a in (cat(0), cat(1), cat(2), cat(3), start)))


def query_cells(rows: np.ndarray, offsets: np.ndarray, orientation: np.ndarray, block: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edges merged per (row, ``block``-column cell of their offset, orientation):
    ``(rows, cells, counts, orientation)``."""
    cells = np.floor_divide(np.asarray(offsets, np.int64), block)
    keys = (np.asarray(rows, np.int64) * 1_000_000 + (cells + 500_000)) * 4 + np.asarray(orientation, np.int64)
    keys, counts = np.unique(keys, return_counts=True)
    cell_keys, orientation = keys // 4, keys % 4
    return cell_keys // 1_000_000, cell_keys % 1_000_000 - 500_000, counts, orientation


# A CPU launch is split only into parts of at least this many edge reads (about a millisecond):
# below it, handing a part to another thread costs more than it saves.
MIN_READS_PER_THREAD = 250_000


def launch_scores(source: wp.array, *, bits: int, levels: wp.array, channels: int, width: int, edges: EdgeSet,
                  pair_query: wp.array, pair_template: wp.array, pair_first: wp.array, pair_count: wp.array,
                  span: int, threads: int = 1) -> wp.array:
    """(pairs, span) int32 scores on the device, for pair arrays already there.

    On a CPU with ``threads`` > 1 the pairs are split into parts launched from as many threads.
    """
    pairs = pair_query.shape[0]
    scores = wp.empty((pairs, span), dtype=wp.int32, device=source.device)
    if not pairs:
        return scores
    reads = pairs * span * max(1, edges.rows.shape[0] // max(1, edges.start.shape[0] - 1))
    parts = min(threads, max(1, reads // MIN_READS_PER_THREAD)) if source.device.is_cpu else 1

    def launch(part: slice) -> None:
        wp.launch(score_pairs, dim=(part.stop - part.start, span), device=source.device, outputs=[scores[part]],
                  inputs=[source, bits, levels, channels, width, edges.rows, edges.offsets, edges.weights,
                          edges.orientation, edges.start, pair_query[part], pair_template[part], pair_first[part],
                          pair_count[part]])

    parallel.run_split(launch, pairs, threads=parts)
    return scores


def score(
    source: wp.array,
    *,
    bits: int,
    levels: wp.array,
    channels: int,
    width: int,
    edges: EdgeSet,
    pair_query: np.ndarray,
    pair_template: np.ndarray,
    pair_first: np.ndarray,
    pair_count: np.ndarray,
    full: bool = False,
    threads: int = 1,
):
    """One launch over all pairs (split over ``threads`` on a CPU): per pair its best score and
    shift index, or (``full``) all its scores."""
    device = source.device
    pairs = len(pair_query)
    span = int(np.max(pair_count)) if pairs else 1
    scores = launch_scores(source, bits=bits, levels=levels, channels=channels, width=width, edges=edges, span=span,
                           threads=threads,
                           **{name: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=device) for name, a in
                              (("pair_query", pair_query), ("pair_template", pair_template),
                               ("pair_first", pair_first), ("pair_count", pair_count))})
    if full:
        return scores.numpy()
    return _best(scores)


def _best(scores: wp.array) -> tuple[np.ndarray, np.ndarray]:
    pairs = scores.shape[0]
    best = wp.empty(pairs, dtype=wp.int32, device=scores.device)
    where = wp.empty(pairs, dtype=wp.int32, device=scores.device)
    if pairs:
        wp.launch(best_shift, dim=pairs, inputs=[scores], outputs=[best, where], device=scores.device)
    return best.numpy(), where.numpy()


@dataclass
class Candidates:
    """Exactly scored (query, template) pairs: each template's best score and optical-axis column."""

    query: np.ndarray
    template: np.ndarray
    score: np.ndarray
    column: np.ndarray
    bound_reads: int = 0  # edge reads spent on bounds, for the benchmark
    exact_reads: int = 0  # edge reads spent on exact scores


def _best_per_template(query, template, best, column) -> tuple[np.ndarray, ...]:
    """Keeps, per (query, template), the highest score (and its column; of a tie the first given),
    sorted by query and template."""
    if not len(query):
        return query, template, best, column
    query, template, best = (np.asarray(a, np.int64) for a in (query, template, best))
    # One int64 sort key, (query, template) then score high to low: a fifth of a three-key lexsort's time.
    pair = query * (int(template.max()) + 1) + template
    top = int(best.max())
    order = np.argsort(pair * (top - int(best.min()) + 1) + (top - best), kind="stable")
    pair = pair[order]
    first = np.ones(len(order), bool)
    first[1:] = pair[1:] != pair[:-1]
    keep = order[first]
    return query[keep], template[keep], best[keep], np.asarray(column)[keep]


def _top_per_query(query: np.ndarray, value: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` highest ``value`` of each query; rows come grouped by query."""
    bounds = np.flatnonzero(np.diff(query, prepend=-1, append=-1))
    picks = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi - lo <= k:
            picks.append(np.arange(lo, hi))
        else:
            picks.append(lo + np.argpartition(-value[lo:hi], k - 1)[:k])
    return np.concatenate(picks) if picks else np.zeros(0, np.int64)


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For rows with ``counts`` children each: (parent row, child rank) of every child."""
    parent = np.repeat(np.arange(len(counts)), counts)
    return parent, np.arange(len(parent)) - np.repeat(np.cumsum(counts) - counts, counts)


class _Search:
    """The levels of one batch's branch and bound; candidates are (query, group, block) rows."""

    def __init__(self, store: TemplateStore, queries):
        self.store = store
        device = store.values.device
        self.edges = [EdgeSet.build([query_cells(r, o, a, level.block) for r, o, a in queries], device)
                      for level in store.bounds]
        self.cell_counts = [np.diff(e.start.numpy()) for e in self.edges]
        self.exact_edges = EdgeSet.build([(r, o, np.ones(len(r)), a) for r, o, a in queries], device)
        self.edge_counts = np.array([len(r) for r, _, _ in queries])
        self.bound_reads = self.exact_reads = 0

    def bounds(self, l: int, query, group, first, count):
        """Level ``l`` bounds of each row's blocks ``first .. first + count``, flattened to rows."""
        level = self.store.bounds[l]
        scores = score(level.pooled, bits=8, levels=self.store.levels, channels=self.store.channels,
                       width=self.store.width // level.block,
                       edges=self.edges[l], pair_query=query, pair_template=group, pair_first=first,
                       pair_count=count, full=True, threads=self.store.threads)
        self.bound_reads += int(np.sum(self.cell_counts[l][query] * count))
        row, rank = _expand(count)
        return query[row], group[row], first[row] + rank, scores[row, rank].astype(np.int64)

    def refine(self, l: int, query, group, block):
        """Rows of level ``l`` -> their children's rows at level ``l + 1`` (bounds, or exact scores past the last)."""
        start, children = self.store.bounds[l].children
        counts = start[group + 1] - start[group]
        row, rank = _expand(counts)
        child = children[start[group[row]] + rank]
        ratio = self.store.bounds[l].block // (self.store.bounds[l + 1].block if l + 1 < len(self.store.bounds) else 1)
        first, count = block[row] * ratio, np.full(len(row), ratio)
        if l + 1 < len(self.store.bounds):
            return self.bounds(l + 1, query[row], child, first, count)
        return self.exact(query[row], child, first, count)

    def exact(self, query, template, first, count):
        store = self.store
        best, where = score(store.values, bits=store.bits, levels=store.levels, channels=store.channels,
                            width=store.width,
                            edges=self.exact_edges, pair_query=query, pair_template=template, pair_first=first,
                            pair_count=count, threads=store.threads)
        self.exact_reads += int(np.sum(self.edge_counts[query] * count))
        return query, template, (first + where) % store.width, best.astype(np.int64)


def distinct_kth(query: np.ndarray, template: np.ndarray, score: np.ndarray, positions: np.ndarray,
                 min_separation_m: float, k: int, queries: int) -> np.ndarray:
    """(queries,) per query the score of the ``k``-th place picked greedily, best first, among
    ``(query, template, score)`` rows, each at least ``min_separation_m`` from those picked
    before (0 where fewer than ``k`` are distinct): the hypotheses' own rule (:meth:`Matcher.match`)."""
    kth = np.zeros(queries, np.int64)
    order = np.lexsort((-score, query))
    bounds = np.searchsorted(query[order], np.arange(queries + 1))
    for q in range(queries):
        picked: list[np.ndarray] = []
        for row in order[bounds[q]:bounds[q + 1]]:
            xy = positions[template[row]]
            if all(np.hypot(*(xy - p)) >= min_separation_m for p in picked):
                picked.append(xy)
                if len(picked) == k:
                    kth[q] = score[row]
                    break
    return kth


def global_search(
    store: TemplateStore,
    queries: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    *,
    keep_ratio: float = 0.9,
    seeds: int = 64,
    top_k: int = 1,
    positions: np.ndarray | None = None,
    min_separation_m: float = 0.5,
    top_k_ratio: float = 0.85,
) -> Candidates:
    """Branch and bound over all templates and shifts for each ``(rows, offsets, orientation)`` query.

    Args:
        keep_ratio: blocks bounded below ``keep_ratio`` times the best exact score
            are dropped; 1 keeps only what can hold the maximum.
        seeds: per query and level, the highest-bounded blocks followed down to
            exact scores for the first lower bound.
        top_k, positions, min_separation_m, top_k_ratio: with ``positions`` ((N, 2) template
            x-y), the threshold also goes down to the ``top_k``-th distinct place among the
            seeds' exact scores (:func:`distinct_kth`), but not below ``top_k_ratio`` of the
            best: the ``top_k`` best distinct places above that are scored exactly. (All the way
            down it cost twice a single-place search on the built-in floor, 0.85 a fifth more;
            ``bench/top_k.py`` measures how often the right place lies below.)
    """
    if not 0 < keep_ratio <= 1:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    if top_k < 1:
        raise ValueError(f"top_k must be at least 1, got {top_k}")
    search = _Search(store, queries)
    device = store.values.device
    nq, levels = len(queries), len(store.bounds)
    groups = len(store.bounds[0].member_start) - 1
    blocks = store.width // store.bounds[0].block
    query = np.repeat(np.arange(nq), groups).astype(np.int32)
    group = np.tile(np.arange(groups), nq).astype(np.int32)
    pairs = [wp.array(a, dtype=wp.int32, device=device) for a in (query, group, np.zeros_like(query))]
    top_scores = launch_scores(store.bounds[0].pooled, bits=8, levels=store.levels, channels=store.channels,
                               width=blocks,
                               edges=search.edges[0], pair_query=pairs[0], pair_template=pairs[1],
                               pair_first=pairs[2], pair_count=wp.full(len(query), blocks, dtype=wp.int32,
                                                                        device=device), span=blocks,
                               threads=store.threads)
    search.bound_reads += int(np.sum(search.cell_counts[0][query]) * blocks)

    # A first lower bound: follow each level's best few blocks down to exact scores (on the host: few rows).
    flat = top_scores.numpy().ravel().astype(np.int64)
    rows = (np.repeat(query, blocks), np.repeat(group, blocks), np.tile(np.arange(blocks), len(query)), flat)
    for l in range(levels):
        keep = _top_per_query(rows[0], rows[3], seeds * 4 ** (levels - 1 - l))
        rows = search.refine(l, rows[0][keep], rows[1][keep], rows[2][keep])
    seeded = rows
    lower = np.zeros(nq, np.int64)
    np.maximum.at(lower, seeded[0], seeded[3])
    threshold = np.floor(keep_ratio * lower).astype(np.int64)
    if positions is not None and top_k > 1:
        q, t, s, _ = _best_per_template(seeded[0], seeded[1], seeded[3], seeded[2])
        kth = distinct_kth(q, t, s, positions, min_separation_m, top_k, nq)
        threshold = np.minimum(threshold, np.maximum(kth, np.floor(top_k_ratio * lower).astype(np.int64)))

    # Branch and bound on the device: each level keeps the blocks whose bound reaches the
    # threshold and writes out their children; only a count comes back per level.
    threshold_d = wp.array(threshold.astype(np.int32), dtype=wp.int32, device=device)
    scores = top_scores
    mean_edges = float(np.mean(search.edge_counts))
    found = (np.zeros(0, np.int64),) * 4
    for l in range(levels):
        child_start, children = store.bounds[l].children_on_device
        finer = store.bounds[l + 1] if l + 1 < levels else None
        ratio = store.bounds[l].block // (finer.block if finer is not None else 1)
        cells = scores.shape[0] * scores.shape[1]
        counts = wp.empty(cells, dtype=wp.int32, device=device)
        wp.launch(count_children, dim=scores.shape, device=device, outputs=[counts],
                  inputs=[scores, pairs[0], pairs[1], threshold_d, child_start])
        offsets = wp.empty(cells, dtype=wp.int32, device=device)
        wp.utils.array_scan(counts, offsets, inclusive=False)
        total = int(offsets[cells - 1 : cells].numpy()[0] + counts[cells - 1 : cells].numpy()[0]) if cells else 0
        if total == 0:
            break
        children_pairs = [wp.empty(total, dtype=wp.int32, device=device) for _ in range(3)]
        wp.launch(write_children, dim=cells, device=device, outputs=children_pairs,
                  inputs=[counts, offsets, scores.shape[1], *pairs, child_start, children, ratio])
        pairs = children_pairs
        count = wp.full(total, ratio, dtype=wp.int32, device=device)
        if finer is not None:
            scores = launch_scores(finer.pooled, bits=8, levels=store.levels, channels=store.channels,
                                   width=store.width // finer.block,
                                   edges=search.edges[l + 1], pair_query=pairs[0], pair_template=pairs[1],
                                   pair_first=pairs[2], pair_count=count, span=ratio, threads=store.threads)
            search.bound_reads += int(total * ratio * np.mean(search.cell_counts[l + 1]))
        else:
            scores = launch_scores(store.values, bits=store.bits, levels=store.levels, channels=store.channels,
                                   width=store.width,
                                   edges=search.exact_edges, pair_query=pairs[0], pair_template=pairs[1],
                                   pair_first=pairs[2], pair_count=count, span=ratio, threads=store.threads)
            search.exact_reads += int(total * ratio * mean_edges)
            best, where = _best(scores)
            q, t, first = (a.numpy().astype(np.int64) for a in pairs)
            found = (q, t, (first + where) % store.width, best.astype(np.int64))
    q, t, c, s = (np.concatenate([a, b]) for a, b in zip(found, seeded))
    q, t, s, c = _best_per_template(q, t, s, c)
    keep = s >= threshold[q]
    return Candidates(q[keep], t[keep], s[keep], c[keep], search.bound_reads, search.exact_reads)
