"""``vgm eval --turn K`` and ``--cameras``: one frame beside the frames of a turn in place stitched into one query.

Each seeded pose is rendered K times while the body turns in place counter-clockwise by
``360 / K`` degrees between frames (motion blur of the turn's rate, ``relocalize.turn_rad_s``), or,
with a rig, once per camera at its mount yaw. The frames go through the robot's own edge path
(:func:`robot_agent.edge_query`, the 2.5 % rule frame by frame) and the first 1, 2, 3 and K of them
are stitched (:func:`fleet.query.stitch_queries`) into one global query each, referenced to the
first frame that passed the rule, with the yaws the robot would use: odometry's (the true turn times
one plus a scale error of ``sim.odometry_scale_std``, plus :data:`ODOMETRY_YAW_STD_RAD` of noise per
frame) refined by the frames' overlap (:func:`fleet.query.aligned_yaws`, within
``relocalize.stitch_search_deg``); a rig's mounts are exact. Per number of frames the report gives
right first (the best place within :data:`RIGHT_M` and :data:`RIGHT_DEG` of the truth), right among
the top-K places, the median x-y error, the ROC AUC of ``p_right`` (right as its model defines it:
max(0.5 m, grid) and 5 degrees), edges and ms per query.

Recorded datasets (``--dataset``) are grouped into turns by a ``group`` column of ``poses.csv``, or,
without one, by rows of equal x and y (to the millimetre), in file order; their ``yaw`` column (the
ground truth) stands in for the odometry's yaw.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from fleet.mapdb import MapDatabase, open_map
from fleet.panorama import wrap_angle
from fleet.query import EdgeQuery, aligned_yaws, stitch_queries
from matcher_worker import Matcher, right_radius_m, roc_auc
from robot_agent import Camera, TooFewEdges, edge_query

log = logging.getLogger(__name__)

RIGHT_M, RIGHT_DEG = 1.0, 10.0  # a place, as vgm relocalize-eval judges a commit
ODOMETRY_YAW_STD_RAD = math.radians(1.0)


def frame_counts(frames: int) -> list[int]:
    """The numbers of frames reported for ``frames`` per pose: 1, 2, 3 and ``frames`` (those up to it)."""
    return sorted({n for n in (1, 2, 3, frames) if 1 <= n <= frames})


def turn_yaws(start_yaw: float, frames: int) -> np.ndarray:
    """(frames,) body yaws of a full counter-clockwise turn from ``start_yaw`` in ``frames`` equal steps."""
    return wrap_angle(start_yaw + np.arange(frames) * 2 * math.pi / frames)


def stitched_rows(matcher: Matcher, queries: list[EdgeQuery | None], odometry_yaws: np.ndarray,
                  true_poses: np.ndarray, counts: list[int], *, top_k: int, search_deg: float = 0.0) -> list[dict]:
    """Per number of frames ``n`` in ``counts``: the first ``n`` frames' queries (None: below the edge
    rule) stitched and matched globally, its errors against the reference frame's true pose.

    Args:
        queries: (K,) each frame's query or None.
        odometry_yaws: (K,) the body yaw the robot believes at each frame.
        true_poses: (K, 3) the true body pose at each frame.
    """
    rows = []
    for n in counts:
        kept = [j for j in range(n) if queries[j] is not None]
        row = {"frames": n, "frames_with_edges": len(kept)}
        if not kept:
            rows.append({**row, "status": "too_few_edges"})
            continue
        reference = kept[0]
        frames = [queries[j] for j in kept]
        yaws = aligned_yaws(frames, odometry_yaws[kept], matcher.width, search_deg=search_deg)
        query = stitch_queries(frames, yaws, matcher.width, reference=0)
        started = time.perf_counter()
        (result,) = matcher.match([query], [None], top_k=top_k)
        turned = np.unwrap(true_poses[kept, 2]) - true_poses[reference, 2]
        row.update(stitch_error_deg=float(np.degrees(np.abs(wrap_angle(yaws - yaws[0] - turned)).max())),
                   status=result.status, edges=query.size, columns=query.columns_covered(matcher.width),
                   ms=(time.perf_counter() - started) * 1e3)
        if result.pose is not None:
            truth = true_poses[reference]
            row.update(_errors(result.pose, truth, grid_m=matcher.db.grid_m),
                       est=[float(v) for v in result.pose], p_right=result.p_right, score=result.best.score,
                       ambiguity=result.ambiguity,
                       right_in_top=any(_place_right((h.x, h.y, h.yaw), truth) for h in result.hypotheses))
        rows.append(row)
    return rows


def _place_right(pose, truth) -> bool:
    return (math.hypot(pose[0] - truth[0], pose[1] - truth[1]) <= RIGHT_M
            and abs(wrap_angle(pose[2] - truth[2])) <= math.radians(RIGHT_DEG))


def _errors(pose, truth, *, grid_m: float) -> dict:
    xy = math.hypot(pose[0] - truth[0], pose[1] - truth[1])
    yaw = abs(wrap_angle(pose[2] - truth[2]))
    return {"xy_error_m": xy, "yaw_error_rad": yaw, "right_first": _place_right(pose, truth),
            "right": xy <= right_radius_m(grid_m) and yaw <= math.radians(5.0)}


def frame_queries(frames: np.ndarray, cameras: list[Camera], db: MapDatabase, *, min_edge_fraction: float
                  ) -> list[EdgeQuery | None]:
    """(K, h, w) frames, each of its camera -> (K,) queries, None where a frame is below the edge rule."""
    out = []
    for frame, camera in zip(frames, cameras):
        try:
            out.append(edge_query(frame, camera, db.cylinder, min_edge_fraction=min_edge_fraction))
        except TooFewEdges:
            out.append(None)
    return out


def evaluate_turns(db: MapDatabase, *, queries: int, seed: int, device: str, turn: int | None = None,
                   rig_yaws_deg: list[float] | None = None, preset: str | None = None, clutter=None,
                   turn_rad_s: float = 0.6, top_k: int = 8, min_edge_fraction: float = 0.025,
                   score: str = "oriented", odometry_scale_std: float = 0.02, search_deg: float = 10.0,
                   progress: bool = True) -> dict:
    """``queries`` seeded poses of ``db``, each seen by a turn of ``turn`` frames or by a rig of cameras
    at ``rig_yaws_deg`` (their mounts on the body); the report of :func:`summarize_turns`."""
    from dataclasses import replace

    from ._camera import map_camera
    from ._eval import sample_poses

    if (turn is None) == (rig_yaws_deg is None):
        raise ValueError("give either turn (frames of a turn in place) or rig_yaws_deg (the cameras' mounts)")
    if turn is not None and turn < 1:
        raise ValueError(f"--turn must be at least 1, got {turn}")
    camera, sim = map_camera(db, device=device, options=preset, clutter=clutter)
    rng = np.random.default_rng(seed)
    starts = sample_poses(db.occupancy, queries, rng)
    matcher = Matcher(db, device=device, score=score)
    if turn is not None:
        frames_per_pose = turn
        mounts = np.zeros(turn)
        cameras = [camera] * turn
        velocity = np.array([0.0, 0.0, turn_rad_s])
    else:
        frames_per_pose = len(rig_yaws_deg)
        mounts = np.radians(np.asarray(rig_yaws_deg, np.float64))
        cameras = [replace(camera, yaw_offset_rad=float(m)) for m in mounts]
        velocity = np.zeros(3)
    counts = frame_counts(frames_per_pose)
    rows = []
    started = time.perf_counter()
    for i, start in enumerate(starts):
        body_yaws = turn_yaws(start[2], turn) if turn is not None else np.full(frames_per_pose, start[2])
        true_poses = np.column_stack([np.tile(start[:2], (frames_per_pose, 1)), body_yaws])
        camera_poses = true_poses + np.column_stack([np.zeros((frames_per_pose, 2)), mounts])
        frames = sim.render_frames(camera_poses, seed=seed * 100_003 + i, t=i * 10.0 + np.arange(frames_per_pose),
                                   velocities=np.tile(velocity, (frames_per_pose, 1))).images
        odometry = np.unwrap(body_yaws)
        if turn is not None:  # the turn as odometry measured it: a scale error, and a degree or so of noise
            turned = odometry - odometry[0]
            odometry = odometry[0] + turned * (1.0 + rng.normal(0.0, odometry_scale_std)) + np.concatenate(
                [[0.0], rng.normal(0.0, ODOMETRY_YAW_STD_RAD, turn - 1)])
        found = frame_queries(frames, cameras, db, min_edge_fraction=min_edge_fraction)
        for row in stitched_rows(matcher, found, odometry, true_poses, counts, top_k=top_k,
                                 search_deg=search_deg if turn is not None else 0.0):
            rows.append({"pose": i, "x": float(start[0]), "y": float(start[1]), "yaw": float(start[2]), **row})
        if progress and ((i + 1) % max(1, queries // 10) == 0 or i + 1 == queries):
            log.info("%s: %d of %d poses (%.0f s)", db.map_id, i + 1, queries, time.perf_counter() - started)
    what = {"turn": turn} if turn is not None else {"rig_yaws_deg": [float(v) for v in rig_yaws_deg]}
    from ._camera_options import DEFAULT_PRESET

    return summarize_turns(db, rows, counts, device=device, preset=preset or DEFAULT_PRESET, **what)


def dataset_groups(poses: list[tuple[str, int, float, float, float]], groups: list[str] | None
                   ) -> list[list[int]]:
    """Indices of ``poses`` ``(image, line, x, y, yaw)`` grouped into turns: by ``groups`` (one label a
    row) when given, else by equal x and y to the millimetre; groups and rows in file order."""
    keys = groups if groups is not None else [(round(p[2], 3), round(p[3], 3)) for p in poses]
    out: dict = {}
    for i, key in enumerate(keys):
        out.setdefault(key, []).append(i)
    return list(out.values())


def evaluate_dataset_turns(db: MapDatabase, dataset: Path, *, device: str, top_k: int = 8,
                           min_edge_fraction: float = 0.025, score: str = "oriented", search_deg: float = 10.0
                           ) -> dict:
    """A recorded dataset's turns (:func:`dataset_groups`) stitched and matched as :func:`evaluate_turns` does."""
    from robot_agent import check_mount_height, load_camera

    from ._dataset import checked_poses, pose_groups, read_frame

    dataset = Path(dataset)
    camera, mount_height_m = load_camera(dataset / "camera.toml")
    check_mount_height(mount_height_m, db, source=str(dataset / "camera.toml"))
    poses = checked_poses(dataset)
    groups = dataset_groups(poses, pose_groups(dataset / "poses.csv"))
    most = max(len(g) for g in groups)
    counts = frame_counts(most)
    matcher = Matcher(db, device=device, score=score)
    rows = []
    for number, members in enumerate(groups):
        frames = [read_frame(dataset, poses[j][0], poses[j][1]) for j in members]
        found = frame_queries(np.asarray(frames), [camera] * len(frames), db, min_edge_fraction=min_edge_fraction)
        true_poses = np.array([poses[j][2:] for j in members], np.float64)
        odometry = np.unwrap(true_poses[:, 2])
        here = [n for n in counts if n <= len(members)]
        for row in stitched_rows(matcher, found, odometry, true_poses, here, top_k=top_k, search_deg=search_deg):
            rows.append({"pose": number, "image": poses[members[0]][0], "x": float(true_poses[0, 0]),
                         "y": float(true_poses[0, 1]), "yaw": float(true_poses[0, 2]), **row})
    return summarize_turns(db, rows, counts, device=device, preset=None, dataset=str(dataset))


