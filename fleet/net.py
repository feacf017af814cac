"""Zenoh key expressions of the fleet and session set-up.

=========================================  ===================  ==========================================
key expression                             declared by          what
=========================================  ===================  ==========================================
``vgm/<fleet>/localize/<robot_id>``        scheduler            a robot's request (queryable ``.../*``)
``vgm/<fleet>/worker/<worker_id>/match``   each worker          a request forwarded by the scheduler
``vgm/<fleet>/worker/<worker_id>/info``    each worker          JSON: maps held, batch size, device
``vgm/<fleet>/worker/<worker_id>/stats``   each worker          JSON once a second: load and latency
``vgm/<fleet>/alive/worker/<worker_id>``   each worker          liveliness token: discovery
``vgm/<fleet>/scheduler/<id>/localize/*``  each scheduler       the same requests, sent to one scheduler
``vgm/<fleet>/scheduler/<id>/stats``       each scheduler       JSON once a second: routing counters
``vgm/<fleet>/alive/scheduler/<id>``       each scheduler       liveliness token: clients spread over them
``vgm/<fleet>/robot/<robot_id>/camera``    simulator / robot    camera frames (wire kind 3), ~1 Hz
``vgm/<fleet>/robot/<robot_id>/odom``      simulator / robot    wheel odometry (wire kind 4), 50 Hz
``vgm/<fleet>/robot/<robot_id>/cmd_vel``   agent                velocity command (wire kind 5), 10 Hz
``vgm/<fleet>/robot/<robot_id>/truth``     simulator            true pose (wire kind 6), 10 Hz
``vgm/<fleet>/robot/<robot_id>/pose``      agent                fused pose with covariance (kind 6), 10 Hz
=========================================  ===================  ==========================================

The default layout is local: the scheduler listens on ``tcp/127.0.0.1:7447`` and
every other process connects to it, multicast scouting off. Across hosts, point
every process at a router instead (``configs/zenoh/``, README). A secure fleet (TLS,
client certificates, the router's access control per robot, scheduler and worker):
:mod:`fleet.security`, ``vgm secure-config``, ``configs/zenoh/secure/``.

Several schedulers can serve one fleet: Zenoh sends a query on the shared
``localize`` key to one of them only, so a client that knows the live schedulers
(their liveliness tokens) sends each robot's requests to the one
:func:`pick_scheduler` names for it. That spreads robots evenly, and when a
scheduler dies its robots move to the others as soon as its token goes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_FLEET = "default"


def localize_key(fleet: str, robot_id: str = "*") -> str:
    return f"vgm/{fleet}/localize/{robot_id}"


def worker_key(fleet: str, worker_id: str, what: str) -> str:
    """``what``: ``match``, ``info`` or ``stats``."""
    return f"vgm/{fleet}/worker/{worker_id}/{what}"


def alive_key(fleet: str, worker_id: str = "*") -> str:
    return f"vgm/{fleet}/alive/worker/{worker_id}"


def scheduler_key(fleet: str, scheduler_id: str, what: str) -> str:
    """``what``: ``stats``, or ``localize/<robot_id>`` (see :func:`scheduler_localize_key`)."""
    return f"vgm/{fleet}/scheduler/{scheduler_id}/{what}"


def scheduler_localize_key(fleet: str, scheduler_id: str, robot_id: str = "*") -> str:
    return scheduler_key(fleet, scheduler_id, f"localize/{robot_id}")


def scheduler_stats_key(fleet: str, scheduler_id: str = "*") -> str:
    return scheduler_key(fleet, scheduler_id, "stats")


def scheduler_alive_key(fleet: str, scheduler_id: str = "*") -> str:
    return f"vgm/{fleet}/alive/scheduler/{scheduler_id}"


ROBOT_STREAMS = ("camera", "odom", "cmd_vel", "truth", "pose")


def robot_key(fleet: str, robot_id: str, what: str) -> str:
    """``what``: one of :data:`ROBOT_STREAMS`; ``robot_id`` may be ``*``."""
    if what not in ROBOT_STREAMS:
        raise ValueError(f"unknown robot stream {what!r}; one of {', '.join(ROBOT_STREAMS)}")
    return f"vgm/{fleet}/robot/{robot_id}/{what}"


def robot_of(key: str) -> str:
    """The robot id in a ``vgm/<fleet>/robot/<id>/...`` key."""
    parts = str(key).split("/")
    return parts[parts.index("robot") + 1]


def worker_of(key: str) -> str:
    """The worker id in an ``alive`` or ``worker/<id>/...`` key."""
    parts = str(key).split("/")
    return parts[parts.index("worker") + 1]


def scheduler_of(key: str) -> str:
    """The scheduler id in an ``alive/scheduler/<id>`` or ``scheduler/<id>/...`` key."""
    parts = str(key).split("/")
    return parts[parts.index("scheduler") + 1]


def pick_scheduler(robot_id: str, scheduler_ids) -> str:
    """The scheduler that serves ``robot_id`` among ``scheduler_ids`` (rendezvous hashing).

    Every client computes the same answer from the same set; when a scheduler
    leaves, only its own robots move, spread evenly over the rest.
    """
    def weight(scheduler_id: str) -> bytes:
        return hashlib.blake2b(f"{scheduler_id}/{robot_id}".encode(), digest_size=8).digest()

    return max(scheduler_ids, key=weight)


def zenoh_config(*, listen: list[str] | tuple[str, ...] = (), connect: list[str] | tuple[str, ...] = (),
                 mode: str = "peer", config_file: str | Path | None = None):
    """A Zenoh configuration: from ``config_file`` (JSON5) if given, else ``mode`` with these endpoints.

    Multicast scouting is off unless the file turns it on: processes find each other
    through the endpoints, so nothing leaves 127.0.0.1 by accident.
    """
    import zenoh

    if config_file is not None:
        config = zenoh.Config.from_file(str(config_file))
    else:
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(mode))
        config.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def wait_for_stop_signal(until=None) -> None:
    """Blocks until SIGTERM or SIGINT (or until the ``threading.Event`` ``until`` is set): the main
    loop of every long-running fleet process.

    Waits in short slices so that the handlers run promptly on the main thread.
    """
    import signal
    import threading

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5) and not (until is not None and until.is_set()):
        pass


def open_session(**kwargs):
    """``zenoh.open(zenoh_config(**kwargs))``; close it with ``session.close()``."""
    import zenoh

    return zenoh.open(zenoh_config(**kwargs))
