"""Typed configuration read from TOML presets in ``configs/``.

A preset is a TOML file whose tables match the dataclasses below. Presets are
layered: ``configs/default.toml`` (the paper's values) first, then the named
preset or file, then explicit overrides; each layer may set any subset of keys.
An unknown key, a missing key or a value of the wrong type is a
:class:`ConfigError` that names the key.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration file or override that does not fit the schema."""


@dataclass(frozen=True)
class CameraConfig:
    """The reference camera (paper Table I; a Logitech c922 class webcam)."""

    width: int  # px, query image width after resizing
    height: int  # px
    hfov_deg: float  # horizontal field of view
    mount_height_m: float  # optical centre above the floor
    yaw_offset_deg: float  # optical axis relative to the robot's +x, counter-clockwise
    pitch_deg: float  # positive tilts the optical axis up

    def __post_init__(self) -> None:
        _require(self.width >= 8 and self.height >= 8, "camera.width/height", "must be at least 8 px")
        _require(0.0 < self.hfov_deg < 180.0, "camera.hfov_deg", "must be in (0, 180)")
        _require(self.mount_height_m > 0.0, "camera.mount_height_m", "must be positive")
        _require(abs(self.pitch_deg) < 45.0, "camera.pitch_deg", "must be within +-45 degrees")


@dataclass(frozen=True)
class RobotConfig:
    radius_m: float  # footprint radius used to erode free space
    height_m: float  # top of the slice that makes the occupancy grid

    def __post_init__(self) -> None:
        _require(self.radius_m >= 0.0, "robot.radius_m", "must not be negative")
        _require(self.height_m > 0.0, "robot.height_m", "must be positive")


@dataclass(frozen=True)
class QueryConfig:
    """Robot-side edge extraction (paper Tables I and IV)."""

    canny_low: float
    canny_high: float
    min_edge_fraction: float  # fewer edge pixels than this fraction: reject as too_few_edges

    def __post_init__(self) -> None:
        _require(0 <= self.canny_low <= self.canny_high, "query.canny_low", "must be in [0, canny_high]")
        _require(0.0 <= self.min_edge_fraction < 1.0, "query.min_edge_fraction", "must be in [0, 1)")


@dataclass(frozen=True)
class MapConfig:
    """Template rendering and the template grid."""

    grid_m: float  # template spacing d_x = d_y
    dilation_px: int  # gradient dilation width (Table I)
    dilation_floor: int  # value at dilation_px from an edge (Table I); 0 beyond
    edge_normal_angle_deg: float  # neighbours whose surfaces bend more than this form an edge
    edge_plane_gap_m: float  # parallel surfaces farther apart than this form an edge
    max_range_m: float  # rays that hit nothing within this range count as a miss
    batch_size_cpu: int  # templates per launch on the CPU
    batch_size_gpu: int  # templates per launch on a GPU
    # Element kinds left out of the templates (not out of the occupancy, where they stay
    # obstacles, nor out of model.glb, which simulated cameras render): "furnishingelement"
    # (IfcFurnishingElement), "furniture", ... compared without "Ifc" and case.
    exclude_kinds: tuple[str, ...]

    def __post_init__(self) -> None:
        _require(self.grid_m > 0.0, "map.grid_m", "must be positive")
        _require(all(kind.strip() for kind in self.exclude_kinds), "map.exclude_kinds", "names must not be empty")
        _require(1 <= self.dilation_px <= 32, "map.dilation_px", "must be in [1, 32]")
        _require(0 <= self.dilation_floor <= 255, "map.dilation_floor", "must be in [0, 255]")
        _require(0.0 < self.edge_normal_angle_deg < 90.0, "map.edge_normal_angle_deg", "must be in (0, 90)")
        _require(self.edge_plane_gap_m > 0.0, "map.edge_plane_gap_m", "must be positive")
        _require(self.max_range_m > 0.0, "map.max_range_m", "must be positive")
        _require(self.batch_size_cpu >= 1 and self.batch_size_gpu >= 1, "map.batch_size_*", "must be >= 1")


@dataclass(frozen=True)
class MatchConfig:
    """How the matcher scores a query against a template (README, "How a query is scored")."""

    score: str  # "oriented": each edge in its orientation's channel (default); "paper": Eq. 17 as published

    def __post_init__(self) -> None:
        _require(self.score in ("oriented", "paper"), "match.score", "must be 'oriented' or 'paper'")


@dataclass(frozen=True)
class OccupancyConfig:
    resolution_m: float  # cell size of the occupancy grid
    obstacle_min_height_m: float  # geometry below this height above the floor is floor, not obstacle
    floor_tolerance_m: float  # a walkable floor surface lies within this of the storey's floor

    def __post_init__(self) -> None:
        _require(self.resolution_m > 0.0, "occupancy.resolution_m", "must be positive")
        _require(self.obstacle_min_height_m >= 0.0, "occupancy.obstacle_min_height_m", "must not be negative")
        _require(self.floor_tolerance_m > 0.0, "occupancy.floor_tolerance_m", "must be positive")


