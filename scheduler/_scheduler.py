"""``vgm scheduler``: routes each robot's request to the least-loaded worker that holds its map.

Zenoh sends every query for a key to the same queryable, so the scheduler picks
workers itself. Workers are found through their liveliness tokens (history on,
so workers that started first are seen too) and asked once for the maps they
hold. A request is forwarded with a non-blocking ``get`` whose callbacks relay
the worker's reply; the scheduler never waits on its queryable thread.

For each request: ``rate_limited`` if the robot it came from (its key's last part)
is over its share (a token bucket of ``robot_rate_hz`` with ``robot_burst``, and
at most ``robot_in_flight`` at once: a robot that floods, with valid requests or
with garbage, cannot take the workers' queues or the scheduler's time from the
others), ``bad_request`` if its header is malformed (every field checked,
:func:`fleet.wire.peek_request`), ``no_worker`` if no
live worker holds its map, ``overloaded`` at once if every such worker already
has ``worker_queue_bound`` requests in flight, else forwarded within its
deadline. Admission is by expected wait: every reply of a worker carries its load
(its queue as time to wait, and its matching time per edge), and a request the
chosen worker would not match before the deadline is answered ``overloaded``
here, within a millisecond. The forward carries the time the scheduler gives up
on it (:func:`fleet.service_time.encode_give_up`), and a worker that could not answer by
then says ``overloaded`` at once too. When another worker could take the request, the first
attempt keeps half the time left for a retry there: after an ``overloaded``
answer, or no answer at all (the worker died, or hung). Without another worker the
first attempt has all of it. Failing that the request is answered
``overloaded``, ``deadline_exceeded`` (time ran out), or ``worker_failed`` (its
worker went away). Every request gets exactly one reply: a handler never raises
into Zenoh, and an unexpected error is answered ``internal_error`` and logged with
the robot's id.

Several schedulers may serve one fleet (each with its own ``scheduler_id``): each
announces itself with a liveliness token and answers on its own key as well as the
shared one; clients spread robots over them (:func:`fleet.net.pick_scheduler`). A
worker's queue bound holds per scheduler. The callbacks of a forwarded request
run on Zenoh's own threads (``indirect=False``: a Python thread per get was most
of the scheduler's CPU time) and only take note; what may wait (a retry's get,
the reply to the robot) goes to a small thread pool.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from fleet import net, service_time, wire
from fleet.panorama import wrap_angle

log = logging.getLogger(__name__)


@dataclass
class SchedulerConfig:
    fleet: str = net.DEFAULT_FLEET
    listen: tuple[str, ...] = (net.DEFAULT_ENDPOINT,)
    connect: tuple[str, ...] = ()
    default_deadline_ms: float = 2000.0
    max_deadline_ms: float = 60_000.0  # a deadline further ahead is held to this (a skewed clock, or an attack)
    attempt_timeout_ms: float | None = None  # the first worker's share of a deadline; default half of it
    worker_queue_bound: int = 64
    # Per robot; far above the paper's 1 Hz, so that only a misbehaving robot meets them.
    robot_rate_hz: float = 20.0
    robot_burst: int = 40
    robot_in_flight: int = 32
    zenoh_config: str | None = None  # a JSON5 file (configs/zenoh/); endpoints above are added to it
    scheduler_id: str = field(default_factory=lambda: default_scheduler_id())
    metrics_port: int | None = None  # Prometheus' /metrics here (fleet.metrics; 0: a free port); None: none
    metrics_host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        for name in ("default_deadline_ms", "max_deadline_ms", "worker_queue_bound", "robot_rate_hz", "robot_burst",
                     "robot_in_flight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"scheduler {name} must be a positive number, got {value!r}")
        if self.attempt_timeout_ms is not None and not self.attempt_timeout_ms > 0:
            raise ValueError(f"scheduler attempt_timeout_ms must be positive, got {self.attempt_timeout_ms!r}")
        if not wire.is_valid_name(self.scheduler_id):
            raise ValueError(f"scheduler scheduler_id must be 1-64 characters of A-Z a-z 0-9 _ . -, "
                             f"got {self.scheduler_id!r}")


def default_scheduler_id() -> str:
    """``<host>-<pid>``, made a valid name: unique among the schedulers of a fleet."""
    host = "".join(ch if ch.isalnum() or ch in "_.-" else "-" for ch in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


@dataclass
class _WorkerState:
    worker_id: str
    maps: set[str] = field(default_factory=set)
    shards: dict[str, tuple | None] = field(default_factory=dict)  # map id -> (x0, y0, x1, y1), None: all of it
    in_flight: int = 0
    served: int = 0
    failed: int = 0
    stats: dict = field(default_factory=dict)
    load: service_time.WorkerLoad | None = None  # the load its latest reply carried
    load_at: float = 0.0  # time.monotonic() of that reply
    since: dict = field(default_factory=lambda: {"narrowed": 0, "global": 0})  # edges sent it since

    def expected_s(self, kind: str, edges: int, now: float) -> float | None:
        """Seconds a request of ``kind`` and ``edges`` would wait and match on this worker, from its
        last reported load and what was sent it since; None when that report is stale."""
        if self.load is None or now - self.load_at > service_time.LOAD_FRESH_S:
            return None
        return self.load.expected_s(kind, edges, age_s=now - self.load_at, edges_since=self.since)


@dataclass
class _Part:
    """One shard's share of a request (the whole request when a worker holds the whole map)."""

    shard: tuple | None
    tried: list[str] = field(default_factory=list)
    reply: bytes | None = None
    status: str = "other"  # the reply's, read once where it is made ("other": unreadable)
    done: bool = False

    def answer(self, reply: wire.LocalizeReply) -> None:
        """A reply the scheduler makes itself for this part."""
        self.reply, self.status = wire.encode_reply(reply), reply.status


