"""Balances the 1 Hz localization requests of many robots across workers.

Discovers matcher workers through Zenoh liveliness, routes each request to the
least-loaded worker holding its map, retries once when a worker fails, enforces
deadlines and back-pressure, and publishes metrics once a second.

Public API::

    scheduler = Scheduler(SchedulerConfig(listen=("tcp/127.0.0.1:7447",))).start()
    scheduler.stats()      # counters, latency and routing-time percentiles, workers
    scheduler.close()
"""

from ._scheduler import Scheduler, SchedulerConfig, main, merge_replies

__all__ = ["Scheduler", "SchedulerConfig", "main", "merge_replies"]
