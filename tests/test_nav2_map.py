"""The building's occupancy as Nav2 reads it: map_server's files read back as map_server reads them."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from fleet import cli
from fleet.mapdb import Occupancy
from fleet.nav2_map import FREE, OCCUPIED, occupancy2grid, write_nav2_map


def load_map_like_map_server(yaml_path: Path) -> tuple[dict, np.ndarray]:
    """(the YAML's parameters, OccupancyGrid data as (height, width), row 0 at the origin) as
    nav2_map_server's loadMapYaml and loadMapFromFile read them: the image named relative to the
    YAML, each pixel's shade s in [0, 1], occupancy 1 - s (negate 0) or s, and in trinary mode
    occupied where occupied_thresh < occupancy, free where occupancy < free_thresh, else unknown;
    image row y goes to map row height - y - 1."""
    params = yaml.safe_load(yaml_path.read_text())
    for key in ("image", "resolution", "origin", "free_thresh", "occupied_thresh"):
        assert key in params, f"map_server requires {key!r}"
    assert len(params["origin"]) == 3
    assert params.get("mode", "trinary") == "trinary"
    image_path = Path(params["image"])
    image = read_pgm(image_path if image_path.is_absolute() else yaml_path.parent / image_path)
    shade = image.astype(np.float64) / 255.0
    occupancy = shade if int(params.get("negate", 0)) else 1.0 - shade
    cells = np.where(params["occupied_thresh"] < occupancy, 100, np.where(occupancy < params["free_thresh"], 0, -1))
    return params, cells[::-1].astype(np.int8)


def read_pgm(path: Path) -> np.ndarray:
    """A binary (P5) 8-bit PGM, comments and any whitespace in its header allowed (netpbm's format)."""
    data = path.read_bytes()
    fields, i = [], 0
    while len(fields) < 4:
        while data[i : i + 1].isspace():
            i += 1
        if data[i : i + 1] == b"#":
            i = data.index(b"\n", i) + 1
            continue
        start = i
        while not data[i : i + 1].isspace():
            i += 1
        fields.append(data[start:i])
    assert fields[0] == b"P5"
    width, height, top = (int(f) for f in fields[1:])
    assert top == 255
    pixels = np.frombuffer(data, np.uint8, width * height, i + 1)  # one whitespace byte after the maximum
    return pixels.reshape(height, width)


def _occupancy() -> Occupancy:
    codes = np.full((5, 7), Occupancy.DRIVABLE, np.uint8)
    codes[0, :] = Occupancy.OUTSIDE
    codes[:, 0] = Occupancy.OBSTACLE
    codes[2, 3] = Occupancy.CLEARANCE
    codes[3, 5] = Occupancy.UNREACHABLE
    codes[4, 6] = Occupancy.OBSTACLE  # one corner cell: which way up the image is
    return Occupancy(codes, (-1.25, 3.5), 0.05)


def test_map_server_reads_back_the_building_as_obstacles_and_floor(tmp_path):
    occupancy = _occupancy()
    path = write_nav2_map(occupancy, tmp_path / "nav2")
    params, cells = load_map_like_map_server(path)
    np.testing.assert_array_equal(cells, occupancy2grid(occupancy))
    codes = occupancy.codes
    floor = np.isin(codes, (Occupancy.DRIVABLE, Occupancy.CLEARANCE, Occupancy.UNREACHABLE))
    assert np.all(cells[floor] == FREE) and np.all(cells[~floor] == OCCUPIED)  # no floor is never unknown
    assert params["resolution"] == 0.05 and params["origin"] == [-1.25, 3.5, 0.0]
    # The same world point falls in the same cell for the agent and for Nav2 (origin: the lower-left corner).
    rng = np.random.default_rng(1)
    xy = np.column_stack([rng.uniform(-1.25, -1.25 + 7 * 0.05, 50), rng.uniform(3.5, 3.5 + 5 * 0.05, 50)])
    ours = occupancy.world2cell(xy)
    nav2 = np.floor((xy - np.array(params["origin"][:2])) / params["resolution"]).astype(int)[:, ::-1]
    np.testing.assert_array_equal(ours, nav2)
    assert cells[4, 6] == OCCUPIED and cells[4, 5] == FREE  # the highest row is the image's top


def test_a_real_maps_export_through_vgm(small_floor, tmp_path, capsys):
    out = tmp_path / "exported"
    assert cli.main(["map", "export", str(small_floor.path), "--nav2", str(out), "--name", "floor"]) == 0
    assert "floor.yaml" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["floor.pgm", "floor.yaml"]  # no part files left
    params, cells = load_map_like_map_server(out / "floor.yaml")
    np.testing.assert_array_equal(cells, occupancy2grid(small_floor.occupancy))
    # Every template stands on free floor in Nav2's map too.
    rows_cols = small_floor.occupancy.world2cell(np.asarray(small_floor.positions))
    assert np.all(cells[rows_cols[:, 0], rows_cols[:, 1]] == FREE)


def test_a_bad_name_or_map_is_refused_with_a_reason(tmp_path, caplog):
    with pytest.raises(ValueError, match="plain file name"):
        write_nav2_map(_occupancy(), tmp_path, name="../elsewhere")
    assert cli.main(["map", "export", str(tmp_path / "no-such-map"), "--nav2", str(tmp_path / "out")]) != 0
    assert "no map at" in caplog.text and "no-such-map" in caplog.text
    assert not (tmp_path / "out").exists()
