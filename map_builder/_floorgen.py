"""Procedural university floor: the seeded built-in building model for the demo and the tests.

World frame: metres, z up, floor surface at z = 0. The footprint is 40 m x 20 m
(x in [0, 40], y in [0, 20]):

* a floor slab (z -0.2..0) and a ceiling slab (z 2.9..3.0) over the whole footprint;
  0.25 m exterior walls, 2.9 m high, with windows (sill 0.9 m, head 2.2 m): frame,
  glass pane and an inside window board;
* an entrance hall at the west end (x 0.25..7.44, full depth) with two rows of round
  pillars, a grid of ceiling beams, a counter, benches, plant pots and lights;
* a main corridor along x from the hall to the east wall, 2.8 m wide (y 8.6..11.4;
  2.5 m between the pillars), with square pillars on both walls and a ceiling beam
  across it (bottom at 2.6 m) every ~3.6 m, lights between the beams, baseboards and
  one or two notice boards;
* a 2.4 m cross corridor from the main corridor to the south or north exterior wall;
* rooms 4-8 m wide (from the seed) on both sides of the corridor, 8.23 m deep, behind
  0.12 m walls. Every room has a 1.2 m x 2.1 m clear doorway with a door (frame plus
  leaf). Most leaves stand open, turned 90-97 degrees into the room on the hinge side;
  1-3 are closed, filling their doorway, which seals those rooms off. Rooms hold desks
  and chairs under the windows, cabinets (1.8-2.0 m) and a whiteboard on the side
  walls, a table in big rooms and a ceiling light, all kept out of the door's approach.

With a 0.3 m robot radius, the hall, both corridors and every room with an open door
are one connected drivable region. The doors stand as modelled (open or closed), so
unlike an IFC model, whose doors are drawn shut, the model has no passable kinds: the
occupancy grid keeps the rooms behind closed doors out of the drivable region.
"""

from __future__ import annotations

import hashlib
import json
import math
import operator
from dataclasses import dataclass
from functools import cache

import numpy as np
import trimesh

from ._model import BuildingModel, Element, merge_parts

GENERATOR_VERSION = 1
FLOOR_SIZE_M = (40.0, 20.0)

KINDS = ("floor", "ceiling", "wall", "door", "window", "pillar", "beam", "furniture")

_X1, _Y1 = FLOOR_SIZE_M
_EXT_T = 0.25  # exterior wall thickness
_INT_T = 0.12  # interior wall thickness
_WALL_H = 2.9  # walls run from the floor to the ceiling slab
_CEIL_T = 0.1
_SLAB_T = 0.2
_COR_Y0, _COR_Y1 = 8.6, 11.4  # main corridor's clear width
_HALL_X = 7.5  # centre line of the hall's east wall; the corridor starts here
_INNER_X1 = _X1 - _EXT_T  # inside face of the east wall
_CROSS_W = 2.4  # cross corridor slot (centre line to centre line of its walls)
_ROOM_W = (4.0, 8.0)
_N_BAYS = 9  # corridor bays between hall and east wall; beams sit between them
_BEAM_W, _BEAM_Z = 0.3, 2.6
_PIL_HALF, _PIL_PROTRUDE = 0.2, 0.15  # corridor pillars: 0.4 m wide, 0.15 m proud of the wall
_HALL_PILLAR_R = 0.25
_HALL_PILLARS_X = (2.65, 5.05)
_HALL_PILLARS_Y = (4.0, 10.0, 16.0)

_DOOR_W = 1.3  # rough opening in the wall
_DOOR_FRAME = 0.05  # jamb width; clear width = 1.2 m
_DOOR_H = 2.1  # clear height under the frame head
_DOOR_OPENING_H = 2.15
_LEAF_T = 0.045
_SILL, _HEAD = 0.9, 2.2
_WIN_FRAME = 0.06

_SOUTH_FRONT = _COR_Y0 - _INT_T  # room-side face of the south corridor wall (8.48)
_NORTH_FRONT = _COR_Y1 + _INT_T  # room-side face of the north corridor wall (11.52)
_ROOM_D = _SOUTH_FRONT - _EXT_T  # clear room depth (8.23), the same on both sides


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle in the floor plane, metres."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)

    @property
    def width(self) -> float:
        """Extent along x."""
        return self.x1 - self.x0

    @property
    def depth(self) -> float:
        """Extent along y."""
        return self.y1 - self.y0

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.x0 + margin <= x <= self.x1 - margin) and (self.y0 + margin <= y <= self.y1 - margin)


