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
                                "--duration", "90", "--kill-worker-every", "40", "--restart-scheduler-at", "60",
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
