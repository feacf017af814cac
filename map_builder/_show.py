"""``vgm map show``: one picture of a map: occupancy, template positions and a panorama."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from fleet.mapdb import MODEL_FILE, MapDatabase, Occupancy  # noqa: E402

from ._loaders import load_mesh  # noqa: E402

# outside, obstacle, unreachable, clearance, drivable
OCCUPANCY_COLOURS = ListedColormap(["#ffffff", "#303030", "#b0b0b0", "#c8d7e6", "#eef4fa"])
OPENING_COLOURS = {"door": "#ff7f0e", "window": "#17becf"}  # kinds drawn over the plan
SPACE_COLOUR = "#2ca02c"


def _openings(db: MapDatabase) -> dict[str, np.ndarray]:
    """xy outlines (T, 3, 2) of the doors' and windows' triangles, from the map's model copy."""
    path = db.path / MODEL_FILE
    if not path.is_file():
        return {}
    model = load_mesh(path, floor_z=float(db.meta["model"]["floor_z_m"]))
    kinds = np.array([el.kind.lower().removeprefix("ifc") for el in model.elements])[model.face_element]
    tris = model.vertices[model.faces]
    low = model.floor_z + 0.05
    high = model.floor_z + float(db.meta["robot"]["height_m"]) + 1.2
    in_storey = (tris[..., 2].max(axis=1) > low) & (tris[..., 2].min(axis=1) < high)
    return {kind: tris[(kinds == kind) & in_storey][..., :2] for kind in OPENING_COLOURS}


def show_map(db: MapDatabase, out: str | Path, *, template: int | None = None) -> Path:
    """Draws the occupancy grid with template positions and one template panorama to a PNG.

    Args:
        db: an opened map.
        out: PNG path.
        template: index of the panorama to draw; default the template nearest
            the centre of the drivable area.
    """
    occ = db.occupancy
    positions = db.positions
    if template is None:
        centre = np.median(positions, axis=0)
        template = int(np.argmin(np.linalg.norm(positions - centre, axis=1)))
    if not 0 <= template < db.template_count:
        raise ValueError(f"template {template} out of range 0..{db.template_count - 1}")
    rows, cols = np.nonzero(occ.codes != Occupancy.OUTSIDE)
    lo = occ.cell2world([[rows.min(), cols.min()]])[0] - 1.0
    hi = occ.cell2world([[rows.max(), cols.max()]])[0] + 1.0
    x0, x1, y0, y1 = lo[0], hi[0], lo[1], hi[1]
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    cyl = db.cylinder
    fig_w = 12.0
    plan_h = fig_w * aspect
    pano_h = fig_w * cyl.height / cyl.width
    fig, (ax_plan, ax_pano) = plt.subplots(
        2, 1, figsize=(fig_w, plan_h + pano_h + 1.6), gridspec_kw={"height_ratios": [plan_h, pano_h]}
    )
    ax_plan.imshow(occ.codes, origin="lower", extent=occ.extent, cmap=OCCUPANCY_COLOURS, vmin=0, vmax=4,
                   interpolation="nearest")
    for kind, tris in _openings(db).items():
        if len(tris):
            ax_plan.add_collection(PolyCollection(tris, facecolors="none", edgecolors=OPENING_COLOURS[kind],
                                                  linewidths=0.6))
            ax_plan.plot([], [], color=OPENING_COLOURS[kind], label=kind + "s")
    plan = db.meta.get("floor_plan") or {}
    for used, style, label in ((True, "-", "IfcSpace (room)"), (False, ":", "IfcSpace not taken as a room")):
        spaces = [s for s in plan.get("spaces", []) if s["used"] == used]
        for space in spaces:
            for ring in space["outline"]:
                ring = np.asarray(ring)
                ax_plan.plot(ring[:, 0], ring[:, 1], style, color=SPACE_COLOUR, lw=0.9)
            if used and space["outline"]:
                cx, cy = np.mean(np.asarray(space["outline"][0])[:-1], axis=0)
                ax_plan.text(cx, cy, space["long_name"] or space["name"], color=SPACE_COLOUR, fontsize=6,
                             ha="center", va="center", alpha=0.8)
        if spaces:
            ax_plan.plot([], [], style, color=SPACE_COLOUR, label=label)
    ax_plan.set_xlim(x0, x1)
    ax_plan.set_ylim(y0, y1)
    dot = max(0.5, 40.0 / np.sqrt(max(len(positions), 1)))
    ax_plan.scatter(positions[:, 0], positions[:, 1], s=dot, c="#1f77b4", linewidths=0, label="template")
    px, py = positions[template]
    ax_plan.plot([px], [py], "o", ms=9, mfc="none", mec="#d62728", mew=2, label=f"template {template}")
    ax_plan.arrow(px, py, 1.0, 0.0, color="#d62728", width=0.03, head_width=0.25, length_includes_head=True)
    ax_plan.set_xlabel("x [m]")
    ax_plan.set_ylabel("y [m]")
    ax_plan.set_aspect("equal")
    ax_plan.legend(loc="upper right", fontsize=8, framealpha=0.9)
    source = f", inside from {plan['inside_from_text']}" if plan else ""
    ax_plan.set_title(
        f"{db.map_id}: {db.template_count} templates at {db.grid_m:g} m, "
        f"{occ.drivable_area_m2:.0f} m² drivable{source}\n(dark: obstacles, grey: unreachable floor, "
        f"light blue: within the robot's radius of obstacles)"
    )
    ax_pano.imshow(db.templates[template], cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
    ticks = np.linspace(0, cyl.width, 9)
    ax_pano.set_xticks(ticks)
    ax_pano.set_xticklabels([f"{int(round(-360 * t / cyl.width)) % 360}°" for t in ticks])
    ax_pano.set_yticks([])
    ax_pano.set_xlabel("azimuth (column 0 looks along +x; columns run clockwise)")
    ax_pano.set_title(f"template {template} at ({px:.2f}, {py:.2f}) m: {cyl.height} x {cyl.width} px")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
