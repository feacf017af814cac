"""A simulated camera: grayscale pinhole frames of a building model and its clutter, ray-cast with Warp.

What a real camera's frame has and the map's templates do not, so that Canny
sees roughly what it would see on a robot:

* **Shading**: every element has its own albedo (by kind, varied per element);
  a sun-like directional light, a headlight and a grid of ceiling lights (each
  with a cone and distance falloff, blended smoothly so the grid leaves no
  seams) light the surfaces; the lit ceiling panels are visible.
* **Textures** (procedural, seeded per element, in world coordinates): paint
  blotches and grain on walls, pillars, doors and furniture; posters and
  skirting boards on walls; floor tiles with their joints, and speckle. Each is
  filtered by the pixel's footprint (it fades out before it would alias), so a
  far floor is smooth, a near one shows its joints, at any resolution.
* **A reflective floor**: a second ray from every floor pixel, mirrored, its
  shade blended in by Schlick's Fresnel term (stronger at grazing angles: the
  far floor mirrors the walls, as the paper's Fig. 6(a) shows).
* **Clutter not in the map** (:mod:`sim_fleet._clutter`): people and carts as
  analytic cylinders and boxes, intersected in the same kernel, occluding the
  building and mirrored in the floor.
* **The sensor**: auto exposure (the frame's mean brought to a target grey)
  with a per-frame gain jitter (exposure changes), vignetting, motion blur
  along the robot's motion within the exposure (from the velocities passed to
  :meth:`SimCamera.render`, depth-aware: each pixel is averaged along its own
  image motion), shot and read noise, a gamma curve, optional supersampling.

Everything is in :class:`~sim_fleet._camera_options.SimCameraOptions`; its
:data:`~sim_fleet._camera_options.PRESETS` name ``plain`` (the old look: albedo, sun,
headlight, Gaussian noise) and ``realistic`` (all of the above). :func:`map_camera`,
which ``vgm eval``, the drive simulator, the demo and the load test use, gives the
default preset and no clutter unless asked. Two kernel launches per batch (the scene,
:func:`sim_fleet._shading.render_views`; the sensor, :func:`sim_fleet._sensor.finish_views`;
with auto exposure :func:`~sim_fleet._sensor.row_sums` between them), on the CPU one per
core's share of the batch. This module holds the host side: the model's per-element
albedo, materials and boxes, and the batching.
Queries made from these images go through the same edge path
(:func:`robot_agent.edge_query`) as real frames.

``python bench/sim_camera.py --map DIR`` compares presets on a map (the 2.5 %
rule's pass rate, narrowed and global errors) and draws a strip of frames and
their Canny edges.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from fleet import panorama
from map_builder import BuildingModel, RayCaster, view_rays

from ._camera_options import SimCameraOptions, camera_options
from ._clutter import SHAPE_DTYPE, Clutter
from ._sensor import Sensor, finish_views, row_sums
from ._shading import CEILING, MATERIAL, OTHER, Faces, Look, Shape, render_views

# Base albedo by element kind (lower case, without the Ifc prefix); others get DEFAULT_ALBEDO.
ALBEDO = {
    "wall": 0.78, "wallstandardcase": 0.78, "floor": 0.42, "slab": 0.42, "ceiling": 0.9, "covering": 0.6,
    "door": 0.5, "window": 0.3, "pillar": 0.72, "column": 0.72, "beam": 0.85, "furniture": 0.55,
    "furnishingelement": 0.55, "stairflight": 0.5, "railing": 0.35, "member": 0.5,
}
DEFAULT_ALBEDO = 0.6


def copy_options(options: SimCameraOptions, struct_type):
    """A ``struct_type`` (a Warp struct) with the fields that :class:`SimCameraOptions` also has filled in."""
    struct = struct_type()
    for name, var in struct_type.vars.items():
        if hasattr(options, name):
            value = getattr(options, name)
            setattr(struct, name, int(value) if var.type is wp.int32 else float(value))
    return struct


def _element_hash(element) -> float:
    return int(hashlib.sha1(f"{element.kind}/{element.name}".encode()).hexdigest()[:8], 16) / 0xFFFFFFFF


def element_albedo(model: BuildingModel) -> np.ndarray:
    """(F,) float32 albedo of every triangle: its kind's, varied by +-0.12 per element."""
    values = []
    for element in model.elements:
        kind = element.kind.lower().removeprefix("ifc")
        values.append(np.clip(ALBEDO.get(kind, DEFAULT_ALBEDO) + 0.24 * (_element_hash(element) - 0.5), 0.05, 1.0))
    return np.asarray(values, np.float32)[model.face_element]


