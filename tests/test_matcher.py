"""Scoring kernels against the numpy reference, and the Matcher on rendered templates."""

import itertools
import math

import numpy as np
import pytest
import warp as wp

from fleet.config import load_config
from fleet.mapdb import MapWriter, Occupancy, open_map
from fleet.panorama import Cylinder, column2yaw
from fleet.query import EdgeQuery, SearchWindow
from matcher_worker import Matcher, score_reference
from matcher_worker._kernels import best_shift, score_pairs
from matcher_worker._search import global_search
from matcher_worker._store import two_bit_levels


def _random_db(tmp_path, rng, count=9, height=12, width=66):
    cylinder = Cylinder(reference_radius=width / (2 * np.pi), width=width, radius=width / (2 * np.pi), height=height)
    templates = rng.integers(0, 256, (count, height, width), dtype=np.uint8)
    positions = np.column_stack([np.arange(count) % 3 * 0.2, np.arange(count) // 3 * 0.2])
    with MapWriter(tmp_path / "random", cylinder, count) as writer:
        writer.append(templates)
        writer.commit({"map_id": "random", "grid_m": 0.2}, positions,
                      Occupancy(np.zeros((4, 4), np.uint8), (0.0, 0.0), 0.05))
    return open_map(tmp_path / "random")


def _random_query(rng, height, width, n):
    rows = rng.integers(0, height, n)
    offsets = rng.integers(-width // 2, width // 2, n)
    pairs = np.unique(np.column_stack([rows, offsets]), axis=0)
    return EdgeQuery(pairs[:, 0].astype(np.int16), pairs[:, 1].astype(np.int16), edge_fraction=0.05)


def _launch_scores(device, templates, queries, pair_query, pair_template, firsts, counts, *, bits=8, levels=(0, 1, 2, 3),
                   width=None, weights=None, channels=1, edge_chunk=None):
    """score_pairs over the pairs; ``edge_chunk`` edges per thread (default: a query's all, in one)."""
    arr = lambda a: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=device)  # noqa: E731
    width = width or templates.shape[2] // channels
    weights = weights if weights is not None else [np.ones(q.size) for q in queries]
    edge_start = np.cumsum([0] + [q.size for q in queries])
    longest = max(q.size for q in queries)
    edge_chunk = edge_chunk or longest
    scores = wp.zeros((len(pair_query), int(max(counts))), dtype=wp.int32, device=device)
    wp.launch(score_pairs, dim=(len(pair_query), -(-longest // edge_chunk), scores.shape[1]), device=device,
              outputs=[scores], inputs=[
        wp.array(np.ascontiguousarray(templates), dtype=wp.uint8, device=device), bits, arr(levels), channels, width,
        arr(np.concatenate([q.rows for q in queries])), arr(np.concatenate([q.offsets for q in queries])),
        arr(np.concatenate(weights)), arr(np.concatenate([q.orientations() for q in queries])), arr(edge_start),
        arr(pair_query), arr(pair_template), arr(firsts), arr(counts), edge_chunk])
    return scores


def _oriented(rng, query):
    """``query`` with random orientations: near-vertical, other, and unknown."""
    return EdgeQuery(query.rows, query.offsets, query.edge_fraction,
                     orientation=rng.integers(0, 3, query.size).astype(np.uint8))


@pytest.mark.parametrize("edge_chunk", [None, 7], ids=["one-chunk", "chunks-of-7"])
@pytest.mark.parametrize("channels", [1, 2])
def test_kernel_scores_equal_numpy_reference(tmp_path, device, channels, edge_chunk):
    """Each pair's scores at its shifts, whether a thread sums all of a query's edges or (as on a
    GPU) chunks of them add up: queries of 1 edge (one chunk), 40 and 300 (many chunks)."""
    rng = np.random.default_rng(11)
    db = _random_db(tmp_path, rng)
    h, w = db.cylinder.height, db.cylinder.width
    queries = [_oriented(rng, _random_query(rng, h, w, n)) for n in (1, 40, 300)]
    weights = [rng.integers(1, 5, q.size) for q in queries]
    # Two channels: each template pixel's pair of values, interleaved as the store keeps them.
    split = rng.integers(0, 256, (db.template_count, h, w, 2), dtype=np.uint8)
    templates = split.reshape(db.template_count, h, 2 * w) if channels == 2 else np.asarray(db.templates)
    pair_query = np.repeat(np.arange(3), db.template_count).astype(np.int32)
    pair_template = np.tile(np.arange(db.template_count), 3).astype(np.int32)
    # Each pair its own range: all W, 13 across the seam, a single shift.
    firsts = rng.choice([0, 60, 5], len(pair_query))
    counts = np.select([firsts == 0, firsts == 60], [w, 13], 1)
    scores = _launch_scores(device, templates, queries, pair_query, pair_template, firsts, counts, weights=weights,
                            channels=channels, edge_chunk=edge_chunk)
    got = scores.numpy()
    for p, (q, t) in enumerate(zip(pair_query, pair_template)):
        columns = (firsts[p] + np.arange(counts[p])) % w
        expected = score_reference(split[t] if channels == 2 else templates[t], queries[q].rows, queries[q].offsets,
                                   columns, weights[q], orientation=queries[q].orientations())
        np.testing.assert_array_equal(got[p, : counts[p]], expected)
        assert np.all(got[p, counts[p]:] == -1)
    best = wp.empty(len(pair_query), dtype=wp.int32, device=device)
    where = wp.empty(len(pair_query), dtype=wp.int32, device=device)
    wp.launch(best_shift, dim=len(pair_query), inputs=[scores], outputs=[best, where], device=device)
    np.testing.assert_array_equal(best.numpy(), got.max(axis=1))
    np.testing.assert_array_equal(where.numpy(), got.argmax(axis=1))


def test_two_bit_codes_score_as_their_levels(tmp_path, device):
    """Packed 2-bit templates score exactly like the uint8 templates of their levels."""
    from matcher_worker._kernels import pack_codes

    rng = np.random.default_rng(5)
    db = _random_db(tmp_path, rng, width=67)  # not a multiple of 4: the last byte is partly padding
    h, w = db.cylinder.height, db.cylinder.width
    levels, code_of_value = two_bit_levels(np.bincount(db.templates.ravel(), minlength=256))
    assert levels[0] == 0 and np.all(np.diff(levels) > 0) and code_of_value[0] == 0 and np.all(code_of_value[1:] > 0)
    packed = wp.zeros((db.template_count, h, -(-w // 4)), dtype=wp.uint8, device=device)
    wp.launch(pack_codes, dim=packed.shape, device=device, outputs=[packed], inputs=[
        wp.array(np.asarray(db.templates), dtype=wp.uint8, device=device),
        wp.array(code_of_value, dtype=wp.int32, device=device), 0])
    dequantized = levels[code_of_value[db.templates]]
    queries = [_random_query(rng, h, w, 200)]
    pair_template = np.arange(db.template_count)
    firsts, counts = np.zeros(db.template_count), np.full(db.template_count, w)
    got = _launch_scores(device, packed.numpy(), queries, np.zeros(db.template_count), pair_template, firsts, counts,
                         bits=2, levels=levels, width=w).numpy()
    for t in pair_template:
        expected = score_reference(dequantized[t], queries[0].rows, queries[0].offsets, np.arange(w))
        np.testing.assert_array_equal(got[t], expected)


def test_search_window_shift_range():
    w = 1752
    assert SearchWindow(0, 0, 0.0, 0.3, 4.0).shift_range(w) == (0, w)
    first, count = SearchWindow(0, 0, 0.0, 0.3, 0.15).shift_range(w)
    half = 0.15 * w / (2 * math.pi)
    assert count == 2 * math.floor(half) + 1 and first == (-math.floor(half)) % w
    first, count = SearchWindow(0, 0, math.pi / 2, 0.3, 0.15).shift_range(w)
    centre = (first + count // 2) % w
    assert centre == 3 * w // 4  # counter-clockwise 90 degrees: column 3W/4
    with pytest.raises(ValueError):
        SearchWindow(0, 0, float("nan"), 0.3, 0.1)
    with pytest.raises(ValueError):
        SearchWindow(0, 0, 0.0, -1.0, 0.1)


def _box_map(tmp_path_factory, box_room, **map_overrides):
    from map_builder import PanoramaRenderer, build_occupancy, template_positions
    from map_builder._build import cylinder_of

    config = load_config("test-small", map=map_overrides)
    occupancy = build_occupancy(box_room, config.robot, config.occupancy)
    positions = template_positions(occupancy, 0.4)
    cylinder = cylinder_of(config)
    # Rendered once for every device's tests; on a GPU machine whose Warp has no CPU compiler, there.
    render_on = "cpu" if wp.is_cpu_available() else "cuda:0"
    renderer = PanoramaRenderer(box_room, cylinder, camera_height_m=0.75, config=config.map, device=render_on)
    path = tmp_path_factory.mktemp("box") / "map"
    with MapWriter(path, cylinder, len(positions)) as writer:
        writer.append(renderer.templates(positions))
        writer.commit({"map_id": "box", "grid_m": 0.4}, positions, occupancy)
    return open_map(path), renderer.edges(positions)


@pytest.fixture(scope="module")
def box_map(tmp_path_factory, box_room):
    """Templates of the test room on a 0.4 m grid, at the small camera's resolution."""
    return _box_map(tmp_path_factory, box_room)


@pytest.fixture(scope="module")
def box_map_wide_halo(tmp_path_factory, box_room):
    """The same with Table I's 5 px dilation, whose many halo values pull the top 2-bit level below 255."""
    return _box_map(tmp_path_factory, box_room, dilation_px=5)


def _richest_column(edges, half_width=35):
    """The optical axis column whose view holds the most edges: a bare wall matches anywhere."""
    w = edges.shape[1]
    window = np.ones(2 * half_width + 1)
    return int(np.argmax(np.convolve(np.tile(edges.sum(axis=0), 3), window, mode="same")[w : 2 * w]))


def _view_query(edges, column, half_width):
    """The edges a 2 * half_width column camera with its axis at ``column`` would see."""
    w = edges.shape[1]
    offsets = np.arange(-half_width, half_width + 1)
    rows, idx = np.nonzero(edges[:, (column + offsets) % w])
    return EdgeQuery(rows.astype(np.int16), offsets[idx].astype(np.int16), edge_fraction=0.05)


@pytest.mark.parametrize("template", [10, 57, 101])
def test_global_and_narrowed_search_find_the_template_and_yaw(box_map, device, template):
    db, edges = box_map
    template = min(template, db.template_count - 1)
    column = _richest_column(edges[template])
    query = _view_query(edges[template], column, 35)
    assert query.size >= 100
    matcher = Matcher(db, device=device)
    x, y = db.positions[template]
    yaw = float(column2yaw(column, db.cylinder.width))
    window = SearchWindow(x + 0.1, y - 0.1, yaw + 0.05, 0.5, 0.15)
    full, narrowed = matcher.match([query, query], [None, window])
    for result in (full, narrowed):
        assert result.status == "ok"
        assert result.best.template == template and result.best.column == column
        assert result.best.score == pytest.approx(1.0)  # every query edge lies on a template edge
        assert math.isclose(result.best.yaw, (yaw + math.pi) % (2 * math.pi) - math.pi, abs_tol=1e-9)
    assert full.templates_scored == db.template_count and full.shifts_scored == db.cylinder.width
    assert narrowed.templates_scored < 40 and narrowed.shifts_scored < 30
    # Brute force ranks every template; the bound search scores the top_k distinct places exactly too.
    (ranked,) = Matcher(db, device=device, global_search="brute").match([query])
    assert len(ranked.hypotheses) == 5
    for a, b in itertools.combinations(ranked.hypotheses, 2):  # distinct places (or one place turned round)
        assert a.template == b.template or math.hypot(a.x - b.x, a.y - b.y) >= 0.5
    assert (ranked.best.template, ranked.best.column, ranked.best.score) == \
        (full.best.template, full.best.column, full.best.score)
    # Exactly down to top_k_ratio (0.85) of the best; below it the bound search may miss a place (and
    # so its rival, the ambiguity and p_right may differ from brute force's).
    above = [(h.template, h.column) for h in ranked.hypotheses if h.score >= 0.85 * ranked.best.score]
    assert [(h.template, h.column) for h in full.hypotheses][: len(above)] == above
    assert all(h.p_right is not None for h in full.hypotheses) and full.p_right == full.best.p_right


@pytest.mark.parametrize("bits", [8, 2])
def test_a_perfect_match_scores_one_at_either_storage(box_map_wide_halo, device, bits):
    """2-bit templates store an edge as their top level, not 255: scores keep the 8-bit scale, so one
    confidence model serves both."""
    db, edges = box_map_wide_halo
    column = _richest_column(edges[20])
    query = _view_query(edges[20], column, 35)
    matcher = Matcher(db, device=device, bits=bits)
    assert (matcher.store.full_value < 255) == (bits == 2)
    (result,) = matcher.match([query])
    # At 2 bits the top level also holds values next to an edge: a neighbouring shift may tie.
    assert result.best.template == 20 and abs(result.best.column - column) <= (bits == 2)
    assert result.best.score == pytest.approx(1.0)


def test_empty_window_and_bad_device(box_map):
    db, edges = box_map
    matcher = Matcher(db)
    query = _view_query(edges[0], 0, 35)
    (far,) = matcher.match([query], [SearchWindow(500.0, 500.0, 0.0, 0.3, 0.1)])
    assert far.status == "empty_window" and far.best is None
    with pytest.raises(ValueError, match="not available"):
        Matcher(db, device="cuda:99")


def test_refinement_stays_local_with_a_proper_covariance(box_map, box_room):
    """Queries seen between grid points: refinement moves at most half a shift and half a grid
    step, the covariance is a proper 3 x 3 covariance, the ambiguity a ratio."""
    from map_builder import PanoramaRenderer
    from map_builder._build import cylinder_of

    db, _ = box_map
    config = load_config("test-small")
    renderer = PanoramaRenderer(box_room, cylinder_of(config), camera_height_m=0.75, config=config.map)
    matcher = Matcher(db)
    rng = np.random.default_rng(2)
    checked = 0
    for template in rng.choice(db.template_count, 12, replace=False):
        truth = db.positions[template] + rng.uniform(-0.15, 0.15, 2)
        if not db.occupancy.drivable_at(truth[None])[0]:
            continue
        edges = renderer.edges(truth[None])[0]
        column = _richest_column(edges)
        yaw = float(column2yaw(column, db.cylinder.width))
        query = _view_query(edges, column, 35)
        (plain,) = matcher.match([query], [SearchWindow(*truth, yaw, 0.5, 0.2)])
        (refined,) = matcher.match([query], [SearchWindow(*truth, yaw, 0.5, 0.2)], refine_xy=True)
        assert plain.pose[:2] == (plain.best.x, plain.best.y)  # no sub-grid move unless asked
        offset = np.array(refined.pose[:2]) - [refined.best.x, refined.best.y]
        assert np.all(np.abs(offset) <= 0.5 * db.grid_m + 1e-9)
        result = refined
        checked += 1
        cov = result.covariance
        assert cov.shape == (3, 3) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
        assert 0.0 <= result.ambiguity <= 1.0
        # Sub-shift: at most half a column from the best shift.
        assert abs((result.pose[2] - result.best.yaw + np.pi) % (2 * np.pi) - np.pi) <= np.pi / db.cylinder.width + 1e-12
    assert checked >= 6


@pytest.mark.parametrize("score", ["oriented", "paper"])
@pytest.mark.parametrize("bits", [8, 2])
def test_bound_search_finds_the_brute_force_maximum(box_map, device, bits, score):
    """Branch and bound returns brute force's best score, reading far fewer template values,
    for both scores (edges of known and of unknown orientation alike)."""
    from matcher_worker._store import orientation_channels

    db, edges = box_map
    rng = np.random.default_rng(3)
    bound = Matcher(db, device=device, bits=bits, score=score)
    brute = Matcher(db, device=device, bits=bits, global_search="brute", score=score)
    queries = []
    for template in rng.choice(db.template_count, 6, replace=False):
        neighbour = edges[min(template + 1, db.template_count - 1)]  # seen a grid step away
        queries.append(_oriented(rng, _view_query(neighbour, int(rng.integers(db.cylinder.width)), 35)))
    queries = [q for q in queries if q.size]
    values = np.asarray(db.templates)
    if bits == 2:
        levels, code_of_value = two_bit_levels(np.bincount(values[:64].ravel(), minlength=256))
        values = levels[code_of_value[values]]
    if score == "oriented":  # (N, H, W, 2): the channels, of the values as stored
        values = orientation_channels(np.asarray(db.templates)).reshape(*db.templates.shape, 2)
        if bits == 2:
            values = levels[code_of_value[values]]
    full = bound.store.full_value
    for query, fast, slow in zip(queries, bound.match(queries, keep_ratio=1.0), brute.match(queries)):
        assert fast.best.score == slow.best.score  # a tie may pick another template or shift of that score
        at_fast = score_reference(values[fast.best.template], query.rows, query.offsets, [fast.best.column],
                                  orientation=query.orientations())[0]
        assert at_fast == round(slow.best.score * full * query.size)
    found = global_search(bound.store, [(q.rows, q.offsets, q.orientations()) for q in queries], keep_ratio=1.0)
    brute_reads = db.template_count * db.cylinder.width * sum(q.size for q in queries)
    assert found.exact_reads + found.bound_reads < brute_reads / 4  # the bounds did prune
    h, w = db.cylinder.height, db.cylinder.width
    c = 2 if score == "oriented" else 1
    assert bound.store.template_bytes == db.template_count * h * (c * w if bits == 8 else -(-c * w // 4))


def test_lattice_index_equals_a_scan_of_all_positions():
    from matcher_worker._store import LatticeIndex

    rng = np.random.default_rng(8)
    grid = 0.2
    lattice = np.stack(np.meshgrid(np.arange(30), np.arange(20), indexing="ij"), -1).reshape(-1, 2)
    positions = (lattice[rng.random(len(lattice)) < 0.7] * grid + [3.1, -2.0]).astype(np.float64)
    index = LatticeIndex(positions, grid)
    for _ in range(200):
        x, y = rng.uniform([2.0, -3.0], [10.0, 3.0])
        half = rng.choice([0.0, 0.1, 0.2, 0.3, 1.0, 20.0])
        window = SearchWindow(x, y, 0.0, half, 0.1)
        np.testing.assert_array_equal(index.in_box(x, y, half), np.flatnonzero(window.template_mask(positions)))
    for t in rng.choice(len(positions), 30):
        scan = np.flatnonzero(np.all(np.abs(positions - positions[t]) <= 1.01 * grid, axis=1))
        np.testing.assert_array_equal(index.neighbours(t), scan)
    assert len(index.in_box(100.0, 100.0, 0.3)) == 0


def test_a_place_that_looks_the_same_turned_round_is_ambiguous(tmp_path, device):
    """Every template repeats itself after half a turn (a symmetric room): the best template at the
    other yaw scores as well as the best one, so a global answer is ambiguous, even though every
    other place scores far lower."""
    rng = np.random.default_rng(5)
    count, height, width = 9, 12, 66
    cylinder = Cylinder(reference_radius=width / (2 * np.pi), width=width, radius=width / (2 * np.pi), height=height)
    halves = rng.integers(0, 256, (count, height, width // 2), dtype=np.uint8)
    positions = np.column_stack([np.arange(count) % 3 * 2.0, np.arange(count) // 3 * 2.0])
    with MapWriter(tmp_path / "turned", cylinder, count) as writer:
        writer.append(np.concatenate([halves, halves], axis=2))
        writer.commit({"map_id": "turned", "grid_m": 2.0}, positions,
                      Occupancy(np.zeros((4, 4), np.uint8), (0.0, 0.0), 0.05))
    db = open_map(tmp_path / "turned")
    # The query: template 4's own brightest pixels, in its first half.
    rows, cols = np.nonzero(db.templates[4][:, : width // 2] > 200)
    query = EdgeQuery(rows.astype(np.int16), (cols - width // 4).astype(np.int16), edge_fraction=0.05)
    matcher = Matcher(db, device=device)
    (found,) = matcher.match([query])
    assert found.best.template == 4
    # The same place turned half round is the second hypothesis; no other place looks alike.
    twin = found.hypotheses[1]
    assert twin.template == 4 and twin.score == pytest.approx(found.best.score)
    assert abs((twin.column - found.best.column) % width - width // 2) <= 1
    others = [h.score for h in found.hypotheses[2:]]
    assert not others or max(others) < 0.9 * found.best.score
    assert found.ambiguity == pytest.approx(1.0)
    # A narrowed window around the best yaw holds no turned view.
    yaw = float(column2yaw(found.best.column, width))
    (narrowed,) = matcher.match([query], [SearchWindow(positions[4][0], positions[4][1], yaw, 0.5, 0.3)])
    assert narrowed.best.template == 4 and narrowed.ambiguity < 0.9


def test_orientation_channels_split_over_threads_equal_one_template_at_a_time(box_map):
    from matcher_worker import orientation_channels

    db, _ = box_map
    templates = np.asarray(db.templates[:9])
    together = orientation_channels(templates)
    alone = np.concatenate([orientation_channels(templates[i : i + 1]) for i in range(len(templates))])
    np.testing.assert_array_equal(together, alone)


def _views_and_windows(box_map, *, seed: int, count: int):
    """``count`` 70° views of random templates at random yaws, and a window around each."""
    db, edges = box_map
    rng = np.random.default_rng(seed)
    queries, windows = [], []
    for template in rng.choice(db.template_count, count, replace=False):
        queries.append(_view_query(edges[template], int(rng.integers(db.cylinder.width)), 35))
        x, y = db.positions[template]
        windows.append(SearchWindow(float(x) + 0.05, float(y), 0.0, 0.5, 3.0))
    return queries, windows


def _assert_same_answers(expected, got):
    assert len(expected) == len(got)
    for a, b in zip(expected, got):
        assert a.status == b.status == "ok"
        assert a.hypotheses == b.hypotheses
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.covariance, b.covariance)


def test_a_matcher_split_over_threads_answers_exactly_as_one_thread(box_map, monkeypatch):
    """Global and narrowed search with every launch split (none too small to split) give the same
    hypotheses, scores and poses as one thread."""
    import matcher_worker._search as search
    from fleet import parallel

    db, _ = box_map
    queries, windows = _views_and_windows(box_map, seed=5, count=5)
    one = Matcher(db, threads=1)
    several = Matcher(db, threads=3)
    parts = []
    real = parallel.run_split
    monkeypatch.setattr(search, "MIN_READS_PER_THREAD", 1)
    monkeypatch.setattr(parallel, "run_split", lambda fn, count, *, threads: parts.append(threads) or
                        real(fn, count, threads=threads))
    for these in (None, windows):
        _assert_same_answers(one.match(queries, these), several.match(queries, these))
    assert max(parts) == 3 and min(parts) == 1  # the split ran, and one thread did not split


def test_edges_summed_in_chunks_answer_exactly_as_one_thread_per_shift(box_map):
    """The GPU's way of scoring (each shift's edges in chunks added up) run on this device: global
    and narrowed search give the same hypotheses and poses as the CPU's way."""
    db, _ = box_map
    queries, windows = _views_and_windows(box_map, seed=8, count=4)
    matcher = Matcher(db, threads=1)
    expected = [matcher.match(queries, these) for these in (None, windows)]
    assert matcher.store.edge_chunk == 0  # a CPU's way: one thread sums a shift's edges
    matcher.store.edge_chunk = 5
    got = [matcher.match(queries, these) for these in (None, windows)]
    _assert_same_answers(sum(expected, []), sum(got, []))


def test_threads_must_be_a_positive_whole_number(box_map):
    db, _ = box_map
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match="threads"):
            Matcher(db, threads=bad)


@pytest.mark.parametrize("score", ["oriented", "paper"])
def test_the_corrected_score_is_the_score_over_its_chance_level(box_map, score):
    """features["corrected"] = (s - e) / (1 - e), e the mean template value of each edge's row (in
    its channel; an edge of either orientation the larger) over a full value: here from the edges
    one by one, against the matcher's per-row counts of a whole batch."""
    from matcher_worker import orientation_channels

    db, edges = box_map
    rng = np.random.default_rng(11)
    matcher = Matcher(db, score=score)
    queries = [_oriented(rng, _view_query(edges[t], int(rng.integers(db.cylinder.width)), 35))
               for t in rng.choice(db.template_count, 4, replace=False)]
    windows = [None, None] + [SearchWindow(*db.positions[7], 0.0, 0.5, 3.0)] * 2
    values = np.asarray(db.templates, np.float64)
    if score == "oriented":
        values = orientation_channels(np.asarray(db.templates)).reshape(*db.templates.shape, 2).astype(np.float64)
    for query, result in zip(queries, matcher.match(queries, windows)):
        row_means = values[result.best.template].mean(axis=1)  # (H,) or (H, 2)
        if score == "oriented":
            either = np.concatenate([row_means, row_means.max(axis=1, keepdims=True)], axis=1)
            chance = either[query.rows, query.orientations()].sum()
        else:
            chance = row_means[query.rows].sum()
        e = chance / (255 * query.size)
        assert result.features["corrected"] == pytest.approx((result.best.score - e) / (1 - e), abs=1e-6)


def test_best_per_template_keeps_each_pairs_highest_score_and_the_first_column_of_a_tie():
    from matcher_worker._search import _best_per_template

    rng = np.random.default_rng(2)
    for _ in range(100):
        n = int(rng.integers(0, 80))
        query, template = rng.integers(0, 4, n), rng.integers(0, 6, n)
        best, column = rng.integers(-1, 5, n), rng.integers(0, 50, n)
        expected = {}
        for q, t, b, c in zip(query, template, best, column):
            if (q, t) not in expected or b > expected[(q, t)][0]:
                expected[(q, t)] = (b, c)
        got = _best_per_template(query, template, best, column)
        assert [(q, t) for q, t in zip(got[0], got[1])] == sorted(expected)
        assert [(b, c) for b, c in zip(got[2], got[3])] == [expected[k] for k in sorted(expected)]


def test_seed_thresholds_let_at_least_k_of_each_querys_highest_bounds_through(device):
    """The seeds' cut per query, from the device's maxima and histogram, against numpy: at least
    ``k`` rows reach it (all, if fewer), and it is the lowest value of the highest bin that holds them."""
    from matcher_worker._search import _Levels

    rng = np.random.default_rng(4)
    queries, span = 3, 11
    pair_query = np.repeat(np.arange(queries), [40, 1, 25]).astype(np.int32)
    scores = rng.integers(0, 5000, (len(pair_query), span)).astype(np.int32)
    scores[rng.random(scores.shape) < 0.1] = -1  # past a pair's count
    scores[pair_query == 2] //= 50  # many ties
    levels = _Levels.__new__(_Levels)
    levels.device, levels.queries = wp.get_device(device), queries
    on = lambda a: wp.array(a, dtype=wp.int32, device=device)  # noqa: E731
    for k in (1, 16, 300):
        threshold = levels.top_thresholds(on(scores), [on(pair_query)], k).numpy()
        for q in range(queries):
            values = scores[pair_query == q].ravel()
            values = values[values >= 0]
            top = values.max()
            bins = np.minimum(values.astype(np.int64) * _Levels.HISTOGRAM_BINS // (top + 1), _Levels.HISTOGRAM_BINS - 1)
            reach = values >= threshold[q]
            assert reach.sum() >= min(k, len(values))
            # The cut is a bin's lower edge: every value of a bin is in, or out, with its bin.
            assert set(bins[reach]).isdisjoint(bins[~reach])
            if reach.sum() > k:  # no higher bin edge would have done
                assert (bins >= bins[reach].min() + 1).sum() < k


def _peak_reference(matcher, query, best, near, surface, rival, corrected, *, refine_xy, span, temperature, narrowed):
    """One hypothesis's pose, covariance, ambiguity and features, one at a time (what Matcher._peaks does for all)."""
    grid, step = matcher.db.grid_m, 2 * math.pi / matcher.width
    dxy = matcher.positions[near] - matcher.positions[best.template]
    centre = int(np.flatnonzero(near == best.template)[0])
    left, mid, right = surface[centre, span - 1 : span + 2]
    curvature = left - 2.0 * mid + right
    delta = float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5)) if curvature < 0 else 0.0
    peak = surface.max(axis=1)
    shift_xy = np.zeros(2)
    if refine_xy and len(near) >= 6:
        u, v = dxy[:, 0] / grid, dxy[:, 1] / grid
        a = np.linalg.lstsq(np.column_stack([np.ones_like(u), u, v, u * u, v * v, u * v]), peak, rcond=None)[0]
        hessian = np.array([[2 * a[3], a[5]], [a[5], 2 * a[4]]])
        if np.all(np.linalg.eigvalsh(hessian) < 0):
            shift_xy = np.clip(np.linalg.solve(hessian, -a[1:3]), -0.5, 0.5) * grid
    x, y = matcher.positions[best.template] + shift_xy
    weight = np.exp((surface - surface.max()) / temperature)
    weight /= weight.sum()
    shifts = (np.arange(2 * span + 1) - span) * -step
    samples = np.column_stack([np.repeat(dxy, 2 * span + 1, axis=0), np.tile(shifts, len(near))])
    w = weight.ravel()
    mean = w @ samples
    covariance = (samples - mean).T @ ((samples - mean) * w[:, None]) + np.diag([grid**2 / 12, grid**2 / 12,
                                                                                 step**2 / 12])
    neighbours = np.delete(peak, centre)
    features = {"score": best.score, "corrected": corrected, "ambiguity": rival / best.score if best.score > 0 else 0.0,
                "sharpness": float(1.0 - neighbours.mean() / peak.max()) if len(neighbours) and peak.max() > 0 else 0.0,
                "rise": float(max(surface.max() / best.score - 1.0, 0.0)) if best.score > 0 else 0.0,
                "log_edges": math.log(max(query.size, 1)), "global": float(not narrowed)}
    yaw = (best.yaw - delta * step + math.pi) % (2 * math.pi) - math.pi
    return (float(x), float(y), yaw), covariance, features["ambiguity"], features


@pytest.mark.parametrize("refine_xy", [False, True])
def test_all_peaks_at_once_equal_each_one_alone(box_map, refine_xy):
    """Matcher._peaks over hypotheses of 1 to 9 lattice neighbours (a lone template, a map's edge,
    its inside), flat and sharp surfaces, equals the one-at-a-time reference."""
    from matcher_worker._matcher import Hypothesis

    db, _ = box_map
    matcher = Matcher(db, threads=1)
    rng = np.random.default_rng(9)
    span, best, near, surfaces, queries = 2, [], [], [], []
    for j, template in enumerate(rng.choice(db.template_count, 12, replace=False)):
        neighbours = matcher.lattice.neighbours(int(template))
        if j % 4 == 0:
            neighbours = np.array([template])
        surface = rng.uniform(0.2, 0.6, (len(neighbours), 2 * span + 1))
        centre = int(np.flatnonzero(neighbours == template)[0])
        surface[centre, span] = 0.8 if j % 3 else surface[centre].max()
        best.append(Hypothesis(*db.positions[template], float(rng.uniform(-3, 3)), float(surface[centre, span]),
                               int(template), int(rng.integers(db.cylinder.width))))
        near.append(neighbours)
        surfaces.append(surface)
        queries.append(_random_query(rng, db.cylinder.height, db.cylinder.width, int(rng.integers(5, 300))))
    rival, corrected = rng.uniform(0, 0.8, len(best)), rng.uniform(0, 1, len(best))
    narrowed = np.arange(len(best)) % 2 == 0
    got = matcher._peaks(queries, best, near, surfaces, rival, corrected, refine_xy=refine_xy, span=span,
                         temperature=0.01, narrowed=narrowed)
    assert len(got) == len(best)
    for j, (pose, covariance, ambiguity, features) in enumerate(got):
        expected = _peak_reference(matcher, queries[j], best[j], near[j], surfaces[j], rival[j], corrected[j],
                                   refine_xy=refine_xy, span=span, temperature=0.01, narrowed=narrowed[j])
        np.testing.assert_allclose(pose, expected[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(covariance, expected[1], rtol=1e-9, atol=1e-15)
        assert ambiguity == pytest.approx(expected[2], abs=1e-12)
        assert features.keys() == expected[3].keys()
        for key in features:
            assert features[key] == pytest.approx(expected[3][key], abs=1e-12), key
