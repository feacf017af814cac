"""Processes of the service for tests: free ports, spawning `vgm` commands, waiting for workers."""

import json
import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from fleet import net
from sim_fleet._loadtest import serves

REPO = Path(__file__).resolve().parents[1]
VGM = [sys.executable, "-m", "fleet.cli", "-q"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(VGM + args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop(procs) -> None:
    """SIGTERM every process still running, then wait for each (kill -9 after 30 s)."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def wait_for_workers(endpoint, fleet, count, timeout=90.0, *, schedulers=1, zenoh_config=None):
    """Waits until each of ``schedulers`` schedulers' stats list ``count`` workers with their maps."""
    session = net.open_session(connect=(endpoint,), config_file=zenoh_config)
    seen = {}  # scheduler id -> latest stats

    def on_stats(sample):
        stats = json.loads(sample.payload.to_bytes())
        seen[stats["scheduler_id"]] = stats

    sub = session.declare_subscriber(net.scheduler_stats_key(fleet), on_stats)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if serves(seen, workers=count, schedulers=schedulers):
                return
            time.sleep(0.1)
        raise TimeoutError(f"{schedulers} scheduler(s) did not see {count} workers within {timeout} s: {seen}")
    finally:
        sub.undeclare()
        session.close()


@contextmanager
def one_worker_service(map_path, fleet):
    """A scheduler and one worker (``w0``) on a free loopback port: yields ``(endpoint, fleet)``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [spawn(["scheduler", "--listen", endpoint, "--fleet", fleet]),
             spawn(["worker", "--id", "w0", "--map", str(map_path), "--connect", endpoint, "--fleet", fleet])]
    try:
        wait_for_workers(endpoint, fleet, 1)
        yield endpoint, fleet
    finally:
        stop(procs)