def element_materials(model: BuildingModel) -> tuple[np.ndarray, np.ndarray]:
    """(F,) int32 material class and (F,) int32 texture seed of every triangle (one seed per element)."""
    materials = [MATERIAL.get(e.kind.lower().removeprefix("ifc"), OTHER) for e in model.elements]
    seeds = [int(_element_hash(e) * 0x7FFFFFFF) for e in model.elements]
    return (np.asarray(materials, np.int32)[model.face_element], np.asarray(seeds, np.int32)[model.face_element])


def element_boxes(model: BuildingModel) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) lower and upper corner of every triangle's element's bounding box (model coordinates)."""
    count = len(model.elements)
    corners = model.vertices[model.faces]  # (F, 3, 3)
    lower = np.full((count, 3), np.inf)
    upper = np.full((count, 3), -np.inf)
    np.minimum.at(lower, model.face_element, corners.min(axis=1))
    np.maximum.at(upper, model.face_element, corners.max(axis=1))
    return lower[model.face_element], upper[model.face_element]


def ceiling_height(model: BuildingModel) -> float:
    """Height above the floor of the ceiling lights: the lowest ceiling underside, else the model's top."""
    kinds = np.array([MATERIAL.get(e.kind.lower().removeprefix("ifc"), OTHER) for e in model.elements])
    faces = np.flatnonzero(kinds[model.face_element] == CEILING)
    top = float(model.vertices[:, 2].max())
    if len(faces):
        z = model.vertices[model.faces[faces]][:, :, 2].mean(axis=1)
        z = z[z > model.floor_z + 1.0]
        if len(z):
            top = float(np.min(z))
    return top - float(model.floor_z)


@dataclass
class Frames:
    """Rendered frames and their ground truth.

    ``surface``: face id of the model (-1: nothing), or ``-2 - k`` for clutter
    shape ``shapes[b, k]`` (world coordinates; ``kind`` 0 is padding);
    ``mover[b, k]`` is that shape's index in the list passed to the renderer
    (-1: padding). ``depth`` is the ray length in metres; both at the output
    resolution (the middle sample when supersampled). ``gain`` is each frame's
    exposure gain.
    """

    images: np.ndarray
    depth: np.ndarray
    surface: np.ndarray
    shapes: np.ndarray
    mover: np.ndarray
    gain: np.ndarray

    def clutter_mask(self) -> np.ndarray:
        """(B, H, W) bool: pixels that see clutter."""
        return self.surface <= -2


