"""``vgm fuzz``: hostile requests against a live scheduler and worker, hostile replies to a client,
and hostile input to every other decoder, each family's time and memory measured.

Each message is made from one valid request by one of the mutations in
:data:`MUTATIONS` and sent like a robot's request. The first twelve break the
frame (random, cut, flipped, oversized bytes, a wrong prefix, NaN, broken arrays,
an unknown map, edges off the cylinder). The next twelve change the header JSON with
its structure in mind, one field at a time, writing raw JSON text where
``json.dumps`` cannot (:class:`Raw`, :class:`Pairs`): nesting thousands of levels
deep, numbers that overflow a double or an int64 or underflow to zero, a value of
the wrong type, a key twice, non-ASCII text, lone surrogates and invalid UTF-8,
unknown extra fields, a field left out, and bad array descriptions (dtype,
shape, offset, overlapping arrays). The last four bound the work per message
(``_fuzz_bounds``): a header whose depth scan would be quadratic (brackets and an
unterminated string of escaped quotes, 8 to 64 KB), an array whose shape multiplies past
int64 around a zero, finite but absurd values in every numeric field, stamps far ahead of or
behind the clock.

The rules every answer is held to:

* every message gets an answer (a reply frame that this side's decoder reads);
* a message this side's decoder refuses, or the protocol's contract refuses (what
  each mutation knows it broke), is never answered ``ok``;
* a ``valid`` message, and a valid one with extra unknown fields, is answered ``ok`` (or
  ``overloaded``, which is true of a saturated worker, and which the table shows);
* a message this side's decoder accepts whose window lies on a template of the map
  is never answered ``worker_failed``, ``internal_error`` or not at all
  (``valid_failed``: a bad batch-mate must not take it down);
* this side's decoder raises nothing but ``WireError`` (``escaped_here``), and no message is
  answered ``internal_error`` (something the service's checks let through raised there):
  both are escapes; nor does it take longer than ``SLOW_S`` on one message (``slow_decode``: the
  scheduler's decoder is the same, on the thread that routes every robot's requests).

Then the other direction, "replies to clients" (:func:`run_reply_fuzz`): a
hostile queryable in this process answers a :class:`fleet.client.LocalizationClient`'s
valid requests with replies mutated by :data:`REPLY_MUTATIONS`; the client must hand
back a reply every time, without raising or hanging, and an unreadable one as
``bad_reply``.

Then workers that answer the scheduler with hostile replies (:func:`run_worker_fuzz`): two in this
process claim the two halves of a map of their own, so that each request is split between them
and merged; every request must still get exactly one reply that its client reads.

Then the in-process families (``_fuzz_measure``: robot streams, ROS 2 messages, MCAP logs,
configuration files, map folders), each in a child process of its own with every message's time
and allocation measured (:data:`FAMILIES`, ``--families``).

The report counts messages per mutation and replies per status, the reasons of the refusals, the
escapes, the slowest answer of each mutation and the service's peak resident memory (``VmHWM``)
before and after; per in-process family the same with the slowest message and the largest
allocation; and one summary row per family. This module runs the requests and the command; the
mutations are in ``_fuzz_mutations`` and ``_fuzz_bounds`` (the contract they are judged by in
``_fuzz_contract``, the raw JSON they write in ``_fuzz_json``), the reply run in ``_fuzz_replies``,
the in-process families in ``_fuzz_measure`` and the modules it names.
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
from ._fuzz_measure import (DIRECT_FAMILIES, MESSAGE_TIMEOUT_S, SLOW_S, bold, count_bounded, family_table,
                            markdown_table, note_problems, reason_class, run_family, summary_table)
from ._fuzz_mutations import MUTATIONS, ROBOTS, WEIGHTS, mutate_described, valid_request
from ._fuzz_replies import run_reply_fuzz
from ._fuzz_workers import run_worker_fuzz

# What must answer a message narrowed to a window on a template of the map, if anything but
# these: a worker that failed on it (or on a batch-mate), or nothing at all.
FAILED = ("worker_failed", "internal_error", "no_reply", "lost")
# Reason labels kept per mutation (status and the reason without its numbers); the rest are "other".
MAX_REASON_LABELS = 40
REASON_SHOWN = 70  # characters of a reason in the table (the JSON report has them whole)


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
    reasons: dict[str, Counter] = {}
    escapes = Counter()  # messages of each kind that raised past a decoder, here or in the service
    slowest: dict[str, tuple[float, str]] = {}  # kind -> (the slowest answer's ms, what it was)
    slowest_decode: dict[str, tuple[float, str]] = {}  # ... and this side's slowest decode of it
    answered = [0]
    started = time.perf_counter()
    for i in range(count):
        if stop is not None and stop.is_set():
            count = i
            break
        kind = only or MUTATIONS[int(rng.choice(len(MUTATIONS), p=WEIGHTS))]
        payload, what, contract_refuses = mutate_described(kind, valid_request(db, rng, i), rng)
        decode_started = time.perf_counter()
        decoded, error = decode_here(payload)
        decode_ms = (time.perf_counter() - decode_started) * 1e3
        if decode_ms > slowest_decode.get(kind, (-1.0, ""))[0]:
            slowest_decode[kind] = (decode_ms, what)
        if error not in (None, "WireError"):
            escaped[f"{kind}/{error}"] += 1
        with lock:
            note_problems(([("escaped_here", f"{error} escaped this side's decoder")]
                           if error not in (None, "WireError") else [])
                          + ([("slow_decode", f"this side's decoder took {decode_ms:,.0f} ms")]
                             if decode_ms > SLOW_S * 1e3 else []), f"{kind} [{what}]", problems, rules, examples)
        must_fail = decoded is None or contract_refuses is True or kind in ("unknown_map", "edges_off_the_cylinder")
        must_ok = kind == "valid" or (kind == "extra_fields" and decoded is not None)
        must_not_fail = decoded is not None and _on_a_template(decoded, db)
        got: list = []

        def on_reply(reply, got=got):
            if reply.ok is not None and not got:
                got.append(reply.ok.payload.to_bytes())

        def on_done(got=got, kind=kind, what=what, must_fail=must_fail, must_ok=must_ok, must_not_fail=must_not_fail,
                    asked=time.perf_counter(), escaped_here=error not in (None, "WireError")):
            latency_ms = (time.perf_counter() - asked) * 1e3
            broken, reason = [], ""
            try:  # the whole reply: the service must never send one its own clients refuse
                reply = wire.decode_reply(got[0]) if got else None
                status, reason = ("lost", "") if reply is None else (reply.status, reply.reason)
            except Exception as error:
                status = "unreadable"
                broken.append(("unreadable_reply", f"unreadable reply: {str(error)[:80]}"))
            if status == "lost":
                broken.append(("lost", "lost"))
            if status == "internal_error":  # something the service's checks let through raised
                broken.append(("internal_error", f"internal_error: {reason[:160]}"))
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
                escapes[kind] += escaped_here or status == "internal_error"
                if status not in ("ok", "lost"):
                    count_bounded(reasons.setdefault(kind, Counter()),
                                  f"{status}: {reason_class(reason)}" if reason else status, MAX_REASON_LABELS)
                if latency_ms > slowest.get(kind, (-1.0, ""))[0]:
                    slowest[kind] = (latency_ms, what)
                note_problems(broken, f"{kind} [{what}]", problems, rules, examples)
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
            "refused_per_mutation": {k: dict(c.most_common()) for k, c in reasons.items()},
            "slowest_ms_per_mutation": {k: round(ms, 3) for k, (ms, _) in slowest.items()},
            "slowest_per_mutation": {k: w for k, (_, w) in slowest.items()},
            "slowest_decode_ms_per_mutation": {k: round(ms, 3) for k, (ms, _) in slowest_decode.items()},
            "internal_errors": rules.get("internal_error", 0),
            "escapes_per_mutation": {k: n for k, n in escapes.items() if n}, "escapes": sum(escapes.values()),
            "valid_failed": rules.get("valid_failed", 0), "escaped_here": dict(escaped),
            "problems_per_rule": dict(rules), "examples_per_rule": {r: e[:8] for r, e in examples.items()},
            "problems": len(problems), "first_problems": problems[:20]}


# --- the command ---------------------------------------------------------------------------------

# The families of a run: the live ones (requests to the service, replies to a client), then the
# in-process ones (``_fuzz_measure``), each in a child process with its time and memory measured.
LIVE_FAMILIES = ("requests", "replies", "workers")
FAMILIES = LIVE_FAMILIES + DIRECT_FAMILIES


def _statuses(counts: dict) -> str:
    return ", ".join(f"{s} {n:,}" for s, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))) or "-"


def _of_kind(counts: dict, kind: str) -> dict:
    """The entries ``kind/<name>`` of ``counts``, by name."""
    return {k.split("/", 1)[1]: n for k, n in counts.items() if k.split("/", 1)[0] == kind}


def table(report: dict) -> str:
    """The request run's report as a Markdown table, one row per mutation (as in docs/reliability.md):
    the answers by status, the reasons of the refusals (the two most frequent), the escapes and
    the slowest answer."""
    rows = []
    for kind in MUTATIONS:
        got = _of_kind(report["per_mutation_and_status"], kind)
        reasons = report["refused_per_mutation"].get(kind, {})
        top = "; ".join(f"{r[:REASON_SHOWN]} {n:,}" for r, n in list(reasons.items())[:2]) or "-"
        rows.append([kind, f"{report['sent_per_mutation'].get(kind, 0):,}",
                     f"{sum(n for s, n in got.items() if s != 'lost'):,}", _statuses(got), top,
                     f"{report['escapes_per_mutation'].get(kind, 0):,}",
                     f"{report['slowest_ms_per_mutation'].get(kind, 0):,.1f}"])
    slowest = max(report["slowest_ms_per_mutation"].values(), default=0.0)
    rows.append(bold(["all", f"{report['messages']:,}", f"{report['messages'] - report['lost']:,}",
                      f"{report['lost']:,} lost, {report['problems']:,} problems, {report['valid_failed']:,} valid "
                      "requests failed", "", f"{report['escapes']:,}", f"{slowest:,.1f}"]))
    return markdown_table(["mutation", "sent", "answered", "status of the answers", "top reasons refused", "escapes",
                           "slowest ms"], rows, align="lrrllrr")


def reply_table(report: dict) -> str:
    """The reply run's report as a Markdown table, one row per reply mutation."""
    rows = [[kind, f"{row['sent']:,}", f"{sum(row['returned'].values()):,}", _statuses(row["returned"]),
             f"{row['raised']:,}", f"{row['hung']:,}", f"{row['problems']:,}"]
            for kind, row in report["per_mutation"].items()]
    totals = bold(["all", f"{report['sent']:,}", f"{sum(report['returned_per_status'].values()):,}", "",
                   f"{report['raised']:,}", f"{report['hung']:,}", f"{report['problems']:,}"])
    totals[3] = _statuses(report["returned_per_status"])
    return markdown_table(["reply mutation", "sent", "returned", "statuses the client returned", "raised", "hung",
                           "problems"], rows + [totals], align="lrrlrrr")


