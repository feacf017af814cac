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
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet import net, wire
from fleet.mapdb import MapDatabase, open_map
from fleet.panorama import wrap_angle
from fleet.query import EdgeQuery, SearchWindow

from ._services import Service
from ._stopping import stop_on_signals

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    """A pre-rendered frame's edge query and the true pose it was seen from."""

    query: EdgeQuery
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
            # Without the edges' orientation: a frames file (save_frames) holds none, and a replay is the same.
            frames.append(Frame(EdgeQuery(query.rows, query.offsets, query.edge_fraction),
                                tuple(float(v) for v in pose)))
            if len(frames) == count:
                return frames
    if not frames:
        raise ValueError(f"no rendered frame of map {db.map_id} has enough edges")
    return frames


def save_frames(frames: list[Frame], path: Path, db: MapDatabase) -> Path:
    """Writes ``frames`` of ``db`` as one ``.npz``: the edge sets made where OpenCV is (Canny), for a
    machine without it (the GPU image) to replay."""
    np.savez_compressed(path, map_id=db.map_id, cylinder=np.array([db.cylinder.height, db.cylinder.width]),
                        lengths=np.array([f.query.size for f in frames]),
                        rows=np.concatenate([f.query.rows for f in frames]),
                        offsets=np.concatenate([f.query.offsets for f in frames]),
                        edge_fraction=np.array([f.query.edge_fraction for f in frames]),
                        truth=np.array([f.truth for f in frames], np.float64))
    return path


def load_frames(path: Path, db: MapDatabase) -> list[Frame]:
    """The frames :func:`save_frames` wrote, checked to be of ``db`` (its id and cylinder)."""
    with np.load(path) as data:
        if str(data["map_id"]) != db.map_id or tuple(data["cylinder"]) != (db.cylinder.height, db.cylinder.width):
            raise ValueError(f"{path}: frames of map {data['map_id']} on a {tuple(data['cylinder'])} cylinder, not "
                             f"of {db.map_id} on {(db.cylinder.height, db.cylinder.width)}")
        ends = np.cumsum(data["lengths"])
        rows, offsets = np.split(data["rows"], ends[:-1]), np.split(data["offsets"], ends[:-1])
        return [Frame(EdgeQuery(r, o, float(e)), tuple(float(v) for v in t))
                for r, o, e, t in zip(rows, offsets, data["edge_fraction"], data["truth"])]


@dataclass
class Outcome:
    robot: int
    sent_s: float
    latency_ms: float
    status: str  # "lost" when no reply came back at all
    worker: str | None
    xy_error_m: float | None
    yaw_error_rad: float | None
    hostile: bool = False
    mutation: str | None = None  # a hostile message's (vgm fuzz's mutations)


