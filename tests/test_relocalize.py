"""``vgm relocalize-eval``: robots placed without a pose search by hypotheses and commit to a place."""

import json
import subprocess
import sys

import cv2

from zenoh_procs import REPO


def test_relocalize_eval_writes_its_report_and_cdf(small_floor, tmp_path):
    # On the 64 x 48 test camera: the harness and the report; the accuracy figures are measured at
    # 320 x 240 (docs/evaluations.md). Measured here: 2-4 of 4 trials right, each run in seconds.
    out = tmp_path / "relocalize"
    done = subprocess.run([sys.executable, "-m", "fleet.cli", "-c", "test-small", "relocalize-eval", "--map",
                           str(small_floor.path), "--trials", "4", "--seconds", "25", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "report.json").read_text())
    assert {"trials", "success_rate", "wrong_commit_rate", "median_time_to_commit_s"} <= set(report)
    rows = report["rows"]
    assert report["trials"] == len(rows) == 4
    right = [r for r in rows if r["right"]]
    assert right, rows  # at least one robot found its place
    assert report["success_rate"] == len(right) / 4
    assert report["wrong_commit_rate"] == sum(r["committed"] and not r["right"] for r in rows) / 4
    times = sorted(r["time_to_commit_s"] for r in right)
    assert min(times) <= report["median_time_to_commit_s"] <= max(times) <= 25.0
    for r in right:  # each commit says why: its share of the belief, held for commit_frames frames
        (commit,) = r["commits"]
        assert commit["share"] >= 0.95 and commit["frames"] == 3 and r["commit_error_m"] <= 1.0
    assert len({tuple(r["start"]) for r in rows}) == 4  # seeded, different starts
    assert cv2.imread(str(out / report["cdf"])) is not None
    assert "right commit" in done.stdout


