"""The simulated camera's sensor kernels: from the scene's radiance to an 8-bit frame.

:func:`row_sums` (for auto exposure) and :func:`finish_views`: supersamples averaged,
motion blur along each pixel's own image motion, exposure gain, vignetting, shot and
read noise, a gamma curve.
"""

from __future__ import annotations

import warp as wp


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

