"""Simulated camera benchmark: the same random poses rendered with each camera variant, matched as ``vgm eval`` does.

    python bench/sim_camera.py --map /tmp/maps/small-floor --window 0.8 0.3
    python bench/sim_camera.py --map /tmp/maps/floor-g0.4 --variant plain --variant realistic \\
        --variant "realistic:max_shapes=0" --strip docs/img/sim-camera.png

A variant is a preset of ``sim_fleet.PRESETS`` with optional changes
(``realistic:tile_m=0,gamma=1``; ``max_shapes=0`` hides the clutter). Per
variant: the share of frames that pass the 2.5 % edge rule, the narrowed
(``--window`` m_d m_theta around the truth) and global x-y and yaw errors
(median and 90th percentile over the frames that passed), the share of global
fixes within 0.5 m, and the render time per frame. Frames move (random forward
speed 0-1 m/s and yaw rate, sd 0.4 rad/s, for motion blur; ``--still``: not)
and carry clutter (``--clutter people,carts``) at a different time each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fleet.mapdb import open_map  # noqa: E402
from sim_fleet import Clutter, SimCameraOptions, camera_options, map_camera  # noqa: E402


def parse_variant(spec: str) -> tuple[str, SimCameraOptions]:
    """``"realistic"`` or ``"realistic:tile_m=0.6,gamma=2"`` -> ``(spec, options)``."""
    name, _, changes = spec.partition(":")
    fields = {f.name: f.type for f in dataclasses.fields(SimCameraOptions)}
    updates = {}
    for item in filter(None, changes.split(",")):
        key, _, value = item.partition("=")
        if key not in fields:
            raise ValueError(f"unknown camera option {key!r} in {spec!r}")
        updates[key] = int(value) if fields[key] in ("int", int) else float(value)
    return spec, camera_options(name or None, **updates)


def compare(db, variants: list[str], *, queries: int = 60, seed: int = 0, window=(0.4, 0.3),
            global_search: bool = True, clutter: tuple[int, int] = (12, 3), moving: bool = True,
            device: str = "cpu", strip: str | None = None, strip_frames: int = 4,
            scores: tuple[str, ...] = ("oriented",)) -> list[dict]:
    """Renders the same random poses with each camera variant and matches them as ``vgm eval`` does.

    Per variant: the share of frames that pass the 2.5 % rule; the narrowed (``window``:
    m_d, m_theta around the truth) and global errors, median and 90th percentile over the
    frames that passed, and over the frames that passed with the first variant too
    ("common"); the render time. ``moving``: each frame has a random forward speed (0-1 m/s)
    and yaw rate (sd 0.4 rad/s) for motion blur; the clutter is at a different time in
    every frame. Each of ``scores`` (the matcher's similarity) matches the same frames.
    """
    from matcher_worker import Matcher
    from sim_fleet import match_frame, sample_poses

    rng = np.random.default_rng(seed)
    poses = sample_poses(db.occupancy, queries, rng)
    motion = np.column_stack([rng.uniform(0, 1, queries), np.zeros(queries), rng.normal(0, 0.4, queries)])
    times = np.arange(queries) * 7.0
    floor_z = float(db.meta["model"]["floor_z_m"])
    movers = Clutter(db.occupancy, people=clutter[0], carts=clutter[1], seed=seed, floor_z=floor_z)
    matchers = {score: Matcher(db, device=device, score=score) for score in scores}
    results, strips, reference = [], [], None
    for spec, score in [(v, s) for v in variants for s in scores]:
        matcher = matchers[score]
        name, options = parse_variant(spec)
        camera, sim = map_camera(db, device=device, options=options, clutter=movers)
        sim.render(poses[:1])  # compile and warm up
        started, cpu = time.perf_counter(), time.process_time()
        frames = sim.render_frames(poses, seed=seed, t=times, velocities=motion if moving else None)
        entry = {"variant": name if len(scores) == 1 else f"{name} [{score}]", "queries": queries, "score": score,
                 "render_ms_per_frame": (time.perf_counter() - started) * 1e3 / queries,
                 "render_cpu_ms_per_frame": (time.process_time() - cpu) * 1e3 / queries,
                 "clutter_pixels": float(frames.clutter_mask().mean())}
        searches = {"narrowed": tuple(window)} | ({"global": None} if global_search else {})
        for label, search in searches.items():
            rows = [match_frame(matcher, f, camera, p, search) for f, p in zip(frames.images, poses)]
            xy = np.array([r.get("xy_error_m", np.nan) for r in rows])
            yaw = np.array([r.get("yaw_error_rad", np.nan) for r in rows])
            passed = np.array([r["status"] != "too_few_edges" for r in rows])
            score = np.array([r.get("score", np.nan) for r in rows])
            right = xy <= max(0.5, db.grid_m)  # NaN (no fix) is not right
            if right.any():  # how right fixes score (the agent judges by p_right)
                entry[f"{label}_right_score_p10"], entry[f"{label}_right_score_median"] = (
                    float(v) for v in np.percentile(score[right], [10, 50]))
            entry["pass"] = float(passed.mean())
            if reference is None:
                reference = passed
            for subset, keep in (("", passed), ("common_", passed & reference)):
                # Frames that passed but got no pose (an empty window) count as misses, not in the percentiles.
                fixed = keep & ~np.isnan(xy)
                for stat, q in (("median", 50), ("p90", 90)):
                    for key, values in (("xy_m", xy), ("yaw_rad", yaw)):
                        entry[f"{label}_{subset}{stat}_{key}"] = (float(np.percentile(values[fixed], q))
                                                                  if fixed.any() else None)
                entry[f"{label}_{subset}within_0.5m"] = float(np.mean(xy[keep] <= 0.5)) if keep.any() else None
        results.append(entry)
        strips.append(frames.images[:strip_frames])
        print(format_row(entry), flush=True)
    if strip:
        draw_strip(strips[:: len(scores)], variants, camera, strip)
    return results


HEADER = ("| camera | pass 2.5 % | narrowed x-y median / p90 [m] | narrowed yaw median / p90 [deg] | "
          "narrowed x-y, common frames [m] | score of right narrowed fixes p10 / median | "
          "global x-y median / p90 [m] | "
          "global within 0.5 m (common) | render ms per frame (CPU) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|")


def format_row(entry: dict) -> str:
    def f(key, scale=1.0, digits=2):
        value = entry.get(key)
        return "-" if value is None else f"{value * scale:.{digits}f}"

    deg = 180 / math.pi
    return (f"| {entry['variant']} | {entry['pass'] * 100:.0f} % | {f('narrowed_median_xy_m')} / "
            f"{f('narrowed_p90_xy_m')} | {f('narrowed_median_yaw_rad', deg, 1)} / "
            f"{f('narrowed_p90_yaw_rad', deg, 1)} | "
            f"{f('narrowed_common_median_xy_m')} / {f('narrowed_common_p90_xy_m')} | "
            f"{f('narrowed_right_score_p10')} / {f('narrowed_right_score_median')} | "
            f"{f('global_median_xy_m')} / {f('global_p90_xy_m')} | {f('global_within_0.5m', 100, 0)} % "
            f"({f('global_common_within_0.5m', 100, 0)} %) | {entry['render_ms_per_frame']:.0f} "
            f"({entry['render_cpu_ms_per_frame']:.0f}) |")


def draw_strip(strips: list[np.ndarray], names: list[str], camera, path) -> None:
    """A picture: per variant a row of frames, each beside its Canny edges."""
    import cv2

    from robot_agent import edge_image

    rows = []
    for frames, name in zip(strips, names):
        tiles = []
        for frame in frames:
            edges = edge_image(frame, (camera.width, camera.height), canny_low=50.0, canny_high=110.0)
            tiles += [frame, np.full((frame.shape[0], 2), 255, np.uint8), edges,
                      np.full((frame.shape[0], 8), 255, np.uint8)]
        row = np.hstack(tiles[:-1])
        label = np.full((22, row.shape[1]), 255, np.uint8)
        cv2.putText(label, name, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 0, 1, cv2.LINE_AA)
        rows += [label, row]
    cv2.imwrite(str(path), np.vstack(rows))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", required=True, help="map folder")
    parser.add_argument("--variant", action="append",
                        help="preset[:option=value,...] (repeat; default: plain and realistic)")
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--window", type=float, nargs=2, default=(0.4, 0.3), metavar=("M_D", "M_THETA"))
    parser.add_argument("--no-global", action="store_true", help="narrowed search only")
    parser.add_argument("--clutter", default="12,3", help="people,carts (default 12,3)")
    parser.add_argument("--still", action="store_true", help="no motion blur")
    parser.add_argument("--strip", help="write a picture of the first frames and their edges here")
    parser.add_argument("--strip-frames", type=int, default=4, help="frames per variant in the picture (default 4)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--device", default="cpu", help="Warp device for rendering and matching (default cpu)")
    parser.add_argument("--score", action="append", choices=("oriented", "paper"), default=None,
                        help="the matcher's similarity (repeatable: each on the same frames; default oriented)")
    args = parser.parse_args(argv)
    print(HEADER)
    people, carts = (int(v) for v in args.clutter.split(","))
    results = compare(open_map(args.map), args.variant or ["plain", "realistic"], queries=args.queries,
                      seed=args.seed, window=tuple(args.window), global_search=not args.no_global,
                      clutter=(people, carts), moving=not args.still, strip=args.strip,
                      strip_frames=args.strip_frames, device=args.device, scores=tuple(args.score or ["oriented"]))
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(results, stream, indent=2)


if __name__ == "__main__":
    main()
