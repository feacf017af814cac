"""``vgm fuzz``'s in-process families and the measurement under them.

The measurement first (:mod:`sim_fleet._fuzz_measure`): a family of deliberately slow, allocating,
hanging, dying and raising decoders (``FAMILIES`` below, run in its child process like any
other) is reported as such, and the run goes on past each. Then a short run of every in-process
family on the test map, each mutation in turn: the report's structure, and no escape, hang or
other problem (robot streams, ROS 2 messages, MCAP logs, configuration files, map folders).
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim_fleet._fuzz_measure import (DIRECT_FAMILIES, MEMORY_FLOOR_BYTES, Case, Family, Harm, family, family_table,
                                     memory_budget, reason_class, run_family, summary_table)

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent

# --- a family of fake decoders, for the measurement ------------------------------------------------

ALLOCATED = 48 << 20  # what "allocates" holds at its peak
SLEEP_S = 0.4


class FakeError(ValueError):
    """The fake decoder's own error."""


def _fake_feed(case: Case, context) -> str | None:
    kind = case.kind
    if kind == "slow":
        time.sleep(SLEEP_S)
    elif kind == "allocates":
        held = np.ones(ALLOCATED, np.uint8)
        del held
    elif kind == "hangs":
        time.sleep(3600)
    elif kind == "dies":
        os._exit(3)
    elif kind == "escapes":
        raise KeyError("a decoder's bug")
    elif kind == "refuses":
        raise FakeError(f"value {case.data} is out of range")
    elif kind == "counts":
        return "refused and counted"
    elif kind == "harms":
        raise Harm("a pose that is not finite")
    return None


def _fake_make(kind: str, rng, context) -> Case:
    return Case(kind, f"a {kind} message", int(rng.integers(1000)), True if kind == "harms" else None, 10)


FAMILIES = {
    "measured": Family("measured", ("fast", "slow", "allocates"), lambda options: None, _fake_make, _fake_feed,
                       lambda context: (FakeError,)),
    "hostile": Family("hostile", ("fast", "hangs", "dies", "escapes", "refuses", "counts", "harms"),
                      lambda options: None, _fake_make, _fake_feed, lambda context: (FakeError,)),
}


