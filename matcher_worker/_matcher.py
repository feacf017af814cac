"""The Matcher: a map's templates on one Warp device, scoring batches of edge queries."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np
import warp as wp

from fleet.mapdb import MapDatabase
from fleet.panorama import column2yaw
from fleet.query import EdgeQuery, SearchWindow

from ._kernels import best_shift, score_pairs

log = logging.getLogger(__name__)

if not logging.getLogger().isEnabledFor(logging.DEBUG):
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING


@dataclass(frozen=True)
class Hypothesis:
    """One candidate pose: a template's position and the yaw of its best shift."""

    x: float
    y: float
    yaw: float
    score: float  # in [0, 1]: mean template value under the query's edges / 255
    template: int
    column: int  # the optical axis column of the best shift


@dataclass(frozen=True)
class MatchResult:
    """The answer to one query: ``status`` ``ok`` with the best pose and top-K distinct hypotheses,
    or ``empty_window`` / ``empty_query`` and no pose.

    ``pose`` refines the best hypothesis between shifts (a parabola through the
    neighbouring shifts) and, if asked, between grid points (a quadratic through
    the 3 x 3 neighbouring templates' scores); ``covariance`` (3 x 3, x y yaw) is the spread of a
    softmax over that score surface plus the lattice's own quantization;
    ``ambiguity`` is the second hypothesis's score over the best's (near 1:
    another place looks the same).
    """

    status: str
    hypotheses: tuple[Hypothesis, ...] = field(default=())
    templates_scored: int = 0
    shifts_scored: int = 0
    pose: tuple[float, float, float] | None = None
    covariance: np.ndarray | None = None
    ambiguity: float | None = None

    @property
    def best(self) -> Hypothesis | None:
        return self.hypotheses[0] if self.hypotheses else None


