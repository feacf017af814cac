"""The simulated camera's scene kernel: rays against the model and its clutter, then shading.

One Warp launch (:func:`render_views`) gives every (supersampled) pixel its radiance, depth and
surface id: the nearest of the model's triangles and the clutter's analytic cylinders and
boxes, shaded with per-element albedo and procedural textures (filtered by the pixel's
footprint), a sun, a headlight and ceiling lights, and the floor's glossy mirror bounce.
The sensor (exposure, blur, noise) is :mod:`sim_fleet._sensor`'s; what the options mean is
:class:`~sim_fleet._camera_options.SimCameraOptions`.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._clutter import SHAPE_DTYPE

MISS_VALUE = 0.95  # what a ray that hits nothing sees (sky through a window, a bright outside)

# Material classes of the shading kernel: which textures an element gets.
OTHER, PAINT, WALL, FLOOR, CEILING, DOOR, WINDOW, FURNITURE = range(8)
MATERIAL = {
    "wall": WALL, "wallstandardcase": WALL, "floor": FLOOR, "slab": FLOOR, "ceiling": CEILING, "covering": PAINT,
    "door": DOOR, "window": WINDOW, "pillar": PAINT, "column": PAINT, "beam": PAINT, "member": PAINT,
    "railing": PAINT, "stairflight": PAINT, "furniture": FURNITURE, "furnishingelement": FURNITURE,
}
MISS = -1  # surface id of a ray that hit nothing; clutter shape k is -2 - k


@wp.struct
class Look:
    """Shading parameters of :func:`render_views` (see :class:`~sim_fleet._camera_options.SimCameraOptions`)."""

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

