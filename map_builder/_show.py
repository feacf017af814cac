"""``vgm map show``: one picture of a map: occupancy, template positions and a panorama."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from fleet.mapdb import MapDatabase, Occupancy  # noqa: E402

# outside, blocked, clearance, drivable
OCCUPANCY_COLOURS = ListedColormap(["#ffffff", "#303030", "#c8d7e6", "#eef4fa"])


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
    x0, x1, y0, y1 = occ.extent
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    cyl = db.cylinder
    fig_w = 12.0
    plan_h = fig_w * aspect
    pano_h = fig_w * cyl.height / cyl.width
    fig, (ax_plan, ax_pano) = plt.subplots(
        2, 1, figsize=(fig_w, plan_h + pano_h + 1.6), gridspec_kw={"height_ratios": [plan_h, pano_h]}
    )
    ax_plan.imshow(occ.codes, origin="lower", extent=occ.extent, cmap=OCCUPANCY_COLOURS, vmin=0, vmax=3,
                   interpolation="nearest")
    dot = max(0.5, 40.0 / np.sqrt(max(len(positions), 1)))
    ax_plan.scatter(positions[:, 0], positions[:, 1], s=dot, c="#1f77b4", linewidths=0, label="template")
    px, py = positions[template]
    ax_plan.plot([px], [py], "o", ms=9, mfc="none", mec="#d62728", mew=2, label=f"template {template}")
    ax_plan.arrow(px, py, 1.0, 0.0, color="#d62728", width=0.03, head_width=0.25, length_includes_head=True)
    ax_plan.set_xlabel("x [m]")
    ax_plan.set_ylabel("y [m]")
    ax_plan.set_aspect("equal")
    ax_plan.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax_plan.set_title(
        f"{db.map_id}: {db.template_count} templates at {db.grid_m:g} m, "
        f"{occ.drivable_area_m2:.0f} m² drivable (dark: walls and obstacles)"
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
