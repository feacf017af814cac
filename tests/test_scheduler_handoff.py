"""The scheduler's hand-off: every request gets exactly one reply, sharded maps included (issue 25).

A scheduler runs in this process against fake shard workers (Zenoh queryables on 127.0.0.1 that
answer as a broken or hostile worker would), and a real client asks it. A shard's bad part, an
``ok`` part without a score, a merge that fails and a reply that cannot be encoded each still give
the robot its one reply, release its place in flight (after 32 lost replies a robot was
``rate_limited`` until the scheduler restarted) and are counted once.
"""

import json
import logging
import threading
import time

import numpy as np
import pytest

from fleet import net, wire
from fleet.client import LocalizationClient
from fleet.query import EdgeQuery
from scheduler import Scheduler, SchedulerConfig, merge_replies
from zenoh_procs import free_port

MAP_ID = "sharded"
SHARDS = {"left": [0.0, 0.0, 5.0, 10.0], "right": [5.0, 0.0, 10.0, 10.0]}


def _request(seq: int, *, deadline_s: float = 1.0) -> wire.LocalizeRequest:
    rng = np.random.default_rng(seq)
    return wire.LocalizeRequest(
        robot_id="r1", map_id=MAP_ID, seq=seq, capture_time_ns=time.time_ns(),
        query=EdgeQuery(rng.integers(0, 20, 100).astype(np.int16), rng.integers(-50, 50, 100).astype(np.int16), 0.05),
        deadline_ns=time.time_ns() + int(deadline_s * 1e9))


def _ok(request_header: dict, worker_id: str, **fields) -> bytes:
    echo = {k: request_header[k] for k in ("robot_id", "map_id", "seq", "capture_time_ns")}
    reply = dict(status="ok", pose=(2.0 if worker_id == "left" else 7.0, 5.0, 0.1), score=0.6,
                 covariance=np.eye(3) * 0.01, p_right=0.7, worker_id=worker_id, **echo)
    reply.update(fields)
    return wire.encode_reply(wire.LocalizeReply(**reply))


class FakeShards:
    """Two shard workers in one session; ``answer[worker_id](request header) -> bytes`` says how each answers."""

    def __init__(self, endpoint: str, fleet: str, answer):
        self.session = net.open_session(connect=(endpoint,))
        self.answer, self.served = answer, {w: 0 for w in SHARDS}
        self.entities = []
        for worker_id, box in SHARDS.items():
            info = json.dumps({"maps": [MAP_ID], "shards": {MAP_ID: box}}).encode()
            self.entities += [
                self.session.declare_queryable(net.worker_key(fleet, worker_id, "info"),
                                               lambda q, info=info: self._reply(q, info)),
                self.session.declare_queryable(net.worker_key(fleet, worker_id, "match"),
                                               lambda q, w=worker_id: self._match(q, w)),
                self.session.liveliness().declare_token(net.alive_key(fleet, worker_id))]

    @staticmethod
    def _reply(query, payload: bytes) -> None:
        with query:
            query.reply(query.key_expr, payload)

    def _match(self, query, worker_id: str) -> None:
        self.served[worker_id] += 1
        self._reply(query, self.answer[worker_id](wire.peek_request(query.payload.to_bytes())))

    def close(self) -> None:
        for entity in self.entities:
            entity.undeclare()
        self.session.close()


@pytest.fixture
def sharded_service():
    """``start(answer, **scheduler options)`` -> (scheduler, client): a scheduler, two fake shards, one client."""
    opened = []

    def start(answer, **options):
        endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", f"handoff{free_port()}"
        scheduler = Scheduler(SchedulerConfig(fleet=fleet, listen=(endpoint,), **options)).start()
        opened.append(scheduler)
        shards = FakeShards(endpoint, fleet, answer)
        opened.append(shards)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            with scheduler.lock:
                if all(w in scheduler.workers and scheduler.workers[w].maps for w in SHARDS):
                    break
            time.sleep(0.05)
        else:
            pytest.fail("the scheduler never saw both shards")
        client = LocalizationClient("r1", fleet=fleet, connect=(endpoint,))
        opened.append(client)
        time.sleep(0.3)
        return scheduler, client

    yield start
    for thing in reversed(opened):
        thing.close()


def _answered_once_each(scheduler: Scheduler, sent: int) -> None:
    """Every request counted once under a status; none left in flight."""
    stats = scheduler.stats()
    counts = stats["counts"]
    statuses = sum(v for k, v in counts.items() if k not in ("requests", "retries", "overloaded_early"))
    assert counts["requests"] == sent and statuses == sent, counts
    with scheduler.lock:
        assert all(share.in_flight == 0 for share in scheduler.robots.values())


