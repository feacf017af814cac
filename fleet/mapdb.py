"""The map database on disk: one folder per map, written atomically, checked on load.

Layout of ``maps/<map_id>/`` (format version :data:`FORMAT_VERSION`)::

    meta.json       everything below described: version, model hash and storeys, camera,
                    cylinder, grid, counts, build time and device, file sizes, and
                    ``floor_plan``: where "inside" came from, its areas, and every
                    IfcSpace of the storey with its verdict and outline (optional:
                    maps built before it was recorded have none)
    templates.npy   (N, H, W) uint8 gradient-dilated edge panoramas, memory-mappable
    positions.npy   (N, 2) float64 template positions (x, y) in metres
    occupancy.npy   (rows, cols) uint8 occupancy codes (:class:`Occupancy`)
    model.glb       the rendered triangles, one node per building element

Template ``i`` is the panorama seen at ``positions[i]`` by a level camera at
the map's camera height with yaw 0 (column 0 looks along +x). A folder is
only ever complete: :class:`MapWriter` fills a hidden temporary folder beside
the target and renames it into place, so an interrupted build leaves nothing
that :func:`open_map` accepts.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from fleet._checked import WireError, json_list, json_object, parse_header, string
from fleet.config import MAX_TEMPLATE_BYTES, RANGES, Range
from fleet.panorama import Cylinder, panorama_radius
from fleet.wire import MAX_COORDINATE_M, is_valid_name

FORMAT_VERSION = 1
META_FILE = "meta.json"
TEMPLATES_FILE = "templates.npy"
POSITIONS_FILE = "positions.npy"
OCCUPANCY_FILE = "occupancy.npy"
MODEL_FILE = "model.glb"

# What open_map accepts of a meta.json. The largest real one is 9 KB (the duplex's storey and its
# IfcSpace outlines); a storey of 10,000 spaces would be about 10 MB.
MAX_META_BYTES = 16 << 20
MAX_META_DEPTH = 16  # the deepest field nests 7: floor_plan, its spaces, one, its outline, a ring, a point
MAX_TEMPLATES = 1 << 24  # a 0.1 m grid over 160,000 m² of floor
MAX_GRID_SIDE = 1 << 16  # occupancy cells along a side: 3.3 km at 5 cm
MAX_FILES = 64  # files a map lists (it writes five)


class MapFormatError(ValueError):
    """A map folder that is missing, incomplete, truncated or of another format."""


@dataclass(frozen=True)
class Occupancy:
    """A floor grid: ``codes[row, col]`` covers ``x in [x0 + col*res, x0 + (col+1)*res)``, same for y."""

    OUTSIDE = 0  # not inside the building (no floor, or nothing overhead)
    OBSTACLE = 1  # geometry between the floor and the robot's height, or a gap too narrow for the robot
    UNREACHABLE = 2  # free floor the robot cannot reach from the drivable region
    CLEARANCE = 3  # reachable by the robot's body, too near obstacles for its centre
    DRIVABLE = 4  # the robot's centre can be here

    codes: np.ndarray
    origin_xy: tuple[float, float]
    resolution_m: float

    def world2cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world x, y -> (N, 2) int (row, col); may lie outside the grid."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin_xy[0]) / self.resolution_m)
        row = np.floor((xy[:, 1] - self.origin_xy[1]) / self.resolution_m)
        return np.stack([row, col], axis=1).astype(np.int64)

    def cell2world(self, cells: np.ndarray) -> np.ndarray:
        """(N, 2) (row, col) -> (N, 2) world x, y of the cell centres."""
        cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        x = self.origin_xy[0] + (cells[:, 1] + 0.5) * self.resolution_m
        y = self.origin_xy[1] + (cells[:, 0] + 0.5) * self.resolution_m
        return np.stack([x, y], axis=1)

    @cached_property
    def clearance_m(self) -> np.ndarray:
        """(R, C) float32: metres from each cell to the nearest cell that is not drivable (0 on those),
        computed once per grid (the codes are not changed in place)."""
        import cv2

        free = (self.codes == self.DRIVABLE).astype(np.uint8)
        return cv2.distanceTransform(free, cv2.DIST_L2, 5) * np.float32(self.resolution_m)

    def sample(self, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``grid`` (a float32 image shaped like ``codes``) at world points ``x``, ``y`` (both (M, K)),
        the value of the cell each point falls in, 0 beyond the grid; (M, K) float32.

        One OpenCV call, for the many points a planner checks: remap's nearest neighbour rounds, so
        a coordinate half a cell lower gives :meth:`world2cell`'s floor.
        """
        import cv2

        col = ((np.asarray(x) - self.origin_xy[0]) / self.resolution_m - 0.5).astype(np.float32)
        row = ((np.asarray(y) - self.origin_xy[1]) / self.resolution_m - 0.5).astype(np.float32)
        return cv2.remap(grid, col, row, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def code_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) the code at world points; OUTSIDE beyond the grid."""
        cells = self.world2cell(xy)
        rows, cols = self.codes.shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < rows) & (cells[:, 1] >= 0) & (cells[:, 1] < cols)
        out = np.full(len(cells), self.OUTSIDE, np.uint8)
        out[inside] = self.codes[cells[inside, 0], cells[inside, 1]]
        return out

    def drivable_at(self, xy: np.ndarray) -> np.ndarray:
        return self.code_at(xy) == self.DRIVABLE

    @property
    def drivable_area_m2(self) -> float:
        return float((self.codes == self.DRIVABLE).sum()) * self.resolution_m**2

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid, for plotting."""
        rows, cols = self.codes.shape
        x0, y0 = self.origin_xy
        return (x0, x0 + cols * self.resolution_m, y0, y0 + rows * self.resolution_m)


