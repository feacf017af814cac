"""``LocalizationClient``: what a robot agent uses to ask the fleet where it is."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from fleet import net, service_time, wire

log = logging.getLogger(__name__)


REPLY_MARGIN_S = service_time.REPLY_MARGIN_S  # how long past its deadline an answer is still waited for
# A get that ends without a reply while time is left found no one to answer it now (its scheduler went
# away, or its router: the session is moving to another): it is sent again at once, then after this
# long, doubling, while time is left.
RETRY_BACKOFF_S = 0.05
MAX_ATTEMPTS = 8
_RETRIES = None
_RETRIES_LOCK = threading.Lock()


def _later(fn, *args) -> None:
    """Runs ``fn(*args)`` on this process's retry thread: zenoh callbacks may not send gets themselves."""
    global _RETRIES
    with _RETRIES_LOCK:
        if _RETRIES is None:
            _RETRIES = ThreadPoolExecutor(1, thread_name_prefix="vgm-retry")
    _RETRIES.submit(fn, *args)


class SchedulerDirectory:
    """The live schedulers of a fleet, from their liveliness tokens, and the key each robot asks on.

    With no scheduler seen yet (or one that does not announce itself) requests go to the
    shared ``vgm/<fleet>/localize/<robot_id>`` key, which any scheduler serves.
    """

    def __init__(self, session, fleet: str = net.DEFAULT_FLEET):
        self.fleet = fleet
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(net.scheduler_alive_key(fleet), self._on_alive,
                                                                   history=True)

    def _on_alive(self, sample) -> None:
        scheduler_id = net.scheduler_of(sample.key_expr)
        with self._lock:
            if str(sample.kind).endswith("DELETE"):
                self._live.discard(scheduler_id)
            else:
                self._live.add(scheduler_id)

    @property
    def schedulers(self) -> list[str]:
        with self._lock:
            return sorted(self._live)

    def key_for(self, robot_id: str, *, exclude: tuple = ()) -> str:
        with self._lock:
            live = tuple(self._live.difference(exclude))
        if not live:
            return net.localize_key(self.fleet, robot_id)
        return net.scheduler_localize_key(self.fleet, net.pick_scheduler(robot_id, live), robot_id)

    def close(self) -> None:
        self._subscriber.undeclare()


def read_reply(data: bytes, request: wire.LocalizeRequest | None, source: str = "") -> wire.LocalizeReply:
    """The reply in ``data``, or a ``bad_reply`` one saying why it cannot be used: unreadable, or
    the answer to another request than ``request`` (when the reply echoes one). Never raises."""
    try:
        reply = wire.decode_reply(data)
    except Exception as error:  # WireError; anything else would be a decoder bug, and must not stop the robot
        log.warning("unreadable reply from %s: %s", source or "the service", error)
        return wire.error_reply("bad_reply", f"unreadable reply: {error}"[: wire.MAX_REASON_CHARS], request)
    if request is not None and reply.robot_id and (reply.robot_id, reply.seq) != (request.robot_id, request.seq):
        log.warning("reply from %s is for %s #%d, not %s #%d", source or "the service", reply.robot_id, reply.seq,
                    request.robot_id, request.seq)
        return wire.error_reply("bad_reply", f"the reply answers {reply.robot_id} #{reply.seq}", request)
    return reply


