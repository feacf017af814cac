"""The built-in floor's dimensions and its seeded plan: rooms, doors, windows, corridors.

:func:`plan_floor` draws everything a seed decides except the furniture (room widths, the
cross corridor's side, door places, hinges, swings and states, windows);
:func:`describe_floor` tells it as a :class:`FloorLayout`. The triangles are built from it
by :func:`map_builder._floorgen.generate_floor`, whose docstring describes the floor.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np

GENERATOR_VERSION = 1
FLOOR_SIZE_M = (40.0, 20.0)

KINDS = ("floor", "ceiling", "wall", "door", "window", "pillar", "beam", "furniture")

X1, Y1 = FLOOR_SIZE_M
EXT_T = 0.25  # exterior wall thickness
INT_T = 0.12  # interior wall thickness
WALL_H = 2.9  # walls run from the floor to the ceiling slab
CEIL_T = 0.1
SLAB_T = 0.2
COR_Y0, COR_Y1 = 8.6, 11.4  # main corridor's clear width
HALL_X = 7.5  # centre line of the hall's east wall; the corridor starts here
INNER_X1 = X1 - EXT_T  # inside face of the east wall
CROSS_W = 2.4  # cross corridor slot (centre line to centre line of its walls)
ROOM_W = (4.0, 8.0)
N_BAYS = 9  # corridor bays between hall and east wall; beams sit between them
BEAM_W, BEAM_Z = 0.3, 2.6
PIL_HALF, PIL_PROTRUDE = 0.2, 0.15  # corridor pillars: 0.4 m wide, 0.15 m proud of the wall
HALL_PILLAR_R = 0.25
HALL_PILLARS_X = (2.65, 5.05)
HALL_PILLARS_Y = (4.0, 10.0, 16.0)

DOOR_W = 1.3  # rough opening in the wall
DOOR_FRAME = 0.05  # jamb width; clear width = 1.2 m
DOOR_H = 2.1  # clear height under the frame head
DOOR_OPENING_H = 2.15
LEAF_T = 0.045
SILL, HEAD = 0.9, 2.2
WIN_FRAME = 0.06

SOUTH_FRONT = COR_Y0 - INT_T  # room-side face of the south corridor wall (8.48)
NORTH_FRONT = COR_Y1 + INT_T  # room-side face of the north corridor wall (11.52)
ROOM_D = SOUTH_FRONT - EXT_T  # clear room depth (8.23), the same on both sides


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
class RoomPlan:
    """What the seed decided for one room, from which its walls, door and windows are built."""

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
class Plan:
    """What the seed decided for the whole floor but its furniture (see :func:`plan_floor`)."""

    seed: int
    cross_side: str
    slots: dict[str, list[tuple[str, float, float]]]  # side -> [(room name or "cross", b0, b1)]
    rooms: list[RoomPlan]
    beam_x: list[float]
    pilasters: dict[str, list[float]]
    cross_rect: Rect


def check_seed(seed) -> int:
    """``seed`` as an int >= 0 (TypeError, ValueError otherwise)."""
    try:
        seed = operator.index(seed)
    except TypeError:
        raise TypeError(f"seed must be an integer, got {type(seed).__name__}") from None
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return seed


def _split(rng: np.random.Generator, length: float) -> list[float]:
    """Widths in [4, 8] m (0.1 m steps, except the last) that add up to ``length``."""
    lo, hi = ROOM_W
    widths = []
    remaining = length
    while remaining > hi:
        w = round(float(rng.uniform(lo, min(hi, remaining - lo))), 1)
        w = min(max(w, lo), remaining - lo)
        widths.append(w)
        remaining -= w
    widths.append(remaining)
    return widths


def plan_floor(seed: int) -> tuple[Plan, np.random.Generator]:
    """The floor's plan and the generator, which goes on to draw the furniture (same seed, same floor)."""
    rng = np.random.default_rng(seed)
    bay = (INNER_X1 - HALL_X) / N_BAYS
    beam_x = [HALL_X + bay * k for k in range(1, N_BAYS)]
    cross_side = ("south", "north")[int(rng.integers(2))]

    slots: dict[str, list[tuple[str, float, float]]] = {}
    for side in ("south", "north"):
        length = INNER_X1 - HALL_X - (CROSS_W if side == cross_side else 0.0)
        widths: list[float | None] = list(_split(rng, length))
        if side == cross_side:
            widths.insert(int(rng.integers(1, len(widths))), None)
        bounds = [HALL_X]
        for w in widths:
            bounds.append(bounds[-1] + (CROSS_W if w is None else w))
        bounds[-1] = INNER_X1
        letter, k, row = side[0], 0, []
        for i, w in enumerate(widths):
            if w is None:
                row.append(("cross", bounds[i], bounds[i + 1]))
            else:
                k += 1
                row.append((f"room-{letter}{k}", bounds[i], bounds[i + 1]))
        slots[side] = row

    cross = next(s for s in slots[cross_side] if s[0] == "cross")
    cy = (EXT_T, COR_Y0) if cross_side == "south" else (COR_Y1, Y1 - EXT_T)
    cross_rect = Rect(cross[1] + INT_T / 2, cy[0], cross[2] - INT_T / 2, cy[1])

    pilasters = {}
    for side in ("south", "north"):
        gaps = [(b0 + INT_T / 2, b1 - INT_T / 2) for n, b0, b1 in slots[side] if n == "cross"]
        pilasters[side] = [
            p for p in beam_x if not any(p + PIL_HALF > g0 and p - PIL_HALF < g1 for g0, g1 in gaps)
        ]

    rooms: list[RoomPlan] = []
    for side in ("south", "north"):
        row = slots[side]
        for i, (name, b0, b1) in enumerate(row):
            if name == "cross":
                continue
            last = i == len(row) - 1
            ix0 = b0 + INT_T / 2
            ix1 = b1 if last else b1 - INT_T / 2
            y0, y1 = (EXT_T, SOUTH_FRONT) if side == "south" else (NORTH_FRONT, Y1 - EXT_T)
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
                RoomPlan(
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
    plan = Plan(seed, cross_side, slots, rooms, beam_x, pilasters, cross_rect)
    return plan, rng


def _place_door(pref: int, ix0: float, ix1: float, pilasters: list[float]) -> float:
    """Start of the door's rough opening: near the west end, the east end or the middle."""
    lo, hi = ix0 + 0.2, ix1 - 0.2 - DOOR_W
    cands = lo + 0.05 * np.arange(int(math.floor((hi - lo) / 0.05 + 1e-9)) + 1)
    ok = np.ones(len(cands), bool)
    for p in pilasters:
        ok &= (cands + DOOR_W <= p - PIL_HALF - 0.1) | (cands >= p + PIL_HALF + 0.1)
    cands = cands[ok]
    if not len(cands):  # cannot happen with 4 m rooms and 3.6 m bays
        raise RuntimeError(f"no door position in room x {ix0:.2f}..{ix1:.2f}")
    target = (lo, hi, (lo + hi) / 2)[pref]
    return float(cands[int(np.argmin(np.abs(cands - target)))])


def _layout(plan: Plan) -> FloorLayout:
    rooms = []
    for r in plan.rooms:
        wy = (SOUTH_FRONT, COR_Y0) if r.side == "south" else (COR_Y1, NORTH_FRONT)
        doorway = Rect(r.door_x0 + DOOR_FRAME, wy[0], r.door_x0 + DOOR_W - DOOR_FRAME, wy[1])
        rooms.append(RoomInfo(r.name, r.side, r.rect, f"{r.name}-door", r.door_open, doorway))
    return FloorLayout(
        seed=plan.seed,
        size=FLOOR_SIZE_M,
        hall=Rect(EXT_T, EXT_T, HALL_X - INT_T / 2, Y1 - EXT_T),
        corridor=Rect(HALL_X, COR_Y0, INNER_X1, COR_Y1),
        cross_corridor=plan.cross_rect,
        cross_corridor_side=plan.cross_side,
        rooms=tuple(rooms),
        beam_x=tuple(plan.beam_x),
    )


def describe_floor(seed: int = 0) -> FloorLayout:
    """Rooms, corridors and door states of ``generate_floor(seed=seed)``, without the geometry."""
    plan, _ = plan_floor(check_seed(seed))
    return _layout(plan)
