"""Rerun recordings of robot logs (robot_agent.write_recording): written as .rrd, read back with Rerun's own reader."""

from __future__ import annotations

import base64
import math
from collections import Counter

import cv2
import numpy as np
import pytest

import robot_agent._rerun as rerun_view
from fleet import logs
from robot_agent import default_rrd_path, robot_ids, write_recording
from fleet.mapdb import MapFormatError, MapWriter, Occupancy, open_map
from fleet.panorama import Cylinder, yaw2column

W, H = 64, 8
CYL = Cylinder(reference_radius=W / (2 * np.pi), width=W, radius=W / (2 * np.pi), height=H)
EDGE_COLUMNS = (5, 17, 30, 41, 52)  # every template's edges: these columns, every row


@pytest.fixture(autouse=True)
def strict_rerun():
    import rerun as rr

    rr.set_strict_mode(True)  # a bad log call raises instead of warning
    yield
    rr.set_strict_mode(False)


def _tiny_map(path):
    """3 x 3 templates on a 1 m grid; template i has its edges (255) at EDGE_COLUMNS + i, dilated to 128 beside."""
    positions = np.array([(x, y) for y in (1.0, 2.0, 3.0) for x in (1.0, 2.0, 3.0)])
    templates = np.zeros((len(positions), H, W), np.uint8)
    for i in range(len(positions)):
        for c in EDGE_COLUMNS:
            templates[i, :, (c + i - 1) % W] = 128
            templates[i, :, (c + i + 1) % W] = 128
            templates[i, :, (c + i) % W] = 255
    codes = np.full((40, 40), Occupancy.DRIVABLE, np.uint8)
    codes[:2] = Occupancy.OBSTACLE  # the south wall, y in [0, 0.2)
    with MapWriter(path, CYL, len(positions)) as writer:
        writer.append(templates)
        writer.commit({"map_id": "tiny", "grid_m": 1.0}, positions, Occupancy(codes, (0.0, 0.0), 0.1))
    return open_map(path)


