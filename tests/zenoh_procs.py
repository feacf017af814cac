"""Processes of the service for tests: free ports, spawning `vgm` commands, waiting for workers."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from fleet import net

REPO = Path(__file__).resolve().parents[1]
VGM = [sys.executable, "-m", "fleet.cli", "-q"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(VGM + args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_for_workers(endpoint, fleet, count, timeout=90.0):
    """Waits until the scheduler's stats list ``count`` workers with their maps."""
    session = net.open_session(connect=(endpoint,))
    seen = {}
    sub = session.declare_subscriber(net.scheduler_stats_key(fleet),
                                     lambda s: seen.update(json.loads(s.payload.to_bytes())))
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if sum(1 for w in seen.get("workers", {}).values() if w["maps"]) >= count:
                return
            time.sleep(0.1)
        raise TimeoutError(f"scheduler did not see {count} workers within {timeout} s: {seen}")
    finally:
        sub.undeclare()
        session.close()
