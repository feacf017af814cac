"""Recorded datasets and single photos: `vgm eval --dataset` and `vgm localize`, with lens distortion."""

import json
import math

import numpy as np
import pytest

from fleet import panorama as pano
from fleet.mapdb import open_map
from robot_agent import Camera, load_camera
from test_build_cli import vgm
from test_eval import small_map  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def dataset(small_map, tmp_path_factory):  # noqa: F811
    from sim_fleet import write_dataset

    db = open_map(small_map)
    # A distorted 80 x 60 camera (a little wider than the map's 64 x 48 reference).
    k = pano.intrinsics(80, 60, math.radians(75))
    camera = Camera(80, 60, k, np.array([-0.25, 0.07, 0.0008, -0.0004, -0.008]), yaw_offset_rad=0.1)
    positions = db.positions[np.linspace(0, db.template_count - 1, 5).astype(int)]
    poses = np.column_stack([positions, np.linspace(-3.0, 3.0, 5)])
    return write_dataset(db, tmp_path_factory.mktemp("dataset"), poses, camera, mount_height_m=0.75), poses


def test_dataset_round_trip(dataset):
    folder, poses = dataset
    camera, mount = load_camera(folder / "camera.toml")
    assert (camera.width, camera.height, mount) == (80, 60, 0.75)
    assert camera.distortion[0] == pytest.approx(-0.25) and camera.yaw_offset_rad == pytest.approx(0.1)
    assert len(list(folder.glob("frame_*.png"))) == len(poses)


def test_eval_on_a_dataset(small_map, dataset, tmp_path):  # noqa: F811
    folder, poses = dataset
    out = tmp_path / "ds"
    vgm("-q", "eval", "--map", str(small_map), "--dataset", str(folder), "--window", "0.8,0.3", "--out", str(out))
    (entry,) = json.loads((out / "report.json").read_text())["maps"].values()
    assert entry["queries"] == len(poses)
    matched = [r for r in entry["rows"] if "xy_error_m" in r]
    assert matched, entry["rows"]
    for row in matched:  # narrowed around the truth: the answer stays in the window
        assert row["yaw_error_rad"] <= 0.3 + 2 * math.pi / 350
        assert row["image"].startswith("frame_")


def test_localize_a_photo(small_map, dataset):  # noqa: F811
    folder, poses = dataset
    x, y, yaw = poses[2]
    window = f"{x},{y},{yaw},0.8,0.3"
    result = vgm("localize", "--map", str(small_map), "--image", str(folder / "frame_0002.png"),
                 "--camera", str(folder / "camera.toml"), "--window", window, "--json", check=False)
    answer = json.loads(result.stdout)
    assert answer["status"] == "ok" and result.returncode == 0
    assert abs(answer["x"] - x) <= 0.8 + 1e-9 and abs(answer["y"] - y) <= 0.8 + 1e-9
    assert len(answer["hypotheses"]) >= 1 and 0 < answer["score"] <= 1
    plain = vgm("localize", "--map", str(small_map), "--image", str(folder / "frame_0002.png"),
                "--camera", str(folder / "camera.toml")).stdout
    assert plain.startswith("pose x =")


def test_bad_dataset_inputs(small_map, dataset, tmp_path):  # noqa: F811
    folder, _ = dataset
    bad = tmp_path / "camera.toml"
    bad.write_text("width = 80\nheight = 60\n")
    result = vgm("localize", "--map", str(small_map), "--image", str(folder / "frame_0000.png"), "--camera", str(bad),
                 check=False)
    assert result.returncode == 2 and "missing key" in result.stderr
    garbage = tmp_path / "broken.png"
    garbage.write_bytes(b"not an image")
    result = vgm("localize", "--map", str(small_map), "--image", str(garbage), "--camera",
                 str(folder / "camera.toml"), check=False)
    assert result.returncode == 2 and "is not an image OpenCV can read" in result.stderr
    result = vgm("localize", "--map", str(small_map), "--image", str(tmp_path / "missing.png"), "--camera",
                 str(folder / "camera.toml"), check=False)
    assert result.returncode == 2 and "no image at" in result.stderr
    import cv2

    frame = cv2.imread(str(folder / "frame_0000.png"))
    larger = tmp_path / "larger.png"
    cv2.imwrite(str(larger), cv2.resize(frame, (frame.shape[1] * 2, frame.shape[0] * 2)))
    result = vgm("localize", "--map", str(small_map), "--image", str(larger), "--camera",
                 str(folder / "camera.toml"), check=False)
    assert result.returncode == 2, result.stdout
    assert f"is {frame.shape[1] * 2} x {frame.shape[0] * 2} px but" in result.stderr
    result = vgm("localize", "--map", str(small_map), "--image", str(garbage), "--camera",
                 str(folder / "camera.toml"), "--window", "1,2,3", check=False)
    assert result.returncode == 2 and "X,Y,YAW,M_D,M_THETA" in result.stderr


