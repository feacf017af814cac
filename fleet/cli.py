"""The ``vgm`` command: assembles the commands each package owns.

Each package keeps its commands beside its code, in a public ``commands`` module with an
``add_commands(commands)`` function (e.g. :func:`map_builder.commands.add_commands`), and names it
in ``pyproject.toml``'s ``[project.entry-points."vgm.commands"]`` group. This module finds them
there, so the base imports nothing above it; a source tree run without an install (the GPU image:
``python -m fleet.cli``) reads the same table from the checkout's ``pyproject.toml``.

Options every command takes, before or after the command's name: ``-c/--config``, ``-q/--quiet``,
``--log-level``. The configuration is loaded (and checked) once, before any command runs.

The small argument types and option groups several packages' commands share live here too.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import logging
import math
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

from fleet import __version__
from fleet.config import Config, ConfigError, load_config, preset_names

log = logging.getLogger("vgm")

ENTRY_POINT_GROUP = "vgm.commands"
_CHECKOUT_PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


# --- assembling the commands ----------------------------------------------------------------------


def command_groups() -> dict[str, str]:
    """``{group name: "module:function"}`` of every package's commands, in name order."""
    found = {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}
    if not found and _CHECKOUT_PYPROJECT.is_file():  # a source tree on PYTHONPATH, not installed
        table = tomllib.loads(_CHECKOUT_PYPROJECT.read_text())
        found = table.get("project", {}).get("entry-points", {}).get(ENTRY_POINT_GROUP, {})
    return dict(sorted(found.items()))


def _load(target: str) -> Callable:
    module, _, function = target.partition(":")
    return getattr(importlib.import_module(module), function)


def _global_options(*, suppress: bool) -> argparse.ArgumentParser:
    """The options of every command. A command's own copy defaults to nothing, so that one given
    before the command's name is not overwritten by its default after it."""
    def default(value):
        return argparse.SUPPRESS if suppress else value

    options = argparse.ArgumentParser(add_help=False)
    options.add_argument("-c", "--config", default=default(None), metavar="PRESET|TOML",
                         help=f"configuration preset ({', '.join(preset_names()) or 'none found'}) or a TOML file")
    options.add_argument("-q", "--quiet", action="store_true", default=default(False),
                         help="only warnings and errors")
    options.add_argument("--log-level", default=default("INFO"), choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                         help="logging level (default INFO)")
    return options


def add_command(commands: argparse._SubParsersAction, name: str, handler: Callable[[argparse.Namespace], int] | None,
                *, help: str, description: str | None = None, **kwargs) -> argparse.ArgumentParser:
    """A subcommand that takes the global options; ``handler(args) -> exit code`` runs it.

    ``handler=None`` makes a command of subcommands (``vgm map build``): add them with
    ``parser.add_subparsers`` and this function again.
    """
    parser = commands.add_parser(name, help=help, description=description or help[:1].upper() + help[1:] + ".",
                                 parents=[_global_options(suppress=True)], **kwargs)
    if handler is not None:
        parser.set_defaults(func=handler)
    return parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vgm", parents=[_global_options(suppress=False)],
                                     description="Panorama-VGM fleet localization: maps, matching, fleets.")
    parser.add_argument("--version", action="version", version=f"vgm {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for target in command_groups().values():
        _load(target)(commands)
    commands._choices_actions.sort(key=lambda action: action.dest)  # --help lists them alphabetically
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING if args.quiet else getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    logging.getLogger("trimesh").setLevel(logging.WARNING)
    try:
        load_config(args.config)  # a wrong preset or a bad key stops every command, not just some
        return args.func(args)
    except (ConfigError, FileExistsError, FileNotFoundError, ValueError) as error:
        # ModelError and MapFormatError are ValueErrors: a clear message; the traceback with DEBUG.
        log.error("%s", error, exc_info=log.isEnabledFor(logging.DEBUG))
        return 2
    except KeyboardInterrupt:
        log.error("interrupted; nothing partial was left behind")
        return 130


# --- what several packages' commands share ----------------------------------------------------------


def config(args: argparse.Namespace, **overrides: dict) -> Config:
    """The ``-c`` configuration with ``--set`` values and ``overrides`` (``{section: {key: value}}``) on top."""
    merged = settings(args)
    for section, keys in overrides.items():
        merged.setdefault(section, {}).update(keys)
    return load_config(args.config, **merged)


def settings(args: argparse.Namespace) -> dict:
    """``--set`` values as configuration overrides: ``{section: {key: value}}``."""
    overrides: dict = {}
    for section, key, value in getattr(args, "set", None) or []:
        overrides.setdefault(section, {})[key] = value
    return overrides


def score(args: argparse.Namespace) -> str:
    """The matcher's similarity: ``--score``, else the configuration's ``[match] score``."""
    return args.score or config(args).match.score


def score_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--score", choices=("oriented", "paper"), default=None,
                        help="the matcher's similarity: oriented (edges in their orientation's channel) or paper "
                             "(Eq. 17); default: the configuration's [match] score, oriented")


