"""Typed configuration read from TOML presets in ``configs/``.

A preset is a TOML file whose tables match the dataclasses below. Presets are
layered: ``configs/default.toml`` (the paper's values) first, then the named
preset or file, then explicit overrides; each layer may set any subset of keys.
An unknown key, a missing key, a value of the wrong type or outside its key's
range is a :class:`ConfigError` that names the key (and the range). Every number and
list key has a :class:`Range`, written beside it in its section (:data:`RANGES` lists
them all): physical limits of the robot, camera and building, and the work a value
costs (each EKF prediction step updates ``6 x delay_slots`` states; a template is
``W x H`` bytes), so that no file or override can ask for terabytes or a billion
steps a second. A file over :data:`MAX_CONFIG_BYTES`, or nested too deep for the TOML
parser, is refused as a whole.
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

from fleet.panorama import panorama_width, reference_radius
from fleet.wire import MAX_TOP_K


class ConfigError(ValueError):
    """A configuration file or override that does not fit the schema."""


MAX_CONFIG_BYTES = 1 << 20  # a preset is a few KB of TOML; a megabyte is no configuration
MAX_LIST_ITEMS = 1024  # a list key's items are looked at only below this (each key's range is tighter)
# A query template is W x H bytes (W from the camera's width and field of view, Eq. 12): the paper's
# 320 x 240 camera at 70 degrees makes 1752 x 240 (0.4 MB), and a map holds thousands of them.
MAX_TEMPLATE_BYTES = 8 << 20


@dataclass(frozen=True)
class Range:
    """The values a key may take: ``low`` to ``high``, each end closed (``[``, ``]``) or open (``(``, ``)``);
    for a list, how many items it may hold."""

    low: float
    high: float
    ends: str = "[]"

    def __contains__(self, value: float) -> bool:
        above = value >= self.low if self.ends[0] == "[" else value > self.low
        below = value <= self.high if self.ends[1] == "]" else value < self.high
        return above and below

    def __str__(self) -> str:
        return f"{self.ends[0]}{self.low:g}, {self.high:g}{self.ends[1]}"


def _key(low: float, high: float, ends: str = "[]") -> Any:
    """A configuration key with its :class:`Range` (see :data:`RANGES`)."""
    return dataclasses.field(metadata={"range": Range(low, high, ends)})


class _Section:
    """Checks each key of a section against its range; the sections' own rules between keys follow."""

    section: typing.ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            bounds = f.metadata.get("range")
            if bounds is None:
                continue
            value, key = getattr(self, f.name), f"{self.section}.{f.name}"
            if isinstance(value, tuple):
                _require(len(value) in bounds, key, f"must hold {bounds} items, got {len(value)}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{key}: expected a number, got {value!r}")
            else:
                _require(value in bounds, key, f"must be in {bounds}, got {value!r}")


@dataclass(frozen=True)
class CameraConfig(_Section):
    """The reference camera (paper Table I; a Logitech c922 class webcam)."""

    section = "camera"
    width: int = _key(8, 4096)  # px, query image width after resizing; 4096: a 4K camera's frame
    height: int = _key(8, 4096)  # px
    # 10 degrees makes a panorama 36 frames wide (see MAX_TEMPLATE_BYTES); a pinhole model ends before 180
    hfov_deg: float = _key(10.0, 170.0)
    mount_height_m: float = _key(0.0, 5.0, "(]")  # optical centre above the floor; 5 m: above any storey's ceiling
    yaw_offset_deg: float = _key(-360.0, 360.0)  # optical axis relative to the robot's +x, counter-clockwise
    pitch_deg: float = _key(-45.0, 45.0, "()")  # positive tilts the optical axis up

    def __post_init__(self) -> None:
        super().__post_init__()
        template_bytes = panorama_width(reference_radius(self.width, math.radians(self.hfov_deg))) * self.height
        _require(template_bytes <= MAX_TEMPLATE_BYTES, "camera.width/height/hfov_deg",
                 f"make templates of {template_bytes} bytes, over the {MAX_TEMPLATE_BYTES} a map is sized for")


@dataclass(frozen=True)
class RobotConfig(_Section):
    section = "robot"
    radius_m: float = _key(0.0, 5.0)  # footprint radius used to erode free space; 5 m fits through no door
    height_m: float = _key(0.0, 5.0, "(]")  # top of the slice that makes the occupancy grid


@dataclass(frozen=True)
class QueryConfig(_Section):
    """Robot-side edge extraction (paper Tables I and IV)."""

    section = "query"
    # Canny's thresholds on the Sobel gradient of 8-bit images, which never exceeds 4 x 255 per axis
    canny_low: float = _key(0.0, 2048.0)
    canny_high: float = _key(0.0, 2048.0)
    min_edge_fraction: float = _key(0.0, 1.0, "[)")  # fewer edge pixels than this fraction: reject as too_few_edges

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(self.canny_low <= self.canny_high, "query.canny_low", "must be in [0, canny_high]")