class SimCamera:
    """Renders a pinhole camera's grayscale frames of a model, with optional clutter.

    Args:
        model: the building.
        width, height, camera_matrix: the camera (undistorted pinhole).
        mount_height_m: optical centre above the storey floor.
        options: a :class:`SimCameraOptions` or a preset name (default ``realistic``, the default preset).
        clutter: people and carts (:class:`sim_fleet._clutter.Clutter`) drawn at the render time.
        device: Warp device.
    """

    def __init__(
        self,
        model: BuildingModel,
        *,
        width: int,
        height: int,
        camera_matrix: np.ndarray,
        mount_height_m: float,
        options: SimCameraOptions | str | None = None,
        clutter: Clutter | None = None,
        device: str = "cpu",
    ):
        self.options = camera_options(options)
        if self.options.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.options.supersample}")
        self.caster = RayCaster(model, device=device)
        self.clutter = clutter
        self.width, self.height = width, height
        self.camera_matrix = np.asarray(camera_matrix, np.float64)
        self.eye_z = model.floor_z + mount_height_m
        self.floor_z = float(model.floor_z)
        dev = self.caster.device
        materials, seeds = element_materials(model)
        lower, upper = element_boxes(model)
        self.faces = Faces()
        self.faces.normal = self.caster.face_normal
        self.faces.albedo = wp.array(element_albedo(model), dtype=wp.float32, device=dev)
        self.faces.material = wp.array(materials, dtype=wp.int32, device=dev)
        self.faces.seed = wp.array(seeds, dtype=wp.int32, device=dev)
        self.faces.lower, self.faces.upper = (wp.array((c - self.caster.origin).astype(np.float32), dtype=wp.vec3,
                                                       device=dev) for c in (lower, upper))
        ss = self.options.supersample
        self.render_matrix = self.camera_matrix.copy()
        self.render_matrix[:2, :2] *= ss
        self.render_matrix[:2, 2] = (self.render_matrix[:2, 2] + 0.5) * ss - 0.5
        self.local_rays = wp.array(view_rays(self.render_matrix, width * ss, height * ss).astype(np.float32),
                                   dtype=wp.vec3, device=dev)
        light = np.array([0.45, 0.3, -0.84])
        self.light = light / np.linalg.norm(light)
        self.light_height_m = ceiling_height(model) - 0.01
        self.look = self._look()
        self.sensor = self._sensor()

    def _look(self) -> Look:
        look = copy_options(self.options, Look)
        look.sun_dir = wp.vec3(*self.light)
        local_floor = self.floor_z - float(self.caster.origin[2])
        look.floor_z = local_floor
        look.light_z = local_floor + self.light_height_m
        look.pixel_angle = 1.0 / float(self.render_matrix[0, 0])
        look.max_range = self.caster.max_range
        return look

    def _sensor(self) -> Sensor:
        sensor = copy_options(self.options, Sensor)
        k = self.render_matrix
        sensor.fx, sensor.fy, sensor.cx, sensor.cy = (float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
        return sensor

    def shapes_for(self, poses: np.ndarray, movers: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Per frame, the nearest ``max_shapes`` movers within range and the camera's horizontal field
        of view (the floor's mirror rays keep their azimuth), padded: ``(records (B, S), index (B, S))``."""
        o = self.options
        # Half the horizontal field of view, and a margin for pitch.
        half_fov = math.atan2(max(self.width - self.camera_matrix[0, 2], self.camera_matrix[0, 2]),
                              self.camera_matrix[0, 0]) + math.radians(10.0)
        picked = []
        for pose, shapes in zip(poses, movers):
            if len(shapes) == 0:
                picked.append(np.zeros(0, np.int64))
                continue
            dx, dy = shapes["centre"][:, 0] - pose[0], shapes["centre"][:, 1] - pose[1]
            dist = np.hypot(dx, dy)
            reach = np.hypot(shapes["size"][:, 0], shapes["size"][:, 1])
            off_axis = np.abs(panorama.wrap_angle(np.arctan2(dy, dx) - pose[2]))
            seen = off_axis <= half_fov + np.arcsin(np.clip(reach / np.maximum(dist, 1e-6), 0.0, 1.0))
            near = np.flatnonzero((dist < o.clutter_range_m) & seen)
            picked.append(near[np.argsort(dist[near], kind="stable")][: o.max_shapes])
        count = max([1] + [len(p) for p in picked])
        records = np.zeros((len(poses), count), SHAPE_DTYPE)
        index = np.full((len(poses), count), -1, np.int64)
        for b, (shapes, p) in enumerate(zip(movers, picked)):
            records[b, : len(p)] = shapes[p]
            index[b, : len(p)] = p
        return records, index

    def render(self, poses: np.ndarray, *, pitch_rad: float = 0.0, seed: int = 0, t=0.0, velocities=None,
               shapes=None) -> np.ndarray:
        """(B, 3) poses ``(x, y, camera yaw)`` -> (B, height, width) uint8 frames; see :meth:`render_frames`."""
        return self.render_frames(poses, pitch_rad=pitch_rad, seed=seed, t=t, velocities=velocities,
                                  shapes=shapes).images

    def render_frames(self, poses: np.ndarray, *, pitch_rad: float = 0.0, seed: int = 0, t=0.0, velocities=None,
                      shapes=None) -> Frames:
        """Frames and their ground truth.

        Args:
            poses: (B, 3) ``(x, y, camera yaw)``.
            seed: noise and exposure jitter (frames are a deterministic function of all arguments).
            t: time (s) of the clutter, one for all frames or (B,).
            velocities: (B, 3) ``(forward, left, yaw rate)`` in the camera's heading frame (m/s, rad/s)
                during the exposure, for motion blur; ``None``: still.
            shapes: extra clutter records (:data:`sim_fleet._clutter.SHAPE_DTYPE`, world
                coordinates), one array for all frames or a list of one per frame (other robots:
                :func:`sim_fleet._clutter.robot_shapes`).
        """
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        count = len(poses)
        o = self.options
        times = np.broadcast_to(np.asarray(t, np.float64), (count,))
        if velocities is None:
            velocities = np.zeros((count, 3))
        velocities = np.asarray(velocities, np.float64).reshape(count, 3)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        world_velocity = np.column_stack([c * velocities[:, 0] - s * velocities[:, 1],
                                          s * velocities[:, 0] + c * velocities[:, 1], velocities[:, 2]])
        movers = self._movers(times, count, shapes)
        eyes = np.column_stack([poses[:, :2], np.full(count, self.eye_z)])
        records, mover_index = self.shapes_for(poses, movers)
        records["centre"] -= self.caster.origin.astype(np.float32)
        rotations = np.stack([panorama.camera_rotation(yaw, pitch_rad) for yaw in poses[:, 2]]).astype(np.float32)
        rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, 0x5CA3])
        jitter = np.exp(o.gain_jitter * rng.standard_normal(count)) if o.gain_jitter > 0 else np.ones(count)
        frame_seed = rng.integers(0, 2**31 - 1, count, dtype=np.int64).astype(np.int32)
        dev = self.caster.device
        ss = o.supersample

        def render_part(part: slice):
            n = int(part.stop - part.start)
            origins = wp.array((eyes[part] - self.caster.origin).astype(np.float32), dtype=wp.vec3, device=dev)
            rot = wp.array(rotations[part], dtype=wp.mat33, device=dev)
            shape_array = wp.array(np.ascontiguousarray(records[part]), dtype=Shape, device=dev)
            big = (n, self.height * ss, self.width * ss)
            radiance = wp.empty(big, dtype=wp.float32, device=dev)
            depth = wp.empty(big, dtype=wp.float32, device=dev)
            surface = wp.empty(big, dtype=wp.int32, device=dev)
            wp.launch(render_views, dim=big,
                      inputs=[self.caster.mesh.id, origins, rot, self.local_rays, self.faces, shape_array, self.look],
                      outputs=[radiance, depth, surface], device=dev)
            gain = jitter[part].copy()
            if o.auto_exposure > 0:
                sums = wp.empty(big[:2], dtype=wp.float32, device=dev)
                wp.launch(row_sums, dim=big[:2], inputs=[radiance], outputs=[sums], device=dev)
                mean = sums.numpy().astype(np.float64).mean(axis=1) / float(big[2])
                gain *= np.clip(o.auto_exposure / 255.0 / np.maximum(mean, 1e-3), 0.25, 4.0)
            image = wp.empty((n, self.height, self.width), dtype=wp.uint8, device=dev)
            wp.launch(finish_views, dim=image.shape,
                      inputs=[radiance, depth, origins, rot, self.local_rays,
                              wp.array(world_velocity[part].astype(np.float32), dtype=wp.vec3, device=dev),
                              wp.array(gain.astype(np.float32), dtype=wp.float32, device=dev),
                              wp.array(frame_seed[part], dtype=wp.int32, device=dev), self.sensor],
                      outputs=[image], device=dev)
            middle = slice(ss // 2, None, ss)
            return (image.numpy(), depth.numpy()[:, middle, middle], surface.numpy()[:, middle, middle],
                    gain.astype(np.float32))

        if count == 0:
            empty = np.zeros((0, self.height, self.width))
            return Frames(empty.astype(np.uint8), empty.astype(np.float32), empty.astype(np.int32),
                          records, mover_index, np.zeros(0, np.float32))
        parts = self.caster.map_batch(render_part, count)
        records["centre"] += self.caster.origin.astype(np.float32)
        images, depth, surface, gain = (np.concatenate(a) for a in zip(*parts))
        return Frames(images, depth, surface, records, mover_index, gain)

    def _movers(self, times: np.ndarray, count: int, shapes) -> list[np.ndarray]:
        """Each frame's clutter records: the clutter at its time, then the extra shapes."""
        if shapes is None:
            extra = [np.zeros(0, SHAPE_DTYPE)] * count
        elif isinstance(shapes, np.ndarray):
            extra = [shapes] * count
        else:
            extra = list(shapes)
            if len(extra) != count:
                raise ValueError(f"shapes: {len(extra)} lists for {count} frames")
        if self.clutter is None or len(self.clutter) == 0:
            return extra
        cache: dict[float, np.ndarray] = {}
        movers = []
        for when, more in zip(times, extra):
            if when not in cache:
                cache[when] = self.clutter.shapes(float(when))
            movers.append(np.concatenate([cache[when], more]) if len(more) else cache[when])
        return movers


def reference_camera_matrix(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) intrinsics of the configured reference camera."""
    return panorama.intrinsics(width, height, math.radians(hfov_deg))


def map_camera(db, *, device: str = "cpu", options: SimCameraOptions | str | None = None, clutter=None,
               scene=None):
    """The camera a map was built for and a :class:`SimCamera` of its model: ``(Camera, SimCamera)``.

    The camera is the map's reference camera without distortion, mounted at the map's
    camera height; the simulated one renders the map's own ``model.glb`` (or ``scene``, a mesh
    file in the map's coordinates: the building as it is now, furniture moved) with ``options``
    (default: the default preset, ``realistic``) and ``clutter`` (a :class:`Clutter`, or
    ``(people, carts)`` to make one on the map's floor; default none).
    """
    from fleet.mapdb import MODEL_FILE
    from map_builder import load_mesh
    from robot_agent import Camera

    meta = db.meta["camera"]
    width, height = int(meta["width"]), int(meta["height"])
    matrix = reference_camera_matrix(width, height, float(meta["hfov_deg"]))
    floor_z = float(db.meta["model"]["floor_z_m"])
    model = load_mesh(scene if scene is not None else db.path / MODEL_FILE, floor_z=floor_z)
    if isinstance(clutter, tuple):
        people, carts = clutter
        clutter = Clutter(db.occupancy, people=people, carts=carts, floor_z=floor_z)
    sim = SimCamera(model, width=width, height=height, camera_matrix=matrix,
                    mount_height_m=float(meta["mount_height_m"]), options=options, clutter=clutter, device=device)
    return Camera(width, height, matrix, np.zeros(5)), sim