@dataclass
class _RobotShare:
    tokens: float
    refilled: float  # time.monotonic()
    in_flight: int = 0


# A request's way through the scheduler, and who moves it (``_Pending.state``; every move under
# the scheduler's lock, by :meth:`Scheduler._move`):
#
#   routing    Zenoh's request thread: admitted against its robot's share, its header checked, its
#              shards planned and workers picked; answered at once (refused), or
#   forwarded  the same thread: its parts sent; each part's answer is noted on Zenoh's reply thread
#              and finished on the hand-off pool (a retry on another worker, or the part done);
#   merging    the pool thread that finished its last part: the parts' replies made one;
#   answered   whoever gets there first, from any state: its one reply sent, its robot's place in
#              flight given back and its status counted. Nothing moves it further.
#
# A failure anywhere (a bug, a reply that cannot be encoded) answers the request ``internal_error``
# rather than leaving it: a request left in ``forwarded`` would hold its robot's place for good.
_MOVES = {"routing": {"forwarded", "answered"}, "forwarded": {"merging", "answered"},
          "merging": {"answered"}, "answered": set()}


@dataclass
class _Pending:
    query: object
    received: float  # time.perf_counter()
    payload: bytes = b""
    map_id: str = ""
    deadline: float = 0.0  # time.monotonic()
    echo: dict = field(default_factory=dict)
    parts: list[_Part] = field(default_factory=list)
    state: str = "routing"
    robot: _RobotShare | None = None


