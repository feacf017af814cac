"""A map database's occupancy as Nav2 reads a map: OccupancyGrid values, and map_server's files.

Nav2 plans on ``/map`` (``nav_msgs/OccupancyGrid``), which its ``map_server`` loads from an image
and a YAML file. The building's occupancy (:class:`fleet.mapdb.Occupancy`) says more than
free or occupied; Nav2 gets:

- **occupied** (100): obstacles, and cells outside the building (no floor: a stairwell, an atrium,
  the street). Unknown would let a planner that allows unknown space (NavFn's default) drive
  there.
- **free** (0): all floor: drivable, too near an obstacle for the robot's centre (Nav2's own
  inflation layer keeps the robot off it) and unreachable (free, but behind walls).

:func:`write_nav2_map` writes what ``map_saver_cli`` writes in trinary mode: a binary PGM with 0
for occupied and 254 for free, the image's top row the grid's highest y, and a YAML with
``image``, ``mode``, ``resolution``, ``origin`` (the lower-left cell's corner, yaw 0),
``negate``, ``occupied_thresh`` and ``free_thresh``, in the grid's frame (the fleet map's
``map`` frame, where the agent publishes its pose).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .mapdb import Occupancy

OCCUPIED, FREE, UNKNOWN = 100, 0, -1  # nav_msgs/OccupancyGrid's values
# map_saver's trinary shades and thresholds (its defaults): occupancy p = (255 - shade) / 255.
OCCUPIED_SHADE, FREE_SHADE = 0, 254
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.25


def occupancy2grid(occupancy: Occupancy) -> np.ndarray:
    """(rows, cols) int8 OccupancyGrid values of ``occupancy``'s cells, row 0 at the origin's y
    (the message's ``data`` is this array row by row)."""
    codes = np.asarray(occupancy.codes)
    floor = np.isin(codes, (Occupancy.DRIVABLE, Occupancy.CLEARANCE, Occupancy.UNREACHABLE))
    return np.where(floor, FREE, OCCUPIED).astype(np.int8)


def write_nav2_map(occupancy: Occupancy, folder: Path, *, name: str = "map") -> Path:
    """Writes ``<name>.pgm`` and ``<name>.yaml`` into ``folder`` (made if missing) for Nav2's
    map_server; returns the YAML's path. Each file is written beside and renamed into place,
    so a reader never sees half of one."""
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"map name must be a plain file name, got {name!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    grid = occupancy2grid(occupancy)
    image = np.where(grid == OCCUPIED, OCCUPIED_SHADE, FREE_SHADE).astype(np.uint8)[::-1]  # top row: highest y
    rows, cols = image.shape
    pgm = f"P5\n{cols} {rows}\n255\n".encode() + image.tobytes()
    x0, y0 = (float(v) for v in occupancy.origin_xy)
    yaml = (f"image: {name}.pgm\n"
            "mode: trinary\n"
            f"resolution: {float(occupancy.resolution_m)!r}\n"
            f"origin: [{x0!r}, {y0!r}, 0.0]\n"
            "negate: 0\n"
            f"occupied_thresh: {OCCUPIED_THRESH}\n"
            f"free_thresh: {FREE_THRESH}\n")
    _replace(folder / f"{name}.pgm", pgm)
    _replace(folder / f"{name}.yaml", yaml.encode())
    return folder / f"{name}.yaml"


def _replace(path: Path, data: bytes) -> None:
    part = path.with_name(f".{path.name}.part")
    part.write_bytes(data)
    os.replace(part, path)
