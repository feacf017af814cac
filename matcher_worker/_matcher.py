"""The Matcher: a map's templates on one Warp device, scoring batches of edge queries."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import warp as wp

from fleet import parallel
from fleet.mapdb import MapDatabase
from fleet.panorama import column2yaw, wrap_angle
from fleet.query import ANY_ORIENTATION, OTHER, VERTICAL, EdgeQuery, SearchWindow

from ._confidence import ConfidenceModel, load_confidence, model_path
from ._search import EdgeSet, global_search, score
from ._store import LatticeIndex, template_store_bytes, upload

log = logging.getLogger(__name__)

if not logging.getLogger().isEnabledFor(logging.DEBUG):
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING


# The similarities a Matcher can score with: "oriented" (each query edge against the templates'
# channel of its orientation, the default) and "paper" (Eq. 17 as published, orientation unused).
SCORES = ("oriented", "paper")

# A yaw this far from the best one is another view of the place, not the same peak.
YAW_LOOKALIKE_SEPARATION_RAD = math.radians(20.0)


@dataclass(frozen=True)
class Hypothesis:
    """One candidate pose: a template's position and the yaw of its best shift."""

    x: float
    y: float
    yaw: float
    score: float  # in [0, 1]: mean template value under the query's edges (in their channels) / an edge's value
    template: int
    column: int  # the optical axis column of the best shift
    p_right: float | None = None  # a global search's hypotheses each have one; a narrowed one's best only


@dataclass(frozen=True)
class MatchResult:
    """The answer to one query: ``status`` ``ok`` with the best pose and top-K distinct hypotheses,
    or ``empty_window`` / ``empty_query`` and no pose.

    ``pose`` refines the best hypothesis between shifts (a parabola through the
    neighbouring shifts) and, if asked, between grid points (a quadratic through
    the 3 x 3 neighbouring templates' scores); ``covariance`` (3 x 3, x y yaw) is the spread of a
    softmax over that score surface plus the lattice's own quantization;
    ``ambiguity`` is the best rival's score over the best's (near 1: another place looks
    the same): the second hypothesis, or in a global search the best template turned by at
    least :data:`YAW_LOOKALIKE_SEPARATION_RAD`, whichever scores higher; 0 when there is
    none, which for global search by branch and bound means no other place within
    ``keep_ratio`` of the best); ``features`` the evidence of :data:`._confidence.FEATURES`
    and ``p_right`` the probability, from the matcher's fitted confidence model, that the
    pose is within max(0.5 m, grid) and 5 degrees of the truth (None without a model).
    """

    status: str
    hypotheses: tuple[Hypothesis, ...] = field(default=())
    templates_scored: int = 0
    shifts_scored: int = 0
    pose: tuple[float, float, float] | None = None
    covariance: np.ndarray | None = None
    ambiguity: float | None = None
    features: dict[str, float] | None = None
    p_right: float | None = None

    @property
    def best(self) -> Hypothesis | None:
        return self.hypotheses[0] if self.hypotheses else None


