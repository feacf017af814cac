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

Everything is in :class:`SimCameraOptions`; :data:`PRESETS` names ``plain`` (the
old look: albedo, sun, headlight, Gaussian noise) and ``realistic`` (all of the
above). :func:`map_camera`, which ``vgm eval``, the drive simulator, the demo and
the load test use, gives :data:`DEFAULT_PRESET` and no clutter unless asked. Two
kernel launches per batch (:func:`render_views`, :func:`finish_views`; with auto
exposure :func:`row_sums` between them), on the CPU one per core's share of the batch.
Queries made from these images go through the same edge path
(:func:`robot_agent.edge_query`) as real frames.

``python bench/sim_camera.py --map DIR`` compares presets on a map (the 2.5 %
rule's pass rate, narrowed and global errors) and draws a strip of frames and
their Canny edges.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from fleet import panorama
from map_builder import BuildingModel, RayCaster
from map_builder._render import view_rays

from ._clutter import SHAPE_DTYPE, Clutter

# Base albedo by element kind (lower case, without the Ifc prefix); others get DEFAULT_ALBEDO.
ALBEDO = {
    "wall": 0.78, "wallstandardcase": 0.78, "floor": 0.42, "slab": 0.42, "ceiling": 0.9, "covering": 0.6,
    "door": 0.5, "window": 0.3, "pillar": 0.72, "column": 0.72, "beam": 0.85, "furniture": 0.55,
    "furnishingelement": 0.55, "stairflight": 0.5, "railing": 0.35, "member": 0.5,
}
DEFAULT_ALBEDO = 0.6
MISS_VALUE = 0.95  # what a ray that hits nothing sees (sky through a window, a bright outside)

# Material classes of the shading kernel: which textures an element gets.
OTHER, PAINT, WALL, FLOOR, CEILING, DOOR, WINDOW, FURNITURE = range(8)
MATERIAL = {
    "wall": WALL, "wallstandardcase": WALL, "floor": FLOOR, "slab": FLOOR, "ceiling": CEILING, "covering": PAINT,
    "door": DOOR, "window": WINDOW, "pillar": PAINT, "column": PAINT, "beam": PAINT, "member": PAINT,
    "railing": PAINT, "stairflight": PAINT, "furniture": FURNITURE, "furnishingelement": FURNITURE,
}
MISS = -1  # surface id of a ray that hit nothing; clutter shape k is -2 - k


@dataclass(frozen=True)
class SimCameraOptions:
    """How the simulated camera renders. Contrasts are relative albedo changes; lengths in metres.

    The defaults are the ``plain`` look; :data:`PRESETS` has ``realistic``.
    """

    # Shading: value = albedo * (ambient + sun * cos + headlight * cos + ceiling lights) * distance dimming.
    ambient: float = 0.25
    sun: float = 0.45
    headlight: float = 0.3
    distance_fade: float = 0.02  # dims by 1 / (1 + fade * depth) on 40 % of the value
    # Textures (0: off).
    paint: float = 0.0  # soft blotches on walls, pillars, doors and furniture
    paint_m: float = 0.7
    grain: float = 0.0  # fine grain on the same
    grain_m: float = 0.04
    poster_density: float = 0.0  # share of wall cells (``poster_cell_m`` along a wall) with a poster
    poster_cell_m: float = 2.5
    board_share: float = 0.3  # of those, notice boards with sheets of paper
    skirting_m: float = 0.0  # skirting board height on walls and pillars
    skirting_albedo: float = 0.3
    frame_m: float = 0.0  # width of the frame along a door's or window's sides and top (0: none)
    frame_shade: float = 0.6  # its albedo relative to the leaf or pane
    tile_m: float = 0.0  # floor tile size
    tile_contrast: float = 0.0  # per-tile albedo spread
    joint_m: float = 0.01  # tile joint width
    joint_dark: float = 0.3  # how much a joint darkens
    speckle: float = 0.0  # fine speckle on the floor
    speckle_m: float = 0.03
    ceiling_tile_m: float = 0.0  # suspended ceiling grid (0: a plain ceiling)
    ceiling_joint_dark: float = 0.3
    # Ceiling lights on a grid (0: none): power relative to the sun, falloff distance, visible panels.
    light_m: float = 0.0
    light_power: float = 0.6
    light_falloff_m: float = 2.5
    panel_m: float = 0.6
    panel_value: float = 1.6
    # Reflective floor: Schlick's r0 and a cap (0: matte).
    floor_reflectance: float = 0.0
    reflect_max: float = 0.35
    # Sensor.
    noise_std: float = 2.0  # read noise, grey levels
    shot_noise: float = 0.0  # shot noise variance per grey level of signal
    auto_exposure: float = 0.0  # target mean grey level (0: fixed gain 1)
    gain_jitter: float = 0.0  # log-normal spread of the per-frame gain (exposure changes)
    vignetting: float = 0.0  # brightness lost in the corners
    gamma: float = 1.0  # output = linear ** (1 / gamma)
    exposure_s: float = 0.0  # motion blur over this exposure, when render() gets velocities
    blur_samples: int = 5
    supersample: int = 1  # rays per pixel along each axis
    # Clutter looks are in sim_fleet._clutter; how many shapes a frame tests at most.
    max_shapes: int = 24
    clutter_range_m: float = 30.0

    def replace(self, **changes) -> "SimCameraOptions":
        return dataclasses.replace(self, **changes)


PRESETS = {
    # The old camera: per-element albedo, a sun and a headlight, 2 grey levels of noise.
    "plain": SimCameraOptions(),
    # Everything on at the strength of an ordinary office floor: painted walls with skirting, posters
    # and notice boards, framed doors and windows, light tiles with light grout, a polished floor,
    # ceiling lights, and a webcam's auto exposure, noise and blur. Tuned on the built-in floor
    # (docs/benchmarks.md): at 320 x 240 more than half the frames pass the 2.5 % rule (plain: a
    # quarter), narrowed matching is as accurate as on plain frames, right fixes score ~0.05 lower
    # (a score threshold cannot tell them from wrong ones: the agent judges fixes by p_right).
    "realistic": SimCameraOptions(
        ambient=0.2, sun=0.35, headlight=0.25,
        paint=0.06, grain=0.04, poster_density=0.5, poster_cell_m=2.0, skirting_m=0.08, skirting_albedo=0.32,
        frame_m=0.06, frame_shade=0.6,
        tile_m=0.6, tile_contrast=0.04, joint_dark=0.15, speckle=0.08, ceiling_tile_m=0.6, ceiling_joint_dark=0.2,
        light_m=3.6, light_power=0.8,
        floor_reflectance=0.04, reflect_max=0.3,
        noise_std=1.5, shot_noise=0.15, auto_exposure=105.0, gain_jitter=0.12, vignetting=0.25, gamma=1.6,
        exposure_s=0.02, blur_samples=4,
    ),
}
# A busier building: dark grout that Canny sees several metres away, more on the walls. Three quarters
# of the frames pass, but the extra edges cut every fix's score by ~0.15.
PRESETS["busy"] = PRESETS["realistic"].replace(joint_dark=0.5, poster_density=0.7)
DEFAULT_PRESET = "realistic"


def camera_options(preset: str | SimCameraOptions | None = None, **changes) -> SimCameraOptions:
    """A preset by name (``None``: :data:`DEFAULT_PRESET`) or given options, with ``changes`` applied."""
    if isinstance(preset, SimCameraOptions):
        options = preset
    else:
        name = DEFAULT_PRESET if preset is None else preset
        if name not in PRESETS:
            raise ValueError(f"unknown camera preset {name!r}; presets: {', '.join(PRESETS)}")
        options = PRESETS[name]
    return options.replace(**changes) if changes else options


@wp.struct
class Look:
    """Shading parameters of :func:`render_views` (see :class:`SimCameraOptions`)."""

    ambient: float
    sun: float
    headlight: float
    distance_fade: float
    sun_dir: wp.vec3
    floor_z: float
    pixel_angle: float
    max_range: float
    paint: float
    paint_m: float
    grain: float
    grain_m: float
    poster_density: float
    poster_cell_m: float
    board_share: float
    skirting_m: float
    skirting_albedo: float
    frame_m: float
    frame_shade: float
    tile_m: float
    tile_contrast: float
    joint_m: float
    joint_dark: float
    speckle: float
    speckle_m: float
    ceiling_tile_m: float
    ceiling_joint_dark: float
    light_m: float
    light_power: float
    light_falloff_m: float
    light_z: float
    panel_m: float
    panel_value: float
    floor_reflectance: float
    reflect_max: float


@wp.struct
class Sensor:
    """Sensor parameters of :func:`finish_views`; intrinsics at the rendered (supersampled) resolution."""

    fx: float
    fy: float
    cx: float
    cy: float
    supersample: int
    exposure_s: float
    blur_samples: int
    noise_std: float
    shot_noise: float
    vignetting: float
    gamma: float


@wp.struct
class Shape:
    """A clutter shape (:data:`sim_fleet._clutter.SHAPE_DTYPE`): base centre, size, heading, kind, albedo."""

    centre: wp.vec3
    size: wp.vec3
    axis: wp.vec2
    kind: wp.int32
    albedo: wp.vec3  # lower part, upper part, height of the change


@wp.struct
class Faces:
    """Per triangle of the model: plane normal, albedo, material class, texture seed, and the bounding
    box of its element (local coordinates), which door and window frames follow."""

    normal: wp.array(dtype=wp.vec3)
    albedo: wp.array(dtype=wp.float32)
    material: wp.array(dtype=wp.int32)
    seed: wp.array(dtype=wp.int32)
    lower: wp.array(dtype=wp.vec3)
    upper: wp.array(dtype=wp.vec3)


assert np.dtype(Shape.numpy_dtype()) == SHAPE_DTYPE, "sim_fleet._clutter.SHAPE_DTYPE must match the kernel's Shape"


@wp.struct
class Hit:
    surface: wp.int32  # face id, MISS, or -2 - shape index
    t: float
    normal: wp.vec3


@wp.func
def hit_cylinder(s: Shape, o: wp.vec3, d: wp.vec3, best: Hit, index: int) -> Hit:
    """``best`` or the nearer hit on a vertical cylinder (side and top) in front of ``o``."""
    ox = o[0] - s.centre[0]
    oy = o[1] - s.centre[1]
    oz = o[2] - s.centre[2]
    r = s.size[0]
    a = d[0] * d[0] + d[1] * d[1]
    b = ox * d[0] + oy * d[1]
    c = ox * ox + oy * oy - r * r
    out = best
    if a > 1.0e-12:
        disc = b * b - a * c
        if disc >= 0.0:
            t = (-b - wp.sqrt(disc)) / a
            z = oz + t * d[2]
            if t > 1.0e-4 and t < out.t and z >= 0.0 and z <= s.size[2]:
                out.surface = -2 - index
                out.t = t
                out.normal = wp.vec3((ox + t * d[0]) / r, (oy + t * d[1]) / r, 0.0)
    if d[2] < 0.0:
        t = (s.size[2] - oz) / d[2]
        px = ox + t * d[0]
        py = oy + t * d[1]
        if t > 1.0e-4 and t < out.t and px * px + py * py <= r * r:
            out.surface = -2 - index
            out.t = t
            out.normal = wp.vec3(0.0, 0.0, 1.0)
    return out


@wp.func
def hit_box(s: Shape, o: wp.vec3, d: wp.vec3, best: Hit, index: int) -> Hit:
    """``best`` or the nearer hit on a box yawed by ``s.axis`` (slab test in the box frame)."""
    cs = s.axis[0]
    sn = s.axis[1]
    rx = o[0] - s.centre[0]
    ry = o[1] - s.centre[1]
    lo = wp.vec3(cs * rx + sn * ry, -sn * rx + cs * ry, o[2] - s.centre[2])
    ld = wp.vec3(cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2])
    lower = wp.vec3(-s.size[0], -s.size[1], 0.0)
    upper = wp.vec3(s.size[0], s.size[1], s.size[2])
    t_near = float(-1.0e30)
    t_far = float(1.0e30)
    axis = int(-1)
    for k in range(3):
        if wp.abs(ld[k]) < 1.0e-9:
            if lo[k] < lower[k] or lo[k] > upper[k]:
                t_far = -1.0
        else:
            t0 = (lower[k] - lo[k]) / ld[k]
            t1 = (upper[k] - lo[k]) / ld[k]
            if t0 > t1:
                swap = t0
                t0 = t1
                t1 = swap
            if t0 > t_near:
                t_near = t0
                axis = k
            t_far = wp.min(t_far, t1)
    out = best
    if axis >= 0 and t_near <= t_far and t_near > 1.0e-4 and t_near < out.t:
        n = wp.vec3(0.0, 0.0, -wp.sign(ld[2]))
        if axis == 0:
            n = wp.vec3(-wp.sign(ld[0]), 0.0, 0.0)
        elif axis == 1:
            n = wp.vec3(0.0, -wp.sign(ld[1]), 0.0)
        out.surface = -2 - index
        out.t = t_near
        out.normal = wp.vec3(cs * n[0] - sn * n[1], sn * n[0] + cs * n[1], n[2])
    return out


