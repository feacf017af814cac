"""``make interop``: ``vgm agent --source ros2`` against an independent ROS 2, hiroz (ZettaScale's ROS 2
over Zenoh in Rust, its own rmw_zenoh code), through a robot's router as rmw_zenoh runs it.

The robot is ``vgm-ros2-peer`` (``tests/ros2_peer/src/main.rs``): a peer that listens on localhost only
and knows its router, publishing a walk on the built-in floor rendered by the map's simulated camera
(the default 320 x 240 camera, ``realistic``) with its CameraInfo and Odometry, the camera mounted
looking out of the robot's left side by a latched ``/tf_static``, and doing to the agent what a Nav2
bring-up does (graph, lifecycle, parameters, ``/map``, a hint, AMCL's services).
The fleet (a scheduler and a worker) is on a router of its own; the agent reaches the robot's with
``--ros2-connect`` in client mode. Two runs: ``managed`` (the peer brings the node up as Nav2's
lifecycle manager does, on this machine's clock) and ``sim-time`` (the node brings itself up;
``/clock`` from the peer drives every stamp). Each check is printed, the x-y error of ``amcl_pose``
against the walk's truth too, with a plot (``OUT/errors.png``); the exit status is 1 if any failed.

    python tests/ros2_peer/interop.py [--out out/interop] [--map DIR] [--peer BIN] [--runs managed,sim-time]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from fleet.mapdb import open_map  # noqa: E402
from fleet.nav2_map import occupancy2grid  # noqa: E402
from sim_fleet import free_endpoint, start_process, stop_processes, vgm_command, wait_until_serving  # noqa: E402

NAMESPACE, NODE = "/robot_7", "vgm_localization"
START = np.array([20.0, 10.4, 0.0])  # the built-in floor's corridor; the odom frame starts here
VELOCITY = np.array([0.25, 0.0, 0.04])  # world x, y (m/s) and yaw rate (rad/s): its frames keep their edges
HINT_OFFSET = np.array([0.3, -0.2, 0.1])  # initialpose is a rough hint: the fixes correct it
WALK_S, FPS, ODOM_HZ, HOLD_S = 14.0, 2.0, 50.0, 1.5
SIM_START_S = 1000.0  # the peer's /clock starts there
# The camera looks out of the robot's left side (robot_state_publisher's /tf_static says so): the body
# drives along the corridor sideways to where the camera looks, and the agent must take the mount from
# tf to get the body's yaw and its odometry right.
MOUNT_YAW = math.pi / 2
PARAMETERS = {"use_sim_time", "global_frame_id", "odom_frame_id", "transform_tolerance", "tf_broadcast",
              "search_turn", "max_search_turn_speed"}
SERVICES = {f"{NAMESPACE}/reinitialize_global_localization std_srvs/srv/Empty",
            f"{NAMESPACE}/request_nomotion_update std_srvs/srv/Empty",
            *(f"{NAMESPACE}/{NODE}/{name} lifecycle_msgs/srv/{kind}" for name, kind in (
                ("get_state", "GetState"), ("change_state", "ChangeState"),
                ("get_available_states", "GetAvailableStates"),
                ("get_available_transitions", "GetAvailableTransitions"),
                ("get_transition_graph", "GetAvailableTransitions"))),
            *(f"{NAMESPACE}/{NODE}/{name} rcl_interfaces/srv/{kind}" for name, kind in (
                ("list_parameters", "ListParameters"), ("get_parameters", "GetParameters"),
                ("set_parameters", "SetParameters"), ("set_parameters_atomically", "SetParametersAtomically"),
                ("describe_parameters", "DescribeParameters"), ("get_parameter_types", "GetParameterTypes")))}
TOPICS = {f"{NAMESPACE}/amcl_pose geometry_msgs/msg/PoseWithCovarianceStamped", "/tf tf2_msgs/msg/TFMessage",
          "/map nav_msgs/msg/OccupancyGrid", f"{NAMESPACE}/particlecloud geometry_msgs/msg/PoseArray"}


def walk(t):
    """The camera's true pose (x, y, yaw) at t s of the walk: a gentle left arc down the corridor."""
    t = np.asarray(t, float)
    return np.stack([START[0] + VELOCITY[0] * t, START[1] + VELOCITY[1] * t, START[2] + VELOCITY[2] * t], -1)


