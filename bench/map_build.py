"""Map-build benchmark: templates per second on a Warp device, checked against the CPU.

    python bench/map_build.py                      # this machine's CPU
    python bench/map_build.py --device cuda:0      # a GPU (see ../shared/gpu/README.md)

Measures on the built-in floor (and any GLB given with --model):
  1. GPU output against the CPU reference on a few templates (identical pixels),
  2. rendering throughput (ray casting + edges + dilation + copy to the host) per batch size,
     with the time of each stage,
  3. the paper's 5,109-template database (Table III, d = 0.1 m) rendered in one go,
  4. optionally (--full-build) the whole `vgm map build` path with its disk writes.

Needs numpy, warp, trimesh, shapely and OpenCV (plus tqdm for --full-build): the GPU machine's
image has OpenCV; bring the rest as the bundle and wheels. Its Warp has no CPU compiler, so the
CPU reference comes along as a file (--write-reference here, --reference there). Prints a
table last; --json writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from _timing import timed  # noqa: E402
import warp as wp  # noqa: E402

from fleet import panorama, parallel  # noqa: E402
from fleet.config import load_config  # noqa: E402
from map_builder import PanoramaRenderer, build_occupancy, generate_floor, template_positions  # noqa: E402

PAPER_TEMPLATES = 5109  # Table III, d = 0.1 m


def floor_positions(model, count: int, seed: int = 0) -> np.ndarray:
    """``count`` template positions drawn from the model's drivable space (0.1 m lattice)."""
    key = id(model)
    if key not in _LATTICES:
        config = load_config()
        occupancy = build_occupancy(model, config.robot, config.occupancy)
        _LATTICES[key] = template_positions(occupancy, 0.1)
    lattice = _LATTICES[key]
    rng = np.random.default_rng(seed)
    return lattice[rng.choice(len(lattice), size=count, replace=count > len(lattice))]


_LATTICES: dict[int, np.ndarray] = {}


def stage_times(renderer: PanoramaRenderer, positions: np.ndarray, repeat: int) -> dict[str, float]:
    """Seconds per template of each kernel (one launch over the whole batch, one thread)."""
    caster = renderer.caster
    origins, rotations = renderer._views(positions)  # noqa: SLF001
    rays = renderer.local_rays
    cfg = renderer.config
    face, depth = caster.cast(origins, rotations, rays)
    edges = caster.edges(face, depth, origins, rotations, rays, config=cfg, wrap_columns=True)
    n = len(positions)
    return {
        "cast": timed(lambda: caster.cast(origins, rotations, rays), repeat) / n,
        "edges": timed(lambda: caster.edges(face, depth, origins, rotations, rays, config=cfg, wrap_columns=True),
                       repeat) / n,
        "dilate": timed(lambda: caster.dilate(edges, config=cfg, wrap_columns=True), repeat) / n,
        "to_host": timed(lambda: edges.numpy(), repeat) / n,
    }


def device_description(device: str) -> str:
    dev = wp.get_device(device)
    if dev.is_cuda:
        return f"{dev.name} ({device}, Warp {wp.config.version})"
    return f"CPU {platform.processor() or platform.machine()} x{os.cpu_count()} ({device}, Warp {wp.config.version})"


