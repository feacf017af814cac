"""Health you can scrape: a process's counters and latency histogram in Prometheus' text format.

``vgm scheduler --metrics-port P`` and ``vgm worker --metrics-port P`` (off by default) serve
``http://HOST:P/metrics`` (``prometheus-client``'s HTTP server, its own registry): a counter of the
requests by outcome (``vgm_<role>_requests_total{status=...}``, read from the process's own counts
when scraped) and a histogram of the answered requests' latency in seconds
(``vgm_<role>_latency_seconds``), each labelled with the process's id. The one-shot view is
``vgm status``; this is for Prometheus and Grafana, that keep the history.
"""

from __future__ import annotations

from typing import Callable

# From a narrowed answer on a GPU (about a millisecond) to a global search on a CPU (seconds).
LATENCY_BUCKETS_S = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
DEFAULT_HOST = "127.0.0.1"


class Metrics:
    """One process's metrics: ``counts()`` (a snapshot of its counters by outcome) read at each scrape,
    and :meth:`observe` for each answered request's latency.

    Args:
        role: ``scheduler`` or ``worker`` (the metrics' prefix).
        process_id: its id in the fleet (the ``id`` label).
        counts: returns ``{outcome: count}``; counts only grow.
    """

    def __init__(self, role: str, process_id: str, counts: Callable[[], dict[str, int]]):
        from prometheus_client import CollectorRegistry, Histogram

        if role not in ("scheduler", "worker"):
            raise ValueError(f"metrics are a scheduler's or a worker's, got {role!r}")
        self.role, self.process_id, self._counts = role, process_id, counts
        self.registry = CollectorRegistry(auto_describe=True)
        self._latency = Histogram(f"vgm_{role}_latency_seconds", f"the {role}'s answered requests, arrival to answer",
                                  ["id"], buckets=LATENCY_BUCKETS_S, registry=self.registry).labels(process_id)
        self.registry.register(self)
        self._server = None

    def observe(self, seconds: float) -> None:
        self._latency.observe(seconds)

    def collect(self):
        """prometheus-client's collector interface: the counts as they are now."""
        from prometheus_client.core import CounterMetricFamily

        family = CounterMetricFamily(f"vgm_{self.role}_requests", f"the {self.role}'s requests by outcome",
                                     labels=["id", "status"])
        for status, count in sorted(self._counts().items()):
            family.add_metric([self.process_id, status], float(count))
        yield family

    def describe(self):
        return []  # collected at each scrape only (its outcomes are known then)

    def serve(self, port: int, host: str = DEFAULT_HOST) -> int:
        """Serves ``/metrics`` on ``host:port`` (0: a free port) in a thread; returns the port."""
        from prometheus_client import start_http_server

        if not 0 <= int(port) <= 65535:
            raise ValueError(f"a metrics port is 0-65535, got {port!r}")
        self._server, thread = start_http_server(int(port), addr=host, registry=self.registry)
        return self._server.server_port

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def text(self) -> str:
        """What a scrape returns now."""
        from prometheus_client import generate_latest

        return generate_latest(self.registry).decode()