def body(t):
    """The robot's true pose: the camera's, turned back by its mount."""
    return walk(t) - np.array([0.0, 0.0, MOUNT_YAW])


def odom_pose(t):
    """Its odometry's pose: the body in the frame where it began (no drift: the EKF's is its fixes' job)."""
    start = body(0.0)
    x, y, yaw = body(t) - start
    c, s = math.cos(-start[2]), math.sin(-start[2])
    return c * x - s * y, s * x + c * y, yaw


def ensure_map(path: Path) -> Path:
    if not (path / "meta.json").exists():
        print(f"building the built-in floor's map (0.8 m grid, the default camera) in {path} ...", flush=True)
        subprocess.run(vgm_command("map", "build", "--grid", "0.8", "--out", path, "--no-progress"), check=True,
                       cwd=REPO)
    return path


def write_sequence(db, folder: Path) -> dict:
    """The walk for the peer: mono8 frames (raw bytes), their CameraInfo, odometry at 50 Hz (body twist
    with a little noise), the hint. Returns the manifest."""
    from sim_fleet import map_camera

    folder.mkdir(parents=True, exist_ok=True)
    camera, sim = map_camera(db)
    times = np.arange(int(WALK_S * FPS)) / FPS
    frames = sim.render(walk(times), seed=5)
    files = []
    for i, frame in enumerate(frames):
        (folder / f"frame-{i:03d}.raw").write_bytes(np.ascontiguousarray(frame, np.uint8).tobytes())
        files.append({"t": float(times[i]), "file": f"frame-{i:03d}.raw"})
    rng, odometry = np.random.default_rng(0), []
    for t in np.arange(int(WALK_S * ODOM_HZ)) / ODOM_HZ:
        yaw = float(body(t)[2])
        c, s = math.cos(yaw), math.sin(yaw)
        twist = np.array([c * VELOCITY[0] + s * VELOCITY[1], -s * VELOCITY[0] + c * VELOCITY[1], VELOCITY[2]])
        twist = twist + rng.normal(0, 0.02, 3)
        x, y, yaw_odom = odom_pose(t)
        odometry.append({"t": float(t), "x": x, "y": y, "yaw": yaw_odom, "vx": twist[0], "vy": twist[1],
                         "omega": twist[2]})
    manifest = {"camera": {"width": camera.width, "height": camera.height,
                           "k": [float(v) for v in np.asarray(camera.matrix).ravel()],
                           "d": [float(v) for v in np.asarray(camera.distortion).ravel()],
                           "frame_id": "camera_optical_frame"},
                "mount": {"height": float(db.meta["camera"]["mount_height_m"]), "yaw": MOUNT_YAW},
                "hint": [float(v) for v in body(0.0) + HINT_OFFSET], "frames": files, "odometry": odometry,
                "hold_s": HOLD_S}
    (folder / "sequence.json").write_text(json.dumps(manifest))
    return manifest


def build_peer() -> Path:
    folder = REPO / "tests" / "ros2_peer"
    began = time.monotonic()
    # The dev profile (Cargo.toml: dependencies optimized, no debug info) builds once for both uses.
    try:
        subprocess.run(["cargo", "build", "--locked", "--quiet"], cwd=folder, check=True)
    except FileNotFoundError:
        sys.exit("make interop needs Rust's cargo (Debian's cargo package, or rustup) to build tests/ros2_peer")
    print(f"vgm-ros2-peer built in {time.monotonic() - began:.1f} s", flush=True)
    return folder / "target" / "debug" / "vgm-ros2-peer"