@wp.func
def trace(mesh: wp.uint64, faces: Faces, shapes: wp.array2d(dtype=Shape), b: int, o: wp.vec3, d: wp.vec3,
          max_range: float) -> Hit:
    """The nearest of the model's triangles and frame ``b``'s clutter shapes along a ray."""
    hit = Hit()
    hit.surface = MISS
    hit.t = max_range
    hit.normal = wp.vec3(0.0, 0.0, 1.0)
    q = wp.mesh_query_ray(mesh, o, d, max_range)
    if q.result:
        hit.surface = q.face
        hit.t = q.t
        hit.normal = faces.normal[q.face]
    for k in range(shapes.shape[1]):
        s = shapes[b, k]
        if s.kind == 1:
            hit = hit_cylinder(s, o, d, hit, k)
        elif s.kind == 2:
            hit = hit_box(s, o, d, hit, k)
    return hit


@wp.func
def band_limit(footprint: float, scale: float):
    """1 for a pattern of ``scale`` several pixels large, fading to 0 before it aliases."""
    return wp.clamp(2.0 - 4.0 * footprint / scale, 0.0, 1.0)


@wp.func
def line_coverage(x: float, spacing: float, width: float, footprint: float):
    """Share of a pixel footprint at coordinate ``x`` covered by lines ``width`` wide every ``spacing``."""
    e = wp.abs(x - spacing * wp.round(x / spacing))
    f = wp.max(footprint, 0.5 * width)
    overlap = wp.min(e + 0.5 * f, 0.5 * width) - wp.max(e - 0.5 * f, -0.5 * width)
    return wp.clamp(overlap / f, 0.0, 1.0)


