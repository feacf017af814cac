"""Scheduler and workers as real processes talking over Zenoh on 127.0.0.1."""

import json
import math
import os
import signal
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from fleet import net, wire
from fleet.client import LocalizationClient
from fleet.query import EdgeQuery, SearchWindow
from zenoh_procs import REPO, VGM, free_port, spawn, stop, wait_for_workers



@pytest.fixture(scope="module")
def small_map(small_floor):
    return small_floor


@pytest.fixture(scope="module")
def service(small_map):
    """A scheduler and two workers, each its own process."""
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "test"
    procs = {"scheduler": spawn(["scheduler", "--listen", endpoint, "--fleet", fleet, "--attempt-timeout-ms", "800"])}
    for worker_id in ("w0", "w1"):
        procs[worker_id] = spawn(["worker", "--id", worker_id, "--map", str(small_map.path), "--connect", endpoint,
                                   "--fleet", fleet])
    try:
        wait_for_workers(endpoint, fleet, 2)
        yield endpoint, fleet, procs
    finally:
        stop(procs.values())


def _request(db, seq, *, robot="r1", window=True, deadline_s=2.0, edges=300, map_id=None):
    rng = np.random.default_rng(seq)
    h, w = db.cylinder.height, db.cylinder.width
    x, y = db.positions[seq % db.template_count]
    return wire.LocalizeRequest(
        robot_id=robot, map_id=map_id or db.map_id, seq=seq, capture_time_ns=time.time_ns(),
        query=EdgeQuery(rng.integers(0, h, edges).astype(np.int16),
                        rng.integers(-w // 8, w // 8, edges).astype(np.int16), 0.05),
        window=SearchWindow(x, y, 0.0, 0.5, 0.3) if window else None,
        deadline_ns=time.time_ns() + int(deadline_s * 1e9))


def test_requests_are_answered_and_spread_over_workers(service, small_map):
    endpoint, fleet, _ = service
    with LocalizationClient("r1", fleet=fleet, connect=(endpoint,)) as client:
        with ThreadPoolExecutor(8) as pool:
            replies = list(pool.map(lambda i: client.localize(_request(small_map, i), timeout_s=3.0), range(40)))
    assert all(r.status == "ok" for r in replies), {r.status + ": " + r.reason for r in replies}
    assert {r.seq for r in replies} == set(range(40))
    assert all(0.0 <= r.score <= 1.0 and r.covariance.shape == (3, 3) for r in replies)
    assert {r.worker_id for r in replies} == {"w0", "w1"}  # the least-loaded worker takes each
    status = subprocess.run(VGM + ["status", "--connect", endpoint, "--fleet", fleet, "--json"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    stats = json.loads(status.stdout)
    assert set(stats["workers"]) == {"w0", "w1"} and stats["counts"]["ok"] >= 40
    assert sum(w["served"] for w in stats["workers"].values()) >= 40


def test_bad_requests_get_bad_request_and_everything_still_serves(service, small_map):
    endpoint, fleet, procs = service
    good = wire.encode_request(_request(small_map, 1))
    header_end = wire.PREFIX.size + wire.PREFIX.unpack_from(good)[3]
    nan_header = good[:header_end].replace(b'"edge_fraction":0.05', b'"edge_fraction":NaN ')
    bad_frames = [b"", b"GET / HTTP/1.1", good[:20], good[:-10], nan_header + good[header_end:],
                  good[:4] + b"\x09\x00" + good[6:], b"\x00" * (wire.MAX_MESSAGE_BYTES + 10)]
    with LocalizationClient("r2", fleet=fleet, connect=(endpoint,)) as client:
        for frame in bad_frames:
            reply = client.localize(frame, timeout_s=3.0)
            assert reply.status == "bad_request" and reply.reason, (frame[:30], reply)
        # Straight to a worker, past the scheduler's header check: the worker refuses it too.
        session = client.session
        for frame in (good[:-10], wire.encode_request(_request(small_map, 2, edges=3))[:-1]):
            replies = list(session.get(net.worker_key(fleet, "w0", "match"), payload=frame, timeout=3.0))
            assert wire.decode_reply(replies[0].ok.payload.to_bytes()).status == "bad_request"
        # Edges outside the map's cylinder.
        outside = _request(small_map, 3)
        outside = wire.LocalizeRequest(**{**outside.__dict__,
                                          "query": EdgeQuery(np.full(5, 999, np.int16), np.zeros(5, np.int16), 0.05)})
        assert client.localize(outside, timeout_s=3.0).status == "bad_request"
        assert client.localize(_request(small_map, 4), timeout_s=3.0).status == "ok"
    assert all(p.poll() is None for p in procs.values())


def test_fuzzed_requests_each_get_an_error_reply_and_nothing_dies(service, small_map):
    """A short `vgm fuzz`: random, cut, flipped, NaN, oversized requests, quadratic headers, shapes past
    int64, absurd magnitudes and far stamps; none lost, none refused here is ok, none raised past a
    decoder (here or in the service: internal_error), each family's slowest answer measured."""
    from sim_fleet._fuzz import MUTATIONS, run_fuzz
    from sim_fleet._fuzz_bounds import BOUNDED_MUTATIONS

    endpoint, fleet, procs = service
    session = net.open_session(connect=(endpoint,))
    try:
        report = run_fuzz(session, fleet, small_map, count=1500, seed=7)
        valid = run_fuzz(session, fleet, small_map, count=10, seed=8, only="valid")
    finally:
        session.close()
    assert report["problems"] == 0 and report["lost"] == 0, report["first_problems"]
    assert report["internal_errors"] == 0 and not report["escaped_here"]
    assert set(report["sent_per_mutation"]) == set(MUTATIONS) == set(report["slowest_ms_per_mutation"])
    assert all(0 < ms < 10_000 for ms in report["slowest_ms_per_mutation"].values())
    for kind in set(BOUNDED_MUTATIONS) - {"far_stamps"}:  # refused, each with its reason
        assert report["per_mutation_and_status"].get(f"{kind}/bad_request") == report["sent_per_mutation"][kind]
        assert all(reason.startswith("bad_request: ") for reason in report["refused_per_mutation"][kind])
    assert report["replies_per_status"]["bad_request"] > 1000
    assert valid["replies_per_status"] == {"ok": 10}
    assert all(proc.poll() is None for proc in procs.values())


def test_hostile_workers_of_a_sharded_map_cost_no_request_its_one_readable_reply(service, small_map):
    """Two workers that claim the halves of a map and answer the scheduler with hostile parts (garbage,
    ``ok`` without a score, absurd numbers, nothing, twice, another request's answer): each request
    still gets exactly one reply that its client reads as its answer, never ``internal_error``."""
    from sim_fleet._fuzz_workers import SHARDS, run_worker_fuzz

    endpoint, fleet, procs = service
    session = net.open_session(connect=(endpoint,))
    try:
        report = run_worker_fuzz(session, fleet, small_map, count=300, seed=5)
    finally:
        session.close()
    assert report["problems"] == 0 and report["lost"] == 0, report["examples_per_rule"]
    assert set(report["parts_asked"]) == set(SHARDS) and min(report["parts_asked"].values()) >= 300
    assert {"ok", "worker_failed"} <= set(report["replies_per_status"])
    assert all(proc.poll() is None for proc in procs.values())


def test_a_flooding_robot_is_rate_limited_and_cannot_starve_the_others(small_map):
    """One robot sends as fast as it can; four send at 2 Hz: theirs are all ok, its excess is rate_limited."""
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "fair"
    procs = [spawn(["scheduler", "--listen", endpoint, "--fleet", fleet, "--robot-rate", "5", "--robot-burst", "5",
                    "--robot-in-flight", "2"]),
             spawn(["worker", "--id", "w0", "--map", str(small_map.path), "--connect", endpoint, "--fleet", fleet])]
    session = None
    try:
        wait_for_workers(endpoint, fleet, 1)
        session = net.open_session(connect=(endpoint,))
        flood, lock, slots = {}, threading.Lock(), threading.Semaphore(32)

        def flooder(seconds=3.0):
            ends, seq = time.monotonic() + seconds, 0
            client = LocalizationClient("bully", fleet=fleet, session=session)
            while time.monotonic() < ends and seq < 2000:
                slots.acquire()

                def done(reply):
                    with lock:
                        flood[reply.status] = flood.get(reply.status, 0) + 1
                    slots.release()
                client.localize_async(_request(small_map, seq, robot="bully"), done, timeout_s=3.0)
                seq += 1
            client.directory.close()

        fair = []

        def robot(name, seconds=3.0):
            client = LocalizationClient(name, fleet=fleet, session=session)
            ends, seq = time.monotonic() + seconds, 0
            while time.monotonic() < ends:
                sent = time.monotonic()
                reply = client.localize(_request(small_map, seq, robot=name), timeout_s=3.0)
                fair.append((reply.status, time.monotonic() - sent))
                seq += 1
                time.sleep(max(0.0, 0.5 - (time.monotonic() - sent)))
            client.directory.close()

        threads = [threading.Thread(target=flooder)] + [threading.Thread(target=robot, args=(f"good{i}",))
                                                        for i in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=30)
        for _ in range(32):
            slots.acquire(timeout=5)
        assert fair and all(status == "ok" for status, _ in fair), fair
        assert max(latency for _, latency in fair) < 1.0
        assert flood.get("rate_limited", 0) > 50, flood
        assert flood.get("ok", 0) <= 5 + 5 * 3.5 + 3, flood  # the burst plus the rate over the run
    finally:
        if session is not None:
            session.close()
        stop(procs)


def test_a_worker_refuses_a_corrupted_map_and_one_that_changes_under_it(small_map, tmp_path):
    """Checksums on load: a flipped template byte stops the worker before it serves; a map folder
    rewritten while served makes the worker drain and exit with status 3 (a pool restarts it)."""
    import shutil

    corrupted = tmp_path / "corrupted"
    shutil.copytree(small_map.path, corrupted)
    templates = corrupted / "templates.npy"
    data = bytearray(templates.read_bytes())
    data[-100] ^= 0xFF
    templates.write_bytes(bytes(data))
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "integrity"
    refused = subprocess.run(VGM + ["worker", "--id", "wc", "--map", str(corrupted), "--connect", endpoint,
                                    "--fleet", fleet], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert refused.returncode != 0 and "checksum" in refused.stderr, refused.stderr[-500:]

    served = tmp_path / "served"
    shutil.copytree(small_map.path, served)
    procs = [spawn(["scheduler", "--listen", endpoint, "--fleet", fleet]),
             spawn(["worker", "--id", "w0", "--map", str(served), "--connect", endpoint, "--fleet", fleet])]
    try:
        wait_for_workers(endpoint, fleet, 1)
        with LocalizationClient("r1", fleet=fleet, connect=(endpoint,)) as client:
            assert client.localize(_request(small_map, 1)).status == "ok"
            meta = served / "meta.json"
            meta.write_text(meta.read_text() + " ")  # any change: a rebuild, an edit
            assert procs[1].wait(timeout=30) == 3
            reply = client.localize(_request(small_map, 2))
        assert reply.status == "no_worker", reply  # the scheduler saw it leave
    finally:
        stop(procs)


def test_unknown_map_is_no_worker(service, small_map):
    endpoint, fleet, _ = service
    with LocalizationClient("r3", fleet=fleet, connect=(endpoint,)) as client:
        reply = client.localize(_request(small_map, 5, map_id="no-such-map"), timeout_s=3.0)
    assert reply.status == "no_worker" and "no-such-map" in reply.reason and reply.seq == 5


def test_overload_answers_at_once_and_keeps_accepted_latency_bounded(small_map):
    """A scheduler that allows one request in flight per worker, and slow global queries."""
    from scheduler import Scheduler, SchedulerConfig

    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "overload"
    scheduler = Scheduler(SchedulerConfig(fleet=fleet, listen=(endpoint,), worker_queue_bound=1)).start()
    worker = spawn(["worker", "--id", "slow", "--map", str(small_map.path), "--connect", endpoint, "--fleet", fleet])
    try:
        wait_for_workers(endpoint, fleet, 1)
        with LocalizationClient("r4", fleet=fleet, connect=(endpoint,)) as client:
            def ask(i):
                started = time.perf_counter()
                reply = client.localize(_request(small_map, i, window=False, deadline_s=10.0), timeout_s=12.0)
                return reply, time.perf_counter() - started

            with ThreadPoolExecutor(12) as pool:
                results = list(pool.map(ask, range(12)))
        statuses = [r.status for r, _ in results]
        assert "overloaded" in statuses and "ok" in statuses, statuses
        assert set(statuses) <= {"ok", "overloaded"}
        assert max(t for r, t in results if r.status == "overloaded") < 1.0  # refused at once, not queued
        assert max(t for r, t in results if r.status == "ok") < 8.0
    finally:
        worker.terminate()
        worker.wait(timeout=30)
        scheduler.close()


def test_narrowed_requests_do_not_wait_behind_global_searches(small_map):
    """One worker, eight global searches queued, then ten narrowed requests: the narrowed ones are
    answered between the globals (each a few hundred ms on a CPU), not after all of them."""
    from scheduler import Scheduler, SchedulerConfig

    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "lanes"
    scheduler = Scheduler(SchedulerConfig(fleet=fleet, listen=(endpoint,))).start()
    worker = spawn(["worker", "--id", "w", "--map", str(small_map.path), "--connect", endpoint, "--fleet", fleet])
    try:
        wait_for_workers(endpoint, fleet, 1)
        with LocalizationClient("lanes", fleet=fleet, connect=(endpoint,)) as client:
            def ask(i, window):
                sent = time.monotonic()
                # Deadlines near the scheduler's longest (60 s): on a busy machine the eight globals
                # take several seconds each, and a shorter deadline is rightly refused as overloaded.
                reply = client.localize(_request(small_map, i, robot=f"r{i}", window=window, deadline_s=55.0),
                                        timeout_s=65.0)
                return reply, sent, time.monotonic()

            with ThreadPoolExecutor(18) as pool:
                globals_ = [pool.submit(ask, i, False) for i in range(8)]
                time.sleep(0.3)  # the first global is being matched
                narrowed = [pool.submit(ask, 100 + i, True) for i in range(10)]
                globals_, narrowed = [f.result() for f in globals_], [f.result() for f in narrowed]
        assert all(r.status == "ok" for r, _, _ in globals_ + narrowed), [(r.status, r.reason) for r, _, _ in
                                                                          globals_ + narrowed]
        last_narrowed = max(done for _, _, done in narrowed)
        assert last_narrowed < max(done for _, _, done in globals_)  # globals were still waiting
        assert sum(done > last_narrowed for _, _, done in globals_) >= 4
    finally:
        worker.terminate()
        worker.wait(timeout=30)
        scheduler.close()


def test_a_killed_worker_loses_no_request(service, small_map):
    """kill -9 one worker mid-stream: every request is answered before its deadline; the rest go to w1."""
    endpoint, fleet, procs = service
    replies, killed_at = {}, []
    with LocalizationClient("r5", fleet=fleet, connect=(endpoint,)) as client:
        def ask(i):
            sent = time.monotonic()
            reply = client.localize(_request(small_map, 100 + i, robot="r5", deadline_s=2.5), timeout_s=4.0)
            replies[i] = (reply, sent, time.monotonic())

        threads = []
        for i in range(60):
            if i == 20:
                procs["w0"].send_signal(signal.SIGKILL)
                killed_at.append(time.monotonic())
            thread = threading.Thread(target=ask, args=(i,))
            thread.start()
            threads.append(thread)
            time.sleep(0.04)
        for thread in threads:
            thread.join(timeout=10)
    assert len(replies) == 60
    for reply, sent, answered in replies.values():
        assert reply.status in ("ok", "worker_failed", "deadline_exceeded"), reply
        assert answered - sent < 2.5 + 0.5  # before the deadline (and its reply's trip)
    ok = sum(r.status == "ok" for r, _, _ in replies.values())
    assert ok >= 55, [(i, r.status, r.reason) for i, (r, _, _) in sorted(replies.items()) if r.status != "ok"]
    late = [r for r, sent, _ in replies.values() if sent > killed_at[0] + 1.0]
    assert late and all(r.worker_id == "w1" for r in late if r.status == "ok")


def test_two_schedulers_share_the_robots_and_take_over_from_a_dead_one(small_map):
    """Robots spread over two schedulers; kill -9 one mid-stream: its robots reach the other at once
    (the client resends a request whose scheduler went silent), and every request is answered."""
    from fleet.client import SchedulerDirectory

    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "twosched"
    procs = {"s0": spawn(["scheduler", "--id", "s0", "--listen", endpoint, "--fleet", fleet]),
             "s1": spawn(["scheduler", "--id", "s1", "--connect", endpoint, "--fleet", fleet]),
             "w0": spawn(["worker", "--id", "w0", "--map", str(small_map.path), "--connect", endpoint,
                          "--fleet", fleet])}
    robots = [f"r{i}" for i in range(8)]
    owner = {r: net.pick_scheduler(r, ("s0", "s1")) for r in robots}
    assert set(owner.values()) == {"s0", "s1"}
    session = None
    try:
        wait_for_workers(endpoint, fleet, 1, schedulers=2)
        session = net.open_session(connect=(endpoint,))
        directory = SchedulerDirectory(session, fleet)
        deadline = time.monotonic() + 10
        while directory.schedulers != ["s0", "s1"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert directory.schedulers == ["s0", "s1"]
        clients = {r: LocalizationClient(r, fleet=fleet, session=session, directory=directory) for r in robots}
        assert {r: net.scheduler_of(c.key) for r, c in clients.items()} == owner

        replies, killed_at = [], []
        lock = threading.Lock()

        def stream(robot, seconds):
            ends, seq = time.monotonic() + seconds, 0
            while time.monotonic() < ends:
                sent = time.monotonic()
                reply = clients[robot].localize(_request(small_map, seq, robot=robot, deadline_s=2.0), timeout_s=2.5)
                with lock:
                    replies.append((robot, sent, time.monotonic(), reply))
                seq += 1
                time.sleep(0.1)

        for robot in robots:
            stream(robot, 0.01)
        counts = json.loads(subprocess.run(VGM + ["status", "--connect", endpoint, "--fleet", fleet, "--json"],
                                           cwd=REPO, capture_output=True, text=True, timeout=60).stdout)
        threads = [threading.Thread(target=stream, args=(r, 5.0)) for r in robots]
        for thread in threads:
            thread.start()
        time.sleep(1.5)
        procs["s1"].send_signal(signal.SIGKILL)
        killed_at.append(time.monotonic())
        for thread in threads:
            thread.join(timeout=20)
        assert all(counts[s]["counts"]["ok"] > 0 for s in ("s0", "s1")), counts  # both served before the kill
        before = [r for robot, sent, _, r in replies if sent < killed_at[0] - 0.2]
        after = [r for robot, sent, _, r in replies if sent > killed_at[0] + 2.0 and owner[robot] == "s1"]
        assert before and all(r.status == "ok" for r in before), {r.status for r in before}
        assert after and all(r.status == "ok" for r in after), [(r.status, r.reason) for r in after]
        assert all(done - sent < 2.5 + 0.5 for _, sent, done, _ in replies)
        not_ok = [(robot, r.status, r.reason) for robot, _, _, r in replies if r.status != "ok"]
        assert len(not_ok) <= 2, not_ok  # at most a request caught mid-forward in the dead scheduler
        assert directory.schedulers == ["s0"]
    finally:
        if session is not None:
            session.close()
        stop(procs.values())


def test_multi_host_layout_through_a_router(small_map):
    """The README's multi-host layout on one machine: a router, and everything else its client."""
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    fleet, client_conf = "routed", str(REPO / "configs" / "zenoh" / "client.json5")
    procs = [spawn(["router", "--listen", router_ep])]
    try:
        procs.append(spawn(["scheduler", "--zenoh", client_conf, "--connect", router_ep, "--fleet", fleet]))
        procs.append(spawn(["worker", "--id", "remote", "--map", str(small_map.path), "--zenoh", client_conf,
                             "--connect", router_ep, "--fleet", fleet]))
        wait_for_workers(router_ep, fleet, 1)
        with LocalizationClient("r6", fleet=fleet, connect=(router_ep,), zenoh_config=client_conf) as client:
            reply = client.localize(_request(small_map, 7), timeout_s=3.0)
        assert reply.status == "ok" and reply.worker_id == "remote"
    finally:
        stop(procs[::-1])


def _children(pid):
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def test_sigterm_finishes_queued_work_and_the_pool_restarts_the_dead(small_map):
    """A worker told to stop answers everything it has queued; the pool replaces a killed worker."""
    from scheduler import Scheduler, SchedulerConfig

    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "pool"
    scheduler = Scheduler(SchedulerConfig(fleet=fleet, listen=(endpoint,))).start()
    pool = spawn(["pool", "--workers", "2", "--map", str(small_map.path), "--connect", endpoint, "--fleet", fleet])
    try:
        wait_for_workers(endpoint, fleet, 2)
        # Restart: kill -9 one of the pool's workers; the same id comes back.
        victim = _children(pool.pid)[0]
        os.kill(victim, signal.SIGKILL)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            alive = _children(pool.pid)
            if len(alive) == 2 and victim not in alive:
                break
            time.sleep(0.2)
        assert victim not in _children(pool.pid) and len(_children(pool.pid)) == 2
        wait_for_workers(endpoint, fleet, 2)
        # SIGTERM with global (slow on a CPU) requests queued: every one is answered.
        with LocalizationClient("r7", fleet=fleet, connect=(endpoint,)) as client:
            with ThreadPoolExecutor(8) as threads:
                futures = [threads.submit(client.localize, _request(small_map, i, window=False, deadline_s=20.0),
                                          timeout_s=25.0) for i in range(8)]
                time.sleep(0.3)
                pool.send_signal(signal.SIGTERM)
                replies = [f.result() for f in futures]
        assert [r.status for r in replies] == ["ok"] * 8, [(r.status, r.reason) for r in replies]
        assert pool.wait(timeout=60) == 0
    finally:
        if pool.poll() is None:
            pool.kill()
        scheduler.close()


def test_shards_serve_a_map_split_over_workers(small_map):
    """Two workers, each with half of the map: narrowed requests go to the shard(s) of their window,
    a global request goes to both and their best is merged."""
    from scheduler import Scheduler, SchedulerConfig

    xs = small_map.positions[:, 0]
    middle = float(np.median(xs))
    x0, y0 = small_map.positions.min(axis=0)
    x1, y1 = small_map.positions.max(axis=0)
    west, east = f"{x0},{y0},{middle},{y1}", f"{middle + 1e-6},{y0},{x1},{y1}"
    endpoint, fleet = f"tcp/127.0.0.1:{free_port()}", "shards"
    scheduler = Scheduler(SchedulerConfig(fleet=fleet, listen=(endpoint,))).start()
    procs = [spawn(["worker", "--id", name, "--map", str(small_map.path), "--shard", box, "--connect", endpoint,
                     "--fleet", fleet]) for name, box in (("west", west), ("east", east))]
    try:
        wait_for_workers(endpoint, fleet, 2)
        w = small_map.cylinder.width
        half = int(round(math.radians(35) * w / (2 * math.pi)))
        offsets = np.arange(-half, half + 1)

        def view(t, column):
            rows, idx = np.nonzero(small_map.templates[t][:, (column + offsets) % w] == 255)
            x, y = small_map.positions[t]
            return wire.LocalizeRequest("r8", small_map.map_id, int(t), time.time_ns(),
                                        EdgeQuery(rows.astype(np.int16), offsets[idx].astype(np.int16), 0.05),
                                        deadline_ns=time.time_ns() + int(5e9),
                                        window=SearchWindow(float(x), float(y), -2 * math.pi * column / w, 0.3, 0.2))

        east_t = int(np.argmax(xs))  # the easternmost template
        west_t = int(np.argmin(xs))
        with LocalizationClient("r8", fleet=fleet, connect=(endpoint,)) as client:
            for t, owner in ((east_t, "east"), (west_t, "west")):
                request = view(t, 100)
                narrowed = client.localize(request, timeout_s=6.0)
                assert narrowed.status == "ok" and narrowed.worker_id == owner
                assert narrowed.score == pytest.approx(1.0)
                everywhere = client.localize(wire.LocalizeRequest(**{**request.__dict__, "window": None}),
                                             timeout_s=6.0)
                assert everywhere.status == "ok" and set(everywhere.worker_id.split("+")) == {"east", "west"}
                assert everywhere.score == pytest.approx(1.0)
            outside = wire.LocalizeRequest(**{**view(east_t, 0).__dict__,
                                              "window": SearchWindow(x1 + 50.0, y1 + 50.0, 0.0, 0.3, 0.2)})
            reply = client.localize(outside, timeout_s=6.0)
            assert reply.status == "no_worker" and "no shard" in reply.reason
    finally:
        stop(procs)
        scheduler.close()


def test_vgm_loadtest_reports_every_request(small_map, tmp_path):
    out = tmp_path / "load"
    result = subprocess.run(VGM + ["loadtest", "--map", str(small_map.path), "--robots", "20", "--seconds", "5",
                                   "--frames", "16", "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                            timeout=240)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((out / "report.json").read_text())
    for key in ("robots", "sent", "answered", "lost", "status_counts", "latency_ms", "throughput_rps",
                "worker_share", "localization_error"):
        assert key in report
    assert report["robots"] == 20 and report["lost"] == 0 and report["sent"] >= 90
    assert report["answered"] == report["sent"] and set(report["latency_ms"]) == {"p50", "p95", "p99", "max"}
    assert report["worker_share"] == {"w0": 1.0}
    import cv2

    assert cv2.imread(str(out / "latency.png")) is not None


@pytest.mark.parametrize("signame, generators", [("SIGINT", 1), ("SIGTERM", 2)])
def test_vgm_loadtest_stopped_by_a_signal_writes_its_partial_report(small_map, tmp_path, signame, generators):
    """SIGINT (or SIGTERM) in a 60 s load: the load stops and drains, then the scheduler and worker,
    and report.json says interrupted with what was sent; the exit code is 128 + the signal's number.
    Two generator processes: the parent stops them too and still reports what they sent."""
    from zenoh_procs import interrupted

    out = tmp_path / "load"
    sig = getattr(signal, signame)
    code, took, text, leftovers = interrupted(
        ["loadtest", "--map", str(small_map.path), "--robots", "10", "--seconds", "60", "--frames", "8",
         "--generators", str(generators), "--out", str(out)],
        ready="sending", children_at_least=2,  # the scheduler and the worker at least
        interrupt=lambda proc: proc.send_signal(sig), within_s=20)
    assert took < 20
    assert code == 128 + sig, text
    assert "interrupted after" in text, text
    report = json.loads((out / "report.json").read_text())
    assert report["interrupted"] is True and report["requested_duration_s"] == 60
    assert report["sent"] > 0 and 0 < report["duration_s"] < 30, report
    assert report["answered"] + report["lost"] == report["sent"]
    assert (out / "latency.png").is_file()
    assert not leftovers, f"still running after the loadtest ended: {leftovers}"
