"""Hostile input and overload against real processes (issue 16).

Each input that once escaped the decoders is sent to a live worker inside a batch of valid
requests, and to a live scheduler: the hostile one is answered ``bad_request``, its batch-mates
``ok``. Hostile replies reach a client, which reports ``bad_reply`` and goes on. A worker that
cannot keep up answers ``overloaded`` at once instead of timing out as ``worker_failed``.
"""

import json
import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from fleet import net, wire
from fleet.client import LocalizationClient
from fleet.query import EdgeQuery, SearchWindow
from zenoh_procs import free_port, spawn, stop, wait_for_workers


@pytest.fixture(scope="module")
def small_map(small_floor):
    return small_floor


def _request(db, seq, *, robot="r1", window=True, deadline_s=5.0, edges=200):
    rng = np.random.default_rng(seq)
    h, w = db.cylinder.height, db.cylinder.width
    x, y = db.positions[seq % db.template_count]
    return wire.LocalizeRequest(
        robot_id=robot, map_id=db.map_id, seq=seq, capture_time_ns=time.time_ns(),
        query=EdgeQuery(rng.integers(0, h, edges).astype(np.int16),
                        rng.integers(-w // 8, w // 8, edges).astype(np.int16), 0.05),
        window=SearchWindow(float(x), float(y), 0.0, 0.5, 0.3) if window else None,
        deadline_ns=time.time_ns() + int(deadline_s * 1e9))


def _with_header(frame: bytes, text: bytes) -> bytes:
    """``frame`` with its JSON header replaced by ``text`` (written raw: json.dumps cannot write all of these)."""
    magic, version, kind, length = wire.PREFIX.unpack_from(frame)
    return wire.PREFIX.pack(magic, version, kind, len(text)) + text + frame[wire.PREFIX.size + length:]


def _edited(frame: bytes, edit) -> bytes:
    length = wire.PREFIX.unpack_from(frame)[3]
    header = json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + length])
    edit(header)
    return _with_header(frame, json.dumps(header, separators=(",", ":")).encode())


def hostile_requests(db, seq: int) -> dict[str, bytes]:
    """The inputs of the issue, each made from a valid request: all once escaped the decoder."""
    frame = wire.encode_request(_request(db, seq, robot="attacker"))
    length = wire.PREFIX.unpack_from(frame)[3]
    header = frame[wire.PREFIX.size: wire.PREFIX.size + length]
    depth = 28_000  # about 56 KB of brackets behind a valid prefix, under MAX_HEADER_BYTES
    nested = header[:-1] + b',"extra":' + b"[" * depth + b"]" * depth + b"}"
    assert len(nested) < wire.MAX_HEADER_BYTES
    return {
        "deep_nesting": _with_header(frame, nested),
        "huge_window_yaw": _edited(frame, lambda h: h["window"].update(yaw=1e306)),
        "huge_yaw_offset": _edited(frame, lambda h: h.update(yaw_offset_rad=-1e306)),
        "huge_deadline": _edited(frame, lambda h: h.update(deadline_ns=10**30)),
    }


def test_the_inputs_that_escaped_the_decoders_are_wire_errors(small_map):
    for name, frame in hostile_requests(small_map, 1).items():
        for decode in (wire.decode_request, wire.peek_request):
            with pytest.raises(wire.WireError):
                decode(frame)
    reply = wire.encode_reply(wire.LocalizeReply("ok", "r1", "m", 1, pose=(1.0, 2.0, 0.1), score=0.5,
                                                 covariance=np.eye(3) * 0.01))
    for covariance in (b'["a","b","c","d","e","f","g","h","i"]', b'["inf",0,0,0,1,0,0,0,1]',
                       b"[NaN,0,0,0,1,0,0,0,1]", b"[null,0,0,0,1,0,0,0,1]", b"[1e400,0,0,0,1,0,0,0,1]",
                       b"[1,0.5,0,0,1,0,0,0,1]", b"[1,0,0,0,-1,0,0,0,1]"):
        length = wire.PREFIX.unpack_from(reply)[3]
        header = reply[wire.PREFIX.size: wire.PREFIX.size + length]
        start = header.index(b'"covariance":') + len(b'"covariance":')
        end = header.index(b"]", start) + 1
        with pytest.raises(wire.WireError, match="covariance|finite|overflows|not JSON"):
            wire.decode_reply(_with_header(reply, header[:start] + covariance + header[end:]))


