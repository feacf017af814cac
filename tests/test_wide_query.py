"""Queries of any width, one frame to a full turn (fleet.query.stitch_queries), matched exactly.

A stitched query's offsets span up to the whole panorama, wrapped into [-W/2, W/2). Whatever its
width, global search by branch and bound must give brute force's best score and the same distinct
places down to the threshold it promises (``keep_ratio`` of the best), a narrowed window the
numpy maximum over its templates and shifts, and scores stay in [0, 1]: a full panorama of a
template's own edges scores exactly 1 on that template at its yaw, each pixel counted once.
"""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from fleet.mapdb import MapWriter, Occupancy, open_map
from fleet.panorama import Cylinder, column2yaw
from fleet.query import ANY_ORIENTATION, OTHER, VERTICAL, EdgeQuery, SearchWindow, stitch_queries
from matcher_worker import Matcher, orientation_channels, score_reference
from matcher_worker._store import two_bit_levels

HALF_FOV_DEG = 35.0  # the 70 degree camera
# (frames, degrees between them): one frame, half a turn, a full turn, a turn past 360 degrees.
TURNS = {"1 frame": (1, 0.0), "180 deg": (3, 55.0), "full turn": (6, 60.0), "416 deg": (8, 52.0)}


@pytest.fixture(scope="module")
def floor(request, tmp_path_factory):
    """The built-in floor at the 64 x 48 test camera on a 0.8 m grid (797 templates, W = 350): the
    session's shared build, or on a GPU machine whose Warp has no CPU compiler, one built there."""
    wp.init()
    if wp.is_cpu_available():
        return request.getfixturevalue("small_floor")
    out = tmp_path_factory.mktemp("maps") / "small-floor"
    subprocess.run([sys.executable, "-m", "fleet.cli", "-q", "-c", "test-small", "map", "build", "--grid", "0.8",
                    "--device", "cuda:0", "--out", str(out), "--no-progress"], check=True, timeout=300,
                   cwd=Path(__file__).resolve().parents[1])
    return open_map(out)


_MATCHERS: dict = {}


def matcher(db, device, *, search="bound", score="oriented", bits=8) -> Matcher:
    """One Matcher per map, device and options for the whole module (their upload is the slow part)."""
    key = (db.map_id, str(db.path), device, search, score, bits)
    if key not in _MATCHERS:
        _MATCHERS[key] = Matcher(db, device=device, global_search=search, score=score, bits=bits)
    return _MATCHERS[key]


def scored_values(db, score: str, bits: int, templates) -> np.ndarray:
    """The values the matcher scores, per template: (n, H, W) or, for the oriented score, (n, H, W, 2)."""
    values = np.asarray(db.templates[np.asarray(templates)])
    if score == "oriented":
        values = orientation_channels(values).reshape(*values.shape, 2)
    if bits == 2:
        sample = np.asarray(db.templates)[np.linspace(0, db.template_count - 1, min(db.template_count, 64)).astype(int)]
        levels, code_of_value = two_bit_levels(np.bincount(sample.ravel(), minlength=256))
        values = levels[code_of_value[values]]
    return values