def wrap_angle(angle: float) -> float:
    """``angle`` wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class Matcher:
    """Scores queries against a map's templates, brute force over each query's window.

    Args:
        db: an opened map database.
        device: Warp device, ``cpu`` or ``cuda:N``.

    Raises:
        ValueError: the device does not exist, or the templates do not fit in its memory.
    """

    def __init__(self, db: MapDatabase, *, device: str = "cpu"):
        wp.init()
        present = [str(d) for d in wp.get_devices()]
        if device not in present:
            raise ValueError(f"Warp device {device!r} is not available here; devices: {', '.join(present)}")
        self.device = wp.get_device(device)
        self.db = db
        self.width = db.cylinder.width
        self.positions = np.asarray(db.positions)
        need = int(db.templates.nbytes)
        if self.device.is_cuda and need > 0.9 * self.device.free_memory:
            raise ValueError(
                f"map {db.map_id} needs {need / 2**30:.2f} GiB for its templates; {device} has "
                f"{self.device.free_memory / 2**30:.2f} GiB free"
            )
        # On the CPU the memory-mapped file itself backs the array; on a GPU it is copied once.
        self.templates = wp.array(np.ascontiguousarray(db.templates), dtype=wp.uint8, device=self.device)
        self.device_bytes = need
        log.info("map %s on %s: %d templates, %.1f MB", db.map_id, self.device, db.template_count, need / 1e6)

    def match(
        self,
        queries: list[EdgeQuery],
        windows: list[SearchWindow | None] | None = None,
        *,
        top_k: int = 5,
        min_separation_m: float = 0.5,
        refine_xy: bool = False,
    ) -> list[MatchResult]:
        """Best pose and up to ``top_k`` distinct hypotheses for each query, in one launch.

        Args:
            queries: edge queries on this map's cylinder.
            windows: per query a narrowed search (Eq. 18), or None for all
                templates and all W shifts.
            top_k: hypotheses kept per query.
            min_separation_m: hypotheses closer than this to a better one are dropped.
            refine_xy: move the pose between grid points by a quadratic through the
                3 x 3 neighbours' scores. Off by default: on the 64 x 48 test maps it
                did not beat the grid pose (see the matcher issue's notes).
        """
        windows = list(windows) if windows is not None else [None] * len(queries)
        if len(windows) != len(queries):
            raise ValueError(f"{len(queries)} queries but {len(windows)} windows")
        pair_query, pair_template, shift_first, shift_count, edge_start = [], [], [], [], [0]
        rows, offsets, status = [], [], []
        for q, (query, window) in enumerate(zip(queries, windows)):
            if window is None:
                chosen = np.arange(len(self.positions))
                first, count = 0, self.width
            else:
                chosen = np.flatnonzero(window.template_mask(self.positions))
                camera_window = SearchWindow(window.x, window.y, window.yaw + query.yaw_offset_rad,
                                             window.m_d, window.m_theta)
                first, count = camera_window.shift_range(self.width)
            status.append("ok" if len(chosen) and query.size else ("empty_query" if len(chosen) else "empty_window"))
            if status[-1] != "ok":
                chosen = chosen[:0]
            pair_query.append(np.full(len(chosen), q, np.int32))
            pair_template.append(chosen.astype(np.int32))
            shift_first.append(first)
            shift_count.append(count)
            rows.append(query.rows.astype(np.int32))
            offsets.append(query.offsets.astype(np.int32))
            edge_start.append(edge_start[-1] + query.size)
        pair_query = np.concatenate(pair_query) if pair_query else np.zeros(0, np.int32)
        pair_template = np.concatenate(pair_template) if pair_template else np.zeros(0, np.int32)
        results = [MatchResult(status=s) for s in status]
        if len(pair_query) == 0:
            return results

        best, where = self._score(rows, offsets, edge_start, pair_query, pair_template, shift_first, shift_count)

        bounds = np.searchsorted(pair_query, np.arange(len(queries) + 1))
        for q, query in enumerate(queries):
            lo, hi = bounds[q], bounds[q + 1]
            if lo == hi:
                continue
            order = lo + np.argsort(-best[lo:hi], kind="stable")
            kept: list[Hypothesis] = []
            for p in order:
                t = int(pair_template[p])
                xy = self.positions[t]
                if any(math.hypot(xy[0] - h.x, xy[1] - h.y) < min_separation_m for h in kept):
                    continue
                column = (shift_first[q] + int(where[p])) % self.width
                yaw = wrap_angle(float(column2yaw(column, self.width)) - query.yaw_offset_rad)
                kept.append(Hypothesis(float(xy[0]), float(xy[1]), yaw, float(best[p]) / (255.0 * query.size),
                                       t, column))
                if len(kept) == top_k:
                    break
            results[q] = MatchResult("ok", tuple(kept), templates_scored=hi - lo, shifts_scored=shift_count[q])
        return self._refine(results, queries, rows, offsets, edge_start, refine_xy=refine_xy)

    def _score(self, rows, offsets, edge_start, pair_query, pair_template, shift_first, shift_count, *, full=False):
        """One launch of the scoring kernel; per pair the best score and shift (or all scores)."""
        dev = self.device
        scores = wp.empty((len(pair_query), max(shift_count)), dtype=wp.int32, device=dev)
        wp.launch(
            score_pairs,
            dim=scores.shape,
            inputs=[
                self.templates,
                wp.array(np.concatenate(rows), dtype=wp.int32, device=dev),
                wp.array(np.concatenate(offsets), dtype=wp.int32, device=dev),
                wp.array(np.asarray(edge_start, np.int32), dtype=wp.int32, device=dev),
                wp.array(np.asarray(pair_query, np.int32), dtype=wp.int32, device=dev),
                wp.array(np.asarray(pair_template, np.int32), dtype=wp.int32, device=dev),
                wp.array(np.asarray(shift_first, np.int32), dtype=wp.int32, device=dev),
                wp.array(np.asarray(shift_count, np.int32), dtype=wp.int32, device=dev),
            ],
            outputs=[scores],
            device=dev,
        )
        if full:
            return scores.numpy()
        best = wp.empty(len(pair_query), dtype=wp.int32, device=dev)
        where = wp.empty(len(pair_query), dtype=wp.int32, device=dev)
        wp.launch(best_shift, dim=len(pair_query), inputs=[scores], outputs=[best, where], device=dev)
        return best.numpy(), where.numpy()

    def _refine(self, results, queries, rows, offsets, edge_start, *, refine_xy, span=2, temperature=0.01):
        """Sub-grid, sub-shift pose, covariance and ambiguity for every ``ok`` result (one launch)."""
        grid = self.db.grid_m
        jobs = []
        for q, result in enumerate(results):
            if result.status != "ok":
                continue
            centre = self.positions[result.best.template]
            near = np.flatnonzero(np.all(np.abs(self.positions - centre) <= 1.01 * grid, axis=1))
            jobs.append((q, near))
        if not jobs:
            return results
        pair_query = np.concatenate([np.full(len(near), q, np.int32) for q, near in jobs])
        pair_template = np.concatenate([near for _, near in jobs]).astype(np.int32)
        first = [(results[q].best.column - span) % self.width if results[q].status == "ok" else 0
                 for q in range(len(results))]
        count = [2 * span + 1] * len(results)
        scores = self._score(rows, offsets, edge_start, pair_query, pair_template, first, count, full=True)
        step = 2 * math.pi / self.width
        offset = 0
        for q, near in jobs:
            surface = scores[offset : offset + len(near)].astype(np.float64) / (255.0 * queries[q].size)
            offset += len(near)
            best = results[q].best
            dxy = self.positions[near] - self.positions[best.template]
            centre_row = surface[int(np.flatnonzero(near == best.template)[0])]
            # Sub-shift: the parabola through the best shift and its two neighbours.
            left, mid, right = centre_row[span - 1 : span + 2]
            curvature = left - 2.0 * mid + right
            delta = float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5)) if curvature < 0 else 0.0
            # Sub-grid: a quadratic through the neighbours' best scores, when it has a maximum nearby.
            peak = surface.max(axis=1)
            shift_xy = np.zeros(2)
            if refine_xy and len(near) >= 6:
                u, v = dxy[:, 0] / grid, dxy[:, 1] / grid
                design = np.column_stack([np.ones_like(u), u, v, u * u, v * v, u * v])
                a = np.linalg.lstsq(design, peak, rcond=None)[0]
                hessian = np.array([[2 * a[3], a[5]], [a[5], 2 * a[4]]])
                if np.all(np.linalg.eigvalsh(hessian) < 0):
                    shift_xy = np.clip(np.linalg.solve(hessian, -a[1:3]), -0.5, 0.5) * grid
            x, y = self.positions[best.template] + shift_xy
            yaw = wrap_angle(best.yaw - delta * step)  # columns grow clockwise
            # Covariance: a softmax over the surface, plus the lattice's and the shifts' quantization.
            weight = np.exp((surface - surface.max()) / temperature)
            weight /= weight.sum()
            shifts = (np.arange(2 * span + 1) - span) * -step
            samples = np.column_stack([np.repeat(dxy, 2 * span + 1, axis=0), np.tile(shifts, len(near))])
            w = weight.ravel()
            mean = w @ samples
            covariance = (samples - mean).T @ ((samples - mean) * w[:, None])
            covariance += np.diag([grid**2 / 12, grid**2 / 12, step**2 / 12])
            others = results[q].hypotheses[1:]
            ambiguity = others[0].score / best.score if others and best.score > 0 else 0.0
            results[q] = replace(results[q], pose=(float(x), float(y), yaw), covariance=covariance,
                                 ambiguity=float(ambiguity))
        return results