class Matcher:
    """Scores queries against a map's templates: narrowed windows by brute force, global by branch and bound.

    Args:
        db: an opened map database.
        device: Warp device, ``cpu`` or ``cuda:N``.
        bits: 8 keeps the templates' uint8 values; 2 stores 2-bit codes (a quarter
            of the bytes; see :func:`two_bit_levels`).
        global_search: ``"bound"`` (branch and bound, same best pose) or ``"brute"``.
        score: ``"oriented"`` splits the templates into a near-vertical and an other
            orientation channel (:func:`orientation_channels`; twice the device memory) and
            scores each query edge in its own; ``"paper"`` is Eq. 17 as published.
        confidence: the model that turns a result's evidence into ``p_right``: a
            :class:`ConfidenceModel`, a path to one, or None for the one shipped for ``score``
            (``confidence-<score>.json``); ``False`` for none (``p_right`` stays None).
        threads: on a CPU, the threads each scoring launch is split over (default: every core
            this process may use); a GPU launch is never split. The orientation split at load
            uses as many on either device.

    Raises:
        ValueError: the device does not exist, the templates do not fit in its
            memory, or an option is unknown.
    """

    def __init__(self, db: MapDatabase, *, device: str = "cpu", bits: int = 8, global_search: str = "bound",
                 score: str = "oriented", confidence: ConfidenceModel | str | None | bool = None,
                 threads: int | None = None):
        wp.init()
        present = [str(d) for d in wp.get_devices()]
        if device not in present:
            raise ValueError(f"Warp device {device!r} is not available here; devices: {', '.join(present)}")
        if global_search not in ("bound", "brute"):
            raise ValueError(f"global_search must be 'bound' or 'brute', got {global_search!r}")
        if score not in SCORES:
            raise ValueError(f"score must be one of {', '.join(SCORES)}, got {score!r}")
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be a whole number of at least 1, got {threads!r}")
        self.score = score
        channels = 2 if score == "oriented" else 1
        if confidence is None:
            confidence = model_path(score) if model_path(score).exists() else False
        if isinstance(confidence, (str, Path)):
            confidence = load_confidence(confidence)
        if confidence and confidence.score != score:
            raise ValueError(f"the confidence model was fitted for the {confidence.score!r} score, not {score!r}")
        self.confidence: ConfidenceModel | None = confidence or None
        self.device = wp.get_device(device)
        self.db = db
        self.width = db.cylinder.width
        self.positions = np.asarray(db.positions)
        self.global_search = global_search
        self.lattice = LatticeIndex(self.positions, db.grid_m)
        count, height, width = db.templates.shape
        need = template_store_bytes(count, height, width, bits=bits, channels=channels)
        if self.device.is_cuda and need > 0.9 * self.device.free_memory:
            raise ValueError(
                f"map {db.map_id} needs {need / 2**30:.2f} GiB on the device; {device} has "
                f"{self.device.free_memory / 2**30:.2f} GiB free"
            )
        self.store = upload(db.templates, self.positions, db.grid_m, device=self.device, bits=bits, channels=channels,
                            threads=threads or parallel.usable_cpus())
        self.device_bytes = self.store.device_bytes
        # Template values read by the global searches by branch and bound so far, for benchmarks:
        # "queries" searched, "bound" reads on the bound levels, "exact" reads of exact scores
        # (brute force reads templates x W x edges per query).
        self.search_reads = {"queries": 0, "bound": 0, "exact": 0}
        log.info("map %s on %s: %d templates at %d bits, %s score, %.1f MB with bound levels", db.map_id,
                 self.device, count, bits, score, self.device_bytes / 1e6)

    def match(
        self,
        queries: list[EdgeQuery],
        windows: list[SearchWindow | None] | None = None,
        *,
        top_k: int = 5,
        min_separation_m: float = 0.5,
        refine_xy: bool = False,
        keep_ratio: float = 0.9,
    ) -> list[MatchResult]:
        """Best pose and up to ``top_k`` distinct hypotheses for each query.

        Args:
            queries: edge queries on this map's cylinder.
            windows: per query a narrowed search (Eq. 18), or None for all
                templates and all W shifts.
            top_k: hypotheses kept per query.
            min_separation_m: hypotheses closer than this to a better one are dropped.
            refine_xy: move the pose between grid points by a quadratic through the
                3 x 3 neighbours' scores. Off by default: on the 64 x 48 test maps it
                did not beat the grid pose (see the matcher issue's notes).
            keep_ratio: global search scores exactly every hypothesis above this
                share of the best; those below may be missing from ``hypotheses``.
        """
        windows = list(windows) if windows is not None else [None] * len(queries)
        if len(windows) != len(queries):
            raise ValueError(f"{len(queries)} queries but {len(windows)} windows")
        status, narrowed, wide = [], [], []
        for q, (query, window) in enumerate(zip(queries, windows)):
            chosen = None
            if window is not None:
                chosen = self.lattice.in_box(window.x, window.y, window.m_d)
            if chosen is not None and len(chosen) == 0:
                status.append("empty_window")
            elif query.size == 0:
                status.append("empty_query")
            else:
                status.append("ok")
                if window is None and self.global_search == "bound":
                    wide.append(q)
                else:
                    narrowed.append((q, chosen, window))
        results = [MatchResult(status=s) for s in status]
        exact_edges = EdgeSet.build([(q.rows, q.offsets, np.ones(q.size), q.orientations()) for q in queries],
                                    self.device)
        parts = []
        if narrowed:
            parts.append(self._narrowed(queries, narrowed, exact_edges))
        if wide:
            found = global_search(self.store, [(queries[q].rows, queries[q].offsets, queries[q].orientations())
                                               for q in wide],
                                  keep_ratio=keep_ratio, top_k=top_k, positions=self.positions,
                                  min_separation_m=min_separation_m)
            parts.append((np.asarray(wide)[found.query], found.template, found.score, found.column))
            for key, reads in (("queries", len(wide)), ("bound", found.bound_reads), ("exact", found.exact_reads)):
                self.search_reads[key] += int(reads)
        if not parts:
            return results
        pair_query, pair_template, best, column = (np.concatenate(a) for a in zip(*parts))
        order = np.lexsort((-best, pair_query))
        pair_query, pair_template, best, column = pair_query[order], pair_template[order], best[order], column[order]
        bounds = np.searchsorted(pair_query, np.arange(len(queries) + 1))
        for q, query in enumerate(queries):
            lo, hi = bounds[q], bounds[q + 1]
            if lo == hi:
                continue
            kept: list[Hypothesis] = []
            for p in range(lo, hi):
                t = int(pair_template[p])
                xy = self.positions[t]
                if any(math.hypot(xy[0] - h.x, xy[1] - h.y) < min_separation_m for h in kept):
                    continue
                yaw = wrap_angle(float(column2yaw(int(column[p]), self.width)) - query.yaw_offset_rad)
                kept.append(Hypothesis(float(xy[0]), float(xy[1]), yaw, float(best[p]) / (self.store.full_value * query.size),
                                       t, int(column[p])))
                if len(kept) == top_k:
                    break
            scored = len(self.positions) if windows[q] is None else hi - lo
            results[q] = MatchResult("ok", tuple(kept), templates_scored=scored,
                                     shifts_scored=self.width if windows[q] is None else self._shifts(query, windows[q])[1])
        return self._refine(results, queries, exact_edges, refine_xy=refine_xy, windows=windows, top_k=top_k)

    def _shifts(self, query: EdgeQuery, window: SearchWindow | None) -> tuple[int, int]:
        if window is None:
            return 0, self.width
        camera_window = SearchWindow(window.x, window.y, window.yaw + query.yaw_offset_rad, window.m_d, window.m_theta)
        return camera_window.shift_range(self.width)

    def _narrowed(self, queries, jobs, edges):
        """Brute force over each job's templates (all, without a window) and shift range."""
        pair_query, pair_template, first, count = [], [], [], []
        for q, chosen, window in jobs:
            chosen = np.arange(len(self.positions)) if chosen is None else chosen
            f, c = self._shifts(queries[q], window)
            pair_query.append(np.full(len(chosen), q))
            pair_template.append(chosen)
            first.append(np.full(len(chosen), f))
            count.append(np.full(len(chosen), c))
        pair_query, pair_template, first, count = (np.concatenate(a) for a in (pair_query, pair_template, first, count))
        best, where = self._exact(edges, pair_query, pair_template, first, count)
        return pair_query, pair_template, best, (first + where) % self.width

    def _exact(self, edges, pair_query, pair_template, first, count, *, full=False):
        return score(self.store.values, bits=self.store.bits, levels=self.store.levels, channels=self.store.channels,
                     width=self.width, edges=edges,
                     pair_query=pair_query, pair_template=pair_template, pair_first=first, pair_count=count, full=full,
                     threads=self.store.threads, edge_chunk=self.store.edge_chunk)

    def _turned(self, results, queries, edges, windows, top_k) -> dict[tuple[int, int], float]:
        """Per global query: its best place turned round joins the hypotheses (when it ranks in the
        ``top_k``), and per hypothesis ``(q, h)`` the best score of its template at a yaw at least
        :data:`YAW_LOOKALIKE_SEPARATION_RAD` from its own (one launch over every shift).

        Hypotheses keep each template's best shift only, so a place that looks the same turned
        round (a symmetric room, a corridor seen both ways) would otherwise never be a hypothesis,
        nor count as ambiguous. A narrowed window holds no such yaw.
        """
        jobs = [q for q, r in enumerate(results) if r.status == "ok" and windows[q] is None]
        if not jobs:
            return {}
        pairs = [(q, h.template) for q in jobs for h in results[q].hypotheses]
        rows = self._exact(edges, np.array([q for q, _ in pairs], np.int32), np.array([t for _, t in pairs], np.int32),
                           np.zeros(len(pairs), np.int64), np.full(len(pairs), self.width), full=True)
        row_of = {pair: row for pair, row in zip(pairs, rows)}
        separation = math.ceil(self.width * YAW_LOOKALIKE_SEPARATION_RAD / (2 * math.pi))
        full = self.store.full_value

        def far(row, column):
            distance = np.abs((np.arange(self.width) - column + self.width // 2) % self.width - self.width // 2)
            return np.where(distance >= separation, row, -1)

        out = {}
        for q in jobs:
            query, kept = queries[q], list(results[q].hypotheses)
            best = kept[0]
            away = far(row_of[(q, best.template)], best.column)
            column = int(np.argmax(away))
            twin = Hypothesis(best.x, best.y, wrap_angle(float(column2yaw(column, self.width)) - query.yaw_offset_rad),
                              float(away[column]) / (full * query.size), best.template, column)
            if away[column] >= 0 and (len(kept) < top_k or twin.score > kept[-1].score):
                kept = sorted(kept + [twin], key=lambda h: -h.score)[:top_k]
                results[q] = replace(results[q], hypotheses=tuple(kept))
            for h, hypothesis in enumerate(kept):
                turned = far(row_of[(q, hypothesis.template)], hypothesis.column)
                out[(q, h)] = max(float(turned.max()), 0.0) / (full * query.size)
        return out

    def _refine(self, results, queries, edges, *, refine_xy, windows, top_k, span=2, temperature=0.01):
        """Sub-grid, sub-shift pose, covariance, ambiguity and ``p_right`` for every ``ok`` result
        (one launch): for its best hypothesis, and in a global search for each of its hypotheses."""
        turned = self._turned(results, queries, edges, windows, top_k)
        jobs = []  # (query, hypothesis, the template's lattice neighbours)
        for q, result in enumerate(results):
            if result.status != "ok":
                continue
            for h in range(len(result.hypotheses) if windows[q] is None else 1):
                jobs.append((q, h, self.lattice.neighbours(result.hypotheses[h].template)))
        if not jobs:
            return results
        pair_query = np.concatenate([np.full(len(near), q, np.int32) for q, _, near in jobs])
        pair_template = np.concatenate([near for _, _, near in jobs]).astype(np.int32)
        first = np.concatenate([np.full(len(near), (results[q].hypotheses[h].column - span) % self.width)
                                for q, h, near in jobs])
        scores = self._exact(edges, pair_query, pair_template, first, np.full(len(first), 2 * span + 1), full=True)
        job_queries = [queries[q] for q, _, _ in jobs]
        job_best = [results[q].hypotheses[h] for q, h, _ in jobs]
        surfaces = np.split(scores.astype(np.float64), np.cumsum([len(near) for _, _, near in jobs])[:-1])
        rivals = [max([o.score for i, o in enumerate(results[q].hypotheses) if i != h] + [turned.get((q, h), 0.0)])
                  for q, h, _ in jobs]
        peaks = self._peaks(job_queries, job_best, [near for _, _, near in jobs],
                            [surface / (self.store.full_value * query.size)
                             for query, surface in zip(job_queries, surfaces)],
                            np.array(rivals), self._corrected(job_queries, job_best), refine_xy=refine_xy, span=span,
                            temperature=temperature, narrowed=np.array([windows[q] is not None for q, _, _ in jobs]))
        refined: dict[int, list[Hypothesis]] = {}
        for (q, h, _), (pose, covariance, ambiguity, features) in zip(jobs, peaks):
            hypotheses = results[q].hypotheses
            p_right = self.confidence.p_right(features) if self.confidence is not None else None
            refined.setdefault(q, list(hypotheses))[h] = replace(hypotheses[h], p_right=p_right)
            if h == 0:
                results[q] = replace(results[q], pose=pose, covariance=covariance, ambiguity=ambiguity,
                                     features=features, p_right=p_right)
        for q, hypotheses in refined.items():
            results[q] = replace(results[q], hypotheses=tuple(hypotheses))
        return results

    def _peaks(self, queries: list[EdgeQuery], best: list[Hypothesis], near: list[np.ndarray],
               surfaces: list[np.ndarray], rival: np.ndarray, corrected: np.ndarray, *, refine_xy: bool, span: int,
               temperature: float, narrowed: np.ndarray) -> list[tuple]:
        """Per hypothesis ``best[j]``: its pose, covariance, ambiguity and confidence features, from
        ``surfaces[j]`` ((len(near[j]), 2 span + 1): the scores of its lattice neighbours ``near[j]``
        around its shift) and its ``corrected`` score (:meth:`_corrected`). All at once: the
        neighbours are padded to the most any hypothesis has (padding weighs nothing)."""
        jobs, shifts = len(best), 2 * span + 1
        if not jobs:
            return []
        grid, step = self.db.grid_m, 2 * math.pi / self.width
        most = max(len(n) for n in near)
        present = np.zeros((jobs, most), bool)
        surface = np.full((jobs, most, shifts), -np.inf)
        index = np.zeros((jobs, most), np.int64)
        for j, (n, values) in enumerate(zip(near, surfaces)):
            present[j, : len(n)] = True
            surface[j, : len(n)] = values
            index[j, : len(n)] = n
        template = np.array([b.template for b in best])
        score = np.array([b.score for b in best])
        dxy = np.where(present[..., None], self.positions[index] - self.positions[template][:, None], 0.0)  # (J, M, 2)
        centre = np.argmax(present & (index == template[:, None]), axis=1)
        # Sub-shift: the parabola through the best shift and its two neighbours.
        left, mid, right = surface[np.arange(jobs), centre, span - 1 : span + 2].T
        curvature = left - 2.0 * mid + right
        delta = np.where(curvature < 0, np.clip(0.5 * (left - right) / np.where(curvature < 0, curvature, -1.0),
                                                -0.5, 0.5), 0.0)
        peak = surface.max(axis=2)  # (J, M), -inf where padded
        shift_xy = np.zeros((jobs, 2))
        if refine_xy:  # sub-grid: a quadratic through the neighbours' best scores, when it has a maximum nearby
            for j in np.flatnonzero(present.sum(axis=1) >= 6):
                u, v = dxy[j, present[j], 0] / grid, dxy[j, present[j], 1] / grid
                design = np.column_stack([np.ones_like(u), u, v, u * u, v * v, u * v])
                a = np.linalg.lstsq(design, peak[j, present[j]], rcond=None)[0]
                hessian = np.array([[2 * a[3], a[5]], [a[5], 2 * a[4]]])
                if np.all(np.linalg.eigvalsh(hessian) < 0):
                    shift_xy[j] = np.clip(np.linalg.solve(hessian, -a[1:3]), -0.5, 0.5) * grid
        xy = self.positions[template] + shift_xy
        # Covariance: a softmax over the surface, plus the lattice's and the shifts' quantization.
        top = surface.max(axis=(1, 2))
        weight = np.exp((surface - top[:, None, None]) / temperature)  # padding: exp(-inf) = 0
        weight /= weight.sum(axis=(1, 2), keepdims=True)
        samples = np.concatenate([np.repeat(dxy[:, :, None, :], shifts, axis=2),
                                  np.broadcast_to(((np.arange(shifts) - span) * -step)[None, None, :, None],
                                                  (jobs, most, shifts, 1))], axis=3).reshape(jobs, -1, 3)
        w = weight.reshape(jobs, -1)
        mean = np.einsum("js,jsk->jk", w, samples)
        centred = samples - mean[:, None, :]
        covariance = np.einsum("js,jsk,jsl->jkl", w, centred, centred) + np.diag([grid**2 / 12, grid**2 / 12,
                                                                                    step**2 / 12])
        ambiguity = np.where(score > 0, rival / np.where(score > 0, score, 1.0), 0.0)
        neighbours = present.copy()
        neighbours[np.arange(jobs), centre] = False
        count = neighbours.sum(axis=1)
        neighbour_mean = np.where(neighbours, peak, 0.0).sum(axis=1) / np.maximum(count, 1)
        # ``top`` is also the highest of the neighbours' peaks.
        sharpness = np.where((count > 0) & (top > 0), 1.0 - neighbour_mean / np.where(top > 0, top, 1.0), 0.0)
        rise = np.where(score > 0, np.maximum(top / np.where(score > 0, score, 1.0) - 1.0, 0.0), 0.0)
        out = []
        for j in range(jobs):
            features = {
                "score": best[j].score,
                "corrected": float(corrected[j]),
                "ambiguity": float(ambiguity[j]),
                "sharpness": float(sharpness[j]),
                "rise": float(rise[j]),
                "log_edges": math.log(max(queries[j].size, 1)),
                "global": float(not narrowed[j]),
            }
            yaw = wrap_angle(best[j].yaw - float(delta[j]) * step)  # columns grow clockwise
            out.append(((float(xy[j, 0]), float(xy[j, 1]), yaw), covariance[j], float(ambiguity[j]), features))
        return out

    def _corrected(self, queries: list[EdgeQuery], hypotheses: list[Hypothesis]) -> np.ndarray:
        """(len(queries),) each hypothesis's score less what its query's edges would score at random
        places of their rows (each in its channel) in its template: ``(s - e) / (1 - e)``, 0 at
        chance, 1 if perfect. All of a batch at once, from each query's edge count per row and
        orientation: per edge and query it cost more than the scoring."""
        height = self.store.row_means.shape[1]
        sizes = np.array([q.size for q in queries], np.int64)
        rows = np.concatenate([q.rows for q in queries]).astype(np.int64)
        orientation = np.concatenate([q.orientations() for q in queries]).astype(np.int64)
        job = np.repeat(np.arange(len(queries)), sizes)
        counts = np.bincount((job * height + rows) * 3 + np.minimum(orientation, ANY_ORIENTATION),
                             minlength=len(queries) * height * 3).reshape(len(queries), height, 3)
        means = self.store.row_means[[h.template for h in hypotheses]].astype(np.float64)  # (J, H, C)
        if self.store.channels == 1:
            chance = (counts.sum(axis=2) * means[:, :, 0]).sum(axis=1)
        else:  # vertical, other, and an edge of either orientation the larger of the two
            chance = (counts[:, :, VERTICAL] * means[:, :, VERTICAL] + counts[:, :, OTHER] * means[:, :, OTHER]
                      + counts[:, :, ANY_ORIENTATION] * means.max(axis=2)).sum(axis=1)
        e = chance / (self.store.full_value * np.maximum(sizes, 1))
        score = np.array([h.score for h in hypotheses])
        return np.where(e < 1.0, (score - e) / np.where(e < 1.0, 1.0 - e, 1.0), 0.0)
