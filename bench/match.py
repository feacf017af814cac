"""Matching benchmark: time per query for global and narrowed search, per template count and batch.

    python bench/match.py                          # this machine's CPU, small sizes
    python bench/match.py --device cuda:0          # a GPU: 396, 1,379, 5,109 and 20,000 templates

Templates are random bytes of the reference panorama size (240 x 1752); the
brute-force kernel's cost does not depend on their content. Queries carry
``--edges`` edge pixels. Narrowed search uses the paper's robot setting
(m_d = 0.3 m, m_theta = 0.15 rad) on a 0.1 m lattice. Needs numpy and warp
only. Prints a table last.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from _timing import timed  # noqa: E402
import warp as wp  # noqa: E402

from fleet.mapdb import MapDatabase, Occupancy  # noqa: E402
from fleet.panorama import Cylinder  # noqa: E402
from fleet.query import EdgeQuery, SearchWindow  # noqa: E402
from matcher_worker import Matcher  # noqa: E402


def synthetic_map(count: int, cylinder: Cylinder, grid_m: float, rng: np.random.Generator) -> MapDatabase:
    side = math.ceil(math.sqrt(count))
    xy = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:count] * grid_m
    templates = rng.integers(0, 256, (count, cylinder.height, cylinder.width), dtype=np.uint8)
    meta = {"map_id": f"synthetic-{count}", "grid_m": grid_m, "cylinder": vars(cylinder)}
    occupancy = Occupancy(np.zeros((1, 1), np.uint8), (0.0, 0.0), 0.05)
    return MapDatabase(Path("."), meta, xy.astype(np.float64), templates, occupancy)


def random_query(cylinder: Cylinder, edges: int, rng: np.random.Generator) -> EdgeQuery:
    rows = rng.integers(0, cylinder.height, edges)
    offsets = rng.integers(-170, 171, edges)  # a 70 degree camera spans about 340 columns
    pairs = np.unique(np.column_stack([rows, offsets]), axis=0)
    return EdgeQuery(pairs[:, 0].astype(np.int16), pairs[:, 1].astype(np.int16), edge_fraction=0.05)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--counts", default=None, help="template counts (default GPU 396,1379,5109,20000; CPU 64)")
    parser.add_argument("--batches", default=None, help="batch sizes (default GPU 1,16,256; CPU 1,4)")
    parser.add_argument("--edges", type=int, default=3000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-global", action="store_true", help="narrowed search only")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    gpu = wp.get_device(args.device).is_cuda
    counts = [int(c) for c in (args.counts or ("396,1379,5109,20000" if gpu else "64")).split(",")]
    batches = [int(b) for b in (args.batches or ("1,16,256" if gpu else "1,4")).split(",")]
    cylinder = Cylinder.from_camera(320, 240, math.radians(70))
    rng = np.random.default_rng(0)
    name = wp.get_device(args.device).name
    print(f"device: {name} ({args.device}, Warp {wp.config.version}), {args.edges} edges per query")
    rows = []
    for count in counts:
        db = synthetic_map(count, cylinder, 0.1, rng)
        matcher = Matcher(db, device=args.device)
        for batch in batches:
            queries = [random_query(cylinder, args.edges, rng) for _ in range(batch)]
            centres = db.positions[rng.integers(0, count, batch)]
            windows = [SearchWindow(x, y, rng.uniform(-3, 3), 0.3, 0.15) for x, y in centres]
            narrowed = timed(lambda: matcher.match(queries, windows), args.repeat)
            rows.append((count, batch, "narrowed (m_d 0.3 m, m_theta 0.15 rad)", narrowed / batch * 1e3,
                         batch / narrowed, matcher.device_bytes))
            if not args.no_global and batch <= 16:
                brute = timed(lambda: matcher.match(queries, None), max(1, args.repeat // 2))
                rows.append((count, batch, "global, brute force", brute / batch * 1e3, batch / brute,
                             matcher.device_bytes))
        del matcher
    print()
    print(f"Matching on {name} ({args.device})")
    print("| templates | batch | search | ms per query | queries/s | template MB on device |")
    print("|---:|---:|---|---:|---:|---:|")
    for count, batch, search, ms, qps, nbytes in rows:
        print(f"| {count:,} | {batch} | {search} | {ms:.3f} | {qps:,.1f} | {nbytes / 1e6:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
