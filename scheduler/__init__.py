"""Balances the 1 Hz localization requests of many robots across workers.

Discovers matcher workers through Zenoh liveliness, routes each request to one,
retries, enforces deadlines and back-pressure, and publishes metrics.
(Filled by the worker-pool issue.)
"""
