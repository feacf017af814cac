"""The simulated camera (sim_fleet._camera) and its clutter (sim_fleet._clutter).

Views of the box room (tests/conftest.py) at 160 x 120 test each option; the
small floor map tests the realistic preset against the 2.5 % edge rule.
"""

import math

import numpy as np
import pytest

from robot_agent import TooFewEdges, edge_image, edge_query
from sim_fleet import (DEFAULT_PRESET, PRESETS, Clutter, SimCamera, camera_options, map_camera,
                       reference_camera_matrix, sample_poses)
from sim_fleet._clutter import BOX, CYLINDER, SHAPE_DTYPE, robot_shapes

W, H = 160, 120
# In the box room (10 x 6 m, walls 3 m): facing the south wall from 3 m, and facing east down the room.
SOUTH = np.array([[5.0, 3.0, -math.pi / 2]])
EAST = np.array([[1.0, 3.3, 0.0]])


def camera(model, options="plain", **changes):
    return SimCamera(model, width=W, height=H, camera_matrix=reference_camera_matrix(W, H, 70.0),
                     mount_height_m=0.75, options=camera_options(options, **changes))


def edge_fraction(frames: np.ndarray) -> np.ndarray:
    return np.array([(edge_image(f, (W, H), canny_low=50.0, canny_high=110.0) > 0).mean() for f in frames])


def person(x, y, albedo=0.15):
    shape = np.zeros(1, SHAPE_DTYPE)
    shape["centre"] = (x, y, 0.0)
    shape["size"] = (0.25, 0.25, 1.7)
    shape["axis"] = (1.0, 0.0)
    shape["kind"] = CYLINDER
    shape["albedo"] = (albedo, albedo, 0.9)
    return shape


def test_frames_are_deterministic_per_seed(box_room):
    sim = camera(box_room, "realistic")
    poses = np.vstack([SOUTH, EAST])
    moving = np.array([[0.5, 0.0, 0.4], [0.0, 0.0, -0.3]])
    first = sim.render(poses, seed=4, velocities=moving)
    assert first.shape == (2, H, W) and first.dtype == np.uint8
    assert np.array_equal(first, sim.render(poses, seed=4, velocities=moving))
    assert np.array_equal(first, camera(box_room, "realistic").render(poses, seed=4, velocities=moving))
    other = sim.render(poses, seed=5, velocities=moving)
    assert not np.array_equal(first, other)


def test_plain_preset_is_the_old_camera(box_room):
    # Per-element albedo, sun, headlight and 2 grey levels of noise: no textures, lights, mirror or blur.
    sim = camera(box_room)
    assert sim.options == PRESETS["plain"]
    frame = sim.render_frames(SOUTH)
    wall = frame.images[0, 20:50, 40:120].astype(float)
    assert wall.std() < 3.0  # a bare wall, flat but for the noise
    assert frame.gain[0] == 1.0


def test_textures_add_edges_where_the_model_has_none(box_room):
    bare = edge_fraction(camera(box_room, noise_std=0.0).render(SOUTH))[0]
    tiled = edge_fraction(camera(box_room, noise_std=0.0, tile_m=0.6, joint_dark=0.5).render(SOUTH))[0]
    posters = edge_fraction(camera(box_room, noise_std=0.0, poster_density=1.0, poster_cell_m=1.5).render(SOUTH))[0]
    assert tiled > bare + 0.01 and posters > bare + 0.005
    realistic = camera(box_room, "realistic")
    untextured = camera(box_room, "realistic", tile_m=0.0, poster_density=0.0, paint=0.0, grain=0.0, speckle=0.0,
                        skirting_m=0.0, ceiling_tile_m=0.0)
    views = np.vstack([SOUTH, EAST])
    assert edge_fraction(realistic.render(views)).mean() > edge_fraction(untextured.render(views)).mean() + 0.01


def test_textures_fade_out_before_they_alias(box_room):
    # Tile joints are filtered by the pixel footprint: Canny finds them near the camera, not far away.
    tiled = camera(box_room, noise_std=0.0, tile_m=0.6, joint_dark=0.5).render(EAST)[0]
    plain = camera(box_room, noise_std=0.0).render(EAST)[0]
    extra = (edge_image(tiled, (W, H), canny_low=50.0, canny_high=110.0) > 0) & ~(
        edge_image(plain, (W, H), canny_low=50.0, canny_high=110.0) > 0)
    near, far = extra[H - 20 :, 40:120], extra[76:84, 70:110]  # the floor 1.5-2 m and 4-5 m ahead
    assert near.mean() > 0.02 and far.mean() < 0.2 * near.mean()


