"""The short chaos soak: the real system (router, 2 schedulers, 2 workers) and 20 simulated robots
for 90 simulated seconds (about two minutes here), with a worker killed and a scheduler killed and
restarted. Nothing may be lost and nothing may crash; on this 2-core machine the CPU workers are
slower than the robots' 2 s deadline for some requests, which are answered deadline_exceeded."""

import json
import subprocess

from zenoh_procs import REPO, VGM


def test_short_soak_loses_nothing_while_a_worker_and_a_scheduler_die(small_floor, tmp_path):
    out = tmp_path / "soak"
    run = subprocess.run(VGM + ["-c", "test-small", "soak", "--map", str(small_floor.path), "--robots", "20",
                                "--seconds", "90", "--kill-worker-every", "40", "--restart-scheduler-at", "60",
                                "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert (out / "report.json").is_file(), run.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert run.returncode == 0, (report, run.stderr[-2000:])
    assert report["lost"] == 0 and report["crashes"] == 0, report
    killed = {k["process"] for k in report["kills"]}
    assert "w0" in killed and "s1" in killed, report["kills"]
    assert report["sent"] >= 20 * 45  # every robot kept asking (some frames are skipped: too few edges)
    assert report["answered"] + report["in_flight_at_end"] == report["sent"]
    ok = report["answered_by_status"].get("ok", 0)
    assert ok >= 0.5 * report["answered"], report["answered_by_status"]
    assert set(report["answered_by_status"]) <= {"ok", "deadline_exceeded", "worker_failed", "empty_window",
                                                  "too_few_edges", "overloaded"}, report["answered_by_status"]


def test_a_soak_stopped_by_ctrl_c_stops_its_robots_then_its_processes_and_reports(small_floor, tmp_path):
    """A terminal's Ctrl-C (SIGINT to the soak's whole process group) a few seconds into a 120 s soak:
    the robots stop first, so nothing counts as lost and no process as crashed (they run in their own
    group and do not see it), the report covers the seconds simulated, and the exit code is 130."""
    import os
    import signal

    from zenoh_procs import interrupted

    out = tmp_path / "soak"
    code, took, text, leftovers = interrupted(
        ["-c", "test-small", "soak", "--map", str(small_floor.path), "--robots", "3", "--seconds", "120",
         "--kill-worker-every", "0", "--out", str(out)],
        ready=" requests ", children_at_least=5,  # the first progress line; router, 2 schedulers, 2 workers
        interrupt=lambda proc: os.killpg(proc.pid, signal.SIGINT), within_s=30, new_session=True)
    assert took < 30
    assert code == 130, text
    report = json.loads((out / "report.json").read_text())
    assert report["interrupted"] is True and report["requested_duration_s"] == 120
    assert 1 < report["duration_s"] < 60 and report["sent"] > 0, report
    assert report["lost"] == 0 and report["crashes"] == 0, report
    robots = json.loads((out / "robots.json").read_text())
    assert {r["seconds"] for r in robots} == {report["duration_s"]}
    assert report["timeline"][-1]["t_s"] == round(report["duration_s"], 1) and (out / "soak.png").is_file()
    assert not leftovers, f"still running after the soak ended: {leftovers}"


def test_stop_on_signals_turns_sigint_and_sigterm_into_a_flag():
    """In the main thread a signal sets the flag (and says which) instead of raising; the previous
    handlers come back after. Off the main thread it is a plain flag."""
    import os
    import signal
    import threading

    from sim_fleet._stopping import stop_on_signals

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with stop_on_signals() as stop:
            assert not stop.is_set() and stop.exit_code == 0
            os.kill(os.getpid(), sig)
            assert stop.wait(5.0) and stop.signum == sig and stop.exit_code == 128 + sig
            os.kill(os.getpid(), signal.SIGINT)  # a second one changes nothing
            assert stop.signum == sig
        assert {s: signal.getsignal(s) for s in before} == before
    flags = []

    def off_main():
        with stop_on_signals() as flag:
            flags.append(flag)

    thread = threading.Thread(target=off_main)
    thread.start()
    thread.join()
    assert not flags[0].is_set() and {s: signal.getsignal(s) for s in before} == before
