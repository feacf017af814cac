"""Loads building models (IFC through ifcopenshell, meshes through trimesh) into a BuildingModel."""

from __future__ import annotations

import logging
import math
import os
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fleet import parallel

from ._model import BuildingModel, Element, ModelError, Space, file_sha256, merge_parts

if TYPE_CHECKING:  # both are heavy imports; only the loader that needs one pays for it
    import ifcopenshell
    import trimesh

log = logging.getLogger(__name__)

IFC_SUFFIXES = (".ifc",)
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
# glTF is Y-up by specification (section 3.4); every other format here has no
# convention, and building models are almost always exported Z-up.
_Y_UP_SUFFIXES = (".glb", ".gltf")

# Volumes and helpers that are not visible surfaces: a camera never sees a
# space's boundary or an opening's cutting solid, and annotations, grids and
# virtual elements have no physical counterpart.
IFC_EXCLUDED_CLASSES = (
    "IfcSpace",
    "IfcOpeningElement",
    "IfcAnnotation",
    "IfcGrid",
    "IfcVirtualElement",
)

# Storey band margins: slabs and stairs poke slightly past the nominal levels.
_BAND_MARGIN_M = 0.5
# Headroom kept above the top storey, which has no next storey to bound it.
_TOP_STOREY_HEIGHT_M = 4.0
# How far a storey given by elevation may be from the one it picks.
_STOREY_ELEVATION_TOLERANCE_M = 0.5

# Floor detection on meshes.
_FLOOR_NORMAL_Z = 0.9
_FLOOR_BIN_M = 0.02
_FLOOR_MIN_FOOTPRINT_SHARE = 0.2

_STEP_MAGIC = b"ISO-10303-21;"
_STEP_TRAILER = b"END-ISO-10303-21"
# Element names written by save_model_glb carry "#<index>" to stay unique.
_UNIQUE_SUFFIX = re.compile(r"#\d+$")


def load_model(
    path: str | os.PathLike[str],
    *,
    storey: str | float | None = None,
    up: str | None = None,
    scale: float | None = None,
) -> BuildingModel:
    """Loads an IFC file or a mesh, chosen by the file's suffix.

    Args:
        path: an ``.ifc`` file or a mesh (``.obj .ply .glb .gltf .stl .off``).
        storey: IFC only: storey name, elevation in metres, or None for the
            ground floor. See :func:`load_ifc`.
        up: meshes only: ``"y"`` or ``"z"``; see :func:`load_mesh`.
        scale: meshes only: factor from file units to metres.

    Raises:
        ModelError: the path is missing, not a file, of an unsupported type,
            unreadable, or yields no triangles.
    """
    path = Path(path)
    _check_file(path)
    suffix = path.suffix.lower()
    if suffix in IFC_SUFFIXES:
        # IFC carries its own units and up axis. A warning, not an error: one
        # configuration (with its defaults) serves both kinds of model.
        if up is not None or scale is not None:
            log.warning("%s: up=%r and scale=%r apply to meshes only; ignored for IFC", path.name, up, scale)
        return load_ifc(path, storey=storey)
    if suffix in MESH_SUFFIXES:
        if storey is not None:
            log.warning("%s: storey=%r applies to IFC files only; the whole mesh is loaded", path.name, storey)
        return load_mesh(path, up=up, scale=scale)
    supported = " ".join(IFC_SUFFIXES + MESH_SUFFIXES)
    raise ModelError(
        f"cannot load building model {path}: unsupported file type {path.suffix or '(no suffix)'!r}; "
        f"supported: {supported}"
    )


# --------------------------------------------------------------------------- IFC


def list_storeys(path_or_file: str | os.PathLike[str] | ifcopenshell.file) -> list[tuple[str, float]]:
    """(name, elevation in metres) of every IfcBuildingStorey, lowest first."""
    ifc = path_or_file if _is_ifc_file(path_or_file) else _open_ifc(Path(path_or_file))
    return _storeys(ifc)


