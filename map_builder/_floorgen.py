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
from functools import cache

import numpy as np
import trimesh

from ._floor_layout import (
    BEAM_W, BEAM_Z, CEIL_T, COR_Y0, COR_Y1, DOOR_FRAME, DOOR_H, DOOR_OPENING_H, DOOR_W, EXT_T,
    GENERATOR_VERSION, HALL_PILLARS_X, HALL_PILLARS_Y, HALL_PILLAR_R, HALL_X, HEAD, INNER_X1, INT_T, KINDS,
    LEAF_T, NORTH_FRONT, N_BAYS, PIL_HALF, PIL_PROTRUDE, Plan, ROOM_D, RoomPlan, SILL, SLAB_T, SOUTH_FRONT,
    WALL_H, WIN_FRAME, X1, Y1, check_seed, plan_floor,
)
from ._floor_layout import FLOOR_SIZE_M, describe_floor
from ._model import BuildingModel, Element, merge_parts

# The generated floor's names, its layout's included, in one place for its users (tests/test_floorgen.py).
__all__ = ["FLOOR_SIZE_M", "GENERATOR_VERSION", "KINDS", "describe_floor", "generate_floor"]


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


def _wall(axis, a0, a1, c0, c1, openings, z0=0.0, z1=WALL_H):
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
    fw, cm = WIN_FRAME, (c0 + c1) / 2.0
    f0, f1 = cm - 0.06, cm + 0.06
    z0, z1 = SILL + fw, HEAD - fw
    boxes = [
        _aabb(axis, s0, s1, f0, f1, SILL, z0),
        _aabb(axis, s0, s1, f0, f1, z1, HEAD),
        _aabb(axis, s0, s0 + fw, f0, f1, z0, z1),
        _aabb(axis, s1 - fw, s1, f0, f1, z0, z1),
        _aabb(axis, s0 + fw, s1 - fw, cm - 0.005, cm + 0.005, z0, z1),  # glass pane
    ]
    if s1 - s0 > 1.5:  # mullion
        m = (s0 + s1) / 2.0
        boxes.append(_aabb(axis, m - fw / 2, m + fw / 2, f0, f1, z0, z1))
    face = c1 if inward > 0 else c0
    b0, b1 = (face, face + 0.15) if inward > 0 else (face - 0.15, face)
    boxes.append(_aabb(axis, s0 - 0.05, s1 + 0.05, b0, b1, SILL - 0.04, SILL))
    return boxes


def _door(d0: float, c0: float, c1: float, room_dir: int, is_open: bool, hinge: str, swing_deg: float):
    """Frame and leaf of a door in an x-running wall ``c0..c1`` thick; the room lies at ``room_dir``."""
    fw, d1 = DOOR_FRAME, d0 + DOOR_W
    j0, j1 = c0 - 0.015, c1 + 0.015
    boxes = [
        _box((d0, j0, 0.0), (d0 + fw, j1, DOOR_OPENING_H)),
        _box((d1 - fw, j0, 0.0), (d1, j1, DOOR_OPENING_H)),
        _box((d0 + fw, j0, DOOR_H), (d1 - fw, j1, DOOR_OPENING_H)),
    ]
    cx0, cx1 = d0 + fw, d1 - fw
    leaf_w, leaf_h, lz = cx1 - cx0 - 0.01, DOOR_H - 0.02, DOOR_H / 2.0
    if not is_open:
        boxes.append(_turned_box(((cx0 + cx1) / 2, (c0 + c1) / 2, lz), (leaf_w, LEAF_T, leaf_h), 0.0))
        return boxes
    hx, nx = (cx0, 1.0) if hinge == "west" else (cx1, -1.0)
    hinge_pt = np.array([hx, c1 if room_dir > 0 else c0])
    u0, n0 = np.array([0.0, float(room_dir)]), np.array([nx, 0.0])
    delta = math.radians(swing_deg - 90.0)  # past 90 degrees, away from the opening
    u = math.cos(delta) * u0 - math.sin(delta) * n0
    n = math.cos(delta) * n0 + math.sin(delta) * u0
    centre = hinge_pt + u * (leaf_w / 2 + 0.005) + n * (LEAF_T / 2)
    boxes.append(_turned_box((centre[0], centre[1], lz), (leaf_w, LEAF_T, leaf_h), math.atan2(u[1], u[0])))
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
    seed = check_seed(seed)
    plan, rng = plan_floor(seed)
    out = _Parts()
    H = WALL_H

    out.add("floor-slab", "floor", [_box((0, 0, -SLAB_T), (X1, Y1, 0))])
    out.add("ceiling-slab", "ceiling", [_box((0, 0, H), (X1, Y1, H + CEIL_T))])

    _exterior(out, plan)
    _hall(out, rng)

    # rooms: side walls, corridor walls with doors, furniture
    for side in ("south", "north"):
        wall_y = (EXT_T, COR_Y0) if side == "south" else (COR_Y1, Y1 - EXT_T)
        for name, b0, _ in plan.slots[side]:
            wname = "cross-corridor-west" if name == "cross" else f"{name}-west"
            out.add(wname, "wall", [_box((b0 - INT_T / 2, wall_y[0], 0), (b0 + INT_T / 2, wall_y[1], H))])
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


