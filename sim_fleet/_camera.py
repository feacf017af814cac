"""A simulated camera: shaded grayscale pinhole images of a building model, ray-cast with Warp.

Good enough for Canny to find the same structure a real camera's frame shows:
every element has its own albedo (by kind, varied per element), a sun-like
directional light and a headlight shade the surfaces, distance dims them a
little, optional floor tile joints add the clutter edges a real floor has, and
Gaussian noise is added. The joints are off by default: 0.6 m tiles put so many
edges on the floor that global matching failed on them (see the matcher issue). Queries made from these images go
through the same edge path (:func:`robot_agent.edge_query`) as real frames.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import warp as wp

from fleet import panorama
from map_builder import BuildingModel, RayCaster
from map_builder._render import view_rays

# Base albedo by element kind (lower case, without the Ifc prefix); others get DEFAULT_ALBEDO.
ALBEDO = {
    "wall": 0.78, "wallstandardcase": 0.78, "floor": 0.42, "slab": 0.42, "ceiling": 0.9, "covering": 0.6,
    "door": 0.5, "window": 0.3, "pillar": 0.72, "column": 0.72, "beam": 0.85, "furniture": 0.55,
    "furnishingelement": 0.55, "stairflight": 0.5, "railing": 0.35, "member": 0.5,
}
DEFAULT_ALBEDO = 0.6
MISS_VALUE = 0.95  # what a ray that hits nothing sees (sky through a window, a bright outside)


@wp.func
def on_joint(coordinate: float, spacing: float, width: float):
    """True within ``width`` of a multiple of ``spacing``."""
    phase = coordinate / spacing - wp.floor(coordinate / spacing)
    return phase * spacing < width or (1.0 - phase) * spacing < width


@wp.kernel
def shade_views(
    face: wp.array3d(dtype=wp.int32),
    depth: wp.array3d(dtype=wp.float32),
    origins: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    local_rays: wp.array2d(dtype=wp.vec3),
    face_normal: wp.array(dtype=wp.vec3),
    face_albedo: wp.array(dtype=wp.float32),
    light: wp.vec3,
    floor_z: float,
    tile_m: float,
    joint_m: float,
    noise_std: float,
    seed: int,
    image: wp.array3d(dtype=wp.uint8),
):
    b, r, c = wp.tid()
    f = face[b, r, c]
    value = float(MISS_VALUE)
    if f >= 0:
        direction = rotations[b] * local_rays[r, c]
        normal = face_normal[f]
        if wp.dot(normal, direction) > 0.0:
            normal = -normal  # the side the camera sees
        sun = wp.max(wp.dot(normal, -light), 0.0)
        head = wp.abs(wp.dot(normal, direction))
        fade = 1.0 / (1.0 + 0.02 * depth[b, r, c])
        albedo = face_albedo[f]
        if tile_m > 0.0 and wp.abs(normal[2]) > 0.9:
            # Floor tiles: their joints are edges a real camera sees and the templates do not have.
            hit = origins[b] + depth[b, r, c] * direction
            if wp.abs(hit[2] - floor_z) < 0.02:
                if on_joint(hit[0], tile_m, joint_m) or on_joint(hit[1], tile_m, joint_m):
                    albedo = albedo * 0.7
        value = albedo * (0.25 + 0.45 * sun + 0.3 * head) * (0.6 + 0.4 * fade)
    state = wp.rand_init(seed, (b * image.shape[1] + r) * image.shape[2] + c)
    value = value * 255.0 + noise_std * wp.randn(state)
    image[b, r, c] = wp.uint8(wp.clamp(value, 0.0, 255.0))


def element_albedo(model: BuildingModel) -> np.ndarray:
    """(F,) float32 albedo of every triangle: its kind's, varied by +-0.12 per element."""
    values = []
    for element in model.elements:
        kind = element.kind.lower().removeprefix("ifc")
        jitter = int(hashlib.sha1(f"{element.kind}/{element.name}".encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
        values.append(np.clip(ALBEDO.get(kind, DEFAULT_ALBEDO) + 0.24 * (jitter - 0.5), 0.05, 1.0))
    return np.asarray(values, np.float32)[model.face_element]


class SimCamera:
    """Renders a pinhole camera's grayscale frames of a model.

    Args:
        model: the building.
        width, height, camera_matrix: the camera (undistorted pinhole).
        mount_height_m: optical centre above the storey floor.
        noise_std: Gaussian noise in grey levels.
        tile_m: floor tile size (default 0: a plain floor); joints are ``joint_m`` wide.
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
        noise_std: float = 2.0,
        tile_m: float = 0.0,
        joint_m: float = 0.01,
        device: str = "cpu",
    ):
        self.caster = RayCaster(model, device=device)
        self.width, self.height = width, height
        self.eye_z = model.floor_z + mount_height_m
        self.floor_z = float(model.floor_z)
        self.tile_m, self.joint_m = float(tile_m), float(joint_m)
        self.noise_std = float(noise_std)
        dev = self.caster.device
        self.face_albedo = wp.array(element_albedo(model), dtype=wp.float32, device=dev)
        self.local_rays = wp.array(view_rays(camera_matrix, width, height).astype(np.float32), dtype=wp.vec3,
                                   device=dev)
        light = np.array([0.45, 0.3, -0.84])
        self.light = wp.vec3(*(light / np.linalg.norm(light)))

    def render(self, poses: np.ndarray, *, pitch_rad: float = 0.0, seed: int = 0) -> np.ndarray:
        """(B, 3) poses ``(x, y, camera yaw)`` -> (B, height, width) uint8 frames."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        dev = self.caster.device
        eyes = np.column_stack([poses[:, :2], np.full(len(poses), self.eye_z)]) - self.caster.origin
        rotations = np.stack([panorama.camera_rotation(yaw, pitch_rad) for yaw in poses[:, 2]]).astype(np.float32)
        origins = wp.array(eyes.astype(np.float32), dtype=wp.vec3, device=dev)
        rotations = wp.array(rotations, dtype=wp.mat33, device=dev)
        face, depth = self.caster.cast(origins, rotations, self.local_rays)
        image = wp.empty(face.shape, dtype=wp.uint8, device=dev)
        wp.launch(
            shade_views,
            dim=face.shape,
            inputs=[face, depth, origins, rotations, self.local_rays, self.caster.face_normal, self.face_albedo,
                    self.light, self.floor_z - float(self.caster.origin[2]), self.tile_m, self.joint_m,
                    self.noise_std, int(seed)],
            outputs=[image],
            device=dev,
        )
        return image.numpy()


def reference_camera_matrix(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) intrinsics of the configured reference camera."""
    return panorama.intrinsics(width, height, math.radians(hfov_deg))


def map_camera(db, *, device: str = "cpu"):
    """The camera a map was built for and a :class:`SimCamera` of its model: ``(Camera, SimCamera)``.

    The camera is the map's reference camera without distortion, mounted at the map's
    camera height; the simulated one renders the map's own ``model.glb``.
    """
    from fleet.mapdb import MODEL_FILE
    from map_builder import load_mesh
    from robot_agent import Camera

    meta = db.meta["camera"]
    width, height = int(meta["width"]), int(meta["height"])
    matrix = reference_camera_matrix(width, height, float(meta["hfov_deg"]))
    model = load_mesh(db.path / MODEL_FILE, floor_z=float(db.meta["model"]["floor_z_m"]))
    sim = SimCamera(model, width=width, height=height, camera_matrix=matrix,
                    mount_height_m=float(meta["mount_height_m"]), device=device)
    return Camera(width, height, matrix, np.zeros(5)), sim
