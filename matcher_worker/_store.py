"""A map's templates on one Warp device: the exact values (uint8 or 2-bit codes) and the bound levels.

The global search (:mod:`._search`) prunes with upper-bound levels built here
once per map. At a level of shift block ``B``, ``pooled[t, r, m]`` is the largest
value in columns ``[m B, m B + 2 B - 1)`` of row ``r``: for any shift in block
``m`` and any query edge whose offset lies in one ``B``-column cell, it is at
least what the exact score adds, so the cell's edge count times it bounds the
block. A level may also take the maximum over a ``side`` x ``side`` group of
neighbouring lattice templates, so one bound covers the whole group.

Block sizes divide the panorama width so that blocks tile the circle exactly.

With two orientation channels (:func:`orientation_channels`, the default score) every
template, and every bound level, holds each pixel's value twice, once per channel,
interleaved (:mod:`._kernels`); the bounds stay exact channel by channel.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import warp as wp

from fleet import parallel

from ._kernels import group_max, pack_codes, pool_shifts

log = logging.getLogger(__name__)

UPLOAD_CHUNK = 512  # templates per host -> device copy while building the levels
# On a GPU, one thread per (pair, shift) walking thousands of edges in turn waits on each read;
# chunks of this many edges run in parallel and add up (a GPU's default TemplateStore.edge_chunk).
EDGE_CHUNK = 64


def two_bit_levels(histogram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4 levels and the (256,) code of each value for a 2-bit form of templates.

    Zero stays zero (most pixels, and the score of a miss); the nonzero values
    get three levels by a weighted 1-D k-means over their ``histogram`` (256,),
    and never round to zero, so the dilation's halo keeps its support.

    Returns:
        ``levels`` (4,) int32 and ``code_of_value`` (256,) int32.
    """
    values = np.arange(1, 256, dtype=np.float64)
    weights = np.asarray(histogram[1:], np.float64)
    if weights.sum() == 0:
        weights = np.ones_like(values)
    cumulative = np.cumsum(weights) / weights.sum()
    centres = np.interp([1 / 6, 1 / 2, 5 / 6], cumulative, values)
    for _ in range(50):
        nearest = np.argmin(np.abs(values[:, None] - centres[None, :]), axis=1)
        updated = np.array([np.average(values[nearest == k], weights=weights[nearest == k] + 1e-12)
                            if np.any(nearest == k) else centres[k] for k in range(3)])
        if np.allclose(updated, centres):
            break
        centres = updated
    levels = np.concatenate([[0], np.sort(np.rint(centres))]).astype(np.int32)
    code_of_value = np.zeros(256, np.int32)
    code_of_value[1:] = 1 + np.argmin(np.abs(values[:, None] - levels[None, 1:]), axis=1)
    return levels, code_of_value