@wp.func
def wall_item(a: float, seed: int, p: wp.vec3, n: wp.vec3, height: float, look: Look) -> float:
    """A wall's albedo with what hangs on it: in some cells along the wall a poster, or a notice
    board (cork with sheets of paper pinned in a loose grid)."""
    tangent = wp.normalize(wp.vec3(-n[1], n[0], 0.0))
    u = wp.dot(p, tangent)
    cell = wp.floor(u / look.poster_cell_m)
    side = int(wp.round(n[0] * 2.0)) * 5 + int(wp.round(n[1] * 2.0))
    rng = wp.rand_init(seed, int(cell) * 32 + side + 16)
    if wp.randf(rng) >= look.poster_density:
        return a
    width = 0.4 + 0.8 * wp.randf(rng)
    tall = 0.5 + 0.6 * wp.randf(rng)
    centre = (cell + 0.5 + (wp.randf(rng) - 0.5) * (1.0 - width / look.poster_cell_m)) * look.poster_cell_m
    middle = 1.15 + 0.5 * wp.randf(rng)
    shade = 0.1 + 0.85 * wp.randf(rng)
    board = wp.randf(rng) < look.board_share
    du = u - centre + 0.5 * width
    dz = height - middle + 0.5 * tall
    if du < 0.0 or du > width or dz < 0.0 or dz > tall:
        return a
    if not board:
        return shade
    # A sheet in each 0.25 x 0.32 m slot (most slots), on cork.
    i = wp.floor(du / 0.25)
    j = wp.floor(dz / 0.32)
    su = du - i * 0.25
    sz = dz - j * 0.32
    sheet = wp.rand_init(seed, int(cell) * 4096 + int(i) * 64 + int(j) * 2 + side)
    if wp.randf(sheet) < 0.75 and su > 0.03 and su < 0.24 and sz > 0.03 and sz < 0.3:
        return 0.8 + 0.2 * wp.randf(sheet)
    return 0.4


