"""The ``workers`` family of ``vgm fuzz`` (live): workers that answer the scheduler with hostile replies.

Two workers in the fuzzer's process join the fleet as a matcher worker does (a liveliness token,
and an ``info`` answer naming the map it holds), each claiming one half of a map of their own
(:data:`MAP_ID`, split at x = 0), so that every request (windows on the split, global searches)
is sent to both and the scheduler merges their replies (``merge_replies``). Each worker answers
its part with a reply mutated as for clients (``_fuzz_replies``: random bytes, cut, nested,
absurd numbers, a bad covariance, ``ok`` without a pose or a score, ...), not at all (a worker
that hangs: it lets the query go after the deadline), twice, or with the valid answer to another
request.

The rules: every request gets exactly one reply, in time, that the robots' client reads as an
answer to it (``fleet.client.read_reply``: never ``bad_reply``); ``ok`` only where a part was a
valid ``ok`` (not where every part was one the contract refuses), and then a pose and covariance
a robot can use; never ``internal_error`` (what a worker sends is input: the scheduler must
refuse it as that shard's ``worker_failed``).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import Counter

import numpy as np

from fleet import net, wire
from fleet.client import read_reply
from fleet.mapdb import MapDatabase
from fleet.query import SearchWindow

from ._fuzz_json import pick
from ._fuzz_measure import count_bounded, note_problems, reason_class
from ._fuzz_mutations import ROBOTS, valid_request
from ._fuzz_replies import REPLY_MUTATIONS, mutate_reply, unsafe, valid_reply

MAP_ID = "fuzz-sharded"
# Each worker's half of the map: boxes (x0, y0, x1, y1) in metres, meeting at x = 0.
SHARDS = {"hostile-w0": (-1e4, -1e4, 0.0, 1e4), "hostile-w1": (0.0, -1e4, 1e4, 1e4)}
PART_MUTATIONS = REPLY_MUTATIONS + ("silent", "twice", "other_request")
# A request's deadline: a silent worker costs its part this much before the scheduler gives up.
DEADLINE_S = 1.0
HANG_S = 2 * DEADLINE_S  # how long a silent worker holds its query before it lets it go
JOIN_TIMEOUT_S = 20.0


class HostileWorkers:
    """The two workers of :data:`SHARDS` on ``session``; :attr:`plans` says how each answers each
    request (``(robot_id, seq)`` -> worker id -> ``(bytes or None, mutation, contract refuses)``)."""

    def __init__(self, session, fleet: str):
        self.session, self.fleet = session, fleet
        self.plans: dict[tuple[str, int], dict[str, tuple]] = {}
        self.asked = Counter()  # worker id -> parts it was asked for
        self.errors: list[str] = []  # this fuzzer's own failures, counted apart
        self.entities = []
        for worker_id, box in SHARDS.items():
            info = json.dumps({"worker_id": worker_id, "maps": [MAP_ID], "shards": {MAP_ID: list(box)},
                               "device": "hostile"}).encode()
            self.entities.append(session.declare_queryable(net.worker_key(fleet, worker_id, "info"),
                                                           self._answer_with(info)))
            self.entities.append(session.declare_queryable(net.worker_key(fleet, worker_id, "match"),
                                                           self._matcher(worker_id)))
            self.entities.append(session.liveliness().declare_token(net.alive_key(fleet, worker_id)))

    @staticmethod
    def _answer_with(data: bytes):
        def on_query(query) -> None:
            with query:
                query.reply(query.key_expr, data)
        return on_query

    def _matcher(self, worker_id: str):
        def on_query(query) -> None:
            try:
                header = wire.peek_request(query.payload.to_bytes())
                data, kind, _ = self.plans[(header["robot_id"], header["seq"])][worker_id]
            except Exception as error:  # a bug of this fuzzer, not of the scheduler: counted apart
                self.errors.append(f"{worker_id}: {type(error).__name__}: {error}")
                data, kind = None, "silent"
            self.asked[worker_id] += 1
            if kind == "silent":  # holds the query past its deadline, as a worker that hangs would
                timer = threading.Timer(HANG_S, query.drop)
                timer.daemon = True
                timer.start()
                return
            with query:
                for _ in range(2 if kind == "twice" else 1):
                    query.reply(query.key_expr, data)
        return on_query

    def close(self) -> None:
        for entity in self.entities:
            entity.undeclare()


def _request(db: MapDatabase, rng: np.random.Generator, seq: int) -> wire.LocalizeRequest:
    """A request for :data:`MAP_ID` that both shards must answer: a window on their border, or none."""
    request = valid_request(db, rng, seq)
    window = None if rng.random() < 0.3 else SearchWindow(0.0, float(rng.uniform(-5, 5)), 0.0, 0.5, 0.3)
    return dataclasses.replace(request, map_id=MAP_ID, window=window,
                               deadline_ns=time.time_ns() + int(DEADLINE_S * 1e9))


def _part(kind: str, request: wire.LocalizeRequest, rng: np.random.Generator) -> tuple:
    """One worker's answer to ``request``: ``(bytes or None, kind, whether the contract refuses it)``."""
    if kind == "silent":
        return None, kind, True
    if kind == "other_request":
        other = dataclasses.replace(request, seq=request.seq + 10**9)
        return wire.encode_reply(valid_reply(other, rng)), kind, True
    data, _, refused = mutate_reply("valid" if kind == "twice" else kind, valid_reply(request, rng), rng)
    return data, kind, refused


