"""Exact scoring of (query, template, shift range) pairs, and the branch-and-bound global search.

Global search must find, for each query, the template and shift of the highest
exact score over all N templates and W shifts. Brute force costs N W n edge
reads. Branch and bound gets the same maximum from far fewer:

1. **coarse bounds** for every (template group, shift block) of the coarsest
   level of :mod:`._store`: the query's edges merged into (row, B-column cell)
   counts, scored on the level's pooled maxima. Cost about
   N / group * W / B * cells, a fraction of a percent of brute force.
2. **a lower bound**: the few highest-bounded blocks of each level (per query, by a
   histogram of its bounds), followed down to exact scores.
3. **finer bounds**, level by level, for the children of each block whose bound
   reaches ``keep_ratio`` times the lower bound, and at last **exact scores**
   of the finest surviving blocks.

A block whose upper bound is below the best exact score found cannot hold the
maximum, so the best pose equals brute force's (ties aside); every hypothesis
scoring at least ``keep_ratio`` times the best is scored exactly, too, and so are
the ``top_k`` best distinct places when asked for. All of it stays on the device:
per level only a count (and for the seeds a small histogram) comes back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from fleet import parallel

from ._kernels import best_shift, count_children, query_histogram, query_maximum, score_pairs, write_children
from ._store import TemplateStore


@dataclass
class EdgeSet:
    """Several queries' (row, offset, weight, orientation) edges, concatenated, on a device."""

    rows: wp.array
    offsets: wp.array
    weights: wp.array
    orientation: wp.array
    start: wp.array
    longest: int  # edges of the longest query

    @classmethod
    def build(cls, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], device) -> "EdgeSet":
        def cat(i):
            return np.concatenate([np.asarray(p[i], np.int32) for p in parts]) if parts else np.zeros(0, np.int32)

        sizes = [len(p[0]) for p in parts]
        return cls.of_arrays(cat(0), cat(1), cat(2), cat(3), np.asarray(sizes, np.int64), device)

    @classmethod
    def of_arrays(cls, rows, offsets, weights, orientation, sizes, device) -> "EdgeSet":
        """From the queries' edges already concatenated, ``sizes`` (Q,) of them per query."""
        start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
        arrays = (wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=device)
                  for a in (rows, offsets, weights, orientation, start))
        return cls(*arrays, longest=int(np.max(sizes)) if len(sizes) else 0)


