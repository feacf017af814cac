"""Top-K places from one global search: branch and bound against brute force, and what K costs.

    python bench/top_k.py --map /tmp/maps/floor-g0.4 --frames 60 --k 8

The same simulated frames (random drivable poses, the ``--preset`` camera, clutter, motion
blur as ``bench/sim_camera.py``) go through a global search three ways: branch and bound
asked for the best place only (``top_k`` 1: the cost of a single-shot fix), branch and bound
asked for ``--k`` places (which it scores exactly down to the K-th distinct place's seed or
``top_k_ratio`` of the best, whichever is higher), and brute force asked for ``--k``. A place is right within
max(0.5 m, the grid) and 5 degrees of the truth. Prints the table: how often brute force
has the right place in its K, how often branch and bound has it too on those frames, where
the right place ranks, and the time per query of each search.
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

from fleet.mapdb import open_map  # noqa: E402
from fleet.panorama import wrap_angle  # noqa: E402


def right_rank(hypotheses, truth, radius_m: float, yaw_rad: float = math.radians(5.0)) -> int | None:
    """The 0-based rank of the first hypothesis within ``radius_m`` and ``yaw_rad`` of ``truth``, or None."""
    for rank, h in enumerate(hypotheses):
        turn = abs(wrap_angle(h.yaw - truth[2]))
        if math.hypot(h.x - truth[0], h.y - truth[1]) <= radius_m and turn <= yaw_rad:
            return rank
    return None


def compare(db, *, frames: int = 60, k: int = 8, seed: int = 0, preset: str = "realistic", device: str = "cpu"):
    from matcher_worker import Matcher, right_radius_m
    from robot_agent import TooFewEdges, edge_query
    from sim_fleet import Clutter, map_camera, sample_poses

    rng = np.random.default_rng(seed)
    poses = sample_poses(db.occupancy, frames, rng)
    motion = np.column_stack([rng.uniform(0, 1, frames), np.zeros(frames), rng.normal(0, 0.4, frames)])
    movers = Clutter(db.occupancy, people=12, carts=3, seed=seed, floor_z=float(db.meta["model"]["floor_z_m"]))
    camera, sim = map_camera(db, device=device, options=preset, clutter=movers)
    images = sim.render_frames(poses, seed=seed, t=np.arange(frames) * 7.0, velocities=motion).images
    queries, truths = [], []
    for image, pose in zip(images, poses):
        try:
            queries.append(edge_query(image, camera, db.cylinder))
            truths.append(pose)
        except TooFewEdges:
            pass
    bound, brute = Matcher(db, device=device), Matcher(db, device=device, global_search="brute")
    bound.match(queries[:1])  # compile and warm up
    radius = right_radius_m(db.grid_m)
    runs = {}
    for name, matcher, top_k in (("bound, K = 1", bound, 1), (f"bound, K = {k}", bound, k),
                                 (f"brute, K = {k}", brute, k)):
        started = time.perf_counter()
        results = [matcher.match([q], top_k=top_k)[0] for q in queries]
        ranks = [right_rank(r.hypotheses, t, radius) for r, t in zip(results, truths)]
        runs[name] = {"ms_per_query": (time.perf_counter() - started) * 1e3 / max(len(queries), 1), "ranks": ranks,
                      "best": [r.best.template if r.best else None for r in results],
                      # How far below the best the right place scores: what a threshold must reach down to.
                      "right_over_best": [r.hypotheses[k].score / r.best.score for r, k in zip(results, ranks)
                                          if k is not None and r.best.score > 0]}
    bound_k, brute_k = runs[f"bound, K = {k}"], runs[f"brute, K = {k}"]
    in_brute = [i for i, r in enumerate(brute_k["ranks"]) if r is not None]
    kept = [i for i in in_brute if bound_k["ranks"][i] is not None]
    return {"map_id": db.map_id, "templates": db.template_count, "grid_m": db.grid_m, "preset": preset, "k": k,
            "frames": frames, "passed": len(queries), "device": str(bound.device),
            "brute_has_right": len(in_brute), "bound_keeps_it": len(kept),
            "recall": len(kept) / len(in_brute) if in_brute else None,
            "same_best": float(np.mean([a == b for a, b in zip(bound_k["best"], runs["bound, K = 1"]["best"])])),
            "right_first": float(np.mean([r == 0 for r in brute_k["ranks"]])) if queries else None,
            "rank_histogram": np.bincount([r for r in brute_k["ranks"] if r is not None], minlength=k).tolist(),
            "right_over_best_min": min(brute_k["right_over_best"], default=None),
            "right_over_best": brute_k["right_over_best"],
            "ms_per_query": {name: run["ms_per_query"] for name, run in runs.items()}}


def table(result: dict) -> str:
    ms = result["ms_per_query"]
    k = result["k"]
    return "\n".join([
        f"map {result['map_id']} ({result['templates']} templates, {result['grid_m']:g} m), {result['preset']} "
        f"frames, device {result['device']}",
        f"| frames passing | right place first (brute) | right in brute's top {k} | also in bound's top {k} | "
        f"bound K={k} best = K=1 best | ms/query bound K=1 | bound K={k} | brute K={k} |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {result['passed']} / {result['frames']} | {100 * result['right_first']:.0f} % | "
        f"{result['brute_has_right']} | {result['bound_keeps_it']} "
        f"({100 * (result['recall'] or 0):.0f} %) | {100 * result['same_best']:.0f} % | "
        f"{ms['bound, K = 1']:.0f} | {ms[f'bound, K = {k}']:.0f} | {ms[f'brute, K = {k}']:.0f} |",
        f"rank of the right place in brute force's {k} (0 = first): {result['rank_histogram']}; its score over "
        f"the best's, lowest: {result['right_over_best_min'] or float('nan'):.3f}",
    ])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", required=True, type=Path)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", default="realistic")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args()
    result = compare(open_map(args.map), frames=args.frames, k=args.k, seed=args.seed, preset=args.preset,
                     device=args.device)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
