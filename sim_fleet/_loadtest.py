"""``vgm loadtest``: N robots sending real requests at 1 Hz through the scheduler, nothing lost.

Frames are rendered once from the map's own model at random drivable poses and
turned into edge queries by the robot's path (Canny, the 2.5 % rule, the cylinder);
the load then replays them open loop (a robot does not wait for its last
answer), so the load generator stays light. Each request carries the Eq. 20
window of a robot that is well localized (``m_d``, ``m_theta`` around a pose
near the truth) and a deadline. A request is *lost* when no reply at all comes
back; every other outcome (``ok``, ``overloaded``, ``deadline_exceeded``, ...) is
an answer. The report has the latency percentiles, the throughput, each
worker's share and the localization error against the frames' true poses.
"""

from __future__ import annotations

import heapq
import json
import logging
import math
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet import net, wire
from fleet.mapdb import MapDatabase, open_map
from fleet.query import SearchWindow

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    """A pre-rendered frame's edge query and the true pose it was seen from."""

    rows: np.ndarray
    offsets: np.ndarray
    edge_fraction: float
    truth: tuple[float, float, float]


def prerender(db: MapDatabase, count: int, *, seed: int = 0, device: str = "cpu", tries: int = 8) -> list[Frame]:
    """Up to ``count`` frames with enough edges, rendered at random drivable poses of ``db``'s model."""
    from robot_agent import TooFewEdges, edge_query

    from ._camera import map_camera
    from ._eval import sample_poses

    camera, sim = map_camera(db, device=device)
    rng = np.random.default_rng(seed)
    frames: list[Frame] = []
    for _ in range(tries):
        poses = sample_poses(db.occupancy, count, rng)
        for pose, image in zip(poses, sim.render(poses, seed=seed)):
            try:
                query = edge_query(image, camera, db.cylinder)
            except TooFewEdges:
                continue
            frames.append(Frame(query.rows, query.offsets, query.edge_fraction, tuple(float(v) for v in pose)))
            if len(frames) == count:
                return frames
    if not frames:
        raise ValueError(f"no rendered frame of map {db.map_id} has enough edges")
    return frames


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def serves(stats_by_scheduler: dict[str, dict], *, workers: int, schedulers: int = 1) -> bool:
    """True when at least ``schedulers`` schedulers' latest stats each list ``workers`` workers
    holding their maps: the service is up."""
    seen = [sum(1 for w in stats.get("workers", {}).values() if w["maps"])
            for stats in list(stats_by_scheduler.values())]
    return len(seen) >= schedulers and min(seen, default=0) >= workers


class Service:
    """Schedulers and workers started as processes for a run, and a session to reach them.

    The first scheduler listens on ``endpoint``; the others and the workers connect to it.
    """

    def __init__(self, map_dirs: list[Path], *, workers: int, device: str = "cpu", fleet: str = "loadtest",
                 endpoint: str | None = None, worker_queue_bound: int = 256, worker_command=None,
                 schedulers: int = 1):
        self.endpoint = endpoint or free_endpoint()
        self.fleet = fleet
        vgm = [sys.executable, "-m", "fleet.cli", "-q"]
        self.scheduler_procs = [
            subprocess.Popen(vgm + ["scheduler", "--id", f"s{i}", "--fleet", fleet, "--worker-queue-bound",
                                    str(worker_queue_bound)] +
                             (["--listen", self.endpoint] if i == 0 else ["--connect", self.endpoint]))
            for i in range(schedulers)]
        self.worker_procs = []
        for i in range(workers):
            command = (worker_command(f"w{i}", self.endpoint, fleet) if worker_command else
                       vgm + ["worker", "--id", f"w{i}", "--device", device, "--connect", self.endpoint,
                              "--fleet", fleet] + [a for m in map_dirs for a in ("--map", str(m))])
            self.worker_procs.append(subprocess.Popen(command))
        self.procs = self.scheduler_procs + self.worker_procs
        self.session = net.open_session(connect=(self.endpoint,))
        self.stats: dict[str, dict] = {}  # scheduler id -> its latest stats

        def on_stats(sample) -> None:
            stats = json.loads(sample.payload.to_bytes())
            self.stats[stats["scheduler_id"]] = stats

        self._sub = self.session.declare_subscriber(net.scheduler_stats_key(fleet), on_stats)
        deadline = time.monotonic() + 180

        while not serves(self.stats, workers=workers, schedulers=schedulers):
            if time.monotonic() > deadline or any(p.poll() is not None for p in self.procs):
                self.close()
                raise RuntimeError(f"the schedulers did not see {workers} workers (stats: {self.stats})")
            time.sleep(0.1)

    def routing_p99_us(self) -> float:
        """The worst scheduler's routing time p99, from their latest stats."""
        values = [s.get("routing_us", {}).get("p99", math.nan) for s in self.stats.values()]
        return max(values) if values else math.nan

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()

    def __enter__(self) -> "Service":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Outcome:
    robot: int
    sent_s: float
    latency_ms: float
    status: str  # "lost" when no reply came back at all
    worker: str | None
    xy_error_m: float | None
    yaw_error_rad: float | None