@dataclass(frozen=True)
class MapConfig(_Section):
    """Template rendering and the template grid."""

    section = "map"
    # Template spacing d_x = d_y: the paper evaluates 0.1 to 0.4 m; 1 cm is 10,000 templates per m²
    grid_m: float = _key(0.01, 10.0)
    dilation_px: int = _key(1, 32)  # gradient dilation width (Table I)
    dilation_floor: int = _key(0, 255)  # value at dilation_px from an edge (Table I); 0 beyond
    edge_normal_angle_deg: float = _key(0.0, 90.0, "()")  # neighbours whose surfaces bend more than this form an edge
    edge_plane_gap_m: float = _key(0.0, 10.0, "(]")  # parallel surfaces farther apart than this form an edge
    max_range_m: float = _key(0.0, 1000.0, "(]")  # rays that hit nothing within this range count as a miss
    # Templates per launch: a batch is batch x W x H bytes of rendering (and more of rays) at once
    batch_size_cpu: int = _key(1, 4096)
    batch_size_gpu: int = _key(1, 16384)
    # Element kinds left out of the templates (not out of the occupancy, where they stay
    # obstacles, nor out of model.glb, which simulated cameras render): "furnishingelement"
    # (IfcFurnishingElement), "furniture", ... compared without "Ifc" and case. IFC has about 130 kinds.
    exclude_kinds: tuple[str, ...] = _key(0, 256)

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(all(kind.strip() for kind in self.exclude_kinds), "map.exclude_kinds", "names must not be empty")


@dataclass(frozen=True)
class MatchConfig(_Section):
    """How the matcher scores a query against a template (README, "How a query is scored")."""

    section = "match"
    score: str  # "oriented": each edge in its orientation's channel (default); "paper": Eq. 17 as published

    def __post_init__(self) -> None:
        _require(self.score in ("oriented", "paper"), "match.score", "must be 'oriented' or 'paper'")


@dataclass(frozen=True)
class OccupancyConfig(_Section):
    section = "occupancy"
    # Cell size of the occupancy grid: cells are area / resolution², and a cell wider than a robot plans nothing
    resolution_m: float = _key(0.005, 1.0)
    obstacle_min_height_m: float = _key(0.0, 5.0)  # geometry below this height above the floor is floor, not obstacle
    floor_tolerance_m: float = _key(0.0, 5.0, "(]")  # a walkable floor surface lies within this of the storey's floor


@dataclass(frozen=True)
class EkfConfig(_Section):
    """The robot's fusion of odometry and VGM fixes (paper Table IV, Eqs. 19-20).

    Rates bound the work per robot-second; standard deviations have a floor so that their
    information (1 / std²) stays a number."""

    section = "ekf"
    # Rates have a floor as well as a ceiling: 1e-300 Hz is a step of 1e300 s. Odometry (twist)
    # updates: a wheel encoder's 1 Hz is the slowest that dead-reckons between fixes; IMUs publish
    # up to a kHz.
    odometry_hz: float = _key(1.0, 1000.0)
    # EKF prediction steps; the delay slots are this far apart. Each step updates the whole delay stack.
    predict_hz: float = _key(1.0, 100.0)
    request_hz: float = _key(0.01, 30.0)  # VGM requests: one a 100 s at the least; at most a camera's frame rate
    vgm_xy_std_m: float = _key(1e-4, 100.0)  # VGM fix noise in x and y
    vgm_yaw_std_rad: float = _key(1e-4, 10.0)  # VGM fix noise in yaw
    odometry_velocity_std: float = _key(1e-4, 100.0)  # odometry noise: m/s for vx and vy, rad/s for the yaw rate
    process_accel_std: float = _key(0.0, 100.0)  # m/s^2: how much the velocities may change per second
    process_yaw_accel_std: float = _key(0.0, 100.0)  # rad/s^2
    # Past states kept for late fixes (Autoware's extend_state_step). Their joint covariance is
    # (6 x slots)² doubles per robot, updated at every step: 200 slots is 11.5 MB, 20 s at 10 Hz.
    delay_slots: int = _key(1, 200)
    # A fix is applied over this many steps, each with its noise times the steps
    pose_smoothing_steps: int = _key(1, 100)
    gate_probability: float = _key(0.5, 1.0, "()")  # chi-square gate: fixes outside this probability mass are rejected
    use_reply_covariance: bool  # R widens to the reply's covariance where it exceeds the fixed VGM noise
    window_base_m: float = _key(0.0, 100.0)  # m_bd of Eq. 20
    window_base_rad: float = _key(0.0, 10.0)  # m_btheta of Eq. 20
    lost_xy_std_m: float = _key(0.0, 1000.0, "(]")  # beyond this position std the robot is lost: stop, search globally
    lost_after_rejects: int = _key(1, 1000)  # this many rejected fixes in a row also mean lost
    lost_after_refused: int = _key(1, 1000)  # ... and this many fixes in a row refused for their p_right or by the gate
    # A fix whose p_right (the matcher's calibrated confidence) is below this is refused
    min_p_right: float = _key(0.0, 1.0, "[)")
    # A lost robot's global searches that fail back off from 1 / request_hz up to this
    lost_retry_max_s: float = _key(0.0, 3600.0, "(]")

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(self.lost_retry_max_s >= 1.0 / self.request_hz, "ekf.lost_retry_max_s",
                 "must be at least one request period (1 / ekf.request_hz)")


