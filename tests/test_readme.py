"""README's commands are true: each parses with the real `vgm` parser, the synopsis names only
options that exist, and the quick ones run as written."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fleet.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"```sh\n(.*?)```", README, flags=re.DOTALL)
VGM = [sys.executable, "-m", "fleet.cli"]


def commands_of(block: str) -> list[str]:
    """The ``vgm ...`` commands of a shell block: prompts (``host A$``), comments, ``&``, ``&&``
    and loops' variables taken away."""
    found = []
    for line in block.replace("\\\n", " ").splitlines():
        line = re.sub(r"^\s*[\w ]*\$\s+", "", line)  # a host's prompt
        line = re.sub(r"\s#\s.*$|^#.*$", "", line)
        line = re.sub(r"^for (\w+) in (\S+).*?; do ", lambda m: f"{m.group(1)}={m.group(2)} ", line)
        loop = re.match(r"^(\w+)=(\S+) (.*?)(?:&\s*)?done$", line)
        if loop:
            line = loop.group(3).replace("$" + loop.group(1), loop.group(2))
        for part in line.split("&&"):
            part = part.strip().removesuffix("&").strip()
            if part.startswith("vgm "):
                found.append(part)
    return found


SYNOPSIS = next(b for b in BLOCKS if "vgm map build [" in b)
EXAMPLES = [c for b in BLOCKS if b is not SYNOPSIS for c in commands_of(b)]


def subcommand_parser(words: list[str]):
    parser = build_parser()
    for word in words:
        choices = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
        if word not in choices:
            break
        parser = choices[word]
        if not any(a.__class__.__name__ == "_SubParsersAction" for a in parser._actions):
            break
    return parser


def test_the_readme_has_examples_to_check():
    assert len(EXAMPLES) >= 30, EXAMPLES


@pytest.mark.parametrize("line", SYNOPSIS.strip().splitlines())
def test_each_synopsis_option_exists(line):
    words = line.split()
    parser = subcommand_parser(words[1:3])
    assert parser.prog != "vgm", f"{line}: no such command"
    for option in re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", line):
        assert option in parser._option_string_actions, f"{line}: {parser.prog} has no {option}"


@pytest.mark.parametrize("command", EXAMPLES)
def test_each_example_parses(command):
    try:
        args = build_parser().parse_args(shlex.split(command)[1:])
    except SystemExit as stop:
        pytest.fail(f"README: `{command}` does not parse (exit {stop.code})")
    assert callable(args.func)


@pytest.fixture
def first_steps(tmp_path, small_floor) -> Path:
    """A working folder where the README's first map exists (the test camera's, built once per run)."""
    shutil.copytree(small_floor.path, tmp_path / "maps" / "builtin-floor-s0-g0.8")
    return tmp_path


def run_as_written(command: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(VGM + ["-c", "test-small"] + shlex.split(command)[1:], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_the_quick_examples_run_as_written(first_steps):
    quick = [c for c in EXAMPLES if c.startswith(("vgm map info maps/builtin", "vgm map show maps/builtin",
                                                  "vgm secure-config"))]
    assert len(quick) == 3, quick
    for command in quick:
        result = run_as_written(command, first_steps)
        assert result.returncode == 0, f"`{command}`: {result.stderr}"
    assert (first_steps / "floor.png").stat().st_size > 1000
    assert (first_steps / "secure" / "router.json5").is_file()
    assert (first_steps / "secure" / "clients" / "robot-robot-0.json5").is_file()


def test_status_with_nothing_running_says_what_to_start(tmp_path):
    (command,) = {c for c in EXAMPLES if c.startswith("vgm status") and "--zenoh" not in c}
    result = subprocess.run(VGM + shlex.split(command)[1:] + ["--wait", "0.5", "--connect", "tcp/127.0.0.1:1"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "vgm scheduler" in result.stderr and "--connect" in result.stderr
