"""The layer contracts in pyproject.toml ([tool.importlinter]) hold, and they do catch a break."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("fleet", "map_builder", "matcher_worker", "robot_agent", "scheduler", "sim_fleet")
LINT_IMPORTS = str(Path(sys.executable).parent / "lint-imports")


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([LINT_IMPORTS, "--no-cache"], cwd=root, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})


def copy_of_the_checkout(tmp_path: Path) -> Path:
    shutil.copy2(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    for package in PACKAGES:
        shutil.copytree(REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def test_the_contracts_hold():
    result = lint_imports(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Contracts: 3 kept, 0 broken." in result.stdout


def test_the_base_importing_the_simulator_breaks_the_layers(tmp_path):
    root = copy_of_the_checkout(tmp_path)
    query = root / "fleet" / "query.py"
    query.write_text(query.read_text() + "\n\ndef _upwards():\n    from sim_fleet import evaluate  # noqa: F401\n")
    result = lint_imports(root)
    assert result.returncode == 1
    assert "fleet.query -> sim_fleet" in result.stdout, result.stdout


def test_a_private_reach_in_and_a_cycle_break_their_contracts(tmp_path):
    root = copy_of_the_checkout(tmp_path)
    (root / "scheduler" / "_peek.py").write_text("from matcher_worker._kernels import score_reference  # noqa\n")
    (root / "scheduler" / "_loop_a.py").write_text("from . import _loop_b  # noqa: F401\n")
    (root / "scheduler" / "_loop_b.py").write_text("from . import _loop_a  # noqa: F401\n")
    result = lint_imports(root)
    assert result.returncode == 1
    assert "scheduler._peek -> matcher_worker._kernels" in result.stdout, result.stdout
    assert "No cycles are allowed in scheduler" in result.stdout, result.stdout
