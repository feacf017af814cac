"""What a second router costs: the latency a router-to-router hop adds, on this host's loopback.

    python bench/router_hop.py [--requests 300] [--payload 4096] [--json out.json]

Two sites stand in for a building's network and a server room: routers A and B (``vgm router``
processes, B connected to A: one link). Beside them, one round trip measured two ways, each
client a Zenoh client of its router (``configs/zenoh/client.json5``):

- ``zenoh``: a get of ``--payload`` bytes answered at once by a queryable (the transport alone);
- ``localize``: a narrowed request to a scheduler and a CPU worker (the small test map),
  ``LocalizationClient.localize`` end to end, 10 a second (a robot's rate limit is 20).

``same site``: the asker and the answerer on B; ``two sites``: the asker on A, the answerer on B.
The added latency is the difference of the medians (and of the 90th percentiles). The table comes
last with the host it ran on; the machine is noisy, so compare within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from fleet import net  # noqa: E402
from sim_fleet import free_endpoint, start_process, stop_processes, vgm_command, wait_until_serving  # noqa: E402

CLIENT = REPO / "configs" / "zenoh" / "client.json5"


def percentile(values, q):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


def echo_times(asker, key: str, payload: bytes, count: int) -> list[float]:
    times = []
    for _ in range(count + 10):
        started = time.perf_counter()
        replies = [r for r in asker.get(key, payload=payload, timeout=2.0) if r.ok is not None]
        if replies:
            times.append((time.perf_counter() - started) * 1e3)
    return times[10:]  # the first few warm the routes


def localize_times(client, db, count: int) -> list[float]:
    from test_service import _request

    times = []
    for i in range(count + 5):
        started = time.perf_counter()
        reply = client.localize(_request(db, i), timeout_s=5.0)
        if reply.status == "ok":
            times.append((time.perf_counter() - started) * 1e3)
        time.sleep(max(0.0, 0.1 - (time.perf_counter() - started)))  # 10 Hz: below a robot's rate limit
    return times[5:]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=300)
    parser.add_argument("--payload", type=int, default=4096, help="bytes of each zenoh get (default 4096)")
    parser.add_argument("--map", type=Path, default=None, help="the worker's map (default: the built-in floor at "
                        "the test camera, built in /tmp)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    from fleet.client import LocalizationClient
    from fleet.mapdb import open_map

    map_path = args.map or Path("/tmp/router-hop-map")
    if not (map_path / "meta.json").exists():
        import subprocess

        subprocess.run(vgm_command("-c", "test-small", "map", "build", "--grid", "0.8", "--out", map_path,
                                   "--no-progress"), check=True, cwd=REPO)
    db = open_map(map_path)
    a, b, fleet = free_endpoint(), free_endpoint(), "hop"
    client_args = ("--zenoh", CLIENT, "--fleet", fleet, "--connect", b)
    procs = [start_process(vgm_command("router", "--listen", a, "--connect", b)),
             start_process(vgm_command("router", "--listen", b, "--connect", a)),
             start_process(vgm_command("scheduler", "--id", "s0", *client_args)),
             start_process(vgm_command("worker", "--id", "w0", "--map", map_path, *client_args))]
    rows = []
    try:
        wait_until_serving(b, fleet, workers=1, zenoh_config=CLIENT, timeout_s=120)
        answerer = net.open_session(connect=(b,), config_file=CLIENT)
        queryable = answerer.declare_queryable("hop/echo", lambda query: query.reply("hop/echo", query.payload))
        payload = os.urandom(args.payload)
        for site, endpoint in (("same site", b), ("two sites", a)):
            asker = net.open_session(connect=(endpoint,), config_file=CLIENT)
            time.sleep(0.5)
            echo = echo_times(asker, "hop/echo", payload, args.requests)
            with LocalizationClient("r1", fleet=fleet, session=asker) as client:
                deadline = time.monotonic() + 10
                while client.directory.schedulers != ["s0"] and time.monotonic() < deadline:
                    time.sleep(0.05)
                served = localize_times(client, db, args.requests // 3)
            asker.close()
            for kind, times in (("zenoh", echo), ("localize", served)):
                rows.append({"round trip": kind, "site": site, "n": len(times),
                             "p50_ms": statistics.median(times), "p90_ms": percentile(times, 90)})
        queryable.undeclare()
        answerer.close()
    finally:
        stop_processes(procs[2:])
        stop_processes(procs[:2])
    print(f"host: {platform.node()}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}; "
          f"loopback; {args.payload}-byte gets")
    print("| round trip | site | n | p50 ms | p90 ms | added p50 ms | added p90 ms |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for row in rows:
        same = next(r for r in rows if r["round trip"] == row["round trip"] and r["site"] == "same site")
        added = ("", "") if row is same else (f"{row['p50_ms'] - same['p50_ms']:+.2f}",
                                              f"{row['p90_ms'] - same['p90_ms']:+.2f}")
        print(f"| {row['round trip']} | {row['site']} | {row['n']} | {row['p50_ms']:.2f} | {row['p90_ms']:.2f} | "
              f"{added[0]} | {added[1]} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