def test_a_shards_bad_part_and_an_ok_part_without_a_score_still_give_each_request_its_reply(sharded_service):
    """Left answers garbage, ``ok`` with a null score (it broke ``max`` in the merge: the reply was
    lost, the robot's place in flight never freed) or another request's answer (the merge took it
    for the best, and the robot's client read it as ``bad_reply``); right answers ``ok``. More requests than
    ``robot_in_flight``: each is answered with right's fix, none ``no_reply`` or ``rate_limited``."""
    broken = [lambda h: b"", lambda h: b"\x00" * 40, lambda h: _ok(h, "left", score=None),
              lambda h: _ok({**h, "seq": h["seq"] + 1000}, "left", score=0.99)]  # another request's answer
    answers = {"left": lambda h: broken[h["seq"] % len(broken)](h), "right": lambda h: _ok(h, "right")}
    scheduler, client = sharded_service(answers, robot_in_flight=8, robot_burst=40, robot_rate_hz=100.0)
    replies = [client.localize(_request(seq), timeout_s=1.0) for seq in range(12)]
    assert [r.status for r in replies] == ["ok"] * 12, [(r.status, r.reason) for r in replies]
    assert all(r.pose[0] == pytest.approx(7.0) and r.seq == seq for seq, r in enumerate(replies))
    _answered_once_each(scheduler, 12)


def test_a_merge_that_fails_is_answered_internal_error_and_frees_the_robots_place(sharded_service, monkeypatch,
                                                                                 caplog):
    """A bug in merging (here: the merge raises) must not lose the reply on the hand-off pool."""
    import scheduler._scheduler as scheduler_module

    def broken_merge(payloads):
        raise RuntimeError("a bug in the merge")

    monkeypatch.setattr(scheduler_module, "merge_replies", broken_merge)
    answers = {w: (lambda h, w=w: _ok(h, w)) for w in SHARDS}
    scheduler, client = sharded_service(answers, robot_in_flight=4)
    with caplog.at_level(logging.WARNING, logger="scheduler._scheduler"):
        replies = [client.localize(_request(seq), timeout_s=1.0) for seq in range(6)]
    assert [r.status for r in replies] == ["internal_error"] * 6, [(r.status, r.reason) for r in replies]
    assert all(r.seq == seq and "merge" in r.reason for seq, r in enumerate(replies))
    assert any("a bug in the merge" in record.getMessage() or record.exc_info for record in caplog.records)
    _answered_once_each(scheduler, 6)


def test_a_reply_that_cannot_be_encoded_is_answered_internal_error_at_warning(sharded_service, monkeypatch, caplog):
    """A merged reply that fails to encode was logged at DEBUG and became a silent ``no_reply``."""
    import scheduler._scheduler as scheduler_module

    real_merge = scheduler_module.merge_replies

    def unencodable(payloads):
        merged = real_merge(payloads)
        return merged.__class__(**{**merged.__dict__, "score": float("nan")})

    monkeypatch.setattr(scheduler_module, "merge_replies", unencodable)
    answers = {w: (lambda h, w=w: _ok(h, w)) for w in SHARDS}
    scheduler, client = sharded_service(answers)
    with caplog.at_level(logging.WARNING, logger="scheduler._scheduler"):
        reply = client.localize(_request(0), timeout_s=1.0)
    assert reply.status == "internal_error" and "encode" in reply.reason and reply.seq == 0, reply
    assert any(record.levelno >= logging.WARNING and "encode" in record.getMessage() for record in caplog.records)
    _answered_once_each(scheduler, 1)


def test_merge_replies_takes_the_best_readable_ok_part():
    """Unit level: unreadable parts, an ``ok`` without a pose or a score, and no ``ok`` at all."""
    header = {"robot_id": "r1", "map_id": MAP_ID, "seq": 3, "capture_time_ns": 5}
    left, right = _ok(header, "left", score=0.4), _ok(header, "right", score=0.6)
    no_score, no_pose = _ok(header, "left", score=None), _ok(header, "left", pose=None)
    assert merge_replies([left, right]).pose[0] == pytest.approx(7.0)
    for broken in (b"", b"junk", no_score, no_pose):
        merged = merge_replies([broken, right])
        assert merged.status == "ok" and merged.pose[0] == pytest.approx(7.0) and merged.worker_id == "right"
    failed = merge_replies([no_score, b"junk"])
    assert failed.status == "worker_failed" and failed.reason, failed
    assert merge_replies([]).status == "internal_error"


def test_counters_stay_exact_under_concurrent_requests(sharded_service):
    """Many requests at once from threads: every one counted once (the counters are written from
    Zenoh's and the hand-off pool's threads, under the lock)."""
    answers = {w: (lambda h, w=w: _ok(h, w)) for w in SHARDS}
    scheduler, client = sharded_service(answers, robot_in_flight=64, robot_burst=200, robot_rate_hz=1000.0)
    done = []

    def ask(first):
        for seq in range(first, first + 10):
            done.append(client.localize(_request(seq, deadline_s=3.0), timeout_s=3.0).status)

    threads = [threading.Thread(target=ask, args=(10 * i,)) for i in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert len(done) == 60 and set(done) == {"ok"}, done
    _answered_once_each(scheduler, 60)
