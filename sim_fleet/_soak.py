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

SIGINT or SIGTERM ends the soak early: the robots stop first, then the service's
processes (started in their own process group, so a terminal's Ctrl-C reaches only
the soak, which then stops them in order), and the report of what was simulated is
written, marked ``interrupted``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleet.config import Config
from fleet.mapdb import open_map

from ._services import cpu_seconds, free_endpoint, start_process, stop_processes, vgm_command, wait_until_serving
from ._stopping import stop_on_signals

TIMELINE_EVERY_S = 10.0


@dataclass
class Chaos:
    kill_worker_every_s: float | None = 120.0
    restart_scheduler_at_s: float | None = None
    restart_delay_s: float = 1.0
    kill_router_every_s: float | None = None  # with several routers: one killed in turn, restarted as the others


@dataclass
class Processes:
    """The service's processes by name, started and killed on purpose; anything else that ends is a crash."""

    endpoint: str
    fleet: str
    commands: dict[str, list[str]]
    routers: list[str] = field(default_factory=lambda: ["router"])  # their names, stopped last
    endpoints: list[str] = field(default_factory=list)  # every router's: the robots connect to them all
    zenoh_config: Path | None = None  # the processes' and robots' session file (several routers: client)
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    killed: list[tuple[float, str]] = field(default_factory=list)
    crashes: list[tuple[str, int]] = field(default_factory=list)
    down: set[str] = field(default_factory=set)  # killed on purpose, not started again yet
    cpu_s: dict[str, float] = field(default_factory=dict)  # CPU seconds by name, over all its lives
    lock: threading.Lock = field(default_factory=threading.Lock)

    def _count_cpu(self, name: str) -> None:
        """Adds the CPU time of ``name``'s current process to ``cpu_s``."""
        self.cpu_s[name] = self.cpu_s.get(name, 0.0) + cpu_seconds(self.procs[name].pid)

    def start(self, name: str) -> None:
        with self.lock:
            # Its own process group: a Ctrl-C at the terminal goes to the soak alone, which stops the
            # robots before their service (see main); otherwise every process would die at once.
            self.procs[name] = start_process(self.commands[name])
            self.down.discard(name)

    def kill(self, name: str, now_s: float) -> None:
        with self.lock:
            self.down.add(name)
            self._count_cpu(name)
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
        for name, proc in self.procs.items():
            if proc.poll() is None:
                self._count_cpu(name)
        stop_processes(p for n, p in self.procs.items() if n not in self.routers)
        stop_processes(p for n, p in self.procs.items() if n in self.routers)


CLIENT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "zenoh" / "client.json5"


def service_processes(map_dir: Path, *, device: str, fleet: str = "soak", routers: int = 1) -> Processes:
    """Commands of the routers, schedulers s0 and s1 and workers w0 and w1, all through the routers.

    One router: ``router``, every process a peer connected to it. Several: ``r0``, ``r1``, ...,
    each connected to the others (a mesh), and every process a client of them all
    (``configs/zenoh/client.json5``), its list starting at a different one (s0 and w0 on r0, s1
    and w1 on r1, ...) so that a router's kill moves some of each kind."""
    if routers < 1:
        raise ValueError(f"a soak needs a router, got {routers}")
    endpoints = [free_endpoint() for _ in range(routers)]
    names = ["router"] if routers == 1 else [f"r{i}" for i in range(routers)]
    commands = {}
    for i, name in enumerate(names):
        meshed = [arg for other in endpoints if other != endpoints[i] for arg in ("--connect", other)]
        commands[name] = vgm_command("router", "--listen", endpoints[i], *meshed)
    zenoh_config = CLIENT_CONFIG if routers > 1 else None

    def via(k: int) -> tuple:
        ordered = endpoints[k % routers:] + endpoints[:k % routers]
        session = ("--zenoh", zenoh_config) if zenoh_config else ()
        return (*session, *(arg for endpoint in ordered for arg in ("--connect", endpoint)), "--fleet", fleet)

    for k, sid in enumerate(("s0", "s1")):
        commands[sid] = vgm_command("scheduler", "--id", sid, *via(k))
    for k, wid in enumerate(("w0", "w1")):
        commands[wid] = vgm_command("worker", "--id", wid, "--map", map_dir, "--device", device, *via(k))
    return Processes(endpoints[0], fleet, commands, routers=names, endpoints=endpoints, zenoh_config=zenoh_config)


