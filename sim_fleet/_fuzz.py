"""``vgm fuzz``: hostile requests against a live scheduler and worker, and hostile replies to a client.

Each message is made from one valid request by one of the mutations in
:data:`MUTATIONS` and sent like a robot's request. The first twelve break the
frame (random, cut, flipped, oversized bytes, a wrong prefix, NaN, broken arrays,
an unknown map, edges off the cylinder). The others change the header JSON with
its structure in mind, one field at a time, writing raw JSON text where
``json.dumps`` cannot (:class:`Raw`, :class:`Pairs`): nesting thousands of levels
deep, numbers that overflow a double or an int64 or underflow to zero, a value of
the wrong type, a key twice, non-ASCII text, lone surrogates and invalid UTF-8,
unknown extra fields, a field left out, and bad array descriptions (dtype,
shape, offset, overlapping arrays).

The rules every answer is held to:

* every message gets an answer (a reply frame that this side's decoder reads);
* a message this side's decoder refuses, or the protocol's contract refuses (what
  each mutation knows it broke), is never answered ``ok``;
* a ``valid`` message, and a valid one with extra unknown fields, is answered ``ok`` (or
  ``overloaded``, which is true of a saturated worker, and which the table shows);
* a message this side's decoder accepts whose window lies on a template of the map
  is never answered ``worker_failed``, ``internal_error`` or not at all
  (``valid_failed``: a bad batch-mate must not take it down);
* this side's decoder raises nothing but ``WireError`` (``escaped_here``).

Then the other direction, "replies to clients" (:func:`run_reply_fuzz`): a
hostile queryable in this process answers a :class:`fleet.client.LocalizationClient`'s
valid requests with replies mutated by :data:`REPLY_MUTATIONS`; the client must hand
back a reply every time, without raising or hanging, and an unreadable one as
``bad_reply``.

The report counts messages per mutation and replies per status. This module runs the requests
and the command; the mutations are in ``_fuzz_mutations`` (the contract they are judged by in
``_fuzz_contract``, the raw JSON they write in ``_fuzz_json``), the reply run in ``_fuzz_replies``.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from fleet import net, wire
from fleet.mapdb import MapDatabase, open_map

from ._fuzz_contract import decode_here
from ._fuzz_mutations import MUTATIONS, ROBOTS, WEIGHTS, mutate_described, valid_request
from ._fuzz_replies import run_reply_fuzz

# What must answer a message narrowed to a window on a template of the map, if anything but
# these: a worker that failed on it (or on a batch-mate), or nothing at all.
FAILED = ("worker_failed", "internal_error", "no_reply", "lost")


def _on_a_template(request, db: MapDatabase) -> bool:
    """True when ``request`` is for ``db``, narrowed to a window that holds one of its templates."""
    window = getattr(request, "window", None)
    if window is None or request.map_id != db.map_id:
        return False
    try:
        return bool(window.template_mask(db.positions).any())
    except Exception:
        return False


# --- the request run -----------------------------------------------------------------------------


def run_fuzz(session, fleet: str, db: MapDatabase, *, count: int, seed: int = 0, in_flight: int = 64,
             timeout_s: float = 10.0, progress: bool = False, only: str | None = None, stop=None) -> dict:
    """Sends ``count`` messages (kinds drawn by :data:`WEIGHTS`, seeded) with at most ``in_flight``
    outstanding (``only``: every message of that kind); the report. ``stop`` (an event), once set,
    ends the sending early; the report covers the messages sent."""
    import zenoh

    rng = np.random.default_rng(seed)
    slots = threading.Semaphore(in_flight)
    lock = threading.Lock()
    sent, statuses, per_kind, rules = Counter(), Counter(), Counter(), Counter()
    escaped, problems, examples = Counter(), [], {}
    answered = [0]
    started = time.perf_counter()
    for i in range(count):
        if stop is not None and stop.is_set():
            count = i
            break
        kind = only or MUTATIONS[int(rng.choice(len(MUTATIONS), p=WEIGHTS))]
        payload, what, contract_refuses = mutate_described(kind, valid_request(db, rng, i), rng)
        decoded, error = decode_here(payload)
        if error not in (None, "WireError"):
            escaped[f"{kind}/{error}"] += 1
            rules["escaped_here"] += 1
            problems.append(f"{kind} [{what}]: {error} escaped this side's decoder")
            examples.setdefault("escaped_here", []).append(problems[-1])
        must_fail = decoded is None or contract_refuses is True or kind in ("unknown_map", "edges_off_the_cylinder")
        must_ok = kind == "valid" or (kind == "extra_fields" and decoded is not None)
        must_not_fail = decoded is not None and _on_a_template(decoded, db)
        got: list = []

        def on_reply(reply, got=got):
            if reply.ok is not None and not got:
                got.append(reply.ok.payload.to_bytes())

        def on_done(got=got, kind=kind, what=what, must_fail=must_fail, must_ok=must_ok, must_not_fail=must_not_fail):
            broken = []
            try:  # the whole reply: the service must never send one its own clients refuse
                status = wire.decode_reply(got[0]).status if got else "lost"
            except Exception as error:
                status = "unreadable"
                broken.append(("unreadable_reply", f"unreadable reply: {str(error)[:80]}"))
            if status == "lost":
                broken.append(("lost", "lost"))
            if status == "ok" and must_fail:
                broken.append(("ok_although_refused", "ok although refused"))
            # A valid request is answered ok, or overloaded: the worker's true answer when it could not
            # match it in time (counted under valid/overloaded, not a problem).
            if must_ok and status not in ("ok", "overloaded"):
                broken.append(("valid_not_ok", f"{status}, not ok"))
            if must_not_fail and status in FAILED:
                broken.append(("valid_failed", f"{status}: a valid request failed"))
            with lock:
                statuses[status] += 1
                per_kind[(kind, status)] += 1
                answered[0] += status != "lost"
                if broken:
                    problems.append(f"{kind} [{what}]: " + "; ".join(text for _, text in broken))
                for rule, text in broken:
                    rules[rule] += 1
                    examples.setdefault(rule, []).append(problems[-1])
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
            "valid_failed": rules.get("valid_failed", 0), "escaped_here": dict(escaped),
            "problems_per_rule": dict(rules), "examples_per_rule": {r: e[:8] for r, e in examples.items()},
            "problems": len(problems), "first_problems": problems[:20]}


# --- the command ---------------------------------------------------------------------------------


def _statuses(counts: dict) -> str:
    return ", ".join(f"{s} {n:,}" for s, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))) or "-"


def table(report: dict) -> str:
    """The request run's report as a Markdown table, one row per mutation (as in docs/reliability.md)."""
    rows = ["| mutation | sent | answered | status of the answers |", "|---|---:|---:|---|"]
    for kind in MUTATIONS:
        sent = report["sent_per_mutation"].get(kind, 0)
        got = {k.split("/", 1)[1]: n for k, n in report["per_mutation_and_status"].items()
               if k.split("/", 1)[0] == kind}
        rows.append(f"| {kind} | {sent:,} | {sum(n for s, n in got.items() if s != 'lost'):,} | {_statuses(got)} |")
    rows.append(f"| **all** | **{report['messages']:,}** | **{report['messages'] - report['lost']:,}** | "
                f"**{report['lost']:,} lost, {report['problems']:,} problems, {report['valid_failed']:,} valid "
                f"requests failed** |")
    return "\n".join(rows)


