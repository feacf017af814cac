"""Matching benchmark: time per query for global and narrowed search, per template count, batch and storage.

    python bench/match.py                          # this machine's CPU, small sizes
    python bench/match.py --device cuda:0          # a GPU: 396, 1,379, 5,109 and 20,000 templates
    python bench/match.py --turn 6                 # also global search of full-turn queries (issue 24)

Templates are rendered from the built-in floor on a 0.1 m lattice (the paper's
Table III spacing): the ``count`` lattice points nearest the floor's middle, a
compact building part of that many templates. Branch and bound prunes on the
templates' content, so random bytes would not do. Queries are the edges a 70°
camera sees at random off-lattice poses inside that part (geometric edges,
no OpenCV needed); narrowed search uses the paper's robot setting
(m_d = 0.3 m, m_theta = 0.15 rad) around the true pose.

For each count and storage (uint8, 2-bit) it measures, in the same run: global
search by branch and bound and by brute force (ms per query, agreement of their
best scores, x-y error of the best template), narrowed search, and the device
memory. Needs numpy, warp, trimesh, shapely and OpenCV (occupancy). Prints a
table last; --json writes the numbers.

``--turn K`` adds wide queries (``fleet.query.stitch_queries``): at each of the same
poses, K of those 70° views at evenly spaced yaws of a full turn in place, the last at
the true yaw, stitched by odometry yaws about 1° off (``--turn-noise-deg``), for global
search by branch and bound and by brute force beside the one-frame queries. For every
query kind the table gives its edges (median), and for branch and bound the template
values its bounds and exact scores read, as a share of brute force's (templates x W x
edges per query; ``Matcher.search_reads``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from _timing import timed  # noqa: E402
import warp as wp  # noqa: E402

from fleet.config import load_config  # noqa: E402
from fleet.mapdb import MapDatabase  # noqa: E402
from fleet.panorama import yaw2column  # noqa: E402
from fleet.query import ANY_ORIENTATION, OTHER, VERTICAL, EdgeQuery, SearchWindow, stitch_queries  # noqa: E402
from map_builder import PanoramaRenderer, build_occupancy, cylinder_of, generate_floor, template_positions  # noqa: E402
from matcher_worker import Matcher, orientation_channels  # noqa: E402


def building_part(lattice: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` lattice points nearest the lattice's middle, (count, 2)."""
    middle = np.median(lattice, axis=0)
    order = np.argsort(np.linalg.norm(lattice - middle, axis=1), kind="stable")
    return lattice[order[:count]]


def edge_orientation(edges: np.ndarray) -> np.ndarray:
    """(H, W) int orientation of each pixel of a (H, W) edge panorama, as a camera's gradient would
    say: near-vertical, other, or (corners, where the structure tensor is mixed) unknown."""
    split = orientation_channels(255 * (edges[None] > 0).astype(np.uint8))[0].reshape(*edges.shape, 2) > 0
    return np.select([split[..., 0] & ~split[..., 1], split[..., 1] & ~split[..., 0]], [VERTICAL, OTHER],
                     ANY_ORIENTATION)


def view_query(edges: np.ndarray, column: int, half_width: int) -> EdgeQuery:
    """The edges of a (H, W) edge panorama that a camera with its axis at ``column`` sees."""
    width = edges.shape[1]
    offsets = np.arange(-half_width, half_width + 1)
    columns = (column + offsets) % width
    rows, idx = np.nonzero(edges[:, columns])
    orientation = edge_orientation(edges)[rows, columns[idx]].astype(np.uint8)
    return EdgeQuery(rows.astype(np.int16), offsets[idx].astype(np.int16), edge_fraction=0.05,
                     orientation=orientation)


def turn_query(edges: np.ndarray, yaw: float, frames: int, half_width: int, noise_rad: np.ndarray) -> EdgeQuery:
    """A turn in place at one pose: ``frames`` views of (H, W) ``edges`` at evenly spaced yaws, the
    last at ``yaw``, stitched with each yaw off by ``noise_rad`` (odometry's error)."""
    width = edges.shape[1]
    yaws = yaw - 2 * math.pi / frames * np.arange(frames)[::-1]
    views = [view_query(edges, int(round(yaw2column(y, width))) % width, half_width) for y in yaws]
    return stitch_queries(views, yaws + noise_rad, width)


