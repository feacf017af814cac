"""``vgm map build``: model -> occupancy -> template positions -> rendered templates -> database."""

from __future__ import annotations

import datetime as dt
import logging
import math
import platform
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp
from tqdm import tqdm

from fleet import __version__, mapdb, panorama
from fleet.config import Config

from ._floorgen import generate_floor
from ._loaders import IFC_SUFFIXES, load_model, read_ifc, save_model_glb
from ._model import BuildingModel, Element, ModelError
from ._occupancy import FloorPlan, build_floor_plan, missing_floor_patch, template_positions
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


def load_source(
    model_path: str | Path | None, *, storey: str | float | None, seed: int
) -> tuple[BuildingModel, tuple[tuple[str, float], ...] | None]:
    """The model to build from (a file, or the built-in generated floor) and, for IFC, every storey of its file."""
    if model_path is None:
        return generate_floor(seed=seed), None
    if Path(model_path).suffix.lower() in IFC_SUFFIXES:
        building = read_ifc(model_path)
        return building.storey_model(storey), building.storeys
    return load_model(model_path, storey=storey), None


def complete_model(model: BuildingModel, plan: FloorPlan) -> BuildingModel:
    """The model with a floor wherever the plan found the inside without one (see
    :func:`~map_builder._occupancy.missing_floor_patch`): what templates and simulated cameras see."""
    vertices, faces = missing_floor_patch(plan, model.floor_z)
    if len(faces) == 0:
        return model
    ifc = any(el.kind.startswith("Ifc") for el in model.elements)
    # The kind of a modelled floor, so that where the two meet no edge is drawn between them.
    element = Element(name="floor added by vgm (the model has none here)", kind="IfcSlab" if ifc else "floor")
    log.info("added a floor at z=%.2f m where the model has none: %.1f m² (%d triangles)",
             model.floor_z, plan.areas_m2["missing_floor"], len(faces))
    return model.with_element(element, vertices, faces)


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
    # One thread writes and hashes each batch while the next one renders (hashlib and numpy's
    # copies release the GIL): on a GPU the SHA-256 of 420 kB a template is as slow as its rendering.
    with (tqdm(total=len(positions), unit="tpl", desc="rendering", disable=not interactive, file=sys.stderr) as bar,
          ThreadPoolExecutor(max_workers=1, thread_name_prefix="map-writer") as writing):
        written = None
        for start in range(0, len(positions), batch_size):
            batch = positions[start : start + batch_size]
            templates = renderer.templates(batch)
            if written is not None:
                written.result()  # in order, and at most one batch waiting: the memory stays two batches
            written = writing.submit(writer.append, templates)
            bar.update(len(batch))
            done = (start + len(batch)) / len(positions)
            if progress and not interactive and done >= next_report:
                elapsed = time.perf_counter() - started
                log.info("rendered %d of %d templates (%.0f %%, %.1f templates/s)",
                         start + len(batch), len(positions), 100 * done, (start + len(batch)) / elapsed)
                next_report = math.floor(done * 10 + 1e-9) / 10 + 0.1
        if written is not None:
            written.result()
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
        model, storeys = load_source(model_path, storey=storey, seed=seed)
    log.info("model %s: %s (%.1f s)", model.source, model.summary(), timer.elapsed / 1000)
    return build_map(config, model, out=out, device=device, seed=seed, start_xy=start_xy, force=force,
                     progress=progress, storeys=storeys, started=started)


@dataclass(frozen=True)
class StoreyBuilds:
    """What ``vgm map build --storey all`` did: the maps it built and the storeys it skipped, with why."""

    built: list[tuple[str, Path]]
    skipped: list[tuple[str, str]]


