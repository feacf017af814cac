"""``vgm worker``: a process that holds maps on one device and answers match requests over Zenoh.

Zenoh runs a queryable's callbacks one at a time on one thread, so the callback
only stamps the query and queues it. One batching thread takes what arrives
within ``batch_window_ms`` (or ``max_batch`` requests), checks each request,
scores all of a map's narrowed requests in one :meth:`Matcher.match` and
replies to each. A request that cannot be served gets a reply with its status
and reason; no request takes the process down.

Global requests (no search window) read every template: half a second on a CPU
against a millisecond for a narrowed one. They wait in a backlog of their own,
and between two batches of narrowed work the thread runs at most
``global_batch`` of them, so a lost robot's search never holds up the tracking
of the others. The backlog is bounded too (``queue_bound``).

Stopping (SIGTERM or :meth:`Worker.stop`): the liveliness token goes first, so
the scheduler sends nothing new; queued work is finished and answered; then
the session closes.

Maps are checked on load (sizes, and every file's SHA-256 unless ``verify`` is
off). A map folder that changes on disk while it is served (rebuilt, edited,
deleted) is refused: the worker stops as above and exits with status 3, so that
``vgm pool`` restarts it on the new map, checked again.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet import net, wire
from fleet.mapdb import open_map

from ._matcher import Matcher

log = logging.getLogger(__name__)


@dataclass
class WorkerConfig:
    worker_id: str
    maps: list[Path]
    device: str = "cpu"
    fleet: str = net.DEFAULT_FLEET
    connect: tuple[str, ...] = (net.DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    bits: int = 8
    score: str = "oriented"  # the Matcher's similarity: "oriented" or "paper"
    max_batch: int = 64
    batch_window_ms: float = 2.0
    queue_bound: int = 256
    global_batch: int | None = None  # globals run between narrowed batches (default: 1 on a CPU, else max_batch)
    zenoh_config: str | None = None  # a JSON5 file (configs/zenoh/); endpoints above are added to it
    shard: tuple[float, float, float, float] | None = None  # serve only this x0, y0, x1, y1 box of each map
    verify: bool = True  # check the templates' SHA-256 on load (reads every byte once)
    watch_s: float = 2.0  # how often the map folders are checked for changes

MAP_CHANGED_EXIT = 3


class Worker:
    """Serves ``vgm/<fleet>/worker/<id>/match`` for the maps in ``config``."""

    def __init__(self, config: WorkerConfig):
        if not wire.is_valid_name(config.worker_id):
            raise ValueError(f"worker id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {config.worker_id!r}")
        self.config = config
        self.matchers: dict[str, Matcher] = {}
        self.disk_states: dict[str, tuple] = {}
        self.map_changed = threading.Event()
        for path in config.maps:
            db = open_map(path, verify=config.verify)
            self.disk_states[db.map_id] = (db, db.disk_state())
            if config.shard is not None:
                db = db.shard(config.shard)
            self.matchers[db.map_id] = Matcher(db, device=config.device, bits=config.bits, score=config.score)
            log.info("worker %s holds map %s (%d templates)", config.worker_id, db.map_id, db.template_count)
        self.inbox: queue.Queue = queue.Queue(maxsize=config.queue_bound)
        self.backlog: deque = deque()  # (query, received, request) of global requests, oldest first
        self.global_batch = config.global_batch or (1 if config.device == "cpu" else config.max_batch)
        self.stopping = threading.Event()
        self.done = threading.Event()
        self.latencies_ms: deque[float] = deque(maxlen=2000)
        self.counts = {"served": 0, "rejected": 0, "batches": 0}
        self.in_flight = 0
        self.session = None

    # --- Zenoh side ------------------------------------------------------------------------------

    def start(self) -> "Worker":
        c = self.config
        self.session = net.open_session(connect=c.connect, listen=c.listen, config_file=c.zenoh_config)
        self._match = self.session.declare_queryable(net.worker_key(c.fleet, c.worker_id, "match"), self._on_query)
        self._info = self.session.declare_queryable(net.worker_key(c.fleet, c.worker_id, "info"), self._on_info)
        self._stats = self.session.declare_publisher(net.worker_key(c.fleet, c.worker_id, "stats"))
        self._thread = threading.Thread(target=self._serve, name="batcher", daemon=True)
        self._thread.start()
        self._stats_thread = threading.Thread(target=self._publish_stats, name="stats", daemon=True)
        self._stats_thread.start()
        threading.Thread(target=self._watch_maps, name="map-watch", daemon=True).start()
        self._warm_up()
        # Announce last: the scheduler may route to us as soon as it sees the token.
        self._token = self.session.liveliness().declare_token(net.alive_key(c.fleet, c.worker_id))
        log.info("worker %s serving %s on %s", c.worker_id, ", ".join(self.matchers), c.device)
        return self

    def _warm_up(self) -> None:
        """One narrowed and one global match per map before announcing: loading the kernels takes
        seconds, which the first robots' requests would otherwise wait for."""
        from fleet.query import EdgeQuery, SearchWindow

        for map_id, matcher in self.matchers.items():
            h, w = matcher.db.cylinder.height, matcher.db.cylinder.width
            rows = np.arange(64, dtype=np.int16) % h
            offsets = (np.arange(64, dtype=np.int16) % (w // 8)).astype(np.int16)
            x, y = matcher.db.positions[0]
            started = time.perf_counter()
            matcher.match([EdgeQuery(rows, offsets, 0.05, 0.0)] * 2,
                          [SearchWindow(float(x), float(y), 0.0, 0.5, 0.3), None])
            log.info("worker %s: map %s warmed up in %.1f s", self.config.worker_id, map_id,
                     time.perf_counter() - started)

    def info(self) -> dict:
        shard = list(self.config.shard) if self.config.shard is not None else None
        return {"worker_id": self.config.worker_id, "maps": sorted(self.matchers), "device": self.config.device,
                "shards": {map_id: shard for map_id in self.matchers},
                "max_batch": self.config.max_batch, "queue_bound": self.config.queue_bound}

    def _on_info(self, query) -> None:
        with query:
            query.reply(query.key_expr, json.dumps(self.info()).encode())

    def _on_query(self, query) -> None:
        if self.stopping.is_set():
            self._reply(query, wire.error_reply("overloaded", "worker is stopping"))
            return
        try:
            self.inbox.put_nowait((query, time.perf_counter()))
        except queue.Full:
            self.counts["rejected"] += 1
            self._reply(query, wire.error_reply("overloaded", f"worker queue is full ({self.config.queue_bound})"))

    def _reply(self, query, reply: wire.LocalizeReply) -> None:
        try:
            with query:
                query.reply(query.key_expr, wire.encode_reply(reply))
        except Exception:  # the asker may be gone; nothing to lose here
            log.debug("reply failed", exc_info=True)

    # --- batching --------------------------------------------------------------------------------

    def _serve(self) -> None:
        window = self.config.batch_window_ms / 1e3
        while not (self.stopping.is_set() and self.inbox.empty() and not self.backlog):
            batch = []
            try:  # with globals waiting, take only what is already here
                batch.append(self.inbox.get(timeout=0 if self.backlog else 0.05))
            except queue.Empty:
                pass
            until = time.perf_counter() + window
            while batch and len(batch) < self.config.max_batch:
                left = until - time.perf_counter()
                if left <= 0:
                    break
                try:
                    batch.append(self.inbox.get(timeout=left))
                except queue.Empty:
                    break
            if batch:
                self._guarded(self._process, batch, [query for query, _ in batch])
            if self.backlog:
                jobs = [self.backlog.popleft() for _ in range(min(self.global_batch, len(self.backlog)))]
                self._guarded(self._match_globals, jobs, [query for query, _, _ in jobs])
        self.done.set()

    def answer_now(self, batch) -> None:
        """Answers every request of ``batch`` ``(query, received)`` before returning, global ones too:
        the in-process service of accelerated time, which has no batching thread."""
        self._process(batch)
        while self.backlog:
            self._match_globals([self.backlog.popleft()])

    def _guarded(self, work, jobs, queries) -> None:
        """``work(jobs)``; if it fails, every one of ``queries`` is answered ``worker_failed``."""
        self.in_flight = len(queries)
        try:
            work(jobs)
        except Exception as error:  # a bug must not leave askers waiting or kill the worker
            log.exception("batch failed")
            for query in queries:
                self._reply(query, wire.error_reply("worker_failed", f"{type(error).__name__}: {error}"))
        self.in_flight = 0

    def _match_globals(self, jobs) -> None:
        """Global requests from the backlog: those past their deadline are answered so, the rest matched."""
        now_ns = time.time_ns()
        self._match_and_reply([(query, received, request) for query, received, request in jobs if not self._expired(
            query, request, now_ns, "the deadline passed while global searches ahead of it ran")])

    def _expired(self, query, request, now_ns: int, why: str) -> bool:
        """True, with a ``deadline_exceeded`` reply, when ``request``'s deadline is past at ``now_ns``."""
        if request.deadline_ns and now_ns > request.deadline_ns:
            self._reply(query, wire.error_reply("deadline_exceeded", why, request))
            return True
        return False

    def _process(self, batch) -> None:
        self.counts["batches"] += 1
        narrowed = []
        now_ns = time.time_ns()
        for query, received in batch:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                request = wire.decode_request(payload)
            except wire.WireError as error:
                self._reply(query, wire.error_reply("bad_request", str(error)))
                continue
            matcher = self.matchers.get(request.map_id)
            if matcher is None:
                self._reply(query, wire.error_reply("unknown_map", f"worker {self.config.worker_id} does not hold "
                                                    f"map {request.map_id!r}", request))
                continue
            if self._expired(query, request, now_ns, "the deadline passed before matching"):
                continue
            cylinder = matcher.db.cylinder
            if request.rows.size and (request.rows.max() >= cylinder.height
                                      or np.abs(request.offsets.astype(np.int32)).max() >= cylinder.width):
                self._reply(query, wire.error_reply(
                    "bad_request", f"edges outside map {request.map_id}'s {cylinder.height} x {cylinder.width} "
                    "cylinder", request))
                continue
            if request.window is not None:
                narrowed.append((query, received, request))
            elif len(self.backlog) >= self.config.queue_bound:
                self.counts["rejected"] += 1
                self._reply(query, wire.error_reply("overloaded", f"worker {self.config.worker_id} has "
                                                    f"{len(self.backlog)} global searches waiting", request))
            else:
                self.backlog.append((query, received, request))
        self._match_and_reply(narrowed)

    def _match_and_reply(self, jobs) -> None:
        """One :meth:`Matcher.match` per map over ``jobs`` ``(query, received, request)``, and the replies."""
        by_map: dict[str, list] = {}
        for job in jobs:
            by_map.setdefault(job[2].map_id, []).append(job)
        for map_id, jobs in by_map.items():
            started = time.perf_counter()
            results = self.matchers[map_id].match([r.query() for _, _, r in jobs], [r.window for _, _, r in jobs],
                                                  top_k=max(r.top_k for _, _, r in jobs))
            match_ms = (time.perf_counter() - started) * 1e3
            for (query, received, request), result in zip(jobs, results):
                total_ms = (time.perf_counter() - received) * 1e3
                self._reply(query, self._result_reply(request, result, match_ms=match_ms, total_ms=total_ms,
                                                      batch=len(jobs)))
                self.latencies_ms.append(total_ms)
                self.counts["served"] += 1

    def _result_reply(self, request, result, *, match_ms, total_ms, batch) -> wire.LocalizeReply:
        timings = {"queue": total_ms - match_ms, "match": match_ms, "total": total_ms, "batch": float(batch)}
        if result.status != "ok":
            reason = {"empty_window": "no template inside the search window",
                      "empty_query": "the request holds no edge pixels"}.get(result.status, result.status)
            return wire.error_reply(result.status, reason, request, worker_id=self.config.worker_id,
                                    timings_ms=timings)
        hypotheses = tuple({"x": h.x, "y": h.y, "yaw": h.yaw, "score": h.score,
                            **({} if h.p_right is None else {"p_right": h.p_right})}
                           for h in result.hypotheses[: request.top_k])
        return wire.LocalizeReply(
            status="ok", robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
            capture_time_ns=request.capture_time_ns, pose=result.pose, score=result.best.score,
            covariance=result.covariance, ambiguity=result.ambiguity, p_right=result.p_right, hypotheses=hypotheses,
            worker_id=self.config.worker_id, timings_ms=timings)

    # --- stats and stopping ----------------------------------------------------------------------

    def stats(self) -> dict:
        latencies = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        p50, p95, p99 = np.percentile(latencies, [50, 95, 99])
        return {"worker_id": self.config.worker_id, "maps": sorted(self.matchers), "queue": self.inbox.qsize(),
                "global_backlog": len(self.backlog),
                "in_flight": self.in_flight, "queue_bound": self.config.queue_bound, **self.counts,
                "p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99), "time_ns": time.time_ns()}

    def _publish_stats(self) -> None:
        while not self.done.wait(1.0):
            try:
                self._stats.put(json.dumps(self.stats()).encode())
            except Exception:
                log.debug("stats publish failed", exc_info=True)

    def _watch_maps(self) -> None:
        while not self.done.wait(self.config.watch_s) and not self.map_changed.is_set():
            for map_id, (db, state) in self.disk_states.items():
                if db.disk_state() != state:
                    log.error("worker %s: map %s at %s changed on disk since it was loaded; refusing it and "
                              "stopping (exit %d, a pool restarts the worker on the new map)",
                              self.config.worker_id, map_id, db.path, MAP_CHANGED_EXIT)
                    self.map_changed.set()
                    return

    def stop(self, timeout: float = 30.0) -> None:
        """Stops taking work, answers what is queued, then leaves."""
        if self.session is None:
            return
        self._token.undeclare()
        self.stopping.set()
        self.done.wait(timeout)
        self._match.undeclare()
        self._info.undeclare()
        self.session.close()
        self.session = None
        log.info("worker %s stopped after %d requests", self.config.worker_id, self.counts["served"])


def main(config: WorkerConfig) -> int:
    """Runs a worker until SIGTERM or SIGINT."""
    worker = Worker(config).start()
    net.wait_for_stop_signal(until=worker.map_changed)
    worker.stop()
    return MAP_CHANGED_EXIT if worker.map_changed.is_set() else 0