def run_once(name: str, db_path: Path, sequence: Path, peer: Path, out: Path, *, managed: bool,
             sim_time: bool) -> dict:
    """One run: the fleet, the robot's router, the agent, then the peer; returns the peer's report."""
    out.mkdir(parents=True, exist_ok=True)
    fleet, fleet_endpoint, robot_endpoint = f"interop-{name}", free_endpoint(), free_endpoint()
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    procs = [start_process(vgm_command("scheduler", "--listen", fleet_endpoint, "--fleet", fleet),
                           output=logs / "scheduler.log", cwd=REPO),
             start_process(vgm_command("worker", "--id", "w0", "--map", db_path, "--connect", fleet_endpoint,
                                       "--fleet", fleet), output=logs / "worker.log", cwd=REPO),
             start_process(vgm_command("router", "--listen", robot_endpoint), output=logs / "router.log", cwd=REPO)]
    try:
        wait_until_serving(fleet_endpoint, fleet, workers=1, timeout_s=180)
        run_s = 90 + WALK_S
        agent_args = ["agent", "--source", "ros2", "--namespace", NAMESPACE, "--map", db_path, "--seconds", run_s,
                      "--connect", fleet_endpoint, "--fleet", fleet, "--ros2-connect", robot_endpoint,
                      "--log", out / "robot_7.mcap", "--json"]
        agent_args += ["--managed"] * managed + ["--use-sim-time"] * sim_time
        agent = start_process(vgm_command(*agent_args), output=logs / "agent.log", cwd=REPO)
        procs.append(agent)
        report_path = out / "peer.json"
        command = [str(peer), "--router", robot_endpoint, "--sequence", str(sequence), "--out", str(report_path),
                   "--namespace", NAMESPACE, "--node", NODE] + ["--managed"] * managed + ["--sim-time"] * sim_time
        began = time.monotonic()
        with open(logs / "peer.log", "wb") as log:
            done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, timeout=run_s + 60)
        print(f"{name}: the peer ran {time.monotonic() - began:.0f} s, exit {done.returncode}", flush=True)
        if done.returncode != 0 or not report_path.exists():
            tail = (logs / "peer.log").read_text(errors="replace")[-2000:]
            return {"failed": f"the peer exited {done.returncode}: {tail}"}
        return json.loads(report_path.read_text())
    finally:
        stop_processes(procs, grace_s=10)


def judge(name: str, report: dict, db, *, managed: bool, sim_time: bool) -> tuple[list, np.ndarray]:
    """The checks of one run (``(what, passed, detail)``) and its pose errors over the walk ``(t, error m)``."""
    checks = []

    def check(what: str, passed: bool, detail="") -> None:
        checks.append((f"{name}: {what}", bool(passed), str(detail)))

    if "failed" in report:
        check("the peer ran", False, report["failed"])
        return checks, np.zeros((0, 2))
    check("the agent's node is in the graph", report["agent_in_graph"], report["nodes"])
    check("its topics, with their types", TOPICS <= set(report["topics"]), sorted(TOPICS - set(report["topics"])))
    check("its services: lifecycle, parameters, AMCL's", set(report["services"]) >= SERVICES,
          sorted(SERVICES - set(report["services"])))
    want = (["unconfigured", "configure true", "inactive", "activate true", "active"] if managed else ["active"])
    check("lifecycle " + ("brought up by the peer" if managed else "active by itself"), report["lifecycle"] == want,
          report["lifecycle"])
    p = report["parameters"]
    check("parameters listed", PARAMETERS <= set(p["names"]), p["names"])
    check("parameters read", p["before"] == {"transform_tolerance": 0.1, "use_sim_time": sim_time,
                                             "global_frame_id": "map", "tf_broadcast": True}, p["before"])
    refused = [(s["successful"], s["reason"]) for s in p["set"]]
    check("a set taken, out-of-range / read-only / unknown refused with reasons",
          [ok for ok, _ in refused] == [True, False, False, False] and all(r for _, r in refused[1:])
          and p["after"] == [0.15, sim_time], refused)
    grid = occupancy2grid(db.occupancy)
    maps = report["maps"]
    expected_map = {"frame_id": "map", "width": grid.shape[1], "height": grid.shape[0],
                    "free": int((grid == 0).sum()), "occupied": int((grid == 100).sum())}
    check("/map latched: the map database's occupancy", len(maps) == 1 and all(
        maps[0][k] == v for k, v in expected_map.items()) and abs(maps[0]["resolution"] - db.occupancy.resolution_m)
        < 1e-6 and np.allclose([maps[0]["origin_x"], maps[0]["origin_y"]], db.occupancy.origin_xy), maps)
    check("initialpose answered", report["hint_answered"])
    t0 = report["t0_ns"]
    poses = np.array(report["poses"], float).reshape(-1, 5)
    t = (poses[:, 0] - t0) / 1e9
    during = (t >= 0) & (t <= WALK_S)
    truth = body(t[during])
    errors = np.hypot(*(poses[during, 1:3] - truth[:, :2]).T)
    yaw_errors = np.degrees(np.abs(np.angle(np.exp(1j * (poses[during, 3] - truth[:, 2])))))
    if sim_time:  # every stamp out is the simulator's: within the peer's clock since it started
        stamps_ok = bool(len(poses)) and (poses[:, 0] / 1e9 >= SIM_START_S).all() and (
            poses[:, 0] / 1e9 < SIM_START_S + 300).all()
    else:
        stamps_ok = bool(len(poses)) and (abs(poses[:, 0] / 1e9 - time.time()) < 600).all()
    check("amcl_pose stamped on " + ("the simulator's /clock" if sim_time else "this machine's clock"), stamps_ok,
          f"{poses[:1, 0] / 1e9}")
    summary = (f"{during.sum()} poses in {WALK_S:g} s; x-y error median {np.median(errors):.3f} m, "
               f"p90 {np.percentile(errors, 90):.3f} m, max {errors.max():.3f} m; yaw error median "
               f"{np.median(yaw_errors):.2f} deg, max {yaw_errors.max():.2f} deg" if len(errors) else "no poses")
    check("the agent localizes the robot (amcl_pose against the truth)", len(errors) >= 6 * WALK_S
          and np.median(errors) < 0.5 and np.percentile(errors, 90) < 1.0, summary)
    check("the body's yaw: the camera's mount taken from /tf_static", len(errors) and np.median(yaw_errors) < 3.0,
          summary)
    transforms = report["transforms"]
    check("/tf: map -> odom", len(transforms) >= 3 * WALK_S and all(
        (tf["parent"], tf["child"]) == ("map", "odom") for tf in transforms), f"{len(transforms)} transforms")
    check("a late amcl_pose subscription gets the latched pose", report["late_pose"])
    check("reinitialize_global_localization answered", report["reinitialize"]["ok"], report["reinitialize"])
    check("request_nomotion_update answered", report["request_nomotion_update"]["ok"],
          report["request_nomotion_update"])
    check("the search's hypotheses on particlecloud", len(report["particlecloud"]) >= 1 and all(
        n >= 1 for n in report["particlecloud"]), f"{report['particlecloud']} poses each")
    if managed:
        states = report["deactivated"]
        check("deactivated, it falls silent", states[:2] == ["deactivate true", "inactive"]
              and states[2].endswith(": 0"), states)
    return checks, np.stack([t[during], errors], 1) if len(errors) else np.zeros((0, 2))


