"""``vgm fuzz``: random, truncated, oversized and NaN-filled requests against a live scheduler and worker.

Each message is made from one valid request by one of the mutations in
:data:`MUTATIONS` and sent like a robot's request; every one must get an answer
(a reply frame), and every one that this side's decoder refuses must be
answered with an error status, never ``ok``. A few valid requests go between
them: they must still be answered ``ok``, and no process may die. The report
counts messages per mutation and replies per status.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from fleet import net, wire
from fleet.mapdb import MapDatabase, open_map
from fleet.query import SearchWindow

MUTATIONS = ("random_bytes", "truncated", "bit_flips", "nan_field", "oversized", "huge_header_length",
             "wrong_version", "wrong_kind", "bad_arrays", "unknown_map", "edges_off_the_cylinder", "valid")
# Senders the messages are spread over: each stays far below the scheduler's per-robot rate limit.
ROBOTS = 1000
# How often each is drawn: an oversized message is a megabyte on the wire, so it is drawn rarely.
WEIGHTS = np.array([0.1 if kind == "oversized" else 1.0 for kind in MUTATIONS]) / \
    sum(0.1 if kind == "oversized" else 1.0 for kind in MUTATIONS)


def valid_request(db: MapDatabase, rng: np.random.Generator, seq: int) -> wire.LocalizeRequest:
    """A well-formed narrowed request on ``db`` (random edges on its cylinder, a window on a template)."""
    h, w = db.cylinder.height, db.cylinder.width
    x, y = db.positions[int(rng.integers(db.template_count))]
    n = int(rng.integers(50, 400))
    return wire.LocalizeRequest(
        robot_id=f"fuzz{seq % ROBOTS}", map_id=db.map_id, seq=seq, capture_time_ns=time.time_ns(),
        rows=rng.integers(0, h, n).astype(np.int16), offsets=rng.integers(-w // 8, w // 8, n).astype(np.int16),
        edge_fraction=0.05, window=SearchWindow(float(x), float(y), 0.0, 0.5, 0.3),
        deadline_ns=time.time_ns() + int(5e9))


def _reframe(frame: bytes, edit) -> bytes:
    """``frame`` with its JSON header passed through ``edit(header) -> header`` (json may write NaN)."""
    magic, version, kind, length = wire.PREFIX.unpack_from(frame)
    header = json.loads(frame[wire.PREFIX.size: wire.PREFIX.size + length])
    text = json.dumps(edit(header)).encode()
    return wire.PREFIX.pack(magic, version, kind, len(text)) + text + frame[wire.PREFIX.size + length:]


def mutate(kind: str, request: wire.LocalizeRequest, rng: np.random.Generator) -> bytes:
    """One fuzz message of ``kind`` (one of :data:`MUTATIONS`) made from ``request``."""
    frame = wire.encode_request(request)
    if kind == "random_bytes":
        return rng.bytes(int(rng.integers(0, 2048)))
    if kind == "truncated":
        return frame[: int(rng.integers(0, len(frame)))]
    if kind == "bit_flips":
        data = bytearray(frame)
        for at in rng.integers(0, len(data), int(rng.integers(1, 8))):
            data[at] ^= int(rng.integers(1, 256))
        return bytes(data)
    if kind == "nan_field":
        value = [math.nan, math.inf, -math.inf][int(rng.integers(3))]
        field = ["edge_fraction", "yaw_offset_rad", "window"][int(rng.integers(3))]

        def edit(header):
            if field == "window":
                header["window"]["m_d"] = value
            else:
                header[field] = value
            return header
        return _reframe(frame, edit)
    if kind == "oversized":
        return frame + bytes(wire.MAX_MESSAGE_BYTES)
    if kind == "huge_header_length":
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REQUEST, 0xFFFFFFFF) + frame[wire.PREFIX.size:]
    if kind == "wrong_version":
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION + 1 + int(rng.integers(100)), wire.KIND_REQUEST,
                                wire.PREFIX.unpack_from(frame)[3]) + frame[wire.PREFIX.size:]
    if kind == "wrong_kind":
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, wire.KIND_REPLY, wire.PREFIX.unpack_from(frame)[3]) + \
            frame[wire.PREFIX.size:]
    if kind == "bad_arrays":
        def edit(header):
            spec = header["arrays"]["rows"]
            choice = int(rng.integers(4))
            if choice == 0:
                spec["shape"] = [spec["shape"][0] + 1000]
            elif choice == 1:
                spec["dtype"] = ">i8"
            elif choice == 2:
                spec["offset"] = -4
            else:
                del header["arrays"]["offsets"]
            return header
        return _reframe(frame, edit)
    if kind == "unknown_map":
        return _reframe(frame, lambda header: {**header, "map_id": "no-such-map"})
    if kind == "edges_off_the_cylinder":
        rows = np.full(len(request.rows), 30000, np.int16)
        return wire.encode_request(wire.LocalizeRequest(**{**vars(request), "rows": rows}))
    if kind == "valid":
        return frame
    raise ValueError(f"unknown mutation {kind!r}; one of {', '.join(MUTATIONS)}")


def refused_here(payload: bytes) -> bool:
    """True when this side's decoder refuses ``payload`` (so the service must not answer ``ok``)."""
    try:
        wire.decode_request(payload)
    except wire.WireError:
        return True
    return False


