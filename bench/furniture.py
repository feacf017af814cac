"""Should templates keep the furniture? Maps with and without it, frames with it in place and moved out.

    python bench/furniture.py                       # duplex Level 1, 0.2 m, 150 queries, this machine's CPU
    python bench/furniture.py --device cuda:0 --grid 0.1 --queries 300

Builds the storey twice (`[map] exclude_kinds` empty, and the furniture kinds left out: they stay
obstacles either way, so both maps have the same occupancy and `vgm eval` draws the same poses for
both), writes the storey's model without its furniture as a scene, and runs `vgm eval` global and
narrowed (m_d 0.3 m, m_theta 0.15 rad) with frames rendered from the model as it is (furniture in
place) and from that scene (furniture moved out). Steps whose output is in --out already are not
run again. Prints the device and a table last; writes `furniture.md`, `report.json` and
`error_cdf.png` (the four global cases) to --out.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FURNITURE_KINDS = ("furnishingelement", "furniture")
CASES = [  # (name, templates, frames)
    ("with", "with furniture", "in place"),
    ("without", "without furniture", "in place"),
    ("with", "with furniture", "moved out"),
    ("without", "without furniture", "moved out"),
]


def vgm(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "fleet.cli", *args], check=True, cwd=REPO)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=REPO / "data" / "models" / "duplex.ifc")
    parser.add_argument("--storey", default="Level 1")
    parser.add_argument("--grid", type=float, default=0.2)
    parser.add_argument("--queries", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=Path("out/furniture"))
    args = parser.parse_args()
    out = args.out.resolve()
    maps = {"with": out / "maps" / "with", "without": out / "maps" / "without"}
    kinds = json.dumps(list(FURNITURE_KINDS))
    for name, path in maps.items():
        if not (path / "meta.json").is_file():
            extra = [] if name == "with" else ["--set", f"map.exclude_kinds={kinds}"]
            vgm("map", "build", "--model", str(args.model), "--storey", args.storey, "--grid", str(args.grid),
                "--device", args.device, "--out", str(path), "--force", "--no-progress", *extra)
    scene = out / "furniture-out.glb"
    if not scene.is_file():
        from fleet.mapdb import open_map
        from map_builder import load_mesh, save_model_glb

        floor_z = float(open_map(maps["with"]).meta["model"]["floor_z_m"])
        model = load_mesh(maps["with"] / "model.glb", floor_z=floor_z)
        save_model_glb(model.without_kinds(FURNITURE_KINDS), scene)
    runs = {}
    for search, window in (("global", []), ("narrowed", ["--window", "0.3,0.15"])):
        for frames, scene_args in (("in place", []), ("moved out", ["--scene", str(scene)])):
            folder = out / f"{search}-{'place' if frames == 'in place' else 'moved'}"
            if not (folder / "report.json").is_file():
                vgm("eval", "--map", str(maps["with"]), "--map", str(maps["without"]), "--queries", str(args.queries),
                    "--seed", str(args.seed), "--device", args.device, "--out", str(folder), *window, *scene_args)
            runs[(search, frames)] = json.loads((folder / "report.json").read_text())["maps"]

    rows, report = [], {"device": args.device, "host": platform.node(), "model": str(args.model),
                        "storey": args.storey, "grid_m": args.grid, "queries": args.queries, "cases": []}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for map_name, templates, frames in CASES:
        case = {"templates": templates, "frames": frames}
        for search in ("global", "narrowed"):
            r = runs[(search, frames)][map_name]
            errors = np.array([q["xy_error_m"] for q in r["rows"] if "xy_error_m" in q])
            case[search] = {"matched": r["matched"], "median_xy_m": r["median_xy_m"], "median_yaw_rad": r["median_yaw_rad"],
                            "recall_025": r["recall_0.25m_5deg"], "recall_1": r["recall_1m_10deg"]}
            if search == "global":
                ax.plot(np.sort(errors), np.arange(1, len(errors) + 1) / len(errors), label=f"templates {templates}, "
                        f"furniture {frames}")
        report["cases"].append(case)
        g, n = case["global"], case["narrowed"]
        rows.append(f"| {templates} | {frames} | {g['matched']} | {g['median_xy_m']:.3f} / {g['median_yaw_rad']:.3f} | "
                    f"{g['recall_025']:.2f} | {g['recall_1']:.2f} | {n['median_xy_m']:.3f} / {n['median_yaw_rad']:.3f} | "
                    f"{n['recall_025']:.2f} |")
    ax.set_xscale("log")
    ax.set_xlabel("global search x-y error [m]")
    ax.set_ylabel("share of matched frames")
    ax.set_title(f"{args.model.name} {args.storey}, {args.grid:g} m: furniture in the templates or not")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_cdf.png", dpi=110)
    table = "\n".join([
        f"device: {args.device} ({platform.node()}); {args.model.name} {args.storey} at {args.grid:g} m, "
        f"{args.queries} queries (seed {args.seed}), realistic camera 320 x 240",
        "",
        "| templates | furniture in the frames | matched | global median x-y / yaw [m / rad] | global recall 0.25 m, 5° | "
        "global recall 1 m, 10° | narrowed median x-y / yaw | narrowed recall 0.25 m, 5° |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        *rows,
    ])
    (out / "furniture.md").write_text(table + "\n")
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
