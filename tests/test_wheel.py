"""The built wheel works on its own: installed into a fresh venv, away from the checkout."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PRODUCT = ("pyproject.toml", "README.md", "configs", "fleet", "map_builder", "matcher_worker", "robot_agent",
           "scheduler", "sim_fleet")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv with only the wheel installed (no deps: it borrows this venv's, not the checkout)."""
    root = tmp_path_factory.mktemp("wheel")
    source = root / "source"  # a copy, so that the build leaves nothing in the checkout
    source.mkdir()
    for name in PRODUCT:
        item = REPO / name
        if item.is_dir():
            shutil.copytree(item, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(item, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(root / "dist"), str(source)], check=True, timeout=300, cwd=root)
    (wheel,) = (root / "dist").glob("panorama_vgm_fleet-*.whl")
    env = root / "env"
    venv.create(env, with_pip=False)
    python = env / "bin" / "python"
    site = Path(subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # The third-party packages of this venv, after the fresh one's own (its wheel comes first).
    (site / "borrowed.pth").write_text(sysconfig.get_path("purelib") + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
                   check=True, timeout=300, cwd=root)
    return env


def run(env: Path, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VGM_CONFIG_DIR")}
    return subprocess.run([str(env / "bin" / "vgm"), *args], capture_output=True, text=True, timeout=120, cwd=cwd,
                          env=clean)


def test_the_wheel_carries_the_configs_and_every_command(installed, small_floor, tmp_path):
    where = subprocess.run([installed / "bin" / "python", "-c", "import fleet, fleet.config as c; "
                            "print(fleet.__file__); print(c.config_dir())"], capture_output=True, text=True,
                           cwd=tmp_path, check=True).stdout.split()
    assert not Path(where[0]).is_relative_to(REPO), where  # the installed copy, not the checkout
    assert (Path(where[1]) / "default.toml").is_file() and (Path(where[1]) / "zenoh" / "client.json5").is_file()
    info = run(installed, "-c", "test-small", "map", "info", str(small_floor.path), "--json", cwd=tmp_path)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["templates"] == len(small_floor.positions)
    help_text = run(installed, "--help", cwd=tmp_path).stdout
    for command in ("map", "worker", "pool", "scheduler", "router", "status", "play", "agent", "demo", "loadtest"):
        assert f"    {command} " in help_text, command
