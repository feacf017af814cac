"""The in-process families of ``vgm fuzz``: each hostile input fed to its decoder (or the robot's
source and agent) with its time and memory measured, every family in a child process of its own.

A family (:class:`Family`) makes one :class:`Case` at a time (the input, what was done to it, and
whether the contract refuses it) and feeds it to the code that reads such input in the product:
the agent's sources and loop for camera frames and ROS 2 messages, ``fleet.logs`` and ``vgm
play`` for MCAP logs, ``load_config`` for TOML, ``open_map`` for map folders. The child
(:func:`_child`) measures each feed alone (:func:`measure`): wall time (``perf_counter``), the
peak of what Python and numpy allocated (``tracemalloc``) and the growth of the process's peak
resident memory (``VmHWM``, reset before each message through ``/proc/self/clear_refs``, which
also sees what C libraries allocate). A bomb that really allocates gigabytes meets the child's
address-space limit (its size after set-up plus :data:`MEMORY_HEADROOM_BYTES`) and raises
``MemoryError`` there, an escape; a message that takes longer than the timeout is a hang: the
parent kills the child and starts another at the next message (each message's input is drawn
from its own seed, so the sequence goes on unchanged). The parent (:func:`run_family`) tallies
every outcome (:class:`Tally`).

What counts against a family (its ``problems``): an **escape** (an exception other than the
decoder's own error type, or a child that died), a **hang**, an input the contract refuses but
the code accepted or a result nobody could use (**accepted_bad**: :class:`Harm`), a valid input
refused (**valid_refused**), a message over :data:`SLOW_S` (**slow**) or over its memory budget
(**over_memory**: :func:`memory_budget`), a message after which the family could not be reset to
go on (**left_broken**: its process is replaced). A refusal whose reason says a catch-all caught
an unexpected exception (``internal error``) is an escape too: the process lived, but the
decoder let something other than its own error out.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Callable

import numpy as np

# A message that takes longer than this is a hang: the child is killed. A real message of any
# family is read in milliseconds; a far stamp that steps the filter 0.1 s at a time for hours
# would take hours.
MESSAGE_TIMEOUT_S = 10.0
# A message that takes longer than this stalls the robot's loop (odometry comes at 50 Hz):
# slow, a problem, though it ended.
SLOW_S = 2.0
# What one message may add to the child's address space before an allocation fails: a bomb
# that asks for gigabytes raises MemoryError (an escape) instead of taking the machine's memory.
MEMORY_HEADROOM_BYTES = 2 << 30
# The memory budget of one message: this floor (a frame's edge query, a small log's replay) plus
# this multiple of its input (a JPEG decodes to about ten times its bytes, BGR to thirty).
MEMORY_FLOOR_BYTES = 64 << 20
MEMORY_FACTOR = 64
# The family's set-up (imports, a Zenoh session, a map) before its first message.
SETUP_TIMEOUT_S = 180.0
# Refusal reasons kept per family (the rest counted as "other"), and the characters of each.
REASON_CLASSES = 12
REASON_CHARS = 90
# Examples kept per rule, and distinct labels (reasons, errors) counted before the rest are "other".
EXAMPLES = 8
MAX_LABELS = 200
# A refusal that says a catch-all caught an unexpected exception (the process lives on, but the
# decoder let something other than its own error out): an escape all the same.
CAUGHT_BUG = re.compile(r"\binternal[ _]error\b", re.IGNORECASE)

# Each family's module (imported in the child only: each needs its own heavy libraries).
FAMILY_MODULES = {"streams": "_fuzz_streams", "ros2": "_fuzz_ros2", "logs": "_fuzz_logs", "config": "_fuzz_files",
                  "maps": "_fuzz_files"}
DIRECT_FAMILIES = tuple(FAMILY_MODULES)
# The folder that holds the packages: a child imports the same code as its parent.
_SOURCE_ROOT = str(Path(__file__).resolve().parents[1])


@dataclass
class Case:
    """One hostile input: ``data`` as its family feeds it, ``what`` was done (for the report), whether
    the contract refuses it (True; False: it is valid; None: not decided here) and its size in bytes."""

    kind: str
    what: str
    data: Any
    refused: bool | None
    size: int


class Harm(Exception):
    """Raised by a family's feed when the code accepted an input into something no receiver can use
    (a filter turned NaN, a camera of 40,000 px): counted as ``accepted_bad``, with this text."""


@dataclass(frozen=True)
class Family:
    """An in-process family: ``open(options)`` makes its context in the child (a session, a robot, a
    map), ``make(kind, rng, context)`` a :class:`Case` of mutation ``kind``, ``feed(case, context)``
    reads it as the product does and returns None (accepted) or the reason it was refused; it may
    also raise one of ``own_errors(context)`` (refused) or :class:`Harm`. ``reset(context)`` runs
    after each message, unmeasured (a robot's calibration put back); ``close`` at the end."""

    name: str
    mutations: tuple[str, ...]
    open: Callable[[dict], Any]
    make: Callable[[str, np.random.Generator, Any], Case]
    feed: Callable[[Case, Any], str | None]
    own_errors: Callable[[Any], tuple[type, ...]]
    reset: Callable[[Any], None] = lambda context: None
    close: Callable[[Any], None] = lambda context: None


def family(name: str) -> Family:
    """The family ``name`` (one of :data:`DIRECT_FAMILIES`, or ``module:name`` for one of another
    module's ``FAMILIES``), its module imported."""
    if ":" in name:
        module, _, key = name.partition(":")
        return importlib.import_module(module).FAMILIES[key]
    if name not in FAMILY_MODULES:
        raise ValueError(f"unknown fuzz family {name!r}; one of {', '.join(DIRECT_FAMILIES)}")
    return importlib.import_module(f"{__package__}.{FAMILY_MODULES[name]}").FAMILIES[name]


def memory_budget(size: int) -> int:
    """The bytes one message of ``size`` bytes may allocate (:data:`MEMORY_FLOOR_BYTES` plus
    :data:`MEMORY_FACTOR` times its size)."""
    return MEMORY_FLOOR_BYTES + MEMORY_FACTOR * max(int(size), 0)


# --- the measurement -----------------------------------------------------------------------------


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _reset_peak_rss() -> int:
    """Resets this process's peak resident memory to its present one (Linux 4.0+); that size in bytes."""
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
    except OSError:  # not Linux, or not allowed: the peak then covers the whole run so far
        pass
    return _status_kb("VmRSS:") * 1024


def measure(call: Callable[[], Any]) -> dict:
    """Runs ``call()`` once: ``{"value", "error" (the exception or None), "seconds", "peak_bytes"
    (Python and numpy allocations, tracemalloc's peak above what was held before), "rss_bytes"
    (the growth of peak resident memory)}``. tracemalloc must be tracing."""
    rss_before = _reset_peak_rss()
    tracemalloc.reset_peak()
    held = tracemalloc.get_traced_memory()[0]
    value, error = None, None
    started = time.perf_counter()
    try:
        value = call()
    except Exception as raised:  # MemoryError and RecursionError too: judged by the caller
        error = raised
    seconds = time.perf_counter() - started
    peak = tracemalloc.get_traced_memory()[1] - held
    return {"value": value, "error": error, "seconds": seconds, "peak_bytes": max(peak, 0),
            "rss_bytes": max(_status_kb("VmHWM:") * 1024 - rss_before, 0)}


def judged(case: Case, result: dict, own_errors: tuple[type, ...]) -> dict:
    """What a measured feed of ``case`` came to: ``outcome`` (``returned``, ``refused`` or
    ``escaped``), the error's type and the reason, and the problem rule it breaks, if any."""
    error, value = result["error"], result["value"]
    out = {"seconds": result["seconds"], "peak_bytes": result["peak_bytes"], "rss_bytes": result["rss_bytes"],
           "error": None, "reason": None, "problem": None}
    if isinstance(error, Harm):
        out.update(outcome="returned", reason=str(error), problem="accepted_bad")
    elif error is not None and isinstance(error, own_errors):
        out.update(outcome="refused", error=type(error).__name__, reason=str(error))
    elif error is not None:
        where = traceback.extract_tb(error.__traceback__)[-1]
        out.update(outcome="escaped", error=type(error).__name__, problem="escape",
                   reason=f"{str(error)[:200]} (at {os.path.basename(where.filename)}:{where.lineno})")
    elif value is not None and CAUGHT_BUG.search(str(value)):  # refused, but only by a catch-all
        out.update(outcome="escaped", error="caught", problem="escape", reason=str(value))
    elif value is not None:
        out.update(outcome="refused", reason=str(value))
    else:
        out.update(outcome="returned")
    if out["problem"] is None:
        if out["outcome"] == "returned" and case.refused is True:
            out.update(problem="accepted_bad", reason="accepted, though the contract refuses it")
        elif out["outcome"] == "refused" and case.refused is False:
            out["problem"] = "valid_refused"
        elif out["seconds"] > SLOW_S:
            out["problem"] = "slow"
        elif max(out["peak_bytes"], out["rss_bytes"]) > memory_budget(case.size):
            out["problem"] = "over_memory"
    return out


# --- the child -----------------------------------------------------------------------------------


def _limit_address_space(headroom: int) -> int:
    """Caps this process's address space at its present size plus ``headroom``; the cap in bytes."""
    limit = _status_kb("VmSize:") * 1024 + headroom
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    return limit


def _child(conn, name: str, options: dict, seed: int, start: int, count: int, only: str | None, cycle: bool,
           headroom: int) -> None:
    """The child of :func:`run_family`: sets ``name`` up, then feeds messages ``start`` .. ``count - 1``,
    reporting each to ``conn`` before (``start``) and after (``done``) it is fed."""
    logging.disable(logging.CRITICAL)  # the product logs each refusal; the report counts them
    warnings.simplefilter("ignore")
    try:
        began = time.perf_counter()
        fam = family(name)
        context = fam.open(options)
        own = fam.own_errors(context)
        limit = _limit_address_space(headroom)
        tracemalloc.start()
        conn.send(("ready", {"setup_s": time.perf_counter() - began, "address_space_limit_bytes": limit}))
    except Exception:
        conn.send(("setup_failed", traceback.format_exc()[-2000:]))
        return
    try:
        for i in range(start, count):
            rng = np.random.default_rng([seed, i])
            drawn = int(rng.integers(len(fam.mutations)))
            kind = only or fam.mutations[i % len(fam.mutations) if cycle else drawn]
            case = fam.make(kind, rng, context)
            conn.send(("start", i, kind, case.what, case.size))
            outcome = judged(case, measure(lambda: fam.feed(case, context)), own)
            conn.send(("done", i, outcome))
            try:
                fam.reset(context)
            except Exception as error:  # the message left the family unusable: a fresh process goes on
                conn.send(("broken", i, f"{type(error).__name__}: {str(error)[:300]}"))
                return
    finally:
        fam.close(context)
    conn.send(("end",))


def child_main(argv: list[str]) -> None:
    """``python -m sim_fleet._fuzz_measure FD ARGS``: :func:`_child` writing to the pipe ``FD``,
    its arguments the JSON ``ARGS``."""
    conn = Connection(int(argv[0]), readable=False)
    try:
        _child(conn, **json.loads(argv[1]))
    finally:
        conn.close()


def _start_child(args: dict, log) -> tuple[subprocess.Popen, Connection]:
    """A child process running :func:`child_main` with ``args``, its stderr to ``log``; the
    process and the end of its pipe that this side reads. A fresh interpreter (not a fork: the
    parent holds Zenoh's threads), importing the same code as this one."""
    read, write = os.pipe()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (_SOURCE_ROOT, os.environ.get("PYTHONPATH")))))
    try:
        # In its own process group: a terminal's Ctrl-C reaches the run, which stops after the message
        # in progress, not the child in the middle of it.
        child = subprocess.Popen([sys.executable, "-m", __name__, str(write), json.dumps(args)], pass_fds=(write,),
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log, env=env,
                                 process_group=0)
    finally:
        os.close(write)
    return child, Connection(read, writable=False)