def build_all_storeys(
    config: Config,
    *,
    model_path: str | Path,
    out: str | Path | None = None,
    device: str = "cpu",
    force: bool = False,
    progress: bool = True,
) -> StoreyBuilds:
    """One map per storey of an IFC model that has rooms, as ``<out>/<model>-<storey>-g<grid>/``.

    The file's geometry is read once. A storey is skipped, and the reason kept, when it has no
    rooms (no ``IfcSpace`` while the model states rooms on other storeys: a foundation, a roof),
    or when no map can be made of it (:class:`ModelError`: nothing inside, everything blocked).

    Args:
        out: the folder the maps go in (default ``maps/``).

    Raises:
        ModelError: not an IFC file, unreadable, or not one storey could be mapped.
    """
    if Path(model_path).suffix.lower() not in IFC_SUFFIXES:
        raise ModelError(f"--storey all needs an IFC model with storeys; {model_path} is a mesh (one storey)")
    building = read_ifc(model_path)
    root = Path(out) if out else DEFAULT_MAPS_ROOT
    with_rooms = {z for name, z in building.storeys if building.storey_spaces(z)}
    built, skipped = [], []
    for name, z in building.storeys:
        label = f"{name!r} at {z:.2f} m"
        if with_rooms and z not in with_rooms:
            skipped.append((name, "no rooms: the model states rooms (IfcSpace) on other storeys, none here"))
            log.info("storey %s skipped: %s", label, skipped[-1][1])
            continue
        started = time.perf_counter()
        try:
            model = building.storey_model(name)
            target = root / default_map_id(model, config.map.grid_m)
            path = build_map(config, model, out=target, device=device, force=force, progress=progress,
                             storeys=building.storeys, started=started)
        except ModelError as error:
            skipped.append((name, str(error)))
            log.info("storey %s skipped: %s", label, error)
            continue
        built.append((name, path))
    if not built:
        reasons = "; ".join(f"{name!r}: {why}" for name, why in skipped)
        raise ModelError(f"no storey of {model_path} could be mapped: {reasons}")
    return StoreyBuilds(built=built, skipped=skipped)


def build_map(
    config: Config,
    model: BuildingModel,
    *,
    out: str | Path | None = None,
    device: str = "cpu",
    seed: int = 0,
    start_xy: tuple[float, float] | None = None,
    force: bool = False,
    progress: bool = True,
    storeys: tuple[tuple[str, float], ...] | None = None,
    started: float | None = None,
) -> Path:
    """Builds the template database of a loaded model (see :func:`main`); returns its folder.

    Args:
        storeys: (name, elevation) of every storey of the model's file, for the map's record.
        started: ``time.perf_counter()`` when loading began, so the build time counts it.
    """
    started = time.perf_counter() if started is None else started
    grid_m = config.map.grid_m
    target = Path(out) if out else DEFAULT_MAPS_ROOT / default_map_id(model, grid_m, seed)

    plan = build_floor_plan(model, config.robot, config.occupancy, start_xy=start_xy)
    occupancy = plan.occupancy
    positions = template_positions(occupancy, grid_m)
    if len(positions) == 0:
        raise ModelError(
            f"no template positions at grid {grid_m} m: the drivable area ({occupancy.drivable_area_m2:.2f} m²) "
            "holds no lattice point; try a finer --grid"
        )
    scene = complete_model(model, plan)  # what a camera sees: model.glb, for simulated cameras too
    rendered = scene.without_kinds(config.map.exclude_kinds)
    if config.map.exclude_kinds:
        log.info("templates leave out %s: %d of %d elements", ", ".join(config.map.exclude_kinds),
                 len(scene.elements) - len(rendered.elements), len(scene.elements))
    cylinder = cylinder_of(config)
    log.info(
        "%d templates at %.2f m over %.1f m2, each %d x %d px (%.1f MB in all)",
        len(positions), grid_m, occupancy.drivable_area_m2, cylinder.height, cylinder.width,
        len(positions) * cylinder.height * cylinder.width / 1e6,
    )
    renderer = PanoramaRenderer(
        rendered, cylinder, camera_height_m=config.camera.mount_height_m, config=config.map, device=device
    )
    batch = config.map.batch_size_cpu if renderer.caster.device.is_cpu else config.map.batch_size_gpu
    with mapdb.MapWriter(target, cylinder, len(positions), force=force) as writer:
        render_s = render_templates(renderer, positions, writer, batch_size=batch, progress=progress)
        save_model_glb(scene, writer.path_for(mapdb.MODEL_FILE))
        meta = {
            "map_id": target.name,
            "model": {
                "source": model.source,
                "sha256": model.source_sha256,
                "storey": model.storey,
                "storeys": [{"name": name, "elevation_m": round(z, 4)} for name, z in storeys or ()],
                "floor_z_m": model.floor_z,
                "triangles": int(len(model.faces)),
                "elements": int(len(model.elements)),
            },
            "floor_plan": plan.summary(),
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
                "exclude_kinds": list(config.map.exclude_kinds),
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
        "built %s: %d templates in %.1f s (%.1f templates/s on %s); %s",
        path, len(positions), render_s, len(positions) / max(render_s, 1e-9), renderer.device, plan.describe(),
    )
    return path
