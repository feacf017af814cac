"""The database folder: atomic writes, and loads that refuse anything incomplete."""

import json
import math
import os
import signal
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from fleet.mapdb import (
    META_FILE,
    OCCUPANCY_FILE,
    POSITIONS_FILE,
    TEMPLATES_FILE,
    MapFormatError,
    MapWriter,
    Occupancy,
    open_map,
)
from fleet.panorama import Cylinder

CAMERA = {"width": 16, "height": 12, "hfov_deg": 70.0, "mount_height_m": 0.75}
CYL = Cylinder.from_camera(CAMERA["width"], CAMERA["height"], math.radians(CAMERA["hfov_deg"]))


def _write(target, *, count=5, seed=0, force=False):
    rng = np.random.default_rng(seed)
    templates = rng.integers(0, 256, (count, CYL.height, CYL.width), dtype=np.uint8)
    occupancy = Occupancy(codes=rng.integers(0, 5, (20, 30)).astype(np.uint8), origin_xy=(-1.0, -2.0), resolution_m=0.05)
    positions = rng.uniform(0, 1, (count, 2))
    with MapWriter(target, CYL, count, force=force) as writer:
        writer.append(templates[:2])
        writer.append(templates[2:])
        writer.commit({"map_id": target.name, "grid_m": 0.2, "camera": CAMERA, "model": {"floor_z_m": 0.0},
                       "build": {}}, positions, occupancy)
    return templates, positions, occupancy


def test_round_trip(tmp_path):
    templates, positions, occupancy = _write(tmp_path / "m")
    db = open_map(tmp_path / "m", verify=True)
    np.testing.assert_array_equal(db.templates, templates)
    np.testing.assert_array_equal(db.positions, positions)
    np.testing.assert_array_equal(db.occupancy.codes, occupancy.codes)
    assert db.occupancy.origin_xy == (-1.0, -2.0)
    assert isinstance(db.templates, np.memmap)
    assert db.cylinder == CYL
    info = db.summary()
    assert info["templates"] == 5 and info["bytes"] == 5 * CYL.height * CYL.width
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_truncated_templates_are_refused(tmp_path):
    _write(tmp_path / "m")
    path = tmp_path / "m" / TEMPLATES_FILE
    os.truncate(path, path.stat().st_size - 100)
    with pytest.raises(MapFormatError, match="truncated"):
        open_map(tmp_path / "m")


def test_corrupted_files_are_refused(tmp_path):
    _write(tmp_path / "m")
    positions = tmp_path / "m" / POSITIONS_FILE
    raw = bytearray(positions.read_bytes())
    raw[-3] ^= 0xFF
    positions.write_bytes(bytes(raw))
    with pytest.raises(MapFormatError, match="checksum"):
        open_map(tmp_path / "m")

    _write(tmp_path / "n")
    templates = tmp_path / "n" / TEMPLATES_FILE
    with open(templates, "r+b") as stream:
        stream.seek(-10, os.SEEK_END)
        stream.write(b"\x00\x01\x02")
    open_map(tmp_path / "n")  # sizes still agree: only --verify reads every byte
    with pytest.raises(MapFormatError, match="checksum"):
        open_map(tmp_path / "n", verify=True)

    _write(tmp_path / "o")
    (tmp_path / "o" / OCCUPANCY_FILE).write_bytes(b"not an npy file at all")
    with pytest.raises(MapFormatError, match="not a valid .npy"):
        open_map(tmp_path / "o")


def test_meta_problems_are_refused(tmp_path):
    _write(tmp_path / "m")
    meta_path = tmp_path / "m" / META_FILE
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(MapFormatError, match="version 99"):
        open_map(tmp_path / "m")
    meta["counts"]["templates"] = 6
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(MapFormatError, match="meta.json says"):
        open_map(tmp_path / "m")
    meta_path.write_text("{ not json")
    with pytest.raises(MapFormatError, match="unreadable"):
        open_map(tmp_path / "m")
    meta_path.unlink()
    with pytest.raises(MapFormatError, match="interrupted"):
        open_map(tmp_path / "m")
    with pytest.raises(MapFormatError, match="not a folder"):
        open_map(tmp_path / "nothing-here")