# --- the parent ----------------------------------------------------------------------------------


def reason_class(text: str) -> str:
    """A refusal's reason without what differs from one message to the next (numbers, paths, long
    quoted values), so that reasons count by kind."""
    text = str(text).splitlines()[0] if str(text) else ""
    text = re.sub(r"(?<![\w/])(?:/[\w.\-+]+){2,}/?", "<path>", text)
    text = re.sub(r"\bb'(?:[^'\\]|\\.)*'|\bb\"(?:[^\"\\]|\\.)*\"", "b'...'", text)  # bytes seen (a magic)
    text = re.sub(r"(?<!\w)'[^']{24,}'(?!\w)|(?<!\w)\"[^\"]{24,}\"(?!\w)", "'...'", text)
    text = re.sub(r"(?<![\w.])[-+]?(?:\d[\d_]*(?:\.\d*)?|\.\d+)(?:e[-+]?\d+)?", "#", text, flags=re.I)
    return text[:REASON_CHARS]


def count_bounded(counts: Counter, label: str, limit: int = MAX_LABELS) -> None:
    """Counts ``label`` in ``counts``; once ``limit`` labels are there, a new one counts as ``other``
    (a report's size stays bounded whatever the messages said)."""
    counts[label if label in counts or len(counts) < limit else "other"] += 1