def device_option(parser: argparse.ArgumentParser, what: str = "Warp device") -> None:
    parser.add_argument("--device", default="cpu", help=f"{what}: cpu or cuda:N (default cpu)")


def set_option(parser: argparse.ArgumentParser, example: str = "ekf.min_p_right=0.7") -> None:
    parser.add_argument("--set", type=setting, action="append", default=None, metavar="SECTION.KEY=VALUE",
                        help=f"change one configuration key, e.g. {example} (repeatable)")


def fleet_options(parser: argparse.ArgumentParser, *,
                  connect_help: str = "Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)") -> None:
    parser.add_argument("--fleet", default="default", help="fleet name in the key expressions (default 'default')")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help=connect_help)
    parser.add_argument("--zenoh", default=None, metavar="JSON5",
                        help="Zenoh configuration file (configs/zenoh/); --connect and --listen add to it")


def metrics_options(parser: argparse.ArgumentParser) -> None:
    """``--metrics-port`` and ``--metrics-host``: Prometheus' ``/metrics`` (:mod:`fleet.metrics`), off by default."""
    parser.add_argument("--metrics-port", type=int, default=None, metavar="PORT",
                        help="serve Prometheus metrics (counters by outcome, a latency histogram) at "
                             "http://HOST:PORT/metrics (default: none)")
    parser.add_argument("--metrics-host", default="127.0.0.1", metavar="HOST",
                        help="the address the metrics are served on (default 127.0.0.1; 0.0.0.0 for a scraper "
                             "on another host)")


def _floats(text: str, count: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def point(text: str) -> tuple[float, float]:
    """``X,Y`` in metres."""
    return _floats(text, 2, "X,Y in metres")


def pose(text: str) -> tuple[float, float, float]:
    """``X,Y,YAW`` in metres and radians."""
    return _floats(text, 3, "X,Y,YAW (metres, radians)")


def box(text: str) -> tuple[float, float, float, float]:
    """``X0,Y0,X1,Y1`` in metres."""
    return _floats(text, 4, "X0,Y0,X1,Y1 in metres")


def window_size(text: str) -> tuple[float, float]:
    """``M_D,M_THETA``: a search window's half sizes in metres and radians, around a known pose."""
    return _floats(text, 2, "M_D,M_THETA (metres, radians)")


def window(text: str) -> tuple[float, float, float, float, float]:
    """``X,Y,YAW,M_D,M_THETA``: a search window around a given pose."""
    return _floats(text, 5, "X,Y,YAW,M_D,M_THETA")


MAX_RIG_CAMERAS = 16


def rig(text: str) -> list[float]:
    """``N`` (N cameras evenly around the body, the first looking ahead) or ``YAW,YAW,...`` (each
    camera's mount yaw in degrees, counter-clockwise from the body's +x) -> the mount yaws in degrees."""
    try:
        if "," not in text:
            count = int(text)
            if not 1 <= count <= MAX_RIG_CAMERAS:
                raise argparse.ArgumentTypeError(f"a rig has 1 to {MAX_RIG_CAMERAS} cameras, got {count}")
            return [360.0 * k / count for k in range(count)]
        yaws = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N cameras or YAW,YAW,... in degrees, got {text!r}") from None
    if not 1 <= len(yaws) <= MAX_RIG_CAMERAS or not all(math.isfinite(v) and abs(v) <= 360 for v in yaws):
        raise argparse.ArgumentTypeError(f"expected 1 to {MAX_RIG_CAMERAS} finite mount yaws within 360 degrees, "
                                         f"got {text!r}")
    return yaws


def people_carts(text: str) -> tuple[int, int]:
    """``PEOPLE,CARTS``: simulated clutter walking the floor (whole numbers, 0 or more)."""
    values = _floats(text, 2, "PEOPLE,CARTS")
    if any(v < 0 or v != int(v) or v > 1000 for v in values):
        raise argparse.ArgumentTypeError(f"expected two whole numbers 0..1000 (PEOPLE,CARTS), got {text!r}")
    return int(values[0]), int(values[1])


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def name(text: str) -> str:
    """A robot, map or worker id (safe in a Zenoh key)."""
    from fleet import wire

    if not wire.is_valid_name(text):
        raise argparse.ArgumentTypeError(f"expected 1-64 characters of A-Z a-z 0-9 _ . -, got {text!r}")
    return text


def setting(text: str) -> tuple[str, str, object]:
    """``--set ekf.min_p_right=0.7``: a section, a key and a TOML value."""
    key_path, _, value = text.partition("=")
    section, _, key = key_path.strip().partition(".")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = None
    if not section or not key or parsed is None:
        raise argparse.ArgumentTypeError(f"expected SECTION.KEY=VALUE (e.g. ekf.min_p_right=0.7), got {text!r}")
    return section, key, parsed


if __name__ == "__main__":
    sys.exit(main())
