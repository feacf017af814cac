"""The map builder's commands: ``vgm map build``, ``vgm map info``, ``vgm map show``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fleet import cli
from fleet.cli import add_command


def _storey(value: str | None) -> str | float | None:
    """``--storey 3.1`` means an elevation, ``--storey "Level 1"`` a name."""
    if value is None:
        return None
    try:
        return float(value)
    except ValueError:
        return value


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt  # so that the unfinished map's temporary folder (GBs) goes at once


def cmd_map_build(args: argparse.Namespace) -> int:
    import signal

    import map_builder

    signal.signal(signal.SIGTERM, _interrupt)

    config = cli.config(args, **({"map": {"grid_m": args.grid}} if args.grid is not None else {}))
    if isinstance(args.storey, str) and args.storey.strip().casefold() == "all":
        if args.model is None or args.start is not None:
            raise ValueError("--storey all needs --model FILE.ifc and takes no --start")
        done = map_builder.build_all_storeys(config, model_path=args.model, out=args.out, device=args.device,
                                             force=args.force, progress=not args.no_progress)
        for name, path in done.built:
            print(f"storey {name!r}: map database {path}")
        for name, why in done.skipped:
            print(f"storey {name!r}: skipped: {why}")
        return 0
    path = map_builder.main(
        config,
        model_path=args.model,
        storey=_storey(args.storey),
        out=args.out,
        device=args.device,
        seed=args.seed,
        start_xy=args.start,
        force=args.force,
        progress=not args.no_progress,
    )
    print(f"map database: {path}")
    return 0


def cmd_map_info(args: argparse.Namespace) -> int:
    from fleet.mapdb import open_map

    db = open_map(args.map, verify=args.verify)
    info = db.summary()
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    build = info["build"]
    print(f"map {info['map_id']} at {info['path']} (format {info['format_version']})")
    model = info["model"]
    print(f"  model      {model['source']} storey {model['storey'] or '-'} (floor at z={model['floor_z_m']:.2f} m)")
    if model.get("storeys"):
        found = ", ".join(f"{s['name']!r} at {s['elevation_m']:.2f} m" for s in model["storeys"])
        print(f"  storeys    {len(model['storeys'])}: {found}")
    plan = info.get("floor_plan")
    if plan:
        areas = plan["areas_m2"]
        used = [s for s in plan["spaces"] if s["used"]]
        print(f"  inside     from {plan['inside_from_text']}: {areas['inside']:.1f} m2")
        print(f"  IfcSpace   {len(used)} of {len(plan['spaces'])} taken as rooms, {areas['spaces']:.1f} m2"
              + "".join(f"\n               refused {s['name']} {s['long_name']}: {s['reason']}"
                        for s in plan["spaces"] if not s["used"]))
        print(f"  floor      {areas['floor']:.1f} m2 modelled, {areas['missing_floor']:.1f} m2 added where the model "
              f"has none, {areas['holes']:.1f} m2 of holes kept as obstacles")
    excluded = info["render"].get("exclude_kinds")
    print(f"  templates  {info['templates']} at {info['grid_m']:g} m over {info['free_area_m2']:.1f} m2 drivable"
          + (f" (without {', '.join(excluded)})" if excluded else ""))
    print(f"  panorama   {info['panorama_height']} x {info['panorama_width']} px, "
          f"R = {info['cylinder_radius_px']:.2f} px")
    print(f"  size       {info['bytes'] / 1e6:.1f} MB of templates ({info['bytes_per_template'] / 1e3:.1f} kB each), "
          f"{info['bytes_on_disk'] / 1e6:.1f} MB on disk")
    print(f"  built      {build['created_utc']} on {build['device']} ({build['device_name']}), "
          f"{build['templates_per_s']} templates/s, {build['total_s']:.1f} s in all")
    if args.verify:
        print("  verified   templates checksum matches")
    return 0


def cmd_map_show(args: argparse.Namespace) -> int:
    from fleet.mapdb import open_map
    from map_builder import show_map

    out = show_map(open_map(args.map), args.out, template=args.template)
    print(f"picture: {out}")
    return 0


def cmd_map_export(args: argparse.Namespace) -> int:
    from fleet.mapdb import open_map
    from fleet.nav2_map import write_nav2_map

    db = open_map(args.map)
    yaml_path = write_nav2_map(db.occupancy, args.nav2, name=args.name)
    rows, cols = db.occupancy.codes.shape
    print(f"Nav2 map of {db.map_id}: {yaml_path} and {yaml_path.with_suffix('.pgm').name} ({cols} x {rows} cells of "
          f"{db.occupancy.resolution_m:g} m, frame map); map_server: yaml_filename:={yaml_path}")
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
    map_parser = add_command(commands, "map", None,
                             help="build and inspect template databases")
    map_commands = map_parser.add_subparsers(dest="map_command", required=True, metavar="SUBCOMMAND")

    build = add_command(map_commands, "build", cmd_map_build,
                        help="render a model's templates into a database",
                        description="Render a building model's edge panoramas into maps/<map_id>/.")
    build.add_argument("--model", type=Path, default=None,
                       help="IFC, OBJ, PLY, GLB or STL file (default: the built-in generated floor)")
    build.add_argument("--storey", default=None,
                       help="IFC storey name or elevation in metres (default: ground), or 'all': one map per "
                            "storey with rooms, in --out (default maps/) as <model>-<storey>-g<grid>/")
    build.add_argument("--grid", type=float, default=None, help="template spacing in metres (default 0.2)")
    build.add_argument("--out", type=Path, default=None, help="map folder (default maps/<map_id>)")
    cli.device_option(build)
    build.add_argument("--seed", type=int, default=0, help="seed of the built-in floor (default 0)")
    build.add_argument("--start", type=cli.point, default=None, metavar="X,Y",
                       help="a point of the free region to map, in metres (default: the largest region)")
    build.add_argument("--force", action="store_true", help="replace an existing map folder")
    build.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.set_option(build, 'map.exclude_kinds=["furnishingelement"]')

    info = add_command(map_commands, "info", cmd_map_info,
                       help="print a database's facts", description="Check and describe a map.")
    info.add_argument("map", type=Path, help="map folder")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.add_argument("--verify", action="store_true", help="also check the templates' checksum")

    export = add_command(map_commands, "export", cmd_map_export,
                         help="write a map's occupancy for Nav2's map_server",
                         description="Write the map's occupancy as map_server's image and YAML (trinary: obstacles "
                                     "and no-floor occupied, all floor free), in the fleet map's frame.")
    export.add_argument("map", type=Path, help="map folder")
    export.add_argument("--nav2", type=Path, required=True, metavar="DIR", help="folder for <name>.pgm and <name>.yaml")
    export.add_argument("--name", default="map", help="file names (default map)")

    show = add_command(map_commands, "show", cmd_map_show,
                       help="draw occupancy, template positions and a panorama",
                       description="Draw a map to a PNG.")
    show.add_argument("map", type=Path, help="map folder")
    show.add_argument("--out", type=Path, required=True, help="PNG to write")
    show.add_argument("--template", type=int, default=None, help="index of the panorama to draw")
