"""``vgm worker``: a process that holds maps on one device and answers match requests over Zenoh.

Zenoh runs a queryable's callbacks one at a time on one thread, so the callback
only stamps the query and queues it. One batching thread takes what arrives
within ``batch_window_ms`` (or ``max_batch`` requests), checks each request,
scores all of a map's narrowed requests in one :meth:`Matcher.match` and
replies to each. A request that cannot be served gets a reply with its status
and reason; no request takes the process down, and none takes its batch-mates
with it: each is decoded and checked on its own as it arrives (a bad one is
answered ``bad_request`` there and never joins a batch), and should a batch's
matching still fail, its requests are matched again one by one so that only
the one that fails is answered ``internal_error``.

Admission by expected wait: the worker keeps running estimates of its service
time per narrowed and per global request, and answers ``overloaded`` at once
(within milliseconds, not at the deadline) a request that could not be matched
before its requester stops waiting: the request's ``deadline_ns``, or the
earlier give-up time a scheduler attaches to what it forwards
(:func:`fleet.service_time.encode_give_up`). Work whose requester has given up by the
time its turn comes is dropped unmatched.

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

import dataclasses
import json
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fleet import net, service_time, wire
from fleet.mapdb import open_map
from fleet.query import EdgeQuery

from ._matcher import Matcher, MatchResult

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
    threads: int | None = None  # on a CPU, threads per scoring launch (default: every core this process may use)
    metrics_port: int | None = None  # Prometheus' /metrics here (fleet.metrics; 0: a free port); None: none
    metrics_host: str = "127.0.0.1"

MAP_CHANGED_EXIT = 3
BATCH_MARGIN_NS = int(service_time.BATCH_MARGIN_S * 1e9)  # a batch ends this long before a member's give-up
SERVICE_TIME_SMOOTHING = 0.3  # weight of the newest batch in the running service-time estimates
WARM_UP_GLOBAL_EDGES = 1000  # about a 320 x 240 frame's query after the edge rule
PROBE_AFTER_S = 15.0  # a kind its estimate refuses, untimed this long, is tried once to be timed again


@dataclass
class _Job:
    """One admitted request: its query, when it arrived, and when its requester stops waiting."""

    query: Any
    received: float  # time.perf_counter()
    request: wire.LocalizeRequest
    give_up_ns: int  # Unix ns; 0: nobody said


class ServiceTimes:
    """Running estimates of the batcher's seconds per query edge, for narrowed and for global
    requests: matching costs about in proportion to the edges it scores (a global search of 300
    edges takes about twice one of 150). As TCP estimates its retransmission timeout, each keeps a
    smoothed mean and mean deviation and plans with the mean plus two deviations: a request
    admitted on it is seldom late. The first deviation is half the mean."""

    MIN_EDGES = 50  # what even a near-empty request costs to launch and answer

    def __init__(self, narrowed_s_per_edge: float = 2e-5, global_s_per_edge: float = 2e-3):
        self.mean: dict[str, float] = {}
        self.deviation: dict[str, float] = {}
        self.observed_at: dict[str, float] = {}  # time.monotonic() of each kind's last timing (or reset)
        self.reset("narrowed", narrowed_s_per_edge)
        self.reset("global", global_s_per_edge)

    def reset(self, kind: str, per_edge_s: float) -> None:
        self.mean[kind], self.deviation[kind] = per_edge_s, per_edge_s / 2
        self.observed_at[kind] = time.monotonic()

    @classmethod
    def edges(cls, request: wire.LocalizeRequest) -> int:
        return max(request.query.size, cls.MIN_EDGES)

    def observe(self, kind: str, *, seconds: float, edges: int) -> None:
        a, per_edge = SERVICE_TIME_SMOOTHING, seconds / max(edges, 1)
        self.deviation[kind] = (1 - a) * self.deviation[kind] + a * abs(per_edge - self.mean[kind])
        self.mean[kind] = (1 - a) * self.mean[kind] + a * per_edge
        self.observed_at[kind] = time.monotonic()

    def missed(self, kind: str) -> None:
        """A request admitted on these estimates could not be answered in time: plan more
        cautiously (the deviation grows by a tenth of the mean; the smoothing brings it back)."""
        self.deviation[kind] += 0.1 * self.mean[kind]

    def seconds(self, kind: str, edges: int) -> float:
        """What ``edges`` of ``kind`` are planned to take: the mean plus two deviations."""
        return (self.mean[kind] + 2.0 * self.deviation[kind]) * edges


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
            self.matchers[db.map_id] = Matcher(db, device=config.device, bits=config.bits, score=config.score,
                                               threads=config.threads)
            log.info("worker %s holds map %s (%d templates)", config.worker_id, db.map_id, db.template_count)
        self.inbox: queue.Queue = queue.Queue(maxsize=config.queue_bound)
        self.backlog: deque[_Job] = deque()  # global requests, oldest first
        self.global_batch = config.global_batch or (1 if config.device == "cpu" else config.max_batch)
        self.stopping = threading.Event()
        self.done = threading.Event()
        self.latencies_ms: deque[float] = deque(maxlen=2000)
        self.counts = {"served": 0, "rejected": 0, "batches": 0, "bad_request": 0, "dropped": 0,
                       "internal_error": 0, "probes": 0}
        self.in_flight = 0
        self.service_times = ServiceTimes()
        self.metrics = None  # fleet.metrics.Metrics, with metrics_port
        # Admitted and not yet matched or dropped, by kind: [requests, edges].
        self.queued = {"narrowed": [0, 0], "global": [0, 0]}
        self._queued_lock = threading.Lock()
        self.busy_until = 0.0  # time.perf_counter() when the match now running is expected to end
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
        self._watch_thread = threading.Thread(target=self._watch_maps, name="map-watch", daemon=True)
        self._watch_thread.start()
        self._warm_up()
        if c.metrics_port is not None:
            from fleet.metrics import Metrics

            self.metrics = Metrics("worker", c.worker_id, lambda: dict(self.counts))
            port = self.metrics.serve(c.metrics_port, c.metrics_host)
            log.info("worker %s: metrics on http://%s:%d/metrics", c.worker_id, c.metrics_host, port)
        # Announce last: the scheduler may route to us as soon as it sees the token.
        self._token = self.session.liveliness().declare_token(net.alive_key(c.fleet, c.worker_id))
        log.info("worker %s serving %s on %s", c.worker_id, ", ".join(self.matchers), c.device)
        return self

    def _warm_up(self) -> None:
        """A narrowed and a global match per map before announcing: loading the kernels takes
        seconds, which the first robots' requests would otherwise wait for. The second round
        times each kind: the first service-time estimates."""
        from fleet.query import EdgeQuery, SearchWindow

        for map_id, matcher in self.matchers.items():
            h, w = matcher.db.cylinder.height, matcher.db.cylinder.width
            rows = np.arange(64, dtype=np.int16) % h
            offsets = (np.arange(64, dtype=np.int16) % (w // 8)).astype(np.int16)
            x, y = matcher.db.positions[0]
            query = EdgeQuery(rows, offsets, 0.05, 0.0)
            started = time.perf_counter()
            matcher.match([query] * 2, [SearchWindow(float(x), float(y), 0.0, 0.5, 0.3), None])
            log.info("worker %s: map %s warmed up in %.1f s", self.config.worker_id, map_id,
                     time.perf_counter() - started)
            # The slowest map's cost per edge: the running estimates start from it. A global search is
            # timed at the size of a real frame's query: at 64 edges its launch overhead made the cost per
            # edge half as much again, enough to refuse a 320 x 240 frame's global search on a CPU, and a
            # refused kind is never timed again to mend it.
            for kind, window, size in (("narrowed", SearchWindow(float(x), float(y), 0.0, 0.5, 0.3), 64),
                                       ("global", None, WARM_UP_GLOBAL_EDGES)):
                timed = EdgeQuery(np.arange(size, dtype=np.int16) % h,
                                  (np.arange(size, dtype=np.int16) % (w // 8)).astype(np.int16), 0.05, 0.0)
                seconds = []
                for _ in range(2):  # the faster of two: a busy moment at start-up would be taken for the cost
                    started = time.perf_counter()
                    matcher.match([timed], [window])
                    seconds.append(time.perf_counter() - started)
                per_edge = min(seconds) / timed.size
                if map_id == next(iter(self.matchers)) or per_edge > self.service_times.mean[kind]:
                    self.service_times.reset(kind, per_edge)

    def info(self) -> dict:
        shard = list(self.config.shard) if self.config.shard is not None else None
        return {"worker_id": self.config.worker_id, "maps": sorted(self.matchers), "device": self.config.device,
                "shards": {map_id: shard for map_id in self.matchers},
                "max_batch": self.config.max_batch, "queue_bound": self.config.queue_bound}

    def _on_info(self, query) -> None:
        with query:
            query.reply(query.key_expr, json.dumps(self.info()).encode())

    def _on_query(self, query) -> None:
        """Zenoh's thread: check the request on its own and admit it, or answer it at once."""
        try:
            if self.stopping.is_set():
                self._reply(query, wire.error_reply("overloaded", "worker is stopping"))
                return
            job = self._admit(query, time.perf_counter(), _give_up_ns(query))
            if job is None:
                return
            self._count_queued(job, +1)  # before the batcher can take it
            try:
                self.inbox.put_nowait(job)
            except queue.Full:
                self._count_queued(job, -1)
                self.counts["rejected"] += 1
                self._reply(query, wire.error_reply("overloaded", f"worker queue is full ({self.config.queue_bound})",
                                                    job.request))
        except Exception as error:  # a bug must not leave the asker waiting or stop the queryable
            log.exception("worker %s: request not admitted", self.config.worker_id)
            self.counts["internal_error"] += 1
            self._reply(query, wire.error_reply("internal_error", f"{type(error).__name__}: {error}"))

    def _admit(self, query, received: float, give_up_ns: int, *, by_wait: bool = True) -> _Job | None:
        """The request of ``query`` checked on its own, or None after answering it: ``bad_request``,
        ``unknown_map``, ``deadline_exceeded``, or ``overloaded`` when its expected wait and match
        would end after its requester stops waiting."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = wire.decode_request(payload)
        except wire.WireError as error:
            self.counts["bad_request"] += 1
            self._reply(query, wire.error_reply("bad_request", str(error)))
            return None
        matcher = self.matchers.get(request.map_id)
        if matcher is None:
            self._reply(query, wire.error_reply("unknown_map", f"worker {self.config.worker_id} does not hold "
                                                f"map {request.map_id!r}", request))
            return None
        cylinder = matcher.db.cylinder
        edges = request.query
        if edges.size and (edges.rows.max() >= cylinder.height
                           or np.abs(edges.offsets.astype(np.int32)).max() >= cylinder.width):
            self.counts["bad_request"] += 1
            self._reply(query, wire.error_reply(
                "bad_request", f"edges outside map {request.map_id}'s {cylinder.height} x {cylinder.width} "
                "cylinder", request))
            return None
        if request.deadline_ns and (not give_up_ns or request.deadline_ns < give_up_ns):
            give_up_ns = request.deadline_ns
        job = _Job(query, received, request, give_up_ns)
        if self._expired(job, time.time_ns(), "the deadline passed before the request arrived", admitted=False):
            return None
        if give_up_ns and by_wait:
            left_s = (give_up_ns - time.time_ns()) / 1e9
            wait_s, own_s = self.expected_wait_s(request)
            if not service_time.admits(wait_s + own_s, left_s) and not self._probe(request, wait_s, left_s):
                self.counts["rejected"] += 1
                self._reply(query, wire.error_reply(
                    "overloaded", f"worker {self.config.worker_id} expects {wait_s * 1e3:.0f} ms of queue and "
                    f"{own_s * 1e3:.0f} ms to match; the requester waits {left_s * 1e3:.0f} ms more", request,
                    worker_id=self.config.worker_id))
                return None
        return job

    def _probe(self, request: wire.LocalizeRequest, wait_s: float, left_s: float) -> bool:
        """Whether to take a request that its estimate refuses, to time it: only a refusal ever ends an
        estimate that came out too high (a slow warm-up, a busy moment) when every request of its kind
        is refused and none is timed. With nothing queued, its kind untimed for :data:`PROBE_AFTER_S`,
        and the estimate's mean alone within the requester's whole wait (not the admission's share of
        it), one goes through (``probes``)."""
        kind = "global" if request.window is None else "narrowed"
        times = self.service_times
        if wait_s > 0 or time.monotonic() - times.observed_at[kind] < PROBE_AFTER_S:
            return False
        if times.mean[kind] * ServiceTimes.edges(request) > left_s:
            return False
        times.observed_at[kind] = time.monotonic()  # one probe per PROBE_AFTER_S
        self.counts["probes"] += 1
        return True

    def _count_queued(self, job: _Job, sign: int) -> None:
        counts = self.queued["global" if job.request.window is None else "narrowed"]
        with self._queued_lock:
            counts[0] = max(0, counts[0] + sign)
            counts[1] = max(0, counts[1] + sign * ServiceTimes.edges(job.request)) if counts[0] else 0

    def expected_wait_s(self, request: wire.LocalizeRequest | None = None) -> tuple[float, float]:
        """``(wait, match)``: the seconds ``request`` arriving now would wait for the work ahead of
        it, and then take itself, by the running service-time estimates (None: a narrowed request
        of :attr:`ServiceTimes.MIN_EDGES` edges).

        Narrowed requests wait for the narrowed ones queued and for the global searches run between
        their batches (``global_batch`` after each); a global one waits for every one ahead of it.
        """
        times = self.service_times
        kind = "narrowed" if request is None or request.window is not None else "global"
        own = times.seconds(kind, ServiceTimes.edges(request) if request is not None else ServiceTimes.MIN_EDGES)
        with self._queued_lock:
            (narrowed, narrowed_edges), (globals_, global_edges) = self.queued["narrowed"], self.queued["global"]
        wait = max(0.0, self.busy_until - time.perf_counter()) + times.seconds("narrowed", narrowed_edges)
        if kind == "global":
            return wait + times.seconds("global", global_edges), own
        between = min(globals_, (narrowed // self.config.max_batch + 1) * self.global_batch)
        return wait + times.seconds("global", global_edges) * between / max(globals_, 1), own

    def load_ms(self) -> dict[str, float]:
        """The worker's load as every reply carries it (:class:`fleet.service_time.WorkerLoad`)."""
        times = self.service_times
        return service_time.WorkerLoad(
            wait_narrowed_s=self.expected_wait_s()[0], wait_global_s=self.expected_wait_s(_GLOBAL_PROBE)[0],
            narrowed_s_per_edge=times.seconds("narrowed", 1000) / 1000,
            global_s_per_edge=times.seconds("global", 1000) / 1000).timings_ms()

    def _reply(self, query, reply: wire.LocalizeReply) -> None:
        """Answers ``query`` with ``reply`` and the worker's load; a reply that cannot be encoded (a
        bug: a NaN made while matching) is answered ``internal_error`` instead, at WARNING."""
        reply = dataclasses.replace(reply, timings_ms={**reply.timings_ms, **self.load_ms()})
        try:
            payload = wire.encode_reply(reply)
        except wire.WireError as error:
            log.warning("worker %s: the %s reply to robot %s #%s cannot be encoded (%s); answered internal_error",
                        self.config.worker_id, reply.status, reply.robot_id, reply.seq, error)
            self.counts["internal_error"] += 1
            payload = wire.encode_reply(dataclasses.replace(
                reply, status="internal_error", reason=f"worker {self.config.worker_id}: its {reply.status} reply "
                f"could not be encoded: {error}", pose=None, score=None, covariance=None, ambiguity=None,
                p_right=None, hypotheses=(), timings_ms={}))
        try:
            with query:
                query.reply(query.key_expr, payload)
        except Exception as error:  # the asker went away: nobody is left to answer
            log.debug("worker %s: the reply to robot %s #%s could not be sent: %s", self.config.worker_id,
                     reply.robot_id, reply.seq, error)

    # --- batching --------------------------------------------------------------------------------

    def _serve(self) -> None:
        carry = None  # a narrowed job that did not fit the last batch: the first of the next
        while not (self.stopping.is_set() and self.inbox.empty() and not self.backlog and carry is None):
            batch, carry = self._next_batch(carry)
            if batch:
                for job in batch:  # narrowed ones run now; global ones wait on in the backlog
                    if job.request.window is not None:
                        self._count_queued(job, -1)
                self._guarded(self._process, batch)
            if self.backlog:
                jobs = [self.backlog.popleft() for _ in range(min(self.global_batch, len(self.backlog)))]
                for job in jobs:
                    self._count_queued(job, -1)
                self._guarded(self._match_globals, jobs)
        self.done.set()

    def _next_batch(self, carry: _Job | None) -> tuple[list[_Job], _Job | None]:
        """The next batch: what arrives within ``batch_window_ms`` of its first job (or is queued
        already), up to ``max_batch``, and only while the narrowed ones' planned matching time lets
        each of them finish before its requester gives up: a batch answers all at its end, so a big
        one on a CPU would make all of them late. Returns the batch and the job that did not fit."""
        batch: list[_Job] = []
        edges, earliest_ns, until = 0, 0, None
        while len(batch) < self.config.max_batch:
            if carry is not None:
                job, carry = carry, None
            else:
                if until is None:  # with globals waiting, take only what is already here
                    timeout = 0 if self.backlog else 0.05
                else:
                    timeout = until - time.perf_counter()
                    if timeout <= 0:
                        break
                try:
                    job = self.inbox.get(timeout=timeout)
                except queue.Empty:
                    break
            if until is None:
                until = time.perf_counter() + self.config.batch_window_ms / 1e3
            if job.request.window is not None:
                more = edges + ServiceTimes.edges(job.request)
                ends_ns = time.time_ns() + int(self.service_times.seconds("narrowed", more) * 1e9)
                give_up_ns = min(filter(None, (earliest_ns, job.give_up_ns)), default=0)
                if give_up_ns and ends_ns > give_up_ns - BATCH_MARGIN_NS:
                    if edges:  # others are in: it starts the next batch
                        return batch, job
                    # Alone it would still be late (admitted on a wait that grew): answer now and
                    # spare the matching for requests that can still make it.
                    self._count_queued(job, -1)
                    self.counts["dropped"] += 1
                    self.service_times.missed("narrowed")
                    self._reply(job.query, wire.error_reply("deadline_exceeded", "its match would end after the "
                                                            "requester stops waiting", job.request))
                    continue
                edges, earliest_ns = more, give_up_ns
            batch.append(job)
        return batch, carry

    def answer_now(self, batch) -> None:
        """Answers every request of ``batch`` ``(query, received)`` before returning, global ones too:
        the in-process service of accelerated time, which has no batching thread (nor queue)."""
        admitted = (self._admit(query, received, 0, by_wait=False) for query, received in batch)
        jobs = [job for job in admitted if job is not None]
        self._process(jobs)
        while self.backlog:
            self._match_globals([self.backlog.popleft()])

    def _guarded(self, work, jobs: list[_Job]) -> None:
        """``work(jobs)``; if it fails (a bug: matching already isolates each request), every job is
        answered ``internal_error``."""
        self.in_flight = len(jobs)
        try:
            work(jobs)
        except Exception as error:  # a bug must not leave askers waiting or kill the worker
            log.exception("batch failed")
            for job in jobs:
                self._fail(job, error)
        self.in_flight = 0

    def _fail(self, job: _Job, error: Exception) -> None:
        self.counts["internal_error"] += 1
        self._reply(job.query, wire.error_reply("internal_error", f"{type(error).__name__}: {error}", job.request,
                                                worker_id=self.config.worker_id))

    def _match_globals(self, jobs: list[_Job]) -> None:
        """Global requests from the backlog: those nobody waits for any more are dropped, the rest matched."""
        now_ns = time.time_ns()
        self._match_and_reply([job for job in jobs if not self._expired(
            job, now_ns, "the deadline passed while global searches ahead of it ran")], is_global=True)

    def _expired(self, job: _Job, now_ns: int, why: str, *, admitted: bool = True) -> bool:
        """True, with a ``deadline_exceeded`` reply, when nobody waits for ``job``'s answer at ``now_ns``
        (for an ``admitted`` one: the estimates it was admitted on were too hopeful)."""
        if job.give_up_ns and now_ns > job.give_up_ns:
            self.counts["dropped"] += 1
            if admitted:
                self.service_times.missed("global" if job.request.window is None else "narrowed")
            self._reply(job.query, wire.error_reply("deadline_exceeded", why, job.request))
            return True
        return False

    def _process(self, batch: list[_Job]) -> None:
        """Narrowed requests of ``batch`` matched together; global ones go to the backlog."""
        self.counts["batches"] += 1
        narrowed = []
        now_ns = time.time_ns()
        for job in batch:
            if self._expired(job, now_ns, "the deadline passed before matching"):
                continue
            if job.request.window is not None:
                narrowed.append(job)
            elif len(self.backlog) >= self.config.queue_bound:
                self._count_queued(job, -1)  # counted as waiting since it was admitted
                self.counts["rejected"] += 1
                self._reply(job.query, wire.error_reply("overloaded", f"worker {self.config.worker_id} has "
                                                        f"{len(self.backlog)} global searches waiting", job.request))
            else:
                self.backlog.append(job)
        self._match_and_reply(narrowed, is_global=False)

    def _match_and_reply(self, jobs: list[_Job], *, is_global: bool) -> None:
        """One :meth:`Matcher.match` per map over ``jobs``, and the replies. Should a batch fail, its
        requests are matched one by one: only the one that fails is answered ``internal_error``."""
        by_map: dict[str, list[_Job]] = {}
        for job in jobs:
            by_map.setdefault(job.request.map_id, []).append(job)
        for map_id, jobs in by_map.items():
            requests = [job.request for job in jobs]
            kind, edges = ("global" if is_global else "narrowed"), sum(ServiceTimes.edges(r) for r in requests)
            started = time.perf_counter()
            self.busy_until = started + self.service_times.seconds(kind, edges)
            try:
                results = self.matchers[map_id].match([r.query for r in requests], [r.window for r in requests],
                                                      top_k=max(r.top_k for r in requests))
            except Exception as error:
                if len(jobs) == 1:
                    log.exception("worker %s: request %s of %s failed", self.config.worker_id,
                                  requests[0].seq, requests[0].robot_id)
                    self._fail(jobs[0], error)
                else:
                    log.warning("worker %s: a batch of %d failed (%s); matching them one by one",
                                self.config.worker_id, len(jobs), error)
                    for job in jobs:
                        self._match_and_reply([job], is_global=is_global)
                continue
            finally:
                self.busy_until = 0.0
            match_s = time.perf_counter() - started
            for job, result in zip(jobs, results):
                total_ms = (time.perf_counter() - job.received) * 1e3
                self._reply(job.query, result_reply(job.request, result, worker_id=self.config.worker_id,
                                                    match_ms=match_s * 1e3, total_ms=total_ms, batch=len(jobs)))
                self.latencies_ms.append(total_ms)
                self.counts["served"] += 1
                if self.metrics is not None:
                    self.metrics.observe(total_ms / 1e3)
            # The replies too: their encoding and sending is the batcher's time as well.
            self.service_times.observe(kind, seconds=time.perf_counter() - started, edges=edges)

    # --- stats and stopping ----------------------------------------------------------------------

    def stats(self) -> dict:
        latencies = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        p50, p95, p99 = np.percentile(latencies, [50, 95, 99])
        return {"worker_id": self.config.worker_id, "maps": sorted(self.matchers), "queue": self.inbox.qsize(),
                "global_backlog": len(self.backlog),
                "in_flight": self.in_flight, "queue_bound": self.config.queue_bound, **self.counts,
                "load_ms": self.load_ms(),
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
        # Each thread ends once done is set. Joined before the session closes and the interpreter
        # exits: a daemon thread still inside Zenoh's Rust code then aborts the process at exit
        # ("FATAL: exception not rethrown", seen once in 8 runs of a worker stopped under load).
        for thread in (self._thread, self._stats_thread, self._watch_thread):
            thread.join(timeout=5.0)
        self._match.undeclare()
        self._info.undeclare()
        if self.metrics is not None:
            self.metrics.close()
        self.session.close()
        self.session = None
        log.info("worker %s stopped after %d requests", self.config.worker_id, self.counts["served"])


# A global request of no edges: what expected_wait_s needs to tell a global one's wait.
_GLOBAL_PROBE = wire.LocalizeRequest("probe", "probe", 0, 0,
                                     EdgeQuery(np.zeros(0, np.int16), np.zeros(0, np.int16), 0.0))


def result_reply(request: wire.LocalizeRequest, result: MatchResult, *, worker_id: str, match_ms: float,
                 total_ms: float, batch: int) -> wire.LocalizeReply:
    """The reply to ``request`` of a worker that matched it as ``result`` in a batch of ``batch``."""
    timings = {"queue": total_ms - match_ms, "match": match_ms, "total": total_ms, "batch": float(batch)}
    if result.status != "ok":
        reason = {"empty_window": "no template inside the search window",
                  "empty_query": "the request holds no edge pixels"}.get(result.status, result.status)
        return wire.error_reply(result.status, reason, request, worker_id=worker_id, timings_ms=timings)
    hypotheses = tuple({"x": h.x, "y": h.y, "yaw": h.yaw, "score": h.score,
                        **({} if h.p_right is None else {"p_right": h.p_right})}
                       for h in result.hypotheses[: request.top_k])
    return wire.LocalizeReply(
        status="ok", robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
        capture_time_ns=request.capture_time_ns, pose=result.pose, score=result.best.score,
        covariance=result.covariance, ambiguity=result.ambiguity, p_right=result.p_right, hypotheses=hypotheses,
        worker_id=worker_id, timings_ms=timings)


def _give_up_ns(query) -> int:
    """The give-up time a scheduler attached to ``query`` (0 when none, or unreadable)."""
    try:
        attachment = query.attachment
        return service_time.decode_give_up(attachment.to_bytes()) if attachment is not None else 0
    except (AttributeError, wire.WireError):
        return 0


def main(config: WorkerConfig) -> int:
    """Runs a worker until SIGTERM or SIGINT."""
    worker = Worker(config).start()
    net.wait_for_stop_signal(until=worker.map_changed)
    worker.stop()
    return MAP_CHANGED_EXIT if worker.map_changed.is_set() else 0