@wp.func
def grid_lines(p: wp.vec3, d: wp.vec3, spacing: float, width: float, spread: float):
    """Coverage of a floor or ceiling grid's joints (lines along x and y), each filtered by the
    pixel footprint across it: ``spread`` (ray length x pixel angle) stretched by the incidence."""
    across_x = spread / wp.sqrt(wp.max(1.0 - d[0] * d[0], 1.0e-3))
    across_y = spread / wp.sqrt(wp.max(1.0 - d[1] * d[1], 1.0e-3))
    return wp.max(line_coverage(p[0], spacing, width, across_x), line_coverage(p[1], spacing, width, across_y))


@wp.func
def textured_albedo(base: float, material: int, seed: int, lower: wp.vec3, upper: wp.vec3, p: wp.vec3, n: wp.vec3,
                    d: wp.vec3, spread: float, look: Look) -> float:
    """An element's albedo at world point ``p`` (normal ``n`` towards the camera, seen along ``d``)
    with its textures; ``lower``, ``upper``: the element's box; ``spread``: ray length x pixel angle."""
    footprint = spread / wp.max(wp.abs(wp.dot(n, d)), 0.05)  # the pixel's longest extent on the surface
    a = base
    state = wp.uint32(seed)
    if material == PAINT or material == WALL or material == DOOR or material == FURNITURE:
        # Noise only where it shows: each octave costs a Perlin lookup.
        weight = look.paint * band_limit(footprint, look.paint_m)
        if weight > 0.0:
            a = a * (1.0 + weight * wp.noise(state, p / look.paint_m))
        weight = look.grain * band_limit(footprint, look.grain_m)
        if weight > 0.0:
            g = p / look.grain_m
            if material == DOOR:
                g = wp.vec3(g[0] * 4.0, g[1] * 4.0, g[2] * 0.1)  # wood grain runs up the leaf
            a = a * (1.0 + weight * wp.noise(state + wp.uint32(1), g))
    if (material == WALL or material == PAINT) and wp.abs(n[2]) < 0.3:
        height = p[2] - look.floor_z
        if height < look.skirting_m:
            a = look.skirting_albedo
        elif material == WALL and look.poster_density > 0.0:
            a = wall_item(a, seed, p, n, height, look)
    if (material == DOOR or material == WINDOW) and look.frame_m > 0.0 and wp.abs(n[2]) < 0.3:
        # A frame along the sides and the top of the element's box.
        t = wp.normalize(wp.vec3(-n[1], n[0], 0.0))
        u = wp.dot(p, t)
        u0 = wp.min(wp.min(lower[0] * t[0] + lower[1] * t[1], upper[0] * t[0] + upper[1] * t[1]),
                    wp.min(lower[0] * t[0] + upper[1] * t[1], upper[0] * t[0] + lower[1] * t[1]))
        u1 = wp.max(wp.max(lower[0] * t[0] + lower[1] * t[1], upper[0] * t[0] + upper[1] * t[1]),
                    wp.max(lower[0] * t[0] + upper[1] * t[1], upper[0] * t[0] + lower[1] * t[1]))
        if wp.min(wp.min(u - u0, u1 - u), upper[2] - p[2]) < look.frame_m:
            a = a * look.frame_shade
    if material == FLOOR and n[2] > 0.9:
        if look.tile_m > 0.0:
            ix = int(wp.floor(p[0] / look.tile_m))
            iy = int(wp.floor(p[1] / look.tile_m))
            rng = wp.rand_init(seed, ix * 7919 + iy * 104729)
            a = a * (1.0 + look.tile_contrast * (2.0 * wp.randf(rng) - 1.0) * band_limit(footprint, look.tile_m))
            a = a * (1.0 - look.joint_dark * grid_lines(p, d, look.tile_m, look.joint_m, spread))
        weight = look.speckle * band_limit(footprint, look.speckle_m)
        if weight > 0.0:
            a = a * (1.0 + weight * wp.noise(state + wp.uint32(2), p / look.speckle_m))
    if material == CEILING and n[2] < -0.9 and look.ceiling_tile_m > 0.0:
        a = a * (1.0 - look.ceiling_joint_dark * grid_lines(p, d, look.ceiling_tile_m, look.joint_m, spread))
    return wp.clamp(a, 0.02, 1.0)