def _wait_until_joined(session, fleet: str, db: MapDatabase, workers: HostileWorkers) -> None:
    """Until the scheduler sends :data:`MAP_ID`'s requests to both workers (it asks each new worker
    for its info first): probes with valid parts until both are asked."""
    rng, ends, probe = np.random.default_rng(1), time.monotonic() + JOIN_TIMEOUT_S, 0
    while time.monotonic() < ends:
        probe += 1
        request = dataclasses.replace(_request(db, rng, 10**12 + probe), window=None)
        workers.plans[(request.robot_id, request.seq)] = {w: _part("valid", request, rng) for w in SHARDS}
        before = dict(workers.asked)
        list(session.get(net.localize_key(fleet, "fuzz-probe"), payload=wire.encode_request(request),
                         timeout=DEADLINE_S + 2.0))
        if all(workers.asked[w] > before.get(w, 0) for w in SHARDS):
            return
        time.sleep(0.2)
    raise TimeoutError(f"the scheduler did not take the hostile workers within {JOIN_TIMEOUT_S:g} s")


def run_worker_fuzz(session, fleet: str, db: MapDatabase, *, count: int, seed: int = 0, in_flight: int = 16,
                    stop=None) -> dict:
    """Sends ``count`` requests for the hostile workers' map, each part answered as drawn from
    :data:`PART_MUTATIONS`; the report (as the request run's, with ``per_part_mutation``)."""
    import zenoh

    workers = HostileWorkers(session, fleet)
    rng = np.random.default_rng([seed, 0x3042])
    slots, lock = threading.Semaphore(in_flight), threading.Lock()
    statuses, rules, reasons = Counter(), Counter(), Counter()
    problems, examples, slowest = [], {}, [0.0, ""]
    started = time.perf_counter()
    try:
        _wait_until_joined(session, fleet, db, workers)
        for i in range(count):
            if stop is not None and stop.is_set():
                count = i
                break
            request = _request(db, rng, i)
            plan = {w: _part(pick(rng, PART_MUTATIONS), request, rng) for w in SHARDS}
            workers.plans[(request.robot_id, request.seq)] = plan
            what = " + ".join(kind for _, kind, _ in plan.values())
            all_refused = all(refused is True for _, _, refused in plan.values())
            got: list = []

            def on_reply(reply, got=got):
                if reply.ok is not None:
                    got.append(reply.ok.payload.to_bytes())

            def on_done(got=got, request=request, what=what, all_refused=all_refused, asked=time.perf_counter()):
                latency_ms = (time.perf_counter() - asked) * 1e3
                answer = read_reply(got[0], request) if got else None
                status = "lost" if answer is None else answer.status
                broken = []
                if answer is None:
                    broken.append(("lost", "no reply"))
                elif len(got) > 1:
                    broken.append(("answered_twice", f"{len(got)} replies"))
                if status == "bad_reply":
                    broken.append(("clients_refuse", f"a reply its clients refuse: {answer.reason[:120]}"))
                if status == "internal_error":
                    broken.append(("internal_error", f"internal_error: {answer.reason[:160]}"))
                if status == "ok" and all_refused:
                    broken.append(("ok_from_bad_parts", "ok, though every part was one the contract refuses"))
                harm = unsafe(answer) if status == "ok" else None
                if harm:
                    broken.append(("unsafe", f"ok with {harm}"))
                with lock:
                    statuses[status] += 1
                    if answer is not None and status != "ok":
                        count_bounded(reasons, f"{status}: {reason_class(answer.reason)}")
                    if latency_ms > slowest[0]:
                        slowest[:] = [latency_ms, what]
                    note_problems(broken, f"[{what}]", problems, rules, examples)
                slots.release()

            slots.acquire()
            session.get(net.localize_key(fleet, f"fuzz{i % ROBOTS}"), payload=wire.encode_request(request),
                        handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                        timeout=DEADLINE_S + 5.0)
        for _ in range(in_flight):
            slots.acquire()
    finally:
        workers.close()
    elapsed = time.perf_counter() - started
    return {"messages": count, "seconds": elapsed, "replies_per_status": dict(statuses),
            "lost": statuses.get("lost", 0), "parts_asked": dict(workers.asked),
            "refused_by_reason": dict(reasons.most_common()), "slowest_ms": round(slowest[0], 3),
            "slowest": slowest[1], "problems_per_rule": dict(rules),
            "examples_per_rule": {r: e[:8] for r, e in examples.items()},
            "fuzzer_errors": workers.errors[:5], "problems": len(problems) + len(workers.errors),
            "first_problems": problems[:20]}