@pytest.fixture(scope="module")
def worker_service(small_map):
    """A scheduler and one worker whose batches gather everything that arrives within 300 ms."""
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "hostile"
    procs = [spawn(["scheduler", "--listen", endpoint, "--fleet", fleet]),
             spawn(["worker", "--id", "w0", "--map", str(small_map.path), "--connect", endpoint, "--fleet", fleet,
                    "--batch-window-ms", "300"])]
    try:
        wait_for_workers(endpoint, fleet, 1)
        yield endpoint, fleet, procs
    finally:
        stop(procs)


def _get_all(session, key: str, payloads: list[bytes], timeout_s: float = 10.0) -> list[str]:
    """Sends every payload at once to ``key``; the status of each reply (``lost`` when none)."""
    def ask(payload):
        replies = list(session.get(key, payload=payload, timeout=timeout_s))
        return wire.peek_reply_status(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else "lost"

    with ThreadPoolExecutor(len(payloads)) as pool:
        return list(pool.map(ask, payloads))


def test_a_worker_answers_the_bad_request_alone_and_its_batch_mates_ok(small_map, worker_service):
    endpoint, fleet, procs = worker_service
    session = net.open_session(connect=(endpoint,))
    key = net.worker_key(fleet, "w0", "match")
    try:
        # A fresh session learns the worker's queryable a moment after it opens: until a valid
        # request is answered, a get may find no one to ask (seen once in CI as the first one lost).
        deadline = time.monotonic() + 10.0
        while _get_all(session, key, [wire.encode_request(_request(small_map, 99))], timeout_s=2.0) != ["ok"]:
            assert time.monotonic() < deadline, "the worker never answered a valid request"
            time.sleep(0.2)
        for round_, (name, hostile) in enumerate(hostile_requests(small_map, 100).items()):
            valid = [wire.encode_request(_request(small_map, 16 * round_ + i)) for i in range(15)]
            statuses = _get_all(session, key, [hostile] + valid)
            assert statuses == ["bad_request"] + ["ok"] * 15, (name, statuses)
    finally:
        session.close()
    assert all(p.poll() is None for p in procs)


def test_a_scheduler_answers_every_hostile_request(small_map, worker_service):
    endpoint, fleet, procs = worker_service
    with LocalizationClient("attacker", fleet=fleet, connect=(endpoint,)) as client:
        for name, hostile in hostile_requests(small_map, 200).items():
            reply = client.localize(hostile, timeout_s=3.0)
            assert reply.status == "bad_request" and reply.reason, (name, reply)
        assert client.localize(_request(small_map, 201), timeout_s=3.0).status == "ok"
    assert all(p.poll() is None for p in procs)


def test_a_client_survives_hostile_replies_and_says_bad_reply(small_map):
    """A queryable that answers like a broken or hostile scheduler: every answer is either a reply
    or ``bad_reply`` with the reason, and the client goes on to the next request."""
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "liar"
    good = wire.encode_reply(wire.LocalizeReply("ok", "r1", small_map.map_id, 0, pose=(1.0, 2.0, 0.1), score=0.5,
                                                covariance=np.eye(3) * 0.01, p_right=0.9))
    lies = [b"", b"\x00" * 40, good[:30], _edited(good, lambda h: h.update(covariance=["x"] * 9)),
            _edited(good, lambda h: h.update(covariance=[None] * 9)),
            _with_header(good, good[wire.PREFIX.size: wire.PREFIX.size + wire.PREFIX.unpack_from(good)[3]]
                         .replace(b'"covariance":[', b'"covariance":[Infinity,')),
            _edited(good, lambda h: h.update(seq=10**30)), _edited(good, lambda h: h.update(status="ok!")),
            _edited(good, lambda h: h["pose"].update(yaw=1e306)),
            _edited(good, lambda h: h.update(seq=99))]  # a well-formed answer to another request
    served = []

    def on_query(query):
        served.append(1)
        with query:
            query.reply(query.key_expr, lies[len(served) - 1] if len(served) <= len(lies) else good)

    server = net.open_session(listen=(endpoint,))
    queryable = server.declare_queryable(net.localize_key(fleet, "*"), on_query)
    try:
        with LocalizationClient("r1", fleet=fleet, connect=(endpoint,)) as client:
            time.sleep(0.3)
            replies = [client.localize(_request(small_map, 0), timeout_s=2.0) for _ in range(len(lies) + 1)]
    finally:
        queryable.undeclare()
        server.close()
    assert [r.status for r in replies] == ["bad_reply"] * len(lies) + ["ok"], [(r.status, r.reason) for r in replies]
    assert all(r.reason for r in replies[:-1]) and "answers r1 #99" in replies[-2].reason


def test_a_worker_that_cannot_keep_up_says_overloaded_at_once(small_map):
    """One worker, more global searches at once than it can match before their deadline: each is
    answered ``ok`` within its deadline or ``overloaded`` at once; none ``worker_failed``."""
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "busy"
    procs = [spawn(["scheduler", "--listen", endpoint, "--fleet", fleet]),
             spawn(["worker", "--id", "w0", "--map", str(small_map.path), "--connect", endpoint, "--fleet", fleet])]
    try:
        wait_for_workers(endpoint, fleet, 1)
        with LocalizationClient("r5", fleet=fleet, connect=(endpoint,)) as client:
            # The burst's deadline from this machine's speed now: a lone global search first. On a busy
            # machine a search takes longer and the worker's estimates say so: with a fixed deadline
            # it rightly refused all 24. Six searches' time: some fit, most cannot.
            lone = client.localize(_request(small_map, 99, robot="lone", window=False, deadline_s=30.0),
                                   timeout_s=30.0)
            assert lone.status == "ok", (lone.status, lone.reason)
            deadline_s = max(1.5, 6 * lone.timings_ms["match"] / 1e3)

            def ask(i):
                started = time.perf_counter()
                reply = client.localize(_request(small_map, i, robot=f"g{i}", window=False, deadline_s=deadline_s))
                return reply.status, time.perf_counter() - started

            with ThreadPoolExecutor(24) as pool:
                results = list(pool.map(ask, range(24)))
    finally:
        stop(procs)
    statuses = [s for s, _ in results]
    assert set(statuses) <= {"ok", "overloaded"}, statuses
    assert "ok" in statuses and "overloaded" in statuses, statuses
    assert max(t for s, t in results if s == "ok") < deadline_s
    # Refused on arrival: far sooner than the deadline (the loadtest in docs/benchmarks.md measures it).
    assert max(t for s, t in results if s == "overloaded") < deadline_s / 3


def test_an_estimate_too_high_is_timed_again_by_one_probe_not_refused_for_ever(small_map):
    """A worker whose global estimate came out too high refuses every global search, and a refused
    search is never timed: the estimate would stay for good. With nothing queued and its kind
    untimed for ``PROBE_AFTER_S``, one request whose estimate's mean alone fits its wait goes through and
    is timed; the next waits for the next probe; one whose mean cannot fit never goes."""
    from matcher_worker import _worker
    from matcher_worker._worker import Worker, WorkerConfig
    from sim_fleet._accelerated import _LocalQuery

    worker = Worker(WorkerConfig(worker_id="w", maps=[small_map.path], verify=False))
    times = worker.service_times
    times.mean["global"], times.deviation["global"] = 1e-3, 0.05  # planned 0.101 s per edge; the mean 1 ms

    def admitted(deadline_s: float) -> bool:
        query = _LocalQuery(wire.encode_request(_request(small_map, 1, window=False, deadline_s=deadline_s)))
        return worker._admit(query, time.perf_counter(), 0) is not None  # 200 edges: planned 20 s, mean 0.2 s

    assert not admitted(5.0) and worker.counts["probes"] == 0  # timed just now: no probe yet
    times.observed_at["global"] -= _worker.PROBE_AFTER_S
    assert not admitted(0.15)  # even the mean (0.2 s) does not fit the requester's 0.15 s: no probe
    assert admitted(5.0) and worker.counts["probes"] == 1
    assert not admitted(5.0) and worker.counts["probes"] == 1  # one per PROBE_AFTER_S
    times.observe("global", seconds=0.2, edges=200)  # what the probe measured: the estimate comes down
    assert times.seconds("global", 200) < 0.75 * 20.2


def test_a_request_the_matcher_fails_on_takes_no_batch_mate_with_it(small_map, monkeypatch):
    """Should matching a batch still fail (a bug no check caught), its requests are matched one
    by one: only the one that fails is answered ``internal_error``."""
    from matcher_worker._worker import Worker, WorkerConfig
    from sim_fleet._accelerated import _LocalQuery

    worker = Worker(WorkerConfig(worker_id="w", maps=[small_map.path], verify=False))
    matcher = worker.matchers[small_map.map_id]
    real_match = matcher.match

    def fragile_match(queries, windows, **options):
        if any(q.size == 77 for q in queries):
            raise FloatingPointError("a fault only this request sets off")
        return real_match(queries, windows, **options)

    monkeypatch.setattr(matcher, "match", fragile_match)
    queries = [_LocalQuery(wire.encode_request(_request(small_map, i, edges=77 if i == 3 else 150)))
               for i in range(8)]
    worker.answer_now([(q, time.perf_counter()) for q in queries])
    statuses = [q.answer.status for q in queries]
    assert statuses == ["ok"] * 3 + ["internal_error"] + ["ok"] * 4, statuses
    assert "FloatingPointError" in queries[3].answer.reason and worker.counts["internal_error"] == 1


def test_an_agent_fed_hostile_replies_counts_them_and_keeps_going(small_map):
    """Tracking and searching robots whose every answer is unreadable, or readable but absurd (a
    pose 100 km away, certain; places off the map): each reply is counted, none is believed, and
    the robots go on asking once a second."""
    from fleet.client import read_reply
    from fleet.config import load_config
    from robot_agent._agent import RobotAgent
    from sim_fleet._camera import map_camera

    config = load_config("test-small")
    camera, sim = map_camera(small_map, device="cpu")
    here = (*map(float, small_map.positions[len(small_map.positions) // 2]), 0.3)
    frame = sim.render(np.array([here]), seed=1)[0]
    absurd = wire.LocalizeReply("ok", pose=(9e4, -9e4, 99.0), score=1.0, covariance=np.eye(3) * 1e-9, p_right=1.0,
                                hypotheses=tuple({"x": 9e4 + i, "y": 9e4, "yaw": 0.0, "score": 1.0, "p_right": 1.0}
                                                 for i in range(wire.MAX_TOP_K)))
    lies = [b"", b"VGMW" + bytes(60), _edited(wire.encode_reply(absurd), lambda h: h.update(covariance=["?"] * 9))]

    for initial_pose in (here, None):
        sent = []

        def send(request, on_reply):
            sent.append(request.seq)
            if len(sent) % 4 == 0:  # well-formed, echoing the request, and absurd
                on_reply(wire.LocalizeReply(**{**vars(absurd), "robot_id": request.robot_id, "seq": request.seq,
                                               "map_id": request.map_id, "capture_time_ns": request.capture_time_ns}))
            else:
                on_reply(read_reply(lies[len(sent) % 4 - 1], request))

        agent = RobotAgent(config, small_map, camera, send, robot_id="r", initial_pose=initial_pose)
        command = np.zeros(3)
        for k in range(1, 301 if initial_pose is None else 121):  # 12 s tracking, 30 s searching
            t = k * 0.1
            agent.on_odometry(t, command)  # the base does what it is told: a searching robot turns
            if k % 10 == 0:
                agent.on_frame(t, frame)
            command = agent.control(t)
        replies = agent.stats.replies
        # A tracking robot asks every frame; a searching one asks with its first frame and with each
        # whole view of its turn, waiting longer after each answer without a new place (the absurd
        # ones), as designed.
        assert sum(replies.values()) == len(sent) >= (12 if initial_pose else 3)
        if initial_pose is None:
            assert agent.stats.global_requests == len(sent)  # never a place to test
        assert replies["bad_reply"] == len(sent) - replies.get("ok", 0) >= len(sent) // 2
        assert agent.stats.fixes_accepted == 0 and not agent.stats.commits
        if initial_pose is not None:
            assert np.allclose(agent.ekf.pose[:2], here[:2], atol=0.5) and np.isfinite(agent.ekf.pose_covariance).all()
        else:
            assert agent.searching and not agent.places.places


def test_an_attacker_among_twenty_robots_costs_the_others_nothing(small_map):
    """1 robot in 20 sends only hostile messages at 50 Hz while the others localize at 1 Hz: the
    others' answers are ``ok`` (as many as without the attacker), every hostile message is answered (beyond the robot's share
    ``rate_limited``, malformed or not), and the others' p99 latency
    stays within twice that of the same run without the attacker (the figures of both runs on
    the CPU and the GPU machine are in docs/reliability.md)."""
    from sim_fleet import Service, prerender, run_load, summarize_load

    frames = prerender(small_map, 16)
    with Service([small_map.path], workers=1, fleet="attack") as service:
        load = dict(robots=20, rate_hz=1.0, seconds=8.0, deadline_s=2.0, window=(max(0.5, small_map.grid_m), 0.3))
        runs = {}
        for name, hostile in (("calm", 0), ("attacked", 1)):
            outcomes, sent_for = run_load(service.session, "attack", small_map.map_id, frames, hostile=hostile, **load)
            runs[name] = summarize_load(outcomes, sent_for, robots=20, rate_hz=1.0)
        alive = all(p.poll() is None for p in service.procs)
    calm, attacked = runs["calm"], runs["attacked"]
    # All ok, but for at most one in a hundred refused at once on this shared 2-core machine (the
    # worker's first estimates are cautious), with or without the attacker.
    for run in (calm, attacked):
        assert set(run["status_counts"]) <= {"ok", "overloaded"}, run["status_counts"]
        assert run["status_counts"].get("ok", 0) >= 0.99 * run["sent"] and run["sent"] >= 140, run["status_counts"]
    assert alive
    attack = attacked["hostile"]
    assert attack["sent"] >= 300 and attack["lost"] == 0, attack
    # Held to one robot's share (the scheduler's bucket: a burst of 40, then 20/s), garbage or not.
    statuses = attack["status_counts"]
    assert statuses.get("rate_limited", 0) > 0 and attack["sent"] - statuses["rate_limited"] <= 40 + 20 * 8 + 10
    assert statuses.get("bad_request", 0) > statuses.get("ok", 0), statuses
    # Twice the calm p99, with 20 ms of slack for this shared 2-core machine's scheduling noise.
    assert attacked["latency_ms"]["p99"] <= 2 * max(calm["latency_ms"]["p99"], 20.0), (calm["latency_ms"],
                                                                                       attacked["latency_ms"])


def test_a_window_narrower_than_a_column_scores_the_nearest_column(small_map):
    """``m_theta`` 0 (or 5e-324, as the fuzzer sends) once gave no column at all, and the matcher
    answered the empty search's sentinel as a score of about -2e-6, a reply its own clients refuse."""
    from matcher_worker._worker import Worker, WorkerConfig
    from sim_fleet._accelerated import _LocalQuery

    width = small_map.cylinder.width
    for yaw in np.linspace(-math.pi, math.pi, 97):
        for m_theta in (0.0, 5e-324, 1e-300):
            first, count = SearchWindow(0.0, 0.0, float(yaw), 0.5, m_theta).shift_range(width)
            assert count == 1 and 0 <= first < width
    worker = Worker(WorkerConfig(worker_id="w", maps=[small_map.path], verify=False))
    queries = []
    for i, yaw in enumerate((0.0, 0.013, 1.7, -2.9)):
        request = _request(small_map, i)
        window = SearchWindow(request.window.x, request.window.y, yaw, 0.5, 0.0)
        queries.append(_LocalQuery(wire.encode_request(wire.LocalizeRequest(**{**vars(request), "window": window}))))
    worker.answer_now([(q, time.perf_counter()) for q in queries])
    for q in queries:  # _LocalQuery decodes the reply: it would raise on a score below 0
        assert q.answer.status == "ok" and all(0.0 <= h["score"] <= 1.0 for h in q.answer.hypotheses)