@wp.func
def ceiling_light(p: wp.vec3, n: wp.vec3, look: Look) -> float:
    """Light from the 2 x 2 nearest ceiling lights, their weights blended so the grid leaves no seams."""
    total = float(0.0)
    gx = wp.floor(p[0] / look.light_m - 0.5)
    gy = wp.floor(p[1] / look.light_m - 0.5)
    for i in range(2):
        for j in range(2):
            lx = (gx + float(i) + 0.5) * look.light_m
            ly = (gy + float(j) + 0.5) * look.light_m
            wx = wp.cos(0.5 * wp.pi * wp.abs(p[0] - lx) / look.light_m)
            wy = wp.cos(0.5 * wp.pi * wp.abs(p[1] - ly) / look.light_m)
            to_light = wp.vec3(lx, ly, look.light_z) - p
            dist2 = wp.dot(to_light, to_light)
            direction = to_light / wp.sqrt(wp.max(dist2, 1.0e-6))
            lambert = wp.max(wp.dot(n, direction), 0.0)
            cone = wp.max(direction[2], 0.0)
            falloff = 1.0 / (1.0 + dist2 / (look.light_falloff_m * look.light_falloff_m))
            total += wx * wx * wy * wy * lambert * cone * falloff
    return look.light_power * total


@wp.func
def on_panel(p: wp.vec3, n: wp.vec3, look: Look) -> bool:
    """Whether ``p`` is on a lit ceiling panel (the ceiling seen from below, near a light)."""
    if look.light_m <= 0.0 or n[2] > -0.9 or p[2] < look.light_z - 0.05:
        return False
    lx = (wp.floor(p[0] / look.light_m) + 0.5) * look.light_m
    ly = (wp.floor(p[1] / look.light_m) + 0.5) * look.light_m
    return wp.abs(p[0] - lx) < 0.5 * look.panel_m and wp.abs(p[1] - ly) < 0.5 * look.panel_m