def peak_rss_kb(procs: dict) -> dict[str, int]:
    """Each live process's peak resident memory (``VmHWM`` of ``/proc/<pid>/status``, kB), by name."""
    peaks = {}
    for name, proc in procs.items():
        try:
            with open(f"/proc/{proc.pid}/status") as status:
                peaks[name] = next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
        except (OSError, StopIteration):  # ended, or not Linux
            continue
    return peaks


def _requests_row(report: dict, rss: dict) -> dict:
    """The request run as one row of the summary table: its refusals (answers other than ok) by
    reason, escapes (this side's and internal_error answers), lost answers as hangs, the slowest
    answer, and the service's peak resident memory before and after it (VmHWM)."""
    reasons = Counter()
    for counts in report["refused_per_mutation"].values():
        reasons.update(counts)
    growth = ", ".join(f"{n} {b / 1024:,.0f} -> {rss['after_kb'].get(n, b) / 1024:,.0f} MB"
                       for n, b in rss["before_kb"].items())
    return {"family": "requests (live)", "messages": report["messages"],
            "refused": sum(reasons.values()), "refused_by_reason": dict(reasons.most_common()),
            "escapes": report["escapes"], "hangs": report["lost"],
            "problems": report["problems"], "slowest_ms": max(report["slowest_ms_per_mutation"].values(), default=0.0),
            "largest_bytes": None, "largest_text": f"peak RSS {growth}" if growth else "-"}