def run_load(session, fleet: str, map_id: str, frames: list[Frame], *, robots: int, rate_hz: float,
             seconds: float, deadline_s: float = 1.0, window: tuple[float, float] | None = (0.5, 0.3),
             progress: bool = False, first_robot: int = 0, stop=None, hostile: int = 0,
             hostile_rate_hz: float = 50.0) -> tuple[list[Outcome], float]:
    """Open-loop load of ``robots`` (ids ``r<first_robot>`` on) at ``rate_hz`` for ``seconds``; returns the
    outcomes and the sending time. Robots are spread over the live schedulers as robot agents are.

    The first ``hostile`` of them are attackers instead: each sends only hostile messages (the
    mutations of ``vgm fuzz``, drawn as it draws them) at ``hostile_rate_hz``; their outcomes are
    marked ``hostile``.

    ``stop`` (a ``threading.Event`` or ``multiprocessing.Event``), once set, ends the sending early;
    the requests out then drain as at the normal end, and the sending time is the time actually sent."""
    import zenoh

    from fleet.client import SchedulerDirectory, read_reply

    directory = SchedulerDirectory(session, fleet)
    time.sleep(0.2)  # the liveliness history
    lock = threading.Lock()
    outcomes: list[Outcome] = []
    outstanding = [0]
    from scheduler import SchedulerConfig

    from ._fuzz_mutations import MUTATIONS, WEIGHTS, mutate

    # A mutation may clear the deadline, and the scheduler's default then holds: wait that long.
    hostile_wait_s = max(deadline_s, SchedulerConfig.default_deadline_ms / 1e3)
    rng = np.random.default_rng(robots)
    period = [1 / (hostile_rate_hz if r < hostile else rate_hz) for r in range(robots)]
    schedule = [(float(rng.uniform(0, period[r])), r) for r in range(robots)]
    heapq.heapify(schedule)
    seq, started, next_report = 0, time.perf_counter(), 5.0
    while schedule:
        due, robot = heapq.heappop(schedule)
        if due > seconds:
            break
        wait = started + due - time.perf_counter()
        if wait > 0:
            (time.sleep if stop is None else stop.wait)(wait)
        if stop is not None and stop.is_set():
            break
        frame = frames[(robot * 7 + seq) % len(frames)]
        x, y, yaw = frame.truth
        search = None if window is None else SearchWindow(x + 0.05, y - 0.05, yaw + 0.02, *window)
        request = wire.LocalizeRequest(f"r{first_robot + robot}", map_id, seq, time.time_ns(), frame.query,
                                       window=search, deadline_ns=time.time_ns() + int(deadline_s * 1e9))
        payload, mutation = wire.encode_request(request), None
        if robot < hostile:
            mutation = MUTATIONS[int(rng.choice(len(MUTATIONS), p=WEIGHTS))]
            payload = mutate(mutation, request, rng)
        sent = time.perf_counter()
        got: list = []

        def on_reply(reply, got=got):
            if reply.ok is not None and not got:  # an unreadable one counts as bad_reply, not as lost
                got.append(read_reply(reply.ok.payload.to_bytes(), None))

        def on_done(sent=sent, got=got, robot=robot, truth=frame.truth, mutation=mutation):
            reply = got[0] if got else None
            xy = yaw_error = None
            if reply is not None and reply.pose is not None:
                xy = math.hypot(reply.pose[0] - truth[0], reply.pose[1] - truth[1])
                yaw_error = abs(wrap_angle(reply.pose[2] - truth[2]))
            outcome = Outcome(first_robot + robot, sent - started, (time.perf_counter() - sent) * 1e3,
                              "lost" if reply is None else reply.status,
                              None if reply is None else reply.worker_id, xy, yaw_error, robot < hostile, mutation)
            with lock:
                outcomes.append(outcome)
                outstanding[0] -= 1

        with lock:
            outstanding[0] += 1
        session.get(directory.key_for(request.robot_id), payload=payload,
                    handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                    timeout=(deadline_s if mutation is None else hostile_wait_s) + 1.0)
        seq += 1
        heapq.heappush(schedule, (due + period[robot], robot))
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


_GENERATOR_STOP = None  # in a generator process: the parent's stop, shared (see run_load_processes)


def _generator_started(stop) -> None:
    """A generator process ignores SIGINT (a terminal's Ctrl-C reaches its whole process group) and
    stops when the parent sets the shared ``stop`` instead, so that its outcomes still come back."""
    global _GENERATOR_STOP
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _GENERATOR_STOP = stop


def _load_process(endpoint: str, fleet: str, map_id: str, frames: list[Frame], robots: int, first_robot: int,
                  options: dict) -> tuple[list[Outcome], float]:
    session = net.open_session(connect=(endpoint,))
    try:
        return run_load(session, fleet, map_id, frames, robots=robots, first_robot=first_robot, stop=_GENERATOR_STOP,
                        **options)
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
    # A threading.Event does not cross processes: the parent passes its ``stop`` on through a shared one.
    stop = options.pop("stop", None)
    context = multiprocessing.get_context("spawn")
    shared_stop = context.Event()
    with context.Pool(processes, initializer=_generator_started, initargs=(shared_stop,)) as pool:
        pending = [pool.apply_async(_load_process, (endpoint, fleet, map_id, frames, n, first,
                                                    dict(options, progress=options.get("progress") and i == 0)))
                   for i, (n, first) in enumerate(zip(shares, firsts)) if n]
        give_up = math.inf
        while (waiting := [p for p in pending if not p.ready()]) and time.monotonic() < give_up:
            waiting[0].wait(0.1)
            if stop is not None and stop.is_set() and not shared_stop.is_set():
                shared_stop.set()
                give_up = time.monotonic() + options.get("deadline_s", 1.0) + 30.0
        # Interrupted, a generator that has not returned its outcomes well after draining (one that died)
        # is left out: the interrupted report then holds only what the others sent.
        results = [p.get() for p in pending if p.ready()]
    return ([o for outcomes, _ in results for o in outcomes],
            max((sent_for for _, sent_for in results), default=0.0))


