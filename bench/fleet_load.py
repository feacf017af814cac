"""Fleet load benchmark: N synthetic robots at 1 Hz through a scheduler and worker processes.

    python bench/fleet_load.py --map maps/small-floor                 # this machine
    python bench/fleet_load.py --map DIR --device cuda:0 --robots 1000,5000 --workers 1,2,4 \
        --schedulers 1,4 --generators 4

Each robot sends a narrowed request (m_d 0.5 m, m_theta 0.3 rad) once a second
at its own phase, replaying edge sets cut from the map's own templates (a 70°
view of template edges), without waiting for the previous answer: an open loop,
as a fleet is. Schedulers and workers are real processes on 127.0.0.1; the load
generators are ``--generators`` processes, each one Zenoh session with
non-blocking gets, spreading robots over the schedulers as agents do.

Per (schedulers, workers, robots): end-to-end p50/p99 latency, answered requests per
second, status counts, the scheduler's routing time (p99, its own stats) and
the CPU time per request of the schedulers and of the workers (from /proc). A
saturation run per worker count (``--saturate``) offers far more than the
workers can take, to compare the throughput of 1 and 2 workers. Prints a table
last; --json writes the rows; --plot writes a latency histogram PNG. With
``--null-workers`` the workers are stand-ins that answer at once, which leaves
the scheduler's and Zenoh's share of the latency.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fleet import net, wire  # noqa: E402
from fleet.mapdb import open_map  # noqa: E402
from fleet.query import EdgeQuery  # noqa: E402
from sim_fleet import Frame, Service, cpu_seconds, run_load_processes  # noqa: E402


def replay_frames(db, count: int, rng) -> list[Frame]:
    """Request frames cut from the map's templates: the 255-valued (edge) pixels a 70° camera would see."""
    w = db.cylinder.width
    half = int(round(math.radians(35) * w / (2 * math.pi)))
    frames = []
    while len(frames) < count:
        t = int(rng.integers(db.template_count))
        column = int(rng.integers(w))
        offsets = np.arange(-half, half + 1)
        rows, idx = np.nonzero(db.templates[t][:, (column + offsets) % w] == 255)
        if len(rows) < 50:  # a bare wall: the robot would not send it (too_few_edges)
            continue
        x, y = db.positions[t]
        yaw = -2 * math.pi * column / w
        frames.append(Frame(EdgeQuery(rows.astype(np.int16), offsets[idx].astype(np.int16), 0.05),
                            (float(x), float(y), yaw)))
    return frames


def serve_null(endpoint: str, fleet: str, worker_id: str, map_id: str) -> int:
    """A stand-in worker that answers every request at once with a canned ``ok``: what is left of the
    latency is the scheduler's and Zenoh's."""
    session = net.open_session(connect=(endpoint,))
    canned = wire.encode_reply(wire.LocalizeReply("ok", map_id=map_id, pose=(0.0, 0.0, 0.0), score=1.0,
                                                  worker_id=worker_id))
    info = json.dumps({"worker_id": worker_id, "maps": [map_id], "shards": {map_id: None}}).encode()

    def answer(payload):
        def callback(query):
            with query:
                query.reply(query.key_expr, payload)
        return callback

    keep = [session.declare_queryable(net.worker_key(fleet, worker_id, "match"), answer(canned)),
            session.declare_queryable(net.worker_key(fleet, worker_id, "info"), answer(info)),
            session.liveliness().declare_token(net.alive_key(fleet, worker_id))]
    net.wait_for_stop_signal()
    del keep
    session.close()
    return 0


