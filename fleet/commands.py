"""The base's commands: ``vgm router``, ``vgm secure-config``, ``vgm status``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from fleet.cli import add_command, fleet_options

log = logging.getLogger("vgm")


ADMIN_SPACE = {"enabled": True, "permissions": {"read": True, "write": False}}


def cmd_router(args: argparse.Namespace) -> int:
    from fleet import net

    import zenoh

    listen = args.listen or ([] if args.zenoh else ["tcp/0.0.0.0:7447"])
    config = net.zenoh_config(mode="router", listen=listen, connect=args.connect or (), config_file=args.zenoh)
    if not args.zenoh:  # its admin space, read-only: `vgm status` lists the routers of the mesh from it
        config.insert_json5("adminspace", json.dumps(ADMIN_SPACE))
    session = zenoh.open(config)
    log.info("router %s listening on %s%s", session.zid(), ", ".join(listen) or args.zenoh,
             f", meshed with {', '.join(args.connect)}" if args.connect else "")
    net.wait_for_stop_signal()
    session.close()
    return 0


def cmd_secure_config(args: argparse.Namespace) -> int:
    from fleet import security

    def ids(text):
        return [i for i in (text or "").split(",") if i]

    namespaces = {}
    for item in args.ros2_namespace or ():
        robot, sep, namespace = item.partition("=")
        if not sep or not robot or robot in namespaces:
            raise ValueError(f"--ros2-namespace takes ID=/NAMESPACE, once per robot, got {item!r}")
        namespaces[robot] = namespace
    written = security.write_secure_configs(
        args.out, fleet=args.fleet, robots=ids(args.robots), schedulers=ids(args.schedulers),
        workers=ids(args.workers), simulators=ids(args.simulators), monitors=ids(args.monitors),
        operators=ids(args.operators), listen=args.listen or ["tls/0.0.0.0:7447"],
        connect=args.connect or ["tls/localhost:7447"], hosts=ids(args.hosts), auth=args.auth,
        mesh=args.mesh or (),
        dev_certs=args.dev_certs, certs=args.certs, ros2_domain=args.ros2_domain, ros2_namespaces=namespaces)
    for role, path in written.items():
        print(f"{role}: {path}")
    return 0


def _latest_stats(session, fleet: str, wait_s: float) -> dict[str, dict]:
    """Each scheduler's latest stats (they publish once a second), gathered for up to ``wait_s``."""
    from fleet import net

    latest: dict[str, dict] = {}

    def on_stats(sample) -> None:
        stats = json.loads(sample.payload.to_bytes())
        latest[stats.get("scheduler_id") or net.scheduler_of(sample.key_expr)] = stats

    subscriber = session.declare_subscriber(net.scheduler_stats_key(fleet), on_stats)
    deadline = time.monotonic() + wait_s
    first = None
    # After the first scheduler is heard, wait a period more for the others.
    while time.monotonic() < deadline and (first is None or time.monotonic() < first + 1.2):
        if first is None and latest:
            first = time.monotonic()
        time.sleep(0.05)
    subscriber.undeclare()
    return latest


