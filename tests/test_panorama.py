"""Cylinder geometry: the paper's equations and the conventions of fleet/panorama.py's docstring."""

import math

import numpy as np
import pytest

from fleet import panorama as pano


@pytest.fixture
def cylinder():
    return pano.Cylinder.from_camera(320, 240, math.radians(70.0))


def test_reference_camera_numbers(cylinder):
    # Eq. 4, 12, 13 for the 320 x 240, 70 degree camera; Eq. 5-6, 10 for its query panorama.
    assert cylinder.reference_radius == pytest.approx(320 / (2 * math.sin(math.radians(35))))
    assert cylinder.reference_radius == pytest.approx(278.951, abs=1e-3)
    assert cylinder.width == 1752
    assert cylinder.radius == pytest.approx(1752 / (2 * math.pi))
    assert cylinder.height == 240
    assert cylinder.alpha == pytest.approx(cylinder.reference_radius / cylinder.radius)
    w_pq = pano.query_panorama_width(math.radians(70), cylinder.reference_radius)
    assert w_pq == int(math.radians(70) * cylinder.reference_radius) == 340
    assert pano.query_panorama_radius(w_pq, math.radians(70)) == pytest.approx(340 / math.radians(70))
    # Eq. 3: the chosen radius lies at the outer end of the range that keeps distortion small.
    f = pano.focal_length(320, math.radians(70))
    assert f <= cylinder.reference_radius
    with pytest.raises(ValueError):
        pano.reference_radius(320, math.pi)


def test_column_and_yaw_conventions(cylinder):
    w = cylinder.width
    assert pano.yaw2column(0.0, w) == 0.0
    # Counter-clockwise yaw moves the optical axis to smaller columns (columns grow clockwise).
    assert pano.yaw2column(math.pi / 2, w) == pytest.approx(3 * w / 4)
    assert pano.yaw2column(-math.pi / 2, w) == pytest.approx(w / 4)
    c = np.linspace(0, w - 1, 50)
    np.testing.assert_allclose(pano.azimuth2column(pano.column2azimuth(c, w), w), c, atol=1e-9)
    r = np.linspace(0, 239, 50)
    np.testing.assert_allclose(pano.height2row(pano.row2height(r, 240), 240), r)
    assert pano.row2height(0, 240) == -119.5  # the top row looks up


def _random_scene(rng, n):
    position = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0.3, 1.5)])
    yaw = rng.uniform(-math.pi, math.pi)
    pitch = rng.uniform(-0.15, 0.15)
    rotation = pano.camera_rotation(yaw, pitch)
    # Points in front of the camera, inside its field of view.
    cam = np.column_stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n), np.ones(n)])
    cam *= rng.uniform(0.5, 20.0, (n, 1))
    return position, yaw, pitch, cam @ rotation.T + position


def test_query_projection_matches_direct_cylinder_ray(cylinder):
    """A point seen through a pinhole camera and projected onto the cylinder lands where
    the cylinder's own ray through that point lands, within 0.5 px, over many poses."""
    rng = np.random.default_rng(7)
    k = pano.intrinsics(320, 240, math.radians(70))
    worst = 0.0
    for _ in range(200):
        position, yaw, pitch, points = _random_scene(rng, 64)
        pixels = pano.camera2pixels(pano.world2camera(points, position, pano.camera_rotation(yaw, pitch)), k)
        inside = (pixels[:, 0] > -0.5) & (pixels[:, 0] < 319.5) & (pixels[:, 1] > -0.5) & (pixels[:, 1] < 239.5)
        query = pano.pixels2cylinder(pixels[inside], k, cylinder, pitch_rad=pitch)
        query[:, 1] = np.mod(query[:, 1] + pano.yaw2column(yaw, cylinder.width), cylinder.width)
        direct = pano.world2cylinder(points[inside], position, cylinder)
        dc = np.abs(query[:, 1] - direct[:, 1])
        dc = np.minimum(dc, cylinder.width - dc)  # the seam
        worst = max(worst, float(np.max(np.hypot(query[:, 0] - direct[:, 0], dc))))
    assert worst < 0.5
    assert worst < 1e-6  # the forms are exact, not approximations