def own_edges(db, template: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A template's own edge pixels (its value 255): rows, columns, and the orientation that scores
    255 in the oriented store (the channel that holds it, or either where both do)."""
    values = np.asarray(db.templates[template])
    rows, cols = np.nonzero(values == 255)
    split = orientation_channels(values[None])[0].reshape(*values.shape, 2)[rows, cols] == 255
    orientation = np.select([split[:, 0] & ~split[:, 1], split[:, 1] & ~split[:, 0]], [VERTICAL, OTHER],
                            ANY_ORIENTATION)
    return rows, cols, orientation.astype(np.uint8)


def view(edges, axis: int, width: int) -> EdgeQuery:
    """What a 70 degree camera with its optical axis at panorama column ``axis`` sees of ``edges``."""
    rows, cols, orientation = edges
    half = round(HALF_FOV_DEG / 360.0 * width)
    offsets = (cols - axis + width // 2) % width - width // 2
    seen = np.abs(offsets) <= half
    return EdgeQuery(rows[seen].astype(np.int16), offsets[seen].astype(np.int16), 0.05, 0.0, orientation[seen])


def turn(edges, axis: int, width: int, frames: int, step_deg: float) -> tuple[EdgeQuery, int]:
    """A turn in place of ``frames`` views ``step_deg`` apart, stitched, ending at column ``axis``:
    the query and its reference frame's axis column."""
    step = round(step_deg / 360.0 * width)
    axes = [(axis - (frames - 1 - k) * step) % width for k in range(frames)]
    yaws = [float(column2yaw(a, width)) for a in axes]
    return stitch_queries([view(edges, a, width) for a in axes], yaws, width), axes[-1]


def numpy_best(values: np.ndarray, query: EdgeQuery, columns) -> int:
    """The highest exact score of ``query`` over ``values``' templates and ``columns``, by the numpy reference."""
    orientation = query.orientations() if values.ndim == 4 else None
    return max(int(score_reference(v, query.rows, query.offsets, columns, orientation=orientation).max())
               for v in values)


def assert_exact(fast, slow, query: EdgeQuery, values: np.ndarray, full: int, keep_ratio: float):
    """Branch and bound against brute force on one query: the same best score (a tie may pick
    another template or shift of that score), which the numpy reference confirms at bound's pose,
    and the same distinct places down to ``keep_ratio`` of the best."""
    assert fast.status == slow.status == "ok"
    assert fast.best.score == slow.best.score
    at = score_reference(values[fast.best.template], query.rows, query.offsets, [fast.best.column],
                         orientation=query.orientations() if values.ndim == 4 else None)[0]
    assert at == round(slow.best.score * full * query.size)
    above = [(h.template, h.score) for h in slow.hypotheses if h.score >= keep_ratio * slow.best.score]
    assert [(h.template, h.score) for h in fast.hypotheses][: len(above)] == above
    for result in (fast, slow):
        assert all(0.0 <= h.score <= 1.0 for h in result.hypotheses)
        assert all(0.0 <= h.p_right <= 1.0 for h in result.hypotheses)
        assert result.ambiguity >= 0.0 and np.isfinite(result.covariance).all()


def rich_templates(db, count: int, rng) -> list[int]:
    """``count`` templates, at random, among those with more edge pixels than the median."""
    edges = (np.asarray(db.templates) == 255).sum(axis=(1, 2))
    return [int(t) for t in rng.choice(np.flatnonzero(edges > np.median(edges)), count, replace=False)]


@pytest.mark.parametrize("score", ["oriented", "paper"])
def test_a_full_turn_of_a_templates_own_edges_scores_one_at_its_yaw(floor, device, score):
    """Eight views 52 degrees apart (416 degrees: the last ones see the first ones' edges again)
    stitch to every edge pixel of the template exactly once; it scores 1.0 there, at the reference
    frame's yaw, by branch and bound, by brute force and in a narrowed window."""
    db, width = floor, floor.cylinder.width
    rng = np.random.default_rng(7)
    bound, brute = matcher(db, device, score=score), matcher(db, device, search="brute", score=score)
    for template in rich_templates(db, 2, rng):
        edges = own_edges(db, template)
        query, axis = turn(edges, int(rng.integers(width)), width, *TURNS["416 deg"])
        pixels = set(zip(query.rows.tolist(), (query.offsets.astype(int) + axis) % width))
        assert query.size == len(edges[0]) == len(pixels)  # every edge pixel, none twice
        assert pixels == set(zip(edges[0].tolist(), edges[1].tolist()))
        assert query.offsets.min() >= -width // 2 and query.offsets.max() < width // 2
        x, y = db.positions[template]
        window = SearchWindow(x, y, float(column2yaw(axis, width)), 0.5, 0.15)
        (fast,), (slow,), (narrowed,) = bound.match([query]), brute.match([query]), bound.match([query], [window])
        for result in (fast, slow, narrowed):
            assert (result.best.template, result.best.column) == (template, axis)
            assert result.best.score == 1.0
            assert all(h.score <= 1.0 for h in result.hypotheses)
            assert 0.0 <= result.features["corrected"] <= 1.0


def neighbour_queries(db, rng, *, kinds=TURNS) -> list[tuple[str, EdgeQuery]]:
    """Per width in ``kinds``, a turn ending at one yaw of the edges of a template seen from the
    next one (a grid step away, so that no template matches perfectly), and a rear view across the
    query's own seam: every edge within 30 degrees of the back of a full turn's reference camera."""
    width = db.cylinder.width
    edges = own_edges(db, min(rich_templates(db, 1, rng)[0] + 1, db.template_count - 1))
    axis = int(rng.integers(width))
    out = [(name, turn(edges, axis, width, frames, step)[0]) for name, (frames, step) in kinds.items()]
    # The reference camera's back towards the template's busiest 20 degrees: edges on both sides of +-W/2.
    behind = own_edges(db, min(rich_templates(db, 1, rng)[0] + 1, db.template_count - 1))
    counts = np.bincount(behind[1], minlength=width).astype(float)
    span = round(10 / 360 * width)
    busiest = int(np.argmax(np.convolve(np.tile(counts, 3), np.ones(2 * span + 1), mode="same")[width : 2 * width]))
    full, _ = turn(behind, (busiest + width // 2) % width, width, *TURNS["full turn"])
    rear = np.abs(full.offsets.astype(int)) >= width // 2 - round(30 / 360 * width)
    back = EdgeQuery(full.rows[rear], full.offsets[rear], 0.05, 0.0, full.orientation[rear])
    assert back.offsets.min() < -width // 2 + 10 < width // 2 - 10 < back.offsets.max()  # both sides of the seam
    out.append(("rear seam", back))
    return out


@pytest.mark.parametrize("score,bits", [("oriented", 8), ("paper", 8), ("oriented", 2)])
def test_bound_search_equals_brute_force_at_every_width(floor, device, score, bits):
    """One frame, 180 degrees, a full turn, a turn past 360 degrees and a view across the seam at
    +-W/2: the best score and the distinct places above keep_ratio of it (0.9 by default, and 0.7)
    equal brute force's; a narrowed window equals the numpy maximum over its templates and shifts."""
    db, width = floor, floor.cylinder.width
    rng = np.random.default_rng(11)
    named = neighbour_queries(db, rng)
    queries = [q for _, q in named]
    sizes = [q.size for q in queries[:4]]
    assert sizes == sorted(sizes) and sizes[2] > 4 * sizes[0]  # the wider the turn, the more edges
    bound = matcher(db, device, score=score, bits=bits)
    brute = matcher(db, device, search="brute", score=score, bits=bits)
    full = bound.store.full_value
    slow = brute.match(queries)
    values = scored_values(db, score, bits, np.arange(db.template_count))
    for keep_ratio in (0.9, 0.7):
        for (name, query), fast, ranked in zip(named, bound.match(queries, keep_ratio=keep_ratio), slow):
            assert_exact(fast, ranked, query, values, full, keep_ratio)
    # Narrowed: around the best place's yaw, turned a little; brute force over the window, by numpy.
    for (name, query), ranked in zip(named, slow):
        best = ranked.best
        window = SearchWindow(best.x + 0.3, best.y - 0.2, best.yaw + 0.05, 0.9, 0.2)
        (narrowed,) = bound.match([query], [window])
        chosen = np.flatnonzero(window.template_mask(db.positions))
        first, count = window.shift_range(width)
        expected = numpy_best(values[chosen], query, (first + np.arange(count)) % width)
        assert narrowed.status == "ok" and narrowed.templates_scored == len(chosen)
        assert round(narrowed.best.score * full * query.size) == expected, name
        assert 0.0 <= narrowed.best.score <= 1.0


def test_unwrapped_offsets_score_as_their_wrapped_pixels(floor, device):
    """A client may send a wide query's offsets anywhere in (-W, W) (the worker admits them): the
    same pixels, unwrapped, score exactly as wrapped, by either search and in a window."""
    db, width = floor, floor.cylinder.width
    rng = np.random.default_rng(3)
    (_, wrapped), (_, past) = neighbour_queries(db, rng, kinds={k: TURNS[k] for k in ("full turn", "416 deg")})[:2]
    queries = [wrapped, past]
    unwrapped = [EdgeQuery(q.rows, np.where(q.offsets < 0, q.offsets.astype(int) + width, q.offsets).astype(np.int16),
                           q.edge_fraction, q.yaw_offset_rad, q.orientation) for q in queries]
    assert all(q.offsets.min() >= 0 and q.offsets.max() < width for q in unwrapped)
    window = [SearchWindow(*db.positions[db.template_count // 2], 0.4, 2.0, 0.3)] * 2
    for search in ("bound", "brute"):
        m = matcher(db, device, search=search)
        for a, b in zip(m.match(queries) + m.match(queries, window), m.match(unwrapped) + m.match(unwrapped, window)):
            assert [(h.template, h.column, h.score) for h in a.hypotheses] == \
                [(h.template, h.column, h.score) for h in b.hypotheses]


def test_camera_turns_match_exactly_and_a_full_turn_finds_the_place(floor, device):
    """Simulated frames (the sim camera, robot_agent.edge_query) of a turn in place at a few poses:
    by branch and bound as by brute force at every width, and the full turn's fix is right at each
    (a single frame's was at one of the three when this was written)."""
    from robot_agent import edge_query
    from sim_fleet import map_camera

    db, width = floor, floor.cylinder.width
    camera, sim = map_camera(db, device=device, options="plain")
    bound, brute = matcher(db, device), matcher(db, device, search="brute")
    values = scored_values(db, "oriented", 8, np.arange(db.template_count))
    rng = np.random.default_rng(5)
    right = {name: 0 for name in TURNS}
    poses = db.positions[rich_templates(db, 3, rng)] + rng.uniform(-0.2, 0.2, (3, 2))
    for (x, y), last in zip(poses, rng.uniform(-math.pi, math.pi, len(poses))):
        named = []
        for name, (frames, step) in TURNS.items():
            yaws = last - np.radians(step) * np.arange(frames)[::-1]
            shots = sim.render(np.column_stack([np.full(frames, x), np.full(frames, y), yaws]), seed=1)
            parts = [edge_query(f, camera, db.cylinder, min_edge_fraction=0.0) for f in shots]
            # Odometry's yaws, about a degree off: the views land a column or so from each other.
            named.append((name, stitch_queries(parts, yaws + np.radians(rng.normal(0.0, 1.0, frames)), width)))
        queries = [q for _, q in named]
        assert queries[2].columns_covered(width) > 2 * queries[0].columns_covered(width)
        for (name, query), fast, slow in zip(named, bound.match(queries), brute.match(queries)):
            assert_exact(fast, slow, query, values, bound.store.full_value, 0.9)
            yaw_error = abs((fast.best.yaw - last + math.pi) % (2 * math.pi) - math.pi)
            right[name] += math.hypot(fast.best.x - x, fast.best.y - y) <= db.grid_m and yaw_error <= math.radians(5)
    assert right["full turn"] == right["416 deg"] == len(poses) >= right["1 frame"]


def test_a_full_turn_of_a_room_that_repeats_half_round_is_ambiguous(tmp_path, device):
    """Templates that repeat after half a turn, queried with a whole panorama: the same place turned
    half round is the twin hypothesis at exactly W/2, of the same score, by branch and bound as by
    brute force. (At an odd width, where nothing repeats, the two searches still agree.)"""
    rng = np.random.default_rng(9)
    for width in (66, 67):
        count, height = 9, 12
        cylinder = Cylinder(reference_radius=width / (2 * np.pi), width=width, radius=width / (2 * np.pi),
                            height=height)
        half = rng.integers(0, 256, (count, height, width - width // 2), dtype=np.uint8)
        templates = np.concatenate([half, half], axis=2)[:, :, :width]
        positions = np.column_stack([np.arange(count) % 3 * 2.0, np.arange(count) // 3 * 2.0])
        path = tmp_path / f"turned-{width}"
        with MapWriter(path, cylinder, count) as writer:
            writer.append(templates)
            writer.commit({"map_id": f"turned-{width}", "grid_m": 2.0}, positions,
                          Occupancy(np.zeros((4, 4), np.uint8), (0.0, 0.0), 0.05))
        db = open_map(path)
        rows, cols = np.nonzero(templates[4] > 200)
        axis = int(rng.integers(width))
        query = EdgeQuery(rows.astype(np.int16), ((cols - axis + width // 2) % width - width // 2).astype(np.int16),
                          0.05)
        (fast,), (slow,) = Matcher(db, device=device).match([query]), \
            Matcher(db, device=device, global_search="brute").match([query])
        for found in (fast, slow):
            assert (found.best.template, found.best.column) == (4, axis)
            if width % 2 == 0:
                twin = found.hypotheses[1]
                assert (twin.template, (twin.column - axis) % width) == (4, width // 2)
                assert twin.score == found.best.score and found.ambiguity == 1.0
        above = [(h.template, h.column, h.score) for h in slow.hypotheses if h.score >= 0.9 * slow.best.score]
        assert [(h.template, h.column, h.score) for h in fast.hypotheses][: len(above)] == above