def load_ifc(path: str | os.PathLike[str], *, storey: str | float | None = None) -> BuildingModel:
    """Loads the surroundings of one storey of an IFC model.

    Keeps every visible product (not spaces, openings, annotations, grids or
    virtual elements) whose vertical extent overlaps the band from half a metre
    below the storey's floor to half a metre above the next storey's floor:
    what a robot's camera on that storey can see. The storey's ``IfcSpace``
    shapes come along as :attr:`BuildingModel.spaces`.

    Args:
        path: the ``.ifc`` file.
        storey: a storey name (case-insensitive), an elevation in metres (the
            storey nearest to it within 0.5 m), or None for the storey whose
            elevation is nearest to 0 (the ground floor). A name that matches no
            storey but reads as a number is taken as an elevation.

    Raises:
        ModelError: unreadable or truncated file, no such storey, no geometry.
    """
    return read_ifc(path).storey_model(storey)


@dataclass(frozen=True)
class IfcBuilding:
    """Every visible product and every ``IfcSpace`` of an IFC file, read once.

    :meth:`storey_model` cuts one storey out of it, so that building every storey
    (``vgm map build --storey all``) evaluates the file's geometry once.

    Attributes:
        path: the file.
        sha256: hash of its bytes.
        storeys: (name, elevation in metres) of every ``IfcBuildingStorey``, lowest first.
        parts: (element, vertices (V, 3), faces (F, 3)) of every visible product, world metres.
        spaces: every ``IfcSpace`` with a shape.
    """

    path: Path
    sha256: str
    storeys: tuple[tuple[str, float], ...]
    parts: tuple[tuple[Element, np.ndarray, np.ndarray], ...]
    spaces: tuple[Space, ...]

    def pick_storey(self, storey: str | float | None = None) -> tuple[str, float]:
        """(name, elevation) of the storey ``storey`` names; see :func:`load_ifc`."""
        return _pick_storey(self.storeys, storey, self.path)

    def storey_spaces(self, floor_z: float) -> tuple[Space, ...]:
        """The spaces whose shape starts at this storey's floor (the nearest storey to their bottom)."""
        elevations = np.array([z for _, z in self.storeys])
        out = []
        for space in self.spaces:
            nearest = elevations[np.argmin(np.abs(elevations - space.z_min))]
            if abs(nearest - floor_z) < 1e-6 and abs(space.z_min - floor_z) <= _BAND_MARGIN_M:
                out.append(space)
        return tuple(out)

    def storey_model(self, storey: str | float | None = None) -> BuildingModel:
        """The :class:`BuildingModel` of one storey (see :func:`load_ifc`)."""
        started = time.perf_counter()
        name, floor_z = self.pick_storey(storey)
        above = [z for _, z in self.storeys if z > floor_z + 1e-3]
        band_top = (min(above) if above else floor_z + _TOP_STOREY_HEIGHT_M) + _BAND_MARGIN_M
        band_bottom = floor_z - _BAND_MARGIN_M
        parts = [part for part in self.parts if part[1][:, 2].max() > band_bottom and part[1][:, 2].min() < band_top]
        n_outside = len(self.parts) - len(parts)
        if not parts:
            raise ModelError(
                f"IFC file {self.path} has no geometry near storey {name!r} "
                f"(z {band_bottom:.2f}..{band_top:.2f} m; {n_outside} products lie outside it)"
            )
        spaces = self.storey_spaces(floor_z)
        model = merge_parts(
            parts, floor_z=floor_z, source=str(self.path), source_sha256=self.sha256, storey=name, spaces=spaces
        )
        log.info(
            "storey %r of %s: %d triangles, %d elements, %d IfcSpace (%d products outside z %.2f..%.2f m, %.1f s)",
            name, self.path.name, len(model.faces), len(model.elements), len(spaces), n_outside,
            band_bottom, band_top, time.perf_counter() - started,
        )
        return model


