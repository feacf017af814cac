"""No single point of failure across routers: two meshed routers (``vgm router --connect``), every
process a client of both (``configs/zenoh/client.json5``), one router killed with ``kill -9`` under a
small load and started again. All on 127.0.0.1."""

import collections
import signal
import subprocess
import threading
import time

import numpy as np

from fleet import wire
from fleet.client import LocalizationClient
from fleet.query import EdgeQuery, SearchWindow
from zenoh_procs import REPO, VGM, free_endpoint, spawn, stop, wait_for_workers

CLIENT = REPO / "configs" / "zenoh" / "client.json5"
DEADLINE_S = 1.5


def request(db, seq: int) -> wire.LocalizeRequest:
    rng = np.random.default_rng(seq)
    h, w = db.cylinder.height, db.cylinder.width
    x, y = db.positions[seq % db.template_count]
    return wire.LocalizeRequest(
        robot_id="r1", map_id=db.map_id, seq=seq, capture_time_ns=time.time_ns(),
        query=EdgeQuery(rng.integers(0, h, 150).astype(np.int16), rng.integers(-w // 8, w // 8, 150).astype(np.int16),
                        0.05),
        window=SearchWindow(float(x), float(y), 0.0, 0.5, 0.3), deadline_ns=time.time_ns() + int(DEADLINE_S * 1e9))


def test_a_router_killed_under_load_costs_only_the_requests_in_flight(small_floor):
    """The robot and the scheduler on router A, the worker on B; A is killed at 2 s and started again at
    6 s while the robot asks 5 times a second. Every request is answered (by the retry where its get
    ended early while the robot's session moved to B), except at most those in flight at the kill,
    counted; the scheduler may answer ``no_worker`` while it learns its worker again through B; the
    robot and the scheduler are back on B within 3 s (the first ``ok`` to a request sent after the kill)."""
    fleet, a, b = "mesh", free_endpoint(), free_endpoint()
    client = ["--zenoh", str(CLIENT)]
    routers = {"a": spawn(["router", "--listen", a, "--connect", b]),
               "b": spawn(["router", "--listen", b, "--connect", a])}
    procs = [spawn(["scheduler", "--id", "s0", "--fleet", fleet, *client, "--connect", a, "--connect", b]),
             spawn(["worker", "--id", "w0", "--map", str(small_floor.path), "--fleet", fleet, *client,
                    "--connect", b, "--connect", a])]
    sent, answers, lock = {}, {}, threading.Lock()
    try:
        wait_for_workers(b, fleet, 1, zenoh_config=CLIENT)
        # vgm status sees both routers of the mesh (their admin spaces), connected to the first.
        status = subprocess.run(VGM + ["status", "--fleet", fleet, "--zenoh", str(CLIENT), "--connect", a],
                                cwd=REPO, capture_output=True, text=True, timeout=60)
        seen = sorted(line.split(": ", 1)[1] for line in status.stdout.splitlines() if line.startswith("router "))
        assert status.returncode == 0 and seen == sorted([f"{a} (this session)", b]), status.stdout + status.stderr
        with LocalizationClient("r1", fleet=fleet, connect=(a, b), zenoh_config=str(CLIENT)) as robot:
            deadline = time.monotonic() + 20
            while robot.directory.schedulers != ["s0"] and time.monotonic() < deadline:
                time.sleep(0.1)
            assert robot.localize(request(small_floor, 0), timeout_s=DEADLINE_S).status == "ok"
            began, killed_at, restarted = time.monotonic(), None, False
            seq = 1
            while (now := time.monotonic() - began) < 9.0:
                if killed_at is None and now >= 2.0:
                    routers["a"].send_signal(signal.SIGKILL)
                    routers["a"].wait()
                    killed_at = now
                if not restarted and now >= 6.0:
                    routers["a"] = spawn(["router", "--listen", a, "--connect", b])
                    restarted = True

                def on_reply(reply, seq=seq):
                    with lock:
                        answers[seq] = (time.monotonic() - began, reply.status)

                sent[seq] = now
                robot.localize_async(request(small_floor, seq), on_reply, timeout_s=DEADLINE_S)
                seq += 1
                time.sleep(0.2)
            time.sleep(DEADLINE_S + 1.0)
    finally:
        stop(procs + list(routers.values()))
    with lock:
        statuses = {s: answers.get(s, (None, "unanswered"))[1] for s in sent}
    # The switch: from the kill to the first ok of a request sent after it (the robot's and the
    # scheduler's sessions on B, the scheduler's worker known again).
    back = min(answers[s][0] for s, t in sent.items() if t > killed_at and statuses[s] == "ok") - killed_at
    assert back < 3.0, back
    # In flight at the kill: sent before it and not answered by then, or sent during the switch (a get
    # that Zenoh routed while the routes changed may end with nothing, and no client can tell).
    in_flight = [s for s, t in sent.items() if (t < killed_at and (s not in answers or answers[s][0] > killed_at))
                 or killed_at <= t < killed_at + back]
    lost = [s for s, status in statuses.items() if status in ("no_reply", "unanswered")]
    assert set(lost) <= set(in_flight), ({s: statuses[s] for s in lost}, in_flight)
    # Answered otherwise: only what a scheduler says while it learns its workers again through router B.
    assert set(statuses.values()) <= {"ok", "no_reply", "no_worker"}, statuses
    print(f"requests {len(sent)}, in flight at the kill {len(in_flight)}, lost {len(lost)}, by status "
          f"{collections.Counter(statuses.values())}, first ok after the kill {back:.2f} s after it")
    after_restart = [statuses[s] for s, t in sent.items() if t > 7.0]
    assert after_restart and set(after_restart) == {"ok"}, after_restart
