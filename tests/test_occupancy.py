"""Occupancy from a model slice, and the template grid on it."""

import numpy as np
import pytest

from fleet.config import load_config
from fleet.mapdb import Occupancy
from map_builder import build_occupancy, template_positions


@pytest.fixture(scope="module")
def occupancy(box_room):
    config = load_config()
    return build_occupancy(box_room, config.robot, config.occupancy)


def test_drivable_area_is_the_rooms_less_the_robot_radius(occupancy):
    # Two rooms (10 x 6 and 3.94 x 6) joined by a doorway; obstacles: a 0.4 m pillar and a
    # 1.2 x 0.6 m desk. Each shrinks by the robot radius (0.3 m) all round.
    r = 0.3
    big = (10.0 - 0.06 - 2 * r) * (6.0 - 2 * r)
    small = (14.0 - 10.06 - 2 * r) * (6.0 - 2 * r)
    pillar = (0.4 + 2 * r) ** 2 - (4 - np.pi) * r * r
    desk = (1.2 + 2 * r) * (0.6 + 2 * r) - (4 - np.pi) * r * r
    expected = big + small - pillar - desk
    assert occupancy.drivable_area_m2 == pytest.approx(expected, rel=0.05)


def test_codes_where_expected(occupancy):
    code = occupancy.code_at
    assert code([[5.0, 3.0]])[0] == Occupancy.DRIVABLE
    assert code([[12.0, 3.0]])[0] == Occupancy.DRIVABLE  # through the (passable) door
    assert code([[10.0, 3.0]])[0] == Occupancy.DRIVABLE  # the doorway itself
    assert code([[3.0, 2.0]])[0] == Occupancy.OBSTACLE  # the pillar
    assert code([[7.0, 4.5]])[0] == Occupancy.OBSTACLE  # the desk
    assert code([[10.0, 1.0]])[0] == Occupancy.OBSTACLE  # the partition wall
    assert code([[0.1, 3.0]])[0] == Occupancy.CLEARANCE  # too close to the west wall
    assert code([[-0.3, 3.0]])[0] != Occupancy.DRIVABLE  # outside
    assert code([[-50.0, 3.0]])[0] == Occupancy.OUTSIDE  # beyond the grid


def test_closed_room_is_not_drivable(box_room):
    """Doors are passable only when the model says so: make the door solid and the side room
    drops out of the drivable region (it becomes unreachable floor)."""
    from dataclasses import replace

    config = load_config()
    solid = build_occupancy(replace(box_room, passable_kinds=()), config.robot, config.occupancy)
    assert solid.code_at([[12.0, 3.0]])[0] == Occupancy.UNREACHABLE
    assert solid.code_at([[5.0, 3.0]])[0] == Occupancy.DRIVABLE


def test_template_positions_on_a_lattice_in_drivable_space(occupancy):
    for grid in (0.1, 0.2, 0.4):
        xy = template_positions(occupancy, grid)
        # Lattice points along the borders make coarse lattices count a little over area / d^2.
        assert len(xy) == pytest.approx(occupancy.drivable_area_m2 / grid**2, rel=0.03 + grid / 2.5)
        assert occupancy.drivable_at(xy).all()
        np.testing.assert_allclose(xy / grid, np.round(xy / grid), atol=1e-6)
    # Coarser lattices are subsets of finer ones (shared positions across maps).
    fine = {tuple(p) for p in np.round(template_positions(occupancy, 0.2), 6)}
    assert {tuple(p) for p in np.round(template_positions(occupancy, 0.4), 6)} <= fine
    with pytest.raises(ValueError):
        template_positions(occupancy, 0.0)


def test_cells_and_world_round_trip(occupancy):
    rng = np.random.default_rng(0)
    cells = np.column_stack([rng.integers(0, occupancy.codes.shape[0], 50), rng.integers(0, occupancy.codes.shape[1], 50)])
    np.testing.assert_array_equal(occupancy.world2cell(occupancy.cell2world(cells)), cells)


def test_start_point_picks_the_region(box_room):
    from dataclasses import replace

    from map_builder import ModelError

    config = load_config()
    solid = replace(box_room, passable_kinds=())
    side = build_occupancy(solid, config.robot, config.occupancy, start_xy=(12.0, 3.0))
    assert side.code_at([[12.0, 3.0]])[0] == Occupancy.DRIVABLE
    assert side.code_at([[5.0, 3.0]])[0] == Occupancy.UNREACHABLE
    assert side.drivable_area_m2 == pytest.approx((14.0 - 10.06 - 0.6) * (6.0 - 0.6), rel=0.05)
    for bad in [(3.0, 2.0), (-20.0, 0.0)]:  # in the pillar; off the grid
        with pytest.raises(ModelError, match="not free space"):
            build_occupancy(solid, config.robot, config.occupancy, start_xy=bad)