def run_fuzz(session, fleet: str, db: MapDatabase, *, count: int, seed: int = 0, in_flight: int = 64,
             timeout_s: float = 10.0, progress: bool = False, only: str | None = None) -> dict:
    """Sends ``count`` messages (kinds drawn by :data:`WEIGHTS`, seeded) with at most ``in_flight``
    outstanding (``only``: every message of that kind); the report."""
    import zenoh

    rng = np.random.default_rng(seed)
    slots = threading.Semaphore(in_flight)
    lock = threading.Lock()
    sent, statuses, per_kind, problems = Counter(), Counter(), Counter(), []
    answered = [0]
    started = time.perf_counter()
    for i in range(count):
        kind = only or MUTATIONS[int(rng.choice(len(MUTATIONS), p=WEIGHTS))]
        payload = mutate(kind, valid_request(db, rng, i), rng)
        must_fail = refused_here(payload) or kind in ("unknown_map", "edges_off_the_cylinder")
        got: list = []

        def on_reply(reply, got=got):
            if reply.ok is not None and not got:
                got.append(reply.ok.payload.to_bytes())

        def on_done(got=got, kind=kind, must_fail=must_fail):
            try:
                status = wire.peek_reply_status(got[0]) if got else "lost"
            except wire.WireError as error:
                status = "unreadable"
                problems.append(f"{kind}: unreadable reply: {error}")
            with lock:
                statuses[status] += 1
                per_kind[(kind, status)] += 1
                answered[0] += status != "lost"
                if status == "lost" or (status == "ok" and must_fail) or (kind == "valid" and status != "ok"):
                    problems.append(f"{kind}: {status}")
            slots.release()

        slots.acquire()
        sent[kind] += 1
        session.get(net.localize_key(fleet, f"fuzz{i % ROBOTS}"), payload=payload,
                    handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout_s)
        if progress and (i + 1) % 5000 == 0:
            print(f"\r{i + 1:,} / {count:,} sent, {answered[0]:,} answered", end="", flush=True)
    for _ in range(in_flight):  # every slot back: every get has ended
        slots.acquire()
    if progress:
        print()
    elapsed = time.perf_counter() - started
    return {"messages": count, "seconds": elapsed, "per_second": count / elapsed, "sent_per_mutation": dict(sent),
            "replies_per_status": dict(statuses), "lost": statuses.get("lost", 0),
            "per_mutation_and_status": {f"{k}/{s}": n for (k, s), n in sorted(per_kind.items())},
            "problems": len(problems), "first_problems": problems[:20]}


def main(map_dir: Path, *, count: int, out: Path | None, seed: int = 0, device: str = "cpu") -> int:
    """Starts a scheduler and a worker, fuzzes them, checks they survived; returns 1 on any problem."""
    from ._loadtest import Service

    db = open_map(map_dir)
    with Service([db.path], workers=1, device=device, fleet="fuzz") as service:
        report = run_fuzz(service.session, "fuzz", db, count=count, seed=seed, progress=True)
        alive = {f"pid {p.pid}": p.poll() is None for p in service.procs}
        check = run_fuzz(service.session, "fuzz", db, count=20, seed=seed + 1, only="valid")
    report["processes_alive_after"] = alive
    report["valid_after"] = check["per_mutation_and_status"].get("valid/ok", 0)
    failed = report["problems"] or not all(alive.values()) or report["valid_after"] < 20
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"{count:,} messages in {report['seconds']:.0f} s ({report['per_second']:.0f}/s): "
          f"{report['replies_per_status']}; lost {report['lost']}; problems {report['problems']}; "
          f"processes alive {all(alive.values())}; valid requests after it: {report['valid_after']} ok")
    return 1 if failed else 0
