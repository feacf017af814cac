"""Tests of the built-in procedural university floor (map_builder._floorgen)."""

from __future__ import annotations

import math
import re
from collections import Counter

import cv2
import numpy as np
import pytest

from map_builder._floorgen import (
    FLOOR_SIZE_M,
    GENERATOR_VERSION,
    KINDS,
    describe_floor,
    generate_floor,
)
from map_builder._model import BuildingModel

RES = 0.05  # raster cell, metres
ORIGIN = (-1.0, -1.0)  # world xy of pixel (0, 0)
ROBOT_RADIUS = 0.3
BAND = (0.05, 1.0)  # z band a 1 m tall robot sweeps (above floor contact)


@pytest.fixture(scope="module")
def floor0() -> BuildingModel:
    return generate_floor(seed=0)


def obstacle_raster(model: BuildingModel, *, include_doors: bool = True) -> np.ndarray:
    """uint8 image (rows = y, cols = x) of every triangle's xy projection whose z range meets BAND.

    All geometry is axis-aligned boxes and upright cylinders, so the triangles whose
    z range meets the band are exactly the parts of the obstacles inside it.
    """
    tri = model.vertices[model.faces]
    zmin, zmax = tri[:, :, 2].min(axis=1), tri[:, :, 2].max(axis=1)
    sel = (zmax >= BAND[0]) & (zmin <= BAND[1])
    if not include_doors:
        sel &= ~model.passable_faces()
    h = int(math.ceil((FLOOR_SIZE_M[1] + 2.0) / RES))
    w = int(math.ceil((FLOOR_SIZE_M[0] + 2.0) / RES))
    img = np.zeros((h, w), np.uint8)
    pts = np.round((tri[sel][:, :, :2] - ORIGIN) / RES).astype(np.int32)
    for p in pts:  # vertical faces project to segments: fill plus outline covers both
        cv2.fillConvexPoly(img, p, 255)
    cv2.polylines(img, list(pts), True, 255)
    return img


def drivable_labels(img: np.ndarray) -> np.ndarray:
    """Connected components of the cells where a disc of ROBOT_RADIUS fits."""
    free = (img == 0).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5)
    drive = (dist > ROBOT_RADIUS / RES).astype(np.uint8)
    _, labels = cv2.connectedComponents(drive, connectivity=8)
    return labels


def pixel(x: float, y: float) -> tuple[int, int]:
    return int(round((y - ORIGIN[1]) / RES)), int(round((x - ORIGIN[0]) / RES))


def label_at(labels: np.ndarray, xy) -> int:
    return int(labels[pixel(*xy)])


def element_faces(model: BuildingModel, name: str) -> np.ndarray:
    idx = [i for i, el in enumerate(model.elements) if el.name == name]
    assert len(idx) == 1, name
    return np.flatnonzero(model.face_element == idx[0])


def element_bounds(model: BuildingModel, name: str) -> np.ndarray:
    v = model.vertices[model.faces[element_faces(model, name)].ravel()]
    return np.stack([v.min(axis=0), v.max(axis=0)])


# ------------------------------------------------------------------ determinism


def test_same_seed_gives_identical_model(floor0):
    again = generate_floor(seed=0)
    assert np.array_equal(floor0.vertices, again.vertices)
    assert np.array_equal(floor0.faces, again.faces)
    assert np.array_equal(floor0.face_element, again.face_element)
    assert floor0.elements == again.elements
    assert floor0.source_sha256 == again.source_sha256
    assert describe_floor(0) == describe_floor(0)


def test_other_seed_gives_other_model(floor0):
    other = generate_floor(seed=1)
    same_shape = other.vertices.shape == floor0.vertices.shape
    assert not (same_shape and np.array_equal(other.vertices, floor0.vertices))
    assert other.source_sha256 != floor0.source_sha256
    assert describe_floor(1).rooms != describe_floor(0).rooms
    # seeds really vary the layout: room counts, widths and closed doors
    layouts = [describe_floor(s) for s in range(8)]
    assert len({tuple(round(r.rect.width, 2) for r in lay.rooms) for lay in layouts}) == 8
    assert len({tuple(r.name for r in lay.closed_rooms) for lay in layouts}) > 1


def test_provenance_fields(floor0):
    assert floor0.source == "builtin:university-floor?seed=0"
    assert generate_floor(seed=7).source == "builtin:university-floor?seed=7"
    assert re.fullmatch(r"[0-9a-f]{64}", floor0.source_sha256)
    assert floor0.storey == "builtin"
    assert floor0.floor_z == 0.0
    assert GENERATOR_VERSION == 1


@pytest.mark.parametrize("seed", [-1, 1.5, "0"])
def test_bad_seed_is_refused(seed):
    with pytest.raises((TypeError, ValueError)):
        generate_floor(seed=seed)


# ------------------------------------------------------------------ geometry


def test_bounds(floor0):
    lo, hi = floor0.bounds
    ext = hi - lo
    assert 36.0 <= ext[0] <= 44.0 and 18.0 <= ext[1] <= 22.0
    assert lo[0] >= -0.01 and lo[1] >= -0.01 and hi[0] <= 44.0 and hi[1] <= 22.0
    assert -0.25 <= lo[2] <= -0.15
    assert 2.9 <= hi[2] <= 3.1