def cell_edges(queries: list[tuple[np.ndarray, np.ndarray, np.ndarray]], block: int, device) -> EdgeSet:
    """Each ``(rows, offsets, orientation)`` query's edges merged per (row, ``block``-column cell of
    their offset, orientation), weighted by how many they are: a bound level's edges, for a whole
    batch in one sort."""
    sizes = [len(r) for r, _, _ in queries]
    query = np.repeat(np.arange(len(queries), dtype=np.int64), sizes)
    rows, offsets, orientation = (np.concatenate([np.asarray(q[i], np.int64) for q in queries]) if queries
                                  else np.zeros(0, np.int64) for i in range(3))
    # One int64 key, (query, row, cell, orientation): rows < 10^6, cells in (-5 10^5, 5 10^5), a batch < 2 10^6.
    keys = ((query * 1_000_000 + rows) * 1_000_000 + np.floor_divide(offsets, block) + 500_000) * 4 + orientation
    keys, counts = np.unique(keys, return_counts=True)
    orientation, keys = keys % 4, keys // 4
    cells, keys = keys % 1_000_000 - 500_000, keys // 1_000_000
    return EdgeSet.of_arrays(keys % 1_000_000, cells, counts, orientation,
                             np.bincount(keys // 1_000_000, minlength=len(queries)), device)


# A CPU launch is split only into parts of at least this many edge reads (about a millisecond):
# below it, handing a part to another thread costs more than it saves.
MIN_READS_PER_THREAD = 250_000


def launch_scores(source: wp.array, *, bits: int, levels: wp.array, channels: int, width: int, edges: EdgeSet,
                  pair_query: wp.array, pair_template: wp.array, pair_first: wp.array, pair_count: wp.array,
                  span: int, threads: int = 1, edge_chunk: int = 0) -> wp.array:
    """(pairs, span) int32 scores on the device, for pair arrays already there.

    On a CPU with ``threads`` > 1 the pairs are split into parts launched from as many threads.
    ``edge_chunk`` > 0: each (pair, shift)'s edges are summed in chunks of that many, in
    parallel (:attr:`TemplateStore.edge_chunk`; a GPU's way); 0: by one thread.
    """
    pairs = pair_query.shape[0]
    cpu = source.device.is_cpu
    chunk = edge_chunk or max(1, edges.longest)
    chunks = max(1, -(-edges.longest // chunk))
    scores = (wp.empty if chunks == 1 else wp.zeros)((pairs, span), dtype=wp.int32, device=source.device)
    if not pairs:
        return scores
    reads = pairs * span * max(1, edges.rows.shape[0] // max(1, edges.start.shape[0] - 1))
    parts = min(threads, max(1, reads // MIN_READS_PER_THREAD)) if cpu else 1

    def launch(part: slice) -> None:
        wp.launch(score_pairs, dim=(part.stop - part.start, chunks, span), device=source.device,
                  outputs=[scores[part]],
                  inputs=[source, bits, levels, channels, width, edges.rows, edges.offsets, edges.weights,
                          edges.orientation, edges.start, pair_query[part], pair_template[part], pair_first[part],
                          pair_count[part], chunk])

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
    edge_chunk: int = 0,
):
    """One launch over all pairs (split over ``threads`` on a CPU): per pair its best score and
    shift index, or (``full``) all its scores."""
    device = source.device
    pairs = len(pair_query)
    span = int(np.max(pair_count)) if pairs else 1
    scores = launch_scores(source, bits=bits, levels=levels, channels=channels, width=width, edges=edges, span=span,
                           threads=threads, edge_chunk=edge_chunk,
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


def _seed_thresholds(histogram: np.ndarray, maxima: np.ndarray, k: int) -> np.ndarray:
    """(Q,) per query the lowest value of the highest bin of ``histogram`` (Q, bins) over [0,
    maxima[q]] with at least ``k`` values in it and above (0 if fewer than ``k`` in all)."""
    bins = histogram.shape[1]
    at_or_above = np.cumsum(histogram[:, ::-1], axis=1)[:, ::-1]
    top_bin = np.maximum((at_or_above >= k).sum(axis=1) - 1, 0)
    return -(-top_bin * (maxima.astype(np.int64) + 1) // bins)


class _Levels:
    """One batch's walk down the bound levels, on the device: rows are (query, group, first
    block) pairs with their blocks' bounds (or, past the last level, templates and exact scores)."""

    HISTOGRAM_BINS = 512

    def __init__(self, store: TemplateStore, queries):
        self.store = store
        self.device = store.values.device
        self.queries = len(queries)
        self.edges = [cell_edges(queries, level.block, self.device) for level in store.bounds]
        self.mean_cells = [e.rows.shape[0] / max(1, len(queries)) for e in self.edges]
        self.exact_edges = EdgeSet.build([(r, o, np.ones(len(r)), a) for r, o, a in queries], self.device)
        self.mean_edges = self.exact_edges.rows.shape[0] / max(1, len(queries))
        self.bound_reads = self.exact_reads = 0

    def coarse(self) -> tuple[wp.array, list[wp.array]]:
        """Bounds of every (group, block) of the coarsest level for each query."""
        store, level = self.store, self.store.bounds[0]
        groups, blocks = len(level.member_start) - 1, store.width // level.block
        query = np.repeat(np.arange(self.queries), groups).astype(np.int32)
        group = np.tile(np.arange(groups), self.queries).astype(np.int32)
        pairs = [wp.array(a, dtype=wp.int32, device=self.device) for a in (query, group, np.zeros_like(query))]
        count = wp.full(len(query), blocks, dtype=wp.int32, device=self.device)
        scores = launch_scores(level.pooled, bits=8, levels=store.levels, channels=store.channels, width=blocks,
                               edges=self.edges[0], pair_query=pairs[0], pair_template=pairs[1], pair_first=pairs[2],
                               pair_count=count, span=blocks, threads=store.threads,
                               edge_chunk=store.edge_chunk)
        self.bound_reads += int(len(query) * blocks * self.mean_cells[0])
        return scores, pairs

    def top_thresholds(self, scores: wp.array, pairs: list[wp.array], k: int) -> wp.array:
        """(Q,) on the device: per query a bound that about its ``k`` highest rows reach
        (a histogram's bin edge: at least ``k``, and all rows of that bin)."""
        maxima = wp.full(self.queries, -1, dtype=wp.int32, device=self.device)
        wp.launch(query_maximum, dim=scores.shape, device=self.device, inputs=[scores, pairs[0]], outputs=[maxima])
        histogram = wp.zeros((self.queries, self.HISTOGRAM_BINS), dtype=wp.int32, device=self.device)
        wp.launch(query_histogram, dim=scores.shape, device=self.device, inputs=[scores, pairs[0], maxima],
                  outputs=[histogram])
        threshold = _seed_thresholds(histogram.numpy(), maxima.numpy(), k)
        return wp.array(threshold.astype(np.int32), dtype=wp.int32, device=self.device)

    def descend(self, l: int, scores: wp.array, pairs: list[wp.array], threshold: wp.array):
        """Level ``l`` rows -> the children of the blocks whose bound reaches their query's
        ``threshold``, scored at level ``l + 1`` (exactly, past the last); None if there are none."""
        store, device = self.store, self.device
        level = store.bounds[l]
        finer = store.bounds[l + 1] if l + 1 < len(store.bounds) else None
        child_start, children = level.children_on_device
        ratio = level.block // (finer.block if finer is not None else 1)
        cells = scores.shape[0] * scores.shape[1]
        if not cells:
            return None
        counts = wp.empty(cells, dtype=wp.int32, device=device)
        wp.launch(count_children, dim=scores.shape, device=device, outputs=[counts],
                  inputs=[scores, pairs[0], pairs[1], threshold, child_start])
        offsets = wp.empty(cells, dtype=wp.int32, device=device)
        wp.utils.array_scan(counts, offsets, inclusive=True)
        total = int(offsets[cells - 1 : cells].numpy()[0])
        if total == 0:
            return None
        child_pairs = [wp.empty(total, dtype=wp.int32, device=device) for _ in range(3)]
        wp.launch(write_children, dim=cells, device=device, outputs=child_pairs,
                  inputs=[counts, offsets, scores.shape[1], *pairs, child_start, children, ratio])
        count = wp.full(total, ratio, dtype=wp.int32, device=device)
        if finer is not None:
            source, bits, width, edges = finer.pooled, 8, store.width // finer.block, self.edges[l + 1]
            self.bound_reads += int(total * ratio * self.mean_cells[l + 1])
        else:
            source, bits, width, edges = store.values, store.bits, store.width, self.exact_edges
            self.exact_reads += int(total * ratio * self.mean_edges)
        scores = launch_scores(source, bits=bits, levels=store.levels, channels=store.channels, width=width,
                               edges=edges, pair_query=child_pairs[0], pair_template=child_pairs[1],
                               pair_first=child_pairs[2], pair_count=count, span=ratio, threads=store.threads,
                               edge_chunk=store.edge_chunk)
        return scores, child_pairs

    def to_exact(self, rows: tuple[wp.array, list[wp.array]], threshold_at) -> tuple[np.ndarray, ...]:
        """``rows`` of the coarsest level followed down every level, keeping at level ``l`` the
        blocks that reach ``threshold_at(l, rows)`` (a (Q,) device array), to the exact scores'
        rows on the host: (query, template, optical-axis column, score); none if nothing survives."""
        for l in range(len(self.store.bounds)):
            rows = self.descend(l, *rows, threshold_at(l, rows))
            if rows is None:
                return (np.zeros(0, np.int64),) * 4
        scores, pairs = rows
        best, where = _best(scores)
        q, t, first = (a.numpy().astype(np.int64) for a in pairs)
        return q, t, (first + where) % self.store.width, best.astype(np.int64)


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
    walk = _Levels(store, queries)
    nq, levels = len(queries), len(store.bounds)
    coarse = walk.coarse()

    # A first lower bound: each level's best few blocks (per query about ``seeds`` times 4 per
    # level above the last) followed down to exact scores.
    seeded = walk.to_exact(coarse, lambda l, rows: walk.top_thresholds(*rows, seeds * 4 ** (levels - 1 - l)))
    lower = np.zeros(nq, np.int64)
    np.maximum.at(lower, seeded[0], seeded[3])
    threshold = np.floor(keep_ratio * lower).astype(np.int64)
    if positions is not None and top_k > 1:
        q, t, s, _ = _best_per_template(seeded[0], seeded[1], seeded[3], seeded[2])
        kth = distinct_kth(q, t, s, positions, min_separation_m, top_k, nq)
        threshold = np.minimum(threshold, np.maximum(kth, np.floor(top_k_ratio * lower).astype(np.int64)))

    # Branch and bound: each level keeps the blocks whose bound reaches the threshold and scores
    # their children; only a count comes back per level.
    threshold_d = wp.array(threshold.astype(np.int32), dtype=wp.int32, device=store.values.device)
    found = walk.to_exact(coarse, lambda l, rows: threshold_d)
    q, t, c, s = (np.concatenate([a, b]) for a, b in zip(found, seeded))
    q, t, s, c = _best_per_template(q, t, s, c)
    keep = s >= threshold[q]
    return Candidates(q[keep], t[keep], s[keep], c[keep], walk.bound_reads, walk.exact_reads)
