"""What the robot experiments write: Figs. 9 and 10 as pictures, Tables V-VII as Markdown beside the paper's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fleet.mapdb import MapDatabase, Occupancy

PAPER_TABLE_VI = [  # trial, route, distance m, time min, max xy, max yaw, mean xy, mean yaw, median xy, median yaw
    ("trial 1", "A → C", 70, 2.2, 0.294, 0.118, 0.117, 0.023, 0.119, 0.020),
    ("trial 2", "A → C", 70, 1.8, 0.808, 0.166, 0.119, 0.025, 0.099, 0.019),
    ("trial 3", "A → C → A", 140, 3.7, 0.928, 0.140, 0.141, 0.021, 0.107, 0.018),
]
PAPER_TABLE_VII = [  # trial, route, cycles, distance m, time min, why it stopped
    ("trial 4", "B ↔ C", 25, 1350, 42, "battery of the onboard computer"),
    ("trial 5", "B ↔ C", 48, 2590, 77, "battery of the onboard computer"),
    ("trial 6", "A ↔ C", 11, 1540, 48, "camera connection lost (vibration)"),
]


# --- pictures ----------------------------------------------------------------------------------


def _map_limits(occupancy: Occupancy) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners of the part of the grid inside the building, plus a margin."""
    rows, cols = np.nonzero(occupancy.codes != Occupancy.OUTSIDE)
    if not len(rows):
        x0, x1, y0, y1 = occupancy.extent
        return np.array([x0, y0]), np.array([x1, y1])
    return (occupancy.cell2world([[rows.min(), cols.min()]])[0] - 0.5,
            occupancy.cell2world([[rows.max(), cols.max()]])[0] + 0.5)


