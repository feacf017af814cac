"""The matcher worker's commands: ``vgm worker``, ``vgm pool``."""

from __future__ import annotations

import argparse
from pathlib import Path

from fleet import cli
from fleet.cli import add_command


def cmd_worker(args: argparse.Namespace) -> int:
    from matcher_worker._worker import WorkerConfig, main

    return main(WorkerConfig(worker_id=args.id, maps=args.map, device=args.device, fleet=args.fleet,
                             connect=tuple(args.connect or ("tcp/127.0.0.1:7447",)),
                             listen=tuple(args.listen or ()), bits=args.bits, score=cli.score(args),
                             zenoh_config=args.zenoh,
                             shard=args.shard,
                             max_batch=args.max_batch, batch_window_ms=args.batch_window_ms,
                             queue_bound=args.queue_bound, verify=not args.no_verify, threads=args.threads,
                             metrics_port=args.metrics_port, metrics_host=args.metrics_host))


def cmd_pool(args: argparse.Namespace) -> int:
    from matcher_worker._pool import main

    return main(workers=args.workers, maps=[str(m) for m in args.map], device=args.device, fleet=args.fleet,
                connect=args.connect or [], bits=args.bits, score=cli.score(args), prefix=args.prefix,
                zenoh_config=args.zenoh, threads=args.threads)


def add_commands(commands: argparse._SubParsersAction) -> None:
    worker = add_command(commands, "worker", cmd_worker,
                         help="serve maps to the scheduler over Zenoh",
                         description="Hold maps on a device and answer match requests.")
    worker.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeatable)")
    worker.add_argument("--id", required=True, help="worker id, unique in the fleet")
    cli.device_option(worker)
    worker.add_argument("--bits", type=int, choices=(8, 2), default=8, help="template storage (default 8)")
    cli.score_option(worker)
    worker.add_argument("--max-batch", type=int, default=64, help="requests per launch at most (default 64)")
    worker.add_argument("--batch-window-ms", type=float, default=2.0,
                        help="how long to gather requests into one launch (default 2 ms)")
    worker.add_argument("--queue-bound", type=int, default=256, help="queued requests before 'overloaded'")
    worker.add_argument("--threads", type=cli.positive_int, default=None,
                        help="on a CPU, the threads each scoring launch is split over (default: every core)")
    worker.add_argument("--no-verify", action="store_true",
                        help="skip the templates' SHA-256 check on load (sizes and the small files are still checked)")
    worker.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="also listen here")
    cli.metrics_options(worker)
    worker.add_argument("--shard", type=cli.box, default=None, metavar="X0,Y0,X1,Y1",
                        help="serve only the templates in this box (a map larger than one GPU)")
    cli.fleet_options(worker)

    pool = add_command(commands, "pool", cmd_pool,
                       help="N worker processes, restarted when they die",
                       description="Start N workers on one machine; pass signals on; restart the dead.")
    pool.add_argument("--workers", type=int, required=True, help="number of worker processes")
    pool.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeatable)")
    cli.device_option(pool)
    pool.add_argument("--bits", type=int, choices=(8, 2), default=8, help="template storage (default 8)")
    cli.score_option(pool)
    pool.add_argument("--prefix", default="w", help="worker ids are PREFIX0, PREFIX1, ... (default w)")
    pool.add_argument("--threads", type=cli.positive_int, default=None,
                      help="on a CPU, each worker's threads per scoring launch (default: the cores shared out)")
    cli.fleet_options(pool)
