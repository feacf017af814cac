"""How many robots at 1 Hz one worker sustains, and what the rest of a fleet hears beyond that.

    python bench/worker_capacity.py --map /tmp/maps/duplex-l1-g0.4                  # this machine
    python bench/worker_capacity.py --map DIR --robots 40,60,80,100,150 --device cuda:0

One scheduler and one worker as processes on 127.0.0.1 (``vgm loadtest``'s service) and one
load generator: frames rendered from the map's own model at the map's camera (the default
320 x 240 unless the map was built otherwise), replayed open loop at 1 Hz per robot with
narrowed windows and a 1 s deadline, for each robot count in turn on the same service.

Per robot count: requests sent, ``ok`` within the deadline, ``overloaded``, anything else (which
should be none: ``worker_failed``, ``deadline_exceeded``, lost), ``ok`` per second, and the p50 /
p99 latency of the ``ok`` and of the ``overloaded`` answers. The capacity is the ``ok`` rate of
the largest count whose requests were all ``ok``; beyond it the ``ok`` rate should stay at
about that capacity while the rest are refused at once. Prints a table last; ``--json`` writes
the rows; ``--plot`` writes the ok / overloaded rates against the offered load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from fleet.mapdb import open_map
from sim_fleet import Service, load_frames, prerender, run_load, summarize_load


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        import warp as wp

        return wp.get_device(device).name
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} cores)"
    return f"{platform.processor() or 'CPU'} ({os.cpu_count()} cores)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", type=Path, required=True)
    parser.add_argument("--robots", default="20,40,60,80,100", help="robot counts, comma-separated")
    parser.add_argument("--seconds", type=float, default=30.0, help="load per robot count (default 30)")
    parser.add_argument("--deadline-ms", type=float, default=1000.0)
    parser.add_argument("--device", default="cpu", help="the worker's Warp device")
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--frames-file", type=Path,
                        help="edge sets from `vgm loadtest --save-frames` (no OpenCV needed)")
    parser.add_argument("--threads", default=None,
                        help="CPU threads per scoring launch, comma-separated: the ramp once per value on a "
                             "fresh service (before and after in one run; default: the worker's default)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args()

    db = open_map(args.map)
    counts = [int(n) for n in args.robots.split(",")]
    frames = (load_frames(args.frames_file, db) if args.frames_file else
              prerender(db, args.frames, device=args.device if args.device.startswith("cuda") else "cpu"))
    edges = sorted(f.query.size for f in frames)[len(frames) // 2]
    print(f"map {db.map_id}: {db.template_count} templates, {len(frames)} frames of median {edges} edges; "
          f"worker on {args.device} ({device_name(args.device)})", flush=True)
    rows = []
    for threads in (args.threads.split(",") if args.threads else [None]):
        worker_args = ("--threads", threads) if threads else ()
        with Service([db.path], workers=1, device=args.device, fleet="capacity", worker_args=worker_args) as service:
            for robots in counts:
                outcomes, sent_for = run_load(service.session, "capacity", db.map_id, frames, robots=robots,
                                              rate_hz=1.0, seconds=args.seconds, deadline_s=args.deadline_ms / 1e3,
                                              window=(max(0.5, db.grid_m), 0.3))
                report = summarize_load(outcomes, sent_for, robots=robots, rate_hz=1.0)
                statuses = report["status_counts"]
                by_status = report["latency_ms_by_status"]
                row = {"threads": threads or "default", "robots": robots, "sent": report["sent"],
                       "ok": statuses.get("ok", 0), "overloaded": statuses.get("overloaded", 0),
                       "other": {k: v for k, v in statuses.items() if k not in ("ok", "overloaded")},
                       "ok_per_s": report["ok_per_s"],
                       "ok_p50_ms": by_status.get("ok", {}).get("p50"),
                       "ok_p99_ms": by_status.get("ok", {}).get("p99"),
                       "overloaded_p50_ms": by_status.get("overloaded", {}).get("p50"),
                       "overloaded_p99_ms": by_status.get("overloaded", {}).get("p99")}
                rows.append(row)
                print(f"  threads {row['threads']}, {robots} robots: {statuses}", flush=True)
    capacity = {}
    for threads in dict.fromkeys(r["threads"] for r in rows):
        sustained = [r["ok_per_s"] for r in rows if r["threads"] == threads and r["ok"] == r["sent"]]
        capacity[threads] = max(sustained, default=None)

    def ms(value):
        return "-" if value is None else f"{value:.1f}"

    print(f"\n1 worker on {args.device} ({device_name(args.device)}), map {db.map_id}, median {edges} edges, "
          f"deadline {args.deadline_ms:g} ms, {args.seconds:g} s per row")
    print("| threads | robots at 1 Hz | sent | ok | overloaded | other | ok/s | ok p50 / p99 ms | overloaded p50 / p99 ms |")
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|")
    for r in rows:
        other = ", ".join(f"{k} {v}" for k, v in r["other"].items()) or "0"
        print(f"| {r['threads']} | {r['robots']} | {r['sent']:,} | {r['ok']:,} | {r['overloaded']:,} | {other} | "
              f"{r['ok_per_s']:.1f} | {ms(r['ok_p50_ms'])} / {ms(r['ok_p99_ms'])} | {ms(r['overloaded_p50_ms'])} / "
              f"{ms(r['overloaded_p99_ms'])} |")
    for threads, ok in capacity.items():
        print(f"capacity, threads {threads}: {'not reached' if ok is None else f'{ok:.1f} ok/s'} "
              f"(the ok rate of the largest count answered all ok)")
    if args.json:
        args.json.write_text(json.dumps({"device": device_name(args.device), "map": db.map_id, "median_edges": edges,
                                         "capacity_ok_per_s": capacity, "rows": rows}, indent=2) + "\n")
    if args.plot:
        import matplotlib  # not in the GPU image: plot there from --json

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for i, (threads, ok) in enumerate(capacity.items()):  # a colour per thread count, a line style per answer
            mine = [r for r in rows if r["threads"] == threads]
            offered = [r["sent"] / args.seconds for r in mine]
            tag = "" if len(capacity) == 1 else f", threads {threads}"
            colour = f"C{i}"
            ax.plot(offered, [r["ok_per_s"] for r in mine], "o-", color=colour, label=f"ok{tag}")
            ax.plot(offered, [r["overloaded"] / args.seconds for r in mine], "s--", color=colour,
                    label=f"overloaded{tag}")
            ax.plot(offered, [sum(r["other"].values()) / args.seconds for r in mine], "x:", color=colour,
                    label=f"anything else{tag}")
            if ok:
                ax.axhline(ok, color=colour, ls=":", lw=0.8)
        ax.set_xlabel("offered requests/s (robots at 1 Hz)")
        ax.set_ylabel("answers/s")
        ax.set_title(f"one worker on {args.device}, {db.map_id}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