def read_ifc(path: str | os.PathLike[str]) -> IfcBuilding:
    """Reads an IFC file's storeys, visible products and spaces (see :class:`IfcBuilding`).

    Raises:
        ModelError: unreadable or truncated file, no storey, no geometry.
    """
    path = Path(path)
    started = time.perf_counter()
    ifc = _open_ifc(path)
    storeys = tuple(_storeys(ifc))
    if not storeys:
        raise ModelError(f"IFC file {path} has no IfcBuildingStorey to load")
    parts, spaces = _ifc_parts(ifc, path)
    log.info(
        "read %s: %d storeys (%s), %d products with geometry, %d IfcSpace in %.1f s",
        path.name, len(storeys), ", ".join(f"{n!r} at {z:.2f} m" for n, z in storeys), len(parts), len(spaces),
        time.perf_counter() - started,
    )
    return IfcBuilding(path=path, sha256=file_sha256(path), storeys=storeys, parts=tuple(parts), spaces=tuple(spaces))


def _is_ifc_file(obj: Any) -> bool:
    try:
        import ifcopenshell
    except ImportError:
        return False
    return isinstance(obj, ifcopenshell.file)


def _import_ifcopenshell():
    try:
        import ifcopenshell
        import ifcopenshell.geom
        import ifcopenshell.util.placement
        import ifcopenshell.util.shape
        import ifcopenshell.util.unit
    except ImportError as exc:  # an optional dependency (the "ifc" extra)
        raise ModelError(f"loading IFC files needs ifcopenshell (pip install ifcopenshell): {exc}") from exc
    return ifcopenshell


def _open_ifc(path: Path) -> ifcopenshell.file:
    ifcopenshell = _import_ifcopenshell()
    _check_file(path)
    size = path.stat().st_size
    if size == 0:
        raise ModelError(f"cannot read IFC file {path}: the file is empty")
    with open(path, "rb") as stream:
        head = stream.read(4096)
        stream.seek(max(0, size - 4096))
        tail = stream.read()
    if not head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(_STEP_MAGIC):
        raise ModelError(
            f"cannot read IFC file {path}: not an IFC (STEP) file, it does not start with 'ISO-10303-21;'"
        )
    # ifcopenshell reads a cut-off file without complaint and returns whatever
    # entities it got; a model missing half its walls would make a wrong map.
    if _STEP_TRAILER not in tail:
        raise ModelError(
            f"cannot read IFC file {path}: the file is truncated (no 'END-ISO-10303-21;' at its end)"
        )
    try:
        return ifcopenshell.open(str(path))
    except Exception as exc:  # ifcopenshell raises Error, SchemaError, OSError, RuntimeError
        raise ModelError(f"cannot read IFC file {path}: {type(exc).__name__}: {exc}") from exc


def _storeys(ifc: ifcopenshell.file) -> list[tuple[str, float]]:
    """(name, elevation in metres) of every storey, lowest first."""
    ifcopenshell = _import_ifcopenshell()
    unit = float(ifcopenshell.util.unit.calculate_unit_scale(ifc))
    out = []
    for entity in ifc.by_type("IfcBuildingStorey"):
        z = None
        # The placement is in the same world frame as the iterator's geometry,
        # while Elevation may be relative to the building or simply stale.
        if entity.ObjectPlacement is not None:
            try:
                z = float(ifcopenshell.util.placement.get_local_placement(entity.ObjectPlacement)[2, 3])
            except Exception as exc:  # malformed placement chain
                log.debug("storey %r: cannot evaluate its placement: %s", entity.Name, exc)
        if z is None and entity.Elevation is not None:
            z = float(entity.Elevation)
        if z is None:
            log.warning("storey %r has neither placement nor elevation; taking z = 0", entity.Name)
            z = 0.0
        out.append((entity.Name or "", z * unit))
    out.sort(key=lambda item: item[1])
    return out