class Scheduler:
    def __init__(self, config: SchedulerConfig):
        self.config = config
        self.workers: dict[str, _WorkerState] = {}
        self.lock = threading.Lock()
        # Written from Zenoh's threads and the hand-off pool: only under the lock (:meth:`_count`).
        self.counts = {"requests": 0, "ok": 0, "bad_request": 0, "no_worker": 0, "overloaded": 0, "rate_limited": 0,
                       "retries": 0, "worker_failed": 0, "deadline_exceeded": 0, "internal_error": 0, "other": 0,
                       "overloaded_early": 0}
        self.robots: dict[str, _RobotShare] = {}
        self.latencies_ms: deque[float] = deque(maxlen=5000)
        self.routing_us: deque[float] = deque(maxlen=5000)
        self.session = None
        self.metrics = None  # fleet.metrics.Metrics, with metrics_port
        self.closed = threading.Event()
        # Work that a worker's answer sets off (a retry's get, the relay of the answer to the robot) runs
        # here, never on the Zenoh thread that delivered the answer: a get, or a reply that waits for a
        # congested link, would block that thread, and with it every message it still has to read
        # (seen in the 100-robot soak: the scheduler stopped reading its socket).
        self._handoff = ThreadPoolExecutor(4, thread_name_prefix="handoff")

    def start(self) -> "Scheduler":
        c = self.config
        self.session = net.open_session(listen=c.listen, connect=c.connect, config_file=c.zenoh_config)
        self._alive = self.session.liveliness().declare_subscriber(net.alive_key(c.fleet), self._on_alive,
                                                                   history=True)
        self._stats_sub = self.session.declare_subscriber(net.worker_key(c.fleet, "*", "stats"), self._on_stats)
        self._localize = [self.session.declare_queryable(key, self._on_request) for key in
                          (net.localize_key(c.fleet), net.scheduler_localize_key(c.fleet, c.scheduler_id))]
        self._stats_pub = self.session.declare_publisher(net.scheduler_stats_key(c.fleet, c.scheduler_id))
        self._token = self.session.liveliness().declare_token(net.scheduler_alive_key(c.fleet, c.scheduler_id))
        threading.Thread(target=self._publish_stats, name="stats", daemon=True).start()
        if c.metrics_port is not None:
            from fleet.metrics import Metrics

            self.metrics = Metrics("scheduler", c.scheduler_id, self._counts_now)
            port = self.metrics.serve(c.metrics_port, c.metrics_host)
            log.info("scheduler %s: metrics on http://%s:%d/metrics", c.scheduler_id, c.metrics_host, port)
        log.info("scheduler %s of fleet %r on %s", c.scheduler_id, c.fleet, ", ".join(c.listen or c.connect))
        return self

    # --- discovery -------------------------------------------------------------------------------

    def _on_alive(self, sample) -> None:
        try:
            worker_id = net.worker_of(sample.key_expr)
            if str(sample.kind).endswith("DELETE"):
                with self.lock:
                    self.workers.pop(worker_id, None)
                log.info("worker %s left", worker_id)
                return
            # Ask for its maps off this thread: a get must not block a callback.
            self.session.get(net.worker_key(self.config.fleet, worker_id, "info"),
                             handler=self._info_handler(worker_id), timeout=5.0)
        except Exception:  # a closing session, a key that is not a worker's: nothing to route to
            log.warning("liveliness sample %s not understood", sample.key_expr, exc_info=True)

    def _info_handler(self, worker_id: str):
        import zenoh

        def on_reply(reply) -> None:
            if reply.ok is None:
                return
            try:
                info = json.loads(reply.ok.payload.to_bytes())
                maps = set(info["maps"])
                shards = {m: (tuple(b) if b is not None else None) for m, b in info.get("shards", {}).items()}
            except Exception:  # anything a broken or hostile worker sends
                log.warning("worker %s sent unreadable info", worker_id)
                return
            with self.lock:
                state = self.workers.setdefault(worker_id, _WorkerState(worker_id))
                state.maps, state.shards = maps, shards
            log.info("worker %s joined with maps %s", worker_id, ", ".join(sorted(maps)))

        return zenoh.handlers.Callback(on_reply)

    def _on_stats(self, sample) -> None:
        try:
            stats = json.loads(sample.payload.to_bytes())
            worker_id = net.worker_of(sample.key_expr)
        except Exception:  # RecursionError too: stats are read for display only
            return
        if not isinstance(stats, dict):
            return
        with self.lock:
            state = self.workers.get(worker_id)
            if state is not None:
                state.stats = stats

    # --- routing ---------------------------------------------------------------------------------

    def _on_request(self, query) -> None:
        """Zenoh's thread: one reply for every query, whatever happens while routing it."""
        pending = _Pending(query, time.perf_counter())
        self._count("requests")
        try:
            self._route(pending)
        except Exception as error:
            self._failed(pending, error, "while routing")

    def _route(self, pending: _Pending) -> None:
        # Every message counts against the share of the robot whose key it came on, a malformed one
        # too: a robot that floods garbage pays for it in its own requests, not in the others'.
        c, query = self.config, pending.query
        pending.robot = self._admit(str(query.key_expr).rsplit("/", 1)[-1])
        if pending.robot is None:
            self._answer(pending, wire.LocalizeReply(
                "rate_limited", reason=f"over {c.robot_rate_hz:g} requests/s (burst {c.robot_burst}) or "
                                       f"{c.robot_in_flight} in flight for this robot"))
            return
        pending.payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            header = wire.peek_request(pending.payload)
        except wire.WireError as error:
            self._answer(pending, wire.error_reply("bad_request", str(error)))
            return
        budget = service_time.budget_s(header["deadline_ns"], time.time_ns(), default_s=c.default_deadline_ms / 1e3,
                                       max_s=c.max_deadline_ms / 1e3)
        pending.echo = {k: header[k] for k in ("robot_id", "map_id", "seq", "capture_time_ns")}
        if budget <= 0:
            self._answer(pending, wire.LocalizeReply("deadline_exceeded", reason="deadline already passed",
                                                     **pending.echo))
            return
        pending.map_id, pending.deadline = header["map_id"], time.monotonic() + budget
        self._forward(pending, header, budget)

    def _forward(self, pending: _Pending, header: dict, budget: float) -> None:
        shards, reason = self._plan(pending.map_id, header["window"])
        if shards is None:
            self._answer(pending, wire.LocalizeReply("no_worker", reason=reason, **pending.echo))
            return
        pending.parts = [_Part(shard) for shard in shards]
        # Pick every part's worker before sending any, so that a full pool refuses the whole request.
        chosen = [self._pick(pending.map_id, part.shard, []) for part in pending.parts]
        if any(worker is None for worker, _ in chosen):
            with self.lock:
                for worker, _ in chosen:
                    if worker is not None:
                        worker.in_flight -= 1
            status = next(status for worker, status in chosen if worker is None)
            reason = {"no_worker": f"no live worker holds map {pending.map_id!r}",
                      "overloaded": "every worker holding the map is at its queue bound"}[status]
            self._answer(pending, wire.LocalizeReply(status, reason=reason, **pending.echo))
            return
        kind = "narrowed" if header["window"] is not None else "global"
        if len(chosen) == 1:
            # Admission by the worker's own load, as it would decide itself: refused here, the robot
            # hears it within a millisecond and the worker spends nothing on it.
            worker, now = chosen[0][0], time.monotonic()
            with self.lock:
                expected = worker.expected_s(kind, header["edges"], now)
                if expected is not None and not service_time.admits(expected, budget):
                    worker.in_flight -= 1
                    self.counts["overloaded_early"] += 1
                    expected_ms = expected * 1e3
                else:
                    expected_ms = None
            if expected_ms is not None:
                self._answer(pending, wire.LocalizeReply(
                    "overloaded", reason=f"worker {worker.worker_id} expects {expected_ms:.0f} ms to wait and "
                    f"match; the requester waits {budget * 1e3:.0f} ms", **pending.echo))
                return
        self._move(pending, "forwarded")
        for part, (worker, _) in zip(pending.parts, chosen):
            with self.lock:
                worker.since[kind] += header["edges"]
            self._send(pending, part, worker)
        with self.lock:
            self.routing_us.append((time.perf_counter() - pending.received) * 1e6)

    def _admit(self, robot_id: str) -> _RobotShare | None:
        """The robot's share with one request taken from it, or None when it has none left."""
        c, now = self.config, time.monotonic()
        with self.lock:
            share = self.robots.get(robot_id)
            if share is None:
                share = self.robots[robot_id] = _RobotShare(float(c.robot_burst), now)
            share.tokens = min(float(c.robot_burst), share.tokens + (now - share.refilled) * c.robot_rate_hz)
            share.refilled = now
            if share.tokens < 1.0 or share.in_flight >= c.robot_in_flight:
                return None
            share.tokens -= 1.0
            share.in_flight += 1
            return share

    def _move(self, pending: _Pending, state: str) -> bool:
        """Moves ``pending`` to ``state``; False when that move is not allowed from where it is (it
        was answered meanwhile: the caller leaves it)."""
        with self.lock:
            if state not in _MOVES[pending.state]:
                return False
            pending.state = state
            if state == "answered" and pending.robot is not None:
                pending.robot.in_flight -= 1
            return True

    def _count(self, name: str) -> None:
        with self.lock:
            self.counts[name if name in self.counts else "other"] += 1

    def _plan(self, map_id: str, window) -> tuple[list | None, str]:
        """The shards a request needs: ``[None]`` when a worker holds the whole map; else the shards
        its window touches (narrowed) or all of them (global)."""
        with self.lock:
            holders = [w for w in self.workers.values() if map_id in w.maps]
            if not holders:
                return None, f"no live worker holds map {map_id!r}"
            if any(w.shards.get(map_id) is None for w in holders):
                return [None], ""
            shards = sorted({w.shards[map_id] for w in holders})
        if window is not None:
            x, y, d = window.x, window.y, window.m_d
            shards = [b for b in shards if b[0] - d <= x <= b[2] + d and b[1] - d <= y <= b[3] + d]
            if not shards:
                return None, f"no shard of map {map_id!r} covers the window around ({x:g}, {y:g})"
        return shards, ""

    def _holders(self, map_id: str, shard, exclude) -> list[_WorkerState]:
        """Live workers that hold ``shard`` of ``map_id`` (the whole map when None), but ``exclude``; under the lock."""
        return [w for w in self.workers.values() if map_id in w.maps and w.worker_id not in exclude
                and (shard is None and w.shards.get(map_id) is None or w.shards.get(map_id) == shard)]

    def _pick(self, map_id: str, shard, exclude: list[str]) -> tuple[_WorkerState | None, str | None]:
        with self.lock:
            holders = self._holders(map_id, shard, exclude)
            if not holders:
                return None, "no_worker"
            free = [w for w in holders if w.in_flight < self.config.worker_queue_bound]
            if not free:
                return None, "overloaded"
            best = min(free, key=lambda w: (w.in_flight, w.served))
            best.in_flight += 1
            return best, None

    def _send(self, pending: _Pending, part: _Part, worker: _WorkerState) -> None:
        """Forwards ``pending`` to ``worker`` for ``part``; tries once more elsewhere if it answers
        ``overloaded`` or not at all and another worker could."""
        import zenoh

        part.tried.append(worker.worker_id)
        left = pending.deadline - time.monotonic()
        # Keep time for one retry where another worker could take it. A worker that dies ends its
        # gets at once (its session closes); the timeout is for one that hangs.
        others = False
        if len(part.tried) == 1:
            with self.lock:
                others = bool(self._holders(pending.map_id, part.shard, part.tried))
        cap = self.config.attempt_timeout_ms
        timeout = service_time.attempt_s(left, others=others, cap_s=cap / 1e3 if cap is not None else None)
        sent = time.monotonic()
        got = []

        def on_reply(reply) -> None:
            if reply.ok is not None:
                got.append(reply.ok.payload.to_bytes())

        def on_done() -> None:
            try:
                finish()
            except Exception as error:  # the request must still get its reply
                self._failed(pending, error, "after the worker's answer")

        def finish() -> None:
            # What the worker said, if it can be used: read, and answering this request. A broken or
            # hostile worker's garbage, or its answer to another request, is as good as no answer.
            reply = _reply_to(got[0], pending.echo) if got else None
            overloaded = reply is not None and reply.status == "overloaded"
            with self.lock:
                worker.in_flight = max(0, worker.in_flight - 1)
                if reply is not None:
                    worker.served += 1
                else:
                    worker.failed += 1
                load = service_time.WorkerLoad.of_reply(reply.timings_ms) if reply is not None else None
                if load is not None:
                    worker.load, worker.load_at, worker.since = load, time.monotonic(), {"narrowed": 0, "global": 0}
            if (reply is None or overloaded) and time.monotonic() < pending.deadline - 0.005 and len(part.tried) < 2:
                retry, _ = self._pick(pending.map_id, part.shard, part.tried)
                if retry is not None:
                    self._count("retries")
                    if self._hand_off(pending, self._send, pending, part, retry):
                        return  # else closing: answer as things stand
            if reply is not None:
                part.reply, part.status = got[0], reply.status
            else:
                late = time.monotonic() >= pending.deadline - 0.005
                hung = not got and time.monotonic() - sent >= timeout - 0.005
                status = "deadline_exceeded" if late else "overloaded" if hung else "worker_failed"
                why = ("answered what cannot be read, or another request's answer" if got else
                       "did not answer within its share of the deadline" if hung else "went away before answering")
                part.answer(wire.LocalizeReply(status, reason=f"worker(s) {', '.join(part.tried)}: {why}",
                                               **pending.echo))
            if not self._hand_off(pending, self._part_done, pending, part):
                self._part_done(pending, part)  # closing: nothing else is left to wait for

        give_up_ns = time.time_ns() + int(timeout * 1e9)
        try:
            self.session.get(net.worker_key(self.config.fleet, worker.worker_id, "match"), payload=pending.payload,
                             attachment=service_time.encode_give_up(give_up_ns),
                             handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout)
        except Exception as error:  # a closing session: the request still gets its one reply
            with self.lock:
                worker.in_flight = max(0, worker.in_flight - 1)
            part.answer(wire.LocalizeReply("worker_failed", reason=f"cannot forward: {error}", **pending.echo))
            self._part_done(pending, part)

    def _hand_off(self, pending: _Pending, fn, *args) -> bool:
        """Runs ``fn(*args)`` for ``pending`` on the hand-off pool; False once the scheduler is closing
        (the pool is shut). What ``fn`` raises answers ``pending`` ``internal_error``: the pool would
        drop it, and the request with it."""
        def guarded() -> None:
            try:
                fn(*args)
            except Exception as error:
                self._failed(pending, error, "on the hand-off pool")

        try:
            self._handoff.submit(guarded)
            return True
        except RuntimeError:
            return False

    def _part_done(self, pending: _Pending, part: _Part) -> None:
        with self.lock:
            part.done = True
            if not all(p.done for p in pending.parts):
                return
        if not self._move(pending, "merging"):
            return  # answered meanwhile (a failure elsewhere)
        if len(pending.parts) == 1:
            self._send_reply(pending, pending.parts[0].reply, pending.parts[0].status)
            return
        try:
            merged = merge_replies([p.reply for p in pending.parts])
        except Exception as error:
            self._failed(pending, error, "while merging the shards' replies")
            return
        if not merged.robot_id:  # made here, for parts that were unreadable: say which request it answers
            merged = replace(merged, **pending.echo)
        self._answer(pending, merged)

    def _answer(self, pending: _Pending, reply: wire.LocalizeReply) -> None:
        """Answers ``pending`` with ``reply``, once; a reply that cannot be encoded is answered
        ``internal_error`` instead (logged at WARNING: the reply was the service's own)."""
        try:
            payload = wire.encode_reply(reply)
        except Exception as error:
            log.warning("scheduler %s: the %s reply to robot %s #%s cannot be encoded (%s); answered "
                        "internal_error", self.config.scheduler_id, reply.status, pending.echo.get("robot_id"),
                        pending.echo.get("seq"), error)
            reply = wire.LocalizeReply("internal_error", reason=f"scheduler {self.config.scheduler_id}: its "
                                       f"{reply.status} reply could not be encoded: {error}", **pending.echo)
            payload = wire.encode_reply(reply)
        self._send_reply(pending, payload, reply.status)

    def _send_reply(self, pending: _Pending, payload: bytes, status: str) -> None:
        """Answers the robot's query with ``payload`` (a reply of ``status``) if ``pending`` was not
        answered yet: the one place a reply leaves the scheduler."""
        if not self._move(pending, "answered"):
            return
        with self.lock:
            self.counts[status if status in self.counts else "other"] += 1
            latency_s = time.perf_counter() - pending.received
            self.latencies_ms.append(latency_s * 1e3)
        if self.metrics is not None:
            self.metrics.observe(latency_s)
        try:
            with pending.query as query:
                query.reply(query.key_expr, payload)
        except Exception as error:  # the robot's session went away: nobody is left to answer
            log.debug("scheduler %s: the reply to robot %s #%s could not be sent: %s", self.config.scheduler_id,
                     pending.echo.get("robot_id"), pending.echo.get("seq"), error)

    def _failed(self, pending: _Pending, error: Exception, where: str) -> None:
        """A bug met while handling ``pending``: logged with its traceback, answered ``internal_error``."""
        log.error("scheduler %s: request of robot %s #%s failed %s", self.config.scheduler_id,
                  pending.echo.get("robot_id") or str(pending.query.key_expr).rsplit("/", 1)[-1],
                  pending.echo.get("seq"), where, exc_info=error)
        self._answer(pending, wire.LocalizeReply(
            "internal_error", reason=f"scheduler {self.config.scheduler_id} failed {where}: "
                                     f"{type(error).__name__}: {error}", **pending.echo))

    # --- stats -----------------------------------------------------------------------------------

    def stats(self) -> dict:
        def pct(values):
            a = np.array(values) if values else np.zeros(1)
            return {f"p{p}": float(v) for p, v in zip((50, 95, 99), np.percentile(a, [50, 95, 99]))}

        with self.lock:
            workers = {w.worker_id: {"maps": sorted(w.maps), "in_flight": w.in_flight, "served": w.served,
                                     "failed": w.failed, **{k: w.stats.get(k) for k in
                                                           ("queue", "p50_ms", "p95_ms", "p99_ms", "rejected")}}
                       for w in self.workers.values()}
            counts, latencies, routing = dict(self.counts), list(self.latencies_ms), list(self.routing_us)
        return {"scheduler_id": self.config.scheduler_id, "counts": counts, "latency_ms": pct(latencies),
                "routing_us": pct(routing), "workers": workers, "time_ns": time.time_ns()}

    def _forget_idle_robots(self, idle_s: float = 60.0) -> None:
        """Drops the shares of robots silent for ``idle_s`` (a full bucket again, as for a new robot)."""
        now = time.monotonic()
        with self.lock:
            for robot_id in [r for r, s in self.robots.items() if s.in_flight == 0 and now - s.refilled > idle_s]:
                del self.robots[robot_id]

    def _publish_stats(self) -> None:
        while not self.closed.wait(1.0):
            self._forget_idle_robots()
            try:
                self._stats_pub.put(json.dumps(self.stats()).encode())
            except Exception:
                log.debug("stats publish failed", exc_info=True)

    def _counts_now(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counts)

    def close(self) -> None:
        self.closed.set()
        self._handoff.shutdown(wait=False, cancel_futures=True)
        if self.metrics is not None:
            self.metrics.close()
        if self.session is not None:
            try:
                self.session.close()
            except Exception as error:  # e.g. the router went first; nothing is left to lose
                log.warning("scheduler session did not close cleanly: %s", error)
            self.session = None


