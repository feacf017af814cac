"""The scheduler's commands: ``vgm scheduler``."""

from __future__ import annotations

import argparse

from fleet import cli
from fleet.cli import add_command


def cmd_scheduler(args: argparse.Namespace) -> int:
    from scheduler import SchedulerConfig, main

    listen = tuple(args.listen or (() if args.connect else ("tcp/127.0.0.1:7447",)))
    return main(SchedulerConfig(fleet=args.fleet, listen=listen, connect=tuple(args.connect or ()),
                                default_deadline_ms=args.deadline_ms, attempt_timeout_ms=args.attempt_timeout_ms,
                                worker_queue_bound=args.worker_queue_bound, zenoh_config=args.zenoh,
                                robot_rate_hz=args.robot_rate, robot_burst=args.robot_burst,
                                robot_in_flight=args.robot_in_flight, metrics_port=args.metrics_port,
                                metrics_host=args.metrics_host,
                                **({"scheduler_id": args.id} if args.id else {})))


def add_commands(commands: argparse._SubParsersAction) -> None:
    sched = add_command(commands, "scheduler", cmd_scheduler,
                        help="route robots' requests to workers",
                        description="Route each localize request to the least-loaded worker with its map.")
    sched.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on (default tcp/127.0.0.1:7447 unless --connect is given)")
    sched.add_argument("--id", default=None, type=cli.name,
                       help="scheduler id, unique in the fleet (default <host>-<pid>); run several to share the load")
    cli.metrics_options(sched)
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
    cli.fleet_options(sched, connect_help="connect to a router instead of listening (repeatable)")
