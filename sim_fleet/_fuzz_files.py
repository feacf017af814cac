"""The ``config`` and ``maps`` families of ``vgm fuzz``: hostile configuration files and map folders.

``config``: TOML files (and ``--set`` overrides) for :func:`fleet.config.load_config`, made from
the whole default configuration with one key changed: absurd magnitudes (``delay_slots`` 10**6,
``predict_hz`` 1e9, ``camera.width`` 2**40, ``grid_m`` 1e-300), infinities, values of the wrong
type, 5,000-deep arrays, unknown keys, a file of megabytes, broken TOML; its error ``ConfigError``.

``maps``: ``meta.json`` variants in a folder beside a real map's other files (linked, not
copied), for :func:`fleet.mapdb.open_map`: no ``map_id``, ``map_id`` ``"../../x"``,
``resolution_m`` 0, absurd cylinder and counts, numbers past a double or of 5,000 digits,
200,000-deep JSON, not an object, not UTF-8; its error ``MapFormatError``. A map that opens is
used as a worker uses it (its id, cylinder, occupancy): what raises there escaped the check.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._fuzz_json import dotted, is_number, json_type, pick, removed, replaced, walk
from ._fuzz_measure import Case, Family, Harm

DEEP_LEVELS = (5000, 200_000)
HUGE_FLOATS = (1e300, -1e300, 1.7976931348623157e308)
HUGE_INTS = (2**40, 10**9, 2**62, -(2**62))
# Keys whose smallest positive values are as absurd as the largest: a grid of 1e-300 m, a rate of
# 1e-300 Hz (what load_config refuses at both ends).
TINY_REFUSED = ("map.grid_m", "occupancy.resolution_m", "ekf.odometry_hz", "ekf.predict_hz", "ekf.request_hz")


# --- TOML ----------------------------------------------------------------------------------------


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isfinite(value):
            return repr(value)
        return "nan" if math.isnan(value) else "inf" if value > 0 else "-inf"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str):
        return json.dumps(value)
    return str(value)


def toml_text(tables: dict) -> str:
    """``tables`` (section -> key -> value; a value may be raw TOML text in :class:`RawToml`) as TOML."""
    lines = []
    for section, keys in tables.items():
        lines.append(f"[{section}]")
        lines.extend(f"{key} = {value.text if isinstance(value, RawToml) else _toml_value(value)}"
                     for key, value in keys.items())
        lines.append("")
    return "\n".join(lines)


@dataclass(frozen=True)
class RawToml:
    """A value written as this TOML text (what no Python value writes: a 5,000-deep array)."""

    text: str


# --- the config family ---------------------------------------------------------------------------

CONFIG_MUTATIONS = ("absurd_number", "tiny_number", "infinite", "wrong_type", "deep_array", "long_list",
                    "unknown_key", "huge_file", "broken_toml", "override_absurd", "valid")


@dataclass
class ConfigContext:
    folder: Path
    default: dict  # section -> key -> value: the whole default configuration
    serial: int = 0


def _open_config(options: dict) -> ConfigContext:
    from fleet.config import load_config

    return ConfigContext(Path(tempfile.mkdtemp(prefix="vgm-fuzz-config-")), dataclasses.asdict(load_config()))


def _keys(tables: dict, kind) -> list[tuple[str, str]]:
    return [(s, k) for s, keys in tables.items() for k, v in keys.items() if kind(v)]


def _config_case(kind: str, rng, context: ConfigContext) -> tuple[object, str, bool | None]:
    """``(TOML text, or overrides for load_config's keywords)``, what it is, whether it is refused."""
    tables = copy.deepcopy(context.default)
    if kind in ("absurd_number", "tiny_number", "infinite", "override_absurd"):
        section, key = pick(rng, _keys(tables, is_number))
        original = tables[section][key]
        if kind == "tiny_number":
            value = pick(rng, (1e-300, 5e-324)) if isinstance(original, float) else 0
            refused = True if f"{section}.{key}" in TINY_REFUSED else None
        elif kind == "infinite":
            value, refused = pick(rng, (math.inf, -math.inf, math.nan)), True
        else:
            value = pick(rng, HUGE_INTS if isinstance(original, int) else HUGE_FLOATS)
            refused = True if abs(value) >= 10**9 else None
        if kind == "override_absurd":
            return {section: {key: value}}, f"--set {section}.{key}={value:g}", refused
        tables[section][key] = value
        return toml_text(tables), f"{section}.{key} = {_toml_value(value)}", refused
    if kind == "wrong_type":
        section, key = pick(rng, _keys(tables, lambda v: True))
        original = tables[section][key]
        value = pick(rng, ("text", [1, 2], {"a": 1}, True, 1.5, -1, []))
        if type(value) is type(original) or (isinstance(value, int) and isinstance(original, float)):
            value = {"a": 1}  # not of the key's type: an integer is a float too
        tables[section][key] = value
        return toml_text(tables), f"{section}.{key} = {_toml_value(value)}", True
    if kind == "deep_array":
        section, key = pick(rng, _keys(tables, lambda v: True))
        levels = pick(rng, DEEP_LEVELS)
        tables[section][key] = RawToml("[" * levels + "]" * levels)
        return toml_text(tables), f"{section}.{key} = an array {levels:,} deep", True
    if kind == "long_list":
        count = pick(rng, (10**4, 10**5))
        tables["map"]["exclude_kinds"] = [f"kind{i}" for i in range(count)]
        return toml_text(tables), f"map.exclude_kinds of {count:,} names", True
    if kind == "unknown_key":
        where = pick(rng, ("key", "section"))
        if where == "key":
            section = pick(rng, list(tables))
            tables[section]["no_such_key"] = 1
        else:
            tables["no_such_section"] = {"x": 1}
        return toml_text(tables), f"an unknown {where}", True
    if kind == "huge_file":
        size = pick(rng, (2 << 20, 8 << 20))
        return toml_text(tables) + "# " + "x" * size + "\n", f"a comment of {size:,} bytes", True
    if kind == "broken_toml":
        text = toml_text(tables)
        choice = pick(rng, ("cut", "unclosed", "random", "not_utf8", "duplicate"))
        if choice == "cut":
            text = text[: int(rng.integers(1, len(text)))] + "= ["
        elif choice == "unclosed":
            text += "\n[ekf\nx = \"unclosed\n"
        elif choice == "random":
            return rng.bytes(int(rng.integers(1, 4096))), "random bytes", True
        elif choice == "not_utf8":
            return text.encode() + b"\n# \xff\xfe\n", "a byte that is not UTF-8", True
        else:
            text += "\n[ekf]\npredict_hz = 10.0\n"
        return text, f"broken TOML ({choice})", True
    return toml_text(tables), "the whole default configuration", False


def _make_config(kind: str, rng, context: ConfigContext) -> Case:
    data, what, refused = _config_case(kind, rng, context)
    if isinstance(data, dict):
        return Case(kind, what, (None, data), refused, len(json.dumps(data)))
    context.serial += 1
    path = context.folder / f"case-{context.serial % 4}.toml"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return Case(kind, what, (path, {}), refused, path.stat().st_size)


def _feed_config(case: Case, context: ConfigContext) -> None:
    from fleet.config import load_config

    path, overrides = case.data
    load_config(path, **overrides)


def _config_errors(context) -> tuple[type, ...]:
    from fleet.config import ConfigError

    return (ConfigError,)


# --- the maps family -----------------------------------------------------------------------------

MAP_MUTATIONS = ("no_map_id", "bad_map_id", "resolution", "cylinder", "counts", "origin", "huge_numbers",
                 "deep_json", "wrong_types", "format_version", "not_an_object", "not_utf8", "file_sizes",
                 "extra_fields", "valid")


@dataclass
class MapContext:
    folder: Path  # the case's map folder: the real map's files linked, meta.json written per case
    meta: dict


def _open_maps(options: dict) -> MapContext:
    from fleet.mapdb import META_FILE, open_map

    source = open_map(options["map_dir"]).path
    folder = Path(tempfile.mkdtemp(prefix="vgm-fuzz-maps-")) / "map"
    folder.mkdir()
    for item in source.iterdir():
        if item.name != META_FILE:
            (folder / item.name).symlink_to(item.resolve())
    return MapContext(folder, json.loads((source / META_FILE).read_text()))


def _close_maps(context: MapContext) -> None:
    shutil.rmtree(context.folder.parent, ignore_errors=True)


def _map_case(kind: str, rng, context: MapContext) -> tuple[bytes, str, bool | None]:
    meta = copy.deepcopy(context.meta)

    def text(value) -> bytes:
        return json.dumps(value, indent=1).encode()

    if kind == "no_map_id":
        return text(removed(meta, ("map_id",))), "no map_id", True
    if kind == "bad_map_id":
        value = pick(rng, ("../../x", "", "a/b", "x" * 1000, ".", 5, None, "map\x00id"))
        return text({**meta, "map_id": value}), f"map_id {value!r:.40}", True
    if kind == "resolution":
        value = pick(rng, (0, -1.0, 1e-300, 1e300, "0.05", None))
        return text(replaced(meta, ("occupancy", "resolution_m"), value)), f"occupancy.resolution_m {value!r}", True
    if kind == "cylinder":
        key = pick(rng, ("width", "height", "radius", "reference_radius"))
        value = pick(rng, (0, -1, 10**30, 1e300, 0.5, "350", None))
        return text(replaced(meta, ("cylinder", key), value)), f"cylinder.{key} {value!r}", True
    if kind == "counts":
        value = pick(rng, (10**30, -1, "797", 1e300, 2**62, None))
        return text(replaced(meta, ("counts", "templates"), value)), f"counts.templates {value!r}", True
    if kind == "origin":
        value = pick(rng, ([1e308, 0.0], ["a", 0.0], [0.0], [], None, [math.inf, 0.0]))
        return text(replaced(meta, ("occupancy", "origin_xy"), value)), f"occupancy.origin_xy {value!r}", True
    if kind == "huge_numbers":
        path = pick(rng, [p for p, v in walk(meta) if is_number(v)])
        literal = pick(rng, ("1e400", "-1e400", "9" * 5000, "NaN", "Infinity"))
        marker = "\u2603fuzz\u2603"
        written = text(replaced(meta, path, marker)).replace(json.dumps(marker).encode(), literal.encode())
        # Past a double or int64 anywhere, the JSON is no longer the format's.
        return written, f"{dotted(path)} = {literal[:12]}", True
    if kind == "deep_json":
        levels = pick(rng, DEEP_LEVELS)
        deep = b"[" * levels + b"]" * levels
        if rng.random() < 0.5:
            return deep, f"meta.json is {levels:,} lists deep", True
        return text(meta)[:-1] + b',"zz_deep":' + deep + b"}", f"a field {levels:,} lists deep", True
    if kind == "wrong_types":
        path, original = pick(rng, list(walk(meta)))
        # A value of another JSON type than the field's (a map id "text" or an origin 1.5 is not one).
        value = pick(rng, [v for v in ("text", [], {}, None, True, 1.5) if json_type(v) != json_type(original)])
        return text(replaced(meta, path, value)), f"{dotted(path)} = {value!r}", True if _read(path) else None
    if kind == "format_version":
        value = pick(rng, (2, 0, "1", None, 10**30))
        return text({**meta, "format_version": value}), f"format_version {value!r}", True
    if kind == "not_an_object":
        value = pick(rng, (b"[]", b'"map"', b"null", b"5", b""))
        return value, f"meta.json is {value!r}", True
    if kind == "not_utf8":
        data = text(meta)
        return data[:20] + b"\xff\xfe" + data[20:], "a byte that is not UTF-8", True
    if kind == "file_sizes":
        name = pick(rng, list(meta["files"]))
        value = pick(rng, (0, -1, 10**30, meta["files"][name]["bytes"] + 1))
        return text(replaced(meta, ("files", name, "bytes"), value)), f"files.{name}.bytes {value!r}", \
            True if _read(("files", name)) else None
    if kind == "extra_fields":
        return text({**meta, "zz_future": {"a": [1, 2, 3]}, "notes": "ロボット"}), "unknown extra fields", False
    return text(meta), "the map's own meta.json", False


def _read(path: tuple) -> bool:
    """Whether ``open_map`` reads the field at ``path`` (the rest, a build's record, is for people)."""
    return path[:1] in (("map_id",), ("format_version",), ("counts",), ("cylinder",)) or path[:2] in (
        ("occupancy", "shape"), ("occupancy", "origin_xy"), ("occupancy", "resolution_m"), ("files", "templates.npy"),
        ("files", "positions.npy"), ("files", "occupancy.npy")) or path == ("files",)


def _make_map(kind: str, rng, context: MapContext) -> Case:
    from fleet.mapdb import META_FILE

    data, what, refused = _map_case(kind, rng, context)
    (context.folder / META_FILE).write_bytes(data)
    return Case(kind, what, context.folder, refused, len(data))


def _feed_map(case: Case, context: MapContext) -> None:
    """``open_map``, then what a worker reads of the map first: its id, cylinder, occupancy."""
    from fleet import wire
    from fleet.mapdb import open_map

    db = open_map(case.data)
    if not (isinstance(db.map_id, str) and wire.is_valid_name(db.map_id)):
        raise Harm(f"a map whose id {db.map_id!r:.60} no request can name")
    cylinder = db.cylinder
    if not (cylinder.width >= 1 and cylinder.height >= 1 and np.isfinite(cylinder.radius) and cylinder.radius > 0):
        raise Harm(f"a map of cylinder {cylinder}")
    x0, x1, y0, y1 = db.occupancy.extent
    if not (np.all(np.isfinite([x0, x1, y0, y1])) and x1 > x0 and y1 > y0):
        raise Harm(f"an occupancy grid of extent {(x0, x1, y0, y1)}")
    return None


def _map_errors(context) -> tuple[type, ...]:
    from fleet.mapdb import MapFormatError

    return (MapFormatError,)


FAMILIES = {
    "config": Family("config", CONFIG_MUTATIONS, _open_config, _make_config, _feed_config, _config_errors,
                     close=lambda context: shutil.rmtree(context.folder, ignore_errors=True)),
    "maps": Family("maps", MAP_MUTATIONS, _open_maps, _make_map, _feed_map, _map_errors, close=_close_maps),
}