def lattice_groups(positions: np.ndarray, grid_m: float, side: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Templates grouped by ``side`` x ``side`` cells of their lattice.

    Args:
        positions: (N, 2) template positions on a lattice of spacing ``grid_m``.

    Returns:
        ``member_start`` (G + 1,) and ``members`` (N,) int32: group g holds
        ``members[member_start[g]:member_start[g + 1]]``.
    """
    cells = np.rint((positions - positions.min(axis=0)) / grid_m).astype(np.int64) // side
    key = cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]
    members = np.argsort(key, kind="stable").astype(np.int32)
    _, counts = np.unique(key[members], return_counts=True)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int32), members


# A template pixel belongs to the near-vertical channel where the structure tensor of the dilated
# edges says the nearest edge runs upright (the gradient's share across, jxx / (jxx + jyy), above
# 0.35), to the other channel below 0.65: corners and junctions, in between, belong to both.
VERTICAL_SHARE, OTHER_SHARE = 0.35, 0.65
STRUCTURE_WINDOW_PX = 7


def orientation_channels(templates: np.ndarray, *, threads: int | None = None) -> np.ndarray:
    """(N, H, W) dilated templates -> (N, H, 2 W) uint8: each pixel's value in its near-vertical
    channel (even columns) and its other-orientation channel (odd columns), 0 in a channel it is not in.

    Orientation comes from the structure tensor of the dilated edges (Sobel gradients summed over a
    7 x 7 window), which says which way the nearest edge runs; the columns wrap around the seam.
    Edges of a query are split alike by their image gradient (:mod:`robot_agent`), so a floor tile's
    joint or a ceiling grid's line, slanted on the cylinder, no longer scores on a door frame.
    The templates are shared out over ``threads`` (default: every usable core).
    """
    import cv2  # only for this score: a worker with the paper's score runs without OpenCV

    count, height, width = templates.shape
    pad = STRUCTURE_WINDOW_PX // 2 + 1
    window = (STRUCTURE_WINDOW_PX, STRUCTURE_WINDOW_PX)
    out = np.empty((count, height, width, 2), np.uint8)

    def split_part(part: slice) -> None:  # OpenCV and numpy's large operations release the GIL
        for i in range(part.start, part.stop):
            t = np.asarray(templates[i])
            wrapped = np.pad(t, ((0, 0), (pad, pad)), mode="wrap").astype(np.float32)
            gx = cv2.Sobel(wrapped, cv2.CV_32F, 1, 0, ksize=3)
            gy = cv2.Sobel(wrapped, cv2.CV_32F, 0, 1, ksize=3)
            jxx = cv2.boxFilter(gx * gx, -1, window)[:, pad:-pad]
            jyy = cv2.boxFilter(gy * gy, -1, window)[:, pad:-pad]
            share = jxx / np.maximum(jxx + jyy, 1e-6)
            out[i, :, :, 0] = np.where(share > VERTICAL_SHARE, t, 0)
            out[i, :, :, 1] = np.where(share < OTHER_SHARE, t, 0)

    parallel.run_split(split_part, count, threads=threads or parallel.usable_cpus())
    return out.reshape(count, height, 2 * width)


DEFAULT_LEVELS = ((2, 24), (2, 8), (1, 8))  # (lattice group side, shift block), coarse to fine


class LatticeIndex:
    """Finds templates by position in O(window) instead of O(N): positions lie on a ``grid_m`` lattice.

    Args:
        positions: (N, 2) template positions.
    """

    def __init__(self, positions: np.ndarray, grid_m: float):
        self.positions = np.asarray(positions, np.float64)
        self.grid_m = float(grid_m)
        self.origin = self.positions.min(axis=0) if len(self.positions) else np.zeros(2)
        cells = np.rint((self.positions - self.origin) / self.grid_m).astype(np.int64)
        shape = tuple(cells.max(axis=0) + 1) if len(cells) else (0, 0)
        self.cells = cells
        self.table = np.full(shape, -1, np.int64)
        self.table[cells[:, 0], cells[:, 1]] = np.arange(len(cells))

    def in_box(self, x: float, y: float, half: float) -> np.ndarray:
        """Indices of the templates with |x_t - x| <= half and |y_t - y| <= half (Eq. 18), ascending."""
        lo = np.floor((np.array([x, y]) - half - self.origin) / self.grid_m - 1e-9).astype(np.int64)
        hi = np.ceil((np.array([x, y]) + half - self.origin) / self.grid_m + 1e-9).astype(np.int64)
        lo, hi = np.maximum(lo, 0), np.minimum(hi + 1, self.table.shape)
        if np.any(hi <= lo):
            return np.zeros(0, np.int64)
        found = self.table[lo[0] : hi[0], lo[1] : hi[1]].ravel()
        found = found[found >= 0]
        xy = self.positions[found]
        found = found[(np.abs(xy[:, 0] - x) <= half) & (np.abs(xy[:, 1] - y) <= half)]
        return np.sort(found)

    def neighbours(self, template: int) -> np.ndarray:
        """The template and its up to 8 lattice neighbours."""
        i, j = self.cells[template]
        block = self.table[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2].ravel()
        return np.sort(block[block >= 0])


@dataclass
class BoundLevel:
    """Upper bounds of one level: a block of ``block`` shifts for a group of ``side`` x ``side`` templates.

    Attributes:
        pooled: (G, H, C W / block) uint8, the group's maximum over its members of
            each row's largest value in columns ``[m block, m block + 2 block - 1)``, per
            channel (interleaved as the templates are).
        member_start, members: the groups (see :func:`lattice_groups`), on the host.
        group_of: (N,) the group of each template.
        children: ``(start, ids)``: group g's groups at the next finer level (at the
            finest, its templates) are ``ids[start[g]:start[g + 1]]``.
    """

    side: int
    block: int
    pooled: wp.array
    member_start: np.ndarray
    members: np.ndarray
    group_of: np.ndarray
    children: tuple[np.ndarray, np.ndarray] = (np.zeros(1, np.int64), np.zeros(0, np.int64))
    children_on_device: tuple[wp.array, wp.array] | None = None


@dataclass
class TemplateStore:
    """Templates and their bound levels on ``device``.

    Attributes:
        values: (N, H, C W) uint8, or (N, H, ceil(C W / 4)) uint8 of 2-bit codes.
        bits: 8 or 2.
        levels: (4,) int32 value of each 2-bit code (unused at 8 bits).
        width: W, the panorama width in pixels.
        channels: C, 1 (the paper's score) or 2 (orientation channels).
        row_means: (N, H, C) float32 on the host, each row's mean value per channel (as scored):
            what an edge placed at random in that row scores, the chance level of a match.
        full_value: what an edge pixel (255) is stored as: 255 at 8 bits, the top level
            at 2 bits; a perfect match sums to ``full_value`` per query edge.
        bounds: the bound levels, coarse to fine; each level's groups and blocks
            nest in the previous level's.
        threads: the CPU threads each scoring launch is split over (1 on a GPU): Warp runs a
            CPU kernel on one thread (:mod:`fleet.parallel`).
        edge_chunk: on a GPU, how many of a query's edges one thread sums for a (pair, shift), the
            chunks adding up (:data:`EDGE_CHUNK`); 0 on a CPU, where one thread sums them all.
    """

    values: wp.array
    bits: int
    levels: wp.array
    width: int
    bounds: list[BoundLevel]
    full_value: int = 255
    channels: int = 1
    row_means: np.ndarray | None = None
    threads: int = 1
    edge_chunk: int = 0

    @property
    def device_bytes(self) -> int:
        return self.template_bytes + sum(int(level.pooled.capacity) for level in self.bounds)

    @property
    def template_bytes(self) -> int:
        return int(self.values.capacity)


def level_blocks(width: int, levels=DEFAULT_LEVELS) -> list[tuple[int, int]]:
    """``levels`` with each block the largest divisor of ``width`` (and of the coarser level's block) it allows."""
    out, previous = [], width
    for side, at_most in levels:
        block = max(d for d in range(1, min(at_most, previous) + 1) if width % d == 0 and previous % d == 0)
        out.append((side, block))
        previous = block
    return out


def template_store_bytes(count: int, height: int, width: int, *, bits: int, channels: int = 1,
                         levels=DEFAULT_LEVELS) -> int:
    """Device bytes :func:`upload` will need at most (groups counted as one per template)."""
    values = count * height * (channels * width if bits == 8 else -(-channels * width // 4))
    return values + sum(count * height * channels * (width // block) for _, block in level_blocks(width, levels))


def upload(
    templates: np.ndarray,
    positions: np.ndarray,
    grid_m: float,
    *,
    device: wp.context.Device,
    bits: int = 8,
    channels: int = 1,
    levels=DEFAULT_LEVELS,
    threads: int = 1,
) -> TemplateStore:
    """Copies ``templates`` (N, H, W) uint8 to ``device`` in the chosen form and builds the bound levels.

    Args:
        channels: 1 keeps the templates as they are (the paper's score); 2 splits them into
            orientation channels (:func:`orientation_channels`) chunk by chunk on the host.
        threads: CPU threads for that split and, on a CPU device, for each scoring launch
            (:attr:`TemplateStore.threads`; 1 on a GPU).

    Raises:
        ValueError: ``bits`` is not 8 or 2, ``channels`` not 1 or 2, or a level's side does
            not divide the coarser one's.
    """
    if bits not in (8, 2):
        raise ValueError(f"template bits must be 8 or 2, got {bits}")
    if channels not in (1, 2):
        raise ValueError(f"template channels must be 1 or 2, got {channels}")
    sides = [side for side, _ in levels]
    if any(a % b for a, b in zip(sides, sides[1:])):
        raise ValueError(f"each level's group side must divide the coarser level's, got {sides}")
    count, height, width = templates.shape
    if bits == 8:
        levels_of_code = np.array([0, 1, 2, 3], np.int32)
        value_of = np.arange(256, dtype=np.int32)
        code_of_value = np.zeros(256, np.int32)
        values = wp.empty((count, height, channels * width), dtype=wp.uint8, device=device)
    else:
        sample = templates[np.linspace(0, count - 1, min(count, 64)).astype(int)]
        levels_of_code, code_of_value = two_bit_levels(np.bincount(np.asarray(sample).ravel(), minlength=256))
        value_of = levels_of_code[code_of_value]
        values = wp.empty((count, height, -(-channels * width // 4)), dtype=wp.uint8, device=device)
        log.info("2-bit template levels %s", levels_of_code.tolist())
    blocks = sorted({block for _, block in level_blocks(width, levels)})
    per_template = {b: wp.empty((count, height, channels * (width // b)), dtype=wp.uint8, device=device)
                    for b in blocks}
    row_means = np.empty((count, height, channels), np.float32)
    value_of_d = wp.array(value_of, dtype=wp.int32, device=device)
    code_of_value_d = wp.array(code_of_value, dtype=wp.int32, device=device)
    for first in range(0, count, UPLOAD_CHUNK):
        host = np.ascontiguousarray(templates[first : first + UPLOAD_CHUNK])
        if channels == 2:
            host = orientation_channels(host, threads=threads)
        chunk = wp.array(host, dtype=wp.uint8, device=device)
        n, row = chunk.shape[0], chunk.shape[2]
        if bits == 8:
            row_means[first : first + n] = host.reshape(n, height, width, channels).sum(axis=2, dtype=np.float32) / width
            wp.copy(values, chunk, dest_offset=first * height * row, count=n * height * row)
        else:
            for i in range(n):  # one template at a time: a chunk's int32 levels would be gigabytes
                row_means[first + i] = value_of[host[i]].reshape(height, width, channels).mean(axis=1)
            wp.launch(pack_codes, dim=(n, height, values.shape[2]), inputs=[chunk, code_of_value_d, first],
                      outputs=[values], device=device)
        for block, pooled in per_template.items():
            wp.launch(pool_shifts, dim=(n, height, pooled.shape[2]), inputs=[chunk, value_of_d, channels, block, first],
                      outputs=[pooled], device=device)
    bounds = []
    for side, block in level_blocks(width, levels):
        member_start, members = lattice_groups(np.asarray(positions, np.float64), grid_m, side)
        group_of = np.empty(count, np.int64)
        group_of[members] = np.repeat(np.arange(len(member_start) - 1), np.diff(member_start))
        if side == 1:
            pooled = per_template[block]  # one template per group, in template order
            member_start, members = np.arange(count + 1, dtype=np.int32), np.arange(count, dtype=np.int32)
            group_of = np.arange(count)
        else:
            pooled = wp.empty((len(member_start) - 1, height, channels * (width // block)), dtype=wp.uint8,
                              device=device)
            wp.launch(group_max, dim=pooled.shape, device=device, outputs=[pooled], inputs=[
                per_template[block], wp.array(member_start, dtype=wp.int32, device=device),
                wp.array(members, dtype=wp.int32, device=device)])
        bounds.append(BoundLevel(side, block, pooled, member_start, members, group_of))
    for level, finer in zip(bounds, bounds[1:] + [None]):
        finer_group = finer.group_of if finer is not None else np.arange(count)
        pairs = np.unique(np.column_stack([level.group_of, finer_group]), axis=0)
        level.children = (np.searchsorted(pairs[:, 0], np.arange(len(level.member_start))), pairs[:, 1])
        level.children_on_device = tuple(wp.array(a.astype(np.int32), dtype=wp.int32, device=device)
                                         for a in level.children)
    return TemplateStore(values, bits, wp.array(levels_of_code, dtype=wp.int32, device=device), width, bounds,
                         full_value=int(value_of[255]), channels=channels, row_means=row_means,
                         threads=threads if device.is_cpu else 1, edge_chunk=0 if device.is_cpu else EDGE_CHUNK)