def note_problems(broken: list[tuple[str, str]], label: str, problems: list[str], rules: Counter,
                  examples: dict[str, list[str]]) -> None:
    """Records a message's broken rules (``(rule, what)`` pairs): one line in ``problems``, each rule
    counted in ``rules`` with the line among its ``examples``."""
    if not broken:
        return
    problems.append(f"{label}: " + "; ".join(text for _, text in broken))
    for rule, _ in broken:
        rules[rule] += 1
        examples.setdefault(rule, []).append(problems[-1])


class Tally:
    """The counts of one family: per mutation and in all, by outcome, reason class and problem rule,
    and the slowest and largest message."""

    def __init__(self, name: str, mutations: tuple[str, ...]):
        self.name, self.mutations = name, mutations
        self.rows = {kind: Counter() for kind in mutations}
        self.reasons: Counter = Counter()
        self.escapes: Counter = Counter()
        self.rules: Counter = Counter()
        self.examples: dict[str, list[str]] = {}
        self.slowest = {kind: (0.0, "") for kind in mutations}
        self.largest = {kind: (0, "") for kind in mutations}
        self.largest_rss = 0
        self.notes: list[str] = []

    def add(self, kind: str, what: str, outcome: dict) -> None:
        row = self.rows.setdefault(kind, Counter())
        row["sent"] += 1
        row[outcome["outcome"]] += 1
        label = f"{kind} [{what}]"
        if outcome["outcome"] == "refused":
            reason = reason_class(outcome["reason"] or outcome["error"] or "")
            count_bounded(self.reasons, reason)
        if outcome["outcome"] in ("escaped", "hung", "died"):
            self.escapes[f"{kind}/{outcome['error'] or outcome['outcome']}"] += 1
        rule = outcome.get("problem")
        if rule:
            row["problems"] += 1
            self.rules[rule] += 1
            shown = f"{label}: " + " ".join(filter(None, (outcome["outcome"], outcome["error"], outcome["reason"])))
            self.examples.setdefault(rule, [])
            if len(self.examples[rule]) < EXAMPLES:
                self.examples[rule].append(shown[:400])
        ms = outcome["seconds"] * 1e3
        if ms > self.slowest.get(kind, (0.0, ""))[0]:
            self.slowest[kind] = (ms, label)
        if outcome["peak_bytes"] > self.largest.get(kind, (0, ""))[0]:
            self.largest[kind] = (outcome["peak_bytes"], label)
        self.largest_rss = max(self.largest_rss, outcome["rss_bytes"])

    def broke(self, reason: str) -> None:
        """The last message left the family's process unusable (its reset raised): a problem of its own."""
        self.rules["left_broken"] += 1
        self.examples.setdefault("left_broken", [])
        if len(self.examples["left_broken"]) < EXAMPLES:
            self.examples["left_broken"].append(f"after message {sum(r['sent'] for r in self.rows.values())}: "
                                                f"{reason}")

    def report(self, seconds: float) -> dict:
        """The family's report (JSON-ready): ``messages``, ``returned`` (accepted), ``refused`` and
        ``refused_by_reason`` (the :data:`REASON_CLASSES` most frequent classes, :func:`reason_class`),
        ``escapes`` and ``escapes_by_error``, ``hangs``, ``problems`` and ``problems_per_rule`` with
        ``examples_per_rule``, ``slowest_ms`` and ``slowest`` (the message), ``largest_bytes`` and
        ``largest`` (tracemalloc's peak), ``largest_rss_bytes`` (the largest growth of peak resident
        memory), and the same counts ``per_mutation``."""
        total = Counter()
        for row in self.rows.values():
            total.update(row)
        slowest = max(self.slowest.values(), default=(0.0, ""))
        largest = max(self.largest.values(), default=(0, ""))
        top = self.reasons.most_common(REASON_CLASSES)
        other = sum(self.reasons.values()) - sum(n for _, n in top)
        return {
            "family": self.name, "messages": total["sent"], "seconds": seconds,
            "returned": total["returned"], "refused": total["refused"],
            "refused_by_reason": dict(top + ([("other", other)] if other else [])),
            "escapes": total["escaped"] + total["died"], "escapes_by_error": dict(self.escapes),
            "hangs": total["hung"], "problems": total["problems"] + self.rules["left_broken"],
            "problems_per_rule": dict(self.rules),
            "examples_per_rule": self.examples,
            "slowest_ms": round(slowest[0], 3), "slowest": slowest[1],
            "largest_bytes": largest[0], "largest": largest[1], "largest_rss_bytes": self.largest_rss,
            "per_mutation": {kind: {**{k: row[k] for k in ("sent", "returned", "refused", "problems")},
                                    "escapes": row["escaped"] + row["died"], "hangs": row["hung"],
                                    "slowest_ms": round(self.slowest.get(kind, (0.0, ""))[0], 3),
                                    "largest_bytes": self.largest.get(kind, (0, ""))[0]}
                             for kind, row in self.rows.items() if row["sent"]},
            "notes": self.notes,
        }