def read_share(matcher: Matcher, queries: list[EdgeQuery], count: int, width: int) -> float:
    """Global search of ``queries`` once: its bound and exact reads over brute force's."""
    before = dict(matcher.search_reads)
    matcher.match(queries)
    reads = sum(matcher.search_reads[k] - before[k] for k in ("bound", "exact"))
    return reads / (count * width * sum(q.size for q in queries))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--counts", default=None, help="template counts (default GPU 396,1379,5109,20000; CPU 96,396)")
    parser.add_argument("--batches", default=None, help="batch sizes (default GPU 1,16,256; CPU 1,4)")
    parser.add_argument("--queries", type=int, default=None, help="queries for agreement and error (default GPU 64, CPU 8)")
    parser.add_argument("--bits", default="8,2", help="template storage forms to measure")
    parser.add_argument("--scores", default="oriented,paper", help="similarities to measure (default both)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--turn", type=int, default=0, metavar="K",
                        help="also global search of queries stitched from K views of a full turn (default none)")
    parser.add_argument("--turn-noise-deg", type=float, default=1.0,
                        help="odometry's yaw error per view of a turn, standard deviation (default 1)")
    parser.add_argument("--brute-max", type=int, default=None, metavar="COUNT",
                        help="no brute force above this many templates: neither its times nor the agreement "
                             "(brute force of 50,722 templates takes seconds per query; default: every count)")
    parser.add_argument("--compare-with", type=Path, metavar="JSON",
                        help="another run's --json (a GPU's, say): how many of the same queries found the same "
                             "best template and shift, per count, storage, score and views")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()
    if args.turn < 0 or args.turn == 1:
        parser.error("--turn takes 2 views or more (0: none)")
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    gpu = device.is_cuda
    counts = [int(c) for c in (args.counts or ("396,1379,5109,20000" if gpu else "96,396")).split(",")]
    batches = [int(b) for b in (args.batches or ("1,16,256" if gpu else "1,4")).split(",")]
    n_queries = args.queries or (64 if gpu else 8)
    config = load_config()
    cylinder = cylinder_of(config)
    print(f"device: {device.name} ({args.device}, Warp {wp.config.version}); panorama {cylinder.height} x "
          f"{cylinder.width}; built-in floor, 0.1 m lattice")

    started = time.perf_counter()
    model = generate_floor(seed=0)
    occupancy = build_occupancy(model, config.robot, config.occupancy)
    part = building_part(template_positions(occupancy, 0.1), max(counts))
    renderer = PanoramaRenderer(model, cylinder, camera_height_m=config.camera.mount_height_m, config=config.map,
                                device=args.device)
    batch = config.map.batch_size_gpu if gpu else config.map.batch_size_cpu
    templates = np.concatenate([renderer.templates(part[i : i + batch]) for i in range(0, len(part), batch)])
    print(f"rendered {len(part)} templates in {time.perf_counter() - started:.1f} s")

    other = json.loads(args.compare_with.read_text())["best"] if args.compare_with else {}
    rng = np.random.default_rng(0)
    half_width = int(round(math.radians(config.camera.hfov_deg) / 2 * cylinder.width / (2 * math.pi)))
    rows, seconds, bests, compared = [], {}, {}, []
    for count in counts:
        count_started = time.perf_counter()
        positions = part[:count]
        truth_xy = positions[rng.integers(0, count, n_queries)] + rng.uniform(-0.05, 0.05, (n_queries, 2))
        truth_yaw = rng.uniform(-math.pi, math.pi, n_queries)
        edges = renderer.edges(truth_xy)
        queries = [view_query(e, int(round(yaw2column(yaw, cylinder.width))) % cylinder.width, half_width)
                   for e, yaw in zip(edges, truth_yaw)]
        keep = [i for i, q in enumerate(queries) if q.size >= 100]
        queries = [queries[i] for i in keep]
        truth_xy, truth_yaw = truth_xy[keep], truth_yaw[keep]
        windows = [SearchWindow(x, y, yaw, 0.3, 0.15) for (x, y), yaw in zip(truth_xy, truth_yaw)]
        n_edges = int(np.median([q.size for q in queries]))
        kinds = [(1, queries)]  # (views per query, queries)
        if args.turn:
            # Its own generator: the one-frame queries stay those of a run without --turn.
            noise = np.random.default_rng(count).standard_normal((len(queries), args.turn))
            noise *= np.radians(args.turn_noise_deg)
            kinds.append((args.turn, [turn_query(edges[i], truth_yaw[j], args.turn, half_width, noise[j])
                                      for j, i in enumerate(keep)]))
        meta = {"map_id": f"floor-part-{count}", "grid_m": 0.1, "cylinder": vars(cylinder)}
        db = MapDatabase(Path("."), meta, positions.astype(np.float64), templates[:count], occupancy)
        for bits, score in [(int(b), s) for b in args.bits.split(",") for s in args.scores.split(",")]:
            loading = time.perf_counter()
            matcher = Matcher(db, device=args.device, bits=bits, score=score)
            print(f"{count} templates, {bits}-bit, {score}: on the device in {time.perf_counter() - loading:.1f} s",
                  flush=True)
            with_brute = args.brute_max is None or count <= args.brute_max
            brute = Matcher(db, device=args.device, bits=bits, global_search="brute", score=score) if with_brute else None
            for views, kind in kinds:
                # Same run, same poses: does branch and bound find brute force's best, and how close is it?
                fast = matcher.match(kind)
                key = f"{count}/{bits}/{score}/{views}"
                bests[key] = [[f.best.template, f.best.column, round(f.best.score, 6)] for f in fast]
                if key in other:
                    same = sum(a[:2] == b[:2] for a, b in zip(bests[key], other[key]))
                    compared.append(f"{key}: same best template and shift on {same} of {len(fast)} queries, "
                                    f"largest score difference "
                                    f"{max(abs(a[2] - b[2]) for a, b in zip(bests[key], other[key])):.2e}")
                    print(compared[-1], flush=True)
                agree = None
                if brute is not None:
                    slow = brute.match(kind)
                    agree = float(np.mean([f.best.score == s.best.score for f, s in zip(fast, slow)]))
                xy_error = float(np.median([math.hypot(f.best.x - x, f.best.y - y)
                                            for f, (x, y) in zip(fast, truth_xy)]))
                common = dict(templates=count, bits=bits, score=score, frames=views,
                              edges=int(np.median([q.size for q in kind])), device_mb=matcher.device_bytes / 1e6,
                              template_mb=matcher.store.template_bytes / 1e6, agree=agree, xy_error_m=xy_error,
                              reads=read_share(matcher, kind, count, cylinder.width))
                for b in batches:
                    if views > 1 and b > 16:
                        continue  # wide queries: global search only, which runs at batches up to 16
                    # Batches of b consecutive queries, up to 8 of them, so that batch 1 is not one query's time.
                    n_batches = max(1, min(8, len(kind) // b))
                    chunks = [(kind * (b * n_batches // len(kind) + 1))[i * b : (i + 1) * b] for i in range(n_batches)]
                    boxes = [(windows * (b * n_batches // len(windows) + 1))[i * b : (i + 1) * b]
                             for i in range(n_batches)]
                    per_query = b * n_batches / 1e3

                    def run(m, narrowed):
                        for qs, ws in zip(chunks, boxes):
                            m.match(qs, ws if narrowed else None)

                    if views == 1:
                        t = timed(lambda: run(matcher, True), args.repeat)
                        rows.append(dict(common, batch=b, search="narrowed", ms=t / per_query, reads=None))
                    if b <= 16:
                        t = timed(lambda: run(matcher, False), args.repeat)
                        rows.append(dict(common, batch=b, search="global, branch and bound", ms=t / per_query))
                        if brute is not None and (views == 1 or b == 1):  # a turn's brute force: seconds per query
                            t = timed(lambda: run(brute, False), max(1, args.repeat // 2))
                            rows.append(dict(common, batch=b, search="global, brute force", ms=t / per_query,
                                             reads=None))
                agreement = "not checked" if agree is None else f"{agree:.0%}"
                print(f"{count} templates, {bits}-bit, {score}, {views} view{'s' * (views > 1)} per query "
                      f"(~{common['edges']} edges): bound = brute on {agreement} of {len(kind)} queries, "
                      f"median x-y error {xy_error:.3f} m, bound reads {common['reads']:.2%} of brute force's",
                      flush=True)
            matcher = brute = None  # their device memory goes before the next pair is built
        seconds[count] = time.perf_counter() - count_started
        print(f"{count} templates: {seconds[count]:.0f} s", flush=True)
        if args.json:  # after every size: a run cut short keeps what it measured
            args.json.write_text(json.dumps({"device": device.name, "turn": args.turn,
                                             "turn_noise_deg": args.turn_noise_deg, "seconds": seconds, "rows": rows,
                                             "best": bests}, indent=2) + "\n")
    print()
    for line in compared:
        print(f"against {args.compare_with}: {line}")
    turned = f"; turns of {args.turn} views, {args.turn_noise_deg:g}° yaw noise" if args.turn else ""
    print(f"Matching on {device.name} ({args.device}), {len(queries)} queries of ~{n_edges} edges{turned}; "
          f"seconds per size: {', '.join(f'{c:,} {s:.0f} s' for c, s in seconds.items())}")
    print("| templates | storage | score | views | edges | batch | search | ms per query | queries/s | bound = brute "
          "| x-y error [m] | reads [% of brute] | device MB (templates) |")
    print("|---:|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        reads = "" if r["reads"] is None else f"{100 * r['reads']:.2f}"
        print(f"| {r['templates']:,} | {'uint8' if r['bits'] == 8 else '2-bit'} | {r['score']} | {r['frames']} | "
              f"{r['edges']:,} | {r['batch']} | {r['search']} | "
              f"{r['ms']:.3f} | {1e3 / r['ms']:,.1f} | {'-' if r['agree'] is None else format(r['agree'], '.0%')} | "
              f"{r['xy_error_m']:.3f} | {reads} | "
              f"{r['device_mb']:,.0f} ({r['template_mb']:,.0f}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
