"""``vgm eval``: the paper's single-performance evaluation (Section IV) on rendered queries.

Random drivable poses (seeded) -> shaded camera frames of the map's own model ->
the robot's edge path -> global matching -> errors against ground truth, as
Table II (pose error), Table III (database size, time per query), recall at
three thresholds and Fig. 7's cumulative error plot.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from fleet.mapdb import MapDatabase, Occupancy, open_map
from fleet.panorama import wrap_angle
from fleet.query import SearchWindow
from matcher_worker import Matcher
from robot_agent import Camera, TooFewEdges, edge_query

from ._camera import map_camera

log = logging.getLogger(__name__)

RECALL_THRESHOLDS = ((0.1, 2.0), (0.25, 5.0), (1.0, 10.0))  # metres, degrees


def sample_poses(occupancy: Occupancy, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) robot poses ``(x, y, yaw)`` uniform over the drivable cells and all yaws."""
    cells = np.argwhere(occupancy.codes == Occupancy.DRIVABLE)
    if len(cells) == 0:
        raise ValueError("the map has no drivable cells to place queries on")
    chosen = cells[rng.integers(0, len(cells), count)]
    xy = occupancy.cell2world(chosen) + rng.uniform(-0.5, 0.5, (count, 2)) * occupancy.resolution_m
    return np.column_stack([xy, rng.uniform(-math.pi, math.pi, count)])


