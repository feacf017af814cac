"""``vgm soak``: the real system under load while workers and schedulers are killed and restarted.

A router, two schedulers and two workers run as separate processes on
127.0.0.1; simulated robots drive routes in real time and localize through
them (:func:`sim_fleet._drive.simulate`). Meanwhile a worker is killed with
``kill -9`` every ``kill_worker_every_s`` (alternating, restarted after
``restart_delay_s``), and a scheduler is killed and restarted at
``restart_scheduler_at_s``, both in the robots' simulated seconds. The report counts requests sent, answers by status,
*lost* requests (the robot got nothing back at all: ``no_reply``), processes
that died without being killed, localization error against the truth and
collisions. A soak passes when nothing is lost and nothing crashed.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleet import net
from fleet.config import Config
from fleet.mapdb import open_map

from ._loadtest import free_endpoint, serves


@dataclass
class Chaos:
    kill_worker_every_s: float | None = 120.0
    restart_scheduler_at_s: float | None = None
    restart_delay_s: float = 1.0


@dataclass
class Processes:
    """The service's processes by name, started and killed on purpose; anything else that ends is a crash."""

    endpoint: str
    fleet: str
    commands: dict[str, list[str]]
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    killed: list[tuple[float, str]] = field(default_factory=list)
    crashes: list[tuple[str, int]] = field(default_factory=list)
    down: set[str] = field(default_factory=set)  # killed on purpose, not started again yet
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, name: str) -> None:
        with self.lock:
            self.procs[name] = subprocess.Popen(self.commands[name])
            self.down.discard(name)

    def kill(self, name: str, now_s: float) -> None:
        with self.lock:
            self.down.add(name)
            self.procs[name].send_signal(signal.SIGKILL)
            self.procs[name].wait(timeout=30)
            self.killed.append((now_s, name))

    def check(self) -> None:
        """Records every process that ended by itself (and restarts it, as a supervisor would)."""
        with self.lock:
            ended = [(name, proc.poll()) for name, proc in self.procs.items() if name not in self.down]
        for name, code in ended:
            if code is not None:
                self.crashes.append((name, code))
                self.start(name)

    def stop(self) -> None:
        """Workers and schedulers first, the router they talk through last."""
        order = sorted(self.procs.items(), key=lambda item: item[0] == "router")
        for group in ([p for n, p in order if n != "router"], [p for n, p in order if n == "router"]):
            for proc in group:
                if proc.poll() is None:
                    proc.terminate()
            for proc in group:
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()


def service_processes(map_dir: Path, *, device: str, fleet: str = "soak") -> Processes:
    """Commands of a router, schedulers s0 and s1 and workers w0 and w1, all through the router."""
    endpoint = free_endpoint()
    vgm = [sys.executable, "-m", "fleet.cli", "-q"]
    via = ["--connect", endpoint, "--fleet", fleet]
    commands = {"router": vgm + ["router", "--listen", endpoint]}
    for sid in ("s0", "s1"):
        commands[sid] = vgm + ["scheduler", "--id", sid] + via
    for wid in ("w0", "w1"):
        commands[wid] = vgm + ["worker", "--id", wid, "--map", str(map_dir), "--device", device] + via
    return Processes(endpoint, fleet, commands)


def wait_until_served(processes: Processes, *, workers: int = 2, schedulers: int = 2, timeout_s: float = 120) -> None:
    """Until every scheduler's stats list every worker with its maps."""
    session = net.open_session(connect=(processes.endpoint,))
    seen: dict[str, dict] = {}

    def on_stats(sample) -> None:
        stats = json.loads(sample.payload.to_bytes())
        seen[stats["scheduler_id"]] = stats

    sub = session.declare_subscriber(net.scheduler_stats_key(processes.fleet), on_stats)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if serves(seen, workers=workers, schedulers=schedulers):
                return
            processes.check()
            time.sleep(0.2)
        raise RuntimeError(f"the service did not come up within {timeout_s:.0f} s: {seen}")
    finally:
        sub.undeclare()
        session.close()