@wp.func
def shade(hit: Hit, o: wp.vec3, d: wp.vec3, path_length: float, blur: float, shapes: wp.array2d(dtype=Shape), b: int,
          faces: Faces, look: Look) -> float:
    """Radiance (1: a white wall in full light) of a hit seen along ``d`` from ``o``."""
    if hit.surface == MISS:
        return float(MISS_VALUE)
    p = o + hit.t * d
    normal = hit.normal
    if wp.dot(normal, d) > 0.0:
        normal = -normal  # the side the camera sees
    cos_view = wp.abs(wp.dot(normal, d))
    albedo = float(0.0)
    if hit.surface >= 0:
        if on_panel(p, normal, look):
            return look.panel_value
        f = hit.surface
        albedo = textured_albedo(faces.albedo[f], faces.material[f], faces.seed[f], faces.lower[f], faces.upper[f],
                                 p, normal, d, blur * path_length * look.pixel_angle, look)
    else:
        s = shapes[b, -2 - hit.surface]
        albedo = s.albedo[0]
        if p[2] - s.centre[2] > s.albedo[2]:
            albedo = s.albedo[1]
    sun = wp.max(wp.dot(normal, -look.sun_dir), 0.0)
    light = look.ambient + look.sun * sun + look.headlight * cos_view
    if look.light_m > 0.0:
        light += ceiling_light(p, normal, look)
    fade = 1.0 / (1.0 + look.distance_fade * path_length)
    return albedo * light * (0.6 + 0.4 * fade)


