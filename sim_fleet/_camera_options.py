"""The simulated camera's options: what :class:`~sim_fleet._camera.SimCamera` renders, and named presets.

:data:`PRESETS` names ``plain`` (the old look: albedo, sun, headlight, Gaussian noise),
``realistic`` (textures, lights, a glossy floor and a webcam's sensor) and ``busy``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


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

