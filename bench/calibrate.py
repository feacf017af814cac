"""Fits the matcher's fix confidence (``p_right``) on simulated frames and shows that it holds (issue 14).

    python bench/calibrate.py --map maps/floor-g0.4 --map maps/duplex-level-1-g0.2 \\
        --held-out maps/floor-s1-g0.4 --preset plain --preset realistic --preset busy --frames 200 \\
        --model-out matcher_worker/confidence-oriented.json --out out/calibrate

For each map and camera preset: random drivable poses (seeded per map), frames rendered from the
map's model with people and carts walking about and motion blur, the robot's edge path
(Canny 50/110, the 2.5 % rule), and per frame three requests, matched as a worker does:

* a narrowed window around the truth as a tracking robot would send it (centre off by
  N(0, 0.2 m) and N(0, 0.08 rad), m_d 0.3-0.8 m, m_theta 0.15-0.4 rad);
* the same window displaced 0.8-2.5 m (a robot that has drifted: its fixes are mostly wrong);
* a global search.

With ``--views N``, also N poses per map and preset seen by a turn in place of 8 frames (45 degrees
apart, the turn's motion blur), of which the first 2-8 are stitched into one query as a searching
robot's view of its turn is (``fleet.query.aligned_yaws`` on odometry with the simulated 2 % scale
error, then ``stitch_queries``, the newest frame the reference), asked the same three ways
(``view-narrowed``, ``view-displaced``, ``view-global``): the queries the agent sends while it
searches.

A fix is right within max(0.5 m, grid) and 5 degrees. The logistic model of
``matcher_worker.fit_confidence`` is fitted on the ``--map`` maps and checked on the ``--held-out``
maps and seeds it never saw: a reliability diagram (``reliability.png``), ROC AUC of narrowed
fixes, and at each threshold the share of right and of wrong narrowed fixes it accepts.
Prints the device and a table last; writes ``report.json`` and ``features.npz`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fleet.mapdb import open_map  # noqa: E402
from fleet.panorama import wrap_angle  # noqa: E402
from fleet.query import SearchWindow, aligned_yaws, stitch_queries  # noqa: E402
from matcher_worker import FEATURES, Matcher, fit_confidence, right_radius_m, roc_auc as auc  # noqa: E402
from robot_agent import TooFewEdges, edge_query  # noqa: E402
from sim_fleet import Clutter, map_camera, sample_poses  # noqa: E402

KINDS = ("narrowed", "displaced", "global", "view-narrowed", "view-displaced", "view-global")
VIEW_FRAMES = 8
TURN_RAD_S = 0.6  # relocalize.turn_rad_s: the blur of a frame taken while turning
THRESHOLDS = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95)


def requests_for(pose: np.ndarray, rng: np.random.Generator) -> list[tuple[str, SearchWindow | None]]:
    """The three requests of one frame: a tracking window, a displaced one, and a global search."""
    m_d, m_theta = rng.uniform(0.3, 0.8), rng.uniform(0.15, 0.4)
    near = pose + np.array([*rng.normal(0, 0.2, 2), rng.normal(0, 0.08)])
    heading = rng.uniform(-math.pi, math.pi)
    far = pose + np.array([*(rng.uniform(0.8, 2.5) * np.array([math.cos(heading), math.sin(heading)])),
                           rng.normal(0, 0.3)])
    return [("narrowed", SearchWindow(*near, m_d, m_theta)), ("displaced", SearchWindow(*far, m_d, m_theta)),
            ("global", None)]


def view_jobs(db, camera, sim, poses: np.ndarray, rng: np.random.Generator, *, seed: int) -> list[tuple]:
    """Per pose the first 2-8 frames of a turn in place stitched into one query, as (kind, true pose at the
    newest frame, query, window) rows of the three requests."""
    jobs = []
    for i, pose in enumerate(poses):
        yaws = pose[2] + np.arange(VIEW_FRAMES) * 2 * math.pi / VIEW_FRAMES
        camera_poses = np.column_stack([np.tile(pose[:2], (VIEW_FRAMES, 1)), yaws])
        images = sim.render_frames(camera_poses, seed=seed * 1009 + i, t=i * 10.0 + np.arange(VIEW_FRAMES),
                                   velocities=np.tile([0.0, 0.0, TURN_RAD_S], (VIEW_FRAMES, 1))).images
        count = int(rng.integers(2, VIEW_FRAMES + 1))
        odometry = yaws[0] + (yaws - yaws[0]) * (1.0 + rng.normal(0.0, 0.02))
        found = []
        for j in range(count):
            try:
                found.append((edge_query(images[j], camera, db.cylinder), odometry[j], yaws[j]))
            except TooFewEdges:
                continue
        if not found:
            continue
        queries, believed, true_yaws = zip(*found)
        aligned = aligned_yaws(list(queries), np.array(believed), db.cylinder.width, search_deg=10.0)
        query = stitch_queries(list(queries), aligned, db.cylinder.width, reference=-1)
        newest = np.array([pose[0], pose[1], wrap_angle(true_yaws[-1])])
        jobs += [(f"view-{kind}", newest, query, window) for kind, window in requests_for(newest, rng)]
    return jobs


def collect(db, matcher: Matcher, preset: str, *, frames: int, seed: int, device: str, batch: int = 32,
            views: int = 0) -> list[dict]:
    """One row per answered request: its features, whether it was right, and where it came from."""
    rng = np.random.default_rng(seed)
    poses = sample_poses(db.occupancy, frames, rng)
    floor_z = float(db.meta["model"]["floor_z_m"])
    people = max(2, int(db.occupancy.codes.size * db.occupancy.resolution_m ** 2 / 60))
    clutter = Clutter(db.occupancy, people=people, carts=max(1, people // 4), seed=seed, floor_z=floor_z)
    camera, sim = map_camera(db, device=device, options=preset, clutter=clutter)
    motion = np.column_stack([rng.uniform(0, 1, frames), np.zeros(frames), rng.normal(0, 0.4, frames)])
    images = sim.render_frames(poses, seed=seed, t=np.arange(frames) * 5.0, velocities=motion).images
    jobs = []
    for pose, image in zip(poses, images):
        try:
            query = edge_query(image, camera, db.cylinder)
        except TooFewEdges:
            continue
        jobs += [(kind, pose, query, window) for kind, window in requests_for(pose, rng)]
    if views:
        jobs += view_jobs(db, camera, sim, sample_poses(db.occupancy, views, rng), rng, seed=seed)
    rows = []
    radius = right_radius_m(db.grid_m)
    for kind in KINDS:  # global searches batch with each other, narrowed with narrowed (one kind a batch)
        same = [j for j in jobs if j[0] == kind]
        for first in range(0, len(same), batch):
            part = same[first : first + batch]
            results = matcher.match([j[2] for j in part], [j[3] for j in part])
            for (_, pose, query, _), result in zip(part, results):
                if result.status != "ok":
                    continue
                x, y, yaw = result.pose
                xy_error = math.hypot(x - pose[0], y - pose[1])
                yaw_error = abs(wrap_angle(yaw - pose[2]))
                rows.append({"map": db.map_id, "preset": preset, "seed": seed, "kind": kind,
                             "right": bool(xy_error <= radius and yaw_error <= math.radians(5.0)),
                             "xy_error_m": xy_error, "yaw_error_rad": yaw_error, **result.features})
    return rows


def reliability(p: np.ndarray, right: np.ndarray, bins: int = 10) -> list[dict]:
    edges = np.linspace(0, 1, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (p >= lo) & ((p < hi) | (hi == 1.0))
        if inside.any():
            out.append({"lo": float(lo), "hi": float(hi), "count": int(inside.sum()),
                        "predicted": float(p[inside].mean()), "observed": float(right[inside].mean())})
    return out


def plot(path: Path, curves: dict[str, list[dict]], p_held: np.ndarray, right_held: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    a.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="calibrated")
    for name, bins in curves.items():
        a.plot([c["predicted"] for c in bins], [c["observed"] for c in bins], marker="o", label=name)
    a.set_xlabel("p_right (mean in bin)")
    a.set_ylabel("share of fixes right")
    a.set_title("Reliability")
    a.legend(fontsize=8)
    b.hist([p_held[right_held], p_held[~right_held]], bins=20, range=(0, 1), label=["right", "wrong"],
           color=["tab:green", "tab:red"], stacked=False)
    b.set_yscale("log")
    b.set_xlabel("p_right")
    b.set_title("Held-out fixes")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary_rows(p: np.ndarray, rows: list[dict]) -> list[dict]:
    right = np.array([r["right"] for r in rows])
    kinds = np.array([r["kind"] for r in rows])
    score = np.array([r["score"] for r in rows])
    out = []
    for kind in KINDS + ("narrowed+displaced", "view-narrowed+displaced"):
        if kind.endswith("narrowed+displaced"):
            prefix = kind[: -len("narrowed+displaced")]
            keep = np.isin(kinds, (prefix + "narrowed", prefix + "displaced"))
        else:
            keep = kinds == kind
        if not keep.any():
            continue
        entry = {"kind": kind, "fixes": int(keep.sum()), "right": float(right[keep].mean()),
                 "auc_p_right": auc(p[keep], right[keep]), "auc_score": auc(score[keep], right[keep])}
        for t in THRESHOLDS:
            accept = p[keep] >= t
            entry[f"right_accepted@{t}"] = float(accept[right[keep]].mean()) if right[keep].any() else float("nan")
            entry[f"wrong_accepted@{t}"] = float(accept[~right[keep]].mean()) if (~right[keep]).any() else float("nan")
        out.append(entry)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, action="append", required=True, help="a map to fit on (repeatable)")
    parser.add_argument("--held-out", type=Path, action="append", default=[], help="a map to check on (repeatable)")
    parser.add_argument("--preset", action="append", default=None, help="camera preset (repeatable; default realistic)")
    parser.add_argument("--frames", type=int, default=100, help="frames per map and preset")
    parser.add_argument("--views", type=int, default=0, help="turns in place per map and preset, stitched (default none)")
    parser.add_argument("--seed", type=int, default=0, help="fit maps use seed, seed + 1, ...; held-out maps seed + 100")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--score", default="oriented", choices=("oriented", "paper"))
    parser.add_argument("--model-out", type=Path, default=None, help="write the fitted model here")
    parser.add_argument("--out", type=Path, default=Path("out/calibrate"))
    args = parser.parse_args()
    presets = args.preset or ["realistic"]
    started = time.perf_counter()
    fit_rows, held_rows = [], []
    for group, paths, base in ((fit_rows, args.map, args.seed), (held_rows, args.held_out, args.seed + 100)):
        for i, path in enumerate(paths):
            db = open_map(path)
            matcher = Matcher(db, device=args.device, score=args.score, confidence=False)
            for j, preset in enumerate(presets):
                rows = collect(db, matcher, preset, frames=args.frames, seed=base + 10 * i + j, device=args.device,
                               views=args.views)
                group.extend(rows)
                print(f"  {db.map_id} {preset}: {len(rows)} fixes, {np.mean([r['right'] for r in rows]):.0%} right "
                      f"({time.perf_counter() - started:.0f} s)", flush=True)
    features = lambda rows: np.array([[r[f] for f in FEATURES] for r in rows], np.float64)  # noqa: E731
    labels = lambda rows: np.array([r["right"] for r in rows])  # noqa: E731
    fitted_on = {"maps": sorted({r["map"] for r in fit_rows}), "presets": presets, "frames_per_map": args.frames,
                 "views_per_map": args.views,
                 "fixes": len(fit_rows), "seed": args.seed, "held_out": sorted({r["map"] for r in held_rows}),
                 "clutter": "people and carts", "motion_blur": True, "requests": list(KINDS)}
    model = fit_confidence(features(fit_rows), labels(fit_rows), score=args.score, fitted_on=fitted_on)
    if args.model_out:
        args.model_out.parent.mkdir(parents=True, exist_ok=True)
        args.model_out.write_text(model.to_json())
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"device": args.device, "host": platform.node(), "score": args.score, "fitted_on": fitted_on,
              "weights": dict(zip(FEATURES, model.weights.tolist())), "bias": model.bias, "results": []}
    curves = {}
    p_held, right_held = np.zeros(0), np.zeros(0, bool)
    for name, rows in (("fit", fit_rows), ("held-out", held_rows)):
        if not rows:
            continue
        p = 1.0 / (1.0 + np.exp(-np.clip(model.logit(features(rows)), -50, 50)))
        curves[name] = reliability(p, labels(rows))
        for entry in summary_rows(p, rows):
            report["results"].append({"set": name, **entry})
        if name == "held-out":
            p_held, right_held = p, labels(rows)
    report["reliability"] = curves
    np.savez_compressed(args.out / "features.npz", fit=features(fit_rows), fit_right=labels(fit_rows),
                        held=features(held_rows) if held_rows else np.zeros((0, len(FEATURES))),
                        held_right=labels(held_rows) if held_rows else np.zeros(0, bool), names=np.array(FEATURES))
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(args.out / "reliability.png", curves, p_held if len(p_held) else np.zeros(1), right_held
         if len(right_held) else np.zeros(1, bool))
    print(f"device: {args.device} ({platform.node()}); score {args.score}; fitted on {len(fit_rows)} fixes of "
          f"{', '.join(fitted_on['maps'])}; held out {len(held_rows)} of {', '.join(fitted_on['held_out']) or '-'}")
    print("weights: " + ", ".join(f"{k} {v:+.2f}" for k, v in report["weights"].items()) + f", bias {model.bias:+.2f}")
    print()
    print("| set | requests | fixes | right | ROC AUC p_right (score) | right / wrong accepted at p >= 0.5 | "
          "at 0.8 | at 0.9 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in report["results"]:
        print(f"| {r['set']} | {r['kind']} | {r['fixes']} | {100 * r['right']:.0f} % | {r['auc_p_right']:.3f} "
              f"({r['auc_score']:.3f}) | " + " | ".join(
                  f"{100 * r[f'right_accepted@{t}']:.0f} % / {100 * r[f'wrong_accepted@{t}']:.1f} %"
                  for t in (0.5, 0.8, 0.9)) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