def _replies_row(report: dict) -> dict:
    refused = {status: n for status, n in report["returned_per_status"].items() if status != "ok"}
    escaped = sum(row["escaped_here"] for row in report["per_mutation"].values())
    return {"family": "replies (live)", "messages": report["sent"], "refused": sum(refused.values()),
            "refused_by_reason": refused, "escapes": report["raised"] + escaped, "hangs": report["hung"],
            "problems": report["problems"], "slowest_ms": report.get("slowest_ms", 0.0), "largest_bytes": None}


def _workers_row(report: dict) -> dict:
    refused = Counter(report["refused_by_reason"])
    return {"family": "workers (live)", "messages": report["messages"], "refused": sum(refused.values()),
            "refused_by_reason": dict(refused.most_common()), "escapes": report["problems_per_rule"].get(
                "internal_error", 0), "hangs": report["lost"], "problems": report["problems"],
            "slowest_ms": report["slowest_ms"], "largest_bytes": None}


def main(map_dir: Path, *, count: int, out: Path | None, seed: int = 0, device: str = "cpu",
         families=FAMILIES, family_count: int | None = None, message_timeout_s: float = MESSAGE_TIMEOUT_S,
         config_preset: str | None = None) -> int:
    """Runs ``families`` (default all): starts a scheduler and a worker and fuzzes them with
    ``count`` requests, checks they survived, fuzzes a client with hostile replies and the scheduler
    with hostile workers, then each in-process family with ``family_count`` messages (default
    ``count // 20``, at least 200); prints the tables and returns 1 on any problem."""
    from ._services import Service
    from ._stopping import stop_on_signals

    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown fuzz families {', '.join(unknown)}; the families are {', '.join(FAMILIES)}")
    family_count = max(200, count // 20) if family_count is None else family_count
    db = open_map(map_dir)
    report, rows, failed = {}, [], False
    # SIGINT or SIGTERM ends the sending; the answers still out come back, the service stops in
    # order, and the report of what was sent is written, marked interrupted.
    with stop_on_signals() as stop:
        if any(f in families for f in LIVE_FAMILIES):
            with Service([db.path], workers=1, device=device, fleet="fuzz") as service:
                names = {f"s{i}": p for i, p in enumerate(service.scheduler_procs)}
                names.update({f"w{i}": p for i, p in enumerate(service.worker_procs)})
                rss = {"before_kb": peak_rss_kb(names)}
                if "requests" in families:
                    report = run_fuzz(service.session, "fuzz", db, count=count, seed=seed, progress=True, stop=stop)
                    alive = {f"pid {p.pid}": p.poll() is None for p in service.procs}
                    check = run_fuzz(service.session, "fuzz", db, count=0 if stop.is_set() else 20, seed=seed + 1,
                                     only="valid")
                    report["processes_alive_after"] = alive
                    report["valid_after"] = check["per_mutation_and_status"].get("valid/ok", 0)
                    rss["after_kb"] = peak_rss_kb(names)
                    report["service_peak_rss"] = rss
                    failed |= bool(report["problems"]) or not all(alive.values()) or (
                        report["valid_after"] < 20 and not stop.is_set())
                    rows.append(_requests_row(report, rss))
                if "replies" in families:
                    replies = run_reply_fuzz(service.session, "fuzz", db,
                                             count=0 if stop.is_set() else max(200, count // 20), seed=seed)
                    report["replies_to_clients"] = replies
                    failed |= bool(replies["problems"])
                    rows.append(_replies_row(replies))
                if "workers" in families and not stop.is_set():
                    workers = run_worker_fuzz(service.session, "fuzz", db, count=max(200, count // 20), seed=seed,
                                              stop=stop)
                    report["hostile_workers"] = workers
                    failed |= bool(workers["problems"])
                    rows.append(_workers_row(workers))
        direct = {}
        options = {"map_dir": str(db.path), "config": config_preset}
        for name in (f for f in DIRECT_FAMILIES if f in families):
            if stop.is_set():
                break
            direct[name] = run_family(name, count=family_count, seed=seed, options=options,
                                      timeout_s=message_timeout_s, progress=True, stop=stop)
            failed |= bool(direct[name]["problems"])
            rows.append(direct[name])
    report["interrupted"] = stop.is_set()
    report["families"] = direct
    report["summary"] = rows
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    if "requests" in families:
        print(table(report))
        print()
        print(f"{report['messages']:,} messages in {report['seconds']:.0f} s ({report['per_second']:.0f}/s): "
              f"{'interrupted; ' if stop.is_set() else ''}lost {report['lost']}; "
              f"problems {report['problems']} {report['problems_per_rule']}; valid requests failed "
              f"{report['valid_failed']}; escaped this side's decoder {sum(report['escaped_here'].values())}; "
              f"processes alive {all(report['processes_alive_after'].values())}; valid requests after it: "
              f"{report['valid_after']} ok")
        _print_examples(report["examples_per_rule"])
        print()
    if "replies" in families and "replies_to_clients" in report:
        replies = report["replies_to_clients"]
        print("Replies to clients:")
        print(reply_table(replies))
        print(f"{replies['sent']:,} replies in {replies['seconds']:.0f} s: problems {replies['problems']} "
              f"{replies['problems_per_rule']}")
        _print_examples(replies["examples_per_rule"])
        print()
    if "hostile_workers" in report:
        workers = report["hostile_workers"]
        print(f"Hostile workers ({workers['messages']:,} requests on a map of two shards in "
              f"{workers['seconds']:.0f} s, parts asked {workers['parts_asked']}): "
              f"{_statuses(workers['replies_per_status'])}; lost "
              f"{workers['lost']}; problems {workers['problems']} {workers['problems_per_rule']}")
        _print_examples(workers["examples_per_rule"])
        print()
    for name, family_report in direct.items():
        print(f"In-process family {name} ({family_report['messages']:,} messages in "
              f"{family_report['seconds']:.0f} s; {'; '.join(family_report['notes'])}):")
        print(family_table(family_report))
        _print_examples(family_report["examples_per_rule"])
        print()
    print("Per family:")
    print(summary_table(rows))
    if stop.is_set():
        return stop.exit_code
    return 1 if failed else 0


def _print_examples(examples: dict) -> None:
    for rule, shown in examples.items():
        print(f"  {rule}: " + " | ".join(shown[:3]))
