"""Zenoh key expressions of the fleet and session set-up (DESIGN.md, Zenoh layout).

=========================================  ===================  ==========================================
key expression                             declared by          what
=========================================  ===================  ==========================================
``vgm/<fleet>/localize/<robot_id>``        scheduler            a robot's request (queryable ``.../*``)
``vgm/<fleet>/worker/<worker_id>/match``   each worker          a request forwarded by the scheduler
``vgm/<fleet>/worker/<worker_id>/info``    each worker          JSON: maps held, batch size, device
``vgm/<fleet>/worker/<worker_id>/stats``   each worker          JSON once a second: load and latency
``vgm/<fleet>/alive/worker/<worker_id>``   each worker          liveliness token: discovery
``vgm/<fleet>/scheduler/stats``            scheduler            JSON once a second: routing counters
=========================================  ===================  ==========================================

The default layout is local: the scheduler listens on ``tcp/127.0.0.1:7447`` and
every other process connects to it, multicast scouting off. Across hosts, point
every process at a router instead (``configs/zenoh/``, README).
"""

from __future__ import annotations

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


def scheduler_stats_key(fleet: str) -> str:
    return f"vgm/{fleet}/scheduler/stats"


def worker_of(key: str) -> str:
    """The worker id in an ``alive`` or ``worker/<id>/...`` key."""
    parts = str(key).split("/")
    return parts[parts.index("worker") + 1]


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


def wait_for_stop_signal() -> None:
    """Blocks until SIGTERM or SIGINT: the main loop of every long-running fleet process.

    Waits in short slices so that the handlers run promptly on the main thread.
    """
    import signal
    import threading

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass


def open_session(**kwargs):
    """``zenoh.open(zenoh_config(**kwargs))``; close it with ``session.close()``."""
    import zenoh

    return zenoh.open(zenoh_config(**kwargs))
