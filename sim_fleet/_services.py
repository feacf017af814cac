"""Service processes for runs, benchmarks and tests: ``vgm`` schedulers, workers and routers
started on 127.0.0.1, waited on until they serve, and stopped.

Every service is a ``[sys.executable, "-m", "fleet.cli", ...]`` process (:func:`vgm_command`)
started by :func:`start_process`: in its own process group by default, so that a terminal's
Ctrl-C reaches only the run, which stops its load first and then these (otherwise an answer still
on its way would count as lost); its output to the terminal, to a log file or nowhere.
:func:`stop_processes` sends SIGTERM and waits, SIGKILL after a grace period. A service serves once
its schedulers' stats list its workers holding their maps (:class:`SchedulerStats`,
:func:`wait_until_serving`). :class:`Service` is all of it for the common case: schedulers and
workers of one fleet and a session to reach them.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from fleet import net

# The folder that holds the fleet package: a service imports the same code as its starter.
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A Zenoh endpoint on a free loopback port: ``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{free_port()}"


def vgm_command(*args: str) -> list[str]:
    """The command line of ``vgm -q <args>`` run by this Python (``-q``: warnings and errors only)."""
    return [sys.executable, "-m", "fleet.cli", "-q", *map(str, args)]


def start_process(command: list[str], *, output: Path | int | None = None, new_group: bool = True,
                  cwd: Path | None = None) -> subprocess.Popen:
    """Starts ``command``. ``output``: None, this process's terminal; a path, a log file appended
    to (stdout and stderr); ``subprocess.DEVNULL``, nowhere. ``new_group``: its own process
    group, out of reach of a terminal's Ctrl-C (the starter stops it)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (str(_SOURCE_ROOT), os.environ.get("PYTHONPATH")))))
    log = open(output, "ab") if isinstance(output, (str, Path)) else output
    try:
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT if log is not None else None,
                                process_group=0 if new_group else None, cwd=cwd, env=env)
    finally:
        if isinstance(output, (str, Path)):
            log.close()  # the child holds its own copy


def stop_processes(procs, *, grace_s: float = 30.0) -> None:
    """SIGTERM every process of ``procs`` still running, then waits for each (SIGKILL after ``grace_s``)."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live process (read from /proc: Linux only); 0 when gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class SchedulerStats:
    """The latest stats of each scheduler of ``fleet`` (published once a second), by scheduler id."""

    def __init__(self, session, fleet: str):
        self.latest: dict[str, dict] = {}
        self._sub = session.declare_subscriber(net.scheduler_stats_key(fleet), self._on_stats)

    def _on_stats(self, sample) -> None:
        stats = json.loads(sample.payload.to_bytes())
        self.latest[stats["scheduler_id"]] = stats

    def serves(self, *, workers: int, schedulers: int = 1) -> bool:
        """True when at least ``schedulers`` schedulers each list ``workers`` workers holding their maps."""
        seen = [sum(1 for w in stats.get("workers", {}).values() if w["maps"]) for stats in list(self.latest.values())]
        return len(seen) >= schedulers and min(seen, default=0) >= workers

    def wait_until_serving(self, *, workers: int, schedulers: int = 1, timeout_s: float = 90.0, every=None,
                           stop: threading.Event | None = None) -> None:
        """Returns once :meth:`serves`, or once ``stop`` is set; ``every()`` runs at each look (it
        may restart a process, or raise to give up). Raises TimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not self.serves(workers=workers, schedulers=schedulers):
            if stop is not None and stop.is_set():
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"{schedulers} scheduler(s) did not see {workers} worker(s) within "
                                   f"{timeout_s:g} s: {self.latest}")
            if every is not None:
                every()
            time.sleep(0.1)

    def routing_p99_us(self) -> float:
        """The worst scheduler's routing time p99, from their latest stats."""
        values = [s.get("routing_us", {}).get("p99", math.nan) for s in list(self.latest.values())]
        return max(values) if values else math.nan

    def close(self) -> None:
        self._sub.undeclare()


def wait_until_serving(endpoint: str, fleet: str, *, workers: int, schedulers: int = 1, timeout_s: float = 90.0,
                       zenoh_config: Path | None = None, every=None, stop: threading.Event | None = None) -> None:
    """:meth:`SchedulerStats.wait_until_serving` through a session of its own to ``endpoint``."""
    session = net.open_session(connect=(endpoint,), config_file=zenoh_config)
    stats = SchedulerStats(session, fleet)
    try:
        stats.wait_until_serving(workers=workers, schedulers=schedulers, timeout_s=timeout_s, every=every, stop=stop)
    finally:
        stats.close()
        session.close()


class Service:
    """Schedulers ``s0``.. and workers ``w0``.. started as processes for a run, and a session to reach them.

    The first scheduler listens on ``endpoint`` (a free one if None); the others and the workers
    connect to it. ``worker_command(worker_id, endpoint, fleet)`` replaces the worker's command
    (a stand-in); ``worker_args`` are added to each ``vgm worker`` command. ``log_dir``: each process's output to ``<log_dir>/<id>.log`` instead of the
    terminal. Raises TimeoutError (or RuntimeError: a process ended) if it does not serve within
    ``timeout_s``; then nothing is left running.
    """

    def __init__(self, map_dirs: list[Path], *, workers: int, device: str = "cpu", fleet: str = "loadtest",
                 endpoint: str | None = None, worker_queue_bound: int = 256, worker_command=None,
                 schedulers: int = 1, log_dir: Path | None = None, timeout_s: float = 180.0,
                 worker_args: tuple[str, ...] = ()):
        self.endpoint = endpoint or free_endpoint()
        self.fleet = fleet
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)

        def start(name: str, command: list[str]) -> subprocess.Popen:
            return start_process(command, output=None if log_dir is None else Path(log_dir) / f"{name}.log")

        self.scheduler_procs = [
            start(f"s{i}", vgm_command("scheduler", "--id", f"s{i}", "--fleet", fleet, "--worker-queue-bound",
                                       worker_queue_bound, "--listen" if i == 0 else "--connect", self.endpoint))
            for i in range(schedulers)]
        self.worker_procs = []
        for i in range(workers):
            command = (worker_command(f"w{i}", self.endpoint, fleet) if worker_command else
                       vgm_command("worker", "--id", f"w{i}", "--device", device, "--connect", self.endpoint,
                                   "--fleet", fleet, *[a for m in map_dirs for a in ("--map", m)], *worker_args))
            self.worker_procs.append(start(f"w{i}", command))
        self.procs = self.scheduler_procs + self.worker_procs
        self.session = self.stats = None
        try:
            self.session = net.open_session(connect=(self.endpoint,))
            self.stats = SchedulerStats(self.session, fleet)
            self.stats.wait_until_serving(workers=workers, schedulers=schedulers, timeout_s=timeout_s,
                                          every=self._check_alive)
        except BaseException:
            self.close()
            raise

    def _check_alive(self) -> None:
        ended = [p.args for p in self.procs if p.poll() is not None]
        if ended:
            raise RuntimeError(f"a service process ended before the service served: {ended[0]}")

    def routing_p99_us(self) -> float:
        """The worst scheduler's routing time p99, from their latest stats."""
        return self.stats.routing_p99_us()

    def close(self) -> None:
        if self.stats is not None:
            self.stats.close()
        if self.session is not None:
            self.session.close()
        stop_processes(self.procs)

    def __enter__(self) -> "Service":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
