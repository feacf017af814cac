"""``--metrics-port``: a scheduler and a worker, each its own process, scraped over HTTP on 127.0.0.1 as
Prometheus scrapes them; the text read back with prometheus-client's own parser."""

import time
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

from fleet.client import LocalizationClient
from test_service import _request
from zenoh_procs import free_endpoint, free_port, spawn, stop, wait_for_workers


def scrape(port: int) -> dict:
    """``{(metric sample name, labels as a sorted tuple): value}`` of ``/metrics``."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        assert response.status == 200 and response.headers["Content-Type"].startswith("text/plain")
        text = response.read().decode()
    return {(sample.name, tuple(sorted(sample.labels.items()))): sample.value
            for family in text_string_to_metric_families(text) for sample in family.samples}


def test_a_scheduler_and_a_worker_serve_their_counts_and_latencies_to_a_scraper(small_floor):
    fleet, endpoint = "metrics", free_endpoint()
    scheduler_port, worker_port = free_port(), free_port()
    procs = [spawn(["scheduler", "--id", "s0", "--listen", endpoint, "--fleet", fleet,
                    "--metrics-port", str(scheduler_port)]),
             spawn(["worker", "--id", "w0", "--map", str(small_floor.path), "--connect", endpoint, "--fleet", fleet,
                    "--metrics-port", str(worker_port)])]
    try:
        wait_for_workers(endpoint, fleet, 1)
        with LocalizationClient("r1", fleet=fleet, connect=(endpoint,)) as client:
            replies = [client.localize(_request(small_floor, i), timeout_s=5.0) for i in range(5)]
            bad = client.localize(b"not a request", timeout_s=5.0)
        assert [r.status for r in replies] == ["ok"] * 5 and bad.status == "bad_request"
        time.sleep(0.2)
        scheduler, worker = scrape(scheduler_port), scrape(worker_port)
    finally:
        stop(procs)
    assert scheduler[("vgm_scheduler_requests_total", (("id", "s0"), ("status", "ok")))] == 5
    assert scheduler[("vgm_scheduler_requests_total", (("id", "s0"), ("status", "bad_request")))] == 1
    assert scheduler[("vgm_scheduler_latency_seconds_count", (("id", "s0"),))] == 6  # every answer, by its time
    slowest = max(r.timings_ms["client"] for r in replies) / 1e3
    assert 0 < scheduler[("vgm_scheduler_latency_seconds_sum", (("id", "s0"),))] < 6 * slowest
    buckets = {dict(labels)["le"]: value for (name, labels), value in scheduler.items()
               if name == "vgm_scheduler_latency_seconds_bucket"}
    assert buckets["+Inf"] == 6 and list(buckets.values()) == sorted(buckets.values())  # cumulative
    assert worker[("vgm_worker_requests_total", (("id", "w0"), ("status", "served")))] == 5
    assert worker[("vgm_worker_latency_seconds_count", (("id", "w0"),))] == 5
