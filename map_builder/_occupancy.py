"""Floor occupancy: where a robot can be, from a slice of the model, and the template grid on it."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import trimesh

from fleet.config import OccupancyConfig, RobotConfig
from fleet.mapdb import Occupancy

from ._model import BuildingModel, ModelError, face_planes

log = logging.getLogger(__name__)

MARGIN_M = 0.5  # grid border around the model so the outside is never clipped
SUBPIXEL_BITS = 4  # OpenCV fixed-point drawing: triangles land within 1/16 cell


def _draw_triangles(grid: np.ndarray, triangles_xy: np.ndarray, origin: np.ndarray, resolution: float) -> None:
    """Marks every cell a triangle's xy projection touches, slivers (vertical walls) included."""
    scale = (1 << SUBPIXEL_BITS) / resolution
    # Cell (row, col) covers [origin + col*res, origin + (col+1)*res); OpenCV puts pixel centres
    # at integers, hence the half-cell shift.
    pts = np.rint((triangles_xy - origin) * scale - (1 << SUBPIXEL_BITS) / 2).astype(np.int32)
    for tri in pts:
        cv2.fillConvexPoly(grid, tri, 1, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
    cv2.polylines(grid, list(pts), True, 1, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)


def _band(model: BuildingModel, faces: np.ndarray, z_low: float, z_high: float) -> np.ndarray:
    """(T, 3, 3) the parts of ``faces`` between two heights, as triangles."""
    if len(faces) == 0:
        return np.zeros((0, 3, 3))
    mesh = trimesh.Trimesh(model.vertices, faces, process=False)
    mesh = mesh.slice_plane([0.0, 0.0, z_low], [0.0, 0.0, 1.0])
    if len(mesh.faces):
        mesh = mesh.slice_plane([0.0, 0.0, z_high], [0.0, 0.0, -1.0])
    return mesh.vertices[mesh.faces] if len(mesh.faces) else np.zeros((0, 3, 3))


def build_occupancy(
    model: BuildingModel,
    robot: RobotConfig,
    config: OccupancyConfig,
    *,
    start_xy: tuple[float, float] | None = None,
) -> Occupancy:
    """Slices the model between the floor and robot height into an occupancy grid.

    Inside the building is where a floor surface lies within
    ``floor_tolerance_m`` of the storey's floor and something (a ceiling or a
    roof) covers it. Obstacles are all geometry between
    ``obstacle_min_height_m`` and the robot's height, doors left out. Free
    space is eroded by the robot's radius and only one connected region is
    kept as drivable: the one holding ``start_xy``, or else the largest. Free
    pockets too narrow for the robot anywhere count as obstacle.

    Raises:
        ModelError: no free space at all, or none at ``start_xy``.

    Returns:
        The grid with codes :data:`fleet.mapdb.Occupancy` defines.
    """
    res = config.resolution_m
    lo, hi = model.bounds
    origin = np.floor((lo[:2] - MARGIN_M) / res) * res
    cols, rows = (np.ceil((hi[:2] + MARGIN_M - origin) / res)).astype(int)
    if rows * cols > 400_000_000:
        raise ModelError(f"model spans {hi[0]-lo[0]:.0f} x {hi[1]-lo[1]:.0f} m; is it in metres?")
    z0 = model.floor_z
    tris = model.vertices[model.faces]
    nz = np.abs(face_planes(model.vertices, model.faces)[0][:, 2])  # 0 for degenerate triangles
    zmin, zmax = tris[..., 2].min(axis=1), tris[..., 2].max(axis=1)

    floor = np.zeros((rows, cols), np.uint8)
    on_floor = (nz > 0.9) & (zmin >= z0 - config.floor_tolerance_m) & (zmax <= z0 + config.obstacle_min_height_m)
    _draw_triangles(floor, tris[on_floor][..., :2], origin, res)

    cover = np.zeros((rows, cols), np.uint8)
    overhead = (nz > 0.3) & (zmin >= z0 + robot.height_m)
    _draw_triangles(cover, tris[overhead][..., :2], origin, res)

    obstacle = np.zeros((rows, cols), np.uint8)
    solid = np.flatnonzero(~model.passable_faces())
    band = _band(model, model.faces[solid], z0 + config.obstacle_min_height_m, z0 + robot.height_m)
    _draw_triangles(obstacle, band[..., :2], origin, res)
    # Closing fills the inside of thin solids (a wall's two faces project to two lines).
    obstacle = cv2.morphologyEx(obstacle, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))

    inside = (floor > 0) & (cover > 0)
    free = inside & (obstacle == 0)
    clearance = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res
    # A cell is drivable when a disc of the robot's radius about its centre stays in free space.
    centres_ok = clearance > robot.radius_m + 0.5 * res
    count, labels, stats, _ = cv2.connectedComponentsWithStats(centres_ok.astype(np.uint8), connectivity=8)
    if count <= 1:
        raise ModelError(
            f"no free space for a robot of radius {robot.radius_m} m on this storey "
            f"(floor cells {int((floor > 0).sum())}, covered {int(inside.sum())}, free {int(free.sum())})"
        )
    if start_xy is None:
        keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    else:
        row, col = np.floor((np.asarray(start_xy, float)[::-1] - origin[::-1]) / res).astype(int)
        inside_grid = 0 <= row < rows and 0 <= col < cols
        keep = int(labels[row, col]) if inside_grid else 0
        if keep == 0:
            raise ModelError(
                f"start {tuple(start_xy)} is not free space for a robot of radius {robot.radius_m} m on this storey"
            )
    drivable = labels == keep
    radius_cells = int(math.ceil(robot.radius_m / res))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_cells + 1, 2 * radius_cells + 1))
    swept = (cv2.dilate(drivable.astype(np.uint8), disc) > 0) & free

    # Free pockets no robot fits in (the inside of a wall, a gap behind a cabinet) are not floor.
    _, pockets = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
    roomy = np.zeros(pockets.max() + 1, bool)
    roomy[pockets[centres_ok]] = True
    roomy[0] = False

    codes = np.full((rows, cols), Occupancy.OUTSIDE, np.uint8)
    codes[inside] = Occupancy.OBSTACLE
    codes[roomy[pockets]] = Occupancy.UNREACHABLE
    codes[swept] = Occupancy.CLEARANCE
    codes[drivable] = Occupancy.DRIVABLE
    grid = Occupancy(codes=codes, origin_xy=(float(origin[0]), float(origin[1])), resolution_m=res)
    log.info(
        "occupancy %d x %d cells at %.2f m: %.1f m2 drivable of %.1f m2 inside",
        cols, rows, res, grid.drivable_area_m2, inside.sum() * res * res,
    )
    return grid


def template_positions(occupancy: Occupancy, grid_m: float) -> np.ndarray:
    """(N, 2) template positions: a lattice of spacing ``grid_m`` over the drivable cells.

    The lattice is aligned to multiples of ``grid_m`` in model coordinates, so
    maps of the same model at spacings that divide each other share positions.
    Positions are ordered by row (y), then x.
    """
    if grid_m <= 0:
        raise ValueError(f"grid_m must be positive, got {grid_m}")
    x0, y0 = occupancy.origin_xy
    rows, cols = occupancy.codes.shape
    res = occupancy.resolution_m
    xs = np.arange(math.ceil(x0 / grid_m), math.floor((x0 + cols * res) / grid_m) + 1) * grid_m
    ys = np.arange(math.ceil(y0 / grid_m), math.floor((y0 + rows * res) / grid_m) + 1) * grid_m
    gx, gy = np.meshgrid(xs, ys)
    xy = np.round(np.column_stack([gx.ravel(), gy.ravel()]), 9)  # 0.30000000000000004 -> 0.3
    return xy[occupancy.drivable_at(xy)]