def _pick_storey(
    storeys: tuple[tuple[str, float], ...], storey: str | float | None, path: Path
) -> tuple[str, float]:
    if not storeys:
        raise ModelError(f"IFC file {path} has no IfcBuildingStorey to load")
    available = ", ".join(f"{n!r} at {z:.2f} m" for n, z in storeys)
    if isinstance(storey, bool):
        raise TypeError("storey must be a name, an elevation in metres or None, not a bool")
    if storey is None:
        return min(storeys, key=lambda item: abs(item[1]))
    if isinstance(storey, str):
        wanted = storey.strip().casefold()
        matches = [(n, z) for n, z in storeys if n.strip().casefold() == wanted]
        if matches:
            if len(matches) > 1:
                log.warning("%s has %d storeys named %r; taking the lowest", path.name, len(matches), storey)
            return matches[0]
        try:
            storey = float(storey)  # "3.1" from a command line means an elevation
        except ValueError:
            raise ModelError(f"IFC file {path} has no storey named {storey!r}; available: {available}") from None
    target = float(storey)
    name, z = min(storeys, key=lambda item: abs(item[1] - target))
    if not math.isfinite(target) or abs(z - target) > _STOREY_ELEVATION_TOLERANCE_M:
        raise ModelError(
            f"IFC file {path} has no storey within {_STOREY_ELEVATION_TOLERANCE_M} m of "
            f"elevation {target} m; available: {available}"
        )
    return name, z


def _ifc_parts(ifc: ifcopenshell.file, path: Path) -> tuple[list[tuple[Element, np.ndarray, np.ndarray]], list[Space]]:
    """World-space triangles of every visible product, and every space's shape."""
    ifcopenshell = _import_ifcopenshell()
    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    try:
        if "weld-vertices" in settings.setting_names():
            settings.set("weld-vertices", True)
    except (AttributeError, RuntimeError):  # older ifcopenshell: option absent or named differently
        pass
    # IfcSpace is read for the rooms it states, never rendered (see IFC_EXCLUDED_CLASSES).
    excluded = [kind for kind in IFC_EXCLUDED_CLASSES if kind != "IfcSpace"]
    try:
        iterator = ifcopenshell.geom.iterator(settings, ifc, parallel.usable_cpus(), exclude=excluded)
        has_shapes = iterator.initialize()
    except Exception as exc:
        raise ModelError(f"cannot read IFC file {path}: geometry failed: {type(exc).__name__}: {exc}") from exc
    if not has_shapes:
        raise ModelError(f"IFC file {path} has no geometry (no product has a body shape)")

    parts, spaces = [], []
    while True:
        shape = iterator.get()
        product = ifc.by_id(shape.id)
        # The iterator converts lengths to metres (unless convert-back-units is set).
        vertices = np.asarray(ifcopenshell.util.shape.get_vertices(shape.geometry), np.float64).reshape(-1, 3)
        faces = np.asarray(ifcopenshell.util.shape.get_faces(shape.geometry), np.int64).reshape(-1, 3)
        if len(faces) and product.is_a("IfcSpace"):
            spaces.append(_space(product, vertices, faces))
        # The iterator's exclude filter already matches subtypes; this guards
        # ifcopenshell versions whose filter does not.
        elif len(faces) and not any(product.is_a(kind) for kind in IFC_EXCLUDED_CLASSES):
            element = Element(name=product.Name or "", kind=product.is_a(), guid=product.GlobalId)
            parts.append((element, vertices, faces))
        if not iterator.next():
            break
    return parts, spaces


def _space(product, vertices: np.ndarray, faces: np.ndarray) -> Space:
    triangles = vertices[faces][..., :2]
    edge_a, edge_b = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    flat_area = 0.5 * np.abs(edge_a[:, 0] * edge_b[:, 1] - edge_a[:, 1] * edge_b[:, 0])
    return Space(
        name=product.Name or "",
        long_name=getattr(product, "LongName", None) or "",
        footprint=triangles[flat_area > 1e-9],  # a wall of the volume projects to a line
        z_min=float(vertices[:, 2].min()),
        z_max=float(vertices[:, 2].max()),
        guid=product.GlobalId,
    )


