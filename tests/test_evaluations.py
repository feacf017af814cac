"""Accelerated-time evaluations: the odometry model, the in-process service, navigation accuracy and durability."""

import json
import math

import cv2
import numpy as np
import pytest

from fleet import wire
from fleet.query import SearchWindow
from fleet.config import ConfigError, load_config
from sim_fleet._kinematics import integrate
from sim_fleet._odometry import WheelOdometry

# Drift strong enough that a short run on the small map shows it; the default is a gentler base.
DRIFTY = {"odometry_scale_std": 0.1, "odometry_yaw_bias_std": 0.05}
CORRIDOR = {"A": (12.0, 10.0), "C": (32.0, 10.0)}  # the built-in floor's main corridor
# On the 64 x 48 test camera the search a lost robot falls back on is unreliable (its places can
# settle on a look-alike metres away); the navigation test is about the harness and the fusion of
# narrowed fixes, so there the robot never counts itself lost.
NEVER_LOST = {"lost_after_rejects": 1000, "lost_after_refused": 1000, "lost_xy_std_m": 50.0}


def dead_reckoning_errors(config, seed: int, *, seconds: float = 60.0, dt: float = 0.02) -> np.ndarray:
    """x-y error of odometry-only dead reckoning against the truth, every simulated second, on a gentle curve."""
    odometry = WheelOdometry(config, seed=seed)
    truth = dead = np.zeros(3)
    twist = np.array([0.8, 0.1, 0.05])
    out = []
    for step in range(1, int(seconds / dt) + 1):
        truth = integrate(truth, twist, dt)
        dead = integrate(dead, odometry.measure(twist, dt), dt)
        if step % int(1.0 / dt) == 0:
            out.append(math.hypot(*(dead[:2] - truth[:2])))
    return np.array(out)


def test_odometry_is_seeded_reads_zero_at_rest_and_drifts_more_the_farther_it_goes():
    sim = load_config().sim
    a, b, c = WheelOdometry(sim, seed=7), WheelOdometry(sim, seed=7), WheelOdometry(sim, seed=8)
    twist = np.array([0.5, 0.0, 0.2])
    first = np.array([a.measure(twist, 0.02) for _ in range(200)])
    np.testing.assert_array_equal(first, [b.measure(twist, 0.02) for _ in range(200)])
    assert not np.allclose(first, [c.measure(twist, 0.02) for _ in range(200)])
    np.testing.assert_array_equal(a.measure(np.zeros(3), 0.02), np.zeros(3))  # the wheels do not turn
    # Over many seeds the error at 48 m (60 s) is several times that at 8 m (10 s): biases, not noise.
    errors = np.array([dead_reckoning_errors(sim, seed) for seed in range(40)])
    rms = np.sqrt((errors**2).mean(axis=0))
    assert rms[9] < rms[29] < rms[59]
    assert rms[59] > 3 * rms[9]
    assert np.all(np.diff(rms[4:]) > -0.01 * rms[4:-1])  # grows all the way (a little noise allowed)


def test_odometry_biases_wander_but_keep_their_configured_spread():
    sim = load_config(sim={"odometry_scale_std": 0.03, "odometry_yaw_bias_std": 0.004,
                           "odometry_bias_time_s": 20.0}).sim
    start, later = [], []
    for seed in range(400):
        odometry = WheelOdometry(sim, seed=seed)
        start.append([*odometry.scale, odometry.yaw_bias])
        for _ in range(100):
            odometry.measure(np.array([0.5, 0.0, 0.0]), 1.0)  # 100 s: five correlation times
        later.append([*odometry.scale, odometry.yaw_bias])
    start, later = np.array(start), np.array(later)
    for spread in (start.std(axis=0), later.std(axis=0)):
        np.testing.assert_allclose(spread, [0.03, 0.03, 0.03, 0.004], rtol=0.15)
    # Five correlation times on, a robot's biases have forgotten where they started.
    assert abs(np.corrcoef(start[:, 3], later[:, 3])[0, 1]) < 0.2
    with pytest.raises(ConfigError, match="sim.odometry_bias_time_s"):
        load_config(sim={"odometry_bias_time_s": 0.0})