def _shard_reply(payload: bytes | None) -> wire.LocalizeReply:
    """A shard's reply as the merge may use it: read, and an ``ok`` one with its pose and score."""
    try:
        reply = wire.decode_reply(payload if payload is not None else b"")
    except wire.WireError as error:
        return wire.LocalizeReply("worker_failed", reason=f"unreadable shard reply: {error}")
    if reply.status == "ok" and (reply.pose is None or reply.score is None):
        return wire.LocalizeReply("worker_failed", reason=f"shard worker {reply.worker_id} answered ok without a "
                                  "pose or a score", worker_id=reply.worker_id)
    return reply


def _reply_to(payload: bytes, echo: dict) -> wire.LocalizeReply | None:
    """A worker's reply to the request of ``echo``, read; None when it cannot be read or answers
    another request (one that echoes nothing may only be a refusal: a worker's ``bad_request`` of
    a frame it could not read)."""
    try:
        reply = wire.decode_reply(payload)
    except wire.WireError:
        return None
    if not reply.robot_id:
        return reply if reply.status != "ok" else None
    if (reply.robot_id, reply.seq, reply.capture_time_ns) != (echo["robot_id"], echo["seq"], echo["capture_time_ns"]):
        return None
    return reply


def _same_place(a: wire.LocalizeReply, b: wire.LocalizeReply) -> bool:
    """Two shards' poses of one place (a shard's edge seen from both sides): 0.5 m and 5 degrees."""
    (xa, ya, ta), (xb, yb, tb) = a.pose, b.pose
    return math.hypot(xa - xb, ya - yb) < 0.5 and abs(wrap_angle(ta - tb)) < math.radians(5)