def plot(errors: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, track in errors.items():
        if len(track):
            ax.plot(track[:, 0], track[:, 1], label=f"{name} (median {np.median(track[:, 1]):.2f} m)")
    ax.set_xlabel("walk time (s)")
    ax.set_ylabel("amcl_pose x-y error (m)")
    ax.set_title("vgm agent --source ros2 driven by hiroz over rmw_zenoh (320 x 240 realistic)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "out" / "interop")
    parser.add_argument("--map", type=Path, default=None, help="a map of the built-in floor (default: built in OUT)")
    parser.add_argument("--peer", type=Path, default=None, help="the peer's binary (default: cargo build it)")
    parser.add_argument("--runs", default="managed,sim-time")
    args = parser.parse_args(argv)
    runs = {"managed": {"managed": True, "sim_time": False}, "sim-time": {"managed": False, "sim_time": True}}
    chosen = [r for r in args.runs.split(",") if r]
    if not chosen or any(r not in runs for r in chosen):
        parser.error(f"--runs: some of {', '.join(runs)}")
    began = time.monotonic()
    peer = args.peer or build_peer()
    db_path = ensure_map(args.map or args.out / "map")
    db = open_map(db_path)
    write_sequence(db, args.out / "sequence")
    checks, errors = [], {}
    for name in chosen:
        report = run_once(name, db_path, args.out / "sequence", peer, args.out / name, **runs[name])
        found, errors[name] = judge(name, report, db, **runs[name])
        checks += found
    plot(errors, args.out / "errors.png")
    width = max(len(what) for what, _, _ in checks)
    for what, passed, detail in checks:
        shown = detail[:200] if not passed or "error" in detail else ""
        print(f"{'ok  ' if passed else 'FAIL'} {what:<{width}}  {shown}")
    failed = sum(not passed for _, passed, _ in checks)
    print(f"results in {args.out} (errors.png, */peer.json, */logs), {time.monotonic() - began:.0f} s")
    print(f"interop: {len(checks) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
