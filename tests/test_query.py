"""Camera frame -> edge query: Canny, the edge minimum, undistortion, cylinder projection."""

import math

import cv2
import numpy as np
import pytest

from fleet import panorama as pano
from robot_agent import Camera, TooFewEdges, edge_query, pixels2query

CYL = pano.Cylinder.from_camera(320, 240, math.radians(70))
K = pano.intrinsics(320, 240, math.radians(70))
PLAIN = Camera(320, 240, K, np.zeros(5))


def test_too_few_edges_is_rejected():
    flat = np.full((240, 320), 128, np.uint8)
    with pytest.raises(TooFewEdges, match="too_few_edges") as info:
        edge_query(flat, PLAIN, CYL)
    assert info.value.fraction == 0.0 and info.value.minimum == 0.025


def test_vertical_edges_land_at_their_azimuth():
    image = np.zeros((240, 320), np.uint8)
    for u0 in range(20, 300, 40):  # bright bars: Canny finds both borders
        image[:, u0 : u0 + 20] = 200
    query = edge_query(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), PLAIN, CYL)
    assert query.edge_fraction >= 0.025
    pairs = np.column_stack([query.rows, query.offsets])
    assert len(np.unique(pairs, axis=0)) == len(pairs)  # deduplicated
    expected = CYL.radius * np.arctan((np.array([19.5 + 40 * i for i in range(7)] + [39.5 + 40 * i for i in range(7)])
                                       - K[0, 2]) / K[0, 0])
    nearest = np.min(np.abs(query.offsets[:, None] - expected[None, :]), axis=1)
    assert nearest.max() <= 1.5
    assert query.rows.min() >= 0 and query.rows.max() < CYL.height


def test_edges_carry_their_orientation():
    """Borders of upright bars are near-vertical edges; of lying bars and of a slanted line, not."""
    from fleet.query import OTHER, VERTICAL

    image = np.zeros((240, 320), np.uint8)
    image[20:220, 40:60] = 200  # an upright bar: two vertical borders (and short top and bottom ones)
    image[100:120, 120:300] = 200  # a lying bar
    cv2.line(image, (80, 230), (300, 150), 255, 3)  # slanted about 20 degrees
    query = edge_query(image, PLAIN, CYL, min_edge_fraction=0.0)
    azimuth = lambda u: CYL.radius * np.arctan((u - K[0, 2]) / K[0, 0])  # noqa: E731
    upright = np.abs(query.offsets - azimuth(39.5)) <= 1.5
    upright &= (query.rows > 40) & (query.rows < 200)
    lying = (query.offsets > azimuth(130)) & (query.offsets < azimuth(290)) & (np.abs(query.rows - 110) < 40)
    assert upright.sum() > 100 and lying.sum() > 200
    assert np.mean(query.orientation[upright] == VERTICAL) > 0.95
    assert np.mean(query.orientation[lying] == OTHER) > 0.9


def test_resizes_frames_of_another_size():
    image = np.zeros((480, 640), np.uint8)
    image[:, ::80] = 255
    image[::60, :] = 255
    query = edge_query(image, PLAIN, CYL)
    assert query.size > 1000


def test_lens_distortion_is_removed():
    """Distorted pixels of known 3D points land where the points' own cylinder rays land."""
    rng = np.random.default_rng(5)
    distortion = np.array([-0.28, 0.09, 0.001, -0.0005, -0.01])
    camera = Camera(320, 240, K, distortion)
    points = np.column_stack([rng.uniform(-0.6, 0.6, 400), rng.uniform(-0.4, 0.4, 400), np.ones(400)])
    points *= rng.uniform(1, 10, (400, 1))
    distorted, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, distortion)
    query = pixels2query(distorted[:, 0], camera, CYL, edge_fraction=0.05)
    direct = pano.rays2cylinder(points, CYL.radius, CYL.height)
    direct = np.unique(np.rint(direct).astype(int), axis=0)
    got = np.column_stack([query.rows, query.offsets])
    distance = np.abs(got[:, None, :] - direct[None, :, :]).max(axis=2).min(axis=1)
    assert distance.max() <= 1  # rounding only
    ignoring = pixels2query(distorted[:, 0], PLAIN, CYL, edge_fraction=0.05)
    off = np.abs(np.column_stack([ignoring.rows, ignoring.offsets])[:, None, :] - direct[None]).max(axis=2).min(axis=1)
    assert off.max() > 5  # without undistortion the corners are far off
