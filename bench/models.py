"""Every storey of every IFC model in a folder, built as `vgm map build --storey all` builds it.

    python bench/models.py                                    # data/models/, 0.2 m, this machine's CPU
    python bench/models.py --models ../shared/data/bim --grid 0.2 --device cuda:0 --out out/models

For each model: the storeys found, and per storey either its map (where "inside" came from, the
IfcSpace area, the drivable area, templates, build time, the `vgm map show` picture) or why it was
skipped. Prints the device and one table per model in Markdown last (docs/models.md), and writes
`report.json` and the pictures to --out; --keep-maps keeps the maps (several GB at 0.2 m).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.config import load_config  # noqa: E402
from fleet.mapdb import open_map  # noqa: E402
from map_builder import build_all_storeys, read_ifc, show_map  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def storey_row(name: str, path: Path | None, why: str | None, picture: Path | None) -> dict:
    if path is None:
        return {"storey": name, "skipped": why}
    db = open_map(path)
    plan = db.meta["floor_plan"]
    return {
        "storey": name,
        "map_id": db.map_id,
        "inside_from": plan["inside_from_text"],
        "ifcspace_m2": plan["areas_m2"]["spaces"],
        "spaces_used": sum(s["used"] for s in plan["spaces"]),
        "spaces": len(plan["spaces"]),
        "inside_m2": plan["areas_m2"]["inside"],
        "drivable_m2": round(db.occupancy.drivable_area_m2, 2),
        "floor_added_m2": plan["areas_m2"]["missing_floor"],
        "holes_m2": plan["areas_m2"]["holes"],
        "templates": db.template_count,
        "build_s": db.meta["build"]["total_s"],
        "templates_per_s": db.meta["build"]["templates_per_s"],
        "picture": str(picture) if picture else None,
    }


def markdown(report: dict) -> str:
    lines = [f"device: {report['device']} ({report['host']}), grid {report['grid_m']} m, "
             f"camera {report['camera']}", ""]
    for model in report["models"]:
        lines += [f"### {model['model']}", "", "storeys: " + ", ".join(
            f"{s['name']} ({s['elevation_m']:.2f} m)" for s in model["storeys"]), ""]
        lines += ["| storey | inside from | IfcSpace m² (rooms) | drivable m² | floor added m² | holes m² | "
                  "templates | build s (templates/s) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
        for row in model["rows"]:
            if "skipped" in row:
                lines.append(f"| {row['storey']} | skipped: {row['skipped']} | | | | | | |")
                continue
            lines.append(
                f"| {row['storey']} | {row['inside_from']} | {row['ifcspace_m2']:.1f} ({row['spaces_used']} of "
                f"{row['spaces']}) | {row['drivable_m2']:.1f} | {row['floor_added_m2']:.1f} | {row['holes_m2']:.1f} | "
                f"{row['templates']} | {row['build_s']:.0f} ({row['templates_per_s']}) |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, default=REPO / "data" / "models", help="folder of .ifc files")
    parser.add_argument("--grid", type=float, default=0.2, help="template spacing in metres (default 0.2)")
    parser.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    parser.add_argument("-c", "--config", default=None, help="configuration preset (default: the default camera)")
    parser.add_argument("--out", type=Path, default=Path("out/models"), help="report, pictures and maps")
    parser.add_argument("--keep-maps", action="store_true", help="keep the maps in --out/maps")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    config = load_config(args.config, map={"grid_m": args.grid})
    args.out.mkdir(parents=True, exist_ok=True)
    maps = args.out / "maps"
    report = {"device": args.device, "host": platform.node(), "grid_m": args.grid,
              "camera": f"{config.camera.width} x {config.camera.height}", "models": []}
    for path in sorted(args.models.glob("*.ifc")):
        started = time.perf_counter()
        done = build_all_storeys(config, model_path=path, out=maps, device=args.device, force=True, progress=True)
        built = dict(done.built)
        storeys = [{"name": n, "elevation_m": z} for n, z in read_ifc(path).storeys]
        rows = []
        for storey in storeys:
            name = storey["name"]
            picture = None
            if name in built:
                picture = args.out / f"{built[name].name}.png"
                show_map(open_map(built[name]), picture)
            rows.append(storey_row(name, built.get(name), dict(done.skipped).get(name), picture))
        report["models"].append({"model": path.name, "storeys": storeys, "rows": rows,
                                 "total_s": round(time.perf_counter() - started, 1)})
        if not args.keep_maps:
            for map_path in built.values():
                shutil.rmtree(map_path)
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
