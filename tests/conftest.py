"""Shared fixtures: the real IFC files, the Warp devices present, small configs."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
BIM = SHARED / "data" / "bim"


def warp_devices() -> list[str]:
    """Every Warp device here: the CPU, and each CUDA GPU when there is one."""
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    # A GPU machine's Warp may ship without its CPU compiler: then only the GPUs.
    return (["cpu"] if wp.is_cpu_available() else []) + [str(d) for d in wp.get_cuda_devices()]


def pytest_generate_tests(metafunc):
    # Device-dependent tests take a `device` argument and run on every device present.
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", warp_devices())


@pytest.fixture(scope="session")
def bim_dir() -> Path:
    if not BIM.is_dir():
        pytest.skip(f"the shared building models are not at {BIM}")
    return BIM


@pytest.fixture(scope="session")
def small_config():
    """The test-small preset: the default geometry on a 64 x 48 camera (W = 350)."""
    from fleet.config import load_config

    return load_config("test-small")


def box_room_model():
    """A 10 x 6 x 3 m room with a pillar, a desk and a doorway into a 4 x 6 m side room."""
    import numpy as np
    import trimesh

    from map_builder import Element
    from map_builder._model import merge_parts

    parts = []

    def box(name, kind, extents, centre):
        mesh = trimesh.creation.box(extents=extents)
        mesh.apply_translation(centre)
        parts.append((Element(name, kind), mesh.vertices, mesh.faces))

    box("floor", "floor", (14.4, 6.4, 0.2), (7.0, 3.0, -0.1))
    box("ceiling", "ceiling", (14.4, 6.4, 0.2), (7.0, 3.0, 3.1))
    box("south", "wall", (14.4, 0.2, 3.0), (7.0, -0.1, 1.5))
    box("north", "wall", (14.4, 0.2, 3.0), (7.0, 6.1, 1.5))
    box("west", "wall", (0.2, 6.0, 3.0), (-0.1, 3.0, 1.5))
    box("east", "wall", (0.2, 6.0, 3.0), (14.1, 3.0, 1.5))
    # The partition at x = 10 with a 1.2 m doorway between y = 2.4 and 3.6, and a door leaf in it.
    box("partition-a", "wall", (0.12, 2.4, 3.0), (10.0, 1.2, 1.5))
    box("partition-b", "wall", (0.12, 2.4, 3.0), (10.0, 4.8, 1.5))
    box("partition-lintel", "wall", (0.12, 1.2, 0.9), (10.0, 3.0, 2.55))
    box("door", "door", (0.04, 1.2, 2.1), (10.0, 3.0, 1.05))
    box("pillar", "pillar", (0.4, 0.4, 3.0), (3.0, 2.0, 1.5))
    box("desk", "furniture", (1.2, 0.6, 0.75), (7.0, 4.5, 0.375))
    return merge_parts(parts, source="test:box-room", source_sha256="0" * 64)


@pytest.fixture(scope="session")
def box_room():
    return box_room_model()


@pytest.fixture(scope="session")
def small_floor(tmp_path_factory):
    """The built-in floor at the 64 x 48 test camera on a 0.8 m grid (797 templates), built once."""
    import subprocess
    import sys
    from pathlib import Path

    from fleet.mapdb import open_map

    out = tmp_path_factory.mktemp("maps") / "small-floor"
    subprocess.run([sys.executable, "-m", "fleet.cli", "-q", "-c", "test-small", "map", "build", "--grid", "0.8",
                    "--out", str(out), "--no-progress"], check=True, timeout=300,
                   cwd=Path(__file__).resolve().parents[1])
    return open_map(out)