def test_projection_directions(cylinder):
    k = pano.intrinsics(320, 240, math.radians(70))
    centre, right, up = pano.pixels2cylinder(np.array([[159.5, 119.5], [300.0, 119.5], [159.5, 10.0]]), k, cylinder)
    assert centre == pytest.approx([119.5, 0.0])
    assert right[1] > 0 and right[0] == pytest.approx(119.5)  # right of the axis: larger columns
    assert up[0] < 119.5 and up[1] == pytest.approx(0.0)  # up in the image: smaller rows
    # The image edges touch the cylinder (Eq. 2/4): a 70 degree image spans 35 degrees each side.
    edge = pano.pixels2cylinder(np.array([[-0.5, 119.5]]), k, cylinder)[0]
    assert edge[1] == pytest.approx(-cylinder.radius * math.radians(35.0))


def test_basic_views_cover_the_panorama(cylinder):
    """Eq. 11-17: every panorama pixel takes a basic-view pixel that looks the same way (< 1 px)."""
    width, height, k = pano.basic_view_camera(cylinder)
    assert width >= math.sqrt(2) * cylinder.radius  # Eq. 14
    yaws = pano.basic_view_yaws()
    # Encode each view pixel's index so the panorama tells which pixel it sampled.
    views = np.arange(4 * height * width, dtype=np.int64).reshape(4, height, width)
    sampled = pano.basic_views2panorama(views, cylinder)
    view, rest = np.divmod(sampled, height * width)
    v, u = np.divmod(rest, width)
    rows, cols = np.meshgrid(np.arange(cylinder.height), np.arange(cylinder.width), indexing="ij")
    rays = pano.pixels2rays(np.column_stack([u.ravel(), v.ravel()]), k)
    rotations = np.stack([pano.camera_rotation(y) for y in yaws])
    world = np.einsum("nij,nj->ni", rotations[view.ravel()], rays)
    landed = pano.world2cylinder(world, np.zeros(3), cylinder)
    dc = np.abs(landed[:, 1] - cols.ravel())
    dc = np.minimum(dc, cylinder.width - dc)
    err = np.hypot(landed[:, 0] - rows.ravel(), dc)
    assert err.max() < 1.0
    assert np.bincount(view.ravel(), minlength=4).min() >= cylinder.width // 4 * cylinder.height - cylinder.height


def test_cylinder_directions_are_unit_and_match_columns(cylinder):
    d = pano.cylinder_directions(cylinder)
    assert d.shape == (240, 1752, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    back = pano.world2cylinder(d.reshape(-1, 3), np.zeros(3), cylinder).reshape(240, 1752, 2)
    rows, cols = np.meshgrid(np.arange(240), np.arange(1752), indexing="ij")
    np.testing.assert_allclose(back[..., 0], rows, atol=1e-9)
    dc = np.abs(back[..., 1] - cols)
    assert np.minimum(dc, 1752 - dc).max() < 1e-9


def test_planar_pose_algebra():
    """compose, invert and relative agree with each other and with a rotation matrix's algebra."""
    from fleet.panorama import compose_pose, invert_pose, relative_pose, wrap_angle

    rng = np.random.default_rng(3)
    for _ in range(50):
        a, b = rng.uniform([-10, -10, -4], [10, 10, 4], (2, 3))
        assert np.allclose(compose_pose(a, invert_pose(a)), 0.0, atol=1e-12)
        assert np.allclose(relative_pose(a, compose_pose(a, b)), [b[0], b[1], wrap_angle(b[2])], atol=1e-9)
        ca, sa = np.cos(a[2]), np.sin(a[2])
        world = np.array([[ca, -sa], [sa, ca]]) @ b[:2] + a[:2]
        assert np.allclose(compose_pose(a, b)[:2], world, atol=1e-12)