def reply_table(report: dict) -> str:
    """The reply run's report as a Markdown table, one row per reply mutation."""
    rows = ["| reply mutation | sent | returned | statuses the client returned | raised | hung | problems |",
            "|---|---:|---:|---|---:|---:|---:|"]
    for kind, row in report["per_mutation"].items():
        rows.append(f"| {kind} | {row['sent']:,} | {sum(row['returned'].values()):,} | {_statuses(row['returned'])} | "
                    f"{row['raised']:,} | {row['hung']:,} | {row['problems']:,} |")
    rows.append(f"| **all** | **{report['sent']:,}** | **{sum(report['returned_per_status'].values()):,}** | "
                f"{_statuses(report['returned_per_status'])} | **{report['raised']:,}** | **{report['hung']:,}** | "
                f"**{report['problems']:,}** |")
    return "\n".join(rows)


def main(map_dir: Path, *, count: int, out: Path | None, seed: int = 0, device: str = "cpu") -> int:
    """Starts a scheduler and a worker, fuzzes them, checks they survived, then fuzzes a client
    with hostile replies; prints the tables and returns 1 on any problem."""
    from ._services import Service
    from ._stopping import stop_on_signals

    db = open_map(map_dir)
    # SIGINT or SIGTERM ends the sending; the answers still out come back, the service stops in
    # order, and the report of what was sent is written, marked interrupted.
    with stop_on_signals() as stop, Service([db.path], workers=1, device=device, fleet="fuzz") as service:
        report = run_fuzz(service.session, "fuzz", db, count=count, seed=seed, progress=True, stop=stop)
        alive = {f"pid {p.pid}": p.poll() is None for p in service.procs}
        check = run_fuzz(service.session, "fuzz", db, count=0 if stop.is_set() else 20, seed=seed + 1, only="valid")
        replies = run_reply_fuzz(service.session, "fuzz", db, count=0 if stop.is_set() else max(200, count // 20),
                                 seed=seed)
    report["interrupted"] = stop.is_set()
    report["processes_alive_after"] = alive
    report["valid_after"] = check["per_mutation_and_status"].get("valid/ok", 0)
    report["replies_to_clients"] = replies
    failed = report["problems"] or replies["problems"] or not all(alive.values()) or (
        report["valid_after"] < 20 and not stop.is_set())
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(table(report))
    print()
    print(f"{report['messages']:,} messages in {report['seconds']:.0f} s ({report['per_second']:.0f}/s): "
          f"{'interrupted; ' if stop.is_set() else ''}lost {report['lost']}; "
          f"problems {report['problems']} {report['problems_per_rule']}; valid requests failed "
          f"{report['valid_failed']}; escaped this side's decoder {sum(report['escaped_here'].values())}; "
          f"processes alive {all(alive.values())}; valid requests after it: {report['valid_after']} ok")
    for rule, shown in report["examples_per_rule"].items():
        print(f"  {rule}: " + " | ".join(shown[:3]))
    print()
    print("Replies to clients:")
    print(reply_table(replies))
    print(f"{replies['sent']:,} replies in {replies['seconds']:.0f} s: problems {replies['problems']} "
          f"{replies['problems_per_rule']}")
    for rule, shown in replies["examples_per_rule"].items():
        print(f"  {rule}: " + " | ".join(shown[:3]))
    if stop.is_set():
        return stop.exit_code
    return 1 if failed else 0
