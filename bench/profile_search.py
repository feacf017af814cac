"""Where a global search's time goes: kernels, copies and the host's own work, per batch.

    python bench/profile_search.py --device cuda:0 --count 5109 --batch 16     # one-frame queries
    python bench/profile_search.py --device cuda:0 --count 5109 --batch 16 --turn 6

The same templates and queries as ``bench/match.py`` (the built-in floor's 0.1 m lattice part,
70° views; ``--turn K``: stitched turns). After a warm-up it times ``--repeat`` batches three
ways: the wall time of ``Matcher.match`` per query, Warp's CUDA activity timing (each kernel's
and copy's device time, summed by name: what the device is busy with), and a Python profile of
the same batches (the host's own time by function; ``.numpy()`` and ``synchronize`` hold the
waits for the device). Wall time well above the device's busy time is host-bound: launches,
synchronizations and numpy, not the reading of templates. Prints the tables last; ``--json``
writes the numbers.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

import match as match_bench  # noqa: E402
from fleet.config import load_config  # noqa: E402
from fleet.mapdb import MapDatabase  # noqa: E402
from fleet.panorama import yaw2column  # noqa: E402
from map_builder import PanoramaRenderer, build_occupancy, cylinder_of, generate_floor, template_positions  # noqa: E402
from matcher_worker import Matcher  # noqa: E402


def device_activity(run) -> tuple[float, dict[str, tuple[int, float]]]:
    """Seconds of ``run()`` and, by kernel or copy name, (launches, device ms) over it."""
    wp.synchronize()
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    start = time.perf_counter()
    run()
    wp.synchronize()
    seconds = time.perf_counter() - start
    by_name: dict[str, list] = defaultdict(lambda: [0, 0.0])
    for result in wp.timing_end():
        name = result.name.split("(")[0] if result.name else str(result.filter)
        by_name[name][0] += 1
        by_name[name][1] += result.elapsed
    return seconds, {k: (v[0], v[1]) for k, v in by_name.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--count", type=int, default=5109, help="templates (default 5,109)")
    parser.add_argument("--batch", type=int, default=16, help="queries per batch (default 16)")
    parser.add_argument("--turn", type=int, default=0, metavar="K", help="queries stitched from K views of a turn")
    parser.add_argument("--score", default="oriented", choices=("oriented", "paper"))
    parser.add_argument("--repeat", type=int, default=4, help="batches timed (default 4)")
    parser.add_argument("--top", type=int, default=25, help="host functions listed (default 25)")
    parser.add_argument("--edge-chunks", default="", help="also time these GPU edge chunks, e.g. 32,64,128 "
                        "(TemplateStore.edge_chunk; default: only its own)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    config = load_config()
    cylinder = cylinder_of(config)
    model = generate_floor(seed=0)
    occupancy = build_occupancy(model, config.robot, config.occupancy)
    part = match_bench.building_part(template_positions(occupancy, 0.1), args.count)
    renderer = PanoramaRenderer(model, cylinder, camera_height_m=config.camera.mount_height_m, config=config.map,
                                device=args.device)
    step = config.map.batch_size_gpu if device.is_cuda else config.map.batch_size_cpu
    started = time.perf_counter()
    templates = np.concatenate([renderer.templates(part[i : i + step]) for i in range(0, len(part), step)])
    print(f"device: {device.name} ({args.device}); rendered {len(part)} templates in "
          f"{time.perf_counter() - started:.1f} s", flush=True)

    rng = np.random.default_rng(0)
    half_width = int(round(np.radians(config.camera.hfov_deg) / 2 * cylinder.width / (2 * np.pi)))
    n = args.batch * (args.repeat + 1)
    truth_xy = part[rng.integers(0, len(part), 2 * n)] + rng.uniform(-0.05, 0.05, (2 * n, 2))
    truth_yaw = rng.uniform(-np.pi, np.pi, 2 * n)
    edges = renderer.edges(truth_xy)
    if args.turn:
        noise = np.radians(1.0) * rng.standard_normal((2 * n, args.turn))
        queries = [match_bench.turn_query(e, yaw, args.turn, half_width, z)
                   for e, yaw, z in zip(edges, truth_yaw, noise)]
    else:
        queries = [match_bench.view_query(e, int(round(yaw2column(yaw, cylinder.width))) % cylinder.width, half_width)
                   for e, yaw in zip(edges, truth_yaw)]
    queries = [q for q in queries if q.size >= 100][:n]
    print(f"{len(queries)} queries made in {time.perf_counter() - started:.1f} s since the templates began", flush=True)
    batches = [queries[i : i + args.batch] for i in range(0, len(queries), args.batch)]
    warm, timed = batches[0], batches[1 : args.repeat + 1]
    meta = {"map_id": f"floor-part-{args.count}", "grid_m": 0.1, "cylinder": vars(cylinder)}
    db = MapDatabase(Path("."), meta, part.astype(np.float64), templates, occupancy)
    started = time.perf_counter()
    matcher = Matcher(db, device=args.device, score=args.score)
    print(f"map on the device in {time.perf_counter() - started:.1f} s (templates, orientation split, bound levels)",
          flush=True)
    matcher.match(warm)
    matcher.match(warm)

    def run():
        for b in timed:
            matcher.match(b)

    per_query = len(timed) * args.batch
    chunk_rows = []
    default_chunk = matcher.store.edge_chunk
    for chunk in [int(c) for c in args.edge_chunks.split(",") if c]:
        matcher.store.edge_chunk = chunk
        matcher.match(warm)
        chunk_rows.append((chunk, 1e3 * device_activity(run)[0] / per_query))
    matcher.store.edge_chunk = default_chunk
    seconds, activity = device_activity(run)
    profile = cProfile.Profile()
    wp.synchronize()
    profile.enable()
    run()
    wp.synchronize()
    profile.disable()
    out = io.StringIO()
    stats = pstats.Stats(profile, stream=out)
    stats.sort_stats("tottime").print_stats(args.top)
    busy = sum(ms for _, ms in activity.values())
    edges_median = int(np.median([q.size for q in queries]))
    print(f"\nGlobal search, {args.count:,} templates ({args.score}), batch {args.batch}, "
          f"{'turns of %d views' % args.turn if args.turn else 'one frame'} (~{edges_median} edges), "
          f"{len(timed)} batches on {device.name}")
    text = out.getvalue()
    print(text[text.find("   ncalls"):].rstrip() + "\n")
    print("| kernel or copy | launches per batch | device ms per batch | share of wall |")
    print("|---|---:|---:|---:|")
    wall_ms = 1e3 * seconds / len(timed)
    for name, (launches, ms) in sorted(activity.items(), key=lambda kv: -kv[1][1]):
        print(f"| {name} | {launches / len(timed):.1f} | {ms / len(timed):.3f} | {ms / len(timed) / wall_ms:.1%} |")
    print(f"\nwall {wall_ms:.2f} ms per batch ({wall_ms / args.batch:.3f} ms per query); device busy "
          f"{busy / len(timed):.2f} ms per batch ({busy / len(timed) / wall_ms:.0%} of wall)")
    for chunk, ms in chunk_rows:
        print(f"edge chunk {chunk}: {ms:.3f} ms per query")
    if args.json:
        args.json.write_text(json.dumps({"device": device.name, "count": args.count, "batch": args.batch,
                                         "turn": args.turn, "score": args.score, "wall_ms_per_batch": wall_ms,
                                         "ms_per_query": 1e3 * seconds / per_query, "edge_chunk": default_chunk,
                                         "edge_chunks": chunk_rows,
                                         "activity": {k: list(v) for k, v in activity.items()}}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