def merge_replies(payloads: list[bytes | None]) -> wire.LocalizeReply:
    """One reply from the shards' replies to one request: the best-scoring ``ok`` one, with every
    shard's hypotheses ranked together; a failure only if no shard answered ``ok``. A part that
    cannot be read, or an ``ok`` without a pose or a score (a broken worker), counts as that shard's
    ``worker_failed``."""
    if not payloads:
        return wire.LocalizeReply("internal_error", reason="no shard replies to merge")
    replies = [_shard_reply(payload) for payload in payloads]
    ok = [r for r in replies if r.status == "ok"]
    if not ok:
        return replies[0]
    best = max(ok, key=lambda r: r.score)
    hypotheses = sorted((h for r in ok for h in r.hypotheses), key=lambda h: -h["score"])
    distinct = [h for h in hypotheses if h is hypotheses[0] or
                abs(h["x"] - hypotheses[0]["x"]) + abs(h["y"] - hypotheses[0]["y"]) > 1e-9]
    ambiguity = best.ambiguity
    others = [r.score for r in ok if r is not best]
    if others and best.score:
        ambiguity = max(ambiguity or 0.0, max(others) / best.score)
    # Shards answer for disjoint places: at most one of their fixes is right. Their own p_right
    # did not know of the others' claims; combine them as exclusive ones.
    rivals = [r.p_right for r in ok if r is not best and r.p_right is not None and not _same_place(r, best)]
    p_right = best.p_right
    if p_right is not None and rivals:
        none_right = np.prod([1.0 - q for q in rivals])
        claims = p_right * none_right + sum(q * (1.0 - p_right) * none_right / (1.0 - q) for q in rivals if q < 1.0)
        p_right = p_right * none_right / (claims + (1.0 - p_right) * none_right) if claims > 0 else 0.0
    timings = {k: max(r.timings_ms.get(k, 0.0) for r in ok) for k in best.timings_ms}
    return replace(best, hypotheses=tuple(distinct[: max(len(best.hypotheses), 1)]), ambiguity=ambiguity,
                   p_right=p_right,
                   worker_id="+".join(r.worker_id or "?" for r in ok), timings_ms=timings)


def main(config: SchedulerConfig) -> int:
    """Runs the scheduler until SIGTERM or SIGINT."""
    scheduler = Scheduler(config).start()
    net.wait_for_stop_signal()
    scheduler.close()
    return 0
