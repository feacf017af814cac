"""``vgm map build``: model -> occupancy -> template positions -> rendered templates -> database."""

from __future__ import annotations

import datetime as dt
import logging
import math
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp
from tqdm import tqdm

from fleet import __version__, mapdb, panorama
from fleet.config import Config

from ._floorgen import generate_floor
from ._loaders import load_model, save_model_glb
from ._model import BuildingModel
from ._occupancy import build_occupancy, template_positions
from ._render import PanoramaRenderer

log = logging.getLogger(__name__)

DEFAULT_MAPS_ROOT = Path("maps")


def cylinder_of(config: Config) -> panorama.Cylinder:
    """The panorama cylinder that the configured reference camera defines."""
    cam = config.camera
    return panorama.Cylinder.from_camera(cam.width, cam.height, math.radians(cam.hfov_deg))


def default_map_id(model: BuildingModel, grid_m: float, seed: int | None = None) -> str:
    """A readable id: ``<model>-<storey>-g<grid>``, e.g. ``duplex-level-1-g0.2``."""
    if model.source.startswith("builtin:"):
        stem = f"builtin-floor-s{seed or 0}"
    else:
        stem = Path(model.source).stem
        if model.storey:
            stem += "-" + model.storey
    slug = re.sub(r"[^a-z0-9]+", "-", stem.lower()).strip("-")
    return f"{slug}-g{grid_m:g}"


def load_source(model_path: str | Path | None, *, storey: str | float | None, seed: int) -> BuildingModel:
    """The model to build from: a file, or the built-in generated floor."""
    if model_path is None:
        return generate_floor(seed=seed)
    return load_model(model_path, storey=storey)


def render_templates(
    renderer: PanoramaRenderer,
    positions: np.ndarray,
    writer: mapdb.MapWriter,
    *,
    batch_size: int,
    progress: bool = True,
) -> float:
    """Renders every position's template into ``writer``; returns rendering seconds.

    Progress is a bar on a terminal, and a log line every 10 % otherwise (CI logs, pipes).
    """
    started = time.perf_counter()
    interactive = progress and sys.stderr.isatty()
    next_report = 0.1
    with tqdm(total=len(positions), unit="tpl", desc="rendering", disable=not interactive, file=sys.stderr) as bar:
        for start in range(0, len(positions), batch_size):
            batch = positions[start : start + batch_size]
            writer.append(renderer.templates(batch))
            bar.update(len(batch))
            done = (start + len(batch)) / len(positions)
            if progress and not interactive and done >= next_report:
                elapsed = time.perf_counter() - started
                log.info("rendered %d of %d templates (%.0f %%, %.1f templates/s)",
                         start + len(batch), len(positions), 100 * done, (start + len(batch)) / elapsed)
                next_report = math.floor(done * 10 + 1e-9) / 10 + 0.1
    return time.perf_counter() - started


def main(
    config: Config,
    *,
    model_path: str | Path | None = None,
    storey: str | float | None = None,
    out: str | Path | None = None,
    device: str = "cpu",
    seed: int = 0,
    start_xy: tuple[float, float] | None = None,
    force: bool = False,
    progress: bool = True,
) -> Path:
    """Builds a template database and returns its folder.

    Args:
        config: presets; ``config.map.grid_m`` is the template spacing.
        model_path: IFC or mesh file; ``None`` builds the built-in generated floor.
        storey: IFC storey name or elevation (metres).
        out: the map folder; default ``maps/<map_id>``.
        device: Warp device for rendering, ``cpu`` or ``cuda:N``.
        seed: seed of the built-in floor.
        start_xy: a point of the free region to map (default: the largest region).
        force: replace an existing map at ``out``.
    """
    started = time.perf_counter()
    with wp.ScopedTimer("load model", print=False) as timer:
        model = load_source(model_path, storey=storey, seed=seed)
    log.info("model %s: %s (%.1f s)", model.source, model.summary(), timer.elapsed / 1000)
    grid_m = config.map.grid_m
    target = Path(out) if out else DEFAULT_MAPS_ROOT / default_map_id(model, grid_m, seed)

    occupancy = build_occupancy(model, config.robot, config.occupancy, start_xy=start_xy)
    positions = template_positions(occupancy, grid_m)
    if len(positions) == 0:
        raise ValueError(f"no template positions at grid {grid_m} m: the drivable area is too small")
    cylinder = cylinder_of(config)
    log.info(
        "%d templates at %.2f m over %.1f m2, each %d x %d px (%.1f MB in all)",
        len(positions), grid_m, occupancy.drivable_area_m2, cylinder.height, cylinder.width,
        len(positions) * cylinder.height * cylinder.width / 1e6,
    )
    renderer = PanoramaRenderer(
        model, cylinder, camera_height_m=config.camera.mount_height_m, config=config.map, device=device
    )
    batch = config.map.batch_size_cpu if renderer.caster.device.is_cpu else config.map.batch_size_gpu
    with mapdb.MapWriter(target, cylinder, len(positions), force=force) as writer:
        render_s = render_templates(renderer, positions, writer, batch_size=batch, progress=progress)
        save_model_glb(model, writer.path_for(mapdb.MODEL_FILE))
        meta = {
            "map_id": target.name,
            "model": {
                "source": model.source,
                "sha256": model.source_sha256,
                "storey": model.storey,
                "floor_z_m": model.floor_z,
                "triangles": int(len(model.faces)),
                "elements": int(len(model.elements)),
            },
            "camera": {
                "width": config.camera.width,
                "height": config.camera.height,
                "hfov_deg": config.camera.hfov_deg,
                "mount_height_m": config.camera.mount_height_m,
            },
            "grid_m": grid_m,
            "start_xy": list(start_xy) if start_xy is not None else None,
            "robot": {"radius_m": config.robot.radius_m, "height_m": config.robot.height_m},
            "render": {
                "dilation_px": config.map.dilation_px,
                "dilation_floor": config.map.dilation_floor,
                "edge_normal_angle_deg": config.map.edge_normal_angle_deg,
                "edge_plane_gap_m": config.map.edge_plane_gap_m,
                "max_range_m": config.map.max_range_m,
            },
            "build": {
                "created_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                "device": renderer.device,
                "device_name": renderer.caster.device.name,
                "host": platform.node(),
                "render_s": round(render_s, 3),
                "total_s": round(time.perf_counter() - started, 3),
                "templates_per_s": round(len(positions) / render_s, 2) if render_s > 0 else None,
                "software": {"vgm": __version__, "warp": wp.config.version, "numpy": np.__version__},
            },
        }
        path = writer.commit(meta, positions, occupancy)
    log.info(
        "built %s: %d templates in %.1f s (%.1f templates/s on %s)",
        path, len(positions), render_s, len(positions) / max(render_s, 1e-9), renderer.device,
    )
    return path