def _exterior(out: _Parts, plan: Plan) -> None:
    """The four exterior walls and their windows."""
    hall_x1 = HALL_X - INT_T / 2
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
        "south": ("x", 0.0, X1, 0.0, EXT_T, 1),
        "north": ("x", 0.0, X1, Y1 - EXT_T, Y1, -1),
        "west": ("y", EXT_T, Y1 - EXT_T, 0.0, EXT_T, 1),
        "east": ("y", EXT_T, Y1 - EXT_T, INNER_X1, X1, -1),
    }
    for wall, (axis, a0, a1, c0, c1, inward) in walls.items():
        openings = [(s0, s1, SILL, HEAD) for _, s0, s1 in wins[wall]]
        out.add(f"exterior-wall-{wall}", "wall", _wall(axis, a0, a1, c0, c1, openings))
        for name, s0, s1 in wins[wall]:
            out.add(name, "window", _window(axis, s0, s1, c0, c1, inward))


def _hall(out: _Parts, rng: np.random.Generator) -> None:
    """Entrance hall at the west end: round pillars, beams, counter, benches, lights."""
    H, hx1 = WALL_H, HALL_X - INT_T / 2
    k = 0
    for x in HALL_PILLARS_X:
        for y in HALL_PILLARS_Y:
            k += 1
            out.add(f"hall-pillar-{k}", "pillar", [_cylinder(x, y, HALL_PILLAR_R, 0.0, H)])
    for k, x in enumerate(HALL_PILLARS_X, start=1):
        out.add(f"hall-beam-{k}", "beam",
                [_box((x - BEAM_W / 2, EXT_T, BEAM_Z), (x + BEAM_W / 2, Y1 - EXT_T, H))])
    for k, y in enumerate(HALL_PILLARS_Y, start=len(HALL_PILLARS_X) + 1):
        out.add(f"hall-beam-{k}", "beam",
                [_box((EXT_T, y - 0.125, BEAM_Z + 0.05), (hx1, y + 0.125, H))])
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
        y0, y1 = (0.45, 0.9) if side == "south" else (Y1 - 0.9, Y1 - 0.45)
        out.add(f"hall-bench-{k}", "furniture", [
            _box((bx - 0.9, y0, 0.4), (bx + 0.9, y1, 0.45)),
            _box((bx - 0.85, y0 + 0.05, 0.0), (bx - 0.8, y1 - 0.05, 0.4)),
            _box((bx + 0.8, y0 + 0.05, 0.0), (bx + 0.85, y1 - 0.05, 0.4)),
        ])
    for k, (px, py) in enumerate(((6.9, 0.9), (6.9, Y1 - 0.9)), start=1):
        out.add(f"hall-plant-{k}", "furniture", [_cylinder(px, py, 0.25, 0.0, 0.6)])