def plot_error_map(db: MapDatabase, e: dict, waypoints: dict, path: Path, title: str) -> Path:
    """Fig. 9: the true path over the occupancy map, coloured by the fused pose's x-y error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from map_builder import OCCUPANCY_COLOURS

    occ = db.occupancy
    lo, hi = _map_limits(occ)
    aspect = (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9)
    size = (10.0, max(3.5, 8.0 * aspect + 1.5)) if aspect <= 1 else (max(4.5, 8.0 / aspect + 2.5), 9.0)
    fig, ax = plt.subplots(figsize=size)
    ax.imshow(occ.codes, origin="lower", extent=occ.extent, cmap=OCCUPANCY_COLOURS, vmin=0, vmax=4,
              interpolation="nearest")
    for name, (x, y) in waypoints.items():
        ax.plot(x, y, "k^", ms=8)
        ax.annotate(name, (x, y), xytext=(5, 5), textcoords="offset points", fontsize=12, weight="bold")
    keep = np.isfinite(e["fused_xy"])
    top = max(0.3, float(np.percentile(e["fused_xy"][keep], 99))) if keep.any() else 1.0
    dots = ax.scatter(e["truth"][keep, 0], e["truth"][keep, 1], c=e["fused_xy"][keep], cmap="jet", vmin=0, vmax=top,
                      s=6, zorder=3)
    fig.colorbar(dots, ax=ax, label="x-y error of the fused pose [m]", shrink=0.8)
    touch = e["touching"] & ~np.concatenate([[False], e["touching"][:-1]])
    if touch.any():
        ax.plot(e["truth"][touch, 0], e["truth"][touch, 1], "mx", ms=9, mew=2, zorder=4,
                label="body touches an obstacle")
        ax.legend(fontsize=8, loc="lower right")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_error_compare(e: dict, path: Path, title: str, *, against: str = "distance") -> Path:
    """Fig. 10: odometry-only and fused errors against the distance driven (or the time, ``against="t"``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for axis, key, unit in ((top, "xy", "x-y error [m]"), (bottom, "yaw", "yaw error [rad]")):
        axis.plot(e[against], e[f"odometry_{key}"], color="tab:red", lw=1.2, label="odometry only")
        axis.plot(e[against], e[f"fused_{key}"], color="tab:blue", lw=1.2, label="odometry + panorama-VGM (EKF)")
        axis.set_ylabel(unit)
        axis.grid(True, alpha=0.3)
    if e["lost"].any():
        top.fill_between(e[against], 0, 1, where=e["lost"], color="0.8", transform=top.get_xaxis_transform(),
                         label="lost (no pose trusted; the robot stands)")
        for axis in (top, bottom):  # on a distance axis a lost robot's span is a line: mark where it began
            for x in e[against][e["lost"] & ~np.concatenate([[False], e["lost"][:-1]])]:
                axis.axvline(x, color="0.5", ls="--", lw=0.8)
    top.legend(fontsize=8, loc="upper left")
    bottom.set_xlabel("distance driven [m]" if against == "distance" else "time [s]")
    top.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --- tables ------------------------------------------------------------------------------------


def _f(value, digits=3):
    return "-" if value is None else f"{value:.{digits}f}"


def navigation_tables(report: dict) -> str:
    """Tables V and VI as Markdown, ours (fused, odometry only) beside the paper's."""
    lines = [f"Table V: routes, trip distance and time ({report['map_id']}, grid {report['grid_m']:g} m)", "",
             "| trial | route | planned [m] | driven [m] | time [min] | ended | requests | fixes accepted / "
             "rejected | skipped frames | collisions / contacts |", "|---|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in report["trials"]:
        lines.append(f"| {r['trial']} | {r['route']} | {r['planned_m']:.0f} | {r['distance_m']:.0f} | "
                     f"{r['time_min']:.1f} | {r['cause']} | {r['requests']} | {r['fixes_accepted']} / "
                     f"{r['fixes_rejected']} | {r['skipped_frames']} | {r['collisions']} / {r.get('contacts', '-')} |")
    lines += ["", "Table VI: pose error against the truth", "",
              "| trial | estimate | max x,y [m] | max θ [rad] | mean x,y [m] | mean θ [rad] | median x,y [m] | "
              "median θ [rad] |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in report["trials"]:
        for label, key in (("fused (EKF)", "fused"), ("odometry only", "odometry_only")):
            s = r[key]
            lines.append(f"| {r['trial']} | {label} | {_f(s['max_xy_m'])} | {_f(s['max_yaw_rad'])} | "
                         f"{_f(s['mean_xy_m'])} | {_f(s['mean_yaw_rad'])} | {_f(s['median_xy_m'])} | "
                         f"{_f(s['median_yaw_rad'])} |")
    for trial, route, dist, minutes, *e in PAPER_TABLE_VI:
        lines.append(f"| paper {trial} ({route}, {dist} m, {minutes} min) | fused (EKF) | "
                     + " | ".join(f"{v:.3f}" for v in e) + " |")
    lines += ["", "Accepted fixes against the truth at their capture: NEES (fix - truth)' R^-1 (fix - truth), "
              "about 3 (3 degrees of freedom) and 1 % beyond 11.34 when R is honest", "",
              "| trial | fixes | mean NEES | median NEES | beyond the 99 % bound |", "|---|---:|---:|---:|---:|"]
    for r in report["trials"]:
        n = r.get("fix_nees") or {"fixes": 0, "mean": None, "median": None, "beyond_99": None}
        beyond = "-" if n["beyond_99"] is None else f"{100 * n['beyond_99']:.0f} %"
        lines.append(f"| {r['trial']} | {n['fixes']} | {_f(n['mean'], 2)} | {_f(n['median'], 2)} | {beyond} |")
    return "\n".join(lines) + "\n"


def durability_tables(report: dict) -> str:
    """Table VII as Markdown, ours beside the paper's."""
    lines = [f"Table VII: durability ({report['map_id']}, grid {report['grid_m']:g} m; caps "
             f"{report['caps']['minutes']:g} min, {report['caps']['km']:g} km)", "",
             "| trial | route | cycles | trip distance [m] | time [min] | stopped by | collisions / contacts | "
             "requests | fixes rejected | lost [s] | median / max x,y error [m] |",
             "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in report["trials"]:
        lines.append(f"| {r['trial']} | {r['route']} | {r['cycles']} | {r['distance_m']:.0f} | {r['time_min']:.1f} | "
                     f"{r['cause']} | {r['collisions']} / {r.get('contacts', '-')} | {r['requests']} | "
                     f"{r['fixes_rejected']} | "
                     f"{r['lost_s']:.0f} | {_f(r['fused']['median_xy_m'], 2)} / {_f(r['fused']['max_xy_m'], 2)} |")
    for trial, route, cycles, dist, minutes, why in PAPER_TABLE_VII:
        lines.append(f"| paper {trial} | {route} | {cycles} | {dist} | {minutes} | {why} | 0 / 0 | - | - | - | - |")
    return "\n".join(lines) + "\n"
