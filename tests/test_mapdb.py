"""The database folder: atomic writes, and loads that refuse anything incomplete."""

import json
import os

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

CYL = Cylinder(reference_radius=10.5, width=66, radius=66 / (2 * np.pi), height=12)


def _write(target, *, count=5, seed=0, force=False):
    rng = np.random.default_rng(seed)
    templates = rng.integers(0, 256, (count, CYL.height, CYL.width), dtype=np.uint8)
    occupancy = Occupancy(codes=rng.integers(0, 5, (20, 30)).astype(np.uint8), origin_xy=(-1.0, -2.0), resolution_m=0.05)
    positions = rng.uniform(0, 1, (count, 2))
    with MapWriter(target, CYL, count, force=force) as writer:
        writer.append(templates[:2])
        writer.append(templates[2:])
        writer.commit({"map_id": target.name, "grid_m": 0.2, "camera": {}, "model": {}, "build": {}}, positions, occupancy)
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
    assert info["templates"] == 5 and info["bytes"] == 5 * 12 * 66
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
