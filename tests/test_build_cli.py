"""`vgm map build / info / show` end to end, as a user runs them, on the built-in floor and real IFC."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from fleet.mapdb import MapFormatError, open_map

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def vgm(*args, check=True, **kwargs):
    """Runs the real command line in a fresh process."""
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    result = subprocess.run(
        [sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True, env=env, cwd=REPO,
        timeout=600, **kwargs,
    )
    if check and result.returncode != 0:
        raise AssertionError(f"vgm {' '.join(args)} exited {result.returncode}:\n{result.stdout}\n{result.stderr}")
    return result


@pytest.fixture(scope="module")
def builtin_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("maps") / "builtin"
    vgm("-c", "test-small", "map", "build", "--grid", "0.8", "--out", str(out), "--no-progress")
    return out


def test_build_info_show_builtin(builtin_map, tmp_path):
    info = json.loads(vgm("map", "info", str(builtin_map), "--json", "--verify").stdout)
    db = open_map(builtin_map)
    assert info["templates"] == db.template_count > 300
    assert info["grid_m"] == 0.8
    assert (info["panorama_width"], info["panorama_height"]) == (350, 48)
    assert info["bytes"] == info["templates"] * 350 * 48
    assert 350 < info["free_area_m2"] < 800  # the generated floor is about 40 x 20 m
    assert info["build"]["device"] == "cpu"
    assert db.meta["model"]["source"].startswith("builtin:")
    assert (builtin_map / "model.glb").stat().st_size > 10_000
    png = tmp_path / "show.png"
    assert "picture:" in vgm("map", "show", str(builtin_map), "--out", str(png)).stdout
    image = cv2.imread(str(png))
    assert image is not None and image.shape[0] > 500 and image.shape[1] > 1000
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 8  # a drawing, not a blank page
    plain = vgm("map", "info", str(builtin_map)).stdout
    assert "templates" in plain and "350" in plain


def test_same_seed_builds_the_same_templates(builtin_map, tmp_path):
    again = tmp_path / "again"
    vgm("-q", "-c", "test-small", "map", "build", "--grid", "0.8", "--out", str(again), "--no-progress")
    a, b = open_map(builtin_map), open_map(again)
    assert a.meta["files"]["templates.npy"]["sha256"] == b.meta["files"]["templates.npy"]["sha256"]
    np.testing.assert_array_equal(a.positions, b.positions)


def test_existing_map_needs_force(builtin_map):
    before = open_map(builtin_map).meta["files"]["templates.npy"]["sha256"]
    result = vgm("-c", "test-small", "map", "build", "--grid", "0.8", "--out", str(builtin_map), check=False)
    assert result.returncode == 2 and "--force" in result.stderr and "Traceback" not in result.stderr
    assert open_map(builtin_map, verify=True).meta["files"]["templates.npy"]["sha256"] == before


def test_bad_inputs_get_clear_errors(tmp_path, bim_dir):
    broken = tmp_path / "broken.ifc"
    broken.write_bytes((bim_dir / "duplex.ifc").read_bytes()[:500_000])
    result = vgm("map", "build", "--model", str(broken), "--out", str(tmp_path / "m"), check=False)
    assert result.returncode == 2 and "broken.ifc" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "m").exists()
    result = vgm("map", "build", "--model", str(tmp_path / "missing.obj"), check=False)
    assert result.returncode == 2 and "missing.obj" in result.stderr
    result = vgm("map", "info", str(tmp_path / "no-map"), check=False)
    assert result.returncode == 2 and "no map" in result.stderr
    result = vgm("-c", "no-such-preset", "map", "build", "--out", str(tmp_path / "p"), check=False)
    assert result.returncode == 2 and "no-such-preset" in result.stderr
    result = vgm("-c", "test-small", "map", "build", "--device", "cuda:77", "--out", str(tmp_path / "d"), check=False)
    assert result.returncode == 2 and "cuda:77" in result.stderr and "not available" in result.stderr
    assert not (tmp_path / "d").exists()
    for sub in (["map", "build"], ["map", "info"], ["map", "show"], ["demo"]):
        assert "usage: vgm" in vgm(*sub, "--help").stdout


def test_killed_build_leaves_no_loadable_map(tmp_path):
    """SIGKILL in the middle of rendering: the target never appears, and the next build
    clears the dead build's temporary folder."""
    target = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": REPO}
    process = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "-q", "-c", "test-small", "map", "build", "--grid", "0.2",
         "--out", str(target), "--no-progress"],
        env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(tmp_path.glob(".killed.tmp-*/templates.npy")):
        time.sleep(0.2)
    time.sleep(1.0)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    leftovers = list(tmp_path.glob(".killed.tmp-*"))
    assert leftovers, "the build never started rendering"
    assert not target.exists()
    with pytest.raises(MapFormatError):
        open_map(leftovers[0])
    vgm("-q", "-c", "test-small", "map", "build", "--grid", "1.6", "--out", str(target), "--no-progress")
    assert open_map(target).template_count > 0
    assert not list(tmp_path.glob(".killed.tmp-*"))


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_build_removes_its_temporary_folder_at_once(tmp_path, stop):
    """SIGTERM or Ctrl-C while rendering: exit 130, and no temporary folder (GBs at full size) is left."""
    target = tmp_path / "stopped"
    process = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "-c", "test-small", "map", "build", "--grid", "0.2",
         "--out", str(target), "--no-progress", "-q"],
        env={**os.environ, "PYTHONPATH": REPO}, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True, start_new_session=True,
        # Ctrl-C reaches a foreground command with SIGINT at its default. A command started from a
        # background job of a shell without job control (`make test &` in a script) inherits SIGINT
        # ignored, which neither exec nor a new session undoes, and Python then keeps ignoring it.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(tmp_path.glob(".stopped.tmp-*/templates.npy")):
        time.sleep(0.2)
    assert list(tmp_path.glob(".stopped.tmp-*")), "the build never started rendering"
    process.send_signal(stop)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted; nothing partial was left behind" in stderr
    assert not list(tmp_path.iterdir()), sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))