@dataclass(frozen=True)
class EkfConfig:
    """The robot's fusion of odometry and VGM fixes (paper Table IV, Eqs. 19-20)."""

    odometry_hz: float  # odometry (twist) updates
    predict_hz: float  # EKF prediction steps; the delay slots are this far apart
    request_hz: float  # VGM requests
    vgm_xy_std_m: float  # VGM fix noise in x and y
    vgm_yaw_std_rad: float  # VGM fix noise in yaw
    odometry_velocity_std: float  # odometry noise: m/s for vx and vy, rad/s for the yaw rate
    process_accel_std: float  # m/s^2: how much the velocities may change per second
    process_yaw_accel_std: float  # rad/s^2
    delay_slots: int  # past states kept for late fixes (Autoware's extend_state_step)
    pose_smoothing_steps: int  # a fix is applied over this many steps, each with its noise times the steps
    gate_probability: float  # chi-square gate: fixes outside this probability mass are rejected
    use_reply_covariance: bool  # R widens to the reply's covariance where it exceeds the fixed VGM noise
    window_base_m: float  # m_bd of Eq. 20
    window_base_rad: float  # m_btheta of Eq. 20
    lost_xy_std_m: float  # beyond this position std the robot is lost: stop, search globally
    lost_after_rejects: int  # this many rejected fixes in a row also mean lost
    lost_after_refused: int  # ... and this many fixes in a row refused for their p_right or by the gate
    min_p_right: float  # a fix whose p_right (the matcher's calibrated confidence) is below this is refused
    lost_retry_max_s: float  # a lost robot's global searches that fail back off from 1 / request_hz up to this

    def __post_init__(self) -> None:
        _require(self.odometry_hz > 0 and self.predict_hz > 0 and self.request_hz > 0, "ekf.*_hz", "must be positive")
        _require(min(self.vgm_xy_std_m, self.vgm_yaw_std_rad, self.odometry_velocity_std) > 0, "ekf.*_std*",
                 "must be positive")
        _require(self.process_accel_std >= 0 and self.process_yaw_accel_std >= 0, "ekf.process_*",
                 "must not be negative")
        _require(self.delay_slots >= 1, "ekf.delay_slots", "must be at least 1")
        _require(self.pose_smoothing_steps >= 1, "ekf.pose_smoothing_steps", "must be at least 1")
        _require(0.5 < self.gate_probability < 1.0, "ekf.gate_probability", "must be in (0.5, 1)")
        _require(self.window_base_m >= 0 and self.window_base_rad >= 0, "ekf.window_base_*", "must not be negative")
        _require(self.lost_xy_std_m > 0 and min(self.lost_after_rejects, self.lost_after_refused) >= 1, "ekf.lost_*",
                 "must be positive")
        _require(0.0 <= self.min_p_right < 1.0, "ekf.min_p_right", "must be in [0, 1)")
        _require(self.lost_retry_max_s >= 1.0 / self.request_hz, "ekf.lost_retry_max_s",
                 "must be at least one request period (1 / ekf.request_hz)")


@dataclass(frozen=True)
class RelocalizeConfig:
    """Global localization by hypotheses (not in the paper): a robot without a pose keeps the global
    search's best places, tests each with narrowed requests as it moves, and commits to one."""

    top_k: int  # places asked of a global search, and kept at most
    null_weight: float  # share of belief that the truth is none of the places, at each (re)seeding
    prior_right: float  # the share of right fixes p_right was calibrated on: its odds are the neutral evidence
    commit_share: float  # a place's share of the weight that commits to it ...
    commit_frames: int  # ... held over this many frames in a row
    same_place_m: float  # places this near the leader count toward its share (neighbouring templates)
    reseed_s: float  # without a commit this long, a new global search adds places
    place_xy_std_m: float  # a new place's position uncertainty
    place_yaw_std_rad: float
    turn_rad_s: float  # the exploratory motion: a full turn in place at this rate ...
    explore_m: float  # ... then this far straight along the freest direction under every live place
    explore_speed: float  # m/s
    turn_deg: float  # a robot without a pose first turns in place until its frames cover this much of the view ...
    stitch_search_deg: float  # ... and stitches them, each frame's odometry yaw refined by up to this much
    ask_at_once: bool  # its first frame asks a global search already, while the turn goes on

    def __post_init__(self) -> None:
        _require(0.0 <= self.turn_deg <= 720.0, "relocalize.turn_deg", "must be in [0, 720] degrees (0: one frame)")
        _require(0.0 <= self.stitch_search_deg <= 45.0, "relocalize.stitch_search_deg", "must be in [0, 45] degrees")
        _require(1 <= self.top_k <= 32, "relocalize.top_k", "must be in 1..32 (the wire's limit)")
        _require(0.0 < self.null_weight < 1.0 and 0.0 < self.prior_right < 1.0, "relocalize.null_weight/prior_right",
                 "must be in (0, 1)")
        _require(0.5 < self.commit_share < 1.0 and self.commit_frames >= 1, "relocalize.commit_*",
                 "share in (0.5, 1), frames at least 1")
        _require(min(self.reseed_s, self.same_place_m, self.place_xy_std_m, self.place_yaw_std_rad, self.turn_rad_s,
                     self.explore_speed) > 0 and self.explore_m >= 0, "relocalize.*", "must be positive")