def evaluate_map(
    db: MapDatabase,
    *,
    queries: int,
    seed: int,
    device: str,
    window: tuple[float, float] | None = None,
    bits: int = 8,
    scene: Path | None = None,
    score: str = "oriented",
) -> dict:
    """Runs the evaluation on one map; returns its numbers and the per-query rows.

    Frames are rendered from the map's own model, or from ``scene`` (a mesh in the map's
    coordinates: what the building looks like now).
    """
    camera, sim = map_camera(db, device=device, scene=scene)
    rng = np.random.default_rng(seed)
    truth = sample_poses(db.occupancy, queries, rng)
    frames = sim.render(truth, seed=seed)
    matcher = Matcher(db, device=device, bits=bits, score=score)
    rows = []
    for i, (pose, frame) in enumerate(zip(truth, frames)):
        rows.append(match_frame(matcher, frame, camera, pose, window))
        if (i + 1) % max(1, queries // 10) == 0:
            log.info("%s: %d of %d queries", db.map_id, i + 1, queries)
    return summarize(db, rows, device=device, bits=bits, score=score)


def evaluate_dataset(
    db: MapDatabase, dataset: Path, *, device: str, window: tuple[float, float] | None = None, bits: int = 8,
    score: str = "oriented",
) -> dict:
    """Runs the evaluation on a recorded dataset folder (see :mod:`sim_fleet._dataset`).

    Every image poses.csv names is checked first: a missing one or one that is not an image stops
    it before any matching, with the file and its line (:func:`sim_fleet._dataset.checked_poses`).
    """
    from robot_agent import check_mount_height, load_camera

    from ._dataset import checked_poses, read_frame

    dataset = Path(dataset)
    camera, mount_height_m = load_camera(dataset / "camera.toml")
    check_mount_height(mount_height_m, db, source=str(dataset / "camera.toml"))
    poses = checked_poses(dataset)
    matcher = Matcher(db, device=device, bits=bits, score=score)
    rows = []
    for name, line, x, y, yaw in poses:
        frame = read_frame(dataset, name, line)
        rows.append({"image": name, **match_frame(matcher, frame, camera, np.array([x, y, yaw]), window)})
    return summarize(db, rows, device=device, bits=bits, score=score)


def match_frame(
    matcher: Matcher, frame: np.ndarray, camera: Camera, pose: np.ndarray, window: tuple[float, float] | None
) -> dict:
    """One frame through the robot's edge path and the matcher; its errors against ``pose``."""
    row = {"x": float(pose[0]), "y": float(pose[1]), "yaw": float(pose[2])}
    try:
        query = edge_query(frame, camera, matcher.db.cylinder)
    except TooFewEdges as error:
        row.update(status="too_few_edges", edge_fraction=error.fraction)
        return row
    search = None if window is None else SearchWindow(pose[0], pose[1], pose[2], *window)
    started = time.perf_counter()
    (result,) = matcher.match([query], [search])
    row.update(status=result.status, edges=query.size, ms=(time.perf_counter() - started) * 1e3)
    if result.pose is not None:
        x, y, yaw = result.pose
        row.update(est_x=x, est_y=y, est_yaw=yaw, score=result.best.score, ambiguity=result.ambiguity,
                   grid_xy_error_m=math.hypot(result.best.x - pose[0], result.best.y - pose[1]),
                   xy_error_m=math.hypot(x - pose[0], y - pose[1]), yaw_error_rad=abs(wrap_angle(yaw - pose[2])))
    return row


def summarize(db: MapDatabase, rows: list[dict], *, device: str, bits: int = 8, score: str = "oriented") -> dict:
    matched = [r for r in rows if "xy_error_m" in r]
    xy = np.array([r["xy_error_m"] for r in matched])
    yaw = np.array([r["yaw_error_rad"] for r in matched])
    ms = np.array([r["ms"] for r in rows if "ms" in r])
    n = len(rows)

    def stat(values, fn):
        return float(fn(values)) if len(values) else None

    report = {
        "map_id": db.map_id,
        "grid_m": db.grid_m,
        "templates": db.template_count,
        "db_mb": db.templates.nbytes / 1e6,
        "template_bits": bits,
        "score": score,
        "device": device,
        "queries": n,
        "matched": len(matched),
        "too_few_edges": sum(r["status"] == "too_few_edges" for r in rows),
        "max_xy_m": stat(xy, np.max), "mean_xy_m": stat(xy, np.mean), "median_xy_m": stat(xy, np.median),
        "max_yaw_rad": stat(yaw, np.max), "mean_yaw_rad": stat(yaw, np.mean), "median_yaw_rad": stat(yaw, np.median),
        "ms_per_query": stat(ms, np.median),
        "rows": rows,
    }
    for metres, degrees in RECALL_THRESHOLDS:
        hits = np.sum((xy <= metres) & (yaw <= math.radians(degrees)))
        report[f"recall_{metres:g}m_{degrees:g}deg"] = float(hits / n) if n else None
    return report


def tables(reports: list[dict]) -> str:
    """Tables II and III and the recalls, as Markdown."""
    def f(value, digits=3):
        return "-" if value is None else f"{value:.{digits}f}"

    lines = ["Table II: pose error", "",
             "| map | d [m] | queries | matched | max x,y [m] | max yaw [rad] | mean x,y [m] | mean yaw [rad] "
             "| median x,y [m] | median yaw [rad] |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in reports:
        lines.append(f"| {r['map_id']} | {r['grid_m']:g} | {r['queries']} | {r['matched']} | {f(r['max_xy_m'])} | "
                     f"{f(r['max_yaw_rad'])} | {f(r['mean_xy_m'])} | {f(r['mean_yaw_rad'])} | {f(r['median_xy_m'])} | "
                     f"{f(r['median_yaw_rad'])} |")
    lines += ["", "Table III: database and time per query", "",
              "| map | d [m] | templates | database [MB] | ms per query | device |", "|---|---:|---:|---:|---:|---|"]
    for r in reports:
        lines.append(f"| {r['map_id']} | {r['grid_m']:g} | {r['templates']} | {r['db_mb']:.0f} | "
                     f"{f(r['ms_per_query'], 1)} | {r['device']} |")
    lines += ["", "Recall (x,y and yaw both within)", "",
              "| map | " + " | ".join(f"{m:g} m, {d:g} deg" for m, d in RECALL_THRESHOLDS) + " |",
              "|---|" + "---:|" * len(RECALL_THRESHOLDS)]
    for r in reports:
        cells = [f(r[f"recall_{m:g}m_{d:g}deg"], 2) for m, d in RECALL_THRESHOLDS]
        lines.append(f"| {r['map_id']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_cdf(reports: list[dict], path: Path) -> Path:
    """Fig. 7: cumulative share of queries against the x-y error, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in reports:
        errors = np.sort([row["xy_error_m"] for row in r["rows"] if "xy_error_m" in row])
        if len(errors):
            share = np.arange(1, len(errors) + 1) / r["queries"]
            ax.step(np.maximum(errors, 1e-3), share, where="post", label=f"{r['map_id']} (d = {r['grid_m']:g} m)")
    ax.set_xscale("log")
    ax.set_xlabel("x-y error [m]")
    ax.set_ylabel("cumulative share of queries")
    ax.set_ylim(0, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Cumulative error (paper Fig. 7)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def localize(
    map_dir: Path,
    image_path: Path,
    camera_path: Path,
    *,
    window: tuple[float, float, float, float, float] | None = None,
    device: str = "cpu",
    top_k: int = 5,
    score: str = "oriented",
) -> dict:
    """``vgm localize``: one photo -> pose, score and top-K hypotheses on a map."""
    import cv2

    from robot_agent import check_mount_height, load_camera

    camera, mount_height_m = load_camera(camera_path)
    if not Path(image_path).is_file():
        raise FileNotFoundError(f"no image at {image_path}")
    frame = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
    if frame is None:
        raise ValueError(f"{image_path} is not an image OpenCV can read (PNG, JPEG, ...)")
    if (frame.shape[1], frame.shape[0]) != (camera.width, camera.height):
        # Resizing would silently pair the image with intrinsics of another size.
        raise ValueError(f"{image_path} is {frame.shape[1]} x {frame.shape[0]} px but {camera_path} calibrates "
                         f"{camera.width} x {camera.height}: resize the image, or give the calibration of its size")
    db = open_map(map_dir)
    check_mount_height(mount_height_m, db, source=str(camera_path))
    try:
        query = edge_query(frame, camera, db.cylinder)
    except TooFewEdges as error:
        return {"status": "too_few_edges", "reason": str(error), "edge_fraction": error.fraction}
    search = SearchWindow(*window) if window is not None else None
    started = time.perf_counter()
    (result,) = Matcher(db, device=device, score=score).match([query], [search], top_k=top_k)
    elapsed = time.perf_counter() - started
    answer = {"status": result.status, "map_id": db.map_id, "edges": query.size, "match_ms": elapsed * 1e3,
              "templates_scored": int(result.templates_scored), "shifts_scored": int(result.shifts_scored)}
    if result.pose is not None:
        x, y, yaw = result.pose
        answer.update(x=x, y=y, yaw=yaw, score=result.best.score, ambiguity=result.ambiguity,
                      covariance=np.asarray(result.covariance).tolist(),
                      p_right=result.p_right,
                      hypotheses=[{"x": h.x, "y": h.y, "yaw": h.yaw, "score": h.score, "p_right": h.p_right}
                                  for h in result.hypotheses])
    return answer


def main(
    map_dirs: list[Path],
    *,
    queries: int = 50,
    seed: int = 0,
    device: str = "cpu",
    out: Path = Path("out/eval"),
    window: tuple[float, float] | None = None,
    dataset: Path | None = None,
    bits: int = 8,
    scene: Path | None = None,
    score: str = "oriented",
) -> Path:
    """Evaluates each map (on rendered queries, or on a recorded ``dataset``) and writes
    ``report.json``, ``tables.md`` and ``error_cdf.png`` to ``out``. ``scene`` renders the
    queries from that mesh instead of each map's own model."""
    if queries < 1:
        raise ValueError(f"--queries must be at least 1, got {queries}")
    dbs = [open_map(d) for d in map_dirs]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if dataset is not None:
        reports = [evaluate_dataset(db, dataset, device=device, window=window, bits=bits, score=score) for db in dbs]
    else:
        reports = [evaluate_map(db, queries=queries, seed=seed, device=device, window=window, bits=bits,
                                scene=scene, score=score) for db in dbs]
    (out / "report.json").write_text(json.dumps({"seed": seed, "scene": str(scene) if scene else None,
                                                 "maps": {r["map_id"]: r for r in reports}}, indent=2) + "\n")
    text = tables(reports)
    (out / "tables.md").write_text(text)
    plot_cdf(reports, out / "error_cdf.png")
    print(text)
    return out