def test_relocalize_eval_refuses_bad_options(small_floor, tmp_path):
    done = subprocess.run([sys.executable, "-m", "fleet.cli", "relocalize-eval", "--map", str(small_floor.path),
                           "--trials", "0", "--out", str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and "must be at least 1" in done.stderr


def test_a_search_is_logged_replayed_and_drawn(small_floor, tmp_path):
    """The places of each frame and the commit reach the MCAP log; ``vgm play`` restarts its filter
    where the run committed and reports it; the Rerun recording draws the places and the commit."""
    import numpy as np

    from fleet import logs
    from robot_agent import write_recording
    from fleet.config import load_config
    from robot_agent._play import replay
    from sim_fleet._accelerated import AcceleratedRobot
    from sim_fleet._relocalize import random_poses

    config = load_config("test-small")
    start = random_poses(small_floor.occupancy, 1, np.random.default_rng(0))[0]
    path = tmp_path / "searcher.mcap"
    robot = AcceleratedRobot(config, small_floor, start=tuple(start), seed=1, known_start=False, log_path=path,
                             robot_id="searcher")
    try:
        while robot.t < 25.0 and not robot.agent.stats.commits:
            robot.tick()
        for _ in range(100):  # two seconds of tracking after the commit
            robot.tick()
    finally:
        robot.close()
    (commit,) = robot.agent.stats.commits
    messages = {topic: [] for topic in ("/vgm/hypotheses", "/vgm/commit", "/vgm/request")}
    for topic, schema, _, message in logs.read_log(path, topics=list(messages)):
        messages[topic].append((schema, message))
    frames = messages["/vgm/hypotheses"]
    assert frames and all(schema == "vgm.Hypotheses" for schema, _ in frames)
    weights = [sum(p["weight"] for p in m["places"]) + m["none"] for _, m in frames]
    np.testing.assert_allclose(weights, 1.0, atol=1e-6)  # each frame's belief sums to one
    ((_, logged),) = messages["/vgm/commit"]
    assert logged["x"] == commit["x"] and logged["share"] >= 0.95
    purposes = {m["header"]["purpose"] for _, m in messages["/vgm/request"]}
    assert purposes == {"global", "place", "track"}
    played = replay(config, path)
    assert [c["x"] for c in played["commits"]] == [commit["x"]]
    # The filter started where the run committed, with the run's spread: the logged fused track exactly.
    assert played["departure"] is None and played["max_xy_departure_m"] <= 1e-9, played["departure"]
    first = played["trajectory"][0]
    assert np.hypot(first[1] - commit["x"], first[2] - commit["y"]) < 0.5  # it starts where the run committed
    rrd = write_recording([path], rrd=tmp_path / "searcher.rrd", db=small_floor)
    from rerun.chunk import RrdReader

    entities = {chunk.entity_path for chunk in RrdReader(rrd).stream().collect().stream()}
    assert {"/world/searcher/hypotheses/places", "/world/searcher/commit"} <= entities, entities


def test_the_top_k_places_hold_the_right_one_where_brute_force_does(small_floor):
    """Global search's K = 8 distinct places (branch and bound) against brute force's, on the same
    rendered frames: where brute force ranks the right place in its 8, so does the bound search
    (measured here: all 14 of 23 frames; at 320 x 240, docs/benchmarks.md "Top-K places")."""
    import math

    import numpy as np

    from matcher_worker import Matcher, right_radius_m
    from robot_agent import TooFewEdges, edge_query
    from sim_fleet._camera import map_camera
    from sim_fleet._relocalize import random_poses

    def right_rank(result, truth):
        for rank, h in enumerate(result.hypotheses):
            turn = abs((h.yaw - truth[2] + math.pi) % (2 * math.pi) - math.pi)
            if math.hypot(h.x - truth[0], h.y - truth[1]) <= right_radius_m(small_floor.grid_m) and \
                    turn <= math.radians(5):
                return rank
        return None

    camera, sim = map_camera(small_floor, options="plain")
    poses = random_poses(small_floor.occupancy, 24, np.random.default_rng(2))
    queries, truths = [], []
    for image, pose in zip(sim.render(poses, seed=3), poses):
        try:
            queries.append(edge_query(image, camera, small_floor.cylinder))
            truths.append(pose)
        except TooFewEdges:
            pass
    bound = Matcher(small_floor).match(queries, top_k=8)
    brute = Matcher(small_floor, global_search="brute").match(queries, top_k=8)
    ranked = [i for i, (r, t) in enumerate(zip(brute, truths)) if right_rank(r, t) is not None]
    assert len(ranked) >= 5, (len(queries), len(ranked))
    kept = [i for i in ranked if right_rank(bound[i], truths[i]) is not None]
    assert len(kept) >= 0.95 * len(ranked), (kept, ranked)
    for b, r in zip(bound, brute):  # the same best place, and at most 8 distinct ones
        assert (b.best.template, b.best.column) == (r.best.template, r.best.column) and len(b.hypotheses) <= 8


def test_kidnapped_robots_are_carried_far_and_a_too_far_kidnapping_is_a_clear_error(small_floor, tmp_path):
    import math

    out = tmp_path / "kidnap"
    done = subprocess.run([sys.executable, "-m", "fleet.cli", "-c", "test-small", "relocalize-eval", "--kidnap",
                           "--map", str(small_floor.path), "--trials", "2", "--seconds", "20", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["experiment"] == "recovery from a kidnapping" and report["kidnap_m"] == 10.0
    for row in report["rows"]:
        (x0, y0, _), (x1, y1, _) = row["start"], row["kidnapped_to"]
        assert math.hypot(x1 - x0, y1 - y0) >= 10.0
        assert row["requests"] > 0  # it tracked, then searched or kept asking
    far = subprocess.run([sys.executable, "-m", "fleet.cli", "relocalize-eval", "--kidnap", "--kidnap-m", "500",
                          "--map", str(small_floor.path), "--trials", "1", "--out", str(tmp_path / "far")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert far.returncode != 0 and "no drivable pose 500 m" in far.stderr and "--kidnap-m" in far.stderr
