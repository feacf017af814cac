"""Warp rendering: edges where surfaces change, gradient dilation, the two template paths."""

import math

import numpy as np
import pytest

from fleet import panorama as pano
from fleet.config import load_config
from map_builder import PanoramaRenderer, RayCaster, render_view_edges
from map_builder._render import dilation_values

from conftest import warp_devices


def _within(a: np.ndarray, b: np.ndarray, *, wrap: bool) -> float:
    """Fraction of a's set pixels with a set pixel of b within 1 px (8-neighbourhood)."""
    near = np.zeros_like(b, dtype=bool)
    padded = np.pad(b.astype(bool), ((1, 1), (0, 0)))
    for dr in (-1, 0, 1):
        rows = padded[1 + dr : 1 + dr + b.shape[0]]
        for dc in (-1, 0, 1):
            shifted = np.roll(rows, dc, axis=1)
            if not wrap and dc:
                shifted[:, 0 if dc > 0 else -1] = False
            near |= shifted
    return float(near[a.astype(bool)].mean())


def _paths(model, xy, config, device):
    cylinder = pano.Cylinder.from_camera(config.camera.width, config.camera.height, math.radians(config.camera.hfov_deg))
    renderer = PanoramaRenderer(model, cylinder, camera_height_m=config.camera.mount_height_m, config=config.map, device=device)
    direct = renderer.edges(np.array([xy]))[0]
    width, height, k = pano.basic_view_camera(cylinder)
    eye = np.array([xy[0], xy[1], model.floor_z + config.camera.mount_height_m])
    views = np.stack([
        render_view_edges(renderer.caster, eye, pano.camera_rotation(yaw), k, width, height, config=config.map)
        for yaw in pano.basic_view_yaws()
    ])
    return direct, pano.basic_views2panorama(views, cylinder)


@pytest.mark.parametrize("xy", [(5.0, 3.0), (1.3, 4.7), (12.0, 1.5)])
def test_four_basic_views_agree_with_the_direct_cylinder_render(box_room, device, xy):
    config = load_config()
    direct, from_views = _paths(box_room, xy, config, device)
    assert direct.sum() > 2000 and from_views.sum() > 2000
    assert _within(from_views, direct, wrap=True) >= 0.95
    assert _within(direct, from_views, wrap=True) >= 0.95


def test_floor_wall_edge_lies_at_the_predicted_row(box_room, device):
    """Standing at (5, 3), the wall at y = -0 straight to the right (azimuth -90 degrees)
    meets the floor 3 m away: the edge row follows from the elevation atan(-h / 3)."""
    config = load_config()
    cylinder = pano.Cylinder.from_camera(320, 240, math.radians(70))
    renderer = PanoramaRenderer(box_room, cylinder, camera_height_m=0.75, config=config.map, device=device)
    edges = renderer.edges(np.array([[5.0, 3.0]]))[0]
    column = int(round(pano.azimuth2column(-math.pi / 2, cylinder.width)))
    expected_row = pano.height2row(cylinder.radius * 0.75 / 3.0, cylinder.height)
    lower = np.flatnonzero(edges[120:, column]) + 120
    assert len(lower) >= 1
    assert np.min(np.abs(lower - expected_row)) <= 1.0
    # From (1.5, 1.0), column 0 looks along +x at the partition face 8.44 m away: there the
    # panorama sees both the floor junction (0.75 m below the eye) and the ceiling (2.25 m above).
    edges = renderer.edges(np.array([[1.5, 1.0]]))[0]
    rows = np.flatnonzero(edges[:, 0])
    for drop in (0.75, -2.25):
        expected = pano.height2row(cylinder.radius * drop / 8.44, cylinder.height)
        assert np.min(np.abs(rows - expected)) <= 1.0


def test_no_seam_at_column_zero(box_room, device):
    """Column 0 looks at the east wall: no vertical edge may appear at the seam."""
    config = load_config()
    cylinder = pano.Cylinder.from_camera(320, 240, math.radians(70))
    renderer = PanoramaRenderer(box_room, cylinder, camera_height_m=0.75, config=config.map, device=device)
    edges = renderer.edges(np.array([[5.0, 3.0]]))[0]  # +x looks through the doorway? no: at y=3 it does
    edges_b = renderer.edges(np.array([[5.0, 1.0]]))[0]  # +x looks at the partition wall, plain
    for e in (edges, edges_b):
        seam = e[:, [-2, -1, 0, 1]].sum(axis=0)
        away = e[:, 100:104].sum(axis=0)
        assert seam.max() <= max(away.max(), 4)


def test_dilation_values_are_table_one():
    values = dilation_values(5, 30)
    assert values[0] == 255 and values[25] == 30 and len(values) == 26  # 5 px away: 30
    assert values[1] == 210 and values[4] == 165  # linear in the distance
    assert np.all(np.diff(values) <= 0)


def _reference_dilation(edges: np.ndarray, radius: int, floor: int) -> np.ndarray:
    """Brute force: 255 - (255 - floor) * d / radius at the Euclidean distance d to the nearest edge."""
    h, w = edges.shape
    out = np.zeros((h, w), np.int32)
    er, ec = np.nonzero(edges)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    best = np.full((h, w), np.inf)
    for r, c in zip(er, ec):
        dc = np.abs(cols - c)
        dc = np.minimum(dc, w - dc)  # the seam wraps
        best = np.minimum(best, np.hypot(rows - r, dc))
    inside = best <= radius
    out[inside] = np.rint(255 - (255 - floor) * best[inside] / radius)
    return out.astype(np.uint8)


