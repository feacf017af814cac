"""Warp ray casting of a building model: surfaces, edges and gradient-dilated templates.

One set of kernels serves the panorama templates and pinhole views alike: a
view is an origin, a rotation and a fixed image of local ray directions
(the cylinder's for templates, a pinhole camera's for views), so every kernel
launches once over (views x rows x columns). On the CPU, Warp runs a launch on
one thread, so the batch is split over one thread per core.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import warp as wp

from fleet import panorama, parallel
from fleet.config import MapConfig

from ._model import BuildingModel, face_planes, separate_coincident_faces

log = logging.getLogger(__name__)

MISS = -1  # face id of a ray that hit nothing

# Warp prints its start-up and module-load lines to stdout; keep them for --log-level DEBUG.
if not logging.getLogger().isEnabledFor(logging.DEBUG):
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING


@wp.kernel
def cast_rays(
    mesh: wp.uint64,
    origins: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    local_rays: wp.array2d(dtype=wp.vec3),
    max_range: float,
    face: wp.array3d(dtype=wp.int32),
    depth: wp.array3d(dtype=wp.float32),
):
    b, r, c = wp.tid()
    direction = rotations[b] * local_rays[r, c]
    hit = wp.mesh_query_ray(mesh, origins[b], direction, max_range)
    if hit.result:
        face[b, r, c] = hit.face
        depth[b, r, c] = hit.t
    else:
        face[b, r, c] = MISS
        depth[b, r, c] = max_range


@wp.func
def hit_point(
    origins: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    local_rays: wp.array2d(dtype=wp.vec3),
    depth: wp.array3d(dtype=wp.float32),
    b: int,
    r: int,
    c: int,
):
    return origins[b] + depth[b, r, c] * (rotations[b] * local_rays[r, c])


@wp.func
def near_plane(face_normal: wp.vec3, face_offset: float, point: wp.vec3, gap: float):
    return wp.abs(wp.dot(face_normal, point) - face_offset) <= gap


@wp.func
def crease_fraction(
    origin: wp.vec3,
    dir_a: wp.vec3,
    dir_b: wp.vec3,
    normal_a: wp.vec3,
    offset_a: float,
    normal_b: wp.vec3,
    offset_b: float,
):
    """Where between ray a (0) and ray b (1) the planes of a and b meet; -1 if parallel.

    Solves t_a(s) = t_b(s) for the ray (1 - s) dir_a + s dir_b, which is linear in s.
    """
    a = offset_a - wp.dot(normal_a, origin)
    b = offset_b - wp.dot(normal_b, origin)
    step = dir_b - dir_a
    den = a * wp.dot(normal_b, step) - b * wp.dot(normal_a, step)
    if wp.abs(den) < 1.0e-12:
        return -1.0
    return (b * wp.dot(normal_a, dir_a) - a * wp.dot(normal_b, dir_a)) / den


@wp.kernel
def detect_edges(
    face: wp.array3d(dtype=wp.int32),
    depth: wp.array3d(dtype=wp.float32),
    origins: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    local_rays: wp.array2d(dtype=wp.vec3),
    face_normal: wp.array(dtype=wp.vec3),
    face_offset: wp.array(dtype=wp.float32),
    face_kind: wp.array(dtype=wp.int32),
    min_normal_cos: float,
    plane_gap: float,
    wrap_columns: int,
    edges: wp.array3d(dtype=wp.uint8),
):
    """An edge pixel sees another surface than a 4-neighbour and lies in front of it.

    Different surfaces: hit against miss, an element of another kind (a door
    in a wall), a bend of more than the normal angle, or a step off the plane
    (a depth discontinuity). Coplanar elements of one kind (a wall split into
    segments, two walls overlapping at a junction) read as one surface, as a
    camera sees them, which also keeps coincident faces from z-fighting. Of each
    differing pair exactly one pixel is marked, so edges are one pixel wide:
    where the two planes meet between the rays (a crease) the pixel nearer to
    that line, so the edge lies within half a pixel of it on any pixel grid;
    otherwise (an occlusion) the nearer surface, as a camera's silhouette.
    """
    b, r, c = wp.tid()
    rows = face.shape[1]
    cols = face.shape[2]
    fa = face[b, r, c]
    edge = wp.uint8(0)
    if fa != MISS:
        pa = hit_point(origins, rotations, local_rays, depth, b, r, c)
        da = depth[b, r, c]
        for k in range(4):
            rr = r
            cc = c
            if k == 0:
                rr = r - 1
            elif k == 1:
                rr = r + 1
            elif k == 2:
                cc = c - 1
            else:
                cc = c + 1
            if rr < 0 or rr >= rows:
                continue
            if cc < 0 or cc >= cols:
                if wrap_columns == 0:
                    continue
                cc = (cc + cols) % cols
            fb = face[b, rr, cc]
            if fb == fa:
                continue
            differ = bool(False)
            if fb == MISS:
                differ = True
            elif face_kind[fa] != face_kind[fb]:
                differ = True
            else:
                na = face_normal[fa]
                nb = face_normal[fb]
                if wp.abs(wp.dot(na, nb)) < min_normal_cos:
                    differ = True
                else:
                    pb = hit_point(origins, rotations, local_rays, depth, b, rr, cc)
                    if not near_plane(na, face_offset[fa], pb, plane_gap):
                        differ = True
                    elif not near_plane(nb, face_offset[fb], pa, plane_gap):
                        differ = True
            if differ:
                if fb == MISS:
                    edge = wp.uint8(1)
                else:
                    s = crease_fraction(
                        origins[b],
                        rotations[b] * local_rays[r, c],
                        rotations[b] * local_rays[rr, cc],
                        face_normal[fa],
                        face_offset[fa],
                        face_normal[fb],
                        face_offset[fb],
                    )
                    first = (r * cols + c) < (rr * cols + cc)
                    if s >= 0.0 and s <= 1.0:
                        if s < 0.5 or (s == 0.5 and first):
                            edge = wp.uint8(1)
                    else:
                        db = depth[b, rr, cc]
                        if da < db or (da == db and first):
                            edge = wp.uint8(1)
    edges[b, r, c] = edge


@wp.kernel
def nearest_edge_in_row(
    edges: wp.array3d(dtype=wp.uint8),
    radius: int,
    wrap_columns: int,
    distance: wp.array3d(dtype=wp.int32),
):
    """Columns to the nearest edge pixel in the same row, or radius + 1 if none within radius."""
    b, r, c = wp.tid()
    cols = edges.shape[2]
    best = radius + 1
    for step in range(radius + 1):
        for side in range(2):
            cc = c + step
            if side == 1:
                cc = c - step
            if cc < 0 or cc >= cols:
                if wrap_columns == 0:
                    continue
                cc = (cc + cols) % cols
            if best > radius and edges[b, r, cc] != wp.uint8(0):
                best = step
        if best <= radius:
            break
    distance[b, r, c] = best


@wp.kernel
def dilate_from_rows(
    row_distance: wp.array3d(dtype=wp.int32),
    radius: int,
    value_of_squared_distance: wp.array(dtype=wp.int32),
    out: wp.array3d(dtype=wp.uint8),
):
    """Gradient dilation: the value at the Euclidean distance to the nearest edge pixel.

    The nearest edge over rows r - radius .. r + radius is min(dr^2 + h^2) with h
    the in-row distance of :func:`nearest_edge_in_row`: two passes of 2 radius + 1
    reads each instead of a (2 radius + 1)^2 window.
    """
    b, r, c = wp.tid()
    rows = row_distance.shape[1]
    best = radius * radius + 1
    for k in range(2 * radius + 1):
        rr = r + k - radius
        if rr >= 0 and rr < rows:
            h = row_distance[b, rr, c]
            if h <= radius:
                best = wp.min(best, (k - radius) * (k - radius) + h * h)
    value = int(0)
    if best <= radius * radius:
        value = value_of_squared_distance[best]
    out[b, r, c] = wp.uint8(value)


def dilation_values(radius_px: int, floor_value: int) -> np.ndarray:
    """Template value by squared pixel distance to the nearest edge, ``(radius^2 + 1,)`` int32.

    Table I: 255 on the edge, falling linearly to ``floor_value`` at
    ``radius_px``; 0 beyond.
    """
    d = np.sqrt(np.arange(radius_px * radius_px + 1))
    return np.rint(255.0 - (255.0 - floor_value) * d / radius_px).astype(np.int32)


def warp_device(name: str) -> wp.context.Device:
    """The Warp device called ``name`` ("cpu", "cuda:0"), or a ValueError listing those present."""
    wp.init()
    present = [str(d) for d in wp.get_devices()]
    if name not in present and not (name == "cuda" and wp.get_cuda_device_count()):
        raise ValueError(f"Warp device {name!r} is not available here; devices: {', '.join(present)}")
    device = wp.get_device(name)
    if device.is_cpu and not wp.is_cpu_available():
        raise ValueError("this Warp build has no CPU compiler; use a cuda device")
    return device


def face_kinds(model: BuildingModel) -> np.ndarray:
    """(F,) int32 kind index of every triangle; IfcWallStandardCase counts as IfcWall."""
    _, index = np.unique(model.element_kinds(), return_inverse=True)
    return index.astype(np.int32)[model.face_element]


def view_rays(camera_matrix: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width, 3) unit camera-frame rays through every pixel centre of a pinhole view."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = panorama.pixels2rays(np.stack([u.ravel(), v.ravel()], axis=1), camera_matrix)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(height, width, 3)


class RayCaster:
    """A model uploaded to one Warp device, with the kernels above as methods.

    The model is shifted to a local origin on upload so that float32 keeps
    millimetres in georeferenced coordinates; positions stay in model
    coordinates at the interface. Coincident faces of two elements are moved
    apart first (:func:`separate_coincident_faces`), so that templates and
    simulated frames see the same element in front, without noise.
    """

    def __init__(self, model: BuildingModel, *, device: str = "cpu", max_range_m: float = 100.0):
        self.device = warp_device(device)
        self.model = model
        self.max_range = float(max_range_m)
        self.origin = np.floor(model.vertices.min(axis=0))
        separated = separate_coincident_faces(model)
        local = separated.vertices - self.origin
        normal, offset = face_planes(local, separated.faces.astype(np.int64))
        with wp.ScopedDevice(self.device):
            self.mesh = wp.Mesh(
                points=wp.array(local.astype(np.float32), dtype=wp.vec3),
                indices=wp.array(separated.faces.astype(np.int32).ravel(), dtype=wp.int32),
            )
            self.face_normal = wp.array(normal.astype(np.float32), dtype=wp.vec3)
            self.face_offset = wp.array(offset.astype(np.float32), dtype=wp.float32)
            self.face_kind = wp.array(face_kinds(model), dtype=wp.int32)
        self.threads = parallel.usable_cpus() if self.device.is_cpu else 1

    def cast(self, origins: wp.array, rotations: wp.array, local_rays: wp.array) -> tuple[wp.array, wp.array]:
        """Face id (-1: miss) and distance of every ray, each (B, h, w)."""
        shape = (origins.shape[0],) + tuple(local_rays.shape)
        face = wp.empty(shape, dtype=wp.int32, device=self.device)
        depth = wp.empty(shape, dtype=wp.float32, device=self.device)
        wp.launch(
            cast_rays,
            dim=shape,
            inputs=[self.mesh.id, origins, rotations, local_rays, self.max_range],
            outputs=[face, depth],
            device=self.device,
        )
        return face, depth

    def edges(
        self,
        face: wp.array,
        depth: wp.array,
        origins: wp.array,
        rotations: wp.array,
        local_rays: wp.array,
        *,
        config: MapConfig,
        wrap_columns: bool,
    ) -> wp.array:
        """(B, h, w) uint8 edge mask (1 on an edge) from :meth:`cast` output."""
        edges = wp.empty(face.shape, dtype=wp.uint8, device=self.device)
        wp.launch(
            detect_edges,
            dim=face.shape,
            inputs=[
                face,
                depth,
                origins,
                rotations,
                local_rays,
                self.face_normal,
                self.face_offset,
                self.face_kind,
                math.cos(math.radians(config.edge_normal_angle_deg)),
                config.edge_plane_gap_m,
                int(wrap_columns),
            ],
            outputs=[edges],
            device=self.device,
        )
        return edges

    def dilate(self, edges: wp.array, *, config: MapConfig, wrap_columns: bool) -> wp.array:
        """(B, h, w) uint8 gradient-dilated edges (Table I)."""
        radius = config.dilation_px
        row_distance = wp.empty(edges.shape, dtype=wp.int32, device=self.device)
        wp.launch(
            nearest_edge_in_row,
            dim=edges.shape,
            inputs=[edges, radius, int(wrap_columns)],
            outputs=[row_distance],
            device=self.device,
        )
        values = wp.array(dilation_values(radius, config.dilation_floor), dtype=wp.int32, device=self.device)
        out = wp.empty(edges.shape, dtype=wp.uint8, device=self.device)
        wp.launch(
            dilate_from_rows,
            dim=edges.shape,
            inputs=[row_distance, radius, values],
            outputs=[out],
            device=self.device,
        )
        return out

    def map_batch(self, fn, count: int) -> list:
        """Runs ``fn(slice)`` over the batch split; on the CPU in parallel threads (:func:`fleet.parallel.run_split`)."""
        return parallel.run_split(fn, count, threads=self.threads)


class PanoramaRenderer:
    """Edge panoramas and dilated templates of a model at floor positions.

    Args:
        model: the building.
        cylinder: the map's panorama cylinder.
        camera_height_m: optical centre above the storey floor.
        config: edge and dilation parameters.
        device: a Warp device, ``"cpu"`` or ``"cuda:N"``.
    """

    def __init__(
        self,
        model: BuildingModel,
        cylinder: panorama.Cylinder,
        *,
        camera_height_m: float,
        config: MapConfig,
        device: str = "cpu",
    ):
        self.caster = RayCaster(model, device=device, max_range_m=config.max_range_m)
        self.cylinder = cylinder
        self.config = config
        self.eye_z = model.floor_z + camera_height_m
        dev = self.caster.device
        self.local_rays = wp.array(
            panorama.cylinder_directions(cylinder).astype(np.float32), dtype=wp.vec3, device=dev
        )

    @property
    def device(self) -> str:
        return str(self.caster.device)

    def _views(self, positions: np.ndarray) -> tuple[wp.array, wp.array]:
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        eyes = np.column_stack([positions, np.full(len(positions), self.eye_z)]) - self.caster.origin
        identity = np.broadcast_to(np.eye(3, dtype=np.float32), (len(positions), 3, 3))
        dev = self.caster.device
        return (
            wp.array(eyes.astype(np.float32), dtype=wp.vec3, device=dev),
            wp.array(np.ascontiguousarray(identity), dtype=wp.mat33, device=dev),
        )

    def _render(self, positions: np.ndarray, *, dilate: bool) -> np.ndarray:
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)

        def render_part(part: slice) -> np.ndarray:
            origins, rotations = self._views(positions[part])
            face, depth = self.caster.cast(origins, rotations, self.local_rays)
            edges = self.caster.edges(
                face, depth, origins, rotations, self.local_rays, config=self.config, wrap_columns=True
            )
            if dilate:
                edges = self.caster.dilate(edges, config=self.config, wrap_columns=True)
            return edges.numpy()

        if len(positions) == 0:
            return np.zeros((0,) + self.cylinder.shape, np.uint8)
        return np.concatenate(self.caster.map_batch(render_part, len(positions)))

    def edges(self, positions: np.ndarray) -> np.ndarray:
        """(B, 2) floor positions -> (B, H, W) uint8 edge masks (1 on an edge)."""
        return self._render(positions, dilate=False)

    def templates(self, positions: np.ndarray) -> np.ndarray:
        """(B, 2) floor positions -> (B, H, W) uint8 gradient-dilated templates."""
        return self._render(positions, dilate=True)

    def surfaces(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 2) positions -> face ids (-1 miss) and ray distances, each (B, H, W)."""
        origins, rotations = self._views(positions)
        face, depth = self.caster.cast(origins, rotations, self.local_rays)
        return face.numpy(), depth.numpy()


def render_view_edges(
    caster: RayCaster,
    position: np.ndarray,
    rotation: np.ndarray,
    camera_matrix: np.ndarray,
    width: int,
    height: int,
    *,
    config: MapConfig,
) -> np.ndarray:
    """Edge mask (height, width) of a pinhole view through the same kernels.

    Args:
        position: (3,) optical centre in model coordinates.
        rotation: (3, 3) camera -> world (see :func:`fleet.panorama.camera_rotation`).
        camera_matrix: (3, 3) intrinsics.
    """
    dev = caster.device
    origins = wp.array((np.asarray(position, np.float64) - caster.origin)[None].astype(np.float32), dtype=wp.vec3, device=dev)
    rotations = wp.array(np.asarray(rotation, np.float32)[None], dtype=wp.mat33, device=dev)
    local = wp.array(view_rays(camera_matrix, width, height).astype(np.float32), dtype=wp.vec3, device=dev)
    face, depth = caster.cast(origins, rotations, local)
    return caster.edges(face, depth, origins, rotations, local, config=config, wrap_columns=False).numpy()[0]