def wait_until_served(processes: Processes, *, workers: int = 2, schedulers: int = 2, timeout_s: float = 120,
                      stop: threading.Event | None = None) -> None:
    """Until every scheduler's stats list every worker with its maps (or until ``stop`` is set),
    restarting any process that ended meanwhile; TimeoutError after ``timeout_s``."""
    wait_until_serving(processes.endpoint, processes.fleet, workers=workers, schedulers=schedulers,
                       timeout_s=timeout_s, every=processes.check, stop=stop, zenoh_config=processes.zenoh_config)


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
        if chaos.kill_router_every_s:
            if len(processes.routers) < 2:
                raise ValueError("killing a router needs at least 2 (--routers 2): one is the whole network")
            count = int(duration_s // chaos.kill_router_every_s)
            routers = processes.routers
            events += [(k * chaos.kill_router_every_s, routers[(k - 1) % len(routers)]) for k in range(1, count + 1)]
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
         device: str = "cpu", seed: int = 0, routers: int = 1) -> int:
    """Runs the soak; writes ``report.json``; returns 1 if a request was lost or a process crashed.

    SIGINT or SIGTERM stops the robots, then the processes, and writes the report of the simulated
    time so far (``interrupted``); the return is then the signal's shell code, 130 or 143.
    """
    from ._routes import routes
    from ._drive import simulate

    db = open_map(map_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # Enough goals to keep every robot driving for the whole soak.
    specs = routes(db, robots, goals=max(3, int(duration_s / 10)), seed=seed)
    processes = service_processes(db.path, device=device, routers=routers)
    with stop_on_signals() as stop:
        for name in processes.commands:
            processes.start(name)
        schedule = ChaosSchedule(processes, chaos, duration_s)
        try:
            what = "a router" if routers == 1 else f"{routers} meshed routers"
            print(f"soak: {what}, 2 schedulers, 2 workers ({db.template_count} templates) starting ...", flush=True)
            wait_until_served(processes, stop=stop)

            # Cumulative counts every TIMELINE_EVERY_S simulated seconds, from the start.
            timeline: list[dict] = [{"t_s": 0.0, "wall_s": 0.0, "sent": 0, "answers": {}, "median_error_m": None}]

            def progress(t, agents, truths):
                schedule.tick(t)
                processes.check()
                replies: dict[str, int] = {}
                for a in agents:
                    for status, n in a.stats.replies.items():
                        replies[status] = replies.get(status, 0) + n
                errors = [math.hypot(*(a.ekf.pose[:2] - p[:2])) for a, p in zip(agents, truths) if a.ekf is not None]
                sent = sum(a.stats.requests for a in agents)
                if t + 1e-6 >= TIMELINE_EVERY_S * len(timeline):
                    timeline.append({"t_s": round(t, 1), "wall_s": round(time.monotonic() - wall_start, 1),
                                     "sent": sent, "answers": dict(replies),
                                     "median_error_m": round(float(np.median(errors)), 3) if errors else None})
                print(f"\r  {t:5.0f} / {duration_s:.0f} s  {sent} requests  "
                      f"{replies.get('ok', 0)} ok  {replies.get('no_reply', 0)} lost  kills {len(processes.killed)}  "
                      f"crashes {len(processes.crashes)}  median error "
                      f"{np.median(errors) if errors else math.nan:.2f} m ", end="", flush=True)

            wall_start, cpu_start = time.monotonic(), os.times()
            # On a signal the simulation returns early with what it drove; only then do the processes stop.
            summaries = simulate(config, db.path, specs, seconds=duration_s, connect=processes.endpoints,
                                 fleet=processes.fleet, device=device, seed=seed, progress=progress, stop=stop,
                                 zenoh_config=processes.zenoh_config)
            wall_s, cpu = time.monotonic() - wall_start, os.times()
            print()
            processes.check()
        finally:
            schedule.finish()
            processes.stop()
    interrupted = stop.is_set()
    simulated_s = summaries[0]["seconds"] if summaries else 0.0
    report = summarize(summaries, processes, robots=robots, duration_s=simulated_s, chaos=chaos)
    report.update(requested_duration_s=duration_s, interrupted=interrupted, routers=len(processes.routers))
    if interrupted and simulated_s > timeline[-1]["t_s"]:  # the plot then runs to where the robots stopped
        lost = {"no_reply": report["lost"]} if report["lost"] else {}
        timeline.append({"t_s": round(simulated_s, 1), "wall_s": round(wall_s, 1), "sent": report["sent"],
                         "answers": report["answered_by_status"] | lost, "median_error_m": None})
    report["wall_s"] = round(wall_s, 1)
    report["timeline"] = timeline
    report["cpu_s"] = {"robots": round(cpu.user + cpu.system - cpu_start.user - cpu_start.system, 1),
                       **{name: round(v, 1) for name, v in sorted(processes.cpu_s.items())}}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "robots.json").write_text(json.dumps(summaries, indent=2) + "\n")
    plot_timeline(report, out / "soak.png")
    if interrupted:
        print(f"interrupted after {simulated_s:.0f} of {duration_s:.0f} simulated s; the report covers those")
    print(f"{report['sent']} requests: {report['answered_by_status']}; lost {report['lost']}; "
          f"kills {len(report['kills'])}; crashes {report['crashes']}; collisions {report['collisions']}; "
          f"x-y error median {report['localization_error']['median_m']:.2f} m")
    print(f"report: {out / 'report.json'}, per robot: {out / 'robots.json'}, timeline: {out / 'soak.png'}")
    if interrupted:
        return stop.exit_code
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
        "global_requests": sum(s["global_requests"] for s in summaries),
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