def summarize_turns(db: MapDatabase, rows: list[dict], counts: list[int], *, device: str, preset: str | None,
                    **what) -> dict:
    """Per number of frames: poses, right first, right in the top-K, median error, AUC of ``p_right``, ms."""
    table = []
    for n in counts:
        mine = [r for r in rows if r["frames"] == n]
        matched = [r for r in mine if "xy_error_m" in r]
        xy = np.array([r["xy_error_m"] for r in matched])
        judged = [r for r in matched if r.get("p_right") is not None]
        table.append({
            "frames": n, "poses": len(mine), "matched": len(matched),
            "too_few_edges": sum(r["status"] == "too_few_edges" for r in mine),
            "right_first": sum(bool(r.get("right_first")) for r in mine) / len(mine) if mine else None,
            "right_in_top": sum(bool(r.get("right_in_top")) for r in mine) / len(mine) if mine else None,
            "median_xy_m": float(np.median(xy)) if len(xy) else None,
            "median_yaw_rad": float(np.median([r["yaw_error_rad"] for r in matched])) if matched else None,
            "auc_p_right": roc_auc(np.array([r["p_right"] for r in judged]), np.array([r["right"] for r in judged]))
            if judged else None,
            "median_edges": float(np.median([r["edges"] for r in mine if "edges" in r])) if matched else None,
            "ms_per_query": float(np.median([r["ms"] for r in mine if "ms" in r])) if matched else None,
            "max_stitch_error_deg": max((r["stitch_error_deg"] for r in mine if "stitch_error_deg" in r), default=None),
        })
    return {"map_id": db.map_id, "grid_m": db.grid_m, "templates": db.template_count, "device": device,
            "camera_preset": preset, **what, "by_frames": table, "rows": rows}