def run_family(name: str, *, count: int, seed: int = 0, options: dict | None = None, only: str | None = None,
               cycle: bool = False, timeout_s: float = MESSAGE_TIMEOUT_S, headroom: int = MEMORY_HEADROOM_BYTES,
               progress: bool = False, stop=None) -> dict:
    """Feeds ``count`` messages of the family ``name`` (mutations drawn per message from ``seed``;
    ``only``: every one of that mutation; ``cycle``: each in turn) in a child process, each message
    measured; the report (see :meth:`Tally.report`).

    A message still running after ``timeout_s`` is a hang and one whose child dies (killed by the
    kernel, a crash in a C library) an escape: the child is replaced and the run goes on with the
    next message. ``stop`` (an event), once set, ends the run after the message in progress."""
    fam = family(name)
    if only is not None and only not in fam.mutations:
        raise ValueError(f"unknown {name} mutation {only!r}; one of {', '.join(fam.mutations)}")
    tally = Tally(name, fam.mutations)
    log = tempfile.TemporaryFile()  # the children's stderr (a decoder's warnings), shown if one dies
    started, i = time.perf_counter(), 0
    while i < count and not (stop is not None and stop.is_set()):
        child, receiver = _start_child({"name": name, "options": options or {}, "seed": seed, "start": i,
                                        "count": count, "only": only, "cycle": cycle, "headroom": headroom}, log)
        pending, deadline = None, time.monotonic() + SETUP_TIMEOUT_S
        try:
            while True:
                if stop is not None and stop.is_set() and pending is None:
                    break
                if not receiver.poll(max(0.0, deadline - time.monotonic())):
                    if pending is None:
                        raise RuntimeError(f"fuzz family {name}: no answer from its process in "
                                           f"{SETUP_TIMEOUT_S:g} s")
                    tally.add(pending[1], pending[2], {"outcome": "hung", "error": None, "problem": "hang",
                                                       "reason": f"still running after {timeout_s:g} s",
                                                       "seconds": timeout_s, "peak_bytes": 0, "rss_bytes": 0})
                    i = pending[0] + 1
                    break
                try:
                    message = receiver.recv()
                except EOFError:  # the child died
                    exit_code = child.wait(10.0)
                    if pending is None:
                        raise RuntimeError(f"fuzz family {name}: its process died (exit {exit_code}): "
                                           f"{_tail(log)}") from None
                    tally.add(pending[1], pending[2], {
                        "outcome": "died", "error": f"exit {exit_code}", "problem": "escape",
                        "reason": "the process died reading it", "seconds": time.monotonic() - pending[3],
                        "peak_bytes": 0, "rss_bytes": 0})
                    i = pending[0] + 1
                    break
                if message[0] == "setup_failed":
                    raise RuntimeError(f"fuzz family {name} could not start: {message[1]}")
                if message[0] == "ready":
                    if not tally.notes:
                        tally.notes.append(f"set up in {message[1]['setup_s']:.1f} s; address space limited to "
                                           f"{message[1]['address_space_limit_bytes'] / 2**30:.1f} GiB")
                    deadline = time.monotonic() + timeout_s
                elif message[0] == "start":
                    pending = (message[1], message[2], message[3], time.monotonic())
                    deadline = time.monotonic() + timeout_s
                elif message[0] == "done":
                    tally.add(pending[1], pending[2], message[2])
                    i, pending = message[1] + 1, None
                    if progress and i % 100 == 0:
                        print(f"\r{name}: {i:,} / {count:,}", end="", flush=True)
                    deadline = time.monotonic() + timeout_s
                elif message[0] == "broken":
                    tally.broke(message[2])
                    break
                elif message[0] == "end":
                    i = count
                    break
        finally:
            receiver.close()
            if child.poll() is None:
                child.kill()
            child.wait(10.0)
    log.close()
    if progress:
        print(f"\r{name}: {i:,} / {count:,}")
    report = tally.report(time.perf_counter() - started)
    report["interrupted"] = i < count
    return report