def plot_timeline(report: dict, path: Path) -> Path:
    """Answers per second by status and the robots' median x-y error over the soak, with its kills."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["timeline"]
    fig, (rate_ax, error_ax) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, height_ratios=(2, 1))
    if len(rows) >= 2:
        t = np.array([r["t_s"] for r in rows])
        mid, dt = 0.5 * (t[1:] + t[:-1]), np.diff(t)
        statuses = sorted({s for r in rows for s in r["answers"]}, key=lambda s: (s != "ok", s))
        for status in statuses:
            counts = np.array([r["answers"].get(status, 0) for r in rows], float)
            rate_ax.plot(mid, np.diff(counts) / dt, label="lost (no answer)" if status == "no_reply" else status,
                         lw=1.5 if status == "ok" else 1.0)
        sent = np.array([r["sent"] for r in rows], float)
        rate_ax.plot(mid, np.diff(sent) / dt, "k:", lw=1, label="sent")
        error_ax.plot(t, [np.nan if r["median_error_m"] is None else r["median_error_m"] for r in rows], "C0")
    for kill in report["kills"]:
        for ax in (rate_ax, error_ax):
            color = {"w": "C3", "s": "C4"}.get(kill["process"][0], "C2")  # workers, schedulers, routers
            ax.axvline(kill["at_s"], color=color, lw=0.6, alpha=0.6)
    rate_ax.set_ylabel("per second (robots' clock)")
    rate_ax.set_title(f"{report['robots']} robots, {report['duration_s']:.0f} s: {report['sent']:,} sent, "
                      f"{report['lost']} lost, {report['crashes']} crashes\n(kills: workers red, schedulers violet, "
                      "routers green)", fontsize=9)
    rate_ax.legend(loc="center right", fontsize=8)
    error_ax.set_ylabel("median x-y error [m]")
    error_ax.set_xlabel("simulated s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
