"""The ``vgm`` command. Each subcommand imports its package only when it runs."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

from fleet import __version__
from fleet.config import ConfigError, load_config, preset_names

log = logging.getLogger("vgm")


def _config(args: argparse.Namespace, **overrides):
    return load_config(args.config, **{k: v for k, v in overrides.items() if v})


def _score(args: argparse.Namespace) -> str:
    """The matcher's similarity: ``--score``, else the configuration's ``[match] score``."""
    return args.score or _config(args).match.score


def score_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--score", choices=("oriented", "paper"), default=None,
                        help="the matcher's similarity: oriented (edges in their orientation's channel) or paper "
                             "(Eq. 17); default: the configuration's [match] score, oriented")


def _storey(value: str | None) -> str | float | None:
    """``--storey 3.1`` means an elevation, ``--storey "Level 1"`` a name."""
    if value is None:
        return None
    try:
        return float(value)
    except ValueError:
        return value


def _box(text: str) -> tuple[float, float, float, float]:
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X0,Y0,X1,Y1 in metres, got {text!r}") from None
    return (x0, y0, x1, y1)


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return (x, y)


def cmd_map_build(args: argparse.Namespace) -> int:
    import map_builder

    overrides = _settings(args)
    if args.grid is not None:
        overrides.setdefault("map", {})["grid_m"] = args.grid
    config = _config(args, **overrides)
    if isinstance(args.storey, str) and args.storey.strip().casefold() == "all":
        if args.model is None or args.start is not None:
            raise ValueError("--storey all needs --model FILE.ifc and takes no --start")
        done = map_builder.build_all_storeys(config, model_path=args.model, out=args.out, device=args.device,
                                             force=args.force, progress=not args.no_progress)
        for name, path in done.built:
            print(f"storey {name!r}: map database {path}")
        for name, why in done.skipped:
            print(f"storey {name!r}: skipped: {why}")
        return 0
    path = map_builder.main(
        config,
        model_path=args.model,
        storey=_storey(args.storey),
        out=args.out,
        device=args.device,
        seed=args.seed,
        start_xy=args.start,
        force=args.force,
        progress=not args.no_progress,
    )
    print(f"map database: {path}")
    return 0


def cmd_map_info(args: argparse.Namespace) -> int:
    from fleet.mapdb import open_map

    db = open_map(args.map, verify=args.verify)
    info = db.summary()
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    build = info["build"]
    print(f"map {info['map_id']} at {info['path']} (format {info['format_version']})")
    model = info["model"]
    print(f"  model      {model['source']} storey {model['storey'] or '-'} (floor at z={model['floor_z_m']:.2f} m)")
    if model.get("storeys"):
        found = ", ".join(f"{s['name']!r} at {s['elevation_m']:.2f} m" for s in model["storeys"])
        print(f"  storeys    {len(model['storeys'])}: {found}")
    plan = info.get("floor_plan")
    if plan:
        areas = plan["areas_m2"]
        used = [s for s in plan["spaces"] if s["used"]]
        print(f"  inside     from {plan['inside_from_text']}: {areas['inside']:.1f} m2")
        print(f"  IfcSpace   {len(used)} of {len(plan['spaces'])} taken as rooms, {areas['spaces']:.1f} m2"
              + "".join(f"\n               refused {s['name']} {s['long_name']}: {s['reason']}"
                        for s in plan["spaces"] if not s["used"]))
        print(f"  floor      {areas['floor']:.1f} m2 modelled, {areas['missing_floor']:.1f} m2 added where the model "
              f"has none, {areas['holes']:.1f} m2 of holes kept as obstacles")
    excluded = info["render"].get("exclude_kinds")
    print(f"  templates  {info['templates']} at {info['grid_m']:g} m over {info['free_area_m2']:.1f} m2 drivable"
          + (f" (without {', '.join(excluded)})" if excluded else ""))
    print(f"  panorama   {info['panorama_height']} x {info['panorama_width']} px, R = {info['cylinder_radius_px']:.2f} px")
    print(f"  size       {info['bytes'] / 1e6:.1f} MB of templates ({info['bytes_per_template'] / 1e3:.1f} kB each), "
          f"{info['bytes_on_disk'] / 1e6:.1f} MB on disk")
    print(f"  built      {build['created_utc']} on {build['device']} ({build['device_name']}), "
          f"{build['templates_per_s']} templates/s, {build['total_s']:.1f} s in all")
    if args.verify:
        print("  verified   templates checksum matches")
    return 0


def cmd_map_show(args: argparse.Namespace) -> int:
    from fleet.mapdb import open_map
    from map_builder import show_map

    out = show_map(open_map(args.map), args.out, template=args.template)
    print(f"picture: {out}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from sim_fleet import evaluate

    window = tuple(args.window) if args.window else None
    out = evaluate(args.map, queries=args.queries, seed=args.seed, device=args.device, out=args.out, window=window,
                   dataset=args.dataset, bits=args.bits, scene=args.scene, score=_score(args))
    print(f"report: {out / 'report.json'}, tables: {out / 'tables.md'}, plot: {out / 'error_cdf.png'}")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    from sim_fleet import localize

    answer = localize(args.map, args.image, args.camera, window=args.window, device=args.device, top_k=args.top_k,
                      score=_score(args))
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


def _window(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 5:
        raise argparse.ArgumentTypeError(f"expected x,y,yaw,m_d,m_theta, got {text!r}")
    return values


def cmd_demo(args: argparse.Namespace) -> int:
    import map_builder
    from fleet.mapdb import MapFormatError, open_map

    started = time.perf_counter()
    out = Path(args.out)
    config = _config(args, map={"grid_m": args.grid})
    path = out / "maps" / "builtin-floor"
    try:
        db = open_map(path)
        if abs(db.grid_m - args.grid) > 1e-9:
            raise MapFormatError(f"{path} has grid {db.grid_m} m, the demo asks for {args.grid} m")
        print(f"using the map in {path}")
    except (FileNotFoundError, MapFormatError, ValueError):
        path = map_builder.main(config, out=path, device=args.device, force=True)
        db = open_map(path)
    picture = map_builder.show_map(db, out / "builtin-floor.png")
    fleet = None
    if args.robots > 0:
        from sim_fleet._demo import run_fleet

        fleet = run_fleet(config, path, out, robots=args.robots, seconds=args.seconds, device=args.device)
    from fleet import rerun_view

    rrd = rerun_view.from_cli(args, [r["log"] for r in (fleet or {}).get("robots", []) if r.get("log")],
                              default=out / "fleet.rrd", db=db, always=True)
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


def cmd_worker(args: argparse.Namespace) -> int:
    from matcher_worker._worker import WorkerConfig, main

    return main(WorkerConfig(worker_id=args.id, maps=args.map, device=args.device, fleet=args.fleet,
                             connect=tuple(args.connect or ("tcp/127.0.0.1:7447",)),
                             listen=tuple(args.listen or ()), bits=args.bits, score=_score(args),
                             zenoh_config=args.zenoh,
                             shard=args.shard,
                             max_batch=args.max_batch, batch_window_ms=args.batch_window_ms,
                             queue_bound=args.queue_bound, verify=not args.no_verify))


def cmd_pool(args: argparse.Namespace) -> int:
    from matcher_worker._pool import main

    return main(workers=args.workers, maps=[str(m) for m in args.map], device=args.device, fleet=args.fleet,
                connect=args.connect or [], bits=args.bits, score=_score(args), prefix=args.prefix,
                zenoh_config=args.zenoh)


def cmd_scheduler(args: argparse.Namespace) -> int:
    from scheduler import SchedulerConfig, main

    listen = tuple(args.listen or (() if args.connect else ("tcp/127.0.0.1:7447",)))
    return main(SchedulerConfig(fleet=args.fleet, listen=listen, connect=tuple(args.connect or ()),
                                default_deadline_ms=args.deadline_ms, attempt_timeout_ms=args.attempt_timeout_ms,
                                worker_queue_bound=args.worker_queue_bound, zenoh_config=args.zenoh,
                                robot_rate_hz=args.robot_rate, robot_burst=args.robot_burst,
                                robot_in_flight=args.robot_in_flight,
                                **({"scheduler_id": args.id} if args.id else {})))


def cmd_router(args: argparse.Namespace) -> int:
    from fleet import net

    listen = args.listen or ([] if args.zenoh else ["tcp/0.0.0.0:7447"])
    session = net.open_session(mode="router", listen=listen, config_file=args.zenoh)
    log.info("router %s listening on %s", session.zid(), ", ".join(listen) or args.zenoh)
    net.wait_for_stop_signal()
    session.close()
    return 0


def cmd_secure_config(args: argparse.Namespace) -> int:
    from fleet import security

    def ids(text):
        return [i for i in (text or "").split(",") if i]

    written = security.write_secure_configs(
        args.out, fleet=args.fleet, robots=ids(args.robots), schedulers=ids(args.schedulers),
        workers=ids(args.workers), simulators=ids(args.simulators), monitors=ids(args.monitors),
        listen=args.listen or ["tls/0.0.0.0:7447"], connect=args.connect or ["tls/localhost:7447"],
        hosts=ids(args.hosts), auth=args.auth, dev_certs=args.dev_certs, certs=args.certs)
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from fleet import net

    session = net.open_session(connect=args.connect or ["tcp/127.0.0.1:7447"], config_file=args.zenoh)
    latest: dict[str, dict] = {}  # scheduler id -> its latest stats

    def on_stats(sample) -> None:
        stats = json.loads(sample.payload.to_bytes())
        latest[stats.get("scheduler_id") or net.scheduler_of(sample.key_expr)] = stats

    subscriber = session.declare_subscriber(net.scheduler_stats_key(args.fleet), on_stats)
    deadline = time.monotonic() + args.wait
    first = None
    # Schedulers publish once a second: after the first one, wait a period more for the others.
    while time.monotonic() < deadline and (first is None or time.monotonic() < first + 1.2):
        if first is None and latest:
            first = time.monotonic()
        time.sleep(0.05)
    subscriber.undeclare()
    session.close()
    if not latest:
        print(f"no scheduler stats on fleet {args.fleet!r} within {args.wait:g} s", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(latest if len(latest) > 1 else next(iter(latest.values())), indent=2))
        return 0
    for scheduler_id, stats in sorted(latest.items()):
        counts, lat, routing = stats["counts"], stats["latency_ms"], stats["routing_us"]
        print(f"scheduler {scheduler_id}: {counts['requests']} requests; " +
              ", ".join(f"{k} {v}" for k, v in counts.items() if k != "requests" and v))
        print(f"  latency p50/p95/p99 {lat['p50']:.1f}/{lat['p95']:.1f}/{lat['p99']:.1f} ms; routing p99 "
              f"{routing['p99']:.0f} us")
        print("| worker | maps | in flight | queue | served | failed | rejected | p50 ms | p95 ms | p99 ms |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        for worker_id, w in sorted(stats["workers"].items()):
            def f(v):
                return "-" if v is None else (f"{v:.1f}" if isinstance(v, float) else str(v))
            print(f"| {worker_id} | {', '.join(w['maps'])} | {w['in_flight']} | {f(w['queue'])} | {w['served']} | "
                  f"{w['failed']} | {f(w['rejected'])} | {f(w['p50_ms'])} | {f(w['p95_ms'])} | {f(w['p99_ms'])} |")
    return 0


def _name(text: str) -> str:
    from fleet import wire

    if not wire.is_valid_name(text):
        raise argparse.ArgumentTypeError(f"expected 1-64 characters of A-Z a-z 0-9 _ . -, got {text!r}")
    return text


def _pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW (metres, radians), got {text!r}") from None
    return (x, y, yaw)


def cmd_agent(args: argparse.Namespace) -> int:
    config = _config(args)
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    robot_ids = [f"robot-{i}" for i in range(args.robots)] if args.robots else (args.robot_id or ["robot-0"])
    if args.source == "sim":
        from sim_fleet._drive import run

        if len(robot_ids) != 1 or not args.start or len(args.start) != 1:
            raise ValueError("--source sim drives one robot: one --robot-id and one --start X,Y,YAW")
        results = [run(config, args.map, robot_id=robot_ids[0], start=args.start[0], goals=args.goal or [],
                       seconds=args.seconds, connect=connect, fleet=args.fleet, log_path=args.log,
                       device=args.device, known_start=not args.global_start)]
    else:
        from robot_agent._sources import run_agents

        if args.start and len(args.start) == 1 and len(robot_ids) > 1:
            raise ValueError(f"give one --start per robot ({len(robot_ids)}), or none to localize globally")
        log_paths = [args.log] if len(robot_ids) == 1 else [args.log.parent / f"{r}.mcap" for r in robot_ids]
        results = run_agents(config, args.map, source=args.source, robot_ids=robot_ids, starts=args.start,
                             goals=args.goal or [], seconds=args.seconds, connect=connect, fleet=args.fleet,
                             zenoh_config=args.zenoh, log_paths=log_paths, camera_file=args.camera, video=args.video,
                             zenoh_odometry=args.zenoh_odometry)
        for result in results:
            result.pop("trajectory")
    from fleet import rerun_view

    rrd = rerun_view.from_cli(args, [r["log"] for r in results if r.get("log")],
                              default=rerun_view.default_rrd_path(args.log), map_dir=args.map)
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

    main(_config(args), args.map, robots=args.robots, seconds=args.seconds, connect=args.connect or [],
         listen=args.listen or [], fleet=args.fleet, zenoh_config=args.zenoh, starts=args.start or [],
         device=args.device, seed=args.seed, encoding="jpeg" if args.jpeg else "gray8")
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    from robot_agent._play import replay

    if args.relocalize:
        from fleet.client import LocalizationClient

        with LocalizationClient("replay", fleet=args.fleet, connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]),
                                zenoh_config=args.zenoh) as client:
            result = replay(_config(args), args.log, relocalize=client)
    else:
        result = replay(_config(args), args.log)
    trajectory = result.pop("trajectory")
    if args.out:
        np_save(args.out, trajectory)
    from fleet import rerun_view

    rrd = rerun_view.from_cli(args, [args.log], default=rerun_view.default_rrd_path(args.log), map_dir=args.map,
                              replayed={rerun_view.robot_ids([args.log])[0]: trajectory})
    if rrd is not None:
        result["rerun"] = str(rrd)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    line = (f"{args.log}: {result['messages']} messages, {len(trajectory)} poses, fixes accepted "
            f"{result['fixes_accepted']} rejected {result['fixes_rejected']}")
    if "median_xy_error_m" in result:
        line += (f"; against the logged truth: x-y median {result['median_xy_error_m']:.3f} m, max "
                 f"{result['max_xy_error_m']:.3f} m, yaw median {result['median_yaw_error_rad']:.4f} rad")
    if rrd is not None:
        line += f"; rerun recording {rrd} (open with: rerun {rrd})"
    print(line)
    for c in result["commits"]:
        print(f"  at {c['t_s']:.1f} s the search committed to ({c['x']:.2f}, {c['y']:.2f}, {c['yaw']:.2f} rad) "
              f"after {c['searched_s']:.1f} s: share {c['share']:.3f} held {c['frames']} frames")
    return 0


def np_save(path: Path, array) -> None:
    import numpy as np

    np.savetxt(path, array, delimiter=",", header="time_s,x,y,yaw", comments="")


def cmd_loadtest(args: argparse.Namespace) -> int:
    from sim_fleet._loadtest import main

    connect = args.connect[0] if args.connect else None
    return main(args.map, robots=args.robots, rate_hz=args.rate, duration_s=args.duration, workers=args.workers,
                device=args.device, out=args.out, connect=connect, fleet=args.fleet, frames=args.frames,
                deadline_s=args.deadline_ms / 1e3, global_search=args.global_search, schedulers=args.schedulers,
                generators=args.generators, hostile=args.hostile, hostile_rate_hz=args.hostile_rate,
                frames_file=args.frames_file, save_frames_to=args.save_frames)


def _waypoint(text: str) -> tuple[str, tuple[float, float]]:
    name, _, xy = text.partition("=")
    if not name.strip() or not xy:
        raise argparse.ArgumentTypeError(f"expected NAME=X,Y (e.g. A=3.5,12), got {text!r}")
    return name.strip(), _point(xy)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _setting(text: str) -> tuple[str, str, object]:
    """``--set ekf.min_p_right=0.7``: a section, a key and a TOML value."""
    import tomllib

    name, _, value = text.partition("=")
    section, _, key = name.strip().partition(".")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = None
    if not section or not key or parsed is None:
        raise argparse.ArgumentTypeError(f"expected SECTION.KEY=VALUE (e.g. ekf.min_p_right=0.7), got {text!r}")
    return section, key, parsed


def _settings(args: argparse.Namespace) -> dict:
    """``--set`` values as configuration overrides: ``{section: {key: value}}``."""
    overrides: dict = {}
    for section, key, value in args.set or []:
        overrides.setdefault(section, {})[key] = value
    return overrides


def _experiment_config(args: argparse.Namespace):
    return _config(args, **_settings(args))


def cmd_navigate_eval(args: argparse.Namespace) -> int:
    from sim_fleet._experiments import navigate_eval

    navigate_eval(_experiment_config(args), args.map, args.out, routes=args.route, seed=args.seed,
                  waypoints=dict(args.waypoint or []), device=args.device, max_minutes=args.max_minutes,
                  logs=args.logs, camera_preset=args.camera)
    print(f"report: {args.out / 'report.json'}, tables: {args.out / 'tables.md'}, pictures: {args.out}/trial-*.png")
    return 0


def cmd_relocalize_eval(args: argparse.Namespace) -> int:
    from sim_fleet._relocalize import relocalize_eval, table

    report = relocalize_eval(_experiment_config(args), args.map, args.out, trials=args.trials, seconds=args.seconds,
                             seed=args.seed, kidnap=args.kidnap, kidnap_m=args.kidnap_m, device=args.device,
                             camera_preset=args.camera)
    print(table(report))
    print(f"report: {args.out / 'report.json'}, picture: {args.out / report['cdf']}")
    return 0


def cmd_durability(args: argparse.Namespace) -> int:
    from sim_fleet._experiments import durability

    durability(_experiment_config(args), args.map, args.out, route=args.route, trials=args.trials, seed=args.seed,
               waypoints=dict(args.waypoint or []), device=args.device, max_minutes=args.max_minutes,
               max_km=args.max_km, lost_s=args.lost_s, stop_on_collision=not args.keep_going_after_collision,
               max_wall_minutes=args.max_wall_minutes, camera_preset=args.camera)
    print(f"report: {args.out / 'report.json'}, tables: {args.out / 'tables.md'}, pictures: {args.out}/trial-*.png")
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    from sim_fleet._soak import Chaos, main

    chaos = Chaos(kill_worker_every_s=args.kill_worker_every or None, restart_scheduler_at_s=args.restart_scheduler_at)
    return main(_experiment_config(args), args.map, robots=args.robots, duration_s=args.duration, chaos=chaos,
                out=args.out, device=args.device, seed=args.seed)


def cmd_fuzz(args: argparse.Namespace) -> int:
    from sim_fleet._fuzz import main

    return main(args.map, count=args.messages, out=args.out, seed=args.seed, device=args.device)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vgm", description="Panorama-VGM fleet localization: maps, matching, fleets."
    )
    parser.add_argument("--version", action="version", version=f"vgm {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="logging level (default INFO)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    parser.add_argument("-c", "--config", default=None,
                        help=f"config preset name ({', '.join(preset_names()) or 'none found'}) or TOML path")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    map_parser = commands.add_parser("map", help="build and inspect template databases")
    map_commands = map_parser.add_subparsers(dest="map_command", required=True, metavar="SUBCOMMAND")

    build = map_commands.add_parser("build", help="render a model's templates into a database",
                                    description="Render a building model's edge panoramas into maps/<map_id>/.")
    build.add_argument("--model", type=Path, default=None,
                       help="IFC, OBJ, PLY, GLB or STL file (default: the built-in generated floor)")
    build.add_argument("--storey", default=None,
                       help="IFC storey name or elevation in metres (default: ground), or 'all': one map per "
                            "storey with rooms, in --out (default maps/) as <model>-<storey>-g<grid>/")
    build.add_argument("--grid", type=float, default=None, help="template spacing in metres (default 0.2)")
    build.add_argument("--out", type=Path, default=None, help="map folder (default maps/<map_id>)")
    build.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    build.add_argument("--seed", type=int, default=0, help="seed of the built-in floor (default 0)")
    build.add_argument("--start", type=_point, default=None, metavar="X,Y",
                       help="a point of the free region to map, in metres (default: the largest region)")
    build.add_argument("--force", action="store_true", help="replace an existing map folder")
    build.add_argument("--no-progress", action="store_true", help="no progress bar")
    build.add_argument("--set", type=_setting, action="append", default=None, metavar="SECTION.KEY=VALUE",
                       help="change one configuration key, e.g. 'map.exclude_kinds=[\"furnishingelement\"]' "
                            "(repeatable)")
    build.set_defaults(func=cmd_map_build)

    info = map_commands.add_parser("info", help="print a database's facts", description="Check and describe a map.")
    info.add_argument("map", type=Path, help="map folder")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.add_argument("--verify", action="store_true", help="also check the templates' checksum")
    info.set_defaults(func=cmd_map_info)

    show = map_commands.add_parser("show", help="draw occupancy, template positions and a panorama",
                                   description="Draw a map to a PNG.")
    show.add_argument("map", type=Path, help="map folder")
    show.add_argument("--out", type=Path, required=True, help="PNG to write")
    show.add_argument("--template", type=int, default=None, help="index of the panorama to draw")
    show.set_defaults(func=cmd_map_show)

    ev = commands.add_parser("eval", help="the paper's accuracy evaluation on rendered queries",
                             description="Random poses -> rendered camera frames -> matching -> Tables II, III.")
    ev.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeat for several)")
    ev.add_argument("--queries", type=int, default=50, help="queries per map (default 50, like the paper)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the query poses (default 0)")
    ev.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    ev.add_argument("--out", type=Path, default=Path("out/eval"), help="results folder (default out/eval)")
    ev.add_argument("--window", type=float, nargs=2, metavar=("M_D", "M_THETA"), default=None,
                    help="narrowed search around the true pose instead of global (metres, radians)")
    ev.add_argument("--bits", type=int, choices=(8, 2), default=8,
                    help="template storage on the device: 8 (uint8) or 2 (2-bit codes, a quarter of the memory)")
    score_option(ev)
    ev.add_argument("--dataset", type=Path, default=None,
                    help="a recorded dataset folder (camera.toml, poses.csv, images) instead of rendered queries")
    ev.add_argument("--scene", type=Path, default=None,
                    help="render the queries from this mesh (in the maps' coordinates) instead of each map's "
                         "model.glb: the building as it is now, e.g. with its furniture moved out")
    ev.set_defaults(func=cmd_eval)

    loc = commands.add_parser("localize", help="one photo -> pose on a map",
                              description="Localize one camera image on a map.")
    loc.add_argument("--map", type=Path, required=True, help="map folder")
    loc.add_argument("--image", type=Path, required=True, help="camera image")
    loc.add_argument("--camera", type=Path, required=True, help="camera.toml calibration")
    loc.add_argument("--window", type=_window, default=None, metavar="X,Y,YAW,M_D,M_THETA",
                     help="narrowed search (Eq. 18); default global")
    loc.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    loc.add_argument("--top-k", type=int, default=5, help="hypotheses to list (default 5)")
    score_option(loc)
    loc.add_argument("--json", action="store_true", help="machine-readable output")
    loc.set_defaults(func=cmd_localize)

    def rerun_options(p, default: str):
        p.add_argument("--rerun", nargs="?", const="", default=None, metavar="RRD",
                       help=f"write a Rerun recording to RRD (default {default}); open it with: rerun RRD")
        p.add_argument("--rerun-spawn", action="store_true", help="also open a Rerun viewer on it (needs a display)")

    def fleet_options(p, *, connect_help="Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)"):
        p.add_argument("--fleet", default="default", help="fleet name in the key expressions (default 'default')")
        p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help=connect_help)
        p.add_argument("--zenoh", default=None, metavar="JSON5",
                       help="Zenoh configuration file (configs/zenoh/); --connect and --listen add to it")

    worker = commands.add_parser("worker", help="serve maps to the scheduler over Zenoh",
                                 description="Hold maps on a device and answer match requests.")
    worker.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeatable)")
    worker.add_argument("--id", required=True, help="worker id, unique in the fleet")
    worker.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    worker.add_argument("--bits", type=int, choices=(8, 2), default=8, help="template storage (default 8)")
    score_option(worker)
    worker.add_argument("--max-batch", type=int, default=64, help="requests per launch at most (default 64)")
    worker.add_argument("--batch-window-ms", type=float, default=2.0,
                        help="how long to gather requests into one launch (default 2 ms)")
    worker.add_argument("--queue-bound", type=int, default=256, help="queued requests before 'overloaded'")
    worker.add_argument("--no-verify", action="store_true",
                        help="skip the templates' SHA-256 check on load (sizes and the small files are still checked)")
    worker.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="also listen here")
    worker.add_argument("--shard", type=_box, default=None, metavar="X0,Y0,X1,Y1",
                        help="serve only the templates in this box (a map larger than one GPU)")
    fleet_options(worker)
    worker.set_defaults(func=cmd_worker)

    pool = commands.add_parser("pool", help="N worker processes, restarted when they die",
                               description="Start N workers on one machine; pass signals on; restart the dead.")
    pool.add_argument("--workers", type=int, required=True, help="number of worker processes")
    pool.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeatable)")
    pool.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    pool.add_argument("--bits", type=int, choices=(8, 2), default=8, help="template storage (default 8)")
    score_option(pool)
    pool.add_argument("--prefix", default="w", help="worker ids are PREFIX0, PREFIX1, ... (default w)")
    fleet_options(pool)
    pool.set_defaults(func=cmd_pool)

    sched = commands.add_parser("scheduler", help="route robots' requests to workers",
                                description="Route each localize request to the least-loaded worker with its map.")
    sched.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on (default tcp/127.0.0.1:7447 unless --connect is given)")
    sched.add_argument("--id", default=None, type=_name,
                       help="scheduler id, unique in the fleet (default <host>-<pid>); run several to share the load")
    sched.add_argument("--deadline-ms", type=float, default=2000.0,
                       help="deadline of requests that carry none (default 2000)")
    sched.add_argument("--attempt-timeout-ms", type=float, default=None,
                       help="time the first worker gets before the retry (default half the deadline)")
    sched.add_argument("--worker-queue-bound", type=int, default=64,
                       help="requests in flight per worker before 'overloaded' (default 64)")
    sched.add_argument("--robot-rate", type=float, default=20.0,
                       help="requests/s one robot may send before 'rate_limited' (default 20)")
    sched.add_argument("--robot-burst", type=int, default=40, help="requests one robot may send at once (default 40)")
    sched.add_argument("--robot-in-flight", type=int, default=32,
                       help="requests of one robot in flight at once (default 32)")
    fleet_options(sched, connect_help="connect to a router instead of listening (repeatable)")
    sched.set_defaults(func=cmd_scheduler)

    router = commands.add_parser("router", help="a Zenoh router for a fleet across hosts",
                                 description="Run a Zenoh router (the wheel has no zenohd).")
    router.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    router.add_argument("--zenoh", default=None, metavar="JSON5", help="Zenoh configuration file")
    router.set_defaults(func=cmd_router)

    secure = commands.add_parser(
        "secure-config", help="TLS + access-control configs for a fleet (router and one file per process)",
        description="Write OUT/router.json5 (TLS only, client certificates or passwords required, an access-control "
                    "list: each robot only its own requests and streams, each worker only its own keys) and "
                    "OUT/clients/<role>-<id>.json5 for every identity. Certificates: CERTS/ca.pem, router.pem, "
                    "router-key.pem, <role>-<id>.pem and -key.pem (common name <role>-<id>), or --dev-certs.")
    secure.add_argument("--out", type=Path, required=True, help="folder to write the configurations to")
    secure.add_argument("--fleet", default="default", help="fleet name in the key expressions (default 'default')")
    for role, example in (("robots", "robot-0,robot-1"), ("schedulers", "s0"), ("workers", "w0,w1"),
                          ("simulators", "sim"), ("monitors", "ops")):
        secure.add_argument(f"--{role}", default="", metavar="ID,ID", help=f"{role[:-1]} ids, e.g. {example}")
    secure.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="the router's endpoint (repeatable; default tls/0.0.0.0:7447)")
    secure.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="where clients find the router (repeatable; default tls/localhost:7447)")
    secure.add_argument("--hosts", default="localhost,127.0.0.1", metavar="NAME,IP",
                        help="the router's names in its dev certificate, as clients connect to it "
                             "(default localhost,127.0.0.1)")
    secure.add_argument("--auth", choices=("cert", "password"), default="cert",
                        help="identity by client certificate (default), or by user name and password over TLS")
    secure.add_argument("--certs", type=Path, default=None, help="certificate folder (default OUT/certs)")
    secure.add_argument("--dev-certs", action="store_true",
                        help="make a development CA and the certificates (kept and extended when run again)")
    secure.set_defaults(func=cmd_secure_config)

    status = commands.add_parser("status", help="live per-worker load and latency",
                                 description="Print the scheduler's latest stats.")
    status.add_argument("--wait", type=float, default=3.0, help="seconds to wait for stats (default 3)")
    status.add_argument("--json", action="store_true", help="machine-readable output")
    fleet_options(status)
    status.set_defaults(func=cmd_status)

    agent = commands.add_parser("agent", help="robot agents against a scheduler (simulated, networked or a camera)",
                                description="Run robot agents: camera -> requests -> EKF -> navigation, logged. "
                                            "Several robots (zenoh source) share one process and session.")
    agent.add_argument("--map", type=Path, required=True, help="map folder (its model renders the camera)")
    agent.add_argument("--robot-id", action="append", default=None,
                       help="the robot's name (default robot-0; repeatable with --source zenoh)")
    agent.add_argument("--robots", type=int, default=0, metavar="N",
                       help="robots robot-0 ... robot-N-1 (vgm sim's names) instead of --robot-id")
    agent.add_argument("--source", choices=("sim", "zenoh", "camera"), default="sim",
                       help="sim: frames rendered at a simulated true pose in this process; zenoh: vgm sim's "
                            "(or a robot's) camera and odometry topics, commands back; camera: --video")
    agent.add_argument("--start", type=_pose, action="append", default=None, metavar="X,Y,YAW",
                       help="start pose (sim: the true one, required; zenoh/camera: known starts, one per "
                            "robot; without, each localizes globally first)")
    agent.add_argument("--global-start", action="store_true",
                       help="sim: do not tell the agent its start: it localizes globally first")
    agent.add_argument("--camera", type=Path, default=None, metavar="CAMERA.toml",
                       help="intrinsics (required for --source camera; zenoh: default the map's camera)")
    agent.add_argument("--video", default=None, metavar="0|PATH|URL",
                       help="--source camera: a device index, a video file (played in real time) or a URL")
    agent.add_argument("--zenoh-odometry", action="store_true",
                       help="--source camera: odometry from vgm/<fleet>/robot/<id>/odom, commands to .../cmd_vel "
                            "(default: none; the EKF runs on fixes alone and nothing is driven)")
    agent.add_argument("--goal", type=_point, action="append", default=None, metavar="X,Y",
                       help="navigation goal (repeatable, visited in order)")
    agent.add_argument("--seconds", type=float, default=30.0, help="how long to run (default 30)")
    agent.add_argument("--log", type=Path, default=Path("out/agent/robot.mcap"), help="MCAP log to write")
    agent.add_argument("--device", default="cpu", help="Warp device of the simulated camera")
    agent.add_argument("--json", action="store_true", help="machine-readable summary")
    rerun_options(agent, "the log's name with .rrd, after the run")
    fleet_options(agent)
    agent.set_defaults(func=cmd_agent)

    sim = commands.add_parser("sim", help="the simulated world over Zenoh: cameras, odometry, truth",
                              description="Simulated robots on a map in real time: publish frames (1 Hz), odometry "
                                          "(50 Hz) and true poses; drive by the agents' commands (vgm agent "
                                          "--source zenoh). Prints a JSON summary at the end.")
    sim.add_argument("--map", type=Path, required=True, help="map folder (its model renders the frames)")
    sim.add_argument("--robots", type=int, default=1, help="robots robot-0 ... (default 1)")
    sim.add_argument("--seconds", type=float, default=0.0, help="how long to run (default 0: until SIGTERM/SIGINT)")
    sim.add_argument("--start", type=_pose, action="append", default=None, metavar="X,Y,YAW",
                     help="start pose of the next robot (repeatable; the rest start at random template positions)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the random starts, noise and frames (default 0)")
    sim.add_argument("--jpeg", action="store_true", help="send frames as JPEG (default raw 8-bit gray)")
    sim.add_argument("--device", default="cpu", help="Warp device of the renderer (default cpu)")
    sim.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="also listen here")
    fleet_options(sim)
    sim.set_defaults(func=cmd_sim)

    load = commands.add_parser("loadtest", help="N robots at 1 Hz through the scheduler: latency, losses",
                               description="Replay rendered frames from N robots at a rate through a scheduler and "
                                           "workers; exits 1 if any request got no reply. SIGINT/SIGTERM end the "
                                           "load early with a report of what was sent (exit 130/143).")
    load.add_argument("--map", type=Path, required=True, help="map folder")
    load.add_argument("--robots", type=int, default=100, help="robots (default 100)")
    load.add_argument("--rate", type=float, default=1.0, help="requests per second per robot (default 1)")
    load.add_argument("--duration", type=float, default=60.0, help="seconds of load (default 60)")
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
    fleet_options(load, connect_help="use the scheduler at this endpoint instead of starting one with workers")
    load.set_defaults(func=cmd_loadtest, fleet="loadtest")

    soak = commands.add_parser("soak", help="the system under load while workers and schedulers are killed",
                               description="Router, 2 schedulers, 2 workers and simulated robots; kill -9 a worker "
                                           "every S seconds and a scheduler once; exits 1 if a request got no "
                                           "answer or a process crashed. SIGINT/SIGTERM end it early with a "
                                           "report of the seconds simulated (exit 130/143).")
    soak.add_argument("--map", type=Path, required=True, help="map folder the workers load (its model renders)")
    soak.add_argument("--robots", type=int, default=20, help="simulated robots (default 20)")
    soak.add_argument("--duration", type=float, default=120.0, help="seconds (default 120)")
    soak.add_argument("--kill-worker-every", type=float, default=120.0, metavar="S",
                      help="kill -9 a worker every S seconds, restarted 1 s later (default 120; 0: never)")
    soak.add_argument("--restart-scheduler-at", type=float, default=None, metavar="T",
                      help="kill -9 and restart a scheduler T seconds in (default: never)")
    soak.add_argument("--device", default="cpu", help="the workers' and cameras' Warp device (default cpu)")
    soak.add_argument("--seed", type=int, default=0)
    soak.add_argument("--set", type=_setting, action="append", default=None, metavar="SECTION.KEY=VALUE",
                      help="override one configuration key of the robots, e.g. ekf.odometry_hz=10 (repeatable)")
    soak.add_argument("--out", type=Path, default=Path("out/soak"), help="results folder (default out/soak)")
    soak.set_defaults(func=cmd_soak)

    fuzz = commands.add_parser("fuzz", help="malformed requests against a live scheduler and worker",
                               description="Send random, truncated, oversized and NaN-filled requests to a scheduler "
                                           "and worker it starts; exits 1 if one is lost, one that should fail is "
                                           "answered ok, or a process dies.")
    fuzz.add_argument("--map", type=Path, required=True, help="map folder the worker loads")
    fuzz.add_argument("--messages", type=int, default=100_000, help="messages to send (default 100000)")
    fuzz.add_argument("--seed", type=int, default=0)
    fuzz.add_argument("--device", default="cpu", help="the worker's Warp device (default cpu)")
    fuzz.add_argument("--out", type=Path, default=Path("out/fuzz"), help="results folder (default out/fuzz)")
    fuzz.set_defaults(func=cmd_fuzz)

    play = commands.add_parser("play", help="replay a robot's MCAP log through the EKF",
                               description="Replay odometry and replies of a log; the same log gives the same "
                                           "trajectory every time.")
    play.add_argument("log", type=Path, help="MCAP log written by vgm agent")
    play.add_argument("--out", type=Path, default=None, help="write the trajectory as CSV")
    play.add_argument("--json", action="store_true", help="machine-readable summary")
    rerun_options(play, "the log's name with .rrd")
    play.add_argument("--map", type=Path, default=None,
                      help="the log's map, for the recording's occupancy grid and Fig. 6 (default: maps/<map_id> "
                           "here or beside the log's folder)")
    play.add_argument("--relocalize", action="store_true",
                      help="send the recorded requests to a live scheduler again and use its replies")
    fleet_options(play)
    play.set_defaults(func=cmd_play)

    def experiment_options(p, default_out: str, *, waypoints: bool = True):
        p.add_argument("--map", type=Path, required=True, help="map folder (its model renders the camera)")
        p.add_argument("--out", type=Path, default=Path(default_out), help=f"results folder (default {default_out})")
        if waypoints:
            p.add_argument("--waypoint", type=_waypoint, action="append", default=None, metavar="NAME=X,Y",
                           help="place waypoint A, B or C (repeatable; default: picked on the map, far apart)")
        p.add_argument("--seed", type=int, default=0, help="trial N uses seed + N (odometry, camera noise)")
        p.add_argument("--device", default="cpu", help="Warp device of the matcher and camera (default cpu)")
        p.add_argument("--set", type=_setting, action="append", default=None, metavar="SECTION.KEY=VALUE",
                       help="override one configuration key, e.g. sim.reply_latency_s=0.5 (repeatable)")
        p.add_argument("--camera", default=None, metavar="PRESET",
                       help="simulated camera preset: plain, realistic or busy (default: map_camera's, realistic)")

    nav = commands.add_parser("navigate-eval", help="the paper's navigation accuracy (Tables V, VI; Figs. 9, 10)",
                              description="Drive routes between waypoints in accelerated time (in-process matcher, "
                                          "simulated reply latency); fused and odometry-only errors against the "
                                          "truth; report.json, tables.md, error map and error plots.")
    experiment_options(nav, "out/navigate-eval")
    nav.add_argument("--route", action="append", default=None, metavar="A,C",
                     help="one trial per route (repeatable; default the paper's A,C  A,C  A,C,A)")
    nav.add_argument("--max-minutes", type=float, default=None,
                     help="simulated time cap per trial (default: the route at 0.2 m/s plus 2 minutes)")
    nav.add_argument("--logs", action="store_true", help="also write each trial's MCAP log")
    nav.set_defaults(func=cmd_navigate_eval)

    rel = commands.add_parser("relocalize-eval", help="global localization from an unknown start (or a kidnapping)",
                              description="Seeded trials in accelerated time: a robot at a random drivable pose, "
                                          "not told where, searches by hypotheses until it commits to a place; "
                                          "report.json (success_rate, wrong_commit_rate, median_time_to_commit_s) "
                                          "and a CDF plot of the time to commit.")
    experiment_options(rel, "out/relocalize-eval", waypoints=False)  # --seed also draws the starts
    rel.add_argument("--trials", type=_positive_int, default=50, help="trials, each its own start (default 50)")
    rel.add_argument("--seconds", type=float, default=30.0, help="simulated time a trial may take (default 30)")
    rel.add_argument("--kidnap", action="store_true",
                     help="start tracking at a known pose, then carry the robot --kidnap-m or more away")
    rel.add_argument("--kidnap-m", type=float, default=10.0, help="how far a kidnapping carries it (default 10)")
    rel.set_defaults(func=cmd_relocalize_eval)

    dur = commands.add_parser("durability", help="the paper's durability test (Table VII)",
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
    dur.set_defaults(func=cmd_durability)

    demo = commands.add_parser("demo", help="build the built-in floor's map and draw it (make demo)",
                               description="Build the built-in floor's database and picture.")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="results folder (default out/demo)")
    demo.add_argument("--grid", type=float, default=0.8,
                      help="template spacing in metres (default 0.8, a few minutes on a CPU; 0.2 on a GPU)")
    demo.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    demo.add_argument("--robots", type=int, default=10, help="simulated robots (default 10; 0: the map only)")
    demo.add_argument("--seconds", type=float, default=120.0, help="how long they drive (default 120)")
    rerun_options(demo, "OUT/fleet.rrd; written unless --no-rerun")
    demo.add_argument("--no-rerun", action="store_true", help="do not write the Rerun recording")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING if args.quiet else getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    logging.getLogger("trimesh").setLevel(logging.WARNING)
    try:
        return args.func(args)
    except (ConfigError, FileExistsError, FileNotFoundError, ValueError) as error:
        # ModelError and MapFormatError are ValueErrors: a clear message; the traceback with DEBUG.
        log.error("%s", error, exc_info=log.isEnabledFor(logging.DEBUG))
        return 2
    except KeyboardInterrupt:
        log.error("interrupted; nothing partial was left behind")
        return 130


if __name__ == "__main__":
    sys.exit(main())
