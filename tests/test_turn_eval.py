"""`vgm eval --turn K` and `--cameras`: one frame beside stitched turns and rigs, with its table and plot."""

import json
import math

import cv2
import numpy as np
import pytest

from fleet.mapdb import open_map
from test_build_cli import vgm
from test_eval import small_map  # noqa: F401 (fixture)


def test_eval_turn_6_writes_its_table_and_plot(small_map, tmp_path):  # noqa: F811
    out = tmp_path / "turn"
    printed = vgm("-q", "eval", "--map", str(small_map), "--turn", "6", "--queries", "4", "--seed", "2",
                  "--camera", "plain", "--out", str(out)).stdout
    assert "right first" in printed and "turn-error-cdf.png" in printed
    report = json.loads((out / "turn-report.json").read_text())
    (entry,) = report["maps"]
    assert entry["turn"] == 6 and entry["camera_preset"] == "plain"
    assert [row["frames"] for row in entry["by_frames"]] == [1, 2, 3, 6]
    assert len(entry["rows"]) == 4 * 4
    by = {row["frames"]: row for row in entry["by_frames"]}
    for n, row in by.items():
        mine = [r for r in entry["rows"] if r["frames"] == n]
        assert row["poses"] == 4 == len(mine)
        assert row["right_first"] == sum(bool(r.get("right_first")) for r in mine) / 4
        assert row["right_in_top"] >= row["right_first"]
        for r in mine:
            assert r["frames_with_edges"] <= n
            if "xy_error_m" in r:
                assert r["right_first"] == (r["xy_error_m"] <= 1.0 and r["yaw_error_rad"] <= math.radians(10))
    # A wider query holds more of the panorama: a full turn covers more columns than one frame.
    columns = {n: np.median([r["columns"] for r in entry["rows"] if r["frames"] == n and "columns" in r])
               for n in (1, 6) if any("columns" in r for r in entry["rows"] if r["frames"] == n)}
    if len(columns) == 2:
        assert columns[6] > 2 * columns[1]
    db = open_map(small_map)
    assert max(r["columns"] for r in entry["rows"] if "columns" in r) <= db.cylinder.width
    assert by[6]["right_first"] >= 0.75  # the full turn finds the place on the small floor
    image = cv2.imread(str(out / "turn-error-cdf.png"))
    assert image is not None and image.shape[0] > 300
    assert (out / "turn-tables.md").read_text().count("\n") == 2 + 4


def test_a_rig_of_three_cameras_is_one_query(small_map, tmp_path):  # noqa: F811
    out = tmp_path / "rig"
    vgm("-q", "eval", "--map", str(small_map), "--cameras", "3", "--queries", "3", "--camera", "plain",
        "--out", str(out))
    (entry,) = json.loads((out / "turn-report.json").read_text())["maps"]
    assert entry["rig_yaws_deg"] == [0.0, 120.0, 240.0]
    assert [row["frames"] for row in entry["by_frames"]] == [1, 2, 3]


def test_a_dataset_of_turns_is_grouped_by_position(small_map, tmp_path):  # noqa: F811
    from robot_agent import Camera
    from sim_fleet import write_dataset

    db = open_map(small_map)
    k = np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    camera = Camera(64, 48, k, np.zeros(5))
    where = db.positions[[db.template_count // 3, 2 * db.template_count // 3]]
    poses = np.array([[*xy, yaw] for xy in where for yaw in np.linspace(0.2, 0.2 + 2 * math.pi, 4, endpoint=False)])
    folder = write_dataset(db, tmp_path / "ds", poses, camera, mount_height_m=0.75)
    out = tmp_path / "out"
    vgm("-q", "eval", "--map", str(small_map), "--dataset", str(folder), "--turn", "4", "--out", str(out))
    (entry,) = json.loads((out / "turn-report.json").read_text())["maps"]
    assert [row["frames"] for row in entry["by_frames"]] == [1, 2, 3, 4]
    assert {r["pose"] for r in entry["rows"]} == {0, 1}
    # A group column overrides the positions: each row its own turn of one frame.
    lines = (folder / "poses.csv").read_text().splitlines()
    (folder / "poses.csv").write_text("\n".join([lines[0] + ",group"] + [f"{line},g{i}" for i, line in
                                                                         enumerate(lines[1:])]) + "\n")
    vgm("-q", "eval", "--map", str(small_map), "--dataset", str(folder), "--turn", "4", "--out", str(out))
    (entry,) = json.loads((out / "turn-report.json").read_text())["maps"]
    assert [row["frames"] for row in entry["by_frames"]] == [1] and len(entry["rows"]) == 8


def test_eval_refuses_a_turn_and_a_rig_at_once(small_map, tmp_path):  # noqa: F811
    result = vgm("eval", "--map", str(small_map), "--turn", "6", "--cameras", "3", "--out", str(tmp_path / "e"),
                 check=False)
    assert result.returncode != 0 and "--turn and --cameras" in result.stderr
    for bad in ("0", "17", "a,b", "400"):
        result = vgm("eval", "--map", str(small_map), "--cameras", bad, "--out", str(tmp_path / "e"), check=False)
        assert result.returncode == 2 and "--cameras" in result.stderr


@pytest.mark.parametrize("frames,expected", [(1, [1]), (2, [1, 2]), (6, [1, 2, 3, 6]), (10, [1, 2, 3, 10])])
def test_frame_counts(frames, expected):
    from sim_fleet._turn_eval import frame_counts

    assert frame_counts(frames) == expected