@dataclass(frozen=True)
class RelocalizeConfig(_Section):
    """Global localization by hypotheses (not in the paper): a robot without a pose keeps the global
    search's best places, tests each with narrowed requests as it moves, and commits to one."""

    section = "relocalize"
    top_k: int = _key(1, MAX_TOP_K)  # places asked of a global search, and kept at most (the wire's limit)
    # Share of belief that the truth is none of the places, at each (re)seeding
    null_weight: float = _key(0.0, 1.0, "()")
    # The share of right fixes p_right was calibrated on: its odds are the neutral evidence
    prior_right: float = _key(0.0, 1.0, "()")
    commit_share: float = _key(0.5, 1.0, "()")  # a place's share of the weight that commits to it ...
    commit_frames: int = _key(1, 1000)  # ... held over this many frames in a row
    # Places this near the leader count toward its share (neighbouring templates)
    same_place_m: float = _key(0.0, 100.0, "(]")
    reseed_s: float = _key(0.0, 3600.0, "(]")  # without a commit this long, a new global search adds places
    place_xy_std_m: float = _key(0.0, 100.0, "(]")  # a new place's position uncertainty
    place_yaw_std_rad: float = _key(0.0, 10.0, "(]")
    turn_rad_s: float = _key(0.0, 10.0, "(]")  # the exploratory motion: a full turn in place at this rate ...
    explore_m: float = _key(0.0, 100.0)  # ... then this far straight along the freest direction under every live place
    explore_speed: float = _key(0.0, 5.0, "(]")  # m/s
    # A robot without a pose first turns in place until its frames cover this much of the view ...
    turn_deg: float = _key(0.0, 720.0)
    # ... and stitches them, each frame's odometry yaw refined by up to this much
    stitch_search_deg: float = _key(0.0, 45.0)
    ask_at_once: bool  # its first frame asks a global search already, while the turn goes on


@dataclass(frozen=True)
class SimConfig(_Section):
    """The simulated robot's wheel odometry and the accelerated clock's reply delays (not in the paper)."""

    section = "sim"
    # White noise on each 50 Hz sample: this fraction of |v| on vx, vy, of |omega| on omega
    odometry_speed_noise: float = _key(0.0, 1.0)
    odometry_scale_std: float = _key(0.0, 0.5, "[)")  # scale error of vx, vy and omega (each its own), a fraction
    odometry_yaw_bias_std: float = _key(0.0, 1.0)  # rad/s: yaw-rate bias while the wheels turn
    # The biases wander (Ornstein-Uhlenbeck) with this correlation time
    odometry_bias_time_s: float = _key(0.0, 1e6, "(]")
    # Accelerated time: a narrowed request's reply arrives this long after capture
    reply_latency_s: float = _key(0.0, 60.0)
    global_reply_latency_s: float = _key(0.0, 60.0)  # ... and a global one's

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(self.reply_latency_s <= self.global_reply_latency_s, "sim.reply_latency_s",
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


RANGES: dict[str, Range] = {
    f"{section.section}.{f.name}": f.metadata["range"]
    for section in (CameraConfig, RobotConfig, QueryConfig, MapConfig, OccupancyConfig, EkfConfig,
                    RelocalizeConfig, SimConfig)
    for f in dataclasses.fields(section) if "range" in f.metadata
}  # every key with its range, e.g. RANGES["ekf.delay_slots"]; each is checked where its section is made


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
        ConfigError: unknown preset, unreadable TOML (or a file over :data:`MAX_CONFIG_BYTES`, or
            nested too deep to parse), unknown or missing key, wrong type, a value outside its key's
            range (:data:`RANGES`; the message names key and range).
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
            data = stream.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except OSError as error:
        raise ConfigError(f"config file {path} cannot be read: {error}") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {path} is over {MAX_CONFIG_BYTES} bytes: not a configuration")
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise ConfigError(f"config file {path} is not UTF-8 text: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config file {path} is not valid TOML: {error}") from None
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ConfigError(f"config file {path} nests arrays or inline tables too deep to read "
                          f"(a preset nests at most 2)") from None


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
        try:
            number = float(value)  # an integer past a double's range overflows here
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise ConfigError(f"{key}: must be finite, got {str(value)[:40]}")
        return number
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
        if len(value) > MAX_LIST_ITEMS:  # before a look at each
            raise ConfigError(f"{key}: holds {len(value)} items, over {MAX_LIST_ITEMS}")
        return tuple(_convert(item, v, f"{key}[{i}]") for i, v in enumerate(value))
    if isinstance(hint, types.UnionType):
        raise ConfigError(f"{key}: union types are not supported in the schema")
    raise ConfigError(f"{key}: unsupported schema type {hint!r}")


def _require(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"{key}: {message}")