def test_dilation_matches_reference(box_room, device):
    config = load_config()
    caster = RayCaster(box_room, device=device)
    import warp as wp

    rng = np.random.default_rng(3)
    edges = (rng.random((2, 40, 90)) < 0.01).astype(np.uint8)
    edges[0, 20, 0] = 1  # on the seam
    edges[1, :, :] = 0
    edges[1, 0, 89] = 1
    got = caster.dilate(wp.array(edges, dtype=wp.uint8, device=caster.device), config=config.map, wrap_columns=True).numpy()
    for b in range(2):
        np.testing.assert_array_equal(got[b], _reference_dilation(edges[b], 5, 30))
    assert got[1, 0, 0] == 210 and got[1, 0, 84] == 30 and got[1, 0, 83] == 0


@pytest.mark.skipif("cpu" not in warp_devices(), reason="this Warp has no CPU compiler")
def test_templates_on_cpu_threads_equal_single_batch(box_room):
    """Splitting a batch over CPU threads gives the same bytes as one template at a time."""
    config = load_config("test-small")
    cylinder = pano.Cylinder.from_camera(64, 48, math.radians(70))
    renderer = PanoramaRenderer(box_room, cylinder, camera_height_m=0.75, config=config.map, device="cpu")
    xy = np.array([[2.0, 2.0], [5.0, 3.0], [8.0, 1.0], [12.0, 4.0], [1.0, 5.0]])
    batch = renderer.templates(xy)
    single = np.stack([renderer.templates(p[None])[0] for p in xy])
    np.testing.assert_array_equal(batch, single)
    assert batch.dtype == np.uint8 and batch.shape == (5, 48, 350)
    assert len(np.unique(batch)) > 3  # the gradient, not a binary mask


def _room_with_embedded_column():
    """A 6 x 4 x 3 m room whose 0.4 m column sits in the south wall, its face in the wall's face (y = 0)."""
    import trimesh

    from map_builder import Element
    from map_builder._model import merge_parts

    parts = []
    for name, kind, extents, centre in [
        ("floor", "floor", (6.4, 4.4, 0.2), (3.0, 2.0, -0.1)),
        ("ceiling", "ceiling", (6.4, 4.4, 0.2), (3.0, 2.0, 3.1)),
        ("south", "wall", (6.4, 0.2, 3.0), (3.0, -0.1, 1.5)),
        ("north", "wall", (6.4, 0.2, 3.0), (3.0, 4.1, 1.5)),
        ("west", "wall", (0.2, 4.0, 3.0), (-0.1, 2.0, 1.5)),
        ("east", "wall", (0.2, 4.0, 3.0), (6.1, 2.0, 1.5)),
        ("column", "pillar", (0.4, 0.15, 3.0), (3.0, -0.075, 1.5)),  # y -0.15 .. 0: inside the wall
    ]:
        mesh = trimesh.creation.box(extents=extents)
        mesh.apply_translation(centre)
        parts.append((Element(name, kind), mesh.vertices, mesh.faces))
    return merge_parts(parts, source="test:embedded-column", source_sha256="0" * 64)


def test_coincident_faces_of_two_kinds_render_as_one_surface_not_noise(device):
    """A column's face in a wall's face: each ray used to hit either at random, a patch of edge noise
    (the built-in floor's pillars made such patches, and those templates won every global search).
    Now the smaller element is in front: its outline is an edge, its inside is quiet."""
    from map_builder import separate_coincident_faces

    model = _room_with_embedded_column()
    config = load_config()
    cylinder = pano.Cylinder.from_camera(320, 240, math.radians(70))
    renderer = PanoramaRenderer(model, cylinder, camera_height_m=0.75, config=config.map, device=device)
    edges = renderer.edges(np.array([[3.0, 0.6]]))[0]  # 0.6 m in front of the column
    centre = int(round(pano.azimuth2column(-math.pi / 2, cylinder.width)))
    half = int(round(cylinder.width * math.atan(0.2 / 0.6) / (2 * math.pi)))  # the column's half width
    band = edges[60:180]  # the column's face fills these rows; the floor and ceiling junctions lie outside
    inside = band[:, centre - half + 3 : centre + half - 2]
    assert inside.mean() < 0.002, f"{inside.mean():.3f} of the column's inside are edges"
    for side in (centre - half, centre + half):
        assert band[:, side - 2 : side + 3].any(axis=1).mean() > 0.95  # its outline, on every row

    separated = separate_coincident_faces(model)
    np.testing.assert_array_equal(separated.face_element, model.face_element)
    assert np.abs(separated.vertices - model.vertices[np.unique(model.faces.ravel())].mean(axis=0)).max() < 100
    column = model.elements.index(next(e for e in model.elements if e.name == "column"))
    wall = model.elements.index(next(e for e in model.elements if e.name == "south"))
    front = {}
    for element in (column, wall):
        corners = separated.faces[separated.face_element == element].ravel()
        front[element] = separated.vertices[corners, 1].max()  # the face toward the room
    assert 0 < front[column] - front[wall] <= 0.005  # the column in front, by millimetres
