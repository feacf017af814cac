"""The building model every map build starts from: triangles that remember their element."""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np


class ModelError(ValueError):
    """A building model that cannot be used: missing, unreadable, corrupt or empty."""


@dataclass(frozen=True)
class Element:
    """One building element (an IFC product, or a named part of a mesh).

    ``kind`` is the IFC class (``IfcWall``, ``IfcDoor``, ...) for IFC models and a
    plain word (``wall``, ``door``, ``pillar``, ...) for meshes.
    """

    name: str
    kind: str
    guid: str = ""


@dataclass(frozen=True)
class Space:
    """A room as the model states it (an ``IfcSpace``): where a robot may be, never rendered.

    Attributes:
        name: the space's number or short name (``IfcSpace.Name``, e.g. "A102").
        long_name: its descriptive name (``IfcSpace.LongName``, e.g. "Living Room").
        footprint: (T, 3, 2) float64 the xy projections of its shape's triangles, metres; their
            union is the room's floor outline.
        z_min: the bottom of its shape, metres.
        z_max: the top of its shape, metres.
        guid: ``IfcSpace.GlobalId``.
    """

    name: str
    long_name: str
    footprint: np.ndarray
    z_min: float
    z_max: float
    guid: str = ""

    @property
    def label(self) -> str:
        """``"A102 Living Room"``: the name and long name, whichever the model gives."""
        return " ".join(part for part in dict.fromkeys((self.name, self.long_name)) if part)