def _room(out: _Parts, room: RoomPlan, rng: np.random.Generator) -> None:
    """Corridor wall with the door, the door, the furniture and the light of one room."""
    H = WALL_H
    south = room.side == "south"
    c0, c1 = (SOUTH_FRONT, COR_Y0) if south else (COR_Y1, NORTH_FRONT)
    b0, b1 = room.slot
    d0 = room.door_x0
    out.add(f"{room.name}-front", "wall",
            _wall("x", b0, b1, c0, c1, [(d0, d0 + DOOR_W, 0.0, DOOR_OPENING_H)]))
    out.add(f"{room.name}-door", "door",
            _door(d0, c0, c1, -1 if south else 1, room.door_open, room.hinge, room.swing_deg))

    r = room.rect
    W, D = r.width, ROOM_D
    front = SOUTH_FRONT if south else NORTH_FRONT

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


def _corridor(out: _Parts, plan: Plan, rng: np.random.Generator) -> None:
    """Pillars, beams, lights, baseboards and notice boards of the main corridor."""
    H = WALL_H
    for k, x in enumerate(plan.beam_x, start=1):
        out.add(f"corridor-beam-{k}", "beam",
                [_box((x - BEAM_W / 2, SOUTH_FRONT, BEAM_Z), (x + BEAM_W / 2, NORTH_FRONT, H))])
    for side in ("south", "north"):
        y0, y1 = (SOUTH_FRONT, COR_Y0 + PIL_PROTRUDE) if side == "south" else (COR_Y1 - PIL_PROTRUDE, NORTH_FRONT)
        for x in plan.pilasters[side]:
            k = plan.beam_x.index(x) + 1
            out.add(f"corridor-pillar-{side[0]}{k}", "pillar",
                    [_box((x - PIL_HALF, y0, 0.0), (x + PIL_HALF, y1, H))])
    bay = (INNER_X1 - HALL_X) / N_BAYS
    for k in range(N_BAYS):
        x = HALL_X + bay * (k + 0.5)
        out.add(f"corridor-light-{k + 1}", "ceiling",
                [_box((x - 0.6, 10.0 - 0.15, H - 0.05), (x + 0.6, 10.0 + 0.15, H))])

    # stretches of plain corridor wall per side (between doorways, not across the cross corridor)
    stretches: dict[str, list[tuple[float, float]]] = {"south": [], "north": []}
    for room in plan.rooms:
        b0, b1 = room.slot
        stretches[room.side] += [(b0, room.door_x0), (room.door_x0 + DOOR_W, b1)]
    for side in stretches:
        merged: list[list[float]] = []
        for s0, s1 in sorted(stretches[side]):
            if merged and s0 <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], s1)
            else:
                merged.append([s0, s1])
        stretches[side] = [(s0, s1) for s0, s1 in merged]
        y0, y1 = (COR_Y0, COR_Y0 + 0.015) if side == "south" else (COR_Y1 - 0.015, COR_Y1)
        out.add(f"corridor-baseboard-{side}", "wall",
                [_box((s0, y0, 0.0), (s1, y1, 0.1)) for s0, s1 in stretches[side]])

    boards: list[tuple[str, float, float]] = []
    n_boards = int(rng.integers(1, 3))
    for _ in range(200):
        if len(boards) == n_boards:
            break
        side = ("south", "north")[int(rng.integers(2))]
        w = float(rng.uniform(1.0, 1.6))
        c = float(rng.uniform(HALL_X + 1.0, INNER_X1 - 1.0))
        s0, s1 = c - w / 2, c + w / 2
        if not any(a + 0.1 <= s0 and s1 <= b - 0.1 for a, b in stretches[side]):
            continue
        if any(s1 > p - PIL_HALF - 0.1 and s0 < p + PIL_HALF + 0.1 for p in plan.pilasters[side]):
            continue
        if any(sd == side and s1 > b0 - 0.3 and s0 < b1 + 0.3 for sd, b0, b1 in boards):
            continue
        boards.append((side, s0, s1))
    for k, (side, s0, s1) in enumerate(boards, start=1):
        y0, y1 = (COR_Y0, COR_Y0 + 0.03) if side == "south" else (COR_Y1 - 0.03, COR_Y1)
        out.add(f"notice-board-{k}", "furniture", [_box((s0, y0, 1.1), (s1, y1, 2.0))])
