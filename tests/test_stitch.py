"""Stitching the frames of a turn in place, or of a camera rig, into one query (fleet.query.stitch_queries)."""

import math

import numpy as np
import pytest

from fleet.panorama import TWO_PI
from fleet.query import OTHER, VERTICAL, EdgeQuery, stitch_queries

WIDTH, HEIGHT = 360, 20  # one column a degree: shifts are whole columns


def known_panorama(seed: int = 0) -> set[tuple[int, int, int]]:
    """A hand-made edge panorama: (row, column, orientation) with columns in [0, W)."""
    rng = np.random.default_rng(seed)
    cells = {(int(r), int(c)) for r, c in zip(rng.integers(0, HEIGHT, 900), rng.integers(0, WIDTH, 900))}
    return {(r, c, VERTICAL if (r + c) % 3 == 0 else OTHER) for r, c in cells}


def frame_of(panorama, yaw_rad: float, half_fov_deg: int, mount_rad: float = 0.0) -> EdgeQuery:
    """What a camera whose axis looks at world yaw ``yaw_rad + mount_rad`` sees of ``panorama``:
    its edges within ``half_fov_deg`` of the axis, as offsets from the axis column."""
    axis = round(-(yaw_rad + mount_rad) * WIDTH / TWO_PI) % WIDTH
    seen = [(r, (c - axis + WIDTH // 2) % WIDTH - WIDTH // 2, o) for r, c, o in panorama]
    seen = [(r, off, o) for r, off, o in seen if -half_fov_deg <= off < half_fov_deg]
    rows, offsets, orientation = (np.array(v) for v in zip(*seen))
    return EdgeQuery(rows.astype(np.int16), offsets.astype(np.int16), 0.05, mount_rad, orientation.astype(np.uint8))


def as_panorama(query: EdgeQuery, axis_yaw_rad: float) -> set[tuple[int, int, int]]:
    """A query's edges back at their panorama columns, its reference camera looking at ``axis_yaw_rad``."""
    axis = round(-axis_yaw_rad * WIDTH / TWO_PI) % WIDTH
    return {(int(r), int((o + axis) % WIDTH), int(a)) for r, o, a in zip(query.rows, query.offsets, query.orientation)}


def test_two_frames_of_a_known_panorama_give_the_panorama_edges():
    panorama = known_panorama()
    # Two 180-degree frames, the body turned by half a turn between them.
    frames = [frame_of(panorama, 0.3, 90), frame_of(panorama, 0.3 + math.pi, 90)]
    stitched = stitch_queries(frames, [0.3, 0.3 + math.pi], WIDTH, reference=0)
    assert as_panorama(stitched, 0.3) == panorama
    assert stitched.size == len(panorama)
    assert stitched.columns_covered(WIDTH) == len({c for _, c, _ in panorama})
    assert stitched.offsets.min() >= -WIDTH // 2 and stitched.offsets.max() < WIDTH // 2


def test_the_reference_frame_keeps_its_own_offsets():
    panorama = known_panorama(1)
    frames = [frame_of(panorama, 1.0 + k * TWO_PI / 5, 35) for k in range(5)]
    yaws = [1.0 + k * TWO_PI / 5 for k in range(5)]
    stitched = stitch_queries(frames, yaws, WIDTH)  # the last frame by default
    last = frames[-1]
    own = set(zip(last.rows.tolist(), last.offsets.tolist()))
    assert own <= set(zip(stitched.rows.tolist(), stitched.offsets.tolist()))
    assert as_panorama(stitched, yaws[-1]) <= panorama


def test_a_turn_past_a_full_circle_counts_no_edge_twice():
    panorama = known_panorama(2)
    yaws = np.linspace(0.0, 2.6 * math.pi, 10)  # 468 degrees: the last frames see the first ones' edges again
    frames = [frame_of(panorama, y, 35) for y in yaws]
    stitched = stitch_queries(frames, yaws, WIDTH, reference=0)
    pixels = list(zip(stitched.rows.tolist(), (stitched.offsets % WIDTH).tolist()))
    assert len(pixels) == len(set(pixels))
    assert as_panorama(stitched, yaws[0]) == panorama


def test_a_rig_of_cameras_stitches_by_their_mounts():
    panorama = known_panorama(3)
    mounts = [0.0, TWO_PI / 3, -TWO_PI / 3]
    frames = [frame_of(panorama, -0.7, 60, mount) for mount in mounts]
    stitched = stitch_queries(frames, [-0.7] * 3, WIDTH, reference=0)
    assert as_panorama(stitched, -0.7) == panorama
    assert stitched.yaw_offset_rad == 0.0
    # Referenced to the second camera, the query reads as that camera's: its mount travels along.
    second = stitch_queries(frames, [-0.7] * 3, WIDTH, reference=1)
    assert second.yaw_offset_rad == pytest.approx(TWO_PI / 3)
    assert as_panorama(second, -0.7 + TWO_PI / 3) == panorama


def test_a_frame_below_the_edge_rule_adds_nothing():
    panorama = known_panorama(4)
    frames = [frame_of(panorama, 0.0, 35), frame_of(panorama, math.pi, 35)]
    bare = EdgeQuery(frames[1].rows, frames[1].offsets, 0.01, 0.0, frames[1].orientation)
    stitched = stitch_queries([frames[0], bare], [0.0, math.pi], WIDTH, reference=0, min_edge_fraction=0.025)
    assert stitched.size == frames[0].size
    assert stitched.edge_fraction == frames[0].edge_fraction
    with pytest.raises(ValueError, match="edge pixels"):
        stitch_queries([bare], [0.0], WIDTH, min_edge_fraction=0.025)


def test_bad_stitching_input_is_refused():
    frame = frame_of(known_panorama(), 0.0, 35)
    with pytest.raises(ValueError, match="one body yaw per frame"):
        stitch_queries([frame, frame], [0.0], WIDTH)
    with pytest.raises(ValueError, match="one body yaw per frame"):
        stitch_queries([], [], WIDTH)
    with pytest.raises(ValueError, match="finite"):
        stitch_queries([frame], [math.nan], WIDTH)


def sparse_panorama(seed: int, height: int = 100) -> set[tuple[int, int, int]]:
    """Edges on 1 % of a taller panorama: few enough that a wrong shift finds few near them."""
    rng = np.random.default_rng(seed)
    return {(int(r), int(c), OTHER) for r, c in zip(rng.integers(0, height, 400), rng.integers(0, WIDTH, 400))}


def test_aligning_a_turn_undoes_odometry_drift():
    from fleet.query import aligned_yaws

    panorama = sparse_panorama(5)
    truth = np.radians(np.arange(8) * 40.0)  # 280 degrees in 8 frames of 70: each overlaps the one before
    frames = [frame_of(panorama, y, 35) for y in truth]
    odometry = truth * 1.04 + np.radians([0, 0.5, -0.5, 0.3, 0, -0.4, 0.2, 0.6])  # 4 % scale error: 11 deg at the end
    refined = aligned_yaws(frames, odometry, WIDTH, search_deg=15.0)
    assert np.abs(np.degrees(refined - truth)).max() <= 1.0 + 1e-9  # whole columns of one degree
    assert np.abs(np.degrees(odometry - truth)).max() > 10
    stitched = stitch_queries(frames, refined, WIDTH, reference=0)
    covered = {c for _, c, _ in as_panorama(stitched, truth[0])}
    assert as_panorama(stitched, truth[0]) == {p for p in panorama if p[1] in covered}


def test_aligning_keeps_odometry_where_the_views_do_not_overlap():
    from fleet.query import aligned_yaws

    panorama = sparse_panorama(6)
    truth = np.radians([0.0, 120.0, 240.0])  # 70 degree frames 120 apart: nothing in common
    frames = [frame_of(panorama, y, 35) for y in truth]
    odometry = truth + np.radians([0.0, 3.0, -2.0])
    refined = aligned_yaws(frames, odometry, WIDTH, search_deg=10.0)
    # Without overlap a random shift can still collect a few hits, but not a clear peak.
    assert np.allclose(refined, odometry)
    assert np.allclose(aligned_yaws(frames, odometry, WIDTH, search_deg=0.0), odometry)
    with pytest.raises(ValueError, match="one body yaw per frame"):
        aligned_yaws(frames, odometry[:2], WIDTH)
    # A busy view (an edge on an eighth of the pixels) coincides with another somewhere by chance:
    # views that odometry says do not overlap are not registered at all.
    dense = [frame_of(known_panorama(8), y, 35) for y in truth]
    assert np.allclose(aligned_yaws(dense, odometry, WIDTH, search_deg=10.0), odometry)


def test_overlapping_views_a_few_columns_off_count_their_common_edges_once():
    """Odometry a couple of degrees off puts the overlap's edges a few columns apart: the seam halfway
    between the axes keeps one view's copy, so only the few columns by which a view is off can count twice."""
    panorama = known_panorama(7)
    truth = np.radians(np.arange(6) * 60.0)  # 70-degree views 60 apart: 10 degrees of overlap each
    frames = [frame_of(panorama, y, 35) for y in truth]
    believed = truth + np.radians([0.0, 2.0, -3.0, 2.0, -2.0, 3.0])
    stitched = stitch_queries(frames, believed, WIDTH, reference=0)
    both_copies = len({(r, (o + round(-b * WIDTH / TWO_PI)) % WIDTH) for f, b in zip(frames, believed)
                       for r, o in zip(f.rows.tolist(), f.offsets.tolist())})
    per_column = len(panorama) / WIDTH
    assert stitched.size <= len(panorama) + 3 * 6 * per_column * 1.5  # off by <= 3 columns at each of 6 seams
    assert both_copies - stitched.size >= 0.5 * (both_copies - len(panorama))
    exact = stitch_queries(frames, truth, WIDTH, reference=0)
    assert as_panorama(exact, truth[0]) == panorama  # and with the true yaws, all of it