def run_load(session, fleet: str, map_id: str, frames: list[Frame], *, robots: int, rate_hz: float,
             seconds: float, deadline_s: float = 1.0, window: tuple[float, float] | None = (0.5, 0.3),
             progress: bool = False, first_robot: int = 0) -> tuple[list[Outcome], float]:
    """Open-loop load of ``robots`` (ids ``r<first_robot>`` on) at ``rate_hz`` for ``seconds``; returns the
    outcomes and the sending time. Robots are spread over the live schedulers as robot agents are."""
    import zenoh

    from fleet.client import SchedulerDirectory

    directory = SchedulerDirectory(session, fleet)
    time.sleep(0.2)  # the liveliness history
    lock = threading.Lock()
    outcomes: list[Outcome] = []
    outstanding = [0]
    rng = np.random.default_rng(robots)
    schedule = [(float(rng.uniform(0, 1 / rate_hz)), r) for r in range(robots)]
    heapq.heapify(schedule)
    seq, started, next_report = 0, time.perf_counter(), 5.0
    while schedule:
        due, robot = heapq.heappop(schedule)
        if due > seconds:
            break
        wait = started + due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        frame = frames[(robot * 7 + seq) % len(frames)]
        x, y, yaw = frame.truth
        search = None if window is None else SearchWindow(x + 0.05, y - 0.05, yaw + 0.02, *window)
        request = wire.LocalizeRequest(f"r{first_robot + robot}", map_id, seq, time.time_ns(), frame.rows, frame.offsets,
                                       frame.edge_fraction, window=search,
                                       deadline_ns=time.time_ns() + int(deadline_s * 1e9))
        sent = time.perf_counter()
        got: list = []

        def on_reply(reply, got=got):
            if reply.ok is not None and not got:
                try:
                    got.append(wire.decode_reply(reply.ok.payload.to_bytes()))
                except wire.WireError:
                    got.append(None)

        def on_done(sent=sent, got=got, robot=robot, truth=frame.truth):
            reply = got[0] if got else None
            xy = yaw_error = None
            if reply is not None and reply.pose is not None:
                xy = math.hypot(reply.pose[0] - truth[0], reply.pose[1] - truth[1])
                yaw_error = abs((reply.pose[2] - truth[2] + math.pi) % (2 * math.pi) - math.pi)
            outcome = Outcome(first_robot + robot, sent - started, (time.perf_counter() - sent) * 1e3,
                              "lost" if reply is None else reply.status,
                              None if reply is None else reply.worker_id, xy, yaw_error)
            with lock:
                outcomes.append(outcome)
                outstanding[0] -= 1

        with lock:
            outstanding[0] += 1
        session.get(directory.key_for(request.robot_id), payload=wire.encode_request(request),
                    handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=deadline_s + 1.0)
        seq += 1
        heapq.heappush(schedule, (due + 1 / rate_hz, robot))
        if progress and due >= next_report:
            with lock:
                answered = len(outcomes)
            print(f"\r{due:5.0f} / {seconds:.0f} s: {seq} sent, {answered} answered", end="", flush=True)
            next_report += 5.0
    sent_for = time.perf_counter() - started
    drain = time.monotonic() + deadline_s + 2.0
    while outstanding[0] > 0 and time.monotonic() < drain:
        time.sleep(0.01)
    if progress:
        print()
    directory.close()
    with lock:
        done = list(outcomes)
    lost_in_flight = seq - len(done)  # no reply and no end of the get: count them as lost too
    done += [Outcome(-1, sent_for, math.inf, "lost", None, None, None)] * lost_in_flight
    return done, sent_for


def _load_process(endpoint: str, fleet: str, map_id: str, frames: list[Frame], robots: int, first_robot: int,
                  options: dict) -> tuple[list[Outcome], float]:
    session = net.open_session(connect=(endpoint,))
    try:
        return run_load(session, fleet, map_id, frames, robots=robots, first_robot=first_robot, **options)
    finally:
        session.close()