def test_elements_and_triangles(floor0):
    kinds = Counter(el.kind for el in floor0.elements)
    assert set(kinds) == set(KINDS)
    assert kinds["door"] >= 8
    assert kinds["window"] >= 6
    assert kinds["pillar"] >= 4
    assert kinds["beam"] >= 4
    names = [el.name for el in floor0.elements]
    assert len(set(names)) == len(names)
    assert not any(":" in n for n in names)
    assert 2_000 <= len(floor0.faces) <= 60_000
    assert np.all(np.isfinite(floor0.vertices))
    assert floor0.face_element.min() >= 0 and floor0.face_element.max() < len(floor0.elements)
    # every element has triangles
    assert len(np.unique(floor0.face_element)) == len(floor0.elements)
    # no degenerate triangles
    tri = floor0.vertices[floor0.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.min() > 1e-5
    # round pillars are 16-sided cylinders, boxes have 12 triangles
    pillar_sizes = {len(element_faces(floor0, el.name)) for el in floor0.elements if el.kind == "pillar"}
    assert 64 in pillar_sizes and 12 in pillar_sizes


def test_heights_of_windows_doors_beams(floor0):
    layout = describe_floor(0)
    for el in floor0.elements:
        lo, hi = element_bounds(floor0, el.name)
        if el.kind == "window":
            assert lo[2] >= 0.8 and hi[2] <= 2.25, el.name
        elif el.kind == "door":
            assert lo[2] >= 0.0 and hi[2] <= 2.2, el.name
        elif el.kind == "beam":
            assert lo[2] >= 2.5 and hi[2] <= 2.95, el.name  # above the 1 m robot and its camera
        elif el.kind in ("wall", "pillar") and "baseboard" not in el.name:
            assert lo[2] == 0.0 and hi[2] == pytest.approx(2.9), el.name
    assert layout.corridor.depth >= 2.4 and layout.corridor.depth <= 3.0
    assert layout.corridor.width > 30.0
    for room in layout.rooms:
        assert room.doorway.width >= 1.0
        assert 3.8 <= room.rect.width <= 8.0
        assert room.door in {el.name for el in floor0.elements if el.kind == "door"}


def test_open_and_closed_door_leaves(floor0):
    """A closed leaf spans the doorway inside the wall; an open one stands in the room."""
    layout = describe_floor(0)
    assert 1 <= len(layout.closed_rooms) <= 3
    for room in layout.rooms:
        lo, hi = element_bounds(floor0, room.door)
        dw = room.doorway
        # the door stays within the wall thickness (+frame) unless its leaf swings into the room
        into_room = (lo[1] < dw.y0 - 0.5) if room.side == "south" else (hi[1] > dw.y1 + 0.5)
        assert into_room == room.door_open, room.name
        if room.door_open:  # the swung leaf lies along the hinge side, inside the room
            assert room.rect.contains(*((lo + hi) / 2)[:2]), room.name


# ------------------------------------------------------------------ drivability


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_connected_drivable_region(seed):
    model = generate_floor(seed=seed)
    layout = describe_floor(seed)
    labels = drivable_labels(obstacle_raster(model, include_doors=True))
    main = label_at(labels, layout.corridor_centre)
    assert main != 0, "corridor centre is not drivable"
    # the whole corridor centre line, the hall and the cross corridor are in it
    for x in np.arange(layout.corridor.x0 + 0.2, layout.corridor.x1 - 0.4, 0.25):
        assert label_at(labels, (x, layout.corridor.centre[1])) == main, x
    assert label_at(labels, layout.hall.centre) == main
    assert label_at(labels, layout.cross_corridor.centre) == main
    for room in layout.rooms:
        got = label_at(labels, room.centre)
        if room.door_open:
            assert got == main, f"{room.name} (open door) is not reachable"
        else:
            assert got != main, f"{room.name} behind a closed door is reachable"
            assert got != 0, f"{room.name} centre is blocked"


def test_open_doorways_are_clear(floor0):
    img = obstacle_raster(floor0)
    layout = describe_floor(0)
    for room in layout.rooms:
        dw = room.doorway
        r0, c0 = pixel(dw.x0 + 0.1, dw.y0)
        r1, c1 = pixel(dw.x1 - 0.1, dw.y1)
        patch = img[min(r0, r1): max(r0, r1) + 1, c0: c1 + 1]
        if room.door_open:
            assert not patch.any(), room.name
        else:
            assert patch.any(), room.name


def test_doors_stand_as_modelled_and_closed_rooms_stay_out_of_occupancy(floor0):
    """The generated doors are open or closed as drawn, so none is passable, and the
    project's occupancy grid keeps every closed room out of the drivable region."""
    from fleet.config import load_config
    from map_builder import build_occupancy

    assert floor0.passable_faces().sum() == 0
    config = load_config()
    occupancy = build_occupancy(floor0, config.robot, config.occupancy)
    layout = describe_floor(0)
    assert occupancy.drivable_at(np.array([layout.corridor_centre]))[0]
    for room in layout.rooms:
        assert occupancy.drivable_at(np.array([room.centre]))[0] == room.door_open, room.name
