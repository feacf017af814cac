"""Floor plan: where a robot can be on one storey, and the template grid on it.

"Inside the building" comes from the best evidence the model has, in this order:

1. its rooms: the footprints of the storey's ``IfcSpace`` shapes, when they are plausible
   (each one tall enough for the robot and not a sliver; together not far smaller than the floor);
2. its floor surfaces near the storey's elevation, covered from above or not;
3. what is covered from above (a ceiling, a slab, a roof: anything higher than the robot) and
   enclosed by walls.

Architectural exports often leave slabs to the structural model, and structural ones have no
rooms or roof, so no single rule holds for all. Doors stay passable and bridge the rooms on
either side; furniture, columns, railings and everything else between the floor and the robot's
height is an obstacle, and so is the whole footprint of a stair (up is a wall, down a drop).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh

from fleet.config import OccupancyConfig, RobotConfig
from fleet.mapdb import Occupancy

from ._model import BuildingModel, ModelError, Space, face_planes

log = logging.getLogger(__name__)

MARGIN_M = 0.5  # grid border around the model so the outside is never clipped
SUBPIXEL_BITS = 4  # OpenCV fixed-point drawing: triangles land within 1/16 cell
STAIR_KINDS = ("stair", "stairflight", "stairs")  # normalised kinds whose whole footprint is an obstacle
# A doorway without a door element is a wall-thick gap between two rooms; closing the inside by
# this much bridges it (walls themselves stay obstacles).
WALL_BRIDGE_M = 0.5
# Evidence far smaller than the next best is not the storey's floor (a room named after a beam, a
# stair landing's slab under a whole office's ceiling).
MIN_EVIDENCE_SHARE = 0.25
MIN_SPACE_AREA_M2 = 0.5
# Modelled floor all under obstacles, from which a storey counts as blocked rather than empty (the
# bottom faces of furniture and pillars are level faces at the floor's height too).
MIN_BLOCKED_FLOOR_M2 = 4.0
# Free floor without a modelled floor surface below it, beyond which the renderer gets a floor.
MIN_MISSING_FLOOR_M2 = 0.5
MISSING_FLOOR_OVERLAP_CELLS = 2
# Modelled floor under at least this share of the inside is the whole floor: what lacks one is a hole.
FLOOR_COMPLETE_SHARE = 0.5  # the added floor reaches under the modelled one's edge: no gap to see through

# FloorPlan.inside_from values, and how the log and `vgm map info` say them.
INSIDE_SOURCES = {
    "spaces": "the storey's IfcSpace footprints",
    "floor": "modelled floor surfaces",
    "cover": "cover from above, enclosed by walls",
    "cover-unenclosed": "cover from above (the walls do not enclose it)",
}


@dataclass(frozen=True)
class SpaceVerdict:
    """One ``IfcSpace`` of the storey, and whether it counted as a room."""

    space: Space
    area_m2: float
    used: bool
    reason: str = ""  # why not, when not used


@dataclass(frozen=True)
class FloorPlan:
    """The occupancy of one storey and how it was found.

    Attributes:
        occupancy: the grid (codes of :class:`fleet.mapdb.Occupancy`).
        inside_from: the evidence "inside" came from, a key of :data:`INSIDE_SOURCES`.
        areas_m2: ``spaces`` (plausible rooms' union), ``floor`` (modelled floor surfaces),
            ``covered`` (under anything higher than the robot), ``covered_enclosed`` (and walled in),
            ``inside``, ``free`` (inside, no obstacle), ``drivable``, ``holes`` (floor openings
            kept as obstacles), ``missing_floor`` (free floor with no modelled floor below: where
            :func:`missing_floor_patch` adds one).
        spaces: every ``IfcSpace`` of the storey with its verdict.
        missing_floor: (rows, cols) bool, where the renderer needs a floor the model lacks
            (inside, under its walls included); all False when the model's floor is complete.
    """

    occupancy: Occupancy
    inside_from: str
    areas_m2: dict[str, float]
    spaces: tuple[SpaceVerdict, ...] = ()
    missing_floor: np.ndarray = field(default=None, repr=False)

    def summary(self) -> dict:
        """JSON-ready facts for ``meta.json`` and ``vgm map info``: evidence, areas, rooms."""
        return {
            "inside_from": self.inside_from,
            "inside_from_text": INSIDE_SOURCES[self.inside_from],
            "areas_m2": {key: round(value, 2) for key, value in self.areas_m2.items()},
            "spaces": [
                {
                    "name": v.space.name,
                    "long_name": v.space.long_name,
                    "area_m2": round(v.area_m2, 2),
                    "used": v.used,
                    "reason": v.reason,
                    "outline": space_outline(v.space),
                }
                for v in self.spaces
            ],
        }

    def describe(self) -> str:
        """One line for the build log."""
        a = self.areas_m2
        used = sum(v.used for v in self.spaces)
        rooms = f"{used} of {len(self.spaces)} IfcSpace, {a['spaces']:.1f} m²" if self.spaces else "no IfcSpace"
        return (
            f"inside from {INSIDE_SOURCES[self.inside_from]}: {a['inside']:.1f} m² "
            f"(rooms: {rooms}; floor surfaces {a['floor']:.1f} m²; covered {a['covered']:.1f} m², "
            f"of it walled in {a['covered_enclosed']:.1f} m²); {a['free']:.1f} m² free, "
            f"{a['drivable']:.1f} m² drivable; holes in the floor {a['holes']:.1f} m²; "
            f"floor added where none was modelled: {a['missing_floor']:.1f} m²"
        )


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


def _disc(radius_m: float, res: float) -> np.ndarray:
    cells = max(1, int(math.ceil(radius_m / res)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cells + 1, 2 * cells + 1))


def _walled_in(barrier: np.ndarray) -> np.ndarray:
    """(rows, cols) bool: cells not reachable from the grid's border without crossing ``barrier``."""
    _, labels = cv2.connectedComponents((barrier == 0).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    reached = np.isin(labels, border[border > 0])
    return ~reached


class _Raster:
    """The model's storey drawn on one grid: floor, cover, obstacles, doors, rooms."""

    def __init__(self, model: BuildingModel, robot: RobotConfig, config: OccupancyConfig):
        self.res = res = config.resolution_m
        lo, hi = model.bounds
        self.origin = np.floor((lo[:2] - MARGIN_M) / res) * res
        cols, rows = (np.ceil((hi[:2] + MARGIN_M - self.origin) / res)).astype(int)
        if rows * cols > 400_000_000:
            raise ModelError(f"model spans {hi[0]-lo[0]:.0f} x {hi[1]-lo[1]:.0f} m; is it in metres?")
        self.shape = (rows, cols)
        self.model, self.robot, self.config = model, robot, config
        z0 = model.floor_z
        tris = model.vertices[model.faces]
        nz = np.abs(face_planes(model.vertices, model.faces)[0][:, 2])  # 0 for degenerate triangles
        zmin, zmax = tris[..., 2].min(axis=1), tris[..., 2].max(axis=1)

        on_floor = (nz > 0.9) & (zmin >= z0 - config.floor_tolerance_m) & (zmax <= z0 + config.obstacle_min_height_m)
        self.floor = self.draw(tris[on_floor])
        self.cover = self.draw(tris[(nz > 0.3) & (zmin >= z0 + robot.height_m)])

        self.passable = passable = model.passable_faces()
        self.band_low, self.band_high = z0 + config.obstacle_min_height_m, z0 + robot.height_m
        self.solid_band = _band(model, model.faces[~passable], self.band_low, self.band_high)
        obstacle = self.draw(self.solid_band)
        self.face_kinds = model.element_kinds()[model.face_element]
        stairs = np.isin(self.face_kinds, STAIR_KINDS)
        obstacle |= self.draw(tris[stairs])  # the whole footprint: a flight up or a well down
        # Closing fills the inside of thin solids (a wall's two faces project to two lines).
        self.obstacle = cv2.morphologyEx(obstacle, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        self.doors = self.draw(_band(model, model.faces[passable], z0, self.band_high))
        # Floor under a solid is no evidence of a room (and the foot of a wall is a level face at
        # the floor's height): only floor a robot could stand on counts.
        # Wider than a wall's foot, which is a level face at the floor's height too.
        self.modelled_floor = cv2.morphologyEx(self.floor, cv2.MORPH_OPEN, np.ones((7, 7), np.uint8)) > 0
        self.floor &= (self.obstacle == 0).astype(np.uint8)

    def draw(self, triangles: np.ndarray) -> np.ndarray:
        grid = np.zeros(self.shape, np.uint8)
        if len(triangles):
            _draw_triangles(grid, np.asarray(triangles)[..., :2], self.origin, self.res)
        return grid

    def area(self, mask: np.ndarray) -> float:
        return float(np.count_nonzero(mask)) * self.res * self.res


def _judge_spaces(raster: _Raster, spaces: tuple[Space, ...]) -> tuple[list[SpaceVerdict], np.ndarray]:
    """Each space's verdict, and the union of the plausible ones' footprints."""
    union = np.zeros(raster.shape, np.uint8)
    verdicts = []
    z0, robot_height = raster.model.floor_z, raster.robot.height_m
    for space in spaces:
        footprint = raster.draw(space.footprint)
        area = raster.area(footprint)
        height = space.z_max - space.z_min
        reason = ""
        if abs(space.z_min - z0) > 0.5:
            reason = f"starts {space.z_min - z0:+.2f} m from the storey's floor"
        elif height < robot_height:
            reason = f"{height:.2f} m tall, lower than the robot ({robot_height:g} m)"
        elif area < MIN_SPACE_AREA_M2:
            reason = f"{area:.2f} m², smaller than {MIN_SPACE_AREA_M2:g} m²"
        if not reason:
            union |= footprint
        verdicts.append(SpaceVerdict(space=space, area_m2=area, used=not reason, reason=reason))
    return verdicts, union


def _inside(raster: _Raster, spaces: tuple[Space, ...]) -> tuple[str, np.ndarray, dict, list[SpaceVerdict]]:
    """(source, inside mask, areas, space verdicts) by the order of evidence in the module docstring."""
    verdicts, rooms = _judge_spaces(raster, spaces)
    walled = _walled_in(raster.obstacle | raster.doors)
    # Rims beside solids (the feet and tops of walls touch them) and the solids' own faces are no room.
    no_rims = np.ones((5, 5), np.uint8)
    floor = cv2.morphologyEx(raster.floor, cv2.MORPH_OPEN, no_rims) > 0
    covered = cv2.morphologyEx(raster.cover & (raster.obstacle == 0), cv2.MORPH_OPEN, no_rims) > 0
    covered_enclosed = covered & walled
    areas = {
        "spaces": raster.area(rooms),
        "floor": raster.area(floor),
        "covered": raster.area(covered),
        "covered_enclosed": raster.area(covered_enclosed),
    }
    if areas["spaces"] > 0 and areas["spaces"] >= MIN_EVIDENCE_SHARE * max(areas["floor"], areas["covered_enclosed"]):
        return "spaces", rooms > 0, areas, verdicts
    if areas["spaces"] > 0:
        log.warning("the storey's IfcSpace cover %.1f m², far less than its floor (%.1f m²) or walled-in cover "
                    "(%.1f m²): not taken as its rooms", areas["spaces"], areas["floor"], areas["covered_enclosed"])
        verdicts = [SpaceVerdict(v.space, v.area_m2, False, v.reason or "the rooms together are far smaller "
                                 "than the storey's floor") for v in verdicts]
    if areas["floor"] >= MIN_SPACE_AREA_M2 and areas["floor"] >= MIN_EVIDENCE_SHARE * areas["covered_enclosed"]:
        return "floor", floor, areas, verdicts
    if areas["floor"] >= MIN_SPACE_AREA_M2:
        log.warning("floor surfaces cover %.1f m², far less than the walled-in cover (%.1f m²): the model leaves "
                    "most of this storey's floor out; taking the cover", areas["floor"], areas["covered_enclosed"])
    if areas["covered_enclosed"] >= MIN_SPACE_AREA_M2:
        return "cover", covered_enclosed, areas, verdicts
    if areas["covered"] >= MIN_SPACE_AREA_M2:
        log.warning("the walls do not enclose what is covered (an opening to the outside?): taking all %.1f m² "
                    "covered from above", areas["covered"])
        return "cover-unenclosed", covered, areas, verdicts
    if raster.area(raster.modelled_floor) >= MIN_BLOCKED_FLOOR_M2:
        raise ModelError(_blocked_message(raster, raster.modelled_floor, "floor"))
    raise ModelError(_no_rooms_message(raster, verdicts, areas))


def _no_rooms_message(raster: _Raster, verdicts: list[SpaceVerdict], areas: dict) -> str:
    model = raster.model
    storey = f"storey {model.storey!r}" if model.storey else "this model"
    if verdicts:
        refused = "; ".join(f"{v.space.label or '?'}: {v.reason}" for v in verdicts[:3])
        rooms = f"none of its {len(verdicts)} IfcSpace is a room ({refused})"
    else:
        rooms = "no IfcSpace starts at its floor"
    return (
        f"no rooms found on {storey} (floor at z={model.floor_z:.2f} m): {rooms}, there is no floor surface "
        f"within {raster.config.floor_tolerance_m:g} m of that height ({areas['floor']:.1f} m²), and nothing "
        f"higher than the robot ({raster.robot.height_m:g} m) covers it ({areas['covered']:.1f} m²). "
        "Try another storey (--storey NAME or ELEVATION; --storey all builds every storey that has rooms), "
        "or check that the model is in metres with z up."
    )


def _bridge(raster: _Raster, inside: np.ndarray) -> np.ndarray:
    """Rooms joined through their doors and doorways, and the walls around them counted inside."""
    inside = (inside | (raster.doors > 0)).astype(np.uint8)
    bridge = _disc(WALL_BRIDGE_M / 2, raster.res)
    inside = cv2.morphologyEx(inside, cv2.MORPH_CLOSE, bridge) > 0
    # Walls bounding the rooms and what stands in them are inside (obstacles), as a floor slab under
    # them would make them; a courtyard the rooms enclose stays outside.
    solid = raster.obstacle > 0
    inside |= (cv2.dilate(inside.astype(np.uint8), bridge) > 0) & solid
    return inside | (_walled_in(inside.astype(np.uint8)) & solid)


def _blocked_message(raster: _Raster, inside: np.ndarray, source: str) -> str:
    """Why nothing inside is free: which kinds of element cover it, biggest first."""
    model = raster.model
    band_kinds = []
    # The band triangles lost their element on slicing: slice each kind on its own (error path only).
    for kind in sorted(set(raster.face_kinds)):
        faces = np.flatnonzero((raster.face_kinds == kind) & ~raster.passable)
        covered = raster.draw(_band(model, model.faces[faces], raster.band_low, raster.band_high)) > 0
        band_kinds.append((raster.area(covered & inside), kind))
    band_kinds.sort(reverse=True)
    top = ", ".join(f"{kind} {area:.1f} m²" for area, kind in band_kinds[:4] if area > 0)
    return (
        f"everything inside is blocked on {('storey ' + repr(model.storey)) if model.storey else 'this model'}: "
        f"{raster.area(inside):.1f} m² inside (from {INSIDE_SOURCES[source]}), all of it under geometry between "
        f"{raster.config.obstacle_min_height_m:g} m and the robot's height {raster.robot.height_m:g} m above the "
        f"floor at z={model.floor_z:.2f} m ({top or 'no element in that band'}). Check the storey's elevation "
        "(a floor picked too high puts the slab into that band); if it is right, this storey leaves no room "
        "for a robot."
    )


def _holes_and_missing_floor(
    raster: _Raster, inside: np.ndarray, free: np.ndarray, floor: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(holes, missing floor), each (rows, cols) bool.

    Where the model's floors cover most of the inside, free floor without a floor surface is a
    hole (a stairwell, a gallery's void over the hall below): an obstacle, a drop. Where they cover
    little, the model left the floor out (architectural exports leave slabs to the structural
    model): the renderer gets one there, reaching a little under the modelled floor's edges.
    """
    none = np.zeros(raster.shape, bool)
    unfloored = free & ~floor
    if raster.area(unfloored) < MIN_MISSING_FLOOR_M2:
        return none, none
    if raster.area(inside & floor) >= FLOOR_COMPLETE_SHARE * raster.area(inside):
        count, labels, stats, _ = cv2.connectedComponentsWithStats(unfloored.astype(np.uint8), connectivity=8)
        big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] * raster.res**2 >= MIN_MISSING_FLOOR_M2)
        holes = np.isin(labels, big[big > 0])
        if holes.any():
            log.info("%.1f m² inside has no floor though the rest has: holes in the floor, kept as obstacles",
                     raster.area(holes))
        return holes, none
    overlap = np.ones((2 * MISSING_FLOOR_OVERLAP_CELLS + 1,) * 2, np.uint8)
    return none, inside & ~(cv2.erode(floor.astype(np.uint8), overlap) > 0)


def build_floor_plan(
    model: BuildingModel,
    robot: RobotConfig,
    config: OccupancyConfig,
    *,
    start_xy: tuple[float, float] | None = None,
) -> FloorPlan:
    """The occupancy grid of one storey, with the evidence it came from (module docstring).

    Obstacles are all geometry between ``obstacle_min_height_m`` and the robot's height, doors
    left out, and every stair's footprint. Free space is eroded by the robot's radius and only one
    connected region is kept as drivable: the one holding ``start_xy``, or else the largest. Free
    pockets too narrow for the robot anywhere count as obstacle.

    Raises:
        ModelError: no rooms found, everything inside blocked, nowhere the robot fits, or
            ``start_xy`` not in free space; each says why in the model's terms.
    """
    raster = _Raster(model, robot, config)
    res, origin, (rows, cols) = raster.res, raster.origin, raster.shape
    source, evidence, areas, verdicts = _inside(raster, model.spaces)
    inside = _bridge(raster, evidence)
    free = inside & (raster.obstacle == 0)
    floor = raster.floor > 0
    holes, missing = _holes_and_missing_floor(raster, inside, free, floor)
    free &= ~holes
    if not free.any():
        raise ModelError(_blocked_message(raster, inside, source))
    clearance = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res
    # A cell is drivable when a disc of the robot's radius about its centre stays in free space.
    centres_ok = clearance > robot.radius_m + 0.5 * res
    count, labels, stats, _ = cv2.connectedComponentsWithStats(centres_ok.astype(np.uint8), connectivity=8)
    if count <= 1:
        raise ModelError(
            f"no free space for a robot of radius {robot.radius_m} m on "
            f"{('storey ' + repr(model.storey)) if model.storey else 'this model'}: {raster.area(free):.1f} m² of "
            f"{raster.area(inside):.1f} m² inside is free (from {INSIDE_SOURCES[source]}), but no spot of it lies "
            f"{robot.radius_m} m from every obstacle (the most is {clearance.max():.2f} m): obstacles leave too "
            "little room; a smaller robot ([robot] radius_m in a -c preset) may fit."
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
    swept = (cv2.dilate(drivable.astype(np.uint8), _disc(robot.radius_m, res)) > 0) & free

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

    areas.update(
        inside=raster.area(inside),
        free=raster.area(free),
        drivable=grid.drivable_area_m2,
        holes=raster.area(holes),
        missing_floor=raster.area(free & missing),
    )
    plan = FloorPlan(occupancy=grid, inside_from=source, areas_m2=areas, spaces=tuple(verdicts), missing_floor=missing)
    log.info("occupancy %d x %d cells at %.2f m: %s", cols, rows, res, plan.describe())
    return plan


def build_occupancy(
    model: BuildingModel,
    robot: RobotConfig,
    config: OccupancyConfig,
    *,
    start_xy: tuple[float, float] | None = None,
) -> Occupancy:
    """The occupancy grid of :func:`build_floor_plan`, without the account of how it was found."""
    return build_floor_plan(model, robot, config, start_xy=start_xy).occupancy


def missing_floor_patch(plan: FloorPlan, floor_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Upward-facing rectangles at ``floor_z`` over ``plan.missing_floor``: ``(vertices (V, 3), faces (F, 3))``.

    A real building has a floor where the model has none; without it the renderer would see no
    floor-wall junction line (Table I's bottom band) and rays would fall through to the storey
    below. Runs of cells along each row are merged with identical runs of the rows after them.
    """
    mask = plan.missing_floor
    occ = plan.occupancy
    rectangles = []  # (row0, row1, col0, col1), ends exclusive
    open_runs: dict[tuple[int, int], int] = {}
    for row in range(mask.shape[0] + 1):
        runs = set()
        if row < mask.shape[0]:
            padded = np.concatenate([[0], mask[row].astype(np.int8), [0]])
            change = np.flatnonzero(np.diff(padded))
            runs = set(zip(change[::2].tolist(), change[1::2].tolist()))
        for run in list(open_runs):
            if run not in runs:
                rectangles.append((open_runs.pop(run), row) + run)
        for run in runs:
            open_runs.setdefault(run, row)
    if not rectangles:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    r = np.array(sorted(rectangles), np.float64)
    x0, y0, res = occ.origin_xy[0], occ.origin_xy[1], occ.resolution_m
    xa, xb, ya, yb = x0 + r[:, 2] * res, x0 + r[:, 3] * res, y0 + r[:, 0] * res, y0 + r[:, 1] * res
    z = np.full(len(r), float(floor_z))
    corners = np.stack([np.column_stack(c) for c in ((xa, ya, z), (xb, ya, z), (xb, yb, z), (xa, yb, z))], axis=1)
    base = 4 * np.arange(len(r))[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])  # counter-clockwise seen from above
    return corners.reshape(-1, 3), faces.astype(np.int64)


def space_outline(space: Space, tolerance_m: float = 0.02) -> list[list[list[float]]]:
    """The outline rings of a space's footprint (the union of its triangles), ``[[[x, y], ...], ...]``."""
    from shapely import Polygon, union_all

    polygons = [Polygon(tri) for tri in space.footprint]
    shape = union_all([p for p in polygons if p.is_valid and p.area > 0]).simplify(tolerance_m)
    rings = []
    for part in getattr(shape, "geoms", [shape]):
        if part.is_empty or not hasattr(part, "exterior"):
            continue
        rings.append([[round(x, 3), round(y, 3)] for x, y in part.exterior.coords])
    return rings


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