@wp.kernel
def render_views(
    mesh: wp.uint64,
    origins: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    local_rays: wp.array2d(dtype=wp.vec3),
    faces: Faces,
    shapes: wp.array2d(dtype=Shape),
    look: Look,
    radiance: wp.array3d(dtype=wp.float32),
    depth: wp.array3d(dtype=wp.float32),
    surface: wp.array3d(dtype=wp.int32),
):
    """Radiance, depth and surface id of every (supersampled) pixel; the floor's mirror bounce included."""
    b, r, c = wp.tid()
    o = origins[b]
    d = rotations[b] * local_rays[r, c]
    hit = trace(mesh, faces, shapes, b, o, d, look.max_range)
    value = shade(hit, o, d, hit.t, 1.0, shapes, b, faces, look)
    if look.floor_reflectance > 0.0 and hit.surface >= 0:
        if faces.material[hit.surface] == FLOOR and wp.abs(hit.normal[2]) > 0.9 and d[2] < 0.0:
            p = o + hit.t * d
            mirrored = wp.vec3(d[0], d[1], -d[2])
            start = p + wp.vec3(0.0, 0.0, 1.0e-3)
            bounce = trace(mesh, faces, shapes, b, start, mirrored, look.max_range)
            # A floor is glossy, not a mirror: the reflection is blurred (a wider footprint drops fine texture).
            seen = shade(bounce, start, mirrored, hit.t + bounce.t, 4.0, shapes, b, faces, look)
            grazing = 1.0 - wp.abs(d[2])
            schlick = grazing * grazing * grazing * grazing * grazing
            fresnel = look.floor_reflectance + (1.0 - look.floor_reflectance) * schlick
            fresnel = wp.min(fresnel, look.reflect_max)
            value = (1.0 - fresnel) * value + fresnel * seen
    radiance[b, r, c] = value
    depth[b, r, c] = hit.t
    surface[b, r, c] = hit.surface


@wp.kernel
def row_sums(image: wp.array3d(dtype=wp.float32), sums: wp.array2d(dtype=wp.float32)):
    """Sum of every row, for auto exposure (in a fixed order, so any device gives the same gain)."""
    b, r = wp.tid()
    total = float(0.0)
    for c in range(image.shape[2]):
        total += image[b, r, c]
    sums[b, r] = total