def test_a_person_in_front_occludes_the_wall(box_room):
    sim = camera(box_room, noise_std=0.0)
    empty = sim.render_frames(SOUTH)
    frames = sim.render_frames(SOUTH, shapes=person(5.0, 1.5))
    centre = (H // 2, W // 2)
    assert frames.surface[0][centre] == -2 and frames.mover[0, 0] == 0
    assert frames.depth[0][centre] == pytest.approx(1.5 - 0.25, abs=0.02)
    assert empty.depth[0][centre] == pytest.approx(3.0, abs=0.02)
    mask = frames.clutter_mask()[0]
    # 0.5 m wide, its axis 1.5 m away: 2 fx tan(asin(0.25 / 1.5)) = 38.6 px.
    assert abs(mask[centre[0]].sum() - 38.6) <= 2
    assert mask[centre[0], : W // 4].sum() == 0
    assert frames.images[0][centre] < empty.images[0][centre] - 30  # a dark coat on a light wall
    # Away from the person the frame is unchanged (no noise, fixed gain, matte floor).
    assert np.array_equal(frames.images[0][:, :20], empty.images[0][:, :20])
    # A camera inside a shape (the robot's own body) does not see it.
    inside = sim.render_frames(SOUTH, shapes=robot_shapes(SOUTH))
    assert np.array_equal(inside.images, empty.images)


def test_a_cart_box_is_hit_on_its_faces(box_room):
    cart = np.zeros(1, SHAPE_DTYPE)
    cart["centre"] = (5.0, 1.5, 0.0)
    cart["size"] = (0.45, 0.28, 1.0)
    cart["axis"] = (math.cos(0.3), math.sin(0.3))
    cart["kind"] = BOX
    cart["albedo"] = (0.2, 0.6, 0.25)
    frames = camera(box_room, noise_std=0.0).render_frames(SOUTH, shapes=cart)
    # The camera's centre row is at 0.75 m, below the cart's 1 m top: the cart is there, not above it.
    assert frames.surface[0, H // 2, W // 2] == -2
    assert frames.surface[0, 5, W // 2] != -2
    assert 1.1 < frames.depth[0, H // 2, W // 2] < 1.5


@pytest.mark.parametrize("option, value", [("gain_jitter", 0.3), ("noise_std", 6.0), ("shot_noise", 1.0),
                                           ("vignetting", 0.5), ("floor_reflectance", 0.2), ("light_m", 2.5)])
def test_each_sensor_and_light_option_changes_the_image(box_room, option, value):
    base = camera(box_room, noise_std=0.0)
    changed = camera(box_room, **({"noise_std": 0.0} | {option: value}))
    a = base.render(EAST, seed=1).astype(float)
    b = changed.render(EAST, seed=1).astype(float)
    assert np.abs(a - b).mean() > 1.0, option


def test_exposure_changes_between_frames(box_room):
    sim = camera(box_room, "realistic")
    frames = sim.render_frames(np.repeat(EAST, 6, axis=0), seed=2)
    assert frames.gain.std() > 0.03  # each frame its own gain
    means = frames.images.reshape(6, -1).mean(axis=1)
    assert means.max() - means.min() > 5
    steady = camera(box_room, "realistic", gain_jitter=0.0).render_frames(np.repeat(EAST, 2, axis=0), seed=2)
    # Auto exposure: the frame mean near the target grey (before the gamma curve lifts it).
    assert steady.gain[0] == pytest.approx(steady.gain[1])


def test_motion_blur_smears_along_the_motion(box_room):
    sim = camera(box_room, noise_std=0.0, exposure_s=0.05, blur_samples=8)
    still = sim.render(EAST).astype(float)[0]
    turning = sim.render(EAST, velocities=[[0.0, 0.0, 1.5]]).astype(float)[0]
    assert np.abs(still - turning).mean() > 0.5
    # A turn smears vertical edges (gradients along rows) and leaves rows' values about the same.
    def gradient(image, axis):
        return np.abs(np.diff(image, axis=axis)).sum()
    assert gradient(turning, 1) < 0.8 * gradient(still, 1)
    assert np.array_equal(sim.render(EAST, velocities=[[0.0, 0.0, 0.0]])[0], still)


def test_supersampling_keeps_the_picture(box_room):
    one = camera(box_room, noise_std=0.0).render(EAST).astype(float)
    four = camera(box_room, noise_std=0.0, supersample=3).render(EAST).astype(float)
    assert np.abs(one - four).mean() < 4.0
    assert not np.array_equal(one, four)


def test_unknown_options_are_refused():
    with pytest.raises(ValueError, match="unknown camera preset"):
        camera_options("glossy")
    with pytest.raises(TypeError):
        camera_options("plain", shininess=1.0)


def test_clutter_walks_the_drivable_floor_deterministically(small_floor):
    occupancy = small_floor.occupancy
    clutter = Clutter(occupancy, people=6, carts=2, seed=3)
    again = Clutter(occupancy, people=6, carts=2, seed=3)
    times = [0.0, 30.0, 7.5, 120.0, 31.0]  # any order
    for t in times:
        states = clutter.at(t)
        assert [s.as_dict() for s in states] == [s.as_dict() for s in again.at(t)]
        xy = np.array([[s.x, s.y] for s in states])
        assert np.all(occupancy.code_at(xy) == occupancy.DRIVABLE)
    assert [s.kind for s in clutter.at(0)] == ["person"] * 6 + ["cart"] * 2
    start = np.array([[s.x, s.y] for s in clutter.at(0.0)])
    later = np.array([[s.x, s.y] for s in clutter.at(60.0)])
    moved = np.linalg.norm(later - start, axis=1)
    assert np.sum(moved > 0.5) >= 6
    step = np.array([[s.x, s.y] for s in clutter.at(61.0)])
    assert np.all(np.linalg.norm(step - later, axis=1) <= 1.4 + 1e-6)  # no faster than a brisk walk
    other = Clutter(occupancy, people=6, carts=2, seed=4).at(0.0)
    assert [s.x for s in other] != [s.x for s in clutter.at(0.0)]


def clear_view(occupancy, people, distance_m: float = 2.0):
    """The first person (index, camera pose) seen from ``distance_m`` away over drivable floor, or None."""
    for index, person_state in enumerate(people):
        target = np.array([person_state.x, person_state.y])
        for yaw in np.linspace(-math.pi, math.pi, 24, endpoint=False):
            eye = target - distance_m * np.array([math.cos(yaw), math.sin(yaw)])
            line = eye + np.linspace(0.0, 1.0, 40)[:, None] * (target - eye)
            if np.all(occupancy.drivable_at(line)):
                return index, np.array([*eye, yaw])
    return None


def test_rendered_clutter_is_reported_as_ground_truth(small_floor):
    clutter = Clutter(small_floor.occupancy, people=4, carts=0, seed=1)
    _, sim = map_camera(small_floor, clutter=clutter)
    people = clutter.at(10.0)
    # The scene is seeded: some person has a clear view at 2 m (a changed scene must not skip the test).
    view = clear_view(small_floor.occupancy, people)
    assert view is not None, "no person of the seeded clutter has a clear view at 2 m"
    index, pose = view
    target = people[index]
    frames = sim.render_frames(pose[None], t=10.0)
    mask = frames.clutter_mask()[0]
    seen = {int(frames.mover[0, -2 - k]) for k in np.unique(frames.surface[0][mask])}
    assert index in seen
    record = frames.shapes[0][list(frames.mover[0]).index(index)]
    assert tuple(record["centre"][:2]) == pytest.approx((target.x, target.y), abs=1e-4)


def test_map_camera_uses_the_default_preset(small_floor):
    camera_model, sim = map_camera(small_floor)
    assert DEFAULT_PRESET == "realistic" and sim.options == PRESETS[DEFAULT_PRESET] and sim.clutter is None
    assert (camera_model.width, camera_model.height) == (sim.width, sim.height)


def test_realistic_frames_pass_the_edge_rule(small_floor):
    """Measured on the small floor (64 x 48, 60 poses, moving, 12 people and 3 carts): realistic frames
    pass the 2.5 % rule at 88 % (seed 7; seeds 8 and 9: 95 %, 88 %), plain ones at 83 % (87 %, 77 %)."""
    camera_model, sim = map_camera(small_floor, options="realistic", clutter=(12, 3))
    rng = np.random.default_rng(7)
    poses = sample_poses(small_floor.occupancy, 60, rng)
    motion = np.column_stack([rng.uniform(0, 1, 60), np.zeros(60), rng.normal(0, 0.4, 60)])
    frames = sim.render(poses, seed=7, t=np.arange(60) * 7.0, velocities=motion)
    passed = 0
    for frame in frames:
        try:
            edge_query(frame, camera_model, small_floor.cylinder)
            passed += 1
        except TooFewEdges:
            pass
    assert passed / len(frames) >= 0.8
