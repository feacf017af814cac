"""The service's time contract: how long a request is worth working on, and who refuses it when.

A robot's request carries ``deadline_ns``: Unix time after which its answer is useless. Along its
way each side holds it to one contract:

- **The client** (:mod:`fleet.client`) gives a request without a deadline one
  (:func:`deadline_ns_for`), and waits for the answer until the deadline and
  :data:`REPLY_MARGIN_S` more (:func:`listen_s`): the service's own ``deadline_exceeded``
  comes at the deadline, and then travels back.
- **The scheduler** holds the deadline to what it will wait (:func:`budget_s`: at most
  ``max_deadline_ms`` ahead, a skewed clock or an attack), keeps time for one retry where another
  worker could take the request (:func:`attempt_s`), and tells the worker when it gives up on
  the forward: an 8-byte attachment (:func:`encode_give_up`), the Unix time in ns, int64
  little-endian.
- **The worker** drops work nobody waits for any more, and plans a batch to end
  :data:`REPLY_MARGIN_S` before its first member's give-up time.
- **Admission**, at the scheduler and at the worker alike, is one rule (:func:`admits`): a request
  is taken when its expected wait and match fit in :data:`ADMIT_SHARE` of the time its requester
  still waits; the rest is for the reply's way back and the estimate's error. A refused request is
  answered ``overloaded`` at once, never left to time out. The expected wait comes from the load
  every reply of a worker carries in ``timings_ms`` (:class:`WorkerLoad`, :data:`LOAD_TIMINGS`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from fleet._checked import WireError

ADMIT_SHARE = 0.8
# How long past its deadline a request's answer is still waited for, and how long before its
# requester's give-up a worker plans a batch to end: a reply's way back over a loaded link.
REPLY_MARGIN_S = 0.5
BATCH_MARGIN_S = 0.05
# The load in every worker's reply, ms: the expected wait of a narrowed and of a global request
# arriving now, and the planned matching time of 1,000 edges of each.
LOAD_TIMINGS = ("wait_narrowed", "wait_global", "narrowed_per_kedge", "global_per_kedge")
LOAD_FRESH_S = 1.0  # an older load report says nothing of the worker's queue now
MIN_ATTEMPT_S = 0.001

_GIVE_UP = struct.Struct("<q")


def admits(expected_s: float, left_s: float) -> bool:
    """Whether work expected to take ``expected_s`` (wait and match) may start for a requester
    who waits ``left_s`` more: the one admission rule of the scheduler and the worker."""
    return expected_s <= ADMIT_SHARE * left_s


def deadline_ns_for(timeout_s: float, now_ns: int) -> int:
    """The deadline a client gives a request that has none: ``timeout_s`` from ``now_ns``."""
    return now_ns + int(timeout_s * 1e9)


def listen_s(deadline_ns: int, now_ns: int) -> float:
    """How long a client waits for the answer to a request of ``deadline_ns``: until the deadline
    (at least 50 ms) and :data:`REPLY_MARGIN_S` more."""
    return max(0.05, (deadline_ns - now_ns) / 1e9) + REPLY_MARGIN_S


def budget_s(deadline_ns: int, now_ns: int, *, default_s: float, max_s: float) -> float:
    """Seconds the scheduler gives a request: to its deadline (``default_s`` without one), at most
    ``max_s``; zero or less when the deadline has passed."""
    if not deadline_ns:
        return default_s
    return min((deadline_ns - now_ns) / 1e9, max_s)


def attempt_s(left_s: float, *, others: bool, cap_s: float | None) -> float:
    """A forward's share of the ``left_s`` seconds a request has: all of it when no other worker
    could retry it, else ``cap_s`` or half of it, so that a retry elsewhere still has time."""
    share = left_s
    if others:
        share = min(left_s, cap_s) if cap_s is not None else left_s / 2
    return max(share, MIN_ATTEMPT_S)


def encode_give_up(give_up_ns: int) -> bytes:
    """The attachment that tells a worker when its answer stops being waited for."""
    return _GIVE_UP.pack(int(give_up_ns))


def decode_give_up(data: bytes) -> int:
    """The give-up time in ``data`` (Unix ns, > 0); :class:`WireError` if it is not one."""
    if len(data) != _GIVE_UP.size:
        raise WireError(f"a give-up attachment is {_GIVE_UP.size} bytes, got {len(data)}")
    (value,) = _GIVE_UP.unpack(data)
    if value <= 0:
        raise WireError(f"a give-up time must be positive, got {value}")
    return value


@dataclass(frozen=True)
class WorkerLoad:
    """A worker's load as one of its replies carried it (seconds; per edge of a query)."""

    wait_narrowed_s: float
    wait_global_s: float
    narrowed_s_per_edge: float
    global_s_per_edge: float

    def timings_ms(self) -> dict[str, float]:
        """The load as a reply carries it in ``timings_ms`` (:data:`LOAD_TIMINGS`)."""
        return {"wait_narrowed": self.wait_narrowed_s * 1e3, "wait_global": self.wait_global_s * 1e3,
                "narrowed_per_kedge": self.narrowed_s_per_edge * 1e6,
                "global_per_kedge": self.global_s_per_edge * 1e6}

    @classmethod
    def of_reply(cls, timings_ms: dict[str, float]) -> "WorkerLoad | None":
        """The load a reply's ``timings_ms`` carries; None when it carries none (an older worker,
        a reply the scheduler made itself) or a negative one."""
        if not all(k in timings_ms for k in LOAD_TIMINGS) or min(timings_ms[k] for k in LOAD_TIMINGS) < 0:
            return None
        t = timings_ms
        return cls(t["wait_narrowed"] / 1e3, t["wait_global"] / 1e3, t["narrowed_per_kedge"] / 1e6,
                   t["global_per_kedge"] / 1e6)

    def expected_s(self, kind: str, edges: int, *, age_s: float, edges_since: dict[str, int]) -> float:
        """Seconds a request of ``kind`` (``narrowed`` or ``global``) and ``edges`` would wait and
        match on the worker, ``age_s`` after this report, with ``edges_since`` (edges of each kind)
        sent it since: its wait drains as time passes and grows by what was sent after it.
        Narrowed requests do not wait for global ones sent since (the worker runs them between)."""
        per_edge = {"narrowed": self.narrowed_s_per_edge, "global": self.global_s_per_edge}
        wait = self.wait_narrowed_s if kind == "narrowed" else self.wait_global_s
        ahead = edges_since.get("narrowed", 0) * per_edge["narrowed"]
        if kind == "global":
            ahead += edges_since.get("global", 0) * per_edge["global"]
        return max(0.0, wait - age_s) + ahead + edges * per_edge[kind]