@dataclass(frozen=True)
class RoomInfo:
    """One room of the generated floor.

    Attributes:
        name: ``room-s1`` .. (south side, numbered from the west) or ``room-n1`` ..
        side: ``"south"`` or ``"north"`` of the main corridor.
        rect: clear floor between the room's walls.
        door: name of the room's door element.
        door_open: False where the leaf closes the doorway (the room is unreachable).
        doorway: clear opening between the door frame's jambs, across the wall.
    """

    name: str
    side: str
    rect: Rect
    door: str
    door_open: bool
    doorway: Rect

    @property
    def centre(self) -> tuple[float, float]:
        """A point of the room kept free of furniture."""
        return self.rect.centre


@dataclass(frozen=True)
class FloorLayout:
    """What :func:`describe_floor` tells about a generated floor (for tests and docs)."""

    seed: int
    size: tuple[float, float]
    hall: Rect
    corridor: Rect
    cross_corridor: Rect
    cross_corridor_side: str
    rooms: tuple[RoomInfo, ...]
    beam_x: tuple[float, ...]

    @property
    def corridor_centre(self) -> tuple[float, float]:
        return self.corridor.centre

    @property
    def open_rooms(self) -> tuple[RoomInfo, ...]:
        return tuple(r for r in self.rooms if r.door_open)

    @property
    def closed_rooms(self) -> tuple[RoomInfo, ...]:
        return tuple(r for r in self.rooms if not r.door_open)


@dataclass
class _RoomPlan:
    name: str
    side: str
    slot: tuple[float, float]  # wall centre lines (or the east wall's face) bounding the slot
    rect: Rect
    door_x0: float  # start of the rough opening in the corridor wall
    hinge: str  # "west" or "east"
    swing_deg: float
    door_open: bool
    windows: list[tuple[float, float]]  # (x0, x1) openings in the exterior back wall
    side_window: tuple[float, float] | None  # (y0, y1) in the east wall, east-most rooms
    last: bool


@dataclass
class _Plan:
    seed: int
    cross_side: str
    slots: dict[str, list[tuple[str, float, float]]]  # side -> [(room name or "cross", b0, b1)]
    rooms: list[_RoomPlan]
    beam_x: list[float]
    pilasters: dict[str, list[float]]
    cross_rect: Rect


def _check_seed(seed) -> int:
    try:
        seed = operator.index(seed)
    except TypeError:
        raise TypeError(f"seed must be an integer, got {type(seed).__name__}") from None
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return seed


def _split(rng: np.random.Generator, length: float) -> list[float]:
    """Widths in [4, 8] m (0.1 m steps, except the last) that add up to ``length``."""
    lo, hi = _ROOM_W
    widths = []
    remaining = length
    while remaining > hi:
        w = round(float(rng.uniform(lo, min(hi, remaining - lo))), 1)
        w = min(max(w, lo), remaining - lo)
        widths.append(w)
        remaining -= w
    widths.append(remaining)
    return widths