def _tail(log, chars: int = 2000) -> str:
    log.seek(0, os.SEEK_END)
    log.seek(max(0, log.tell() - chars))
    return log.read().decode("utf-8", "replace")


def _mb(n: int) -> str:
    return f"{n / 2**20:,.1f}" if n >= 2**20 / 10 else f"{n / 2**20:.3f}"


def _reasons(counts: dict, limit: int = 3) -> str:
    shown = [f"{reason} {n:,}" for reason, n in list(counts.items())[:limit]]
    return "; ".join(shown) + (f"; {len(counts) - limit} more" if len(counts) > limit else "") if shown else "-"


def markdown_table(columns: list[str], rows: list[list], align: str = "") -> str:
    """``rows`` (lists of cells) under ``columns`` as a Markdown table; ``align`` says per column
    ``l`` (text) or ``r`` (numbers, aligned right); by default the first is text, the rest numbers."""
    align = align or "l" + "r" * (len(columns) - 1)
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|"]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def bold(cells: list) -> list[str]:
    """A table's total row: every cell but the empty ones in bold."""
    return [f"**{cell}**" if cell != "" else "" for cell in cells]


def family_table(report: dict) -> str:
    """An in-process family's report as a Markdown table, one row per mutation."""
    def cells(row: dict) -> list:
        return [f"{row['sent']:,}", f"{row['returned']:,}", f"{row['refused']:,}", f"{row['escapes']:,}",
                f"{row['hangs']:,}", f"{row['problems']:,}", f"{row['slowest_ms']:,.1f}", _mb(row["largest_bytes"])]

    total = {**report, "sent": report["messages"]}
    return markdown_table(["mutation", "sent", "returned", "refused", "escapes", "hangs", "problems", "slowest ms",
                           "largest MB"],
                          [[kind, *cells(row)] for kind, row in report["per_mutation"].items()]
                          + [bold(["all", *cells(total)])])


def summary_table(reports: list[dict]) -> str:
    """One row per family (live or in process): messages, refused by reason, escapes, hangs, the
    slowest message and the largest allocation (for the live run, the service's peak memory)."""
    rows = []
    for r in reports:
        largest = r.get("largest_text") or (_mb(r["largest_bytes"]) if r.get("largest_bytes") is not None else "-")
        rows.append([r["family"], f"{r['messages']:,}", f"{r['refused']:,}: {_reasons(r['refused_by_reason'])}",
                     f"{r['escapes']:,}", f"{r['hangs']:,}", f"{r['problems']:,}", f"{r['slowest_ms']:,.1f}",
                     largest])
    return markdown_table(["family", "messages", "refused (top reasons)", "escapes", "hangs", "problems",
                           "slowest ms", "largest allocation MB"], rows, align="lrlrrrrl")

if __name__ == "__main__":  # run as a module: the package's own copy does the work (one Harm, one Case)
    from sim_fleet._fuzz_measure import child_main as _main

    _main(sys.argv[1:])