@dataclass
class MapDatabase:
    """An opened map. ``templates`` is memory-mapped unless opened with ``mmap=False``."""

    path: Path
    meta: dict[str, Any]
    positions: np.ndarray
    templates: np.ndarray
    occupancy: Occupancy

    @property
    def map_id(self) -> str:
        return self.meta["map_id"]

    @property
    def cylinder(self) -> Cylinder:
        return Cylinder(**self.meta["cylinder"])

    @property
    def grid_m(self) -> float:
        return float(self.meta["grid_m"])

    @property
    def template_count(self) -> int:
        return int(self.positions.shape[0])

    def disk_state(self) -> tuple[tuple[str, int, int], ...]:
        """``(file, size, mtime_ns)`` of ``meta.json`` and every file it lists: what changes when the
        folder is rebuilt or edited under a process that holds the map."""
        names = [META_FILE, *sorted(self.meta.get("files", {}))]
        state = []
        for name in names:
            try:
                st = (self.path / name).stat()
                state.append((name, st.st_size, st.st_mtime_ns))
            except OSError:
                state.append((name, -1, -1))
        return tuple(state)

    def shard(self, box: tuple[float, float, float, float], *, margin_m: float | None = None) -> "MapDatabase":
        """The part of this map whose templates lie in ``box`` = (x0, y0, x1, y1), widened by
        ``margin_m`` (default one grid step, so refinement has its neighbours at the edge).

        The shard keeps the map id; ``meta["shard"]`` records the box. Its templates are copied
        into memory.

        Raises:
            ValueError: the box is malformed or holds no template.
        """
        x0, y0, x1, y1 = (float(v) for v in box)
        if not all(np.isfinite([x0, y0, x1, y1])) or x1 < x0 or y1 < y0:
            raise ValueError(f"shard box must be finite x0,y0,x1,y1 with x0 <= x1 and y0 <= y1, got {box}")
        m = self.grid_m if margin_m is None else margin_m
        xy = self.positions
        inside = (xy[:, 0] >= x0 - m) & (xy[:, 0] <= x1 + m) & (xy[:, 1] >= y0 - m) & (xy[:, 1] <= y1 + m)
        if not inside.any():
            raise ValueError(f"shard box {box} holds no template of map {self.map_id}")
        index = np.flatnonzero(inside)
        meta = {**self.meta, "shard": [x0, y0, x1, y1]}
        return MapDatabase(self.path, meta, xy[index], np.ascontiguousarray(self.templates[index]), self.occupancy)

    def summary(self) -> dict[str, Any]:
        """The facts ``vgm map info`` prints."""
        cyl = self.cylinder
        return {
            "map_id": self.map_id,
            "path": str(self.path),
            "format_version": self.meta["format_version"],
            "templates": self.template_count,
            "grid_m": self.grid_m,
            "panorama_width": cyl.width,
            "panorama_height": cyl.height,
            "cylinder_radius_px": cyl.radius,
            "bytes": int(self.templates.nbytes),
            "bytes_per_template": int(cyl.width * cyl.height),
            "bytes_on_disk": sum(f["bytes"] for f in self.meta["files"].values()),
            "free_area_m2": round(self.occupancy.drivable_area_m2, 3),
            "camera": self.meta["camera"],
            "model": self.meta["model"],
            "floor_plan": self.meta.get("floor_plan"),  # maps built before it was recorded have none
            "render": self.meta.get("render", {}),
            "build": self.meta["build"],
        }


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _npy_payload_bytes(path: Path) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, dtype and header length of an .npy file, read from its header alone."""
    with open(path, "rb") as stream:
        try:
            version = np.lib.format.read_magic(stream)
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            shape, fortran, dtype = read_header(stream)
        except (ValueError, OSError, SyntaxError) as error:
            raise MapFormatError(f"{path.name}: not a valid .npy file ({error})") from None
        if fortran:
            raise MapFormatError(f"{path.name}: Fortran-ordered arrays are not supported")
        return tuple(shape), dtype, stream.tell()


def _check_array(path: Path, expected_shape: tuple[int, ...], dtype: np.dtype, meta_bytes: int) -> None:
    if not path.is_file():
        raise MapFormatError(f"map {path.parent} is missing {path.name}")
    shape, found_dtype, header = _npy_payload_bytes(path)
    if shape != tuple(expected_shape) or found_dtype != dtype:
        raise MapFormatError(
            f"{path}: holds {found_dtype}{list(shape)}, meta.json says {np.dtype(dtype)}{list(expected_shape)}"
        )
    size = path.stat().st_size
    expected = header + math.prod(expected_shape) * np.dtype(dtype).itemsize
    if size != expected or size != meta_bytes:
        raise MapFormatError(f"{path}: {size} bytes, expected {expected} (truncated or overwritten?)")


def _read_meta(meta_path: Path) -> dict[str, Any]:
    """``meta.json``, every field :func:`open_map` and the map's users read checked for type and range.

    Raises:
        MapFormatError: the file is over :data:`MAX_META_BYTES`, not JSON (or nested deeper than
            :data:`MAX_META_DEPTH`, or holding NaN), of another format version, or a field is
            missing or outside its range; the message names the field.
    """
    try:
        with open(meta_path, "rb") as stream:
            text = stream.read(MAX_META_BYTES + 1)
    except OSError as error:
        raise MapFormatError(f"{meta_path}: unreadable ({error})") from None
    if len(text) > MAX_META_BYTES:
        raise MapFormatError(f"{meta_path}: over {MAX_META_BYTES} bytes, no map's meta.json")
    try:
        meta = parse_header(text, max_depth=MAX_META_DEPTH)
    except WireError as error:
        raise MapFormatError(f"{meta_path}: unreadable ({str(error).replace('header', 'meta.json')})") from None
    found = meta.get("format_version")
    if isinstance(found, bool) or found != FORMAT_VERSION:
        raise MapFormatError(f"{meta_path.parent}: map format version {found!r}, this software reads {FORMAT_VERSION}")
    try:
        _check_meta(meta)
    except WireError as error:
        raise MapFormatError(f"{meta_path}: {error}") from None
    return meta


def _check_meta(meta: dict[str, Any]) -> None:
    """Raises WireError (the field named, dotted) for the first field of ``meta`` out of its type or range."""
    map_id = string(meta, "map_id", max_chars=64)
    if not is_plain_name(map_id):
        raise WireError(f"field 'map_id' must be 1-64 of A-Z a-z 0-9 _ . - and not dots alone, got {map_id!r}")
    _ranged(meta, "grid_m", RANGES["map.grid_m"])
    _ranged(json_object(meta, "counts"), "templates", Range(1, MAX_TEMPLATES), where="counts", whole=True)
    cylinder = json_object(meta, "cylinder")
    for name in ("width", "height"):
        _ranged(cylinder, name, Range(1, MAX_TEMPLATE_BYTES), where="cylinder", whole=True)
    for name in ("reference_radius", "radius"):
        _ranged(cylinder, name, Range(0.0, MAX_TEMPLATE_BYTES, "(]"), where="cylinder")
    if cylinder["width"] * cylinder["height"] > MAX_TEMPLATE_BYTES:
        raise WireError(f"field 'cylinder' makes templates of {cylinder['width']} x {cylinder['height']} bytes, "
                        f"over {MAX_TEMPLATE_BYTES}")
    if not math.isclose(cylinder["radius"], panorama_radius(cylinder["width"]), rel_tol=1e-9):
        raise WireError(f"field 'cylinder.radius' must be its width / 2 pi (Eq. 13), got {cylinder['radius']}")
    camera = json_object(meta, "camera", required=False)  # maps made by hand in tests have none
    if camera is not None:
        for name in ("width", "height", "hfov_deg", "mount_height_m"):
            _ranged(camera, name, RANGES[f"camera.{name}"], where="camera", whole=name in ("width", "height"))
        expected = Cylinder.from_camera(camera["width"], camera["height"], math.radians(camera["hfov_deg"]))
        if Cylinder(**{k: cylinder[k] for k in ("reference_radius", "width", "radius", "height")}) != expected:
            raise WireError(f"field 'cylinder' {cylinder} is not the camera's (Eqs. 4, 12, 13: {expected})")
    occupancy = json_object(meta, "occupancy")
    shape = json_list(occupancy, "shape", max_items=2)
    if len(shape) != 2:
        raise WireError(f"field 'occupancy.shape' must be [rows, cols], got {shape}")
    for index in range(2):
        _ranged(shape, index, Range(1, MAX_GRID_SIDE), where="occupancy.shape", whole=True)
    _coordinates(occupancy, "origin_xy", where="occupancy")
    _ranged(occupancy, "resolution_m", RANGES["occupancy.resolution_m"], where="occupancy")
    # What a built map also holds (the builder writes it all; the maps tests make by hand may not).
    if meta.get("model") is not None:
        _ranged(json_object(meta, "model"), "floor_z_m", Range(-MAX_COORDINATE_M, MAX_COORDINATE_M), where="model")
    if meta.get("robot") is not None:
        for name in ("radius_m", "height_m"):
            _ranged(json_object(meta, "robot"), name, RANGES[f"robot.{name}"], where="robot")
    if meta.get("start_xy") is not None:
        _coordinates(meta, "start_xy")
    for name in ("build", "render", "floor_plan"):
        json_object(meta, name, required=False)
    files = json_object(meta, "files")
    if len(files) > MAX_FILES or not {TEMPLATES_FILE, POSITIONS_FILE, OCCUPANCY_FILE} <= set(files):
        raise WireError(f"field 'files' must list {TEMPLATES_FILE}, {POSITIONS_FILE} and {OCCUPANCY_FILE} "
                        f"(at most {MAX_FILES} files), got {sorted(files)[:8]}")
    for name, entry in files.items():
        if not is_plain_name(name):  # a file of the folder: no path may lead out of it
            raise WireError(f"field 'files' names {name[:80]!r}, not a file name inside the map's folder")
        _ranged(json_object(files, name), "bytes", Range(0, 1 << 50), where=f"files.{name}", whole=True)
        digest = string(entry, "sha256", max_chars=64)
        if len(digest) != 64 or digest.strip("0123456789abcdef"):
            raise WireError(f"field 'files.{name}.sha256' must be 64 hex digits, got {digest[:70]!r}")


def is_plain_name(text: str) -> bool:
    """A map id or a file name in a map's folder: :func:`fleet.wire.is_valid_name`, and not ``.`` or
    ``..`` (a map id names the folder ``maps/<map_id>``)."""
    return is_valid_name(text) and bool(text.strip("."))


def _ranged(obj, key, bounds: Range, *, where: str = "", whole: bool = False) -> None:
    """``obj[key]`` (a dict's field or a list's item) is a number (an integer if ``whole``) in ``bounds``."""
    label = f"{where}.{key}" if where else str(key)
    value = obj[key] if isinstance(obj, list) else obj.get(key)
    if value is None:
        raise WireError(f"field {label!r} is missing")
    if isinstance(value, bool) or not isinstance(value, int if whole else (int, float)):
        raise WireError(f"field {label!r} must be {'an integer' if whole else 'a number'}, got {str(value)[:40]}")
    if value not in bounds:
        raise WireError(f"field {label!r} must be in {bounds}, got {value!r}")


def _coordinates(obj: dict, key: str, *, where: str = "") -> None:
    """``obj[key]`` is ``[x, y]``, each within the wire's coordinates."""
    label = f"{where}.{key}" if where else key
    values = obj.get(key)
    if not isinstance(values, list) or len(values) != 2:
        raise WireError(f"field {label!r} must be [x, y], got {str(values)[:60]}")
    for index in range(2):
        _ranged(values, index, Range(-MAX_COORDINATE_M, MAX_COORDINATE_M), where=label)