# -------------------------------------------------------------------------- meshes


def load_mesh(
    path: str | os.PathLike[str],
    *,
    up: str | None = None,
    scale: float | None = None,
    floor_z: float | None = None,
) -> BuildingModel:
    """Loads a mesh file; every geometry instance of its scene becomes one element.

    A node named ``"kind:name"`` (as :func:`save_model_glb` writes) becomes
    ``Element(kind=kind, name=name)``; any other node ``Element(kind="mesh")``.

    Args:
        path: ``.obj .ply .glb .gltf .stl .off``.
        up: the file's up axis, ``"y"`` or ``"z"``. Default: ``"y"`` for glTF
            (its specification says so), ``"z"`` for the rest. Y-up is turned
            into Z-up as (x, y, z) -> (x, -z, y).
        scale: factor from file units to metres (0.001 for millimetres). Default:
            the units the file declares, else metres.
        floor_z: elevation of the floor in metres (after scaling). Default: the
            height of the largest upward-facing area in the lower half of the model.

    Raises:
        ModelError: unreadable file, unknown units, or no triangles.
        ValueError: ``up`` or ``scale`` is invalid.
    """
    import trimesh

    path = Path(path)
    suffix = path.suffix.lower()
    if up is None:
        up = "y" if suffix in _Y_UP_SUFFIXES else "z"
    up = up.lower()
    if up not in ("y", "z"):
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    _check_file(path)
    started = time.perf_counter()

    # The OBJ loader merges all objects into one mesh unless told otherwise,
    # which would lose the element each triangle belongs to.
    kwargs = {"split_objects": True} if suffix == ".obj" else {}
    try:
        scene = trimesh.load(str(path), force="scene", **kwargs)
    except Exception as exc:  # trimesh raises ValueError, KeyError, struct.error, ... on bad input
        raise ModelError(f"cannot read mesh file {path}: {type(exc).__name__}: {exc}") from exc

    factor = scale if scale is not None else _unit_factor(scene, path)
    parts = []
    # Sorted so the element order does not depend on trimesh's graph internals.
    for node in sorted(scene.graph.nodes_geometry):
        transform, geom_name = scene.graph[node]
        geometry = scene.geometry.get(geom_name)
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            log.debug("%s: node %r has no triangles (%s); skipped", path.name, node, type(geometry).__name__)
            continue
        vertices = trimesh.transform_points(np.asarray(geometry.vertices, np.float64), transform) * factor
        faces = np.asarray(geometry.faces, np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring transform turns triangles inside out
            faces = faces[:, ::-1]
        if up == "y":
            vertices = np.column_stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]])
        parts.append((_element_from_node(str(node)), vertices, faces))
    if not parts:
        raise ModelError(f"mesh file {path} has no triangles")

    if floor_z is None:
        floor_z = _detect_floor_z(np.concatenate([v[f] for _, v, f in parts]))
    model = merge_parts(
        parts,
        floor_z=float(floor_z),
        source=str(path),
        source_sha256=file_sha256(path),
        storey="",
    )
    log.info(
        "loaded %s: %d triangles, %d elements in %.1f s (up=%s, scale %g, floor at z=%.2f m)",
        path.name, len(model.faces), len(model.elements), time.perf_counter() - started,
        up, factor, model.floor_z,
    )
    return model


def _unit_factor(scene: trimesh.Scene, path: Path) -> float:
    import trimesh

    units = getattr(scene, "units", None)
    if not units:
        return 1.0
    try:
        return float(trimesh.units.unit_conversion(units, "meters"))
    except Exception as exc:
        raise ModelError(f"mesh file {path} declares units {units!r} that cannot be converted to metres: {exc}") from exc


def _element_from_node(node: str) -> Element:
    label = _UNIQUE_SUFFIX.sub("", node)
    kind, sep, name = label.partition(":")
    if sep and kind:
        return Element(name=name, kind=kind)
    return Element(name=label, kind="mesh")


