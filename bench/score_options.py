"""Which similarity puts the right place first? Score options side by side on the same frames (issue 14).

    python bench/score_options.py --map maps/floor-g0.8 --map maps/duplex-level-1-g0.2 --preset realistic --preset busy

For each map and camera preset: random drivable poses (seed), frames rendered from the map's model,
the robot's edge path (Canny 50/110, the 2.5 % rule), and every template scored at every yaw shift
by each option below, exhaustively (an FFT along the columns of each row; float32, so ties within
1e-4 may order differently from the integer kernels). An answer is right when its template lies
within max(0.5 m, the grid) of the truth and its yaw within 5 degrees.

Options:
  paper       S / (255 n): the mean template value under the query's edges (Eq. 17).
  chance      (S - E) / (255 n - E), E = sum over rows of the query's edges in that row times the
              template's mean value on the row: 0 for edges at random places, 1 for a perfect match.
  oriented    each query edge scored in its orientation's channel: near-vertical edges (image gradient
              |gx| > 2 |gy|) against the template's near-vertical edges, the rest against the rest
              (template orientation from the structure tensor of its dilated edges): the matcher's
              own split (robot_agent.edge_pixels, matcher_worker orientation_channels).
  oriented+chance  both.
  rowweight   paper with each row weighted by how rarely templates have edges there (log 1 / p_row):
              the floor and ceiling junction bands every template shares count less.
  vertical    only the near-vertical query edges, against the templates' near-vertical channel: floor
              tiles, ceiling grids and lights project to slanted lines, wall corners and door frames
              stay upright on a level camera.

Prints the device and a table last: per option the share of passing frames with the right answer
first, within the top 10, and the median x-y error; writes `report.json` to --out.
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
from fleet.panorama import column2yaw, wrap_angle  # noqa: E402
from fleet.query import VERTICAL  # noqa: E402
from matcher_worker import orientation_channels  # noqa: E402
from robot_agent import TooFewEdges, edge_pixels, pixels2query  # noqa: E402
from sim_fleet import map_camera, sample_poses  # noqa: E402

OPTIONS = ("paper", "chance", "oriented", "oriented+chance", "rowweight", "vertical")
YAW_TOLERANCE_RAD = math.radians(5.0)


def template_channels(templates: np.ndarray, chunk: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W) dilated templates -> their near-vertical and other-orientation parts, each (N, H, W)
    uint8: the matcher's own split (:func:`matcher_worker.orientation_channels`), chunk by chunk."""
    vertical = np.zeros_like(templates)
    other = np.zeros_like(templates)
    for first in range(0, len(templates), chunk):
        part = np.asarray(templates[first : first + chunk])
        split = orientation_channels(part).reshape(*part.shape, 2)
        vertical[first : first + len(part)], other[first : first + len(part)] = split[..., 0], split[..., 1]
    return vertical, other


def oriented_query(frame: np.ndarray, camera, cylinder, *, min_edge_fraction: float = 0.025):
    """The robot's edge query split by orientation (:func:`robot_agent.edge_pixels`): (all, near-vertical, other)."""
    pixels, orientation, fraction = edge_pixels(frame, (camera.width, camera.height), canny_low=50.0, canny_high=110.0)
    if fraction < min_edge_fraction:
        raise TooFewEdges(fraction, min_edge_fraction)
    upright = orientation == VERTICAL
    make = lambda keep: pixels2query(pixels[keep], camera, cylinder, edge_fraction=fraction)  # noqa: E731
    return make(np.ones(len(pixels), bool)), make(upright), make(~upright)


