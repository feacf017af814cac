"""`vgm eval` end to end on a small map: rendered frames, matching, tables, report and plot."""

import json

import cv2
import numpy as np
import pytest

from test_build_cli import vgm


@pytest.fixture(scope="module")
def small_map(small_floor):
    return small_floor.path


def test_eval_writes_tables_report_and_plot(small_map, tmp_path):
    out = tmp_path / "eval"
    printed = vgm("-q", "eval", "--map", str(small_map), "--queries", "6", "--seed", "3", "--out", str(out)).stdout
    assert "Table II" in printed and "Table III" in printed
    report = json.loads((out / "report.json").read_text())
    (entry,) = report["maps"].values()
    for key in ("median_xy_m", "median_yaw_rad", "mean_xy_m", "max_xy_m", "recall_0.25m_5deg", "ms_per_query"):
        assert key in entry
    assert entry["queries"] == 6 and len(entry["rows"]) == 6
    assert entry["matched"] + entry["too_few_edges"] == 6
    matched = [r for r in entry["rows"] if "xy_error_m" in r]
    assert matched and all(r["ms"] > 0 and 0 < r["score"] <= 1 for r in matched)
    assert entry["median_xy_m"] == pytest.approx(float(np.median([r["xy_error_m"] for r in matched])))
    image = cv2.imread(str(out / "error_cdf.png"))
    assert image is not None and image.shape[0] > 300
    assert (out / "tables.md").read_text().count("|") > 30


def test_narrowed_eval_stays_in_its_window(small_map, tmp_path):
    out = tmp_path / "narrow"
    vgm("-q", "eval", "--map", str(small_map), "--queries", "6", "--window", "0.8,0.2", "--out", str(out))
    (entry,) = json.loads((out / "report.json").read_text())["maps"].values()
    for row in entry["rows"]:
        if "xy_error_m" in row:
            assert abs(row["est_x"] - row["x"]) <= 0.8 + 1e-9 and abs(row["est_y"] - row["y"]) <= 0.8 + 1e-9
            assert row["yaw_error_rad"] <= 0.2 + 2 * np.pi / 350


def test_eval_rejects_bad_arguments(small_map, tmp_path):
    result = vgm("eval", "--map", str(small_map), "--queries", "0", "--out", str(tmp_path / "e"), check=False)
    assert result.returncode == 2 and "--queries" in result.stderr
    result = vgm("eval", "--map", str(tmp_path / "nowhere"), "--out", str(tmp_path / "e"), check=False)
    assert result.returncode == 2 and "no map" in result.stderr