def summarize(outcomes: list[Outcome], sent_for: float, *, robots: int, rate_hz: float) -> dict:
    """The report of a load: counts, latency and error over the honest robots' requests, and
    the attackers' (if any) under ``hostile``."""
    attacks = [o for o in outcomes if o.hostile]
    outcomes = [o for o in outcomes if not o.hostile]
    statuses: dict[str, int] = {}
    workers: dict[str, int] = {}
    for o in outcomes:
        statuses[o.status] = statuses.get(o.status, 0) + 1
        if o.worker:
            for w in o.worker.split("+"):
                workers[w] = workers.get(w, 0) + 1
    answered = [o for o in outcomes if o.status != "lost"]
    ok = [o for o in answered if o.xy_error_m is not None]
    xy = np.array([o.xy_error_m for o in ok]) if ok else np.array([math.nan])
    yaw = np.array([o.yaw_error_rad for o in ok]) if ok else np.array([math.nan])
    total_workers = sum(workers.values()) or 1
    report = {
        "robots": robots, "rate_hz": rate_hz, "duration_s": sent_for,
        "sent": len(outcomes), "answered": len(answered), "lost": statuses.get("lost", 0),
        "status_counts": statuses,
        "latency_ms": _percentiles([o.latency_ms for o in answered]),
        "latency_ms_by_status": {status: _percentiles([o.latency_ms for o in answered if o.status == status])
                                 for status in sorted(statuses) if status != "lost"},
        "throughput_rps": len(answered) / sent_for if sent_for > 0 else 0.0,
        "ok_per_s": statuses.get("ok", 0) / sent_for if sent_for > 0 else 0.0,
        "worker_share": {w: n / total_workers for w, n in sorted(workers.items())},
        "localization_error": {"median_xy_m": float(np.median(xy)), "p95_xy_m": float(np.percentile(xy, 95)),
                               "median_yaw_rad": float(np.median(yaw))},
    }
    if attacks:
        hostile_statuses: dict[str, int] = {}
        for o in attacks:
            hostile_statuses[o.status] = hostile_statuses.get(o.status, 0) + 1
        lost = [o.mutation for o in attacks if o.status == "lost"]
        report["hostile"] = {"robots": len({o.robot for o in attacks}), "sent": len(attacks),
                             "status_counts": hostile_statuses, "lost": len(lost),
                             "lost_by_mutation": {m: lost.count(m) for m in sorted(set(lost), key=str)},
                             "latency_ms": _percentiles([o.latency_ms for o in attacks if o.status != "lost"])}
    return report


def _percentiles(latencies: list[float]) -> dict[str, float]:
    values = np.array(latencies) if latencies else np.array([math.nan])
    return {k: float(np.percentile(values, p)) for k, p in (("p50", 50), ("p95", 95), ("p99", 99))} | \
        {"max": float(np.max(values))}


