"""``vgm pool``: N worker processes on one machine, restarted when they die.

Each worker is its own process (``vgm worker``), so a crash, a CUDA error or a
``kill -9`` takes one worker, not the pool; the scheduler retries its requests
elsewhere. SIGTERM and SIGINT are passed on to every worker, which finish
their queued requests before they leave.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time

from fleet import parallel

log = logging.getLogger(__name__)


def worker_command(worker_id: str, maps: list[str], *, device: str, fleet: str, connect: list[str],
                   bits: int, score: str = "oriented", zenoh_config: str | None = None,
                   threads: int | None = None) -> list[str]:
    command = [sys.executable, "-m", "fleet.cli", "worker", "--id", worker_id, "--device", device,
               "--fleet", fleet, "--bits", str(bits), "--score", score]
    if threads is not None:
        command += ["--threads", str(threads)]
    if zenoh_config:
        command += ["--zenoh", str(zenoh_config)]
    for m in maps:
        command += ["--map", str(m)]
    for endpoint in connect:
        command += ["--connect", endpoint]
    return command


def main(*, workers: int, maps: list[str], device: str, fleet: str, connect: list[str], bits: int = 8,
         score: str = "oriented", prefix: str = "w", restart_delay_s: float = 1.0, zenoh_config: str | None = None,
         threads: int | None = None) -> int:
    """Runs ``workers`` worker processes until SIGTERM or SIGINT, restarting any that exit.

    On a CPU each worker splits its launches over ``threads`` (default: this machine's usable
    cores shared out, at least one each), so that the pool does not ask for more than there are.
    """
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    if device == "cpu" and threads is None:
        threads = max(1, parallel.usable_cpus() // workers)
    stopping = False

    def stop(*_):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    ids = [f"{prefix}{i}" for i in range(workers)]

    def spawn(worker_id):
        return subprocess.Popen(worker_command(worker_id, maps, device=device, fleet=fleet, connect=connect,
                                               bits=bits, score=score, zenoh_config=zenoh_config,
                                               threads=threads))

    procs = {i: spawn(i) for i in ids}
    log.info("pool: %d workers (%s) on %s", workers, ", ".join(ids), device)
    died_at: dict[str, float] = {}
    while not stopping:
        time.sleep(0.2)
        for worker_id, proc in list(procs.items()):
            code = proc.poll()
            if code is None:
                continue
            now = time.monotonic()
            if worker_id not in died_at:
                log.warning("worker %s exited with %s; restarting in %.1f s", worker_id, code, restart_delay_s)
                died_at[worker_id] = now
            if now - died_at[worker_id] >= restart_delay_s:
                procs[worker_id] = spawn(worker_id)
                del died_at[worker_id]
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs.values():
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    return 0