class LocalizationClient:
    """Sends localize requests to the scheduler of ``fleet`` and waits for the reply.

    Args:
        robot_id: this robot's name (the request key's last part).
        connect: Zenoh endpoints to connect to (the scheduler, or a router).
        zenoh_config: a JSON5 Zenoh configuration file (``configs/zenoh/``); ``connect`` is added to it.
        session: an open Zenoh session to reuse instead (not closed by :meth:`close`).
        directory: the fleet's :class:`SchedulerDirectory` to share (many robots on one session);
            by default the client keeps its own.
    """

    def __init__(self, robot_id: str, *, fleet: str = net.DEFAULT_FLEET,
                 connect: tuple[str, ...] = (net.DEFAULT_ENDPOINT,), zenoh_config: str | None = None, session=None,
                 directory: SchedulerDirectory | None = None):
        if not wire.is_valid_name(robot_id):
            raise ValueError(f"robot id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {robot_id!r}")
        self.robot_id = robot_id
        self._own = session is None
        self.session = session if session is not None else net.open_session(connect=connect, config_file=zenoh_config)
        self._own_directory = directory is None
        self.directory = directory if directory is not None else SchedulerDirectory(self.session, fleet)

    @property
    def key(self) -> str:
        """Where this robot's next request goes (the scheduler that serves it now)."""
        return self.directory.key_for(self.robot_id)

    def localize(self, request: wire.LocalizeRequest | bytes, *, timeout_s: float = 2.0) -> wire.LocalizeReply:
        """The reply to ``request`` (a request, or its encoded frame), or ``no_reply`` after ``timeout_s``."""
        done, answers = threading.Event(), []
        self.localize_async(request, lambda reply: (answers.append(reply), done.set()), timeout_s=timeout_s)
        if isinstance(request, wire.LocalizeRequest) and request.deadline_ns:
            timeout_s = max(timeout_s, (request.deadline_ns - time.time_ns()) / 1e9)
        done.wait(timeout_s + REPLY_MARGIN_S + 1.0)  # the get ends before; this is for a stuck session
        return answers[0] if answers else wire.LocalizeReply("no_reply", reason=f"no reply within {timeout_s:g} s")

    def localize_async(self, request: wire.LocalizeRequest | bytes, on_reply, *, timeout_s: float = 2.0) -> None:
        """Sends ``request`` and returns at once; ``on_reply(reply)`` is called exactly once, from a
        Zenoh thread, with the reply, or a ``no_reply`` one when nothing came back (the service
        answers ``deadline_exceeded`` itself when it saw the request but ran out of time); it
        must return quickly.

        A request without a deadline gets ``timeout_s`` as its deadline (one with a deadline is
        waited for until then instead), and the answer is waited for :data:`REPLY_MARGIN_S`
        longer, so that the service's own ``deadline_exceeded`` arrives.
        A get that ends without a reply while time is left (its scheduler went away, or its router
        while the session moves to another) is sent again to the scheduler that serves the robot
        now: at once, then after :data:`RETRY_BACKOFF_S`, doubling, while time is left. A reply that cannot be read, or
        that answers another request (its echoed robot or seq differ), is handed on as
        ``bad_reply`` with the reason, and logged; ``on_reply`` raising is logged, never passed
        into Zenoh.
        """
        import zenoh

        listen = timeout_s + REPLY_MARGIN_S  # a frame: its deadline is the service's to read
        if isinstance(request, wire.LocalizeRequest):
            if not request.deadline_ns:
                # The service's deadline, so that it answers deadline_exceeded before we stop listening.
                request = dataclasses.replace(request, deadline_ns=service_time.deadline_ns_for(timeout_s,
                                                                                                time.time_ns()))
            listen = service_time.listen_s(request.deadline_ns, time.time_ns())
            timeout_s = listen - REPLY_MARGIN_S
        payload = bytes(request) if isinstance(request, (bytes, bytearray)) else wire.encode_request(request)
        echo = request if isinstance(request, wire.LocalizeRequest) else None
        started = time.perf_counter()
        ends = started + listen

        def send(key: str, attempt: int) -> None:
            got = []

            def on_sample(reply) -> None:
                if reply.ok is not None and not got:
                    got.append(read_reply(reply.ok.payload.to_bytes(), echo, key))

            def on_done() -> None:
                left = ends - time.perf_counter()
                delay = 0.0 if attempt == 0 else RETRY_BACKOFF_S * 2 ** (attempt - 1)
                if not got and attempt + 1 < MAX_ATTEMPTS and left > delay + 0.05 and self.session is not None:
                    # Its token may not be gone yet: leave the silent scheduler out explicitly.
                    silent = net.scheduler_of(key) if "/scheduler/" in key else None

                    log.debug("robot %s: a get of %s ended without a reply %.3f s early: attempt %d in %.3f s",
                              self.robot_id, key, left, attempt + 2, delay)

                    def again() -> None:  # the key of the scheduler that serves the robot then
                        send(self.directory.key_for(self.robot_id, exclude=(silent,)), attempt + 1)

                    # Not from here: a get issued on Zenoh's own callback thread deadlocks.
                    if delay:
                        timer = threading.Timer(delay, _later, (again,))
                        timer.daemon = True
                        timer.start()
                    else:
                        _later(again)
                    return
                answer = got[0] if got else wire.error_reply("no_reply", f"no reply within {timeout_s:g} s", echo)
                answer.timings_ms["client"] = (time.perf_counter() - started) * 1e3
                try:
                    on_reply(answer)
                except Exception:
                    log.exception("robot %s: the reply handler failed on a %s reply", self.robot_id, answer.status)

            self.session.get(key, payload=payload, handler=zenoh.handlers.Callback(on_sample, on_done, indirect=False),
                             timeout=max(ends - time.perf_counter(), 0.001))

        send(self.key, 0)

    def close(self) -> None:
        if self._own_directory and self.session is not None:
            self.directory.close()
        if self._own and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> "LocalizationClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