class ChaosSchedule:
    """Kills and restarts processes on ``chaos``'s schedule, in simulated seconds (the robots' clock:
    on a loaded machine it runs slower than the wall clock, and the schedule keeps pace with it)."""

    def __init__(self, processes: Processes, chaos: Chaos, duration_s: float):
        self.processes, self.chaos = processes, chaos
        events = []
        if chaos.kill_worker_every_s:
            count = int(duration_s // chaos.kill_worker_every_s)
            events += [(k * chaos.kill_worker_every_s, ("w0", "w1")[(k - 1) % 2]) for k in range(1, count + 1)]
        if chaos.restart_scheduler_at_s is not None:
            events.append((chaos.restart_scheduler_at_s, "s1"))
        self.events = sorted(events)
        self.timers: list[threading.Timer] = []

    def tick(self, t: float) -> None:
        """Carries out every event due at simulated time ``t``; restarts follow in wall seconds."""
        while self.events and self.events[0][0] <= t:
            _, name = self.events.pop(0)
            self.processes.kill(name, t)
            timer = threading.Timer(self.chaos.restart_delay_s, self.processes.start, args=(name,))
            timer.start()
            self.timers.append(timer)

    def finish(self) -> None:
        for timer in self.timers:
            timer.join()


def main(config: Config, map_dir: Path, *, robots: int, duration_s: float, chaos: Chaos, out: Path,
         device: str = "cpu", seed: int = 0) -> int:
    """Runs the soak; writes ``report.json``; returns 1 if a request was lost or a process crashed."""
    from ._demo import routes
    from ._drive import simulate

    db = open_map(map_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # Enough goals to keep every robot driving for the whole soak.
    specs = routes(db, robots, goals=max(3, int(duration_s / 10)), seed=seed)
    processes = service_processes(db.path, device=device)
    for name in processes.commands:
        processes.start(name)
    schedule = ChaosSchedule(processes, chaos, duration_s)
    try:
        print(f"soak: router, 2 schedulers, 2 workers ({db.template_count} templates) starting ...", flush=True)
        wait_until_served(processes)

        def progress(t, agents, truths):
            schedule.tick(t)
            processes.check()
            replies: dict[str, int] = {}
            for a in agents:
                for status, n in a.stats.replies.items():
                    replies[status] = replies.get(status, 0) + n
            errors = [math.hypot(*(a.ekf.pose[:2] - p[:2])) for a, p in zip(agents, truths) if a.ekf is not None]
            print(f"\r  {t:5.0f} / {duration_s:.0f} s  {sum(a.stats.requests for a in agents)} requests  "
                  f"{replies.get('ok', 0)} ok  {replies.get('no_reply', 0)} lost  kills {len(processes.killed)}  "
                  f"crashes {len(processes.crashes)}  median error {np.median(errors) if errors else math.nan:.2f} m ",
                  end="", flush=True)

        summaries = simulate(config, db.path, specs, seconds=duration_s, connect=[processes.endpoint],
                             fleet=processes.fleet, device=device, seed=seed, progress=progress)
        print()
        processes.check()
    finally:
        schedule.finish()
        processes.stop()
    report = summarize(summaries, processes, robots=robots, duration_s=duration_s, chaos=chaos)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"{report['sent']} requests: {report['answered_by_status']}; lost {report['lost']}; "
          f"kills {len(report['kills'])}; crashes {report['crashes']}; collisions {report['collisions']}; "
          f"x-y error median {report['localization_error']['median_m']:.2f} m")
    print(f"report: {out / 'report.json'}")
    return 1 if report["lost"] or report["crashes"] else 0


def summarize(summaries: list[dict], processes: Processes, *, robots: int, duration_s: float, chaos: Chaos) -> dict:
    statuses: dict[str, int] = {}
    for s in summaries:
        for status, n in s["replies"].items():
            statuses[status] = statuses.get(status, 0) + n
    sent = sum(s["requests"] for s in summaries)
    medians = np.array([s["median_xy_error_m"] for s in summaries], float)
    return {
        "robots": robots, "duration_s": duration_s, "chaos": vars(chaos), "sent": sent,
        "answered": sum(n for status, n in statuses.items() if status != "no_reply"),
        "answered_by_status": {k: v for k, v in statuses.items() if k != "no_reply"},
        "lost": statuses.get("no_reply", 0),
        "in_flight_at_end": sent - sum(statuses.values()),
        "kills": [{"at_s": round(t, 1), "process": name} for t, name in processes.killed],
        "crashes": len(processes.crashes), "crashed": [{"process": n, "exit": c} for n, c in processes.crashes],
        "collisions": int(sum(s["collisions"] for s in summaries)),
        "skipped_frames": int(sum(s["skipped_frames"] for s in summaries)),
        "localization_error": {"median_m": float(np.nanmedian(medians)) if np.isfinite(medians).any() else math.nan,
                               "worst_robot_median_m": float(np.nanmax(medians)) if np.isfinite(medians).any()
                               else math.nan,
                               "max_m": float(max(s["max_xy_error_m"] for s in summaries))},
    }