def open_map(path: str | os.PathLike, *, mmap: bool = True, verify: bool = False) -> MapDatabase:
    """Opens and checks a map folder.

    Args:
        path: the map folder (``maps/<map_id>``).
        mmap: memory-map the templates instead of reading them into memory.
        verify: also check the templates' SHA-256 (reads every byte).

    Raises:
        MapFormatError: missing files, another format version, a field of ``meta.json`` missing
            or outside its range (:func:`_read_meta`: ``map_id`` a valid name, ``grid_m`` and the
            occupancy's resolution in the configuration's ranges, the cylinder the camera's, every
            listed file a name inside the folder), shapes or sizes that disagree with
            ``meta.json``, a failed checksum.
    """
    root = Path(path)
    meta_path = root / META_FILE
    if not root.is_dir():
        raise MapFormatError(f"no map at {root}: not a folder")
    if not meta_path.is_file():
        raise MapFormatError(f"no map at {root}: {META_FILE} is missing (an interrupted build?)")
    meta = _read_meta(meta_path)
    cylinder, files = Cylinder(**meta["cylinder"]), meta["files"]
    occ_meta, count = meta["occupancy"], meta["counts"]["templates"]
    checks = [
        (TEMPLATES_FILE, (count, cylinder.height, cylinder.width), np.dtype(np.uint8)),
        (POSITIONS_FILE, (count, 2), np.dtype("<f8")),
        (OCCUPANCY_FILE, tuple(occ_meta["shape"]), np.dtype(np.uint8)),
    ]
    for name, shape, dtype in checks:
        _check_array(root / name, shape, dtype, files[name]["bytes"])
    for name in (POSITIONS_FILE, OCCUPANCY_FILE):
        if _sha256(root / name) != files[name]["sha256"]:
            raise MapFormatError(f"{root / name}: checksum differs from meta.json (corrupted)")
    templates = np.load(root / TEMPLATES_FILE, mmap_mode="r" if mmap else None)
    if verify and _payload_sha256(templates) != files[TEMPLATES_FILE]["sha256"]:
        raise MapFormatError(f"{root / TEMPLATES_FILE}: checksum differs from meta.json (corrupted)")
    occupancy = Occupancy(
        codes=np.load(root / OCCUPANCY_FILE),
        origin_xy=tuple(occ_meta["origin_xy"]),
        resolution_m=float(occ_meta["resolution_m"]),
    )
    return MapDatabase(root, meta, np.load(root / POSITIONS_FILE), templates, occupancy)


