"""``LocalizationClient``: what a robot agent uses to ask the fleet where it is."""

from __future__ import annotations

import time

from fleet import net, wire


class LocalizationClient:
    """Sends localize requests to the scheduler of ``fleet`` and waits for the reply.

    Args:
        robot_id: this robot's name (the request key's last part).
        connect: Zenoh endpoints to connect to (the scheduler, or a router).
        zenoh_config: a JSON5 Zenoh configuration file (``configs/zenoh/``); ``connect`` is added to it.
        session: an open Zenoh session to reuse instead (not closed by :meth:`close`).
    """

    def __init__(self, robot_id: str, *, fleet: str = net.DEFAULT_FLEET,
                 connect: tuple[str, ...] = (net.DEFAULT_ENDPOINT,), zenoh_config: str | None = None, session=None):
        if not wire.is_valid_name(robot_id):
            raise ValueError(f"robot id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {robot_id!r}")
        self.robot_id = robot_id
        self.key = net.localize_key(fleet, robot_id)
        self._own = session is None
        self.session = session if session is not None else net.open_session(connect=connect, config_file=zenoh_config)

    def localize(self, request: wire.LocalizeRequest | bytes, *, timeout_s: float = 2.0) -> wire.LocalizeReply:
        """The reply to ``request`` (a request, or its encoded frame), or ``deadline_exceeded`` after ``timeout_s``."""
        payload = request if isinstance(request, (bytes, bytearray)) else wire.encode_request(request)
        started = time.perf_counter()
        for reply in self.session.get(self.key, payload=bytes(payload), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    answer = wire.decode_reply(reply.ok.payload.to_bytes())
                except wire.WireError as error:
                    return wire.LocalizeReply("bad_request", reason=f"unreadable reply: {error}")
                answer.timings_ms["client"] = (time.perf_counter() - started) * 1e3
                return answer
        return wire.LocalizeReply("deadline_exceeded", reason=f"no reply within {timeout_s:g} s")

    def localize_async(self, request: wire.LocalizeRequest, on_reply, *, timeout_s: float = 2.0) -> None:
        """Sends ``request`` and returns at once; ``on_reply(reply)`` is called exactly once, from a
        Zenoh thread, with the reply or a ``deadline_exceeded`` one."""
        import zenoh

        got = []
        started = time.perf_counter()

        def on_sample(reply) -> None:
            if reply.ok is not None and not got:
                try:
                    got.append(wire.decode_reply(reply.ok.payload.to_bytes()))
                except wire.WireError as error:
                    got.append(wire.LocalizeReply("bad_request", reason=f"unreadable reply: {error}"))

        def on_done() -> None:
            answer = got[0] if got else wire.error_reply("deadline_exceeded", f"no reply within {timeout_s:g} s",
                                                         request)
            answer.timings_ms["client"] = (time.perf_counter() - started) * 1e3
            on_reply(answer)

        self.session.get(self.key, payload=wire.encode_request(request),
                         handler=zenoh.handlers.Callback(on_sample, on_done), timeout=timeout_s)

    def close(self) -> None:
        if self._own and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> "LocalizationClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