def _plan(seed: int) -> tuple[_Plan, np.random.Generator]:
    rng = np.random.default_rng(seed)
    bay = (_INNER_X1 - _HALL_X) / _N_BAYS
    beam_x = [_HALL_X + bay * k for k in range(1, _N_BAYS)]
    cross_side = ("south", "north")[int(rng.integers(2))]

    slots: dict[str, list[tuple[str, float, float]]] = {}
    for side in ("south", "north"):
        length = _INNER_X1 - _HALL_X - (_CROSS_W if side == cross_side else 0.0)
        widths: list[float | None] = list(_split(rng, length))
        if side == cross_side:
            widths.insert(int(rng.integers(1, len(widths))), None)
        bounds = [_HALL_X]
        for w in widths:
            bounds.append(bounds[-1] + (_CROSS_W if w is None else w))
        bounds[-1] = _INNER_X1
        letter, k, row = side[0], 0, []
        for i, w in enumerate(widths):
            if w is None:
                row.append(("cross", bounds[i], bounds[i + 1]))
            else:
                k += 1
                row.append((f"room-{letter}{k}", bounds[i], bounds[i + 1]))
        slots[side] = row

    cross = next(s for s in slots[cross_side] if s[0] == "cross")
    cy = (_EXT_T, _COR_Y0) if cross_side == "south" else (_COR_Y1, _Y1 - _EXT_T)
    cross_rect = Rect(cross[1] + _INT_T / 2, cy[0], cross[2] - _INT_T / 2, cy[1])

    pilasters = {}
    for side in ("south", "north"):
        gaps = [(b0 + _INT_T / 2, b1 - _INT_T / 2) for n, b0, b1 in slots[side] if n == "cross"]
        pilasters[side] = [
            p for p in beam_x if not any(p + _PIL_HALF > g0 and p - _PIL_HALF < g1 for g0, g1 in gaps)
        ]

    rooms: list[_RoomPlan] = []
    for side in ("south", "north"):
        row = slots[side]
        for i, (name, b0, b1) in enumerate(row):
            if name == "cross":
                continue
            last = i == len(row) - 1
            ix0 = b0 + _INT_T / 2
            ix1 = b1 if last else b1 - _INT_T / 2
            y0, y1 = (_EXT_T, _SOUTH_FRONT) if side == "south" else (_NORTH_FRONT, _Y1 - _EXT_T)
            pref = int(rng.integers(3))
            hinge_draw = int(rng.integers(2))
            swing = float(rng.uniform(90.0, 97.0))
            door_x0 = _place_door(pref, ix0, ix1, pilasters[side])
            hinge = ("west", "east", ("west", "east")[hinge_draw])[pref]
            width = ix1 - ix0
            n_win = 2 if width >= 6.0 else 1
            windows = []
            for j in range(n_win):
                ww = round(float(rng.uniform(1.2, 1.8)), 2)
                c = ix0 + width * (j + 0.5) / n_win
                windows.append((c - ww / 2, c + ww / 2))
            side_window = None
            if last:
                ww = round(float(rng.uniform(1.2, 1.6)), 2)
                c = (y0 + y1) / 2
                side_window = (c - ww / 2, c + ww / 2)
            rooms.append(
                _RoomPlan(
                    name=name,
                    side=side,
                    slot=(b0, b1),
                    rect=Rect(ix0, y0, ix1, y1),
                    door_x0=door_x0,
                    hinge=hinge,
                    swing_deg=swing,
                    door_open=True,
                    windows=windows,
                    side_window=side_window,
                    last=last,
                )
            )
    n_closed = int(rng.integers(1, 4))
    for i in rng.choice(len(rooms), size=n_closed, replace=False):
        rooms[int(i)].door_open = False
    plan = _Plan(seed, cross_side, slots, rooms, beam_x, pilasters, cross_rect)
    return plan, rng


def _place_door(pref: int, ix0: float, ix1: float, pilasters: list[float]) -> float:
    """Start of the door's rough opening: near the west end, the east end or the middle."""
    lo, hi = ix0 + 0.2, ix1 - 0.2 - _DOOR_W
    cands = lo + 0.05 * np.arange(int(math.floor((hi - lo) / 0.05 + 1e-9)) + 1)
    ok = np.ones(len(cands), bool)
    for p in pilasters:
        ok &= (cands + _DOOR_W <= p - _PIL_HALF - 0.1) | (cands >= p + _PIL_HALF + 0.1)
    cands = cands[ok]
    if not len(cands):  # cannot happen with 4 m rooms and 3.6 m bays
        raise RuntimeError(f"no door position in room x {ix0:.2f}..{ix1:.2f}")
    target = (lo, hi, (lo + hi) / 2)[pref]
    return float(cands[int(np.argmin(np.abs(cands - target)))])


def _layout(plan: _Plan) -> FloorLayout:
    rooms = []
    for r in plan.rooms:
        wy = (_SOUTH_FRONT, _COR_Y0) if r.side == "south" else (_COR_Y1, _NORTH_FRONT)
        doorway = Rect(r.door_x0 + _DOOR_FRAME, wy[0], r.door_x0 + _DOOR_W - _DOOR_FRAME, wy[1])
        rooms.append(RoomInfo(r.name, r.side, r.rect, f"{r.name}-door", r.door_open, doorway))
    return FloorLayout(
        seed=plan.seed,
        size=FLOOR_SIZE_M,
        hall=Rect(_EXT_T, _EXT_T, _HALL_X - _INT_T / 2, _Y1 - _EXT_T),
        corridor=Rect(_HALL_X, _COR_Y0, _INNER_X1, _COR_Y1),
        cross_corridor=plan.cross_rect,
        cross_corridor_side=plan.cross_side,
        rooms=tuple(rooms),
        beam_x=tuple(plan.beam_x),
    )