def measure(args, db, frames, schedulers: int, workers: int, histograms: dict) -> list[dict]:
    """The rows of one service layout: each robot count, then the saturation run."""
    fleet = f"load{schedulers}x{workers}"
    null = (lambda worker_id, endpoint, fleet: [sys.executable, __file__, "--serve-null", endpoint, fleet,
                                               worker_id, db.map_id]) if args.null_workers else None
    rows = []
    with Service([args.map], workers=workers, device=args.device, fleet=fleet, worker_command=null,
                 schedulers=schedulers) as service:
        loads = [int(r) for r in args.robots.split(",")] + ([int(args.saturate)] if args.saturate else [])
        for robots in loads:
            run_load_processes(service.endpoint, fleet, db.map_id, frames, robots=min(robots, 20), processes=1,
                               rate_hz=1.0, seconds=2.0)  # warm-up
            cpu_before = [cpu_seconds(p.pid) for p in service.procs]
            outcomes, sent_for = run_load_processes(service.endpoint, fleet, db.map_id, frames, robots=robots,
                                                    processes=args.generators, rate_hz=1.0, seconds=args.seconds)
            cpu = [cpu_seconds(p.pid) - c for p, c in zip(service.procs, cpu_before)]
            time.sleep(1.2)  # one more stats period
            statuses = {}
            for o in outcomes:
                statuses[o.status] = statuses.get(o.status, 0) + 1
            latencies = np.array([o.latency_ms for o in outcomes if o.status != "lost"])
            answered, ok = len(latencies), statuses.get("ok", 0)
            p50, p99 = np.percentile(latencies, [50, 99]) if answered else (math.nan, math.nan)
            row = dict(schedulers=schedulers, workers=workers, robots=robots, offered_per_s=len(outcomes) / sent_for,
                       ok_per_s=ok / sent_for, p50_ms=float(p50), p99_ms=float(p99), statuses=statuses,
                       sent=len(outcomes), answered=answered,
                       scheduler_cpu_ms=sum(cpu[:schedulers]) / max(answered, 1) * 1e3,
                       worker_cpu_ms=sum(cpu[schedulers:]) / max(answered, 1) * 1e3,
                       routing_p99_us=service.routing_p99_us())
            rows.append(row)
            histograms[(schedulers, workers, robots)] = latencies
            print(f"{schedulers} scheduler(s), {workers} worker(s), {robots} robots: {row['ok_per_s']:.0f} ok/s, "
                  f"p50 {p50:.1f} ms, p99 {p99:.1f} ms, {statuses}", flush=True)
    return rows


def main() -> int:
    if len(sys.argv) == 6 and sys.argv[1] == "--serve-null":
        return serve_null(*sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, required=True, help="map folder the workers load")
    parser.add_argument("--null-workers", action="store_true",
                        help="stand-in workers that answer at once: measures the scheduler and Zenoh alone")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    parser.add_argument("--schedulers", default="1", help="scheduler counts (default 1); rows for each")
    parser.add_argument("--generators", type=int, default=1,
                        help="load-generator processes (default 1; one sends about 2,000 requests/s)")
    parser.add_argument("--robots", default="20,50", help="robot counts at 1 Hz (default 20,50)")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of load per row (default 10)")
    parser.add_argument("--saturate", type=float, default=0.0,
                        help="also offer this many requests/s (e.g. 2000) per worker count, to measure throughput")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path, help="latency histogram PNG")
    args = parser.parse_args()
    db = open_map(args.map)
    frames = replay_frames(db, 64, np.random.default_rng(0))
    edges = int(np.median([f.query.size for f in frames]))
    print(f"map {db.map_id}: {db.template_count} templates, {db.cylinder.height} x {db.cylinder.width}; "
          f"{edges} edges per request; device {args.device}; {os.cpu_count()} CPUs here", flush=True)
    rows, histograms = [], {}
    for schedulers in [int(n) for n in args.schedulers.split(",")]:
        for workers in [int(w) for w in args.workers.split(",")]:
            rows += measure(args, db, frames, schedulers, workers, histograms)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for (schedulers, workers, robots), lat in histograms.items():
            if len(lat):
                ax.hist(lat, bins=60, histtype="step",
                        label=f"{schedulers} sched., {workers} worker(s), {robots} robots/s offered")
        ax.set_xlabel("end-to-end latency [ms]")
        ax.set_ylabel("requests")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    print()
    what = "stand-in workers that answer at once" if args.null_workers else f"device {args.device}"
    print(f"Fleet load on {os.cpu_count()} CPUs, {what}, map {db.map_id} ({edges} edges per request)")
    print("| schedulers | workers | robots at 1 Hz | offered/s | ok/s | p50 ms | p99 ms | scheduler routing p99 us "
          "| scheduler CPU ms/req | worker CPU ms/req | not ok |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        bad = ", ".join(f"{k} {v}" for k, v in r["statuses"].items() if k != "ok") or "-"
        print(f"| {r['schedulers']} | {r['workers']} | {r['robots']:,} | {r['offered_per_s']:,.0f} | {r['ok_per_s']:,.0f} | "
              f"{r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['routing_p99_us']:.0f} | {r['scheduler_cpu_ms']:.2f} | "
              f"{r['worker_cpu_ms']:.2f} | {bad} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
