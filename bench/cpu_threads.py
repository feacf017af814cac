"""The CPU path on every core: global and narrowed search at one thread and at all, in one run.

    python bench/cpu_threads.py --map maps/builtin-floor-s0-g0.8 --map maps/ac20-fzk-haus-erdgeschoss-g0.2

Warp runs a CPU kernel on one thread; the matcher splits each scoring launch over the cores
(``Matcher(threads=...)``, :mod:`fleet.parallel`). For each map: frames rendered from the map's
own model with the ``realistic`` simulated camera at the map's camera (the default 320 x 240),
their edge queries (orientation from the image gradient, as a robot sends them), then global search
of each query alone and narrowed search in batches of 16 (m_d = 0.3 m, m_theta = 0.15 rad around
the truth), with one thread and with every core, the two alternating ``--repeat`` times so that
both see the same machine. Both must give the same poses. Prints a table last; ``--json``
writes the rows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fleet import parallel  # noqa: E402
from fleet.mapdb import open_map  # noqa: E402
from fleet.query import SearchWindow  # noqa: E402
from matcher_worker import Matcher  # noqa: E402
from robot_agent import TooFewEdges, edge_query  # noqa: E402
from sim_fleet import map_camera, sample_poses  # noqa: E402


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return f"{line.split(':', 1)[1].strip()} ({parallel.usable_cpus()} usable cores)"
    return f"{platform.processor() or 'CPU'} ({os.cpu_count()} cores)"


def frames_of(db, count: int, seed: int):
    """Up to ``count`` (query, pose) of realistic frames at drivable poses of ``db``'s model."""
    camera, sim = map_camera(db, options="realistic")
    rng = np.random.default_rng(seed)
    poses = sample_poses(db.occupancy, 3 * count, rng)
    out = []
    for pose, image in zip(poses, sim.render(poses, seed=seed)):
        try:
            out.append((edge_query(image, camera, db.cylinder), pose))
        except TooFewEdges:
            continue
        if len(out) == count:
            break
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeatable)")
    parser.add_argument("--queries", type=int, default=8, help="global queries per map (default 8)")
    parser.add_argument("--repeat", type=int, default=2, help="alternating rounds per thread count (default 2)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    cores = parallel.usable_cpus()
    print(f"CPU: {cpu_name()}; thread counts 1 and {cores}", flush=True)
    rows = []
    for path in args.map:
        db = open_map(path, verify=False)
        frames = frames_of(db, args.queries, seed=0)
        queries = [q for q, _ in frames]
        windows = [SearchWindow(float(p[0]), float(p[1]), float(p[2]), 0.3, 0.15) for _, p in frames]
        batches = [(queries * 2)[i : i + 16] for i in range(0, 16, 16)]
        boxes = [(windows * 2)[i : i + 16] for i in range(0, 16, 16)]
        matchers = {threads: Matcher(db, threads=threads) for threads in (1, cores)}
        for m in matchers.values():
            m.match(queries[:1])  # kernels loaded
        times = {threads: {"global": [], "narrowed": []} for threads in matchers}
        answers = {}
        for _ in range(args.repeat):
            for threads, m in matchers.items():
                started = time.perf_counter()
                answers[threads] = [m.match([q])[0] for q in queries]
                times[threads]["global"].append((time.perf_counter() - started) / len(queries))
                started = time.perf_counter()
                for qs, ws in zip(batches, boxes):
                    m.match(qs, ws)
                times[threads]["narrowed"].append((time.perf_counter() - started) / sum(len(b) for b in batches))
        same = all(a.hypotheses == b.hypotheses for a, b in zip(answers[1], answers[cores]))
        right = np.mean([np.hypot(r.best.x - p[0], r.best.y - p[1]) < max(0.5, db.grid_m)
                         for r, (_, p) in zip(answers[cores], frames)])
        for search in ("global", "narrowed"):
            one, all_ = (float(np.median(times[t][search])) for t in (1, cores))
            rows.append({"map": db.map_id, "templates": db.template_count, "search": search,
                         "edges": int(np.median([q.size for q in queries])), "queries": len(queries),
                         "one_thread_ms": 1e3 * one, "all_cores_ms": 1e3 * all_, "speedup": one / all_,
                         "same_answers": same, "global_right_share": float(right)})
        print(f"{db.map_id}: global {rows[-2]['one_thread_ms']:.0f} -> {rows[-2]['all_cores_ms']:.0f} ms "
              f"({rows[-2]['speedup']:.2f}x), narrowed {rows[-1]['one_thread_ms']:.2f} -> "
              f"{rows[-1]['all_cores_ms']:.2f} ms per query, same answers: {same}", flush=True)
        if args.json:
            args.json.write_text(json.dumps({"cpu": cpu_name(), "cores": cores, "rows": rows}, indent=2) + "\n")
    print(f"\nCPU path on {cpu_name()}: one thread against {cores}, realistic frames, median of {args.repeat}")
    print("| map | templates | search | edges | ms per query, 1 thread | ms per query, all cores | speedup "
          "| same answers |")
    print("|---|---:|---|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['map']} | {r['templates']:,} | {r['search']} | {r['edges']:,} | {r['one_thread_ms']:.1f} | "
              f"{r['all_cores_ms']:.1f} | {r['speedup']:.2f}x | {'yes' if r['same_answers'] else 'NO'} |")
    return 0 if all(r["same_answers"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