def describe_floor(seed: int = 0) -> FloorLayout:
    """Rooms, corridors and door states of ``generate_floor(seed=seed)``, without the geometry."""
    plan, _ = _plan(_check_seed(seed))
    return _layout(plan)


# --------------------------------------------------------------------------- geometry


@cache
def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box between corners ``lo`` and ``hi``."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if not np.all(hi - lo > 1e-6):
        raise ValueError(f"empty box {lo} .. {hi}")
    v, f = _unit_box()
    return v * (hi - lo) + (lo + hi) / 2.0, f


def _turned_box(centre, extents, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Box of ``extents`` turned by ``angle`` (radians) about z, centred at ``centre``."""
    v, f = _unit_box()
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (v * np.asarray(extents, np.float64)) @ rot.T + np.asarray(centre, np.float64), f


def _cylinder(x: float, y: float, radius: float, z0: float, z1: float):
    mesh = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=16)
    v = np.asarray(mesh.vertices, np.float64) + (x, y, (z0 + z1) / 2.0)
    return v, np.asarray(mesh.faces, np.int64)


def _aabb(axis: str, a0, a1, c0, c1, z0, z1):
    """Box spanning ``a0..a1`` along ``axis`` ("x" or "y") and ``c0..c1`` across it."""
    if axis == "x":
        return _box((a0, c0, z0), (a1, c1, z1))
    return _box((c0, a0, z0), (c1, a1, z1))


def _wall(axis, a0, a1, c0, c1, openings, z0=0.0, z1=_WALL_H):
    """Wall pieces around ``openings`` = [(s0, s1, bottom, top)] along the wall."""
    boxes, cur = [], a0
    for s0, s1, o0, o1 in sorted(openings):
        if s0 < cur - 1e-9 or s1 > a1 + 1e-9:
            raise ValueError(f"opening {s0:.2f}..{s1:.2f} does not fit the wall")
        if s0 > cur + 1e-6:
            boxes.append(_aabb(axis, cur, s0, c0, c1, z0, z1))
        if o0 > z0 + 1e-6:
            boxes.append(_aabb(axis, s0, s1, c0, c1, z0, o0))
        if o1 < z1 - 1e-6:
            boxes.append(_aabb(axis, s0, s1, c0, c1, o1, z1))
        cur = s1
    if a1 > cur + 1e-6:
        boxes.append(_aabb(axis, cur, a1, c0, c1, z0, z1))
    return boxes


def _window(axis, s0, s1, c0, c1, inward: int):
    """Frame, glass and inside window board of a window in a wall ``c0..c1`` thick."""
    fw, cm = _WIN_FRAME, (c0 + c1) / 2.0
    f0, f1 = cm - 0.06, cm + 0.06
    z0, z1 = _SILL + fw, _HEAD - fw
    boxes = [
        _aabb(axis, s0, s1, f0, f1, _SILL, z0),
        _aabb(axis, s0, s1, f0, f1, z1, _HEAD),
        _aabb(axis, s0, s0 + fw, f0, f1, z0, z1),
        _aabb(axis, s1 - fw, s1, f0, f1, z0, z1),
        _aabb(axis, s0 + fw, s1 - fw, cm - 0.005, cm + 0.005, z0, z1),  # glass pane
    ]
    if s1 - s0 > 1.5:  # mullion
        m = (s0 + s1) / 2.0
        boxes.append(_aabb(axis, m - fw / 2, m + fw / 2, f0, f1, z0, z1))
    face = c1 if inward > 0 else c0
    b0, b1 = (face, face + 0.15) if inward > 0 else (face - 0.15, face)
    boxes.append(_aabb(axis, s0 - 0.05, s1 + 0.05, b0, b1, _SILL - 0.04, _SILL))
    return boxes


def _door(d0: float, c0: float, c1: float, room_dir: int, is_open: bool, hinge: str, swing_deg: float):
    """Frame and leaf of a door in an x-running wall ``c0..c1`` thick; the room lies at ``room_dir``."""
    fw, d1 = _DOOR_FRAME, d0 + _DOOR_W
    j0, j1 = c0 - 0.015, c1 + 0.015
    boxes = [
        _box((d0, j0, 0.0), (d0 + fw, j1, _DOOR_OPENING_H)),
        _box((d1 - fw, j0, 0.0), (d1, j1, _DOOR_OPENING_H)),
        _box((d0 + fw, j0, _DOOR_H), (d1 - fw, j1, _DOOR_OPENING_H)),
    ]
    cx0, cx1 = d0 + fw, d1 - fw
    leaf_w, leaf_h, lz = cx1 - cx0 - 0.01, _DOOR_H - 0.02, _DOOR_H / 2.0
    if not is_open:
        boxes.append(_turned_box(((cx0 + cx1) / 2, (c0 + c1) / 2, lz), (leaf_w, _LEAF_T, leaf_h), 0.0))
        return boxes
    hx, nx = (cx0, 1.0) if hinge == "west" else (cx1, -1.0)
    hinge_pt = np.array([hx, c1 if room_dir > 0 else c0])
    u0, n0 = np.array([0.0, float(room_dir)]), np.array([nx, 0.0])
    delta = math.radians(swing_deg - 90.0)  # past 90 degrees, away from the opening
    u = math.cos(delta) * u0 - math.sin(delta) * n0
    n = math.cos(delta) * n0 + math.sin(delta) * u0
    centre = hinge_pt + u * (leaf_w / 2 + 0.005) + n * (_LEAF_T / 2)
    boxes.append(_turned_box((centre[0], centre[1], lz), (leaf_w, _LEAF_T, leaf_h), math.atan2(u[1], u[0])))
    return boxes


class _Parts:
    def __init__(self) -> None:
        self.parts: list[tuple[Element, np.ndarray, np.ndarray]] = []
        self.names: set[str] = set()

    def add(self, name: str, kind: str, meshes) -> None:
        if kind not in KINDS or ":" in name or name in self.names:
            raise AssertionError(f"bad element {name!r} ({kind})")
        meshes = list(meshes)
        offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
        v = np.concatenate([v for v, _ in meshes])
        f = np.concatenate([f + o for (_, f), o in zip(meshes, offsets)])
        self.names.add(name)
        self.parts.append((Element(name, kind), v, f))


def _source_sha256(seed: int) -> str:
    canonical = json.dumps(
        {"generator": "university-floor", "version": GENERATOR_VERSION, "seed": seed},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def generate_floor(*, seed: int = 0) -> BuildingModel:
    """Builds the seeded university floor (see the module docstring for the layout).

    The same seed always gives the same model (vertices, faces, elements); other
    seeds change room widths, door positions and states, furniture and notice boards.
    """
    seed = _check_seed(seed)
    plan, rng = _plan(seed)
    out = _Parts()
    H = _WALL_H

    out.add("floor-slab", "floor", [_box((0, 0, -_SLAB_T), (_X1, _Y1, 0))])
    out.add("ceiling-slab", "ceiling", [_box((0, 0, H), (_X1, _Y1, H + _CEIL_T))])

    _exterior(out, plan)
    _hall(out, rng)

    # rooms: side walls, corridor walls with doors, furniture
    for side in ("south", "north"):
        wall_y = (_EXT_T, _COR_Y0) if side == "south" else (_COR_Y1, _Y1 - _EXT_T)
        for name, b0, _ in plan.slots[side]:
            wname = "cross-corridor-west" if name == "cross" else f"{name}-west"
            out.add(wname, "wall", [_box((b0 - _INT_T / 2, wall_y[0], 0), (b0 + _INT_T / 2, wall_y[1], H))])
    for room in plan.rooms:
        _room(out, room, rng)

    _corridor(out, plan, rng)

    return merge_parts(
        out.parts,
        floor_z=0.0,
        source=f"builtin:university-floor?seed={seed}",
        source_sha256=_source_sha256(seed),
        storey="builtin",
        passable_kinds=(),
    )


def _exterior(out: _Parts, plan: _Plan) -> None:
    """The four exterior walls and their windows."""
    hall_x1 = _HALL_X - _INT_T / 2
    # (wall, name, s0, s1) for every window
    wins: dict[str, list[tuple[str, float, float]]] = {"south": [], "north": [], "west": [], "east": []}
    for side in ("south", "north"):
        for k, c in enumerate((2.0, 5.7), start=1):
            wins[side].append((f"hall-window-{side}-{k}", c - 0.8, c + 0.8))
    for k, (c, w) in enumerate(((2.5, 1.8), (6.5, 1.8), (10.0, 2.4), (13.5, 1.8), (17.5, 1.8)), start=1):
        wins["west"].append((f"hall-window-west-{k}", c - w / 2, c + w / 2))
    wins["east"].append(("corridor-window-east", 10.0 - 0.8, 10.0 + 0.8))
    cr = plan.cross_rect
    c = cr.centre[0]
    wins[plan.cross_side].append(("cross-corridor-window", c - 0.6, c + 0.6))
    for room in plan.rooms:
        for k, (s0, s1) in enumerate(room.windows, start=1):
            wins[room.side].append((f"{room.name}-window-{k}", s0, s1))
        if room.side_window is not None:
            wins["east"].append((f"{room.name}-window-east", *room.side_window))
    assert hall_x1 > 5.7 + 0.8

    walls = {  # axis, a0, a1, c0, c1, inward
        "south": ("x", 0.0, _X1, 0.0, _EXT_T, 1),
        "north": ("x", 0.0, _X1, _Y1 - _EXT_T, _Y1, -1),
        "west": ("y", _EXT_T, _Y1 - _EXT_T, 0.0, _EXT_T, 1),
        "east": ("y", _EXT_T, _Y1 - _EXT_T, _INNER_X1, _X1, -1),
    }
    for wall, (axis, a0, a1, c0, c1, inward) in walls.items():
        openings = [(s0, s1, _SILL, _HEAD) for _, s0, s1 in wins[wall]]
        out.add(f"exterior-wall-{wall}", "wall", _wall(axis, a0, a1, c0, c1, openings))
        for name, s0, s1 in wins[wall]:
            out.add(name, "window", _window(axis, s0, s1, c0, c1, inward))


def _hall(out: _Parts, rng: np.random.Generator) -> None:
    """Entrance hall at the west end: round pillars, beams, counter, benches, lights."""
    H, hx1 = _WALL_H, _HALL_X - _INT_T / 2
    k = 0
    for x in _HALL_PILLARS_X:
        for y in _HALL_PILLARS_Y:
            k += 1
            out.add(f"hall-pillar-{k}", "pillar", [_cylinder(x, y, _HALL_PILLAR_R, 0.0, H)])
    for k, x in enumerate(_HALL_PILLARS_X, start=1):
        out.add(f"hall-beam-{k}", "beam",
                [_box((x - _BEAM_W / 2, _EXT_T, _BEAM_Z), (x + _BEAM_W / 2, _Y1 - _EXT_T, H))])
    for k, y in enumerate(_HALL_PILLARS_Y, start=len(_HALL_PILLARS_X) + 1):
        out.add(f"hall-beam-{k}", "beam",
                [_box((_EXT_T, y - 0.125, _BEAM_Z + 0.05), (hx1, y + 0.125, H))])
    for k, y in enumerate((2.1, 7.0, 13.0, 17.9), start=1):
        out.add(f"hall-light-{k}", "ceiling", [_box((3.85 - 0.3, y - 0.6, H - 0.05), (3.85 + 0.3, y + 0.6, H))])
    # counter against the west wall, between two windows
    cy = float((4.5, 15.5)[int(rng.integers(2))]) + float(rng.uniform(-0.05, 0.05))
    out.add("hall-counter", "furniture", [
        _box((0.45, cy - 1.0, 0.0), (1.05, cy + 1.0, 1.05)),
        _box((0.4, cy - 1.05, 1.05), (1.15, cy + 1.05, 1.1)),
    ])
    for k, side in enumerate(("south", "north"), start=1):
        bx = float(rng.uniform(1.6, 5.6))
        y0, y1 = (0.45, 0.9) if side == "south" else (_Y1 - 0.9, _Y1 - 0.45)
        out.add(f"hall-bench-{k}", "furniture", [
            _box((bx - 0.9, y0, 0.4), (bx + 0.9, y1, 0.45)),
            _box((bx - 0.85, y0 + 0.05, 0.0), (bx - 0.8, y1 - 0.05, 0.4)),
            _box((bx + 0.8, y0 + 0.05, 0.0), (bx + 0.85, y1 - 0.05, 0.4)),
        ])
    for k, (px, py) in enumerate(((6.9, 0.9), (6.9, _Y1 - 0.9)), start=1):
        out.add(f"hall-plant-{k}", "furniture", [_cylinder(px, py, 0.25, 0.0, 0.6)])


def _room(out: _Parts, room: _RoomPlan, rng: np.random.Generator) -> None:
    """Corridor wall with the door, the door, the furniture and the light of one room."""
    H = _WALL_H
    south = room.side == "south"
    c0, c1 = (_SOUTH_FRONT, _COR_Y0) if south else (_COR_Y1, _NORTH_FRONT)
    b0, b1 = room.slot
    d0 = room.door_x0
    out.add(f"{room.name}-front", "wall",
            _wall("x", b0, b1, c0, c1, [(d0, d0 + _DOOR_W, 0.0, _DOOR_OPENING_H)]))
    out.add(f"{room.name}-door", "door",
            _door(d0, c0, c1, -1 if south else 1, room.door_open, room.hinge, room.swing_deg))

    r = room.rect
    W, D = r.width, _ROOM_D
    front = _SOUTH_FRONT if south else _NORTH_FRONT

    def box(l0, l1, e0, e1, z0, z1):  # room frame: l across from the west wall, e deep from the front
        y0, y1 = (front - e1, front - e0) if south else (front + e0, front + e1)
        return _box((r.x0 + l0, y0, z0), (r.x0 + l1, y1, z1))

    # desks with chairs along the (window) back wall
    L = float(rng.uniform(1.2, 1.6))
    n = int(np.clip((W - 0.4) // (L + 0.4), 1, 3))
    e_front = D - 0.75
    for k in range(n):
        lc = W * (k + 0.5) / n + float(rng.uniform(-0.1, 0.1))
        out.add(f"{room.name}-desk-{k + 1}", "furniture", [
            box(lc - L / 2, lc + L / 2, e_front, D - 0.05, 0.72, 0.75),
            box(lc - L / 2, lc - L / 2 + 0.03, e_front + 0.02, D - 0.07, 0.0, 0.72),
            box(lc + L / 2 - 0.03, lc + L / 2, e_front + 0.02, D - 0.07, 0.0, 0.72),
        ])
        ch = lc + float(rng.uniform(-0.3, 0.3))
        out.add(f"{room.name}-chair-{k + 1}", "furniture", [
            box(ch - 0.23, ch + 0.23, e_front - 0.3, e_front + 0.15, 0.42, 0.47),
            box(ch - 0.04, ch + 0.04, e_front - 0.12, e_front - 0.04, 0.0, 0.42),
            box(ch - 0.22, ch + 0.22, e_front - 0.35, e_front - 0.3, 0.47, 0.9),
        ])

    # cabinets against one side wall, a whiteboard on the other, clear of the door's approach
    cab_side = ("west", "east")[int(rng.integers(2))]
    if room.last:
        cab_side = "west"  # the east wall has a window
    n_cab = int(rng.integers(1, 3))
    widths = rng.uniform(0.8, 1.2, size=n_cab)
    heights = rng.uniform(1.8, 2.0, size=n_cab)
    e = float(rng.uniform(2.5, D - 1.7 - widths.sum() - 0.02 * n_cab))
    for k in range(n_cab):
        l0, l1 = (0.02, 0.47) if cab_side == "west" else (W - 0.47, W - 0.02)
        out.add(f"{room.name}-cabinet-{k + 1}", "furniture",
                [box(l0, l1, e, e + float(widths[k]), 0.0, float(heights[k]))])
        e += float(widths[k]) + 0.02
    has_board = bool(rng.uniform() < 0.7)
    bl = float(rng.uniform(1.5, 2.4))
    be = float(rng.uniform(2.2 + bl / 2, D - 1.5 - bl / 2))
    if has_board and not room.last:
        l0, l1 = (W - 0.02, W) if cab_side == "west" else (0.0, 0.02)
        out.add(f"{room.name}-whiteboard", "furniture", [box(l0, l1, be - bl / 2, be + bl / 2, 0.9, 2.0)])
    if W >= 6.5:  # a table in the back half, off the room's centre
        tw = float(rng.uniform(1.6, 2.4))
        tc = W / 2 + float(rng.uniform(-0.3, 0.3))
        out.add(f"{room.name}-table", "furniture", [
            box(tc - tw / 2, tc + tw / 2, D - 3.0, D - 2.1, 0.72, 0.75),
            box(tc - tw / 2 + 0.05, tc - tw / 2 + 0.09, D - 2.95, D - 2.15, 0.0, 0.72),
            box(tc + tw / 2 - 0.09, tc + tw / 2 - 0.05, D - 2.95, D - 2.15, 0.0, 0.72),
        ])
    out.add(f"{room.name}-light", "ceiling", [box(W / 2 - 0.6, W / 2 + 0.6, D / 2 - 0.3, D / 2 + 0.3, H - 0.05, H)])


def _corridor(out: _Parts, plan: _Plan, rng: np.random.Generator) -> None:
    """Pillars, beams, lights, baseboards and notice boards of the main corridor."""
    H = _WALL_H
    for k, x in enumerate(plan.beam_x, start=1):
        out.add(f"corridor-beam-{k}", "beam",
                [_box((x - _BEAM_W / 2, _SOUTH_FRONT, _BEAM_Z), (x + _BEAM_W / 2, _NORTH_FRONT, H))])
    for side in ("south", "north"):
        y0, y1 = (_SOUTH_FRONT, _COR_Y0 + _PIL_PROTRUDE) if side == "south" else (_COR_Y1 - _PIL_PROTRUDE, _NORTH_FRONT)
        for x in plan.pilasters[side]:
            k = plan.beam_x.index(x) + 1
            out.add(f"corridor-pillar-{side[0]}{k}", "pillar",
                    [_box((x - _PIL_HALF, y0, 0.0), (x + _PIL_HALF, y1, H))])
    bay = (_INNER_X1 - _HALL_X) / _N_BAYS
    for k in range(_N_BAYS):
        x = _HALL_X + bay * (k + 0.5)
        out.add(f"corridor-light-{k + 1}", "ceiling",
                [_box((x - 0.6, 10.0 - 0.15, H - 0.05), (x + 0.6, 10.0 + 0.15, H))])

    # stretches of plain corridor wall per side (between doorways, not across the cross corridor)
    stretches: dict[str, list[tuple[float, float]]] = {"south": [], "north": []}
    for room in plan.rooms:
        b0, b1 = room.slot
        stretches[room.side] += [(b0, room.door_x0), (room.door_x0 + _DOOR_W, b1)]
    for side in stretches:
        merged: list[list[float]] = []
        for s0, s1 in sorted(stretches[side]):
            if merged and s0 <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], s1)
            else:
                merged.append([s0, s1])
        stretches[side] = [(s0, s1) for s0, s1 in merged]
        y0, y1 = (_COR_Y0, _COR_Y0 + 0.015) if side == "south" else (_COR_Y1 - 0.015, _COR_Y1)
        out.add(f"corridor-baseboard-{side}", "wall",
                [_box((s0, y0, 0.0), (s1, y1, 0.1)) for s0, s1 in stretches[side]])

    boards: list[tuple[str, float, float]] = []
    n_boards = int(rng.integers(1, 3))
    for _ in range(200):
        if len(boards) == n_boards:
            break
        side = ("south", "north")[int(rng.integers(2))]
        w = float(rng.uniform(1.0, 1.6))
        c = float(rng.uniform(_HALL_X + 1.0, _INNER_X1 - 1.0))
        s0, s1 = c - w / 2, c + w / 2
        if not any(a + 0.1 <= s0 and s1 <= b - 0.1 for a, b in stretches[side]):
            continue
        if any(s1 > p - _PIL_HALF - 0.1 and s0 < p + _PIL_HALF + 0.1 for p in plan.pilasters[side]):
            continue
        if any(sd == side and s1 > b0 - 0.3 and s0 < b1 + 0.3 for sd, b0, b1 in boards):
            continue
        boards.append((side, s0, s1))
    for k, (side, s0, s1) in enumerate(boards, start=1):
        y0, y1 = (_COR_Y0, _COR_Y0 + 0.03) if side == "south" else (_COR_Y1 - 0.03, _COR_Y1)
        out.add(f"notice-board-{k}", "furniture", [_box((s0, y0, 1.1), (s1, y1, 2.0))])
