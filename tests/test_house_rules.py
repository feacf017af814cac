"""Rules the tests and benchmarks keep: no assertion that cannot fail; benchmarks use public names."""

import re
from pathlib import Path

TESTS = Path(__file__).resolve().parent

# Asserting that a count is at least zero holds for every count: it tests nothing. A whole-number
# zero only (a share at least 0.95 is a real threshold); comments are not code.
AT_LEAST_ZERO = re.compile(r"(\S+)\s*>=\s*0(?![\w.])")


def vacuous_count_asserts(text: str) -> list[int]:
    """Line numbers (1-based) of ``text`` that assert a count is at least 0.

    Not after ``.min()``: the least of an array of indices can be negative, so that bound can fail."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        code = line.split("#")[0]
        if re.search(r"\bassert\b", code) and any(not lhs.endswith(".min()") for lhs in AT_LEAST_ZERO.findall(code)):
            found.append(number)
    return found


def test_the_rule_tells_vacuous_bounds_from_real_ones():
    # Built with {0} so that these lines are not themselves caught.
    assert vacuous_count_asserts(f'assert s["collisions"] >= {0}\nassert len(kept) >= {0} and ok') == [1, 2]
    assert vacuous_count_asserts(f"assert share >= {0}.95\nassert rows.min() >= {0}\nassert a >= {0}.5 * b") == []
    assert vacuous_count_asserts(f"total = max(n, 0)\nif n >= {0}:\n    pass\nok = 1  # assert n >= {0}") == []


def test_no_test_asserts_a_count_is_at_least_zero():
    found = [f"{path.relative_to(TESTS.parent)}:{number}"
             for path in sorted(TESTS.glob("*.py"))
             for number in vacuous_count_asserts(path.read_text())]
    assert not found, "these assert that a count is at least zero, which always holds: " + ", ".join(found)


PACKAGES = ("fleet", "map_builder", "matcher_worker", "robot_agent", "scheduler", "sim_fleet")
PRIVATE_IMPORT = re.compile(rf"^\s*(?:from|import)\s+((?:{'|'.join(PACKAGES)})\._\w+)", re.MULTILINE)


def test_the_benchmarks_use_public_names_only():
    """bench/ is no package, so lint-imports does not see it: the same rule, by hand."""
    found = [f"{path.relative_to(TESTS.parent)}: {module}"
             for path in sorted((TESTS.parent / "bench").glob("*.py"))
             for module in PRIVATE_IMPORT.findall(path.read_text())]
    assert not found, "benchmarks import private modules (use the package's public names): " + ", ".join(found)
    assert PRIVATE_IMPORT.findall("from robot_agent._navigation import astar\n    import sim_fleet._eval\n") == [
        "robot_agent._navigation", "sim_fleet._eval"]