@dataclass(frozen=True)
class SimConfig:
    """The simulated robot's wheel odometry and the accelerated clock's reply delays (not in the paper)."""

    odometry_speed_noise: float  # white noise on each 50 Hz sample: this fraction of |v| on vx, vy, of |omega| on omega
    odometry_scale_std: float  # scale error of vx, vy and omega (each its own), a fraction
    odometry_yaw_bias_std: float  # rad/s: yaw-rate bias while the wheels turn
    odometry_bias_time_s: float  # the biases wander (Ornstein-Uhlenbeck) with this correlation time
    reply_latency_s: float  # accelerated time: a narrowed request's reply arrives this long after capture
    global_reply_latency_s: float  # ... and a global one's

    def __post_init__(self) -> None:
        _require(min(self.odometry_speed_noise, self.odometry_scale_std, self.odometry_yaw_bias_std) >= 0,
                 "sim.odometry_*", "must not be negative")
        _require(self.odometry_scale_std < 0.5, "sim.odometry_scale_std", "must be below 0.5")
        _require(self.odometry_bias_time_s > 0, "sim.odometry_bias_time_s", "must be positive")
        _require(0 <= self.reply_latency_s <= self.global_reply_latency_s, "sim.reply_latency_s",
                 "must be in [0, global_reply_latency_s]")


@dataclass(frozen=True)
class Config:
    camera: CameraConfig
    robot: RobotConfig
    query: QueryConfig
    map: MapConfig
    match: MatchConfig
    occupancy: OccupancyConfig
    ekf: EkfConfig
    relocalize: RelocalizeConfig
    sim: SimConfig

    def replace(self, **sections: dict[str, Any]) -> "Config":
        """A copy with some keys changed, e.g. ``config.replace(map={"grid_m": 0.4})``."""
        return _build(Config, _merge(dataclasses.asdict(self), sections, ""), "")


def config_dir() -> Path:
    """Folder with the TOML presets: ``$VGM_CONFIG_DIR``, else the checkout's ``configs/``, else the
    copy a wheel installs as ``fleet/configs/`` (pyproject.toml packages ``configs/`` there)."""
    env = os.environ.get("VGM_CONFIG_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent
    checkout = here.parent / "configs"
    return checkout if (checkout / "default.toml").is_file() else here / "configs"


def preset_names() -> list[str]:
    return sorted(p.stem for p in config_dir().glob("*.toml"))


def load_config(preset: str | os.PathLike | None = None, **overrides: dict[str, Any]) -> Config:
    """Loads ``default.toml``, then ``preset`` (a name in ``configs/`` or a path), then overrides.

    Args:
        preset: preset name (``"default"``, ``"test-small"``, ...) or a TOML path.
        **overrides: per section, keys to set, e.g. ``map={"grid_m": 0.4}``.

    Raises:
        ConfigError: unknown preset, unreadable TOML, unknown or missing key, wrong type.
    """
    merged = _read_toml(config_dir() / "default.toml")
    if preset is not None and str(preset) != "default":
        merged = _merge(merged, _read_toml(_preset_path(preset)), "")
    merged = _merge(merged, overrides, "")
    return _build(Config, merged, "")


def _preset_path(preset: str | os.PathLike) -> Path:
    path = Path(preset)
    if path.suffix == ".toml" or path.exists():
        return path
    candidate = config_dir() / f"{preset}.toml"
    if not candidate.exists():
        raise ConfigError(f"unknown config preset {str(preset)!r}; known: {', '.join(preset_names())}")
    return candidate


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as stream:
            return tomllib.load(stream)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config file {path} is not valid TOML: {error}") from None


def _merge(base: dict[str, Any], update: dict[str, Any], prefix: str) -> dict[str, Any]:
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value, f"{prefix}{key}.")
        else:
            merged[key] = value
    return merged


def _build(cls: type, values: Any, prefix: str) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a table, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ConfigError(f"unknown key {prefix}{unknown[0]} (known in this table: {', '.join(sorted(fields))})")
    kwargs = {}
    for name in sorted(fields):
        key = f"{prefix}{name}"
        if name not in values:
            raise ConfigError(f"missing key {key}")
        kwargs[name] = _convert(hints[name], values[name], key)
    return cls(**kwargs)


def _convert(hint: Any, value: Any, key: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, key + ".")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is str or hint is bool:
        if not isinstance(value, hint):
            raise ConfigError(f"{key}: expected {hint.__name__}, got {value!r}")
        return value
    origin = typing.get_origin(hint)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):  # a tuple comes back from Config.replace
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (item,) = set(typing.get_args(hint)) - {Ellipsis}
        return tuple(_convert(item, v, f"{key}[{i}]") for i, v in enumerate(value))
    if isinstance(hint, types.UnionType):
        raise ConfigError(f"{key}: union types are not supported in the schema")
    raise ConfigError(f"{key}: unsupported schema type {hint!r}")


def _require(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"{key}: {message}")
