"""Fleet load benchmark: N synthetic robots at 1 Hz through a scheduler and worker processes.

    python bench/fleet_load.py --map maps/small-floor                 # this machine
    python bench/fleet_load.py --map DIR --device cuda:0 --robots 1000,5000 --workers 1,2,4

Each robot sends a narrowed request (m_d 0.5 m, m_theta 0.3 rad) once a second
at its own phase, replaying edge sets cut from the map's own templates (a 70°
view of template edges), without waiting for the previous answer: an open loop,
as a fleet is. Scheduler and workers are real processes on 127.0.0.1; the load
generator is this process, one Zenoh session with non-blocking gets.

Per (workers, robots): end-to-end p50/p99 latency, answered requests per
second, status counts, the scheduler's routing time (p99, its own stats) and
the CPU time per request of the scheduler and of the workers (from /proc). A
saturation run per worker count (``--saturate``) offers far more than the
workers can take, to compare the throughput of 1 and 2 workers. Prints a table
last; --json writes the rows; --plot writes a latency histogram PNG. With
``--null-workers`` the workers are stand-ins that answer at once, which leaves
the scheduler's and Zenoh's share of the latency.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fleet import net, wire  # noqa: E402
from fleet.mapdb import open_map  # noqa: E402
from fleet.query import SearchWindow  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def replay_frames(db, count: int, rng) -> list[tuple[bytes, tuple[float, float, float]]]:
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
        frames.append((rows.astype(np.int16), offsets[idx].astype(np.int16), (float(x), float(y), yaw)))
    return frames


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_null(endpoint: str, fleet: str, worker_id: str, map_id: str) -> int:
    """A stand-in worker that answers every request at once with a canned ``ok``: what is left of the
    latency is the scheduler's and Zenoh's."""
    import signal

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
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    del keep
    session.close()
    return 0


def start_service(map_dir: Path, workers: int, device: str, endpoint: str, fleet: str, bound: int,
                  *, null_workers: bool = False, map_id: str = ""):
    vgm = [sys.executable, "-m", "fleet.cli", "-q"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    procs = [subprocess.Popen(vgm + ["scheduler", "--listen", endpoint, "--fleet", fleet,
                                     "--worker-queue-bound", str(bound)], env=env, cwd=REPO)]
    for i in range(workers):
        if null_workers:
            command = [sys.executable, __file__, "--serve-null", endpoint, fleet, f"w{i}", map_id]
        else:
            command = vgm + ["worker", "--id", f"w{i}", "--map", str(map_dir), "--device", device,
                             "--connect", endpoint, "--fleet", fleet]
        procs.append(subprocess.Popen(command, env=env, cwd=REPO))
    session = net.open_session(connect=(endpoint,))
    seen = {}
    sub = session.declare_subscriber(net.scheduler_stats_key(fleet),
                                     lambda s: seen.update(json.loads(s.payload.to_bytes())))
    deadline = time.monotonic() + 120
    while sum(1 for w in seen.get("workers", {}).values() if w["maps"]) < workers:
        if time.monotonic() > deadline:
            raise TimeoutError("workers did not register")
        time.sleep(0.1)
    return procs, session, sub, seen


def run_load(session, fleet, db, frames, robots: int, rate_hz: float, seconds: float, *, deadline_s: float = 1.0):
    """Open-loop load: ``robots`` robots at ``rate_hz`` each for ``seconds``; returns latencies and statuses."""
    import zenoh

    lock = threading.Lock()
    latencies, statuses, outstanding = [], {}, [0]
    rng = np.random.default_rng(robots)
    schedule = [(float(rng.uniform(0, 1 / rate_hz)), r) for r in range(robots)]
    heapq.heapify(schedule)
    seq = 0
    started = time.perf_counter()
    while schedule:
        due, robot = heapq.heappop(schedule)
        if due > seconds:
            break
        wait = started + due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        rows, offsets, (x, y, yaw) = frames[seq % len(frames)]
        request = wire.LocalizeRequest(f"r{robot}", db.map_id, seq, time.time_ns(), rows, offsets, 0.05,
                                       window=SearchWindow(x + 0.05, y - 0.05, yaw + 0.02, 0.5, 0.3),
                                       deadline_ns=time.time_ns() + int(deadline_s * 1e9))
        sent = time.perf_counter()
        got = []

        def on_reply(reply, sent=sent, got=got):
            if reply.ok is not None:
                got.append(wire.decode_reply(reply.ok.payload.to_bytes()).status)

        def on_done(sent=sent, got=got):
            status = got[0] if got else "no_reply"
            with lock:
                latencies.append((time.perf_counter() - sent) * 1e3)
                statuses[status] = statuses.get(status, 0) + 1
                outstanding[0] -= 1

        with lock:
            outstanding[0] += 1
        session.get(net.localize_key(fleet, f"r{robot}"), payload=wire.encode_request(request),
                    handler=zenoh.handlers.Callback(on_reply, on_done), timeout=deadline_s + 1.0)
        seq += 1
        heapq.heappush(schedule, (due + 1 / rate_hz, robot))
    sent_for = time.perf_counter() - started
    drain = time.monotonic() + deadline_s + 2.0
    while outstanding[0] > 0 and time.monotonic() < drain:
        time.sleep(0.01)
    return np.array(latencies), statuses, seq, sent_for


def main() -> int:
    if len(sys.argv) == 6 and sys.argv[1] == "--serve-null":
        return serve_null(*sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, required=True, help="map folder the workers load")
    parser.add_argument("--null-workers", action="store_true",
                        help="stand-in workers that answer at once: measures the scheduler and Zenoh alone")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    parser.add_argument("--robots", default="20,50", help="robot counts at 1 Hz (default 20,50)")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of load per row (default 10)")
    parser.add_argument("--saturate", type=float, default=0.0,
                        help="also offer this many requests/s (e.g. 2000) per worker count, to measure throughput")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path, help="latency histogram PNG")
    args = parser.parse_args()
    db = open_map(args.map)
    frames = replay_frames(db, 64, np.random.default_rng(0))
    edges = int(np.median([len(f[0]) for f in frames]))
    print(f"map {db.map_id}: {db.template_count} templates, {db.cylinder.height} x {db.cylinder.width}; "
          f"{edges} edges per request; device {args.device}; {os.cpu_count()} CPUs here", flush=True)
    rows, histograms = [], {}
    for workers in [int(w) for w in args.workers.split(",")]:
        endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", f"load{workers}"
        procs, session, sub, seen = start_service(args.map, workers, args.device, endpoint, fleet, bound=256,
                                                  null_workers=args.null_workers, map_id=db.map_id)
        try:
            loads = [(int(r), 1.0) for r in args.robots.split(",")]
            if args.saturate:
                loads.append((int(args.saturate), 1.0))
            for robots, rate in loads:
                run_load(session, fleet, db, frames, min(robots, 20), rate, 2.0)  # warm-up
                cpu_before = [cpu_seconds(p.pid) for p in procs]
                latencies, statuses, sent, sent_for = run_load(session, fleet, db, frames, robots, rate, args.seconds)
                cpu = [cpu_seconds(p.pid) - c for p, c in zip(procs, cpu_before)]
                time.sleep(1.2)  # one more stats period
                answered = sum(statuses.values())
                ok = statuses.get("ok", 0)
                p50, p99 = np.percentile(latencies, [50, 99]) if len(latencies) else (math.nan, math.nan)
                row = dict(workers=workers, robots=robots, offered_per_s=sent / sent_for, ok_per_s=ok / sent_for,
                           p50_ms=float(p50), p99_ms=float(p99), statuses=statuses, sent=sent, answered=answered,
                           scheduler_cpu_ms=cpu[0] / max(answered, 1) * 1e3,
                           worker_cpu_ms=sum(cpu[1:]) / max(answered, 1) * 1e3,
                           routing_p99_us=seen.get("routing_us", {}).get("p99", math.nan))
                rows.append(row)
                histograms[(workers, robots)] = latencies
                print(f"{workers} worker(s), {robots} robots: {row['ok_per_s']:.0f} ok/s, p50 {p50:.1f} ms, "
                      f"p99 {p99:.1f} ms, {statuses}", flush=True)
        finally:
            sub.undeclare()
            session.close()
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait(timeout=30)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for (workers, robots), lat in histograms.items():
            if len(lat):
                ax.hist(lat, bins=60, histtype="step", label=f"{workers} worker(s), {robots} robots/s offered")
        ax.set_xlabel("end-to-end latency [ms]")
        ax.set_ylabel("requests")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    print()
    what = "stand-in workers that answer at once" if args.null_workers else f"device {args.device}"
    print(f"Fleet load on {os.cpu_count()} CPUs, {what}, map {db.map_id} ({edges} edges per request)")
    print("| workers | robots at 1 Hz | offered/s | ok/s | p50 ms | p99 ms | scheduler routing p99 us "
          "| scheduler CPU ms/req | worker CPU ms/req | not ok |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        bad = ", ".join(f"{k} {v}" for k, v in r["statuses"].items() if k != "ok") or "-"
        print(f"| {r['workers']} | {r['robots']:,} | {r['offered_per_s']:,.0f} | {r['ok_per_s']:,.0f} | "
              f"{r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['routing_p99_us']:.0f} | {r['scheduler_cpu_ms']:.2f} | "
              f"{r['worker_cpu_ms']:.2f} | {bad} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