def test_in_process_replies_arrive_after_the_simulated_latency(small_floor):
    from robot_agent import edge_query
    from sim_fleet._accelerated import InProcessService
    from sim_fleet._camera import map_camera

    camera, sim = map_camera(small_floor)
    service = InProcessService(small_floor.path, latency_s=0.3, global_latency_s=1.5)
    here = small_floor.positions[len(small_floor.positions) // 2]
    query = edge_query(sim.render(np.array([[*here, 0.3]]), seed=1)[0], camera, small_floor.cylinder,
                       min_edge_fraction=0.0)
    got = []
    for seq, window in ((0, SearchWindow(here[0], here[1], 0.3, 0.6, 0.3)), (1, None)):
        service.send(wire.LocalizeRequest(robot_id="r", map_id=small_floor.map_id, seq=seq,
                                          capture_time_ns=10_000_000_000, query=query, window=window), got.append)
    assert service.deliver(10.29) == 0 and not got
    assert service.deliver(10.31) == 1 and got[0].seq == 0 and got[0].status == "ok"
    assert service.deliver(11.49) == 0 and service.deliver(11.5) == 1 and got[1].seq == 1
    assert got[0].worker_id == "in-process" and math.hypot(got[0].pose[0] - here[0], got[0].pose[1] - here[1]) < 1.0


def test_waypoints_are_far_apart_and_joined_by_astar(small_floor):
    from sim_fleet._waypoints import pick_waypoints, route_length

    points = pick_waypoints(small_floor)
    assert set(points) == {"A", "B", "C"}
    assert route_length(small_floor, ["A", "C"], points) > 30.0  # the 40 m x 20 m floor's far ends
    assert min(route_length(small_floor, list(pair), points) for pair in ("AB", "BC")) > 15.0
    assert pick_waypoints(small_floor, {"A": (12.0, 10.0)})["A"] == (12.0, 10.0)
    with pytest.raises(ValueError, match="not on drivable space"):
        pick_waypoints(small_floor, {"A": (-5.0, -5.0)})


def test_accelerated_navigation_fuses_better_than_odometry_and_writes_its_report(small_floor, tmp_path):
    from sim_fleet._experiments import navigate_eval

    config = load_config("test-small", sim=DRIFTY, ekf=NEVER_LOST)
    waypoints = {"A": CORRIDOR["A"], "C": (22.0, 10.0)}
    report = navigate_eval(config, small_floor.path, tmp_path, routes=["A,C"], waypoints=waypoints, seed=0)
    (trial,) = report["trials"]
    assert trial["route"] == "A → C" and trial["planned_m"] > 8.0
    assert trial["distance_m"] > 2.0 and trial["requests"] >= 5 and trial["fixes_accepted"] >= 3, trial
    # Measured on the same drive: the fused pose against the truth, odometry alone against the truth.
    assert trial["fused"]["mean_xy_m"] < trial["odometry_only"]["mean_xy_m"], trial
    assert trial["fused"]["median_xy_m"] < trial["odometry_only"]["median_xy_m"], trial
    for picture in (trial["error_map"], trial["odometry_vs_fused"]):
        image = cv2.imread(str(tmp_path / picture))
        assert image is not None and image.shape[0] > 200 and image.shape[1] > 200
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert on_disk["waypoints"]["A"] == [12.0, 10.0] and len(on_disk["trials"]) == 1
    table = (tmp_path / "tables.md").read_text()
    assert "Table VI" in table and "odometry only" in table and "paper trial 3" in table
    # Every accepted fix against the truth at its capture, through its R.
    nees = trial["fix_nees"]
    assert nees["fixes"] >= 0.8 * trial["fixes_accepted"] and nees["mean"] > 0 and "mean NEES" in table


def test_durability_ends_with_a_named_cause_and_its_counts(small_floor, tmp_path):
    from sim_fleet._experiments import durability

    config = load_config("test-small", sim=DRIFTY)
    report = durability(config, small_floor.path, tmp_path, route="A,C", waypoints=CORRIDOR, max_minutes=1.0,
                        seed=3)
    (trial,) = report["trials"]
    # How long it lasts is chaotic (a metre of error ends it at a wall: with the 64 x 48 camera's fixes
    # taken by p_right, seed 3 collides after 5.0 m), so the cause is not pinned; it must be one these
    # caps allow (2.59 km is out of reach in a minute, and nothing interrupts it) and what it names
    # must have happened.
    evidence = {"collision": trial["collisions"] >= 1, "lost": trial["lost_s"] >= 29.9,
                "no_path": trial["time_s"] >= 10.0, "stuck": trial["time_s"] >= 60.0,
                "time_cap": trial["time_s"] >= 60.0}
    assert trial["cause"] in evidence and evidence[trial["cause"]], trial
    assert 0 < trial["time_s"] <= 60.0 + 0.1 and trial["distance_m"] > 2.0
    assert trial["requests"] >= 5 and sum(trial["replies"].values()) <= trial["requests"]
    assert trial["fixes_accepted"] + trial["fixes_rejected"] <= trial["replies"].get("ok", 0)
    assert trial["collisions"] >= (trial["cause"] == "collision")
    # A cycle is A -> C -> A: two legs reached, and at least twice the straight A-C distance driven.
    assert trial["cycle_m"] > 30.0 and trial["cycles"] == trial["legs_reached"] // 2
    assert trial["distance_m"] >= trial["cycles"] * 2 * math.dist(CORRIDOR["A"], CORRIDOR["C"])
    assert cv2.imread(str(tmp_path / trial["picture"])) is not None
    assert "Table VII" in (tmp_path / "tables.md").read_text()
    # A tight cap stops it by distance instead.
    capped = durability(config, small_floor.path, tmp_path / "capped", route="A,C", waypoints=CORRIDOR,
                        max_km=0.003, seed=3)
    assert capped["trials"][0]["cause"] == "distance_cap" and capped["trials"][0]["distance_m"] >= 3.0
    # And a CPU budget ends it with its report too.
    budget = durability(config, small_floor.path, tmp_path / "budget", route="A,C", waypoints=CORRIDOR,
                        max_wall_minutes=1e-6, seed=3)
    assert budget["trials"][0]["cause"] == "wall_cap" and (tmp_path / "budget" / "report.json").is_file()