def _space_footprints(ifc_path, storey_elevation):
    """xy outlines of the IfcSpace volumes on a storey, straight from ifcopenshell."""
    import ifcopenshell
    import ifcopenshell.geom
    from matplotlib.path import Path as Polygon

    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    model = ifcopenshell.open(str(ifc_path))
    footprints = []
    for space in model.by_type("IfcSpace"):
        shape = ifcopenshell.geom.create_shape(settings, space)
        verts = np.asarray(shape.geometry.verts).reshape(-1, 3)
        if abs(verts[:, 2].min() - storey_elevation) > 0.5:
            continue
        import scipy.spatial

        hull = scipy.spatial.ConvexHull(verts[:, :2])
        footprints.append(Polygon(verts[hull.vertices, :2]))
    return footprints


@pytest.mark.slow
def test_duplex_level_1_templates_stand_in_rooms(tmp_path, bim_dir):
    out = tmp_path / "duplex"
    vgm("-q", "-c", "test-small", "map", "build", "--model", str(bim_dir / "duplex.ifc"),
        "--storey", "Level 1", "--grid", "0.4", "--out", str(out), "--no-progress")
    db = open_map(out)
    assert db.meta["model"]["storey"] == "Level 1"
    assert 100 < db.template_count < 2000
    # Independent of the occupancy grid: the model's own rays find no surface nearer than
    # the robot's radius around any template, at the camera's height.
    import trimesh

    from fleet.config import load_config
    from map_builder import PanoramaRenderer, load_model
    from map_builder._build import cylinder_of

    config = load_config("test-small")
    model = load_model(bim_dir / "duplex.ifc", storey="Level 1")
    renderer = PanoramaRenderer(model, cylinder_of(config), camera_height_m=0.75, config=config.map)
    _, depth = renderer.surfaces(db.positions)
    middle = db.cylinder.height // 2
    elevation = math.atan(0.5 / db.cylinder.radius)
    nearest = (depth[:, middle - 1 : middle + 1, :] * math.cos(elevation)).min(axis=(1, 2))
    assert nearest.min() >= config.robot.radius_m - 0.06
    # And they stand inside the building's rooms (IfcSpace footprints, convex hulls).
    rooms = _space_footprints(bim_dir / "duplex.ifc", 0.0)
    assert len(rooms) >= 4
    inside = np.zeros(len(db.positions), bool)
    for room in rooms:
        inside |= room.contains_points(db.positions)
    assert inside.mean() >= 0.95
    del trimesh


@pytest.mark.slow
def test_fzk_haus_builds(tmp_path, bim_dir):
    out = tmp_path / "fzk"
    vgm("-q", "-c", "test-small", "map", "build", "--model", str(bim_dir / "AC20-FZK-Haus.ifc"),
        "--grid", "0.4", "--out", str(out), "--no-progress")
    db = open_map(out, verify=True)
    assert db.template_count > 50
    assert db.meta["model"]["sha256"] and db.meta["model"]["triangles"] > 1000