@wp.func
def sample_bilinear(image: wp.array3d(dtype=wp.float32), b: int, u: float, v: float) -> float:
    rows = image.shape[1]
    cols = image.shape[2]
    u = wp.clamp(u, 0.0, float(cols - 1))
    v = wp.clamp(v, 0.0, float(rows - 1))
    c0 = wp.min(int(u), cols - 2)
    r0 = wp.min(int(v), rows - 2)
    c0 = wp.max(c0, 0)
    r0 = wp.max(r0, 0)
    c1 = wp.min(c0 + 1, cols - 1)
    r1 = wp.min(r0 + 1, rows - 1)
    fu = u - float(c0)
    fv = v - float(r0)
    top = (1.0 - fu) * image[b, r0, c0] + fu * image[b, r0, c1]
    bottom = (1.0 - fu) * image[b, r1, c0] + fu * image[b, r1, c1]
    return (1.0 - fv) * top + fv * bottom


@wp.kernel
def finish_views(
    radiance: wp.array3d(dtype=wp.float32),
    depth: wp.array3d(dtype=wp.float32),
    origins: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    local_rays: wp.array2d(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    gain: wp.array(dtype=wp.float32),
    frame_seed: wp.array(dtype=wp.int32),
    sensor: Sensor,
    image: wp.array3d(dtype=wp.uint8),
):
    """The sensor: supersamples averaged, motion blur along each pixel's image motion, exposure gain,
    vignetting, shot and read noise, gamma, 8 bits."""
    b, r, c = wp.tid()
    rows = image.shape[1]
    cols = image.shape[2]
    ss = sensor.supersample
    o = origins[b]
    rot = rotations[b]
    vel = velocities[b]
    blur = sensor.exposure_s > 0.0 and sensor.blur_samples > 1 and (
        wp.abs(vel[0]) + wp.abs(vel[1]) + wp.abs(vel[2]) > 0.0)
    total = float(0.0)
    count = float(0.0)
    for i in range(ss):
        for j in range(ss):
            rr = r * ss + i
            cc = c * ss + j
            if not blur:
                total += radiance[b, rr, cc]
                count += 1.0
            else:
                point = o + depth[b, rr, cc] * (rot * local_rays[rr, cc])
                for k in range(sensor.blur_samples):
                    tau = sensor.exposure_s * ((float(k) + 0.5) / float(sensor.blur_samples) - 0.5)
                    # Where the point is in the camera moved by tau: position + v tau, yaw + w tau.
                    rel = point - (o + wp.vec3(vel[0] * tau, vel[1] * tau, 0.0))
                    ca = wp.cos(-vel[2] * tau)
                    sa = wp.sin(-vel[2] * tau)
                    rel = wp.vec3(ca * rel[0] - sa * rel[1], sa * rel[0] + ca * rel[1], rel[2])
                    q = wp.transpose(rot) * rel
                    if q[2] > 1.0e-3:
                        u = sensor.fx * q[0] / q[2] + sensor.cx
                        v = sensor.fy * q[1] / q[2] + sensor.cy
                        total += sample_bilinear(radiance, b, u, v)
                    else:
                        total += radiance[b, rr, cc]
                    count += 1.0
    signal = gain[b] * total / count
    x = (float(c) + 0.5) / float(cols) - 0.5
    y = (float(r) + 0.5) / float(rows) - 0.5
    signal = signal * (1.0 - sensor.vignetting * 2.0 * (x * x + y * y))
    grey = wp.max(signal, 0.0) * 255.0
    state = wp.rand_init(frame_seed[b], r * cols + c)
    sigma = wp.sqrt(sensor.noise_std * sensor.noise_std + sensor.shot_noise * grey)
    grey = wp.clamp(grey + sigma * wp.randn(state), 0.0, 255.0)
    if sensor.gamma != 1.0:
        grey = 255.0 * wp.pow(grey / 255.0, 1.0 / sensor.gamma)
    image[b, r, c] = wp.uint8(grey)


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
        options: a :class:`SimCameraOptions` or a preset name (default :data:`DEFAULT_PRESET`).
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
            off_axis = np.abs((np.arctan2(dy, dx) - pose[2] + math.pi) % (2 * math.pi) - math.pi)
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
    (default: the :data:`DEFAULT_PRESET` preset) and ``clutter`` (a :class:`Clutter`, or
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