@dataclass(frozen=True)
class BuildingModel:
    """Triangle soup of one storey's surroundings, in metres, z up.

    Attributes:
        vertices: (V, 3) float64 world coordinates in metres. The floor of the
            chosen storey is at ``z = floor_z``.
        faces: (F, 3) int32 vertex indices.
        face_element: (F,) int32 index into ``elements`` for every triangle.
        elements: the elements, indexed by ``face_element``.
        floor_z: elevation of the chosen storey's floor, metres.
        source: where the model came from (a path or ``builtin:...``).
        source_sha256: hash of the source file (or of the generator's parameters).
        storey: name of the chosen storey ("" for meshes).
        passable_kinds: element kinds a robot passes through (doors), which the
            occupancy grid leaves out while the renderer still draws them.
        spaces: the rooms the model states on this storey (``IfcSpace`` whose shape
            starts at its floor), not part of the triangles.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_element: np.ndarray
    elements: tuple[Element, ...]
    floor_z: float = 0.0
    source: str = ""
    source_sha256: str = ""
    storey: str = ""
    passable_kinds: tuple[str, ...] = field(default=("IfcDoor", "door"))
    spaces: tuple[Space, ...] = ()

    def __post_init__(self) -> None:
        v, f, e = self.vertices, self.faces, self.face_element
        if v.ndim != 2 or v.shape[1] != 3:
            raise ModelError(f"vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ModelError(f"faces must be (F, 3), got {f.shape}")
        if len(f) == 0:
            raise ModelError(f"model {self.source or '?'} has no triangles")
        if e.shape != (len(f),):
            raise ModelError(f"face_element must be ({len(f)},), got {e.shape}")
        if not np.all(np.isfinite(v)):
            raise ModelError(f"model {self.source or '?'} has non-finite vertex coordinates")
        if f.min() < 0 or f.max() >= len(v):
            raise ModelError("faces index vertices that do not exist")
        if e.min() < 0 or e.max() >= len(self.elements):
            raise ModelError("face_element indexes elements that do not exist")

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corner of the vertices."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def passable_faces(self) -> np.ndarray:
        """(F,) bool, True where the triangle belongs to a passable element (a door)."""
        passable = np.array([el.kind in self.passable_kinds for el in self.elements], dtype=bool)
        return passable[self.face_element]

    def element_kinds(self) -> np.ndarray:
        """(E,) the normalised kind of every element (see :func:`normalised_kind`)."""
        return np.array([normalised_kind(el.kind) for el in self.elements], dtype=object)

    def without_kinds(self, kinds) -> BuildingModel:
        """The model less every element whose kind is one of ``kinds`` (compared as :func:`normalised_kind`).

        Raises:
            ModelError: nothing would be left.
        """
        drop = {normalised_kind(kind) for kind in kinds}
        keep_element = np.array([k not in drop for k in self.element_kinds()], dtype=bool)
        if keep_element.all():
            return self
        keep_face = keep_element[self.face_element]
        if not keep_face.any():
            raise ModelError(f"model {self.source or '?'} has nothing but {sorted(drop)}")
        new_index = np.cumsum(keep_element) - 1
        return replace(
            self,
            faces=self.faces[keep_face],
            face_element=new_index[self.face_element[keep_face]].astype(np.int32),
            elements=tuple(el for el, keep in zip(self.elements, keep_element) if keep),
        )

    def with_element(self, element: Element, vertices: np.ndarray, faces: np.ndarray) -> BuildingModel:
        """The model with one more element made of ``vertices`` (V, 3) and ``faces`` (F, 3)."""
        offset = len(self.vertices)
        return replace(
            self,
            vertices=np.concatenate([self.vertices, np.asarray(vertices, np.float64).reshape(-1, 3)]),
            faces=np.concatenate([self.faces, np.asarray(faces, np.int64).reshape(-1, 3) + offset]).astype(np.int32),
            face_element=np.concatenate(
                [self.face_element, np.full(len(faces), len(self.elements), np.int32)]
            ),
            elements=self.elements + (element,),
        )

    def summary(self) -> str:
        lo, hi = self.bounds
        return (
            f"{len(self.faces)} triangles, {len(self.elements)} elements, "
            f"x {lo[0]:.2f}..{hi[0]:.2f} m, y {lo[1]:.2f}..{hi[1]:.2f} m, "
            f"z {lo[2]:.2f}..{hi[2]:.2f} m, floor at z={self.floor_z:.2f} m"
        )


_IFC_CASE_SUFFIX = re.compile(r"(StandardCase|ElementedCase)$")


def normalised_kind(kind: str) -> str:
    """An element kind as configuration names it: lower case, no ``Ifc`` prefix, no
    ``StandardCase`` suffix (``IfcWallStandardCase`` -> ``wall``, ``IfcFurnishingElement`` ->
    ``furnishingelement``, ``furniture`` -> ``furniture``)."""
    return _IFC_CASE_SUFFIX.sub("", kind).lower().removeprefix("ifc")


def merge_parts(
    parts: list[tuple[Element, np.ndarray, np.ndarray]],
    **model_fields,
) -> BuildingModel:
    """Concatenates per-element meshes into one :class:`BuildingModel`.

    Args:
        parts: (element, vertices (Vi, 3), faces (Fi, 3)) for every element;
            elements with no triangles are dropped.
        **model_fields: the remaining :class:`BuildingModel` fields.
    """
    parts = [(el, np.asarray(v, np.float64), np.asarray(f, np.int64)) for el, v, f in parts if len(f)]
    if not parts:
        raise ModelError(f"model {model_fields.get('source', '?')} has no triangles")
    offsets = np.cumsum([0] + [len(v) for _, v, _ in parts[:-1]])
    vertices = np.concatenate([v for _, v, _ in parts])
    faces = np.concatenate([f + o for (_, _, f), o in zip(parts, offsets)]).astype(np.int32)
    face_element = np.concatenate(
        [np.full(len(f), i, np.int32) for i, (_, _, f) in enumerate(parts)]
    )
    return BuildingModel(
        vertices=vertices,
        faces=faces,
        face_element=face_element,
        elements=tuple(el for el, _, _ in parts),
        **model_fields,
    )


def separate_coincident_faces(model: BuildingModel, *, step_m: float = 0.0005, max_offset_m: float = 0.005
                              ) -> BuildingModel:
    """The model with each element's surface moved inward along its vertex normals, the more the
    larger the element (``step_m`` per doubling of its area over the smallest one's, at most
    ``max_offset_m``), so that coincident faces of two elements no longer coincide.

    Where two elements share a plane (a column's face in a wall's, a covering on a slab), each
    ray hits either at random: a shaded frame shows noise there, and an edge template a patch of
    edges that every query edge matches (before this, the built-in floor's corridor pillars made
    such patches in the rooms behind them, and those templates won global searches everywhere).
    A camera sees one surface: here the smaller element in front, as a column, a door or a
    covering is seen on the wall it sits in. Offsets of a few millimetres move nothing a
    320 x 240 camera could resolve.
    """
    faces = model.faces.astype(np.int64)
    count = len(model.elements)
    # A vertex shared by two elements' faces would have to move two ways: give each its own copy.
    corner_key = faces.ravel() * count + np.repeat(model.face_element.astype(np.int64), 3)
    keys, new_index = np.unique(corner_key, return_inverse=True)
    vertices = model.vertices[keys // count]
    vertex_element = keys % count
    new_faces = new_index.reshape(-1, 3)
    v0, v1, v2 = (vertices[new_faces[:, i]] for i in range(3))
    area_normal = np.cross(v1 - v0, v2 - v0)  # its length is twice the area: big faces weigh more
    area = np.bincount(model.face_element, weights=0.5 * np.linalg.norm(area_normal, axis=1), minlength=count)
    smallest = area[area > 0].min() if np.any(area > 0) else 1.0
    offset = np.clip(step_m * np.log2(np.maximum(area, smallest) / smallest), 0.0, max_offset_m)
    normal = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normal, new_faces[:, i], area_normal)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    moved = vertices - offset[vertex_element][:, None] * normal
    return replace(model, vertices=moved, faces=new_faces.astype(np.int32))


def face_planes(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) unit normals and (F,) plane offsets ``n . v0`` of the triangles."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    normal = np.cross(v1 - v0, v2 - v0)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    return normal, np.einsum("ij,ij->i", normal, v0)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