@dataclass
class MapWriter:
    """Writes a map folder atomically.

    Usage::

        with MapWriter(target, cylinder, count, force=False) as writer:
            writer.append(batch)               # (B, H, W) uint8, in order, until count
            writer.commit(meta, positions, occupancy)

    Leaving the block without :meth:`commit` (an error, Ctrl-C) deletes the
    temporary folder; an existing map at ``target`` is replaced only by a
    committed one, and only with ``force``.
    """

    target: Path
    cylinder: Cylinder
    count: int
    force: bool = False
    tmp: Path = field(init=False)
    templates: np.ndarray = field(init=False)
    written: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.target = Path(self.target)
        if self.target.exists() and not self.force:
            raise FileExistsError(f"{self.target} exists; pass --force to replace it")
        self.target.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temporaries(self.target)
        self.tmp = self.target.parent / f".{self.target.name}.tmp-{os.getpid()}-{time.monotonic_ns()}"
        self._digest = hashlib.sha256()

    def __enter__(self) -> "MapWriter":
        # The folder is made here, not at construction, and taken back if Ctrl-C lands before the
        # block starts: then no __exit__ would run (a filesystem without sparse files zero-fills
        # the templates' file, which can take seconds).
        shape = (self.count, self.cylinder.height, self.cylinder.width)
        try:
            self.tmp.mkdir()
            self.templates = np.lib.format.open_memmap(self.tmp / TEMPLATES_FILE, mode="w+", dtype=np.uint8,
                                                       shape=shape)
        except BaseException:
            self._discard()
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        self._discard()

    def _discard(self) -> None:
        """Deletes the temporary folder; a second Ctrl-C waits till it is gone."""
        with _signals_deferred():
            shutil.rmtree(self.tmp, ignore_errors=True)

    def append(self, batch: np.ndarray) -> None:
        """Writes the next (B, H, W) uint8 templates."""
        batch = np.ascontiguousarray(batch, dtype=np.uint8)
        if batch.shape[1:] != self.templates.shape[1:] or self.written + len(batch) > self.count:
            raise ValueError(f"batch {batch.shape} does not fit at {self.written} of {self.templates.shape}")
        self.templates[self.written : self.written + len(batch)] = batch
        self._digest.update(batch)
        self.written += len(batch)

    def path_for(self, name: str) -> Path:
        """A path inside the temporary folder for an extra file (the model copy)."""
        return self.tmp / name

    def commit(self, meta: dict[str, Any], positions: np.ndarray, occupancy: Occupancy) -> Path:
        """Writes the small files and ``meta.json`` (last), then renames the folder into place."""
        positions = np.ascontiguousarray(positions, dtype="<f8")
        if self.written != self.count:
            raise ValueError(f"only {self.written} of {self.count} templates written")
        if positions.shape != (self.count, 2):
            raise ValueError(f"positions must be ({self.count}, 2), got {positions.shape}")
        self.templates.flush()
        del self.templates
        np.save(self.tmp / POSITIONS_FILE, positions)
        np.save(self.tmp / OCCUPANCY_FILE, np.ascontiguousarray(occupancy.codes, dtype=np.uint8))
        files = {}
        for item in sorted(self.tmp.iterdir()):
            files[item.name] = {"bytes": item.stat().st_size, "sha256": _sha256(item)}
        # The templates' hash covers their bytes, hashed while they were written (not the .npy header).
        files[TEMPLATES_FILE]["sha256"] = self._digest.hexdigest()
        meta = dict(meta)
        meta.update(
            format_version=FORMAT_VERSION,
            counts={**meta.get("counts", {}), "templates": self.count},
            cylinder={
                "reference_radius": self.cylinder.reference_radius,
                "width": self.cylinder.width,
                "radius": self.cylinder.radius,
                "height": self.cylinder.height,
            },
            occupancy={
                "shape": list(occupancy.codes.shape),
                "origin_xy": list(occupancy.origin_xy),
                "resolution_m": occupancy.resolution_m,
                "codes": {"outside": Occupancy.OUTSIDE, "obstacle": Occupancy.OBSTACLE,
                          "unreachable": Occupancy.UNREACHABLE, "clearance": Occupancy.CLEARANCE,
                          "drivable": Occupancy.DRIVABLE},
                "drivable_area_m2": occupancy.drivable_area_m2,
            },
            files=files,
        )
        meta_tmp = self.tmp / (META_FILE + ".part")
        meta_tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        for item in self.tmp.iterdir():
            with open(item, "rb") as stream:
                os.fsync(stream.fileno())
        os.replace(meta_tmp, self.tmp / META_FILE)
        previous = None
        with _signals_deferred():  # between the two renames no map stands at target; then the old one goes
            if self.target.exists():
                previous = self.target.parent / f".{self.target.name}.old-{os.getpid()}-{time.monotonic_ns()}"
                os.replace(self.target, previous)
            os.replace(self.tmp, self.target)
            if previous is not None:
                shutil.rmtree(previous, ignore_errors=True)
        return self.target


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Holds SIGINT and SIGTERM back till the block ends, then handles them as they would have been.

    For steps that a signal must not cut in half. Python runs signal handlers in the main thread
    only, so elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: caught.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if caught:
            signal.raise_signal(caught[0])


def _remove_stale_temporaries(target: Path) -> None:
    """Deletes temporary folders for ``target`` left by builds that were killed."""
    for leftover in target.parent.glob(f".{target.name}.tmp-*"):
        try:
            pid = int(leftover.name.rsplit(".tmp-", 1)[1].split("-")[0])
            os.kill(pid, 0)  # still building: leave it alone
        except ProcessLookupError:
            shutil.rmtree(leftover, ignore_errors=True)
        except (ValueError, IndexError, PermissionError):
            continue


def _payload_sha256(templates: np.ndarray, block: int = 256) -> str:
    digest = hashlib.sha256()
    for start in range(0, len(templates), block):
        digest.update(np.ascontiguousarray(templates[start : start + block]))
    return digest.hexdigest()
