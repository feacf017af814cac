"""Work split over CPU cores (fleet.parallel); the matcher's split launches are tested in test_matcher.py."""

import threading

import pytest

from fleet import parallel


@pytest.mark.parametrize("count,parts", [(0, 3), (1, 4), (7, 2), (10, 3), (64, 64), (5, 100)])
def test_split_covers_the_range_once_in_nearly_equal_parts(count, parts):
    slices = parallel.split(count, parts)
    covered = [i for s in slices for i in range(s.start, s.stop)]
    assert covered == list(range(count))
    lengths = [s.stop - s.start for s in slices]
    assert len(slices) == max(1, min(parts, count)) and max(lengths) - min(lengths) <= 1
    assert count == 0 or min(lengths) >= 1


def test_split_refuses_what_is_no_range():
    with pytest.raises(ValueError, match="parts"):
        parallel.split(5, 0)
    with pytest.raises(ValueError, match="count"):
        parallel.split(-1, 2)


def test_run_split_keeps_the_parts_order_and_uses_other_threads():
    seen = []

    def part(s):
        seen.append(threading.current_thread().name)
        return list(range(s.start, s.stop))

    out = parallel.run_split(part, 10, threads=3)
    assert [i for chunk in out for i in chunk] == list(range(10)) and len(out) == 3
    assert all(name.startswith("split") for name in seen)
    assert parallel.run_split(part, 10, threads=1) == [list(range(10))]
    assert seen[-1] == threading.current_thread().name  # one part runs where it is called
    assert parallel.usable_cpus() >= 1


def test_a_failing_part_raises_to_the_caller():
    def part(s):
        if s.start > 0:
            raise RuntimeError("part failed")
        return s

    with pytest.raises(RuntimeError, match="part failed"):
        parallel.run_split(part, 4, threads=2)


def test_a_pool_passes_each_worker_its_threads():
    """`vgm pool` tells each worker its threads (on a CPU its share of the cores); a GPU worker none."""
    from matcher_worker._pool import worker_command

    command = worker_command("w0", ["maps/m"], device="cpu", fleet="f", connect=[], bits=8, threads=3)
    assert command[command.index("--threads") + 1] == "3"
    assert "--threads" not in worker_command("w0", ["maps/m"], device="cuda:0", fleet="f", connect=[], bits=8)