def test_interrupted_write_leaves_nothing(tmp_path):
    target = tmp_path / "m"
    with pytest.raises(RuntimeError):
        with MapWriter(target, CYL, 3) as writer:
            writer.append(np.zeros((1, CYL.height, CYL.width), np.uint8))
            raise RuntimeError("render failed")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_while_the_writer_opens_leaves_nothing(tmp_path, monkeypatch):
    """Ctrl-C after the folder and the templates' file exist but before the block starts (no __exit__ then)."""
    real_open_memmap = np.lib.format.open_memmap

    def interrupted(path, **kwargs):
        real_open_memmap(path, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(np.lib.format, "open_memmap", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with MapWriter(tmp_path / "m", CYL, 3):
            pytest.fail("the block must not start")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_the_swap_waits_till_the_new_map_stands(tmp_path, monkeypatch, stop):
    """SIGINT or SIGTERM between moving the old map aside and the new one in: handled after both renames."""
    target = tmp_path / "m"
    _write(target)
    real_replace, renames = os.replace, []

    def signalled_replace(source, destination):
        renames.append(Path(destination).name)
        if renames[-1].startswith(".m.old-"):
            signal.raise_signal(stop)  # the old map is aside, the new one not yet in
        real_replace(source, destination)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", signalled_replace)
    previous_handler = signal.signal(stop, interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            _write(target, seed=1, force=True)
    finally:
        signal.signal(stop, previous_handler)
    assert renames[-3:-1] == ["meta.json", renames[-2]] and renames[-1] == "m", renames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]
    replaced = np.random.default_rng(1).integers(0, 256, (5, CYL.height, CYL.width), dtype=np.uint8)
    np.testing.assert_array_equal(open_map(target, verify=True).templates, replaced)


def test_existing_map_is_kept_until_a_new_one_commits(tmp_path):
    target = tmp_path / "m"
    templates, _, _ = _write(target)
    with pytest.raises(FileExistsError, match="--force"):
        _write(target)
    with pytest.raises(RuntimeError):
        with MapWriter(target, CYL, 5, force=True) as writer:
            writer.append(np.zeros((5, CYL.height, CYL.width), np.uint8))
            raise RuntimeError("interrupted")
    np.testing.assert_array_equal(open_map(target, verify=True).templates, templates)
    replaced, _, _ = _write(target, seed=1, force=True)
    np.testing.assert_array_equal(open_map(target, verify=True).templates, replaced)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_writer_checks_counts(tmp_path):
    with MapWriter(tmp_path / "m", CYL, 3) as writer:
        with pytest.raises(ValueError, match="does not fit"):
            writer.append(np.zeros((4, CYL.height, CYL.width), np.uint8))
        writer.append(np.zeros((2, CYL.height, CYL.width), np.uint8))
        with pytest.raises(ValueError, match="only 2 of 3"):
            writer.commit({}, np.zeros((3, 2)), Occupancy(np.zeros((2, 2), np.uint8), (0.0, 0.0), 0.05))
    assert not (tmp_path / "m").exists()


# --- hostile meta.json (issue 25): every field checked, the message names it ---


def _set(*path_and_value):
    """An edit of meta.json: the keys down to a field, then its value (``...`` deletes it)."""
    *parents, last, value = path_and_value

    def edit(meta):
        for key in parents:
            meta = meta[key]
        if value is ...:
            del meta[last]
        else:
            meta[last] = value
    return edit


@pytest.mark.parametrize("edit, field", [
    (_set("map_id", ...), "'map_id' is missing"),  # open_map took it
    (_set("map_id", "../../x"), "'map_id' must be"),  # open_map took it: a map id becomes a folder and a Zenoh key
    (_set("map_id", ".."), "'map_id' must be"),
    (_set("occupancy", "resolution_m", 0), r"'occupancy.resolution_m' must be in \[0.005, 1\], got 0"),  # open_map took it
    (_set("grid_m", 1e-300), r"'grid_m' must be in \[0.01, 10\]"),  # open_map took it
    (_set("format_version", True), "format version True"),  # open_map took it: True == 1
    (_set("occupancy", "origin_xy", "ab"), "'occupancy.origin_xy' must be"),  # open_map took it
    (_set("occupancy", "origin_xy", [1e308, 0.0]), r"'occupancy.origin_xy.0' must be in \[-100000, 100000\]"),
    (_set("occupancy", "shape", [20]), r"'occupancy.shape' must be \[rows, cols\]"),
    (_set("counts", "templates", "5"), "'counts.templates' must be an integer"),
    (_set("camera", "width", 2**40), r"'camera.width' must be in \[8, 4096\]"),
    (_set("cylinder", "radius", 1.0), r"'cylinder.radius' must be its width / 2 pi \(Eq. 13\)"),
    (_set("cylinder", "reference_radius", 1.0), "'cylinder' .* is not the camera's"),
    (_set("model", "floor_z_m", "low"), "'model.floor_z_m' must be a number"),
    (_set("start_xy", [0.0, "x"]), "'start_xy.1' must be a number"),
    (_set("files", []), "'files' must be an object"),  # was a TypeError, reported as incomplete
    (_set("files", "../../../etc/passwd", {"bytes": 1, "sha256": "0" * 64}), "not a file name inside the map's folder"),
    (_set("files", "positions.npy", "sha256", "xyz"), "'files.positions.npy.sha256' must be 64 hex digits"),
    (_set("files", "positions.npy", "bytes", -1), r"'files.positions.npy.bytes' must be in \[0,"),
])
def test_every_field_of_meta_json_is_checked_and_named(tmp_path, edit, field):
    _write(tmp_path / "m")
    meta_path = tmp_path / "m" / META_FILE
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(MapFormatError, match=field):
        open_map(tmp_path / "m")


def test_a_meta_json_nested_deep_huge_or_with_nan_is_refused_with_little_memory(tmp_path):
    _write(tmp_path / "m")
    meta_path = tmp_path / "m" / META_FILE
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "build": {"notes": "[" * 200_000}}))
    open_map(tmp_path / "m")  # brackets inside a string do not nest
    meta_path.write_text("[" * 200_000 + "]" * 200_000)  # was RecursionError
    with pytest.raises(MapFormatError, match="unreadable .*nests deeper than 16"):
        open_map(tmp_path / "m")
    meta_path.write_text(json.dumps({**meta, "grid_m": float("nan")}))
    with pytest.raises(MapFormatError, match="NaN"):
        open_map(tmp_path / "m")
    meta_path.write_text(json.dumps({**meta, "build": {"log": "x" * (40 << 20)}}))  # was read and parsed
    tracemalloc.start()
    try:
        with pytest.raises(MapFormatError, match="over 16777216 bytes"):
            open_map(tmp_path / "m")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 40 << 20, peak  # the bound's read, not the file