def _query_at(template_index: int, yaw: float, yaw_offset: float = 0.0):
    """The edges a camera at template ``template_index``'s position and robot yaw ``yaw`` sees: the
    template's edge columns within 20 columns of the optical axis, as (rows, offsets)."""
    axis = int(round(float(yaw2column(yaw + yaw_offset, W)))) % W
    rows, offsets = [], []
    for c in EDGE_COLUMNS:
        o = ((c + template_index - axis + W // 2) % W) - W // 2
        if abs(o) <= 20:
            rows += list(range(H))
            offsets += [o] * H
    return np.array(rows, np.int16), np.array(offsets, np.int16)


def _write_log(path, *, truth=True, seconds=3.0, yaw_offset=0.0, flush_s=0.5):
    """A robot standing still at template 4 (2, 2) with yaw 0.5: fused poses at 10 Hz with a growing covariance,
    three requests (camera JPEG, edges); replies: ok and accepted, ok and rejected (a wrong pose), and a failure."""
    yaw = 0.5
    rows, offsets = _query_at(4, yaw, yaw_offset)
    accepted = rejected = 0
    replies = {1: (0, "ok", (2.02, 1.98, yaw)), 2: (1, "ok", (3.0, 3.0, yaw + 1.0)), 3: (2, "no_worker", None)}
    jpeg = base64.b64encode(cv2.imencode(".jpg", np.full((24, 32), 128, np.uint8))[1].tobytes()).decode()
    with logs.LogWriter(path, flush_s=flush_s) as log:
        for k in range(int(seconds * 10)):
            t = int(k * 1e8)
            if k in (5, 15, 25):
                seq = k // 10
                header = {"seq": seq, "map_id": "tiny", "capture_time_ns": t, "edge_fraction": 0.05,
                          "yaw_offset_rad": yaw_offset,
                          "window": None if seq == 0 else {"x": 2.0, "y": 2.0, "yaw": yaw, "m_d": 0.5, "m_theta": 0.3}}
                log.write("/camera/image", t, {"timestamp": logs.stamp(t), "frame_id": "camera", "data": jpeg,
                                               "format": "jpeg"})
                log.write("/vgm/request", t, {"timestamp": logs.stamp(t), "header": header,
                                              "rows": logs.array_b64(rows), "offsets": logs.array_b64(offsets)})
            if k - 1 in (5, 15, 25):
                seq, status, pose = replies[(k - 1) // 10 + 1]
                log.write("/vgm/reply", t, {"timestamp": logs.stamp(t), "header": {
                    "status": status, "reason": "" if pose else "no worker", "seq": seq,
                    "pose": list(pose) if pose else None, "score": 0.9 if seq == 0 else (0.3 if pose else None),
                    "capture_time_ns": t - int(1e8), "covariance": None}})
                accepted += seq == 0
                rejected += seq == 1
            cov = np.diag([0.01 + 0.001 * k, 0.04 + 0.001 * k, 0.01])
            log.write("/robot/pose", t, logs.pose_in_frame(t, 2.0, 2.0, yaw))
            log.write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": 2.0, "y": 2.0, "yaw": yaw,
                                          "covariance": cov.ravel().tolist(), "accepted": accepted,
                                          "rejected": rejected, "lost": k > 25})
            if truth:
                log.write("/truth/pose", t, logs.pose_in_frame(t, 2.0 + 0.01 * k, 2.0, yaw))
        log.write("/nav/goal", 0, logs.pose_in_frame(0, 3.0, 3.0, 0.0))
    return path


def _entities(rrd) -> Counter:
    """Rows per entity path in an .rrd, as Rerun reads it."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    for chunk in RrdReader(rrd).stream().collect().stream():
        rows[chunk.entity_path] += chunk.num_rows
    return rows


def _blobs(rrd, entity: str) -> list[bytes]:
    """The encoded images of ``entity``, in time order."""
    from rerun.chunk import RrdReader

    found = []
    for chunk in RrdReader(rrd).stream().collect().stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        blob = next(name for name in batch.schema.names if name.endswith("blob"))
        times = next(name for name in batch.schema.names if name == rerun_view.TIMELINE)
        for t, value in zip(batch.column(times).to_pylist(), batch.column(blob).to_pylist()):
            found.append((t, bytes(value[0])))
    return [b for _, b in sorted(found)]


def test_recording_holds_map_trajectories_covariance_fixes_and_fig6(tmp_path):
    db = _tiny_map(tmp_path / "tiny")
    path = _write_log(tmp_path / "robot-7.mcap")
    rrd = write_recording([path], rrd=tmp_path / "out" / "fleet.rrd", db=db,
                          options=rerun_view.Options(ellipse_every_s=0.0))
    rows = _entities(rrd)
    assert rows["/world/map"] == 1 and rows["/world/templates"] == 1
    for track in ("truth", "fused"):
        assert rows[f"/world/robot-7/{track}/path"] == 1
        assert rows[f"/world/robot-7/{track}/pose"] == 30 + 1  # 30 poses and the static style
    assert rows["/world/robot-7/fused/covariance"] == 30 + 1
    assert rows["/world/robot-7/fused/heading"] == 30 + 1
    assert rows["/world/robot-7/fixes/accepted"] == 1 and rows["/world/robot-7/fixes/rejected"] == 1
    assert rows["/world/robot-7/fix"] == 2  # the two replies with a pose
    assert rows["/world/robot-7/window"] == 3  # cleared for the global request, boxes for the others
    assert rows["/world/robot-7/goals"] == 1
    assert rows["/match/robot-7/fig6"] == 2 and rows["/match/robot-7/log"] == 3
    assert rows["/camera/robot-7"] == 3
    assert rows["/plots/robot-7/score"] == 2
    assert rows["/plots/robot-7/xy_error_m"] == 30 and rows["/plots/robot-7/sigma_xy_m"] == 30
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert {n for c in reader.stream().collect().stream() for n in c.timeline_names} == {rerun_view.TIMELINE}
    assert len(reader.blueprints()) == 1  # the layout: map, Fig. 6, camera, plots

    # Fig. 6 of the right reply: every query edge on a template edge (white); of the wrong one: none (magenta).
    right, wrong = (cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                    for b in _blobs(rrd, "/match/robot-7/fig6"))
    white = (right == 255).all(axis=2)
    magenta = (right[..., 0] == 255) & (right[..., 1] == 0) & (right[..., 2] == 255)
    assert white.sum() > 0 and magenta.sum() == 0
    assert ((wrong[..., 0] == 255) & (wrong[..., 1] == 0) & (wrong[..., 2] == 255)).sum() > 0
    assert not (wrong == 255).all(axis=2).any()


def test_the_camera_mount_yaw_offset_moves_the_query_with_it(tmp_path):
    db = _tiny_map(tmp_path / "tiny")
    path = _write_log(tmp_path / "r.mcap", yaw_offset=math.pi / 2)
    rrd = write_recording([path], rrd=tmp_path / "r.rrd", db=db, options=rerun_view.Options(camera=False))
    right = cv2.imdecode(np.frombuffer(_blobs(rrd, "/match/r/fig6")[0], np.uint8), cv2.IMREAD_COLOR)
    assert (right == 255).all(axis=2).sum() > 0
    assert not ((right[..., 0] == 255) & (right[..., 1] == 0)).any()  # BGR magenta (255, 0, 255): none
    assert "/camera/r" not in _entities(rrd)


def test_several_logs_one_recording_and_ids_from_file_names(tmp_path):
    db = _tiny_map(tmp_path / "tiny")
    a = _write_log(tmp_path / "a" / "robot.mcap")
    b = _write_log(tmp_path / "b" / "robot.mcap", truth=False)
    rrd = write_recording([a, b], rrd=tmp_path / "both.rrd", db=db)
    rows = _entities(rrd)
    assert rows["/world/robot/fused/path"] == 1
    assert rows["/world/b%2Frobot/fused/path"] == 1 or rows["/world/b\\/robot/fused/path"] == 1
    assert robot_ids([a, b]) == ["robot", "b/robot"]


def test_a_log_without_truth_has_no_truth_entities(tmp_path):
    db = _tiny_map(tmp_path / "tiny")
    rrd = write_recording([_write_log(tmp_path / "n.mcap", truth=False)], rrd=tmp_path / "n.rrd", db=db)
    rows = _entities(rrd)
    assert not [e for e in rows if "truth" in e or "xy_error" in e]
    assert rows["/world/n/fused/pose"] == 31 and rows["/match/n/fig6"] == 2


def test_an_empty_log_gives_the_map_alone(tmp_path):
    db = _tiny_map(tmp_path / "tiny")
    empty = tmp_path / "empty.mcap"
    logs.LogWriter(empty).close()
    rrd = write_recording([empty], rrd=tmp_path / "e.rrd", db=db)
    rows = _entities(rrd)
    assert rows["/world/map"] == 1
    assert not [e for e in rows if e.startswith(("/world/empty", "/match", "/camera", "/plots"))]


def test_a_truncated_log_draws_what_it_holds(tmp_path):
    path = _write_log(tmp_path / "cut.mcap", flush_s=0.0)  # a chunk per message, as a long run has many
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    rrd = write_recording([path], rrd=tmp_path / "cut.rrd")
    rows = _entities(rrd)
    assert 0 < rows["/world/cut/fused/pose"] - 1 < 30


def test_without_a_map_the_trajectories_are_still_drawn(tmp_path):
    rrd = write_recording([_write_log(tmp_path / "m.mcap")], rrd=tmp_path / "m.rrd", db=None)
    rows = _entities(rrd)
    assert "/world/map" not in rows and "/match/m/fig6" not in rows
    assert rows["/world/m/fused/pose"] == 31 and rows["/world/m/fixes/accepted"] == 1


def test_missing_inputs_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no MCAP log"):
        write_recording([tmp_path / "nothing.mcap"], rrd=tmp_path / "x.rrd")
    with pytest.raises(MapFormatError, match="no map"):
        logs.find_map(tmp_path / "x.mcap", tmp_path / "no-map")
    path = _write_log(tmp_path / "x.mcap")
    assert logs.find_map(path, search=[tmp_path / "elsewhere"]) is None  # a warning, no crash
    _tiny_map(tmp_path / "maps" / "tiny")
    assert logs.find_map(path).map_id == "tiny"  # maps/ beside the log's folder


def test_cli_play_writes_the_recording_beside_the_log_and_refuses_a_bad_map(tmp_path, capsys):
    from fleet.cli import main

    _tiny_map(tmp_path / "maps" / "tiny")
    path = _write_log(tmp_path / "robot-1.mcap")
    assert main(["-q", "play", str(path), "--rerun"]) == 0
    assert "rerun recording" in capsys.readouterr().out
    rows = _entities(tmp_path / "robot-1.rrd")
    assert rows["/world/robot-1/replayed/path"] == 1 and rows["/world/map"] == 1
    assert main(["-q", "play", str(path), "--rerun-to", str(tmp_path / "x.rrd"), "--map", str(tmp_path / "none")]) == 2
    assert not (tmp_path / "x.rrd").exists()


def test_write_recording_takes_the_map_folder_and_refuses_a_bad_one_before_writing(tmp_path):
    _tiny_map(tmp_path / "elsewhere" / "tiny")
    path = _write_log(tmp_path / "robot-2.mcap")
    assert default_rrd_path(path) == tmp_path / "robot-2.rrd"
    rrd = write_recording([path], rrd=default_rrd_path(path), map_dir=tmp_path / "elsewhere" / "tiny",
                          replayed={"robot-2": np.array([[0.0, 2.0, 2.0, 0.5], [0.1, 2.1, 2.0, 0.5]])})
    rows = _entities(rrd)
    assert rows["/world/map"] == 1 and rows["/world/robot-2/replayed/path"] == 1
    with pytest.raises(MapFormatError):
        write_recording([path], rrd=tmp_path / "bad.rrd", map_dir=tmp_path / "none")
    assert not (tmp_path / "bad.rrd").exists()


def test_a_wall_clock_log_is_on_a_timestamp_timeline_and_its_metadata_names_the_map(tmp_path):
    """Logs are stamped in Unix time (the run's start plus the robot's clock): the timeline shows
    dates, not durations from 1970; the map comes from the log's metadata."""
    from fleet.config import load_config
    from rerun.chunk import RrdReader

    start_ns = 1_750_000_000_000_000_000
    path = tmp_path / "wall.mcap"
    with logs.LogWriter(path) as log:
        log.add_metadata(logs.RUN_METADATA, logs.run_metadata(robot_id="wall", map_id="tiny",
                                                              config=load_config("test-small"), start_time_ns=start_ns))
        for k in range(5):
            t = logs.log_time_ns(start_ns, 0.1 * k)
            log.write("/robot/fused", t, {"timestamp": logs.stamp(t), "x": 2.0, "y": 2.0, "yaw": 0.0,
                                          "covariance": np.eye(3).ravel().tolist(), "accepted": 0, "rejected": 0,
                                          "lost": False})
    _tiny_map(tmp_path / "maps" / "tiny")
    assert logs.map_id_of(path) == "tiny" and logs.find_map(path).map_id == "tiny"
    rrd = write_recording([path], rrd=tmp_path / "wall.rrd")
    assert _entities(rrd)["/world/map"] == 1
    for chunk in RrdReader(rrd).stream().collect().stream():
        if chunk.entity_path == "/world/wall/fused/pose" and chunk.num_rows > 1:
            times = chunk.to_record_batch().column(rerun_view.TIMELINE).to_pylist()
            assert times[0].year >= 2025  # a timestamp (datetime), not a duration
            break
    else:
        raise AssertionError("no fused poses in the recording")


def test_match_image_puts_the_query_at_the_replied_yaw_across_the_seam():
    template = np.zeros((H, W), np.uint8)
    template[:, [62, 63, 0, 1]] = 255
    rows = np.repeat(np.arange(H), 4).astype(np.int16)
    offsets = np.tile([-2, -1, 0, 1], H).astype(np.int16)
    image, first = rerun_view.match_image(template, rows, offsets, axis_column=0)
    assert image.shape == (H, 8, 3) and first == 60  # 4 columns and half their span (2) each side
    assert (image == 255).all(axis=2).sum() == 4 * H
    full, first = rerun_view.match_image(template, rows, offsets, axis_column=10, full_panorama=True)
    assert full.shape == (H, W, 3) and first == 0
    assert (full[:, [8, 9, 10, 11]] == (255, 0, 255)).all()  # off the edges: magenta
    assert (full[:, [62, 63, 0, 1], 1] == 255).all()  # the template's edges: green


def test_covariance_ellipses_lie_at_two_sigma():
    cov = np.array([[[0.25, 0.1], [0.1, 0.09]], [[1.0, 0.0], [0.0, 4.0]]])
    xy = np.array([[1.0, 2.0], [-3.0, 0.5]])
    outlines = rerun_view.covariance_ellipses(xy, cov)
    assert outlines.shape == (2, rerun_view.ELLIPSE_POINTS + 1, 2)
    for mean, c, outline in zip(xy, cov, outlines):
        d = outline - mean
        mahalanobis = np.sqrt(np.einsum("pi,ij,pj->p", d, np.linalg.inv(c), d))
        np.testing.assert_allclose(mahalanobis, 2.0, rtol=1e-9)
    bad = rerun_view.covariance_ellipses(xy[:1], np.full((1, 2, 2), np.nan))
    np.testing.assert_allclose(bad[0], np.repeat(xy[:1], rerun_view.ELLIPSE_POINTS + 1, axis=0))


def test_occupancy_rows_are_flipped_for_the_grid_map_and_png_decodes():
    codes = np.zeros((3, 4), np.uint8)
    codes[0] = Occupancy.OBSTACLE  # the smallest y
    rgba = rerun_view.occupancy_rgba(Occupancy(codes, (0.0, 0.0), 1.0))
    assert (rgba[-1] == rerun_view.OCCUPANCY_RGBA[Occupancy.OBSTACLE]).all()
    assert (rgba[0, :, 3] == 0).all()  # outside: transparent
    image = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    decoded = cv2.imdecode(np.frombuffer(rerun_view.png_bytes(image), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(decoded[..., ::-1], image)


def test_fix_verdicts_from_the_gate_counters():
    robot = logs.RobotLog("r", None)
    robot.fused_t = np.array([0, 10, 20, 30, 40], np.int64)
    robot.fused_counts = np.array([[0, 0], [0, 0], [1, 0], [1, 1], [1, 1]])
    robot.replies = [(5, {"status": "ok", "pose": [0, 0, 0]}),
                     (15, {"status": "ok", "pose": {"x": 0, "y": 0, "yaw": 0}}),  # the wire's form
                     (25, {"status": "ok", "pose": [0, 0, 0]}), (35, {"status": "overloaded", "pose": None})]
    assert rerun_view.fix_verdicts(robot) == ["initial", "accepted", "rejected", "failed"]


def test_spawn_starts_the_environments_viewer_on_the_file(tmp_path, monkeypatch):
    import sys
    import time

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "rerun").write_text(f"#!/bin/sh\necho \"$@\" > {tmp_path / 'argv'}\n")
    (bin_dir / "rerun").chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(bin_dir / "python"))
    rrd = write_recording([_write_log(tmp_path / "s.mcap")], rrd=tmp_path / "s.rrd", spawn=True)
    deadline = time.monotonic() + 10
    while not (tmp_path / "argv").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert (tmp_path / "argv").read_text().strip() == str(rrd)