@pytest.fixture
def tests_importable(monkeypatch):
    """The child processes import this module (``test_fuzz_families:<family>``)."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, (str(TESTS), os.environ.get("PYTHONPATH")))))


def test_the_slowest_and_the_largest_message_are_the_slow_and_the_allocating_one(tests_importable):
    report = run_family("test_fuzz_families:measured", count=9, cycle=True)
    rows = report["per_mutation"]
    assert report["messages"] == 9 and {kind: row["sent"] for kind, row in rows.items()} == {
        "fast": 3, "slow": 3, "allocates": 3}
    assert report["slowest"] == "slow [a slow message]" and SLEEP_S * 1e3 <= report["slowest_ms"] < 5 * SLEEP_S * 1e3
    assert report["largest"] == "allocates [a allocates message]"
    assert ALLOCATED <= report["largest_bytes"] < 1.5 * ALLOCATED
    assert rows["fast"]["slowest_ms"] < 100 and rows["fast"]["largest_bytes"] < 1 << 20
    assert report["largest_rss_bytes"] >= ALLOCATED // 2  # the pages numpy touched were resident
    assert report["problems"] == 0 and report["escapes"] == 0 and report["hangs"] == 0


def test_a_hang_a_death_an_escape_and_harm_are_counted_and_the_run_goes_on(tests_importable):
    report = run_family("test_fuzz_families:hostile", count=14, cycle=True, timeout_s=1.0)
    rows = report["per_mutation"]
    assert report["messages"] == 14 and all(row["sent"] == 2 for row in rows.values())
    assert rows["hangs"]["hangs"] == 2 and report["hangs"] == 2
    assert rows["dies"]["escapes"] == 2 and rows["escapes"]["escapes"] == 2 and report["escapes"] == 4
    assert report["escapes_by_error"] == {"dies/exit 3": 2, "escapes/KeyError": 2, "hangs/hung": 2} or \
        report["escapes_by_error"] == {"dies/exit 3": 2, "escapes/KeyError": 2}
    assert rows["refuses"]["refused"] == 2 and rows["counts"]["refused"] == 2 and rows["fast"]["returned"] == 2
    assert report["refused_by_reason"] == {"value # is out of range": 2, "refused and counted": 2}
    assert report["problems_per_rule"] == {"hang": 2, "escape": 4, "accepted_bad": 2}
    assert "hangs [a hangs message]" in report["examples_per_rule"]["hang"][0]
    assert "KeyError" in " ".join(report["examples_per_rule"]["escape"])


def test_judging_a_measured_message():
    from sim_fleet._fuzz_measure import judged, measure

    assert memory_budget(0) == MEMORY_FLOOR_BYTES
    case = Case("k", "w", None, False, 10)
    assert judged(case, measure(lambda: None), (FakeError,))["outcome"] == "returned"
    refused = judged(case, measure(lambda: _raise(FakeError("no"))), (FakeError,))
    assert refused["outcome"] == "refused" and refused["problem"] == "valid_refused"
    escaped = judged(case, measure(lambda: _raise(RecursionError("deep"))), (FakeError,))
    assert escaped["outcome"] == "escaped" and escaped["error"] == "RecursionError" and escaped["problem"] == "escape"
    caught = judged(case, measure(lambda: "internal error (ValueError): a bug"), (FakeError,))
    assert caught["outcome"] == "escaped" and caught["problem"] == "escape"
    bad = judged(Case("k", "w", None, True, 10), measure(lambda: None), (FakeError,))
    assert bad["problem"] == "accepted_bad"
    assert reason_class("field 'window.x' must be in [-100000, 100000], got 1e+300") == \
        "field 'window.x' must be in [#, #], got #"


def _raise(error):
    raise error


# --- every in-process family, each mutation in turn -------------------------------------------------


@pytest.mark.parametrize("name", DIRECT_FAMILIES)
def test_a_short_run_of_each_family_has_no_escape_no_hang_no_problem(name, small_floor):
    mutations = family(name).mutations
    report = run_family(name, count=2 * len(mutations), cycle=True, seed=3,
                        options={"map_dir": str(small_floor.path), "config": "test-small"})
    assert set(report["per_mutation"]) == set(mutations)
    assert report["messages"] == 2 * len(mutations) == report["returned"] + report["refused"] + report["escapes"] \
        + report["hangs"]
    assert report["slowest_ms"] > 0 and report["largest_bytes"] > 0 and report["slowest"] and report["largest"]
    assert 0 < len(report["refused_by_reason"]) <= 13
    problems = {rule: report["examples_per_rule"][rule][:3] for rule in report["problems_per_rule"]}
    assert report["escapes"] == 0 and report["hangs"] == 0 and report["problems"] == 0, problems
    assert family_table(report).count("\n") == len(mutations) + 2
    assert summary_table([report]).splitlines()[2].startswith(f"| {name} | {report['messages']:,} |")


def test_vgm_fuzz_runs_the_families_asked_for_and_writes_their_report(small_floor, tmp_path):
    out = tmp_path / "fuzz"
    run = subprocess.run([sys.executable, "-m", "fleet.cli", "-q", "-c", "test-small", "fuzz", "--map",
                          str(small_floor.path), "--families", "config,maps", "--family-messages", "30",
                          "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert set(report["families"]) == {"config", "maps"}
    assert [row["family"] for row in report["summary"]] == ["config", "maps"]
    assert all(report["families"][name]["messages"] == 30 for name in ("config", "maps"))
    assert "| family | messages | refused (top reasons) |" in run.stdout and "In-process family maps" in run.stdout
    bad = subprocess.run([sys.executable, "-m", "fleet.cli", "fuzz", "--map", str(small_floor.path), "--families",
                          "config,nonsense"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown fuzz families 'nonsense'" in bad.stderr