def test_a_camera_mounted_off_the_maps_height_is_refused(small_map, dataset, tmp_path):  # noqa: F811
    """5 cm off the map's camera height moves the horizon by most of the dilation radius: refused
    with both heights named, for a photo, a recorded dataset and a live camera; 1 cm is fine."""
    folder, _ = dataset
    text = (folder / "camera.toml").read_text()
    assert "mount_height_m = 0.75" in text
    for height, refused in ((0.80, True), (0.76, False)):
        other = tmp_path / f"at-{height}"
        other.mkdir()
        for item in folder.iterdir():
            (other / item.name).write_bytes(item.read_bytes())
        (other / "camera.toml").write_text(text.replace("mount_height_m = 0.75", f"mount_height_m = {height}"))
        photo = vgm("localize", "--map", str(small_map), "--image", str(other / "frame_0002.png"),
                    "--camera", str(other / "camera.toml"), "--json", check=False)
        recorded = vgm("-q", "eval", "--map", str(small_map), "--dataset", str(other), "--out", str(other / "out"),
                       check=False)
        for result in (photo, recorded):
            assert (result.returncode == 2) == refused, result.stderr
            if refused:
                assert "0.800 m above the floor" in result.stderr and "rendered for 0.750 m" in result.stderr
    from robot_agent._live import run_agents

    with pytest.raises(ValueError, match="rendered for 0.750 m"):
        run_agents(None, small_map, source="camera", robot_ids=["c"], seconds=1.0, connect=[],
                   camera_file=tmp_path / "at-0.8" / "camera.toml", video=str(folder / "frame_0000.png"))


def test_a_missing_or_broken_frame_stops_the_dataset_eval_before_any_matching(small_map, dataset, tmp_path,
                                                                              monkeypatch):  # noqa: F811
    """The last frame missing, or one that is not an image: an error naming it and its poses.csv line
    before the first frame is matched (not a table of 0 matched frames), without OpenCV's warnings."""
    from sim_fleet import _eval

    folder, _ = dataset
    db = open_map(small_map)

    def copy(name):
        other = tmp_path / name
        other.mkdir()
        for item in folder.iterdir():
            (other / item.name).write_bytes(item.read_bytes())
        return other

    missing, broken = copy("missing"), copy("broken")
    (missing / "frame_0004.png").unlink()
    (broken / "frame_0001.png").write_bytes(b"not an image at all")
    expected = {missing: (FileNotFoundError, "poses.csv:6: image", "frame_0004.png is missing"),
                broken: (ValueError, "poses.csv:3:", "frame_0001.png is not an image")}

    def no_matching(*args, **kwargs):
        raise AssertionError("a frame was matched before the check")

    with monkeypatch.context() as patched:
        patched.setattr(_eval, "match_frame", no_matching)
        for other, (kind, where, what) in expected.items():
            with pytest.raises(kind) as raised:
                _eval.evaluate_dataset(db, other, device="cpu")
            assert where in str(raised.value) and what in str(raised.value) and str(other) in str(raised.value)
    for other, (_, where, what) in expected.items():
        result = vgm("-q", "eval", "--map", str(small_map), "--dataset", str(other), "--out", str(other / "out"),
                     check=False)
        assert result.returncode == 2, result.stdout + result.stderr
        assert "ERROR" in result.stderr and where in result.stderr and what in result.stderr, result.stderr
        assert "WARN" not in result.stderr and "Table II" not in result.stdout, result.stderr
        assert not (other / "out" / "report.json").exists()