def turn_table(reports: list[dict]) -> str:
    """One Markdown table: a row per map and number of frames."""
    def f(value, digits=2, scale=1.0):
        return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else \
            f"{value * scale:.{digits}f}"

    lines = ["| map | d [m] | camera | frames | poses | right first (1 m, 10 deg) | right in top-K "
             "| median x,y [m] | median yaw [deg] | AUC p_right | edges | ms per query |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in reports:
        what = f"rig {'/'.join(f'{v:g}' for v in r['rig_yaws_deg'])} deg" if r.get("rig_yaws_deg") else "turn"
        for row in r["by_frames"]:
            lines.append(f"| {r['map_id']} | {r['grid_m']:g} | {r['camera_preset'] or 'dataset'}, {what} | "
                         f"{row['frames']} | {row['poses']} | {f(row['right_first'], 0, 100)} % | "
                         f"{f(row['right_in_top'], 0, 100)} % | {f(row['median_xy_m'])} | "
                         f"{f(row['median_yaw_rad'], 1, 180 / math.pi)} | {f(row['auc_p_right'], 3)} | "
                         f"{f(row['median_edges'], 0)} | {f(row['ms_per_query'], 0)} |")
    return "\n".join(lines) + "\n"


def plot_turn_cdf(reports: list[dict], path: Path) -> Path:
    """The cumulative x-y error per number of frames, one panel per map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(reports), figsize=(6.5 * len(reports), 4.5), squeeze=False)
    for ax, r in zip(axes[0], reports):
        for row in r["by_frames"]:
            mine = [x for x in r["rows"] if x["frames"] == row["frames"]]
            errors = np.sort([x["xy_error_m"] for x in mine if "xy_error_m" in x])
            if len(errors):
                ax.step(np.maximum(errors, 1e-2), np.arange(1, len(errors) + 1) / len(mine), where="post",
                        label=f"{row['frames']} frame{'s' if row['frames'] > 1 else ''}: "
                              f"{100 * row['right_first']:.0f} % right first")
        ax.axvline(RIGHT_M, color="grey", linestyle=":", linewidth=1)
        ax.set_xscale("log")
        ax.set_xlabel("x-y error of the best place [m]")
        ax.set_ylabel("cumulative share of poses")
        ax.set_ylim(0, 1.02)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
        ax.set_title(f"{r['map_id']} ({r['camera_preset'] or 'dataset'})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(map_dirs: list[Path], *, out: Path, queries: int = 50, seed: int = 0, device: str = "cpu",
         turn: int | None = None, rig_yaws_deg: list[float] | None = None, dataset: Path | None = None,
         preset: str | None = None, clutter=None, config=None, score: str = "oriented") -> Path:
    """Writes ``turn-report.json``, ``turn-tables.md`` and ``turn-error-cdf.png`` to ``out``."""
    from fleet.config import load_config

    config = config or load_config()
    if queries < 1:
        raise ValueError(f"--queries must be at least 1, got {queries}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    common = {"device": device, "top_k": config.relocalize.top_k, "min_edge_fraction": config.query.min_edge_fraction,
              "score": score, "search_deg": config.relocalize.stitch_search_deg}
    reports = []
    for map_dir in map_dirs:
        db = open_map(map_dir)
        if dataset is not None:
            reports.append(evaluate_dataset_turns(db, dataset, **common))
        else:
            reports.append(evaluate_turns(db, queries=queries, seed=seed, turn=turn, rig_yaws_deg=rig_yaws_deg,
                                          preset=preset, clutter=clutter, turn_rad_s=config.relocalize.turn_rad_s,
                                          odometry_scale_std=config.sim.odometry_scale_std, **common))
    (out / "turn-report.json").write_text(json.dumps({"seed": seed, "maps": reports}, indent=2) + "\n")
    text = turn_table(reports)
    (out / "turn-tables.md").write_text(text)
    try:
        plot_turn_cdf(reports, out / "turn-error-cdf.png")
    except ImportError:  # the GPU image has no matplotlib: plot_turn_cdf on turn-report.json elsewhere
        log.warning("no plot: matplotlib is not installed")
    print(text)
    return out