class Spectra:
    """Row spectra of templates for exhaustive correlation: ``S[t, k] = sum_i sum_o q_i(o) T[t, i, k + o]``.

    On numpy, or on a GPU through PyTorch when ``torch_device`` names one (the GPU machine's
    image has PyTorch; a 0.4 m map's spectra, 5 GB a channel, fit there).
    """

    def __init__(self, templates: np.ndarray, chunk: int = 128, torch_device: str | None = None):
        n, self.height, self.width = templates.shape
        self.torch = None
        if torch_device:
            import torch

            self.torch, self.device = torch, torch_device
            # (frequency, template, row): one batched matrix-vector product per frequency sums the rows.
            self.f = torch.empty((self.width // 2 + 1, n, self.height), dtype=torch.complex64, device=torch_device)
            for first in range(0, n, chunk):
                block = torch.as_tensor(np.asarray(templates[first : first + chunk], np.float32), device=torch_device)
                self.f[:, first : first + len(block)] = torch.fft.rfft(block, dim=2).permute(2, 0, 1)
            return
        self.f = np.empty((self.width // 2 + 1, n, self.height), np.complex64)
        for first in range(0, n, chunk):
            spectrum = np.fft.rfft(np.asarray(templates[first : first + chunk], np.float32), axis=2)
            self.f[:, first : first + len(spectrum)] = spectrum.transpose(2, 0, 1)

    def scores(self, query, row_weights: np.ndarray | None = None) -> np.ndarray:
        """(N, W) float64 raw sums of one query (weighted per row) at every centre column."""
        indicator = np.zeros((self.height, self.width), np.float32)
        np.add.at(indicator, (query.rows.astype(np.int64), query.offsets.astype(np.int64) % self.width), 1.0)
        if row_weights is not None:
            indicator *= row_weights[:, None]
        if self.torch is not None:
            torch = self.torch
            q = torch.conj(torch.fft.rfft(torch.as_tensor(indicator, device=self.device), dim=1))
            summed = torch.matmul(self.f, q.T.unsqueeze(2))[..., 0]  # (F, N)
            return torch.fft.irfft(summed.T, n=self.width, dim=1).double().cpu().numpy()
        q = np.conj(np.fft.rfft(indicator, axis=1)).astype(np.complex64)
        summed = np.matmul(self.f, q.T[:, :, None])[..., 0]  # (F, N)
        return np.fft.irfft(summed.T, n=self.width, axis=1)


def row_means(templates: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(N, H) float64 mean of each template row."""
    return np.concatenate([np.asarray(templates[i : i + chunk], np.float64).mean(axis=2)
                           for i in range(0, len(templates), chunk)])


def evaluate(db, frames, poses, camera, *, options=OPTIONS, torch_device=None) -> dict[str, list[dict]]:
    """Per option and frame: the rank of the first right template, and the best answer's error."""
    templates = db.templates
    started = time.perf_counter()
    full = Spectra(templates, torch_device=torch_device)
    vertical, other = template_channels(templates)
    channels = (Spectra(vertical, torch_device=torch_device), Spectra(other, torch_device=torch_device))
    row_mean, row_mean_v, row_mean_o = (row_means(a) for a in (templates, vertical, other))  # (N, H) each
    # How often a template has an edge's halo in each row: rows every template shares weigh little.
    presence = (np.asarray(templates[:: max(1, len(templates) // 200)]) > 0).mean(axis=(0, 2))
    row_weights = np.log(1.0 / np.clip(presence, 1e-3, 0.999)).astype(np.float32)
    print(f"  {db.map_id}: spectra of {len(templates)} templates in {time.perf_counter() - started:.0f} s", flush=True)
    grid = db.grid_m
    right_radius = max(0.5, grid)
    out = {name: [] for name in options}
    for frame, pose in zip(frames, poses):
        try:
            whole, upright, rest = oriented_query(frame, camera, db.cylinder)
        except TooFewEdges:
            continue
        n = whole.size
        raw = full.scores(whole)
        counts = np.bincount(whole.rows.astype(np.int64), minlength=db.cylinder.height).astype(np.float64)
        expected = row_mean @ counts  # (N,) E per template: the whole-row chance level
        oriented = channels[0].scores(upright) + channels[1].scores(rest)
        o_counts_v = np.bincount(upright.rows.astype(np.int64), minlength=db.cylinder.height).astype(np.float64)
        o_counts_o = np.bincount(rest.rows.astype(np.int64), minlength=db.cylinder.height).astype(np.float64)
        o_expected = row_mean_v @ o_counts_v + row_mean_o @ o_counts_o
        surfaces = {
            "paper": raw / (255.0 * n),
            "chance": (raw - expected[:, None]) / (255.0 * n - expected[:, None]),
            "oriented": oriented / (255.0 * n),
            "oriented+chance": (oriented - o_expected[:, None]) / (255.0 * n - o_expected[:, None]),
            "rowweight": full.scores(whole, row_weights) / (255.0 * float(row_weights[whole.rows].sum())),
            "vertical": channels[0].scores(upright) / (255.0 * max(upright.size, 1)),
        }
        distance = np.hypot(*(db.positions - pose[:2]).T)
        for name in options:
            s = surfaces[name]
            best_col = s.argmax(axis=1)
            best = s[np.arange(len(s)), best_col]
            yaw = column2yaw(best_col, db.cylinder.width) - whole.yaw_offset_rad
            yaw_error = np.abs(wrap_angle(yaw - pose[2]))
            right = (distance <= right_radius) & (yaw_error <= YAW_TOLERANCE_RAD)
            order = np.argsort(-best)
            ranks = np.flatnonzero(right[order])
            out[name].append({"rank": int(ranks[0]) if len(ranks) else None,
                              "xy_error_m": float(distance[order[0]]), "score": float(best[order[0]])})
    return out


def summarise(rows: list[dict]) -> dict:
    first = np.mean([r["rank"] == 0 for r in rows]) if rows else float("nan")
    top10 = np.mean([r["rank"] is not None and r["rank"] < 10 for r in rows]) if rows else float("nan")
    return {"frames": len(rows), "first": float(first), "top10": float(top10),
            "median_xy_m": float(np.median([r["xy_error_m"] for r in rows])) if rows else float("nan")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, action="append", required=True, help="map folder (repeatable)")
    parser.add_argument("--preset", action="append", default=None, help="camera preset (repeatable; default realistic)")
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("out/score-options"))
    parser.add_argument("--option", action="append", choices=OPTIONS, default=None, help="options (default all)")
    parser.add_argument("--device", default="cpu", help="Warp device for the frames (default cpu)")
    parser.add_argument("--torch", default=None, metavar="DEVICE",
                        help="correlate with PyTorch on this device (e.g. cuda:0) instead of numpy")
    args = parser.parse_args()
    presets = args.preset or ["realistic"]
    report = {"device": f"frames on {args.device}, correlation " + (f"torch on {args.torch}" if args.torch else
                                                                     "numpy on the CPU"),
              "host": platform.node(), "queries": args.queries, "seed": args.seed, "results": []}
    for path in args.map:
        db = open_map(path)
        poses = sample_poses(db.occupancy, args.queries, np.random.default_rng(args.seed))
        for preset in presets:
            camera, sim = map_camera(db, options=preset, device=args.device)
            frames = sim.render(poses, seed=args.seed)
            results = evaluate(db, frames, poses, camera, options=tuple(args.option or OPTIONS), torch_device=args.torch)
            for name, rows in results.items():
                report["results"].append({"map": db.map_id, "preset": preset, "option": name, **summarise(rows),
                                          "rows": rows})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"device: {report['device']} ({report['host']}); {args.queries} poses per map (seed {args.seed}); "
          "right = within max(0.5 m, grid) and 5 degrees")
    print()
    print("| map | preset | option | passing frames | right first | right in top 10 | median x-y of the best [m] |")
    print("|---|---|---|---:|---:|---:|---:|")
    for r in report["results"]:
        print(f"| {r['map']} | {r['preset']} | {r['option']} | {r['frames']} | {100 * r['first']:.0f} % | "
              f"{100 * r['top10']:.0f} % | {r['median_xy_m']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