def _connected(session, wait_s: float = 0.5) -> bool:
    """Whether the session reached a router or a peer (a scheduler listens as one) within ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        if list(session.info.routers_zid()) or list(session.info.peers_zid()):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)


def _routers(session, timeout_s: float = 1.0) -> list[tuple[str, list[str], bool]]:
    """The routers this session sees (their read-only admin space: ``vgm router``'s): ``(zid, locators,
    whether this session is connected to it)``; none where admin spaces are closed (a secure mesh)."""
    direct = {str(zid) for zid in session.info.routers_zid()}
    found = {}
    for reply in session.get("@/*/router", timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
            found[str(info["zid"])] = [str(locator) for locator in info.get("locators", [])]
        except (ValueError, KeyError, TypeError):
            continue
    for zid in direct - set(found):  # connected, its admin space closed
        found[zid] = []
    return [(zid, locators, zid in direct) for zid, locators in sorted(found.items())]


def cmd_status(args: argparse.Namespace) -> int:
    from fleet import net

    connect = args.connect or ["tcp/127.0.0.1:7447"]
    session = net.open_session(connect=connect, config_file=args.zenoh)
    try:
        reached = _connected(session)
        latest = _latest_stats(session, args.fleet, args.wait) if reached else {}
        routers = _routers(session) if reached and not args.json else []
    finally:
        session.close()
    if not latest:
        heard = (f"no scheduler published stats on fleet {args.fleet!r} within {args.wait:g} s" if reached else
                 "nothing answers there")
        why = (f"{heard} ({', '.join(connect)}). Start a scheduler (vgm scheduler, with vgm worker --map MAP), "
               "or point --connect at the router or scheduler and --fleet at its fleet")
        if args.json:
            print(json.dumps({"fleet": args.fleet, "error": why}, indent=2))
        print(why, file=sys.stderr)
        return 2
    if args.json:
        # One scheduler: its stats; several: {scheduler id: stats}.
        print(json.dumps(latest if len(latest) > 1 else next(iter(latest.values())), indent=2))
        return 0
    for zid, locators, connected in routers:
        print(f"router {zid}: {', '.join(locators) or '(admin space closed)'}{' (this session)' if connected else ''}")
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


def add_commands(commands: argparse._SubParsersAction) -> None:
    router = add_command(commands, "router", cmd_router, help="a Zenoh router for a fleet across hosts",
                         description="Run a Zenoh router (the wheel has no zenohd).")
    router.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    router.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="another router to mesh with (repeatable): routers connected so route between "
                             "their clients, and a client that knows several moves to a live one when its router "
                             "goes (configs/zenoh/router-mesh.json5)")
    router.add_argument("--zenoh", default=None, metavar="JSON5", help="Zenoh configuration file")

    secure = add_command(
        commands, "secure-config", cmd_secure_config,
        help="TLS + access-control configs for a fleet (router and one file per process)",
        description="Write OUT/router.json5 (TLS only, client certificates or passwords required, an access-control "
                    "list: each robot only its own requests and streams, and its ROS 2 namespace's topics and "
                    "liveliness tokens; each worker only its own keys; /initialpose only the operators') and "
                    "OUT/clients/<role>-<id>.json5 for every identity. Certificates: CERTS/ca.pem, router.pem, "
                    "router-key.pem, <role>-<id>.pem and -key.pem (common name <role>-<id>), or --dev-certs.")
    secure.add_argument("--out", type=Path, required=True, help="folder to write the configurations to")
    secure.add_argument("--fleet", default="default", help="fleet name in the key expressions (default 'default')")
    for role, example in (("robots", "robot-0,robot-1"), ("schedulers", "s0"), ("workers", "w0,w1"),
                          ("simulators", "sim"), ("monitors", "ops"), ("operators", "rviz")):
        secure.add_argument(f"--{role}", default="", metavar="ID,ID", help=f"{role[:-1]} ids, e.g. {example}")
    secure.add_argument("--ros2-domain", type=int, default=0, metavar="ID",
                        help="the robots' ROS_DOMAIN_ID, the first part of every ROS 2 key (default 0)")
    secure.add_argument("--ros2-namespace", action="append", default=None, metavar="ID=/NS",
                        help="a robot's ROS 2 namespace (repeatable; default / + its id, what ROS names refuse "
                             "made _: robot-0 -> /robot_0, as vgm agent --source ros2 puts it)")
    secure.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="the router's endpoint (repeatable; default tls/0.0.0.0:7447)")
    secure.add_argument("--mesh", action="append", default=None, metavar="ENDPOINT",
                        help="another router of a mesh (repeatable): OUT/router-<n>.json5 listens there, every "
                             "router connects to the others with the router certificate; give clients every router "
                             "with --connect")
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

    status = add_command(commands, "status", cmd_status, help="live per-worker load and latency",
                         description="Print the schedulers' latest stats (they publish once a second); exit 2, "
                                     "with what to start, when none is heard.")
    status.add_argument("--wait", type=float, default=2.5,
                        help="seconds to wait for the first stats (default 2.5: two publishing periods)")
    status.add_argument("--json", action="store_true",
                        help="machine-readable output: the stats (several schedulers: by id; none: {fleet, error})")
    fleet_options(status)
