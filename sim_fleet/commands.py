"""The fleet simulator's commands: ``vgm demo``, ``eval``, ``localize``, ``agent``, ``sim``, ``loadtest``,
``soak``, ``fuzz``, ``navigate-eval``, ``relocalize-eval``, ``durability``.

Those that take a map default to the built-in floor's, built on first use (as ``vgm demo`` does),
so that each runs on a clean checkout as written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

from fleet import cli
from fleet.cli import add_command
from fleet.config import Config
from robot_agent.commands import recording, rerun_options, ros2_namespace_of

log = logging.getLogger("vgm")

BUILTIN_GRID_M = 0.8  # a few minutes on a CPU


def builtin_map(config: Config, path: Path, *, device: str = "cpu") -> Path:
    """The built-in floor's map at ``path``: the one there if it was built with ``config``'s grid and
    camera, else built now."""
    import map_builder
    from fleet.mapdb import MapFormatError, open_map

    try:
        db = open_map(path)
        if abs(db.grid_m - config.map.grid_m) > 1e-9:
            raise MapFormatError(f"{path} has grid {db.grid_m} m, {config.map.grid_m} m is asked for")
        camera = db.meta["camera"]
        if (camera["width"], camera["height"]) != (config.camera.width, config.camera.height):
            raise MapFormatError(f"{path} was built for a {camera['width']} x {camera['height']} camera")
        log.info("using the built-in floor's map in %s", path)
        return path
    except (FileNotFoundError, MapFormatError, ValueError) as why:
        log.info("building the built-in floor's map in %s (%s)", path, why)
    return map_builder.main(config, out=path, device=device, force=True)


def default_map(args: argparse.Namespace, *, grid_m: float = BUILTIN_GRID_M) -> Path:
    """``maps/builtin-floor-s0-g0.8`` (with the preset's name for ``-c``), built on first use: the
    map ``vgm map build --grid 0.8`` makes, and ``vgm demo``'s."""
    preset = f"-{Path(args.config).stem}" if args.config else ""
    path = Path("maps") / f"builtin-floor-s0-g{grid_m:g}{preset}"
    return builtin_map(cli.config(args, map={"grid_m": grid_m}), path, device=getattr(args, "device", "cpu"))


def map_option(parser: argparse.ArgumentParser, what: str = "map folder") -> None:
    parser.add_argument("--map", type=Path, default=None,
                        help=f"{what} (default: the built-in floor's, built on first use)")


def map_dir(args: argparse.Namespace) -> Path:
    """``--map``, else the built-in floor's map."""
    if args.map is None:
        args.map = default_map(args)
    return args.map


def cmd_eval(args: argparse.Namespace) -> int:
    from sim_fleet import evaluate

    if args.turn is not None or args.cameras is not None:
        from sim_fleet._turn_eval import main as turn_eval

        if args.turn is not None and args.cameras is not None:
            raise SystemExit("vgm eval: --turn and --cameras are two experiments; give one")
        if args.dataset is not None and args.cameras is not None:
            raise SystemExit("vgm eval: a dataset's turns come from its poses.csv groups (--turn), not --cameras")
        out = turn_eval(args.map or [default_map(args)], out=args.out, queries=args.queries, seed=args.seed,
                        device=args.device, turn=args.turn, rig_yaws_deg=args.cameras, dataset=args.dataset,
                        preset=args.camera, clutter=args.clutter, config=cli.config(args), score=cli.score(args))
        print(f"report: {out / 'turn-report.json'}, tables: {out / 'turn-tables.md'}, "
              f"plot: {out / 'turn-error-cdf.png'}")
        return 0

    out = evaluate(args.map or [default_map(args)], queries=args.queries, seed=args.seed, device=args.device,
                   out=args.out, window=args.window, dataset=args.dataset, bits=args.bits, scene=args.scene,
                   score=cli.score(args))
    print(f"report: {out / 'report.json'}, tables: {out / 'tables.md'}, plot: {out / 'error_cdf.png'}")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    from sim_fleet import localize

    answer = localize(args.map, args.image, args.camera, window=args.window, device=args.device, top_k=args.top_k,
                      score=cli.score(args))
    if args.json:
        print(json.dumps(answer, indent=2))
    elif answer["status"] != "ok":
        print(f"{answer['status']}: {answer.get('reason', 'no pose')}")
    else:
        sd = [math.sqrt(answer["covariance"][i][i]) for i in range(3)]
        print(f"pose x = {answer['x']:.3f} m, y = {answer['y']:.3f} m, yaw = {answer['yaw']:.4f} rad "
              f"(score {answer['score']:.3f}, {answer['edges']} edges, {answer['match_ms']:.1f} ms)")
        print(f"  std dev x {sd[0]:.3f} m, y {sd[1]:.3f} m, yaw {sd[2]:.4f} rad; "
              f"ambiguity {answer['ambiguity']:.3f} (second best / best)")
        for i, h in enumerate(answer["hypotheses"]):
            print(f"  {i + 1}. x = {h['x']:.2f}, y = {h['y']:.2f}, yaw = {h['yaw']:.3f}, score {h['score']:.3f}")
    return 0 if answer["status"] == "ok" else 1


def cmd_demo(args: argparse.Namespace) -> int:
    import map_builder
    from fleet.mapdb import open_map

    started = time.perf_counter()
    out = Path(args.out)
    config = cli.config(args, map={"grid_m": args.grid})
    path = default_map(args, grid_m=args.grid)
    db = open_map(path)
    picture = map_builder.show_map(db, out / "builtin-floor.png")
    fleet = None
    if args.robots > 0:
        from sim_fleet._demo import run_fleet

        fleet = run_fleet(config, path, out, robots=args.robots, seconds=args.seconds, device=args.device,
                          rig_yaws_deg=args.cameras)
    rrd = recording(args, [r["log"] for r in (fleet or {}).get("robots", []) if r.get("log")],
                    default=out / "fleet.rrd", always=True, db=db)
    info = db.summary()
    print()
    if fleet is not None:
        print("| robot | requests | ok replies | fixes accepted / rejected | median error [m] | max error [m] | "
              "goals left |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for r in fleet["robots"]:
            print(f"| {r['robot_id']} | {r['requests']} | {r['replies'].get('ok', 0)} | {r['fixes_accepted']} / "
                  f"{r['fixes_rejected']} | {r['median_xy_error_m']:.2f} | {r['max_xy_error_m']:.2f} | "
                  f"{r['goals_left']} |")
        print()
    print(f"demo finished in {time.perf_counter() - started:.0f} s")
    print(f"  map database  {path}  ({info['templates']} templates at {info['grid_m']:g} m, "
          f"{info['bytes'] / 1e6:.0f} MB, built on {info['build']['device']})")
    print(f"  picture       {picture}  (occupancy, template positions, one panorama)")
    if fleet is not None:
        print(f"  trajectories  {fleet['trajectories']}  (truth thin, fused thick)")
        print(f"  MCAP logs     {fleet['logs']}/  (open in Foxglove; replay with vgm play)")
    if rrd is not None:
        print(f"  rerun         {rrd}  (map, trajectories, covariance, Fig. 6; open with: rerun {rrd})")
    print(f"  inspect       vgm map info {path}")
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    config = cli.config(args)
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    if args.namespace and args.source != "ros2":
        raise ValueError("--namespace is for --source ros2")
    if args.ros2_log and args.source == "ros2":
        raise ValueError("--ros2-log is for the other sources: the ros2 source's log has its ROS 2 channels anyway")
    # A ROS 2 robot given by its namespace alone is named after it (/robot_7: robot_7).
    named = (args.namespace or "").rstrip("/").rsplit("/", 1)[-1] or "robot-0"
    robot_ids = [f"robot-{i}" for i in range(args.robots)] if args.robots else (args.robot_id or [named])
    if args.source == "sim":
        from sim_fleet._drive import run

        if len(robot_ids) != 1 or not args.start or len(args.start) != 1:
            raise ValueError("--source sim drives one robot: one --robot-id and one --start X,Y,YAW")
        results = [run(config, map_dir(args), robot_id=robot_ids[0], start=args.start[0], goals=args.goal or [],
                       seconds=args.seconds, connect=connect, fleet=args.fleet, log_path=args.log,
                       device=args.device, known_start=not args.global_start, rig_yaws_deg=args.cameras,
                       ros2_namespace=ros2_namespace_of(robot_ids[0]) if args.ros2_log else None)]
    else:
        from robot_agent import run_agents

        if args.start and len(args.start) == 1 and len(robot_ids) > 1:
            raise ValueError(f"give one --start per robot ({len(robot_ids)}), or none to localize globally")
        log_paths = [args.log] if len(robot_ids) == 1 else [args.log.parent / f"{r}.mcap" for r in robot_ids]
        ros2 = None  # per robot: the ROS 2 options; each "namespace" is also that of the log's ROS 2 channels
        if args.source == "ros2":
            if args.namespace and len(robot_ids) > 1:
                raise ValueError("--namespace names one robot's namespace: without it each is /<robot-id>")
            ros2 = [{"namespace": args.namespace or ros2_namespace_of(r), "domain": args.domain,
                     "image_topic": args.image_topic, "odom_topic": args.odom_topic, "tf_topic": args.tf_topic,
                     "initial_pose_topic": args.initialpose_topic, "map_frame": args.map_frame,
                     "odom_frame": args.odom_frame,
                     "map_topic": None if args.map_topic == "none" else args.map_topic,
                     "use_sim_time": args.use_sim_time, "search_turn": args.search_turn,
                     "pose_topic": args.pose_topic,
                     "hypotheses_topic": None if args.hypotheses_topic == "none" else args.hypotheses_topic,
                     "autostart": not args.managed, "node_name": args.node_name,
                     "tf_static_topic": None if args.tf_static_topic == "none" else args.tf_static_topic}
                    for r in robot_ids]
        elif args.ros2_log:
            ros2 = [{"namespace": ros2_namespace_of(r)} for r in robot_ids]
        results = run_agents(config, map_dir(args), source=args.source, robot_ids=robot_ids, starts=args.start,
                             goals=args.goal or [], seconds=args.seconds, connect=connect, fleet=args.fleet,
                             zenoh_config=args.zenoh, log_paths=log_paths, camera_file=args.camera, video=args.video,
                             zenoh_odometry=args.zenoh_odometry, ros2=ros2, rig_yaws_deg=args.cameras,
                             ros2_connect=args.ros2_connect or (), ros2_mode=args.ros2_mode)
        for result in results:
            result.pop("trajectory")
    rrd = recording(args, [r["log"] for r in results if r.get("log")], default=args.log.with_suffix(".rrd"),
                    map_dir=map_dir(args))
    for result in results:
        if rrd is not None:
            result["rerun"] = str(rrd)
        line = (f"{result['robot_id']}: {result['requests']} requests {result['replies']}, fixes accepted "
                f"{result['fixes_accepted']} rejected {result['fixes_rejected']}")
        if "frames" in result:
            line += (f"; {result['frames']} frames, {result['odometry']} odometry, {result['commands']} commands, "
                     f"{result['bad_messages']} bad messages")
        if math.isfinite(result["median_xy_error_m"]):
            line += f"; x-y error median {result['median_xy_error_m']:.3f} m, max {result['max_xy_error_m']:.3f} m"
        else:
            line += f"; final pose {result.get('final_pose')} (no ground truth)"
        line += f"; log {result['log']}"
        print(json.dumps(result) if args.json else line, flush=True)
    if rrd is not None and not args.json:
        print(f"rerun recording {rrd}  (open with: rerun {rrd})")
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from sim_fleet._world import main

    # Like every other process, it finds the fleet at the scheduler's default endpoint unless told.
    connect = args.connect or ([] if args.zenoh else ["tcp/127.0.0.1:7447"])
    main(cli.config(args), map_dir(args), robots=args.robots, seconds=args.seconds, connect=connect,
         listen=args.listen or [], fleet=args.fleet, zenoh_config=args.zenoh, starts=args.start or [],
         device=args.device, seed=args.seed, encoding="jpeg" if args.jpeg else "gray8", rig_yaws_deg=args.cameras)
    return 0


def cmd_loadtest(args: argparse.Namespace) -> int:
    from sim_fleet._loadtest import main

    connect = args.connect[0] if args.connect else None
    return main(map_dir(args), robots=args.robots, rate_hz=args.rate, duration_s=args.seconds, workers=args.workers,
                device=args.device, out=args.out, connect=connect, fleet=args.fleet, frames=args.frames,
                deadline_s=args.deadline_ms / 1e3, global_search=args.global_search, schedulers=args.schedulers,
                generators=args.generators, hostile=args.hostile, hostile_rate_hz=args.hostile_rate,
                frames_file=args.frames_file, save_frames_to=args.save_frames)


def _waypoint(text: str) -> tuple[str, tuple[float, float]]:
    name, _, xy = text.partition("=")
    if not name.strip() or not xy:
        raise argparse.ArgumentTypeError(f"expected NAME=X,Y (e.g. A=3.5,12), got {text!r}")
    return name.strip(), cli.point(xy)


def cmd_navigate_eval(args: argparse.Namespace) -> int:
    from sim_fleet._experiments import navigate_eval

    navigate_eval(cli.config(args), map_dir(args), args.out, routes=args.route, seed=args.seed,
                  waypoints=dict(args.waypoint or []), device=args.device, max_minutes=args.max_minutes,
                  logs=args.logs, camera_preset=args.camera, rig_yaws_deg=args.cameras)
    print(f"report: {args.out / 'report.json'}, tables: {args.out / 'tables.md'}, pictures: {args.out}/trial-*.png")
    return 0


def cmd_relocalize_eval(args: argparse.Namespace) -> int:
    from sim_fleet._relocalize import relocalize_eval, table

    report = relocalize_eval(cli.config(args), map_dir(args), args.out, trials=args.trials, seconds=args.seconds,
                             seed=args.seed, kidnap=args.kidnap, kidnap_m=args.kidnap_m, device=args.device,
                             camera_preset=args.camera, rig_yaws_deg=args.cameras)
    print(table(report))
    print(f"report: {args.out / 'report.json'}, picture: {args.out / report['cdf']}")
    return 0


def cmd_durability(args: argparse.Namespace) -> int:
    from sim_fleet._experiments import durability

    durability(cli.config(args), map_dir(args), args.out, route=args.route, trials=args.trials, seed=args.seed,
               waypoints=dict(args.waypoint or []), device=args.device, max_minutes=args.max_minutes,
               max_km=args.max_km, lost_s=args.lost_s, stop_on_collision=not args.keep_going_after_collision,
               max_wall_minutes=args.max_wall_minutes, camera_preset=args.camera)
    print(f"report: {args.out / 'report.json'}, tables: {args.out / 'tables.md'}, pictures: {args.out}/trial-*.png")
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    from sim_fleet._soak import Chaos, main

    chaos = Chaos(kill_worker_every_s=args.kill_worker_every or None, restart_scheduler_at_s=args.restart_scheduler_at,
                  kill_router_every_s=args.kill_router_every or None)
    return main(cli.config(args), map_dir(args), robots=args.robots, duration_s=args.seconds, chaos=chaos,
                out=args.out, device=args.device, seed=args.seed, routers=args.routers)


def cmd_fuzz(args: argparse.Namespace) -> int:
    from sim_fleet._fuzz import main

    return main(map_dir(args), count=args.messages, out=args.out, seed=args.seed, device=args.device,
                families=args.families, family_count=args.family_messages, message_timeout_s=args.message_timeout,
                config_preset=args.config)


def fuzz_families(text: str) -> tuple[str, ...]:
    """``--families A,B,...``: some of ``vgm fuzz``'s families (``all``: every one)."""
    from sim_fleet._fuzz import FAMILIES

    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if names == ("all",):
        return FAMILIES
    unknown = [name for name in names if name not in FAMILIES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown fuzz families {', '.join(unknown) or text!r}; "
                                         f"the families are {', '.join(FAMILIES)} (or all)")
    return names


def rig_option(parser: argparse.ArgumentParser, who: str) -> None:
    """``--cameras N|YAW,...``: a simulated rig of the map's camera (:mod:`sim_fleet._rig`)."""
    parser.add_argument("--cameras", type=cli.rig, default=None, metavar="N|YAW,...",
                        help=f"a rig for {who}: N cameras evenly around the body (the first ahead) or their mount "
                             "yaws in degrees, every request one query of all (default: one camera)")


def add_commands(commands: argparse._SubParsersAction) -> None:
    ev = add_command(commands, "eval", cmd_eval,
                     help="the paper's accuracy evaluation on rendered queries",
                     description="Random poses -> rendered camera frames -> matching -> Tables II, III.")
    ev.add_argument("--map", type=Path, action="append", default=None,
                    help="map folder (repeat for several; default: the built-in floor's, built on first use)")
    ev.add_argument("--queries", type=int, default=50, help="queries per map (default 50, like the paper)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the query poses (default 0)")
    cli.device_option(ev)
    ev.add_argument("--out", type=Path, default=Path("out/eval"), help="results folder (default out/eval)")
    ev.add_argument("--window", type=cli.window_size, default=None, metavar="M_D,M_THETA",
                    help="narrowed search around the true pose instead of global (metres, radians)")
    ev.add_argument("--bits", type=int, choices=(8, 2), default=8,
                    help="template storage on the device: 8 (uint8) or 2 (2-bit codes, a quarter of the memory)")
    cli.score_option(ev)
    ev.add_argument("--dataset", type=Path, default=None,
                    help="a recorded dataset folder (camera.toml, poses.csv, images) instead of rendered queries")
    ev.add_argument("--scene", type=Path, default=None,
                    help="render the queries from this mesh (in the maps' coordinates) instead of each map's "
                         "model.glb: the building as it is now, e.g. with its furniture moved out")
    ev.add_argument("--turn", type=cli.positive_int, default=None, metavar="K",
                    help="K frames per pose over a full turn in place, stitched into one query: reports 1, 2, 3 "
                         "and K frames side by side (with --dataset: its poses.csv groups are the turns)")
    ev.add_argument("--cameras", type=cli.rig, default=None, metavar="N|YAW,...",
                    help="a rig: N cameras evenly around the robot, or their mount yaws in degrees; every "
                         "query is one of all cameras (reports 1, 2, 3 and N cameras)")
    ev.add_argument("--camera", default=None, metavar="PRESET",
                    help="simulated camera preset with --turn/--cameras: plain, realistic or busy (default realistic)")
    ev.add_argument("--clutter", type=cli.people_carts, default=None, metavar="PEOPLE,CARTS",
                    help="people and carts walking the floor with --turn/--cameras (default none)")

    loc = add_command(commands, "localize", cmd_localize,
                      help="one photo -> pose on a map",
                      description="Localize one camera image on a map.")
    loc.add_argument("--map", type=Path, required=True, help="map folder")
    loc.add_argument("--image", type=Path, required=True, help="camera image")
    loc.add_argument("--camera", type=Path, required=True, help="camera.toml calibration")
    loc.add_argument("--window", type=cli.window, default=None, metavar="X,Y,YAW,M_D,M_THETA",
                     help="narrowed search (Eq. 18); default global")
    cli.device_option(loc)
    loc.add_argument("--top-k", type=int, default=5, help="hypotheses to list (default 5)")
    cli.score_option(loc)
    loc.add_argument("--json", action="store_true", help="machine-readable output")

    agent = add_command(commands, "agent", cmd_agent,
                        help="robot agents against a scheduler (simulated, networked or a camera)",
                        description="Run robot agents: camera -> requests -> EKF -> navigation, logged. "
                                    "Several robots (zenoh source) share one process and session.")
    map_option(agent, "map folder (its model renders the camera)")
    agent.add_argument("--robot-id", action="append", default=None,
                       help="the robot's name (default robot-0; repeatable with --source zenoh)")
    agent.add_argument("--robots", type=int, default=0, metavar="N",
                       help="robots robot-0 ... robot-N-1 (vgm sim's names) instead of --robot-id")
    agent.add_argument("--source", choices=("sim", "zenoh", "camera", "ros2"), default="sim",
                       help="sim: frames rendered at a simulated true pose in this process; zenoh: vgm sim's "
                            "(or a robot's) camera and odometry topics, commands back; camera: --video; "
                            "ros2: a ROS 2 robot's topics over rmw_zenoh, amcl_pose and /tf out (docs/ros2.md)")
    agent.add_argument("--start", type=cli.pose, action="append", default=None, metavar="X,Y,YAW",
                       help="start pose (sim: the true one, required; zenoh/camera: known starts, one per "
                            "robot; without, each localizes globally first)")
    agent.add_argument("--global-start", action="store_true",
                       help="sim: do not tell the agent its start: it localizes globally first")
    agent.add_argument("--camera", type=Path, action="append", default=None, metavar="CAMERA.toml",
                       help="intrinsics (required for --source camera; zenoh: default the map's camera); repeat it "
                            "with --video for a rig, one camera.toml (its yaw_offset_deg the mount) per video")
    agent.add_argument("--video", action="append", default=None, metavar="0|PATH|URL",
                       help="--source camera: a device index, a video file (played in real time) or a URL; "
                            "repeated: a rig's cameras in --camera's order (files paired frame by frame, to the "
                            "shortest; devices by their newest frames)")
    rig_option(agent, "sim and zenoh (vgm sim --cameras)")
    agent.add_argument("--zenoh-odometry", action="store_true",
                       help="--source camera: odometry from vgm/<fleet>/robot/<id>/odom, commands to .../cmd_vel "
                            "(default: none; the EKF runs on fixes alone and nothing is driven)")
    ros2 = agent.add_argument_group("--source ros2 (docs/ros2.md)")
    ros2.add_argument("--namespace", default=None, metavar="/NS",
                      help="the robot's ROS 2 namespace (default /<robot-id>; without --robot-id it names the robot)")
    ros2.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    ros2.add_argument("--image-topic", default="camera/image_raw",
                      help="raw image topic, relative to the namespace (default camera/image_raw; also /compressed, "
                           "and camera_info beside it)")
    ros2.add_argument("--odom-topic", default="odom",
                      help="the robot's nav_msgs/Odometry, relative to the namespace (default odom; e.g. "
                           "odometry/filtered after robot_localization)")
    ros2.add_argument("--tf-topic", default="/tf", help="map -> odom goes here (default /tf; tf in a namespaced Nav2)")
    ros2.add_argument("--tf-static-topic", default="/tf_static",
                      help="the camera's mount on base_footprint/base_link, from the chain to the image's frame_id "
                           "(default /tf_static; tf_static in a namespaced Nav2; none: a level camera ahead)")
    ros2.add_argument("--initialpose-topic", default="initialpose",
                      help="pose hints (default initialpose: the robot's own, <ns>/initialpose; /initialpose, "
                           "which any node may publish on, only for a robot alone on its domain)")
    ros2.add_argument("--map-topic", default="/map",
                      help="the fleet map's occupancy goes here, latched, for Nav2 (default /map; map in a "
                           "namespaced Nav2; none: no map, where a map_server serves it)")
    ros2.add_argument("--ros2-connect", action="append", default=None, metavar="ENDPOINT",
                      help="the robot's rmw_zenoh router (e.g. tcp/localhost:7447): its ROS 2 topics go through a "
                           "session of their own there, the fleet's through --connect (default: both through the "
                           "fleet's session, one router)")
    ros2.add_argument("--ros2-mode", choices=("client", "peer"), default="client",
                      help="that session's Zenoh mode (default client: rmw_zenoh's nodes listen on localhost only)")
    ros2.add_argument("--search-turn", action="store_true",
                      help="while it has no pose the agent may turn the robot in place (<ns>/cmd_vel, at most "
                           "0.5 rad/s) for its search; it stops, and yields for good, when another node publishes "
                           "on cmd_vel")
    ros2.add_argument("--use-sim-time", action="store_true",
                      help="stamps are a simulator's /clock (Gazebo), as ROS 2's use_sim_time: followed in and out")
    ros2.add_argument("--pose-topic", default="amcl_pose",
                      help="the fused pose, latched (default amcl_pose: relative, <ns>/amcl_pose, AMCL's)")
    ros2.add_argument("--hypotheses-topic", default="particlecloud",
                      help="while searching, the hypotheses as geometry_msgs/PoseArray (default particlecloud, "
                           "relative; none: none)")
    ros2.add_argument("--node-name", default="vgm_localization",
                      help="the agent's ROS 2 node (default vgm_localization; amcl for nav2_simple_commander's "
                           "waitUntilNav2Active(localizer='amcl'))")
    ros2.add_argument("--managed", action="store_true",
                      help="start unconfigured and wait for a lifecycle manager (Nav2's, with vgm_localization in "
                           "its node_names), as AMCL does; default: configure and activate at once")
    ros2.add_argument("--map-frame", default="map", help="the fused pose's frame, parent of the tf (default map)")
    ros2.add_argument("--odom-frame", default=None, help="the tf's child (default: the Odometry's frame_id)")
    agent.add_argument("--goal", type=cli.point, action="append", default=None, metavar="X,Y",
                       help="navigation goal (repeatable, visited in order)")
    agent.add_argument("--seconds", type=float, default=30.0, help="how long to run (default 30)")
    agent.add_argument("--log", type=Path, default=Path("out/agent/robot.mcap"), help="MCAP log to write")
    agent.add_argument("--ros2-log", action="store_true",
                       help="the log also carries ROS 2 channels in /<robot-id> (amcl_pose, "
                            "camera/image_raw/compressed; the ros2 source's always does), for vgm ros2-bag")
    agent.add_argument("--device", default="cpu", help="Warp device of the simulated camera")
    agent.add_argument("--json", action="store_true", help="machine-readable summary")
    rerun_options(agent, "the log's name with .rrd, after the run")
    cli.fleet_options(agent)

    sim = add_command(commands, "sim", cmd_sim,
                      help="the simulated world over Zenoh: cameras, odometry, truth",
                      description="Simulated robots on a map in real time: publish frames (1 Hz), odometry "
                                  "(50 Hz) and true poses; drive by the agents' commands (vgm agent "
                                  "--source zenoh). Prints a JSON summary at the end.")
    map_option(sim, "map folder (its model renders the frames)")
    sim.add_argument("--robots", type=int, default=1, help="robots robot-0 ... (default 1)")
    sim.add_argument("--seconds", type=float, default=0.0, help="how long to run (default 0: until SIGTERM/SIGINT)")
    sim.add_argument("--start", type=cli.pose, action="append", default=None, metavar="X,Y,YAW",
                     help="start pose of the next robot (repeatable; the rest start at random template positions)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the random starts, noise and frames (default 0)")
    sim.add_argument("--jpeg", action="store_true", help="send frames as JPEG (default raw 8-bit gray)")
    sim.add_argument("--device", default="cpu", help="Warp device of the renderer (default cpu)")
    rig_option(sim, "each robot (a frame message per camera, with its index; give vgm agent the same --cameras)")
    sim.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="also listen here")
    cli.fleet_options(sim)

    load = add_command(commands, "loadtest", cmd_loadtest,
                       help="N robots at 1 Hz through the scheduler: latency, losses",
                       description="Replay rendered frames from N robots at a rate through a scheduler and "
                                   "workers; exits 1 if any request got no reply. SIGINT/SIGTERM end the "
                                   "load early with a report of what was sent (exit 130/143).")
    map_option(load, "map folder")
    load.add_argument("--robots", type=int, default=100, help="robots (default 100)")
    load.add_argument("--rate", type=float, default=1.0, help="requests per second per robot (default 1)")
    load.add_argument("--seconds", type=float, default=60.0, help="seconds of load (default 60)")
    load.add_argument("--workers", type=int, default=1, help="worker processes to start (default 1)")
    load.add_argument("--schedulers", type=int, default=1, help="scheduler processes to start (default 1)")
    load.add_argument("--generators", type=int, default=1,
                      help="load-generator processes the robots are split over (default 1; ~2,000 requests/s each)")
    load.add_argument("--device", default="cpu", help="the workers' Warp device (default cpu)")
    load.add_argument("--frames", type=int, default=64, help="distinct frames rendered and replayed (default 64)")
    load.add_argument("--deadline-ms", type=float, default=1000.0, help="each request's deadline (default 1000)")
    load.add_argument("--global-search", action="store_true", help="global requests instead of narrowed ones")
    load.add_argument("--hostile", type=int, default=0,
                      help="of the robots, how many send only hostile messages (vgm fuzz's mutations; default 0)")
    load.add_argument("--hostile-rate", type=float, default=50.0,
                      help="messages per second per hostile robot (default 50)")
    load.add_argument("--save-frames", type=Path, help="also write the rendered frames' edge sets to this .npz")
    load.add_argument("--frames-file", type=Path,
                      help="replay the edge sets of --save-frames instead of rendering (where OpenCV is not)")
    load.add_argument("--out", type=Path, default=Path("out/loadtest"), help="results folder (default out/loadtest)")
    cli.fleet_options(load, connect_help="use the scheduler at this endpoint instead of starting one with workers")
    load.set_defaults(fleet="loadtest")

    soak = add_command(commands, "soak", cmd_soak,
                       help="the system under load while workers, schedulers and routers are killed",
                       description="Router(s), 2 schedulers, 2 workers and simulated robots; kill -9 a worker "
                                   "every S seconds, a scheduler once, a router every S seconds (with "
                                   "--routers 2); exits 1 if a request got no "
                                   "answer or a process crashed. SIGINT/SIGTERM end it early with a "
                                   "report of the seconds simulated (exit 130/143).")
    map_option(soak, "map folder the workers load (its model renders)")
    soak.add_argument("--robots", type=int, default=20, help="simulated robots (default 20)")
    soak.add_argument("--seconds", type=float, default=120.0, help="how long to run (default 120)")
    soak.add_argument("--kill-worker-every", type=float, default=120.0, metavar="S",
                      help="kill -9 a worker every S seconds, restarted 1 s later (default 120; 0: never)")
    soak.add_argument("--restart-scheduler-at", type=float, default=None, metavar="T",
                      help="kill -9 and restart a scheduler T seconds in (default: never)")
    soak.add_argument("--routers", type=int, default=1, metavar="N",
                      help="N routers, meshed, every process and robot a client of them all (default 1)")
    soak.add_argument("--kill-router-every", type=float, default=0.0, metavar="S",
                      help="with --routers 2 or more: kill -9 a router every S seconds (in turn), restarted 1 s "
                           "later (default 0: never)")
    soak.add_argument("--device", default="cpu", help="the workers' and cameras' Warp device (default cpu)")
    soak.add_argument("--seed", type=int, default=0)
    soak.add_argument("--set", type=cli.setting, action="append", default=None, metavar="SECTION.KEY=VALUE",
                      help="override one configuration key of the robots, e.g. ekf.odometry_hz=10 (repeatable)")
    soak.add_argument("--out", type=Path, default=Path("out/soak"), help="results folder (default out/soak)")

    fuzz = add_command(commands, "fuzz", cmd_fuzz,
                       help="hostile messages against a live scheduler and worker, and every decoder",
                       description="Send random, truncated, oversized, NaN-filled, deeply nested, quadratic, "
                                   "absurd and far-stamped requests to a scheduler and worker it starts, hostile "
                                   "replies to a client, then feed the in-process families (robot streams, ROS 2 "
                                   "messages, MCAP logs, configuration files, map folders) to their decoders, each "
                                   "message with its time and memory measured; exits 1 if a request is lost, one "
                                   "that should fail is answered ok, a process dies, or a decoder lets another "
                                   "error out, hangs, or accepts what it must refuse.")
    map_option(fuzz, "map folder the worker loads (and the in-process families' robot and map)")
    fuzz.add_argument("--messages", type=int, default=100_000, help="requests to send (default 100000)")
    fuzz.add_argument("--families", type=fuzz_families, default="all", metavar="NAME,...",
                      help="the families to run: requests, replies, workers (live), streams, ros2, logs, config, "
                           "maps (in process); default all")
    fuzz.add_argument("--family-messages", type=cli.positive_int, default=None, metavar="N",
                      help="messages of each in-process family (default: --messages / 20, at least 200)")
    fuzz.add_argument("--message-timeout", type=float, default=10.0, metavar="S",
                      help="an in-process message still running after S seconds is a hang (default 10)")
    fuzz.add_argument("--seed", type=int, default=0)
    fuzz.add_argument("--device", default="cpu", help="the worker's Warp device (default cpu)")
    fuzz.add_argument("--out", type=Path, default=Path("out/fuzz"), help="results folder (default out/fuzz)")

    def experiment_options(p, default_out: str, *, waypoints: bool = True):
        map_option(p, "map folder (its model renders the camera)")
        p.add_argument("--out", type=Path, default=Path(default_out), help=f"results folder (default {default_out})")
        if waypoints:
            p.add_argument("--waypoint", type=_waypoint, action="append", default=None, metavar="NAME=X,Y",
                           help="place waypoint A, B or C (repeatable; default: picked on the map, far apart)")
        p.add_argument("--seed", type=int, default=0, help="trial N uses seed + N (odometry, camera noise)")
        p.add_argument("--device", default="cpu", help="Warp device of the matcher and camera (default cpu)")
        p.add_argument("--set", type=cli.setting, action="append", default=None, metavar="SECTION.KEY=VALUE",
                       help="override one configuration key, e.g. sim.reply_latency_s=0.5 (repeatable)")
        p.add_argument("--camera", default=None, metavar="PRESET",
                       help="simulated camera preset: plain, realistic or busy (default: map_camera's, realistic)")

    nav = add_command(commands, "navigate-eval", cmd_navigate_eval,
                      help="the paper's navigation accuracy (Tables V, VI; Figs. 9, 10)",
                      description="Drive routes between waypoints in accelerated time (in-process matcher, "
                                  "simulated reply latency); fused and odometry-only errors against the "
                                  "truth; report.json, tables.md, error map and error plots.")
    experiment_options(nav, "out/navigate-eval")
    nav.add_argument("--route", action="append", default=None, metavar="A,C",
                     help="one trial per route (repeatable; default the paper's A,C  A,C  A,C,A)")
    nav.add_argument("--max-minutes", type=float, default=None,
                     help="simulated time cap per trial (default: the route at 0.2 m/s plus 2 minutes)")
    nav.add_argument("--logs", action="store_true", help="also write each trial's MCAP log")
    rig_option(nav, "the robot")

    rel = add_command(commands, "relocalize-eval", cmd_relocalize_eval,
                      help="global localization from an unknown start (or a kidnapping)",
                      description="Seeded trials in accelerated time: a robot at a random drivable pose, "
                                  "not told where, searches by hypotheses until it commits to a place; "
                                  "report.json (success_rate, wrong_commit_rate, median_time_to_commit_s) "
                                  "and a CDF plot of the time to commit.")
    experiment_options(rel, "out/relocalize-eval", waypoints=False)  # --seed also draws the starts
    rel.add_argument("--trials", type=cli.positive_int, default=50, help="trials, each its own start (default 50)")
    rel.add_argument("--seconds", type=float, default=30.0, help="simulated time a trial may take (default 30)")
    rel.add_argument("--kidnap", action="store_true",
                     help="start tracking at a known pose, then carry the robot --kidnap-m or more away")
    rel.add_argument("--kidnap-m", type=float, default=10.0, help="how far a kidnapping carries it (default 10)")
    rig_option(rel, "the robot")

    dur = add_command(commands, "durability", cmd_durability,
                      help="the paper's durability test (Table VII)",
                      description="Loop a route (there and back) in accelerated time until the robot is "
                                  "lost too long, collides, finds no path, is stuck, or reaches a cap.")
    experiment_options(dur, "out/durability")
    dur.add_argument("--route", default="B,C", help="the loop's waypoints (default B,C: B -> C -> B ...)")
    dur.add_argument("--trials", type=int, default=1, help="trials, each with its own seed (default 1)")
    dur.add_argument("--max-minutes", type=float, default=77.0,
                     help="simulated time cap (default 77, the paper's longest run)")
    dur.add_argument("--max-km", type=float, default=2.59, help="distance cap (default 2.59, the paper's longest)")
    dur.add_argument("--lost-s", type=float, default=30.0, help="lost this long stops the robot (default 30 s)")
    dur.add_argument("--max-wall-minutes", type=float, default=None,
                     help="real minutes a trial may take (a CPU budget; default none). SIGINT/SIGTERM also end "
                          "a trial with its report")
    dur.add_argument("--keep-going-after-collision", action="store_true",
                     help="count collisions instead of stopping at the first")

    demo = add_command(commands, "demo", cmd_demo,
                       help="the whole system on the built-in floor: its map, a worker, a scheduler, robots",
                       description="Build (or reuse) the built-in floor's map, start a worker and a scheduler, "
                                   "drive simulated robots on it in real time, and say where the map, their "
                                   "logs, the trajectories' picture and the Rerun recording are (make demo).")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="results folder (default out/demo)")
    demo.add_argument("--grid", type=float, default=0.8,
                      help="template spacing in metres (default 0.8, a few minutes on a CPU; 0.2 on a GPU)")
    cli.device_option(demo)
    demo.add_argument("--robots", type=int, default=10, help="simulated robots (default 10; 0: the map only)")
    demo.add_argument("--seconds", type=float, default=120.0, help="how long they drive (default 120)")
    rig_option(demo, "every robot")
    rerun_options(demo, "OUT/fleet.rrd (written unless --no-rerun)", always=True)