def _detect_floor_z(triangles: np.ndarray) -> float:
    """Height of the largest upward-facing area in the lower half of (T, 3, 3) triangles."""
    z = triangles[:, :, 2]
    z_min, z_max = float(z.min()), float(z.max())
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        normal_z = cross[:, 2] / double_area
    centre_z = z.mean(axis=1)
    # The upper half holds ceilings' tops and roofs, which are not where a robot drives.
    floorish = (normal_z > _FLOOR_NORMAL_Z) & (centre_z <= z_min + 0.5 * (z_max - z_min))
    if not floorish.any():
        return z_min
    heights, areas = centre_z[floorish], double_area[floorish]
    bins = np.floor((heights - z_min) / _FLOOR_BIN_M).astype(np.int64)
    area_by_bin = np.bincount(bins, weights=areas) / 2
    best = np.argmax(area_by_bin)
    # A model without a floor still has level faces low down (desk and bed tops): far less
    # than its footprint, so the floor is where its walls stand.
    footprint = float(np.prod(np.ptp(triangles[..., :2].reshape(-1, 2), axis=0)))
    if area_by_bin[best] < _FLOOR_MIN_FOOTPRINT_SHARE * footprint:
        log.info("no floor surface in the model (the largest level area low down is %.1f m² of a %.1f m² "
                 "footprint): the floor is its lowest point, z=%.2f m", area_by_bin[best], footprint, z_min)
        return z_min
    # The area-weighted mean inside the winning bin, not its centre: the bin
    # only groups nearly level faces, their actual height is the answer.
    in_bin = bins == best
    return float(np.average(heights[in_bin], weights=areas[in_bin]))


def save_model_glb(model: BuildingModel, path: str | os.PathLike[str]) -> None:
    """Writes ``model`` as a GLB that :func:`load_mesh` reads back unchanged.

    One node per element, named ``"kind:name"`` (``"#<index>"`` appended where
    that would not be unique). Coordinates go from Z-up to glTF's Y-up as
    (x, y, z) -> (x, z, -y). GLB stores float32, so coordinates keep about 7
    significant digits. The file is replaced atomically.
    """
    import trimesh

    path = Path(path)
    scene = trimesh.Scene()
    used: set[str] = set()
    order = np.argsort(model.face_element, kind="stable")
    counts = np.bincount(model.face_element, minlength=len(model.elements))
    starts = np.concatenate([[0], np.cumsum(counts)])
    for index, element in enumerate(model.elements):
        faces = model.faces[order[starts[index] : starts[index + 1]]]
        if len(faces) == 0:
            continue
        kept, local_faces = np.unique(faces, return_inverse=True)
        vertices = model.vertices[kept]
        vertices = np.column_stack([vertices[:, 0], vertices[:, 2], -vertices[:, 1]])
        node = f"{element.kind}:{element.name}"
        # A name already ending in "#<digits>" also gets a suffix, so that
        # load_mesh stripping one suffix gives the name back intact.
        if node in used or _UNIQUE_SUFFIX.search(node):
            node = f"{node}#{index}"
        while node in used:
            node = f"{node}#{index}"
        used.add(node)
        mesh = trimesh.Trimesh(vertices=vertices, faces=local_faces.reshape(-1, 3), process=False)
        scene.add_geometry(mesh, node_name=node, geom_name=node)
    data = scene.export(file_type="glb")

    # Readers (another process building maps) must never see a half-written file.
    handle, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            # mkstemp makes the file private; a map is meant to be shared.
            os.fchmod(stream.fileno(), 0o644)
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    log.info("wrote %s: %d triangles, %d elements", path, len(model.faces), len(used))


# ------------------------------------------------------------------------- helpers


def _check_file(path: Path) -> None:
    if not path.exists():
        raise ModelError(f"cannot load building model {path}: no such file")
    if not path.is_file():
        raise ModelError(f"cannot load building model {path}: not a file (a directory?)")
