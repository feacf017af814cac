"""Hostile replies to a client (``vgm fuzz``'s other direction): a queryable in this process
answers a :class:`fleet.client.LocalizationClient`'s valid requests with replies changed by
:data:`REPLY_MUTATIONS`; the client must hand back a reply every time, without raising or
hanging, and an unreadable one as ``bad_reply``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import Counter

import numpy as np

from fleet import net, wire
from fleet.mapdb import MapDatabase
from fleet.query import SearchWindow

from ._fuzz_bounds import BOUNDED_MUTATIONS
from ._fuzz_contract import decode_here
from ._fuzz_json import Raw, join_frame, pick, replaced, show, split_frame
from ._fuzz_measure import SLOW_S
from ._fuzz_mutations import HEADER_MUTATIONS, STRUCTURED, structured, valid_request

REPLY_MUTATIONS = ("random_bytes", "truncated", "wrong_kind") + HEADER_MUTATIONS + BOUNDED_MUTATIONS + (
    "bad_covariance", "ok_without_pose", "valid")
# What a client reports for a reply it cannot read.
UNREADABLE = ("bad_reply",)


def valid_reply(request: wire.LocalizeRequest, rng: np.random.Generator) -> wire.LocalizeReply:
    """An ``ok`` answer to ``request``: a pose in its window, a symmetric positive definite
    covariance, one to three hypotheses, timings."""
    w = request.window or SearchWindow(0.0, 0.0, 0.0, 1.0, 1.0)
    pose = (w.x + float(rng.uniform(-0.3, 0.3)), w.y + float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-3, 3)))
    a = rng.normal(0.0, 0.1, (3, 3))
    covariance = a @ a.T + 1e-4 * np.eye(3)
    covariance = 0.5 * (covariance + covariance.T)
    hypotheses = tuple({"x": pose[0] + float(rng.uniform(-2, 2)), "y": pose[1] + float(rng.uniform(-2, 2)),
                        "yaw": float(rng.uniform(-3, 3)), "score": float(rng.uniform(0, 1)),
                        **({"p_right": float(rng.uniform(0, 1))} if rng.random() < 0.5 else {})}
                       for _ in range(int(rng.integers(1, 4))))
    return wire.LocalizeReply(
        "ok", robot_id=request.robot_id, map_id=request.map_id, seq=request.seq,
        capture_time_ns=request.capture_time_ns, pose=pose, score=float(rng.uniform(0.3, 1.0)),
        covariance=covariance, ambiguity=float(rng.uniform(0, 1)), p_right=float(rng.uniform(0, 1)),
        hypotheses=hypotheses, worker_id="hostile",
        timings_ms={"queue": float(rng.uniform(0, 5)), "match": float(rng.uniform(0, 20)), "total": 25.0})


COVARIANCES = (["a"] * 9, ["0.1"] * 9, ["inf"] + [0.0] * 8, ["nan"] + [0.0] * 8, [None] + [0.1] + [0.0] * 7,
               [Raw("Infinity")] + [0.0] * 8, [Raw("NaN")] * 9, [Raw("1e400")] + [0.0] * 8,
               [1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [-1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
               [1.0, 2.0, 0, 2.0, 1.0, 0, 0, 0, 1.0], [0.1] * 8, [0.1] * 10, [[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
               "eye", [True] * 9, [0.01, 1e306, 0, 0, 0.01, 0, 0, 0, 0.01], {"xx": 1}, 5, [])


def mutate_reply(kind: str, reply: wire.LocalizeReply, rng: np.random.Generator) -> tuple[bytes, str, bool | None]:
    """A reply frame of ``kind`` (one of :data:`REPLY_MUTATIONS`) made from ``reply``, what was
    done, and whether the contract refuses it."""
    frame = wire.encode_reply(reply)
    if kind in STRUCTURED:
        return structured(kind, frame, rng)
    if kind == "random_bytes":
        return rng.bytes(int(rng.integers(0, 512))), "random bytes", True
    if kind == "truncated":
        cut = int(rng.integers(0, len(frame)))
        return frame[:cut], f"cut at {cut} of {len(frame)}", True
    if kind == "wrong_kind":
        code = pick(rng, (0, 1, 3, 4, 5, 6, 7, 0xFFFF))
        return wire.PREFIX.pack(wire.MAGIC, wire.VERSION, code, wire.PREFIX.unpack_from(frame)[3]) + \
            frame[wire.PREFIX.size:], f"kind {code}", True
    code, header, payload = split_frame(frame)
    if kind == "bad_covariance":
        value = COVARIANCES[int(rng.integers(len(COVARIANCES)))]
        return join_frame(code, replaced(header, ("covariance",), value), payload), f"covariance={show(value)}", True
    if kind == "ok_without_pose":
        choice = pick(rng, ("pose null", "score null", "both null", "pose left out", "score left out", "pose {}",
                             "pose without yaw", "score a string"))
        edits = {"pose null": {"pose": None}, "score null": {"score": None}, "both null": {"pose": None, "score": None},
                 "pose {}": {"pose": {}}, "pose without yaw": {"pose": {"x": 1.0, "y": 2.0}},
                 "score a string": {"score": "high"}}
        out = {**header, **edits.get(choice, {})}
        if choice.endswith("left out"):
            del out[choice.split()[0]]
        refused = True if choice in ("pose {}", "pose without yaw", "score a string") else None
        return join_frame(code, out, payload), f"status ok, {choice}", refused
    if kind == "valid":
        return frame, "valid", False
    raise ValueError(f"unknown reply mutation {kind!r}; one of {', '.join(REPLY_MUTATIONS)}")


def unsafe(reply: wire.LocalizeReply) -> str | None:
    """What in a decoded reply a robot could not safely use (a non-finite pose, a covariance that
    is not finite, symmetric, positive semi-definite), or None."""
    try:
        if reply.pose is not None and not all(math.isfinite(v) for v in reply.pose):
            return f"pose {reply.pose}"
        if reply.score is not None and not 0.0 <= reply.score <= 1.0:
            return f"score {reply.score}"
        if reply.covariance is not None:
            c = np.asarray(reply.covariance, np.float64)
            if c.shape != (3, 3) or not np.all(np.isfinite(c)):
                return "covariance not 3 x 3 finite"
            scale = max(float(np.abs(c).max()), 1e-12)
            if float(np.abs(c - c.T).max()) > 1e-6 * scale:
                return "covariance not symmetric"
            if float(np.linalg.eigvalsh(0.5 * (c + c.T)).min()) < -1e-6 * scale:
                return "covariance not positive semi-definite"
    except Exception as error:
        return f"{type(error).__name__} reading it: {error}"
    return None


def run_reply_fuzz(session, fleet: str, db: MapDatabase, *, count: int, seed: int = 0, in_flight: int = 16,
                   timeout_s: float = 2.0, only: str | None = None) -> dict:
    """A hostile queryable on ``<fleet>-replies`` answers ``count`` valid requests of a
    :class:`~fleet.client.LocalizationClient` with replies made by :data:`REPLY_MUTATIONS`; the report.

    The client must return a reply every time, within its timeout, without raising: decoded,
    or ``bad_reply`` / ``bad_request`` for one it cannot read (never ``no_reply``: every request
    was answered), and never one that the contract refuses as if it were fine.
    """
    from fleet.client import REPLY_MARGIN_S, LocalizationClient

    hostile = f"{fleet}-replies"
    rng = np.random.default_rng([seed, 0x7e9])
    planned: dict[int, bytes] = {}
    queries, server_errors = Counter(), []

    def on_query(query) -> None:
        try:
            _, header, _ = split_frame(query.payload.to_bytes())  # the client's own, valid request
            data = planned[int(header["seq"])]
        except Exception as error:  # a bug of this fuzzer, not of the client: counted apart
            server_errors.append(f"{type(error).__name__}: {error}")
            data = b""
        queries["answered"] += 1
        with query:
            query.reply(query.key_expr, data)

    queryable = session.declare_queryable(net.localize_key(hostile, "*"), on_query)
    client = LocalizationClient("fuzz-client", fleet=hostile, session=session)
    hang_s = timeout_s + REPLY_MARGIN_S + 3.0
    slots = threading.Semaphore(in_flight)
    jobs = []
    started = time.perf_counter()
    try:
        for i in range(count):
            kind = only or REPLY_MUTATIONS[int(rng.integers(len(REPLY_MUTATIONS)))]
            request = dataclasses.replace(valid_request(db, rng, i), deadline_ns=time.time_ns() + int(timeout_s * 1e9))
            reply_rng = np.random.default_rng([seed, i])
            data, what, contract_refuses = mutate_reply(kind, valid_reply(request, reply_rng), reply_rng)
            planned[i] = data
            job = {"kind": kind, "what": what, "refused": contract_refuses, "data": data, "replies": [],
                   "done": threading.Event(), "raised": None}

            def on_reply(answer, job=job):
                job.setdefault("returned_s", time.perf_counter() - job["sent"])
                job["replies"].append(answer)
                if not job["done"].is_set():
                    job["done"].set()
                    slots.release()

            slots.acquire(timeout=hang_s)  # a slot that never comes back is a hang, counted below
            job["sent"] = time.perf_counter()
            try:
                client.localize_async(request, on_reply, timeout_s=timeout_s)
            except Exception as error:
                job["raised"] = f"{type(error).__name__}: {error}"
                slots.release()
            jobs.append(job)
        for job in jobs:
            job["done"].wait(max(0.0, job["sent"] + hang_s - time.perf_counter()))
    finally:
        client.close()
        queryable.undeclare()
    per_kind: dict[str, dict] = {k: {"sent": 0, "returned": Counter(), "raised": 0, "hung": 0, "escaped_here": 0,
                                     "problems": 0} for k in REPLY_MUTATIONS}
    totals, problems, examples = Counter(), [], {}
    for job in jobs:
        row, kind, what = per_kind[job["kind"]], job["kind"], job["what"]
        row["sent"] += 1
        decode_started = time.perf_counter()
        _, error = decode_here(job["data"], wire.decode_reply)
        decode_s = time.perf_counter() - decode_started
        broken = []
        if error not in (None, "WireError"):
            row["escaped_here"] += 1
            broken.append(("escaped_here", f"{error} escaped this side's decode_reply"))
        if decode_s > SLOW_S:  # the client's decoder is the same, on the Zenoh thread of every robot's replies
            broken.append(("slow_decode", f"decode_reply took {decode_s * 1e3:,.0f} ms"))
        if job["raised"]:
            row["raised"] += 1
            broken.append(("raised", f"the client raised {job['raised']}"))
        elif not job["replies"]:
            row["hung"] += 1
            broken.append(("hung", f"no answer within {hang_s:g} s"))
        else:
            answer = job["replies"][0]
            if not isinstance(answer, wire.LocalizeReply):
                row["raised"] += 1
                broken.append(("raised", f"the client handed on a {type(answer).__name__}"))
            else:
                status = answer.status
                row["returned"][status] += 1
                if len(job["replies"]) > 1:
                    broken.append(("answered_twice", f"on_reply called {len(job['replies'])} times"))
                if status == "no_reply":
                    broken.append(("no_reply", "no_reply, though the reply came"))
                elif job["refused"] is True and status not in UNREADABLE:
                    broken.append(("accepted_bad", f"returned {status} from a reply the contract refuses"))
                elif kind in ("valid", "extra_fields") and status != "ok":
                    broken.append(("good_refused", f"{status} for a valid reply: {answer.reason[:80]}"))
                harm = unsafe(answer) if status not in UNREADABLE + ("no_reply",) else None
                if harm:
                    broken.append(("unsafe", f"returned {status} with {harm}"))
        if broken:
            row["problems"] += 1
            problems.append(f"{kind} [{what}]: " + "; ".join(text for _, text in broken))
        for rule, _ in broken:
            totals[rule] += 1
            examples.setdefault(rule, []).append(problems[-1])
    returned = Counter()
    for row in per_kind.values():
        returned.update(row["returned"])
        row["returned"] = dict(row["returned"])
    slowest = max((job for job in jobs if "returned_s" in job), key=lambda job: job["returned_s"], default=None)
    return {"sent": len(jobs), "seconds": time.perf_counter() - started, "queries_answered": queries["answered"],
            "slowest_ms": 0.0 if slowest is None else round(slowest["returned_s"] * 1e3, 3),
            "slowest": "" if slowest is None else f"{slowest['kind']} [{slowest['what']}]",
            "returned_per_status": dict(returned), "raised": totals.get("raised", 0), "hung": totals.get("hung", 0),
            "per_mutation": {k: v for k, v in per_kind.items() if v["sent"]}, "problems_per_rule": dict(totals),
            "examples_per_rule": {r: e[:8] for r, e in examples.items()},
            "server_errors": len(server_errors), "first_server_errors": server_errors[:5],
            "problems": len(problems) + len(server_errors), "first_problems": problems[:20]}