def run_load_processes(endpoint: str, fleet: str, map_id: str, frames: list[Frame], *, robots: int,
                       processes: int, **options) -> tuple[list[Outcome], float]:
    """:func:`run_load` split over ``processes`` generator processes (each its own Zenoh session to
    ``endpoint``), for loads one Python process cannot send; the robots are divided between them."""
    if processes <= 1:
        session = net.open_session(connect=(endpoint,))
        try:
            return run_load(session, fleet, map_id, frames, robots=robots, **options)
        finally:
            session.close()
    import multiprocessing

    shares = [robots // processes + (i < robots % processes) for i in range(processes)]
    firsts = np.cumsum([0] + shares[:-1]).tolist()
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        results = pool.starmap(_load_process, [
            (endpoint, fleet, map_id, frames, n, first, dict(options, progress=options.get("progress") and i == 0))
            for i, (n, first) in enumerate(zip(shares, firsts)) if n])
    return [o for outcomes, _ in results for o in outcomes], max(sent_for for _, sent_for in results)


def summarize(outcomes: list[Outcome], sent_for: float, *, robots: int, rate_hz: float) -> dict:
    statuses: dict[str, int] = {}
    workers: dict[str, int] = {}
    for o in outcomes:
        statuses[o.status] = statuses.get(o.status, 0) + 1
        if o.worker:
            for w in o.worker.split("+"):
                workers[w] = workers.get(w, 0) + 1
    answered = [o for o in outcomes if o.status != "lost"]
    latencies = np.array([o.latency_ms for o in answered]) if answered else np.array([math.nan])
    ok = [o for o in answered if o.xy_error_m is not None]
    xy = np.array([o.xy_error_m for o in ok]) if ok else np.array([math.nan])
    yaw = np.array([o.yaw_error_rad for o in ok]) if ok else np.array([math.nan])
    total_workers = sum(workers.values()) or 1
    return {
        "robots": robots, "rate_hz": rate_hz, "duration_s": sent_for,
        "sent": len(outcomes), "answered": len(answered), "lost": statuses.get("lost", 0),
        "status_counts": statuses,
        "latency_ms": {k: float(np.percentile(latencies, p)) for k, p in (("p50", 50), ("p95", 95), ("p99", 99))}
        | {"max": float(np.max(latencies))},
        "throughput_rps": len(answered) / sent_for if sent_for > 0 else 0.0,
        "worker_share": {w: n / total_workers for w, n in sorted(workers.items())},
        "localization_error": {"median_xy_m": float(np.median(xy)), "p95_xy_m": float(np.percentile(xy, 95)),
                               "median_yaw_rad": float(np.median(yaw))},
    }


def plot_latency(outcomes: list[Outcome], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    latencies = [o.latency_ms for o in outcomes if o.status != "lost"]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(latencies, bins=80, color="tab:blue")
    ax.set_xlabel("end-to-end latency [ms]")
    ax.set_ylabel("requests")
    ax.set_yscale("log")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(map_dir: Path, *, robots: int, rate_hz: float, duration_s: float, workers: int, device: str, out: Path,
         connect: str | None = None, fleet: str = "loadtest", frames: int = 64, deadline_s: float = 1.0,
         global_search: bool = False, schedulers: int = 1, generators: int = 1) -> int:
    """Runs the load test and writes ``report.json`` and ``latency.png``; returns 1 if a request was lost."""
    if min(robots, workers, schedulers, generators) < 1 or rate_hz <= 0 or duration_s <= 0:
        raise ValueError(f"--robots, --workers, --schedulers, --generators, --rate and --duration must be "
                         f"positive, got {robots}, {workers}, {schedulers}, {generators}, {rate_hz}, {duration_s}")
    db = open_map(map_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"rendering {frames} frames of {db.map_id} ...", flush=True)
    rendered = prerender(db, frames, device=device if device.startswith("cuda") else "cpu")
    print(f"{len(rendered)} frames, median {int(np.median([len(f.rows) for f in rendered]))} edges", flush=True)
    window = None if global_search else (max(0.5, db.grid_m), 0.3)  # a sparse lattice needs a wider box
    load = dict(robots=robots, processes=generators, rate_hz=rate_hz, seconds=duration_s, deadline_s=deadline_s,
                window=window, progress=True)
    if connect:
        outcomes, sent_for = run_load_processes(connect, fleet, db.map_id, rendered, **load)
    else:
        with Service([db.path], workers=workers, device=device, fleet=fleet, schedulers=schedulers) as service:
            outcomes, sent_for = run_load_processes(service.endpoint, fleet, db.map_id, rendered, **load)
    report = summarize(outcomes, sent_for, robots=robots, rate_hz=rate_hz)
    report.update(map_id=db.map_id, workers=workers if not connect else None,
                  schedulers=schedulers if not connect else None, generators=generators, device=device,
                  cpus=os.cpu_count(), search="global" if global_search else "narrowed")
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_latency(outcomes, out / "latency.png", f"{robots} robots at {rate_hz:g} Hz, {report['answered']} answered")
    lat = report["latency_ms"]
    print(f"{report['sent']} sent, {report['answered']} answered, {report['lost']} lost; "
          f"{report['throughput_rps']:.0f} replies/s; latency p50 {lat['p50']:.1f} p95 {lat['p95']:.1f} "
          f"p99 {lat['p99']:.1f} max {lat['max']:.1f} ms; statuses {report['status_counts']}")
    print(f"report: {out / 'report.json'}, histogram: {out / 'latency.png'}")
    return 1 if report["lost"] else 0