def plot_latency(outcomes: list[Outcome], path: Path, title: str) -> Path | None:
    """The latency histogram by status; None where matplotlib is not installed (the GPU image)."""
    try:
        import matplotlib
    except ImportError:
        print(f"no {path.name}: matplotlib is not installed here")
        return None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    answered = [o for o in outcomes if o.status != "lost" and not o.hostile]
    fig, ax = plt.subplots(figsize=(7, 4))
    bins = np.linspace(0.0, max([o.latency_ms for o in answered], default=1.0), 81)
    for status in sorted({o.status for o in answered}, key=lambda s: (s != "ok", s)):
        ax.hist([o.latency_ms for o in answered if o.status == status], bins=bins, label=status, alpha=0.8)
    ax.legend()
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
         global_search: bool = False, schedulers: int = 1, generators: int = 1, hostile: int = 0,
         hostile_rate_hz: float = 50.0, frames_file: Path | None = None, save_frames_to: Path | None = None) -> int:
    """Runs the load test and writes ``report.json`` and ``latency.png``; returns 1 if a request was lost.

    SIGINT or SIGTERM ends the load early: the sending stops and drains, then the service's
    processes stop, and the report of what was sent is written, marked ``interrupted``; the return
    is then the signal's shell code, 130 or 143.
    """
    if min(robots, workers, schedulers, generators) < 1 or rate_hz <= 0 or duration_s <= 0:
        raise ValueError(f"--robots, --workers, --schedulers, --generators, --rate and --duration must be "
                         f"positive, got {robots}, {workers}, {schedulers}, {generators}, {rate_hz}, {duration_s}")
    if not 0 <= hostile < robots or hostile_rate_hz <= 0 or (hostile and generators > 1):
        raise ValueError(f"--hostile must be in 0..robots-1 with a positive --hostile-rate, and one generator; "
                         f"got {hostile} of {robots} at {hostile_rate_hz} Hz with {generators} generators")
    db = open_map(map_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if frames_file is not None:
        rendered = load_frames(frames_file, db)
    else:
        print(f"rendering {frames} frames of {db.map_id} ...", flush=True)
        rendered = prerender(db, frames, device=device if device.startswith("cuda") else "cpu")
    if save_frames_to is not None:
        print(f"frames: {save_frames(rendered, save_frames_to, db)}")
    print(f"{len(rendered)} frames, median {int(np.median([f.query.size for f in rendered]))} edges", flush=True)
    window = None if global_search else (max(0.5, db.grid_m), 0.3)  # a sparse lattice needs a wider box
    # A signal sets ``stop``: the load ends and drains before the Service's processes stop (on leaving
    # its block; they have their own process group, so a terminal's Ctrl-C does not reach them).
    with stop_on_signals() as stop:
        load = dict(robots=robots, processes=generators, rate_hz=rate_hz, seconds=duration_s,
                    deadline_s=deadline_s, window=window, progress=True, stop=stop,
                    **({"hostile": hostile, "hostile_rate_hz": hostile_rate_hz} if hostile else {}))
        sending = f"sending: {robots} robots at {rate_hz:g} Hz for {duration_s:g} s ..."
        if connect:
            print(sending, flush=True)
            outcomes, sent_for = run_load_processes(connect, fleet, db.map_id, rendered, **load)
        else:
            with Service([db.path], workers=workers, device=device, fleet=fleet, schedulers=schedulers) as service:
                print(sending, flush=True)
                outcomes, sent_for = run_load_processes(service.endpoint, fleet, db.map_id, rendered, **load)
    interrupted = stop.is_set()
    report = summarize(outcomes, sent_for, robots=robots, rate_hz=rate_hz)
    report.update(map_id=db.map_id, workers=workers if not connect else None,
                  schedulers=schedulers if not connect else None, generators=generators, device=device,
                  cpus=os.cpu_count(), search="global" if global_search else "narrowed",
                  requested_duration_s=duration_s, interrupted=interrupted)
    if interrupted:
        print(f"interrupted after {sent_for:.1f} of {duration_s:g} s; the report covers those")
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_latency(outcomes, out / "latency.png", f"{robots} robots at {rate_hz:g} Hz, {report['answered']} answered"
                 + (f", {hostile} hostile" if hostile else ""))
    lat = report["latency_ms"]
    print(f"{report['sent']} sent, {report['answered']} answered, {report['lost']} lost; "
          f"{report['throughput_rps']:.0f} replies/s; latency p50 {lat['p50']:.1f} p95 {lat['p95']:.1f} "
          f"p99 {lat['p99']:.1f} max {lat['max']:.1f} ms; statuses {report['status_counts']}")
    if hostile:
        attack = report["hostile"]
        print(f"hostile: {attack['robots']} robot(s) sent {attack['sent']}, lost {attack['lost']}; "
              f"statuses {attack['status_counts']}")
    print(f"report: {out / 'report.json'}, histogram: {out / 'latency.png'}")
    if interrupted:
        return stop.exit_code
    return 1 if report["lost"] else 0