def print_table(device: str, rows: list) -> None:
    print()
    print(f"Map build on {device}")
    print("| model | run | templates/s | ms per template | pixels differing from CPU |")
    print("|---|---|---:|---:|---:|")
    for name, run, rate, ms, mismatch in rows:
        diff = "-" if mismatch is None else f"{mismatch * 100:.4f} %"
        print(f"| {name} | {run} | {rate:,.1f} | {ms:.3f} | {diff} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--model", type=Path, action="append", default=[], help="extra GLB model(s)")
    parser.add_argument("--batches", default=None, help="comma-separated batch sizes")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--paper-count", type=int, default=None, help=f"templates for the Table III run "
                        f"(default {PAPER_TEMPLATES} on a GPU, 64 on the CPU)")
    parser.add_argument("--full-build", action="store_true", help="also time `vgm map build` with disk writes")
    parser.add_argument("--full-build-grid", type=float, default=None)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--reference", type=Path, default=None, help="CPU templates to check a GPU against (.npz)")
    parser.add_argument("--write-reference", type=Path, default=None, help="write the CPU templates (.npz)")
    args = parser.parse_args()
    references = dict(np.load(args.reference)) if args.reference else {}

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    on_gpu = wp.get_device(args.device).is_cuda
    batches = [int(b) for b in args.batches.split(",")] if args.batches else ([64, 128, 256, 512] if on_gpu else [8, 16])
    config = load_config()
    cam = config.camera
    cylinder = panorama.Cylinder.from_camera(cam.width, cam.height, math.radians(cam.hfov_deg))
    bytes_per_template = cylinder.width * cylinder.height
    models = [("builtin floor (seed 0)", generate_floor(seed=0))]
    if args.model:
        from map_builder import load_mesh

        models += [(path.stem, load_mesh(path)) for path in args.model]

    print(f"device: {device_description(args.device)}")
    print(f"panorama {cylinder.height} x {cylinder.width} px = {bytes_per_template} bytes per template "
          f"(paper: 2,701 MB / 5,109 = {2701e6 / 5109:,.0f} bytes)")
    rows, results = [], {"device": device_description(args.device), "models": {}}
    for name, model in models:
        renderer = PanoramaRenderer(model, cylinder, camera_height_m=cam.mount_height_m, config=config.map,
                                    device=args.device)
        entry = {"triangles": int(len(model.faces))}
        # 1. Against the CPU reference: rendered here on the CPU, or brought as a file to a GPU
        #    machine, whose Warp has no CPU compiler.
        check_xy = floor_positions(model, 8, seed=1)
        mismatch = None
        key = f"{len(model.faces)}"
        if wp.is_cpu_available() and (on_gpu or args.write_reference):
            reference = PanoramaRenderer(model, cylinder, camera_height_m=cam.mount_height_m, config=config.map,
                                         device="cpu").templates(check_xy)
            references[key], references[key + "-xy"] = reference, check_xy
        elif key in references:
            reference, check_xy = references[key], references[key + "-xy"]
        else:
            reference = None
        if on_gpu and reference is None:
            print(f"{name}: no CPU reference here (pass --reference made with --write-reference on a CPU)")
        if on_gpu and reference is not None:
            mismatch = float(np.mean(renderer.templates(check_xy) != reference))
            entry["mismatch_vs_cpu"] = mismatch
            print(f"{name}: {mismatch * 100:.4f} % of template pixels differ from the CPU reference")
        # 2. Throughput per batch size.
        per_batch = {}
        for batch in batches:
            xy = floor_positions(model, batch, seed=2)
            seconds = timed(lambda: renderer.templates(xy), args.repeat)
            per_batch[batch] = batch / seconds
            rows.append((name, f"batch {batch}", batch / seconds, seconds / batch * 1e3, mismatch))
        entry["templates_per_s"] = per_batch
        renderer.caster.threads = 1
        stages = stage_times(renderer, floor_positions(model, min(batches), seed=3), args.repeat)
        renderer.caster.threads = parallel.usable_cpus() if not on_gpu else 1
        entry["stage_ms_per_template_one_thread"] = {k: v * 1e3 for k, v in stages.items()}
        # 3. The paper's database size in one go.
        count = args.paper_count or (PAPER_TEMPLATES if on_gpu else 64)
        xy = floor_positions(model, count, seed=4)
        batch = max(batches)
        wp.synchronize()
        start = time.perf_counter()
        for i in range(0, count, batch):
            renderer.templates(xy[i : i + batch])
        wp.synchronize()
        seconds = time.perf_counter() - start
        entry["paper_run"] = {"templates": count, "seconds": seconds, "templates_per_s": count / seconds}
        rows.append((name, f"{count} templates", count / seconds, seconds / count * 1e3, mismatch))
        results["models"][name] = entry
        print(f"{name}: stages per template on one thread/launch: "
              + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in stages.items()))

    if args.write_reference:
        np.savez_compressed(args.write_reference, **references)
    # The table first, so a failure in the full build below loses none of it.
    print_table(device_description(args.device), rows)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    if args.full_build:
        from map_builder import main as build

        grid = args.full_build_grid or (0.2 if on_gpu else 0.8)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            path = build(config.replace(map={"grid_m": grid}), out=Path(tmp) / "m", device=args.device, progress=False)
            total = time.perf_counter() - start
            meta = json.loads((path / "meta.json").read_text())
        count = meta["counts"]["templates"]
        results["full_build"] = {"grid_m": grid, "templates": count, "total_s": total,
                                 "render_s": meta["build"]["render_s"], "bytes": count * bytes_per_template}
        if args.json:
            args.json.write_text(json.dumps(results, indent=2))
        fb = results["full_build"]
        print(f"\nfull build ({fb['grid_m']} m grid): {fb['templates']} templates, {fb['bytes'] / 1e9:.2f} GB, "
              f"render {fb['render_s']:.2f} s ({fb['templates'] / fb['render_s']:,.0f} templates/s), "
              f"total {fb['total_s']:.2f} s with occupancy and disk writes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
